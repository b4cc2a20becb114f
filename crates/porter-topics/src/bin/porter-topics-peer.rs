//! `porter-topics-peer`: a second process for porter-topics' multi-process tests and bench, and
//! a small diagnostic tool. The iceoryx2 root comes from `$PORTER_IOX2_ROOT` (see
//! `IpcConfig::from_env`).
//!
//! ```text
//! porter-topics-peer topics                      print the registry as the docs table
//! porter-topics-peer processes                   print the process table as the docs table
//! porter-topics-peer nodes                       list the iceoryx2 nodes under the root
//! porter-topics-peer cleanup                     remove the resources of dead nodes
//! porter-topics-peer publish [--count N] [--period-us P] [--wait-subscribers K] [--hold]
//!                                                publish N test sensor frames as node "canio"
//! porter-topics-peer wait [--in-thread] [--notification-only]
//!                                                sleep in a WaitSet until SIGTERM / SIGINT
//! porter-topics-peer echo --ping NAME --pong NAME
//!                                                republish every SensorFrame from NAME to NAME
//! ```
//!
//! Progress goes to stdout one line at a time ("ready", "published N", "exit: ..."), which the
//! tests wait for.

use std::io::Write;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use porter_topics::testing::sensor_frame_for;
use porter_topics::*;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match real_main(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("porter-topics-peer: {e}");
            ExitCode::FAILURE
        }
    }
}

fn say(line: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

fn flag(args: &[String], name: &str) -> bool {
    args.iter().any(|a| a == name)
}

fn value<'a>(args: &'a [String], name: &str) -> Option<&'a str> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
}

fn number(args: &[String], name: &str, default: u64) -> Result<u64, String> {
    match value(args, name) {
        None => Ok(default),
        Some(v) => v
            .parse()
            .map_err(|_| format!("{name}: not a number: {v:?}")),
    }
}

fn real_main(args: &[String]) -> Result<(), String> {
    let command = args.first().map(String::as_str).unwrap_or("help");
    let config = IpcConfig::from_env().map_err(|e| e.to_string())?;
    match command {
        "topics" => {
            print!("{}", registry::markdown_table());
            Ok(())
        }
        "processes" => {
            print!("{}", porter_topics::processes::markdown_table());
            Ok(())
        }
        "nodes" => {
            for n in list_nodes(&config).map_err(|e| e.to_string())? {
                println!(
                    "{:<12} {:<10} pid {:<8} {:?} {}",
                    n.name.as_deref().unwrap_or("?"),
                    n.executable.as_deref().unwrap_or("?"),
                    n.pid.map(|p| p.to_string()).unwrap_or_else(|| "?".into()),
                    n.liveness,
                    n.id
                );
            }
            Ok(())
        }
        "cleanup" => {
            let report = cleanup_dead_nodes(&config).map_err(|e| e.to_string())?;
            println!(
                "removed {} dead node(s), {} failed",
                report.removed.len(),
                report.failed.len()
            );
            Ok(())
        }
        "publish" => publish(&config, args).map_err(|e| e.to_string()),
        "wait" => wait(&config, args).map_err(|e| e.to_string()),
        "echo" => echo(&config, args),
        _ => Err(format!(
            "unknown command {command:?}; one of topics, processes, nodes, cleanup, publish, wait, echo"
        )),
    }
}

fn publish(config: &IpcConfig, args: &[String]) -> Result<(), TopicsError> {
    let count = number(args, "--count", 10).unwrap_or(10);
    let period = Duration::from_micros(number(args, "--period-us", 2000).unwrap_or(2000));
    let wait_subscribers = number(args, "--wait-subscribers", 0).unwrap_or(0) as usize;
    let ipc = IpcNode::open(process::CANIO, config)?;
    let publisher = ipc.publisher(SENSOR_FRAME)?;
    say(&format!("ready pid {}", std::process::id()));

    let give_up = Instant::now() + Duration::from_secs(20);
    while publisher.subscriber_count() < wait_subscribers {
        if Instant::now() > give_up || termination_requested().is_some() {
            say("exit: no subscriber");
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(1));
    }

    // Paced by a WaitSet interval, like canio's SYNC timer.
    let waitset = waitset()?;
    let tick = waitset
        .attach_interval(period)
        .map_err(|source| TopicsError::Attach {
            what: "interval",
            source,
        })?;
    let mut sent = 0u64;
    let mut failure = None;
    let exit = run(&waitset, |id| {
        if id.has_event_from(&tick) {
            sent += 1;
            if let Err(e) = publisher.publish(sensor_frame_for(sent)) {
                failure = Some(e);
                return CallbackProgression::Stop;
            }
            if sent == count {
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    })?;
    drop(tick);
    if let Some(e) = failure {
        return Err(e);
    }
    say(&format!("published {sent}"));
    if let Exit::Terminated { signal } = exit {
        say(&format!("exit: terminated signal {signal}"));
        return Ok(());
    }
    if flag(args, "--hold") {
        let exit = run(&waitset, |_| CallbackProgression::Continue)?;
        say(&format!("exit: {exit:?}"));
    }
    Ok(())
}

fn wait(config: &IpcConfig, args: &[String]) -> Result<(), TopicsError> {
    let notification_only = flag(args, "--notification-only");
    if flag(args, "--in-thread") {
        // The WaitSet in a worker, the main thread only joins: a process-directed signal lands
        // on the main thread, whose epoll is not the one waiting.
        let config = config.clone();
        return std::thread::spawn(move || wait_loop(&config, notification_only))
            .join()
            .expect("the waiting thread panicked");
    }
    wait_loop(config, notification_only)
}

fn wait_loop(config: &IpcConfig, notification_only: bool) -> Result<(), TopicsError> {
    let ipc = IpcNode::open("waiter", config)?;
    let frames = ipc.subscriber(SENSOR_FRAME)?;
    let waitset = waitset()?;
    let attach = frames.attach_error();
    let guard = if notification_only {
        waitset.attach_notification(&frames).map_err(attach)?
    } else {
        waitset
            .attach_deadline(&frames, Duration::from_millis(50))
            .map_err(attach)?
    };
    say(&format!("ready pid {}", std::process::id()));
    let mut missed = 0u64;
    let exit = run(&waitset, |id| {
        if id.has_event_from(&guard) {
            let _ = frames.latest();
        } else if id.has_missed_deadline(&guard) {
            missed += 1;
        }
        CallbackProgression::Continue
    })?;
    // Clean shutdown: detach, drop the ports, then the node.
    drop(guard);
    drop(frames);
    drop(ipc);
    match exit {
        Exit::Terminated { signal } => say(&format!(
            "exit: terminated signal {signal} after {missed} missed deadlines"
        )),
        Exit::Stopped => say("exit: stopped"),
    }
    Ok(())
}

fn echo(config: &IpcConfig, args: &[String]) -> Result<(), String> {
    let leak = |s: &str| -> &'static str { Box::leak(s.to_owned().into_boxed_str()) };
    let ping = leak(value(args, "--ping").ok_or("--ping NAME missing")?);
    let pong = leak(value(args, "--pong").ok_or("--pong NAME missing")?);
    let run_echo = || -> Result<(), TopicsError> {
        let node = IpcNode::open("echo", config)?;
        let input = open_subscriber(node.node(), SENSOR_FRAME.renamed(ping))?;
        let output = open_publisher(node.node(), SENSOR_FRAME.renamed(pong))?;
        let waitset = waitset()?;
        let guard = waitset
            .attach_notification(&input)
            .map_err(|source| TopicsError::Attach {
                what: "ping",
                source,
            })?;
        say("ready");
        let mut failure = None;
        run(&waitset, |id| {
            if id.has_event_from(&guard) {
                let result = input.drain(|frame| {
                    if failure.is_none()
                        && let Err(e) = output.publish(*frame)
                    {
                        failure = Some(e);
                    }
                });
                if let Err(e) = result {
                    failure = Some(e);
                }
                if failure.is_some() {
                    return CallbackProgression::Stop;
                }
            }
            CallbackProgression::Continue
        })?;
        match failure {
            Some(e) => Err(e),
            None => Ok(()),
        }
    };
    run_echo().map_err(|e| e.to_string())
}
