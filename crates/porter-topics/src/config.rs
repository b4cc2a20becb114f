//! The explicit iceoryx2 configuration every porter process shares: one root path, and the
//! shared-memory prefix derived from it.
//!
//! iceoryx2 keeps two kinds of resources: files under its *root path* (node monitors and
//! details, static service configs, the unix-datagram sockets of the event services) and POSIX
//! shared memory in `/dev/shm`, which ignores the root path and is told apart only by a name
//! *prefix*. Two stacks with different roots but the same prefix would still collide in
//! `/dev/shm`, so the prefix here is derived from the root: the root alone decides which
//! processes see each other, and nothing touches iceoryx2's host default (`/tmp/iceoryx2/`,
//! prefix `iox2_`).
//!
//! Rule: every porter process resolves the root the same way — an explicit argument, else
//! `$PORTER_IOX2_ROOT`, else [`DEFAULT_ROOT`] — so the systemd units set the variable once and
//! every service, the status CLI and the tests agree.

use std::path::Path as StdPath;
use std::sync::atomic::{AtomicU32, Ordering};

use iceoryx2::config::Config;
use iceoryx2::prelude::{FileName, Path, SemanticString};

use crate::TopicsError;

/// Environment variable holding the iceoryx2 root path.
pub const ROOT_ENV: &str = "PORTER_IOX2_ROOT";
/// Root path when neither an argument nor the environment gives one.
pub const DEFAULT_ROOT: &str = "/tmp/porter/iox2/";

/// Longest root + prefix: an event socket lives at `<root><prefix><39-digit id>.event` and a
/// unix socket path holds at most 107 bytes.
const MAX_ROOT_AND_PREFIX: usize = 60;

/// Where porter's iceoryx2 resources live; turns into an iceoryx2 [`Config`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcConfig {
    root: String,
    prefix: String,
}

impl IpcConfig {
    /// A config for an explicit root directory (absolute; a trailing `/` is added).
    pub fn with_root(root: &str) -> Result<Self, TopicsError> {
        let refuse = |reason: &str| TopicsError::Root {
            root: root.to_owned(),
            reason: reason.to_owned(),
        };
        if !root.starts_with('/') {
            return Err(refuse("must be an absolute path"));
        }
        if root
            .bytes()
            .any(|b| b.is_ascii_whitespace() || b.is_ascii_control())
        {
            return Err(refuse("must not contain whitespace or control characters"));
        }
        let mut normalized = root.to_owned();
        if !normalized.ends_with('/') {
            normalized.push('/');
        }
        let prefix = prefix_for(&normalized);
        if normalized.len() + prefix.len() > MAX_ROOT_AND_PREFIX {
            return Err(refuse(&format!(
                "too long: {} bytes, at most {} (event sockets must fit a unix socket path)",
                normalized.len(),
                MAX_ROOT_AND_PREFIX - prefix.len()
            )));
        }
        Path::new(normalized.as_bytes()).map_err(|e| refuse(&format!("{e:?}")))?;
        Ok(Self {
            root: normalized,
            prefix,
        })
    }

    /// `$PORTER_IOX2_ROOT`, else [`DEFAULT_ROOT`].
    pub fn from_env() -> Result<Self, TopicsError> {
        Self::resolve(None)
    }

    /// `explicit` (a command-line or config value), else `$PORTER_IOX2_ROOT`, else
    /// [`DEFAULT_ROOT`]. Empty values count as absent.
    pub fn resolve(explicit: Option<&str>) -> Result<Self, TopicsError> {
        Self::resolve_or(explicit, None)
    }

    /// Like [`resolve`](Self::resolve), with the configuration file's `ipc.root` between the
    /// environment and [`DEFAULT_ROOT`]: an installed robot PC names its root once, in
    /// /etc/porter/porter.toml, and every service and an operator's `porter-status` find it.
    pub fn resolve_or(
        explicit: Option<&str>,
        configured: Option<&str>,
    ) -> Result<Self, TopicsError> {
        let env = std::env::var(ROOT_ENV).ok();
        let root = explicit
            .filter(|s| !s.is_empty())
            .or(env.as_deref().filter(|s| !s.is_empty()))
            .or(configured.filter(|s| !s.is_empty()))
            .unwrap_or(DEFAULT_ROOT);
        Self::with_root(root)
    }

    /// The root directory, with a trailing `/`.
    pub fn root(&self) -> &str {
        &self.root
    }

    /// The shared-memory / file name prefix derived from the root (`iox2_pt<hash>_`).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The iceoryx2 config file that points iceoryx2's own tools (`iox2 node list`,
    /// `iox2 service list`, `iox2 service hz`, ...) at this root: `[global]` root path and
    /// prefix, every other setting iceoryx2's default, so that it loads to exactly
    /// [`IpcConfig::iceoryx2`] (tested with iceoryx2's own loader). iox2 reads
    /// `config/iceoryx2.toml` under its working directory, else
    /// `~/.config/iceoryx2/iceoryx2.toml`, else `/etc/iceoryx2/iceoryx2.toml`; the first, in a
    /// directory of porter's own, changes nothing for any other iceoryx2 user
    /// (`porter-status iox2-config`, docs/topics.md).
    pub fn iceoryx2_toml(&self) -> String {
        format!(
            "# iceoryx2's config for porter's iceoryx2 root {root} (porter-status iox2-config).\n\
             # iox2 reads it as config/iceoryx2.toml under its working directory; every setting\n\
             # not here is iceoryx2's default, as in porter's processes.\n\
             [global]\n\
             root-path = {root_toml}\n\
             prefix = {prefix_toml}\n",
            root = self.root,
            root_toml = toml_string(&self.root),
            prefix_toml = toml_string(&self.prefix),
        )
    }

    /// The iceoryx2 config: defaults, with this root and prefix. Creates the root directory if
    /// it is missing. iceoryx2's own config files (`config/iceoryx2.toml`, `~/.config/...`,
    /// `/etc/iceoryx2/...`) are not read: the contract must not depend on the host.
    pub fn iceoryx2(&self) -> Result<Config, TopicsError> {
        let refuse = |reason: String| TopicsError::Root {
            root: self.root.clone(),
            reason,
        };
        std::fs::create_dir_all(&self.root)
            .map_err(|e| refuse(format!("cannot create the directory: {e}")))?;
        let mut config = Config::default();
        let root = Path::new(self.root.as_bytes()).map_err(|e| refuse(format!("{e:?}")))?;
        config.global.set_root_path(&root);
        config.global.prefix =
            FileName::new(self.prefix.as_bytes()).map_err(|e| refuse(format!("prefix: {e:?}")))?;
        Ok(config)
    }
}

/// `s` as a TOML basic string.
fn toml_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// `iox2_pt` + 8 hex digits of the FNV-1a hash of the root + `_`.
fn prefix_for(root: &str) -> String {
    let mut hash: u32 = 0x811c_9dc5;
    for b in root.bytes() {
        hash ^= u32::from(b);
        hash = hash.wrapping_mul(0x0100_0193);
    }
    format!("iox2_pt{hash:08x}_")
}

/// A private iceoryx2 root for one test: unique per process and call, under
/// `/tmp/porter-test/`, removed with its `/dev/shm` segments on drop. Pass [`ScratchRoot::env`]
/// to child processes so they join it.
#[derive(Debug)]
pub struct ScratchRoot {
    config: IpcConfig,
}

impl ScratchRoot {
    /// Base directory of all scratch roots.
    pub const BASE: &'static str = "/tmp/porter-test/";

    /// A fresh root `/tmp/porter-test/<tag>-<pid>-<n>/` (tag cut to 12 characters).
    pub fn new(tag: &str) -> Self {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let tag: String = tag
            .chars()
            .filter(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == '-')
            .take(12)
            .collect();
        let root = format!("{}{tag}-{}-{n}/", Self::BASE, std::process::id());
        let config = IpcConfig::with_root(&root).expect("scratch root paths are valid");
        let scratch = Self { config };
        scratch.remove_resources();
        scratch
    }

    /// The config of this root.
    pub fn config(&self) -> &IpcConfig {
        &self.config
    }

    /// `(PORTER_IOX2_ROOT, root)` for `Command::env`.
    pub fn env(&self) -> (&'static str, &str) {
        (ROOT_ENV, self.config.root())
    }

    fn remove_resources(&self) {
        let _ = std::fs::remove_dir_all(self.config.root());
        remove_shm_with_prefix(self.config.prefix());
    }
}

impl Drop for ScratchRoot {
    fn drop(&mut self) {
        self.remove_resources();
    }
}

/// Removes `/dev/shm/<prefix>*` (only ever called with a scratch root's unique prefix).
fn remove_shm_with_prefix(prefix: &str) {
    let Ok(dir) = std::fs::read_dir(StdPath::new("/dev/shm")) else {
        return;
    };
    for entry in dir.flatten() {
        if entry.file_name().to_string_lossy().starts_with(prefix) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn root_is_normalized_and_prefix_derived() {
        let a = IpcConfig::with_root("/tmp/a").unwrap();
        assert_eq!(a.root(), "/tmp/a/");
        assert_eq!(a, IpcConfig::with_root("/tmp/a/").unwrap());
        let b = IpcConfig::with_root("/tmp/b/").unwrap();
        assert_ne!(a.prefix(), b.prefix());
        assert!(a.prefix().starts_with("iox2_pt") && a.prefix().len() == 16);
        assert_ne!(a.prefix(), "iox2_", "never the host default prefix");
    }

    #[test]
    fn bad_roots_are_refused_with_the_reason() {
        for bad in [
            "relative/path",
            "/tmp/with space",
            &format!("/{}", "x".repeat(60)),
        ] {
            let e = IpcConfig::with_root(bad).unwrap_err().to_string();
            assert!(e.contains("iceoryx2 root path"), "{e}");
        }
    }

    #[test]
    fn resolve_prefers_explicit_then_env_then_default() {
        assert_eq!(
            IpcConfig::resolve(Some("/tmp/explicit")).unwrap().root(),
            "/tmp/explicit/"
        );
        // The environment is process-wide; only check the fallback when it is unset.
        if std::env::var(ROOT_ENV).is_err() {
            assert_eq!(IpcConfig::resolve(None).unwrap().root(), DEFAULT_ROOT);
            assert_eq!(IpcConfig::resolve(Some("")).unwrap().root(), DEFAULT_ROOT);
        }
    }

    #[test]
    fn the_iox2_config_file_loads_to_the_processes_config() {
        use iceoryx2::prelude::FilePath;
        let scratch = ScratchRoot::new("iox2cfg");
        let ipc = scratch.config();
        let file = format!("{}iceoryx2.toml", ipc.root());
        std::fs::create_dir_all(ipc.root()).unwrap();
        std::fs::write(&file, ipc.iceoryx2_toml()).unwrap();
        // iceoryx2's own loader, the one iox2 uses.
        let loaded = Config::from_file(&FilePath::new(file.as_bytes()).unwrap()).unwrap();
        assert_eq!(loaded, ipc.iceoryx2().unwrap());
        assert_ne!(loaded, Config::default());
        assert_eq!(toml_string(r#"/a"b\c/"#), r#""/a\"b\\c/""#);
    }

    #[test]
    fn iceoryx2_config_carries_root_and_prefix() {
        let scratch = ScratchRoot::new("cfg");
        let c = scratch.config().iceoryx2().unwrap();
        assert_eq!(c.global.root_path().to_string(), scratch.config().root());
        assert_eq!(c.global.prefix.to_string(), scratch.config().prefix());
        assert!(StdPath::new(scratch.config().root()).is_dir());
        let root = scratch.config().root().to_owned();
        drop(scratch);
        assert!(!StdPath::new(&root).exists());
    }
}
