//! `porter-sim drives` from the outside: exit codes and messages a test harness relies on.
//! (Running on a real vcan is the end-to-end tests' job; these need no CAN.)

use std::process::{Command, Output};

fn drives(args: &[&str]) -> Output {
    let cfg = porter_config::SHIPPED_CONFIG;
    Command::new(env!("CARGO_BIN_EXE_porter-sim"))
        .arg("--config")
        .arg(cfg)
        .arg("drives")
        .args(args)
        .env("RUST_LOG", "info")
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn bad_inject_spec_exits_2_naming_the_part() {
    let cases = [
        (vec!["--inject", "1:imu"], "expected AT:NODE:FAULT"),
        (
            vec!["--inject", "x:imu:tpdo-drop"],
            "AT \"x\": not a number of seconds",
        ),
        (
            vec!["--inject", "1:wheel:tpdo-drop"],
            "NODE \"wheel\": expected a node id",
        ),
        (
            vec!["--inject", "1:imu:explode"],
            "FAULT \"explode\": unknown fault",
        ),
        (
            vec!["--inject", "1:1:emcy=2310"],
            "FAULT \"emcy=2310\": the EMCY code is hexadecimal",
        ),
        // Parses, but node 9 is not on the configured bus.
        (
            vec!["--inject", "1:9:tpdo-drop"],
            "NODE \"9\": no simulated device has node id 9",
        ),
        (
            vec!["--duration", "0"],
            "--duration 0: must be a finite number of seconds > 0",
        ),
    ];
    for (args, want) in cases {
        let o = drives(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
        assert!(o.stdout.is_empty());
    }
    // clap's own usage errors are 2 as well.
    let o = drives(&["--duration", "soon"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

#[test]
fn missing_interface_exits_1_naming_it() {
    // On a host without SocketCAN the open fails as well: either way the message names it.
    let o = drives(&["--iface", "porter-nocan9", "--duration", "0.2"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("cannot open CAN interface \"porter-nocan9\""),
        "{}",
        stderr(&o)
    );
}
