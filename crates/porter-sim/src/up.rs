//! `porter-sim up`: the development launcher. Starts the simulated robot and every porter
//! process on a (v)can interface, optionally plays a scenario through them (this process is then
//! the motion source and the recorder, [`crate::live`]), and stops them all cleanly: SIGTERM in
//! reverse start order, each reaped (SIGKILL after a grace period, reported), then checks that no
//! iceoryx2 node is left under the root.
//!
//! The binaries are the ones next to this executable (one `cargo build` builds them all); each
//! gets the same `--config`, the interface, and `PORTER_IOX2_ROOT`; its stderr goes to
//! `<log-dir>/<name>.log`.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use porter_topics::{
    CallbackProgression, PROCESSES, ROOT_ENV, process, run as run_waitset, waitset,
};

/// One process of the stack.
#[derive(Debug, Clone)]
pub struct ProcSpec {
    /// Log name (`sim`, `canio`, ...).
    pub name: &'static str,
    pub binary: &'static str,
    pub args: Vec<String>,
}

/// The stack: the process table's `in_stack` processes (`porter_topics::PROCESSES`), in its
/// order (the robot, then the bus, then the chain downstream; any order works — every process
/// waits for its inputs — and a test checks it), each with its table command, plus the
/// interface (the simulated robot, canio) and the generator (the MPC).
pub fn stack(iface: &str, generator: &str) -> Vec<ProcSpec> {
    PROCESSES
        .iter()
        .filter(|p| p.in_stack)
        .map(|p| {
            let command = p.command.expect("a stack process names its program");
            let mut args: Vec<String> = command[1..].iter().map(|a| (*a).to_owned()).collect();
            let extra: &[&str] = match p.name {
                process::SIM | process::CANIO => &["--iface", iface],
                process::MPC => &["--generator", generator],
                _ => &[],
            };
            args.extend(extra.iter().map(|a| (*a).to_owned()));
            ProcSpec {
                name: p.name,
                binary: command[0],
                args,
            }
        })
        .collect()
}

/// A started process.
pub struct Running {
    pub spec: ProcSpec,
    pub child: Child,
    pub log: PathBuf,
}

/// How a process ended.
#[derive(Debug, Clone)]
pub struct Stopped {
    pub name: &'static str,
    /// Exit code (None: killed by a signal).
    pub code: Option<i32>,
    /// Needed SIGKILL after the grace period.
    pub killed: bool,
    pub after: Duration,
}

/// Where the sibling binaries live: the directory of this executable.
pub fn bin_dir() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating porter-sim")?;
    Ok(exe
        .parent()
        .context("porter-sim has no parent directory")?
        .to_owned())
}

/// Starts one process.
pub fn spawn(
    spec: &ProcSpec,
    bin_dir: &Path,
    config: &Path,
    root: &str,
    log_dir: &Path,
) -> anyhow::Result<Running> {
    let path = bin_dir.join(spec.binary);
    anyhow::ensure!(
        path.exists(),
        "{} not found (build the workspace: cargo build --release --workspace)",
        path.display()
    );
    let log = log_dir.join(format!("{}.log", spec.name));
    let file = File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    let mut cmd = Command::new(&path);
    cmd.arg("--config").arg(config).args(&spec.args);
    let child = cmd
        .env(ROOT_ENV, root)
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file)
        .spawn()
        .with_context(|| format!("starting {}", path.display()))?;
    tracing::info!(name = spec.name, pid = child.id(), log = %log.display(), "started");
    Ok(Running {
        spec: spec.clone(),
        child,
        log,
    })
}

/// SIGTERM to every process in reverse order, each reaped; SIGKILL after `grace`.
pub fn stop_all(mut procs: Vec<Running>, grace: Duration) -> Vec<Stopped> {
    let mut out = Vec::new();
    while let Some(mut p) = procs.pop() {
        let t0 = Instant::now();
        let pid = p.child.id() as libc::pid_t;
        // SAFETY: kill(2) on the PID of a child this process started and has not reaped.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
        let mut killed = false;
        let status = loop {
            match p.child.try_wait() {
                Ok(Some(s)) => break Some(s),
                Ok(None) if t0.elapsed() > grace && !killed => {
                    let _ = p.child.kill();
                    killed = true;
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(10)),
                Err(_) => break None,
            }
        };
        let code = status.and_then(|s| s.code());
        tracing::info!(name = p.spec.name, ?code, killed, "stopped");
        out.push(Stopped {
            name: p.spec.name,
            code,
            killed,
            after: t0.elapsed(),
        });
    }
    out
}

/// Waits for SIGTERM / SIGINT (no scenario: the stack runs until then), watching the children:
/// one that exits on its own ends the wait with an error.
pub fn wait_for_signal(procs: &mut [Running]) -> anyhow::Result<()> {
    let ws = waitset()?;
    let tick = ws
        .attach_interval(Duration::from_millis(200))
        .map_err(|source| porter_topics::TopicsError::Attach {
            what: "the launcher interval",
            source,
        })?;
    let mut died: Option<String> = None;
    run_waitset(&ws, |id| {
        if id.has_event_from(&tick) {
            for p in procs.iter_mut() {
                if let Ok(Some(s)) = p.child.try_wait() {
                    died = Some(format!(
                        "{} exited on its own ({s}); see {}",
                        p.spec.name,
                        p.log.display()
                    ));
                    return CallbackProgression::Stop;
                }
            }
        }
        CallbackProgression::Continue
    })?;
    match died {
        Some(d) => anyhow::bail!(d),
        None => Ok(()),
    }
}

/// Any child that already exited (a start-up failure), as an error naming its log.
pub fn check_alive(procs: &mut [Running]) -> anyhow::Result<()> {
    for p in procs.iter_mut() {
        if let Some(s) = p.child.try_wait()? {
            let tail = std::fs::read_to_string(&p.log).unwrap_or_default();
            let tail: Vec<&str> = tail.lines().rev().take(5).collect();
            anyhow::bail!(
                "{} exited during the run ({s}); last lines of {}:\n{}",
                p.spec.name,
                p.log.display(),
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            );
        }
    }
    Ok(())
}
