//! Root running a porter tool next to the services: become the owner of the iceoryx2 root.
//!
//! iceoryx2 creates its node and port files with the creating user's ownership. A
//! `porter-status` run by root would leave root-owned files under the services' root that the
//! service user's processes cannot open or clean up (the watchdog removes a dead node's files).
//! So a tool started as root switches to the user and group owning the root directory before
//! it opens a node — the same user the services run as — and says so.

use std::os::unix::fs::MetadataExt;

/// The identity switched to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Became {
    pub uid: u32,
    pub gid: u32,
}

/// When running as root and `root_dir` exists and belongs to another user: drop to that user
/// and its group (supplementary groups cleared). `Ok(None)` when nothing had to change.
pub fn adopt_owner_of(root_dir: &str) -> Result<Option<Became>, String> {
    // SAFETY: plain syscalls.
    if unsafe { libc::geteuid() } != 0 {
        return Ok(None);
    }
    let meta = match std::fs::metadata(root_dir) {
        Ok(m) => m,
        Err(_) => return Ok(None), // nothing runs yet; root's own files are fine then
    };
    let (uid, gid) = (meta.uid(), meta.gid());
    if uid == 0 {
        return Ok(None);
    }
    // SAFETY: plain syscalls; the order (groups, gid, then uid) is the only one that works.
    unsafe {
        if libc::setgroups(0, std::ptr::null()) != 0 {
            return Err(format!("setgroups: {}", std::io::Error::last_os_error()));
        }
        if libc::setgid(gid) != 0 {
            return Err(format!(
                "setgid({gid}): {}",
                std::io::Error::last_os_error()
            ));
        }
        if libc::setuid(uid) != 0 {
            return Err(format!(
                "setuid({uid}): {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    Ok(Some(Became { uid, gid }))
}
