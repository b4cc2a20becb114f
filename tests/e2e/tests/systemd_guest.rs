//! porter installed and run under real systemd (PID 1), with the simulated robot on vcan: the
//! Debian package, `porter.target`, READY ordering, restart after `kill -9`, systemd's
//! watchdog killing a stopped process, `porter-status` as root and as the service user, the
//! journal, and a clean stop with nothing left behind.
//!
//! Runs only in the throwaway guest of `tests/systemd/run` (tests/vm/with-systemd boots it with
//! systemd as PID 1 and passes `PORTER_DEBS`): it installs packages and starts services, which
//! must never happen on the host.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use porter_e2e::{GUEST_RATES, with_overrides, without_realtime};
use porter_topics::monotonic_ns;
use serde_json::Value;

const UNITS: [&str; 5] = [
    "porter-watchdog",
    "porter-canio",
    "porter-estimator",
    "porter-mpc",
    "porter-control",
];
/// On top of the suite's TEST_TIMEOUTS: here every log line also goes through journald, in an
/// emulated guest, and stalls of 1.5 s were seen (a process restart is a burst of work there;
/// a lost heartbeat latches canio's quick stop, a stale estimate is an EMERGENCY). What is
/// tested here is systemd's handling, not the reaction times (tests/e2e/tests/vcan_faults.rs
/// measures those).
const GUEST_STALLS: [(&str, &str); 8] = [
    ("node_heartbeat_timeout_ms", "3000"),
    ("drive_heartbeat_consumer_ms", "2500"),
    ("drive_rpdo_timeout_ms", "2000"),
    ("command_stale_cycles", "750"),
    ("tpdo_missing_cycles", "600"),
    ("estimate_stale_periods", "750.0"),
    ("deadline_floor", "3.0"),
    ("imu_lost_after", "3.0"),
];
const INSTALLED: &str = "/etc/porter/porter.toml";
/// `WatchdogSec=` of the units (systemd/porter-*.service).
const WATCHDOG_SEC: f64 = 2.0;

/// [`without_realtime`] for every process but canio, whose `[realtime.canio]` table is kept.
fn without_realtime_except_canio(text: &str) -> String {
    let table = |t: &str| {
        let start = t.find("\n[realtime.canio]").expect("[realtime.canio]") + 1;
        let end = t[start + 1..]
            .find("\n[")
            .map_or(t.len(), |i| start + 1 + i);
        (start, end)
    };
    let (s0, e0) = table(text);
    let stripped = without_realtime(text);
    let (s1, e1) = table(&stripped);
    format!("{}{}{}", &stripped[..s1], &text[s0..e0], &stripped[e1..])
}

fn run(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(args[0])
        .args(&args[1..])
        .output()
        .unwrap_or_else(|e| panic!("{args:?}: {e}"));
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn ok(args: &[&str]) -> String {
    let (code, out, err) = run(args);
    assert_eq!(
        code, 0,
        "{args:?} exited {code}\nstdout:\n{out}\nstderr:\n{err}"
    );
    out
}

/// `systemctl show -p …` as a map.
fn show(unit: &str, props: &[&str]) -> HashMap<String, String> {
    let out = ok(&["systemctl", "show", unit, "-p", &props.join(",")]);
    out.lines()
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.to_owned(), v.to_owned()))
        .collect()
}

fn prop(unit: &str, p: &str) -> String {
    show(unit, &[p]).remove(p).unwrap_or_default()
}

/// This boot's journal entries of a unit (its processes' and systemd's about it). porter's
/// own fields arrive with tracing-journald's `F_` prefix (`to` → `F_TO`).
fn journal(unit: &str) -> Vec<Value> {
    let out = ok(&[
        "journalctl",
        "-b",
        "-o",
        "json",
        "--no-pager",
        // The newest entries only: reading the whole boot's journal at every poll loaded the
        // emulated guest enough to make the simulated robot fall.
        "-n",
        "400",
        "--output-fields=MESSAGE,_PID,UNIT,_SYSTEMD_UNIT,JOB_TYPE,JOB_RESULT,__MONOTONIC_TIMESTAMP,TARGET,F_POLICY,F_PRIORITY,F_TO,F_FROM,F_REASON,F_TEXT,F_STATUS",
        &format!("_SYSTEMD_UNIT={unit}.service"),
        "+",
        &format!("UNIT={unit}.service"),
    ]);
    out.lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn field<'a>(e: &'a Value, k: &str) -> &'a str {
    e.get(k).and_then(Value::as_str).unwrap_or("")
}

/// Monotonic time of a journal entry [s].
fn mono_s(e: &Value) -> f64 {
    field(e, "__MONOTONIC_TIMESTAMP")
        .parse::<f64>()
        .unwrap_or(f64::NAN)
        / 1e6
}

fn now_s() -> f64 {
    monotonic_ns() as f64 / 1e9
}

fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let t0 = Instant::now();
    loop {
        if let Some(x) = f() {
            return Some(x);
        }
        if t0.elapsed() > timeout {
            return None;
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// `porter-status --json` (as `user`, or root): the snapshot.
fn status_json(as_porter: bool) -> Value {
    let mut args = vec![];
    if as_porter {
        args.extend([
            "setpriv",
            "--reuid=porter",
            "--regid=porter",
            "--clear-groups",
        ]);
    }
    // --config: this test runs in the checkout, whose config/porter.toml porter-status would
    // find first; an operator's shell on the robot finds /etc/porter/porter.toml by default.
    args.extend([
        "porter-status",
        "--config",
        INSTALLED,
        "--json",
        "--window",
        "1",
    ]);
    serde_json::from_str(&ok(&args)).expect("porter-status --json prints JSON")
}

/// The first word of porter-watchdog's STATUS= line: its safety level.
fn watchdog_level() -> String {
    prop("porter-watchdog", "StatusText")
        .split_whitespace()
        .next()
        .unwrap_or("")
        .to_owned()
}

fn safety_level(s: &Value) -> String {
    s["values"]["safety"]["level"]
        .as_str()
        .unwrap_or("none")
        .to_owned()
}

/// The "safety level" transitions to `to` logged after `since_s` by any watchdog process but
/// `not_pid`, with their times. journald stamps an entry when it reads it, so the previous
/// start's watchdog's last transitions (at its stop) can carry a later time than the stop.
fn transitions_to(to: &str, since_s: f64, not_pid: &str) -> Vec<f64> {
    journal("porter-watchdog")
        .iter()
        .filter(|e| {
            field(e, "MESSAGE") == "safety level"
                && field(e, "F_TO") == to
                && field(e, "_PID") != not_pid
        })
        .map(mono_s)
        .filter(|&t| t > since_s)
        .collect()
}

/// Every safety-level transition the watchdog logged after `since_s`: (time after, watchdog
/// PID, from, to, reason).
fn all_transitions(since_s: f64) -> Vec<(String, String, String, String, String)> {
    journal("porter-watchdog")
        .iter()
        .filter(|e| field(e, "MESSAGE") == "safety level" && mono_s(e) > since_s)
        .map(|e| {
            (
                format!("{:+.2} s", mono_s(e) - since_s),
                format!("pid {}", field(e, "_PID")),
                field(e, "F_FROM").to_owned(),
                field(e, "F_TO").to_owned(),
                field(e, "F_TEXT").to_owned(),
            )
        })
        .collect()
}

/// What a person would look at: every unit's state and STATUS= line, the status CLI's table,
/// the journal's tail.
fn dump_state() -> String {
    let mut s = String::new();
    for u in UNITS
        .iter()
        .chain(&["porter-can", "porter-sim-drives", "porter-sim-motion"])
    {
        s += &format!(
            "{u}: {:?}\n",
            show(
                u,
                &[
                    "ActiveState",
                    "SubState",
                    "NRestarts",
                    "Result",
                    "StatusText"
                ]
            )
        );
    }
    let (_, st, _) = run(&["porter-status", "--config", INSTALLED, "--window", "1"]);
    s += &st;
    let (_, ps, _) = run(&["ps", "-eo", "pid,pcpu,cputime,comm", "--sort=-pcpu"]);
    s += &ps.lines().take(15).collect::<Vec<_>>().join("\n");
    s += "\n";
    // The journal's last 80 lines of porter's units but canio's once-a-second SYNC-overrun
    // line, which in the emulated guest fills any fixed-size tail and hides what happened.
    let (_, j, _) = run(&[
        "journalctl",
        "-b",
        "--no-pager",
        "-o",
        "short-monotonic",
        "-u",
        "porter*",
    ]);
    let lines: Vec<&str> = j.lines().filter(|l| !l.contains("SYNC overrun")).collect();
    let overruns = j.lines().count() - lines.len();
    s += &format!("journal (without {overruns} SYNC-overrun lines), last 80:\n");
    s + &lines[lines.len().saturating_sub(80)..].join("\n")
}

#[test]
#[ignore = "needs systemd as PID 1 in a throwaway guest: run through tests/systemd/run"]
fn porter_under_systemd() {
    let init = std::fs::read_to_string("/proc/1/comm").unwrap_or_default();
    assert_eq!(
        init.trim(),
        "systemd",
        "PID 1 must be systemd (tests/systemd/run)"
    );
    let debs: Vec<String> = std::env::var("PORTER_DEBS")
        .expect("PORTER_DEBS: the package revisions to install, oldest first")
        .split_whitespace()
        .map(str::to_owned)
        .collect();
    assert_eq!(debs.len(), 2, "two revisions: install, then upgrade");

    // --- Install: the user, the runtime directory, the config, the units. ---
    let t0 = Instant::now();
    ok(&["dpkg", "-i", &debs[0]]);
    println!("measured: dpkg -i took {:.1} s", t0.elapsed().as_secs_f64());
    let id = ok(&["id", "porter"]);
    assert!(id.contains("(porter)"), "{id}");
    let (code, stat, _) = run(&["stat", "-c", "%U:%G %a", "/run/porter/iox2"]);
    assert_eq!((code, stat.trim()), (0, "porter:porter 750"));
    let installed = std::fs::read_to_string("/etc/porter/porter.toml").unwrap();
    assert!(
        installed.contains("root = \"/run/porter/iox2/\""),
        "the installed ipc.root"
    );
    assert_eq!(prop("porter.target", "LoadState"), "loaded");
    assert_eq!(
        prop("porter.target", "UnitFileState"),
        "disabled",
        "installing does not enable the robot's controller"
    );

    // systemd-analyze verify, here where the binaries are installed.
    let mut verify = vec!["systemd-analyze", "verify"];
    let units: Vec<String> = std::fs::read_dir("/usr/lib/systemd/system")
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path().display().to_string())
        .filter(|p| p.contains("/porter"))
        .collect();
    assert_eq!(units.len(), 10, "{units:?}");
    verify.extend(units.iter().map(String::as_str));
    let (code, out, err) = run(&verify);
    assert_eq!(code, 0, "systemd-analyze verify:\n{out}{err}");
    assert!(
        !err.contains("porter"),
        "systemd-analyze verify warns about porter's units:\n{err}"
    );
    println!(
        "measured: systemd-analyze verify of {} units: clean",
        units.len()
    );

    // The operator edits the config: the simulated robot on vcan0 with the suite's timing for
    // the emulated guest; a vcan is created by porter-can.service.
    let mut edits: Vec<(&str, &str)> = GUEST_RATES.to_vec();
    edits.extend(GUEST_STALLS);
    edits.push(("interface", "\"vcan0\""));
    // The shipped adaptive payload design. This guest's speed is the host's load: on a slow
    // host the stack ran at 57-78 % of its rates, SYNC intervals 1-38 ms for 4, and the
    // identification wiggle, never informing an identifier held by those steps, repeated
    // every 4 s on a roll loop at its torque limit (every standing failure measured came
    // during it: |q_y| 0.098 and 0.22 m, one fall). The estimator now reports the estimate
    // held for 1 s after an irregular step, and the MPC starts no wiggle on it
    // (docs/payload.md).
    // Real-time priorities for the whole stack starve an emulated guest's SCHED_OTHER side
    // (systemd, journald, the simulated drives, this test): as in the rest of the suite they
    // are off, except canio's, which shows the units grant SCHED_FIFO without capabilities.
    let edited = without_realtime_except_canio(&with_overrides(&installed, &edits));
    std::fs::write("/etc/porter/porter.toml", &edited).unwrap();
    let env = std::fs::read_to_string("/etc/porter/environment").unwrap();
    std::fs::write(
        "/etc/porter/environment",
        env.replace("PORTER_CAN_CREATE_VCAN=no", "PORTER_CAN_CREATE_VCAN=yes"),
    )
    .unwrap();

    // --- Upgrade: the edited conffiles are kept. ---
    ok(&["dpkg", "-i", &debs[1]]);
    assert_eq!(
        std::fs::read_to_string("/etc/porter/porter.toml").unwrap(),
        edited,
        "an upgrade keeps the edited /etc/porter/porter.toml"
    );
    assert!(
        std::fs::read_to_string("/etc/porter/environment")
            .unwrap()
            .contains("PORTER_CAN_CREATE_VCAN=yes")
    );
    let version = ok(&["dpkg-query", "-W", "-f=${Version}", "porter"]);
    assert!(version.ends_with("-2"), "upgraded to {version}");

    // --- Start the simulated robot and porter.target. ---
    let start_s = now_s();
    let t0 = Instant::now();
    let (code, out, err) = run(&["systemctl", "start", "porter-sim.target", "porter.target"]);
    let start_took = t0.elapsed().as_secs_f64();
    assert_eq!(code, 0, "systemctl start:\n{out}{err}\n{}", dump_state());
    println!(
        "measured: systemctl start porter-sim.target porter.target returned after {start_took:.1} s"
    );
    for u in UNITS {
        let s = show(u, &["ActiveState", "SubState", "Type"]);
        assert_eq!(
            (
                s["ActiveState"].as_str(),
                s["SubState"].as_str(),
                s["Type"].as_str()
            ),
            ("active", "running", "notify"),
            "{u}\n{}",
            dump_state()
        );
    }
    // READY=1 before active: each process logs "telling systemd READY" just before sending it,
    // and systemd logs the start job done only after it.
    for u in UNITS {
        let j = journal(u);
        let ready = j
            .iter()
            .find(|e| field(e, "MESSAGE") == "telling systemd READY" && mono_s(e) > start_s)
            .unwrap_or_else(|| panic!("{u} never logged READY\n{}", dump_state()));
        let started = j
            .iter()
            .find(|e| {
                field(e, "JOB_TYPE") == "start"
                    && field(e, "JOB_RESULT") == "done"
                    && mono_s(e) > start_s
            })
            .unwrap_or_else(|| panic!("no start job of {u} in the journal"));
        println!(
            "measured: {u}: READY {:.2} s after `systemctl start`, active {:.0} ms after READY ({})",
            mono_s(ready) - start_s,
            (mono_s(started) - mono_s(ready)) * 1e3,
            field(ready, "F_STATUS")
        );
        assert!(mono_s(started) >= mono_s(ready), "{u} active before READY");
        // Logs reach journald as structured entries (tracing-journald), not text on stderr.
        assert!(
            j.iter().any(|e| field(e, "TARGET").starts_with("porter_")),
            "{u}: no structured journal entry"
        );
    }
    // Real-time scheduling as configured, granted without capabilities (LimitRTPRIO=).
    let sched = journal("porter-canio")
        .into_iter()
        .find(|e| field(e, "MESSAGE") == "scheduling")
        .expect("canio logs its scheduling");
    println!(
        "measured: canio scheduling policy {} priority {}",
        field(&sched, "F_POLICY"),
        field(&sched, "F_PRIORITY")
    );
    assert_eq!(field(&sched, "F_POLICY"), "Fifo");
    // porter-can-up raised the kernel's softirq threads above the stack (docs/deployment.md):
    // policy and rt_priority are fields 41 and 40 of /proc/<pid>/stat (SCHED_FIFO = 1).
    let (_, pids, _) = run(&["pgrep", "^ksoftirqd/"]);
    let mut softirq = Vec::new();
    for pid in pids.split_whitespace() {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
        let after_comm = &stat[stat.rfind(')').unwrap() + 2..];
        let f: Vec<&str> = after_comm.split_whitespace().collect();
        // after_comm starts at field 3 (state).
        softirq.push((pid.to_owned(), f[40 - 3].to_owned(), f[41 - 3].to_owned()));
    }
    println!("measured: ksoftirqd (pid, rt_priority, policy): {softirq:?}");
    assert!(!softirq.is_empty(), "no ksoftirqd thread found");
    assert!(
        softirq
            .iter()
            .all(|(_, prio, policy)| prio == "95" && policy == "1"),
        "ksoftirqd not at SCHED_FIFO 95: {softirq:?}"
    );

    // The shipped units ran the whole stack to READY above, seccomp filter included. Under
    // TCG emulation that filter costs so much per system call that the stack runs at ~60 % of
    // its rate and the simulated robot falls (seen in every run with it, never without); on
    // the robot PC it costs nanoseconds. From here on, the filter is reset by a drop-in of
    // this guest's own, documented in docs/deployment.md. The core dump of the process systemd's
    // watchdog aborts (below) is switched off the same way.
    // The watchdog of this first start: its last transitions (at its stop, when the others
    // stop first) are not this test's below.
    let previous_watchdog_pid = prop("porter-watchdog", "MainPID");
    ok(&["systemctl", "stop", "porter.target", "porter-sim.target"]);
    std::fs::create_dir_all("/etc/systemd/system/porter-.service.d").unwrap();
    std::fs::write(
        "/etc/systemd/system/porter-.service.d/50-emulated-guest.conf",
        "# tests/e2e/tests/systemd_guest.rs: seccomp is too slow under emulation, and so is\n\
         # systemd-coredump compressing the MPC's core after the watchdog's SIGABRT (it took\n\
         # 10 s of the guest's CPU and the robot fell meanwhile).\n\
         [Service]\nSystemCallFilter=\nLimitCORE=0\n",
    )
    .unwrap();
    ok(&["systemctl", "daemon-reload"]);
    // canio's SCHED_FIFO was granted above; from here on every process runs at the normal
    // scheduler, as in the rest of the suite (real-time priorities starve this guest's
    // SCHED_OTHER side: systemd, journald, the simulated drives, this test).
    std::fs::write("/etc/porter/porter.toml", without_realtime(&edited)).unwrap();
    let start_s = now_s();
    ok(&["systemctl", "start", "porter-sim.target", "porter.target"]);

    // --- The robot balances: OK, a valid estimate, the ZMP well inside its bound. ---
    // Polled through the watchdog's STATUS= line (systemctl show: cheap), not porter-status,
    // whose start and 1 s sampling window load the emulated guest.
    wait_for(Duration::from_secs(60), || {
        (watchdog_level() == "ok").then_some(())
    })
    .unwrap_or_else(|| panic!("never OK: {:?}\n{}", all_transitions(start_s), dump_state()));
    let ok_at = now_s();
    println!(
        "measured: safety level OK {:.1} s after `systemctl start`",
        ok_at - start_s
    );
    let earlier: Vec<_> = all_transitions(start_s)
        .into_iter()
        .filter(|t| t.1 == format!("pid {previous_watchdog_pid}"))
        .collect();
    println!(
        "measured: transitions of the previous watchdog (pid {previous_watchdog_pid}) stamped after this start: {earlier:?}"
    );
    std::thread::sleep(Duration::from_secs(3));
    let s = status_json(false);
    // The cause first: CI shows a failure's first and last lines only, and the whole JSON
    // (processes, topics) would push the safety section out of them.
    assert_eq!(
        safety_level(&s),
        "ok",
        "safety {:#}\ntransitions since the start: {:?}\n{}",
        s["values"]["safety"],
        all_transitions(start_s),
        dump_state()
    );
    let v = &s["values"];
    assert_eq!(v["estimate_valid"], Value::Bool(true), "{v:#}");
    let q_y = v["q_y"].as_f64().unwrap();
    let q_y_max = v["q_y_max"].as_f64().unwrap();
    assert!(
        q_y.abs() < 0.5 * q_y_max,
        "standing still, |q_y| {q_y} m; payload {:#}\nmpc {:#}",
        v["payload"],
        v["mpc"]
    );
    let drives = v["canio"]["drives"].as_array().unwrap();
    for d in &drives[..3] {
        assert!(
            d["cia402"]
                .as_str()
                .unwrap()
                .to_lowercase()
                .contains("enabled"),
            "{d:#}"
        );
    }
    assert!(
        transitions_to("emergency", start_s, &previous_watchdog_pid).is_empty(),
        "no EMERGENCY while standing: {:?}\n{}",
        all_transitions(start_s),
        dump_state()
    );
    println!("measured: standing: q_y {:+.4} m (bound {q_y_max} m)", q_y);
    // What the adaptive design did here: the held status (irregular SYNC steps) keeps the
    // wiggle off; printed for the reader, the standing bound above is the check.
    println!(
        "measured: standing: payload {}, wiggle on: {}",
        v["payload"], v["mpc"]["excitation"]
    );

    // The package's iceoryx2 config for iceoryx2's own tools names the installed root: what
    // `porter-status iox2-config` prints on the robot for /etc/porter/porter.toml.
    let shipped_iox2 = std::fs::read_to_string("/usr/share/porter/iox2/config/iceoryx2.toml")
        .expect("the package installs /usr/share/porter/iox2/config/iceoryx2.toml");
    assert_eq!(
        shipped_iox2,
        ok(&["porter-status", "--config", INSTALLED, "iox2-config"]),
        "the packaged iox2 config is the installed root's"
    );
    assert!(
        shipped_iox2.contains("root-path = \"/run/porter/iox2/\""),
        "{shipped_iox2}"
    );

    // The EDS of the emulated devices, as the checkout has them.
    for f in ["porter-drive.eds", "porter-imu.eds"] {
        let installed = std::fs::read_to_string(format!("/usr/share/porter/eds/{f}"))
            .unwrap_or_else(|e| panic!("/usr/share/porter/eds/{f}: {e}"));
        let checkout = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../config/eds/{f}")),
        )
        .unwrap();
        assert_eq!(installed, checkout, "/usr/share/porter/eds/{f}");
    }

    // porter-status as the service user, too (root above switched to it).
    let as_porter = status_json(true);
    let alive: Vec<&str> = as_porter["processes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["state"] == "alive")
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    for p in [
        "canio",
        "estimator",
        "mpc",
        "control",
        "watchdog",
        "sim",
        "motion",
    ] {
        assert!(
            alive.contains(&p),
            "{p} alive as seen by the porter user: {alive:?}"
        );
    }

    // --- kill -9 of the MPC: systemd restarts it, the watchdog reports DEGRADED then OK. ---
    let pid = prop("porter-mpc", "MainPID");
    let restarts_before: u32 = prop("porter-mpc", "NRestarts").parse().unwrap();
    let kill_s = now_s();
    ok(&["kill", "-9", &pid]);
    let restarted = wait_for(Duration::from_secs(30), || {
        let s = show("porter-mpc", &["NRestarts", "ActiveState", "MainPID"]);
        (s["NRestarts"].parse::<u32>().unwrap_or(0) > restarts_before
            && s["ActiveState"] == "active"
            && s["MainPID"] != pid)
            .then(now_s)
    })
    .unwrap_or_else(|| panic!("the MPC was not restarted\n{}", dump_state()));
    let degraded = wait_for(Duration::from_secs(10), || {
        transitions_to("degraded", kill_s, &previous_watchdog_pid)
            .first()
            .copied()
    })
    .unwrap_or_else(|| {
        panic!(
            "no DEGRADED after the MPC's kill; transitions since the start: {:?}\n{}",
            all_transitions(start_s),
            dump_state()
        )
    });
    let ok_again = wait_for(Duration::from_secs(30), || {
        transitions_to("ok", degraded, &previous_watchdog_pid)
            .first()
            .copied()
    })
    .unwrap_or_else(|| panic!("not OK again after the MPC's restart\n{}", dump_state()));
    println!(
        "measured: kill -9 mpc: DEGRADED after {:.0} ms, active again (NRestarts {}) after {:.2} s, OK after {:.2} s",
        (degraded - kill_s) * 1e3,
        prop("porter-mpc", "NRestarts"),
        restarted - kill_s,
        ok_again - kill_s
    );
    assert!(
        transitions_to("emergency", start_s, &previous_watchdog_pid).is_empty(),
        "the MPC's death is not an emergency: {:?}",
        all_transitions(start_s)
    );

    // --- SIGSTOP: systemd's watchdog kills the process WatchdogSec after its last ping. ---
    let victim = "porter-mpc";
    let pid = prop(victim, "MainPID");
    let restarts_before: u32 = prop(victim, "NRestarts").parse().unwrap();
    let stop_s = now_s();
    ok(&["kill", "-STOP", &pid]);
    let killed = wait_for(Duration::from_secs(20), || {
        journal(victim)
            .iter()
            .find(|e| field(e, "MESSAGE").contains("Watchdog timeout") && mono_s(e) > stop_s)
            .map(mono_s)
    })
    .unwrap_or_else(|| panic!("systemd's watchdog never fired\n{}", dump_state()));
    let back = wait_for(Duration::from_secs(30), || {
        let s = show(victim, &["NRestarts", "ActiveState", "MainPID"]);
        (s["NRestarts"].parse::<u32>().unwrap_or(0) > restarts_before
            && s["ActiveState"] == "active"
            && s["MainPID"] != pid)
            .then(now_s)
    })
    .unwrap_or_else(|| panic!("not restarted after the watchdog kill\n{}", dump_state()));
    let react = killed - stop_s;
    println!(
        "measured: SIGSTOP {victim}: killed by systemd's watchdog {react:.2} s later (WatchdogSec {WATCHDOG_SEC} s, pings every {:.1} s), active again after {:.2} s",
        WATCHDOG_SEC / 4.0,
        back - stop_s
    );
    // The last ping came at most a ping period before SIGSTOP; systemd fires WatchdogSec after it.
    assert!(
        (WATCHDOG_SEC - WATCHDOG_SEC / 4.0 - 0.05..=WATCHDOG_SEC + 1.0).contains(&react),
        "watchdog kill {react:.2} s after SIGSTOP"
    );
    wait_for(Duration::from_secs(30), || {
        (watchdog_level() == "ok").then_some(())
    })
    .unwrap_or_else(|| panic!("not OK after the watchdog restart\n{}", dump_state()));

    // --- Clean stop: every unit inactive, exit 0, nothing left in the iceoryx2 root or /dev/shm. ---
    let t0 = Instant::now();
    ok(&["systemctl", "stop", "porter.target", "porter-sim.target"]);
    // The units PartOf= the target stop in its transaction, the watchdog last (it is ordered
    // before the others); `systemctl stop` can return before the last one is down.
    let all_down = wait_for(Duration::from_secs(10), || {
        UNITS
            .iter()
            .all(|u| prop(u, "ActiveState") == "inactive")
            .then(|| t0.elapsed().as_secs_f64())
    })
    .unwrap_or_else(|| panic!("not all stopped after 10 s\n{}", dump_state()));
    println!("measured: systemctl stop: every unit inactive after {all_down:.2} s");
    for u in UNITS {
        let s = show(u, &["ActiveState", "Result", "ExecMainStatus"]);
        assert_eq!(
            (
                s["ActiveState"].as_str(),
                s["Result"].as_str(),
                s["ExecMainStatus"].as_str()
            ),
            ("inactive", "success", "0"),
            "{u} did not stop cleanly\n{}",
            dump_state()
        );
    }
    let ipc = porter_topics::IpcConfig::with_root("/run/porter/iox2/").unwrap();
    let shm: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(ipc.prefix()))
        // iceoryx2's per-root node counter: persistent by design (it never has an owner),
        // one segment per root and iceoryx2 version, not per process or run.
        .filter(|n| !n.ends_with(".global_mgmt"))
        .collect();
    assert!(shm.is_empty(), "stale shared memory: {shm:?}");
    let nodes = Path::new("/run/porter/iox2/nodes");
    let left: Vec<_> = std::fs::read_dir(nodes)
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.file_name()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "iceoryx2 nodes left: {left:?}");

    // --- Removal stops and forgets the services. ---
    ok(&["systemctl", "start", "porter-sim.target", "porter.target"]);
    ok(&["dpkg", "-r", "porter"]);
    for u in UNITS {
        let s = show(u, &["ActiveState", "LoadState"]);
        assert_eq!(
            (s["ActiveState"].as_str(), s["LoadState"].as_str()),
            ("inactive", "not-found"),
            "{u} after dpkg -r"
        );
    }
    assert!(
        Path::new("/etc/porter/porter.toml").exists(),
        "remove keeps the conffiles (purge removes them)"
    );
}
