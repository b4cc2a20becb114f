//! The SocketCAN edge shared by canio and the simulated drives: one non-blocking raw CAN socket
//! that reads and writes [`porter_canopen::CanFrame`] values and reports error frames.
//!
//! Nothing here decides anything: the caller counts what [`Rx`] reports and reopens the socket
//! on [`BusIoError::Down`] (`ip link set can0 down` makes every read and write fail with
//! ENETDOWN until the interface is up again). No allocation after [`CanBus::open`].

use std::cell::Cell;
use std::io;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd, RawFd};

use porter_canopen::CanFrame;
use socketcan::{CanDataFrame, CanSocket, EmbeddedFrame, Socket, SocketOptions, StandardId};

const CAN_EFF_FLAG: u32 = 0x8000_0000;
const CAN_RTR_FLAG: u32 = 0x4000_0000;
const CAN_ERR_FLAG: u32 = 0x2000_0000;
// Error classes (linux/can/error.h).
const CAN_ERR_CRTL: u32 = 0x0000_0004;
const CAN_ERR_BUSOFF: u32 = 0x0000_0040;
const CAN_ERR_RESTARTED: u32 = 0x0000_0100;
const CAN_ERR_CRTL_RX_PASSIVE: u8 = 0x10;
const CAN_ERR_CRTL_TX_PASSIVE: u8 = 0x20;

/// Why the socket could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error(
        "CAN interface {iface:?} does not exist (on a robot: is the adapter plugged in and `ip link show {iface}` listed? in tests: was the vcan created?)"
    )]
    NoSuchInterface { iface: String },
    #[error(
        "this kernel has no SocketCAN support (AF_CAN: {source}); tests/vcan/with-vcan runs commands in a VM that has it"
    )]
    NoCanSupport {
        #[source]
        source: io::Error,
    },
    #[error("opening CAN interface {iface:?}: {source}")]
    Io {
        iface: String,
        #[source]
        source: io::Error,
    },
}

/// A failed read or write.
#[derive(Debug, thiserror::Error)]
pub enum BusIoError {
    /// The interface is down (or gone): reopen when it is back.
    #[error("CAN interface {iface:?} is down: {source}")]
    Down {
        iface: String,
        #[source]
        source: io::Error,
    },
    #[error("CAN interface {iface:?}: {source}")]
    Other {
        iface: String,
        #[source]
        source: io::Error,
    },
}

/// What one read produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rx {
    /// A classic data frame with an 11-bit id.
    Frame(CanFrame),
    /// An error frame from the controller (or the kernel), by class.
    Error(BusErrorFrame),
    /// A frame porter's protocol never uses: extended id or remote request. Count and drop.
    Foreign { raw_id: u32 },
}

/// An error frame's meaning for the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BusErrorFrame {
    /// Class bits of the error frame's id (CAN_ERR_*).
    pub class: u32,
    pub bus_off: bool,
    pub error_passive: bool,
    pub restarted: bool,
}

/// Outcome of a send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sent {
    Ok,
    /// The interface's transmit queue is full (ENOBUFS): the frame was dropped.
    QueueFull,
}

/// A non-blocking raw CAN socket bound to one interface.
pub struct CanBus {
    sock: CanSocket,
    iface: String,
    /// Reads with `recvmsg` and the `SO_RXQ_OVFL` counter ([`CanBus::open_counting_drops`]).
    count_drops: bool,
    /// The kernel's count of frames dropped for this socket (receive queue full), as the last
    /// received frame's `SO_RXQ_OVFL` ancillary data reported it.
    rx_dropped: Cell<u32>,
}

impl CanBus {
    /// Opens `iface` non-blocking, with every error class reported as error frames and without
    /// receiving its own transmissions. Reads are plain `read(2)`s; the kernel's receive-queue
    /// drops are not counted ([`CanBus::open_counting_drops`] does).
    pub fn open(iface: &str) -> Result<CanBus, OpenError> {
        Self::open_with(iface, false)
    }

    /// [`CanBus::open`], and every received frame carries the socket's drop counter
    /// (`SO_RXQ_OVFL`, read with `recvmsg`): frames the kernel discarded because the receive
    /// queue was full are counted ([`CanBus::rx_dropped`]), not silently lost. The process that
    /// owns the bus (canio) opens it so; a `recvmsg` costs more than a `read` per frame.
    pub fn open_counting_drops(iface: &str) -> Result<CanBus, OpenError> {
        Self::open_with(iface, true)
    }

    fn open_with(iface: &str, count_drops: bool) -> Result<CanBus, OpenError> {
        let sock = CanSocket::open(iface).map_err(|e| classify_open(iface, e))?;
        let io = |source| OpenError::Io {
            iface: iface.to_owned(),
            source,
        };
        sock.set_nonblocking(true).map_err(io)?;
        sock.set_error_filter_accept_all().map_err(io)?;
        sock.set_recv_own_msgs(false).map_err(io)?;
        if count_drops {
            let one: libc::c_int = 1;
            // SAFETY: a valid fd and a c_int option value of the right size.
            let rc = unsafe {
                libc::setsockopt(
                    sock.as_raw_fd(),
                    libc::SOL_SOCKET,
                    libc::SO_RXQ_OVFL,
                    (&one as *const libc::c_int).cast(),
                    core::mem::size_of::<libc::c_int>() as libc::socklen_t,
                )
            };
            if rc != 0 {
                return Err(io(io::Error::last_os_error()));
            }
        }
        Ok(CanBus {
            sock,
            iface: iface.to_owned(),
            count_drops,
            rx_dropped: Cell::new(0),
        })
    }

    /// Frames the kernel dropped for this socket since it was opened (its receive queue was
    /// full), as of the last frame read. Monotonic (wraps at 2³²). Always 0 unless opened with
    /// [`CanBus::open_counting_drops`].
    pub fn rx_dropped(&self) -> u32 {
        self.rx_dropped.get()
    }

    pub fn iface(&self) -> &str {
        &self.iface
    }

    /// Reads one frame; `Ok(None)` when nothing is waiting. Allocation-free: `recvmsg` into a
    /// `can_frame` and a fixed control buffer (the `SO_RXQ_OVFL` drop counter).
    pub fn recv(&self) -> Result<Option<Rx>, BusIoError> {
        if !self.count_drops {
            return match self.sock.read_raw_frame() {
                Ok(raw) => Ok(Some(classify_frame(raw.can_id, raw.can_dlc, &raw.data))),
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(None),
                Err(e) => Err(self.io_error(e)),
            };
        }
        let mut frame = [0u8; 16]; // struct can_frame
        let mut control = [0u64; 8]; // cmsg space, 8-byte aligned
        let mut iov = libc::iovec {
            iov_base: frame.as_mut_ptr().cast(),
            iov_len: frame.len(),
        };
        // SAFETY: a zeroed msghdr is valid; the pointers below outlive the call.
        let mut msg: libc::msghdr = unsafe { core::mem::zeroed() };
        msg.msg_iov = &mut iov;
        msg.msg_iovlen = 1;
        msg.msg_control = control.as_mut_ptr().cast();
        msg.msg_controllen = core::mem::size_of_val(&control);
        // SAFETY: a valid fd and msghdr; the kernel writes at most the given lengths.
        let n = unsafe { libc::recvmsg(self.sock.as_raw_fd(), &mut msg, libc::MSG_DONTWAIT) };
        if n < 0 {
            let e = io::Error::last_os_error();
            return if e.kind() == io::ErrorKind::WouldBlock {
                Ok(None)
            } else {
                Err(self.io_error(e))
            };
        }
        // SAFETY: CMSG_* walk the control buffer the kernel filled, within msg_controllen.
        unsafe {
            let mut c = libc::CMSG_FIRSTHDR(&msg);
            while !c.is_null() {
                if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SO_RXQ_OVFL {
                    let data = libc::CMSG_DATA(c).cast::<u32>();
                    self.rx_dropped.set(data.read_unaligned());
                }
                c = libc::CMSG_NXTHDR(&msg, c);
            }
        }
        if (n as usize) < frame.len() {
            // A short read is not a classic CAN frame: never happens on a raw CAN socket.
            return Ok(Some(Rx::Foreign { raw_id: 0 }));
        }
        let can_id = u32::from_ne_bytes([frame[0], frame[1], frame[2], frame[3]]);
        let mut data = [0u8; 8];
        data.copy_from_slice(&frame[8..16]);
        Ok(Some(classify_frame(can_id, frame[4], &data)))
    }

    /// Sends one frame without blocking.
    pub fn send(&self, f: &CanFrame) -> Result<Sent, BusIoError> {
        let id = StandardId::new(f.id()).expect("CanFrame holds an 11-bit id");
        let frame = CanDataFrame::new(id, f.data()).expect("CanFrame holds at most 8 bytes");
        match self.sock.write_frame(&frame) {
            Ok(()) => Ok(Sent::Ok),
            Err(e)
                if e.raw_os_error() == Some(libc::ENOBUFS)
                    || e.kind() == io::ErrorKind::WouldBlock =>
            {
                Ok(Sent::QueueFull)
            }
            Err(e) => Err(self.io_error(e)),
        }
    }

    fn io_error(&self, source: io::Error) -> BusIoError {
        let iface = self.iface.clone();
        match source.raw_os_error() {
            Some(libc::ENETDOWN) | Some(libc::ENODEV) | Some(libc::ENXIO) => {
                BusIoError::Down { iface, source }
            }
            _ => BusIoError::Other { iface, source },
        }
    }
}

impl AsRawFd for CanBus {
    fn as_raw_fd(&self) -> RawFd {
        self.sock.as_raw_fd()
    }
}

impl AsFd for CanBus {
    fn as_fd(&self) -> BorrowedFd<'_> {
        self.sock.as_fd()
    }
}

fn classify_open(iface: &str, e: io::Error) -> OpenError {
    match e.raw_os_error() {
        Some(libc::ENODEV) => OpenError::NoSuchInterface {
            iface: iface.to_owned(),
        },
        Some(libc::EAFNOSUPPORT) | Some(libc::EPROTONOSUPPORT) => {
            OpenError::NoCanSupport { source: e }
        }
        _ => OpenError::Io {
            iface: iface.to_owned(),
            source: e,
        },
    }
}

/// Turns a raw SocketCAN frame into what porter sees. Never panics: any DLC above 8 is
/// clamped (the kernel never delivers one on a classic socket).
pub fn classify_frame(can_id: u32, dlc: u8, data: &[u8; 8]) -> Rx {
    if can_id & CAN_ERR_FLAG != 0 {
        let class = can_id & 0x1FFF_FFFF;
        let passive = class & CAN_ERR_CRTL != 0
            && data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE) != 0;
        return Rx::Error(BusErrorFrame {
            class,
            bus_off: class & CAN_ERR_BUSOFF != 0,
            error_passive: passive,
            restarted: class & CAN_ERR_RESTARTED != 0,
        });
    }
    if can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG) != 0 {
        return Rx::Foreign { raw_id: can_id };
    }
    let len = usize::from(dlc.min(8));
    match CanFrame::from_raw(can_id, &data[..len]) {
        Ok(f) => Rx::Frame(f),
        Err(_) => Rx::Foreign { raw_id: can_id },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classifies_data_error_and_foreign_frames() {
        let d = [1, 2, 3, 4, 5, 6, 7, 8];
        assert_eq!(
            classify_frame(0x181, 4, &d),
            Rx::Frame(CanFrame::new(0x181, &d[..4]).unwrap())
        );
        assert_eq!(
            classify_frame(0x181, 15, &d),
            Rx::Frame(CanFrame::new(0x181, &d).unwrap())
        );
        assert_eq!(
            classify_frame(CAN_EFF_FLAG | 0x1234, 8, &d),
            Rx::Foreign {
                raw_id: CAN_EFF_FLAG | 0x1234
            }
        );
        assert!(matches!(
            classify_frame(CAN_RTR_FLAG | 0x701, 0, &d),
            Rx::Foreign { .. }
        ));
        let Rx::Error(e) = classify_frame(CAN_ERR_FLAG | CAN_ERR_BUSOFF, 8, &[0; 8]) else {
            panic!()
        };
        assert!(e.bus_off && !e.error_passive && !e.restarted);
        let Rx::Error(e) = classify_frame(
            CAN_ERR_FLAG | CAN_ERR_CRTL,
            8,
            &[0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0],
        ) else {
            panic!()
        };
        assert!(e.error_passive && !e.bus_off);
    }

    #[test]
    fn a_missing_interface_or_kernel_support_is_a_clear_error() {
        let e = CanBus::open("nocan9")
            .err()
            .expect("no such interface here");
        let msg = e.to_string();
        // This kernel may lack AF_CAN altogether (then the message says so) or just the interface.
        assert!(
            matches!(
                e,
                OpenError::NoSuchInterface { .. } | OpenError::NoCanSupport { .. }
            ),
            "{msg}"
        );
        assert!(msg.contains("nocan9") || msg.contains("SocketCAN"), "{msg}");
    }
}
