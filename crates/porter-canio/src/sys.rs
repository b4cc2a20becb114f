//! The two operating-system pieces the shell needs besides the socket: a timer file descriptor
//! for the SYNC clock, and the interface's up flag. Allocation-free.
//!
//! Why a timerfd and not the WaitSet's interval: iceoryx2 0.10's WaitSet on Linux waits with
//! `epoll_wait`, whose timeout is whole milliseconds (iceoryx2 rounds up), so a 2 ms interval
//! wakes up to ~1 ms late in a sawtooth. A `CLOCK_MONOTONIC` timerfd armed at the master's
//! next deadline (absolute, ns) is an ordinary readable fd to the WaitSet and wakes on time;
//! it never fires early, so the master always finds its SYNC due.

use std::io;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd, FromRawFd, OwnedFd};

/// A non-blocking `CLOCK_MONOTONIC` timerfd, armed one shot at an absolute time.
#[derive(Debug)]
pub struct SyncTimer {
    fd: OwnedFd,
}

impl SyncTimer {
    pub fn new() -> io::Result<Self> {
        // SAFETY: plain syscall; the result is checked.
        let raw = unsafe {
            libc::timerfd_create(
                libc::CLOCK_MONOTONIC,
                libc::TFD_NONBLOCK | libc::TFD_CLOEXEC,
            )
        };
        if raw < 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: `raw` is a fresh descriptor we own.
        Ok(Self {
            fd: unsafe { OwnedFd::from_raw_fd(raw) },
        })
    }

    /// Fires once at `at_ns` (`CLOCK_MONOTONIC`); a time in the past fires at once.
    pub fn arm_at(&self, at_ns: u64) -> io::Result<()> {
        // 0 would disarm the timer.
        let at_ns = at_ns.max(1);
        let spec = libc::itimerspec {
            it_interval: libc::timespec {
                tv_sec: 0,
                tv_nsec: 0,
            },
            it_value: libc::timespec {
                tv_sec: (at_ns / 1_000_000_000) as libc::time_t,
                tv_nsec: (at_ns % 1_000_000_000) as libc::c_long,
            },
        };
        // SAFETY: valid fd and a valid itimerspec; the old value is not wanted.
        let rc = unsafe {
            libc::timerfd_settime(
                self.fd.as_raw_fd(),
                libc::TFD_TIMER_ABSTIME,
                &spec,
                core::ptr::null_mut(),
            )
        };
        if rc < 0 {
            return Err(io::Error::last_os_error());
        }
        Ok(())
    }

    /// Consumes the expiry (so the WaitSet does not wake again); `false` when it had not fired.
    pub fn consume(&self) -> io::Result<bool> {
        let mut expirations = 0u64;
        // SAFETY: reading 8 bytes into a u64, as timerfd requires.
        let n = unsafe {
            libc::read(
                self.fd.as_raw_fd(),
                (&mut expirations as *mut u64).cast(),
                8,
            )
        };
        if n == 8 {
            return Ok(true);
        }
        let e = io::Error::last_os_error();
        if e.kind() == io::ErrorKind::WouldBlock {
            Ok(false)
        } else {
            Err(e)
        }
    }
}

impl AsFd for SyncTimer {
    fn as_fd(&self) -> BorrowedFd<'_> {
        self.fd.as_fd()
    }
}

/// Whether the interface a socket is bound to is administratively up (`IFF_UP`). A raw CAN
/// socket binds to a down interface without complaint, so a reopen checks this before it
/// counts as done.
pub fn iface_is_up(socket: BorrowedFd<'_>, iface: &str) -> io::Result<bool> {
    // SAFETY: an all-zero ifreq is a valid value.
    let mut req: libc::ifreq = unsafe { core::mem::zeroed() };
    let name = iface.as_bytes();
    if name.len() >= req.ifr_name.len() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "interface name too long",
        ));
    }
    for (dst, &src) in req.ifr_name.iter_mut().zip(name) {
        *dst = src as libc::c_char;
    }
    // SAFETY: SIOCGIFFLAGS reads the name and writes the flags into `req`, which is valid.
    let rc = unsafe { libc::ioctl(socket.as_raw_fd(), libc::SIOCGIFFLAGS, &mut req) };
    if rc < 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: SIOCGIFFLAGS filled the flags member of the union.
    let flags = unsafe { req.ifr_ifru.ifru_flags };
    Ok(i32::from(flags) & libc::IFF_UP != 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mono_ns() -> u64 {
        porter_topics::monotonic_ns()
    }

    #[test]
    fn timer_fires_at_the_absolute_time_and_not_before() {
        let t = SyncTimer::new().unwrap();
        assert!(!t.consume().unwrap(), "not armed");
        let at = mono_ns() + 3_000_000;
        t.arm_at(at).unwrap();
        assert!(!t.consume().unwrap(), "3 ms early");
        while mono_ns() < at + 200_000 {
            std::hint::spin_loop();
        }
        assert!(t.consume().unwrap());
        assert!(!t.consume().unwrap(), "consumed");
        t.arm_at(1).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(1));
        assert!(t.consume().unwrap(), "a past time fires at once");
    }

    #[test]
    fn loopback_is_up() {
        // Any socket will do for SIOCGIFFLAGS; `lo` exists everywhere.
        // SAFETY: plain syscall; the result is checked.
        let raw = unsafe { libc::socket(libc::AF_INET, libc::SOCK_DGRAM, 0) };
        assert!(raw >= 0);
        // SAFETY: fresh descriptor we own.
        let sock = unsafe { OwnedFd::from_raw_fd(raw) };
        assert!(iface_is_up(sock.as_fd(), "lo").unwrap());
        assert!(iface_is_up(sock.as_fd(), "nosuchif0").is_err());
    }
}
