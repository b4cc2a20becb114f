//! `porter-sim up`: the whole stack on a (v)can interface, a scenario played through it.

use std::time::Duration;

use anyhow::Context;
use porter_simrobot::scenario::{LiveScenario, MotionProfile};

use super::UsageError;
use super::live::run_live;

/// `porter-sim up`.
pub fn run_up(
    cfg: &porter_config::Config,
    config_path: &std::path::Path,
    ipc: &porter_topics::IpcConfig,
    iface: &str,
    scenario: Option<LiveScenario>,
    out: &std::path::Path,
    ready_timeout: Duration,
) -> anyhow::Result<()> {
    use porter_sim::up;
    if let Some(sc) = scenario {
        MotionProfile::live(cfg, sc).map_err(|e| UsageError(e.to_string()))?;
    }
    let generator = scenario.map_or("mpc", |s| s.generator().name());
    let log_dir = out.join("logs");
    std::fs::create_dir_all(&log_dir).with_context(|| format!("creating {}", log_dir.display()))?;
    let bin_dir = up::bin_dir()?;
    let config_path = std::fs::canonicalize(config_path)
        .with_context(|| format!("resolving {}", config_path.display()))?;
    let mut procs = Vec::new();
    let mut result = (|| -> anyhow::Result<()> {
        for spec in up::stack(iface, generator) {
            procs.push(up::spawn(
                &spec,
                &bin_dir,
                &config_path,
                ipc.root(),
                &log_dir,
            )?);
        }
        match scenario {
            Some(sc) => {
                std::thread::sleep(Duration::from_millis(300));
                up::check_alive(&mut procs)?;
                run_live(cfg, ipc, sc, out, ready_timeout)?;
                up::check_alive(&mut procs)
            }
            None => {
                println!("porter-sim up: the stack runs on {iface}; SIGINT / SIGTERM stops it");
                up::wait_for_signal(&mut procs)
            }
        }
    })();
    let stopped = up::stop_all(procs, Duration::from_secs(5));
    for s in &stopped {
        println!(
            "stopped {:<10} exit {:>4}  after {:>5.0} ms{}",
            s.name,
            s.code.map_or("sig".to_owned(), |c| c.to_string()),
            s.after.as_secs_f64() * 1e3,
            if s.killed {
                "  (SIGKILL: did not stop on SIGTERM)"
            } else {
                ""
            }
        );
    }
    let unclean: Vec<&str> = stopped
        .iter()
        .filter(|s| s.killed || s.code != Some(0))
        .map(|s| s.name)
        .collect();
    // Nodes, files under the root, /dev/shm segments: none after a clean stop.
    let left = porter_topics::leftover_resources(ipc)?;
    if left.is_empty() {
        println!("no iceoryx2 resources left under {}", ipc.root());
    } else {
        println!("iceoryx2 resources left under {}:", ipc.root());
        for l in &left {
            println!("  {l}");
        }
    }
    if result.is_ok() && !unclean.is_empty() {
        result = Err(anyhow::anyhow!(
            "not stopped cleanly: {} (see {})",
            unclean.join(", "),
            log_dir.display()
        ));
    }
    if result.is_ok() && !left.is_empty() {
        result = Err(anyhow::anyhow!("{} iceoryx2 resource(s) left", left.len()));
    }
    result
}
