//! `porter-status-peer NAME`: opens an iceoryx2 node NAME under `$PORTER_IOX2_ROOT`, prints
//! `ready pid <pid>` and sleeps in a WaitSet until SIGTERM / SIGINT. porter-status's tests
//! SIGKILL it to leave a dead node behind.

use std::io::Write;
use std::process::ExitCode;

use porter_topics::{CallbackProgression, IpcConfig, IpcNode, run, waitset};

fn main() -> ExitCode {
    let Some(name) = std::env::args().nth(1) else {
        eprintln!("usage: porter-status-peer NAME");
        return ExitCode::from(2);
    };
    let result = (|| {
        let ipc = IpcNode::open(&name, &IpcConfig::from_env()?)?;
        let ws = waitset()?;
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "ready pid {}", std::process::id());
        let _ = out.flush();
        drop(out);
        run(&ws, |_| CallbackProgression::Continue)?;
        drop(ipc);
        Ok::<_, porter_topics::TopicsError>(())
    })();
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("porter-status-peer: {e}");
            ExitCode::FAILURE
        }
    }
}
