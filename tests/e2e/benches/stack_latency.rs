//! Sensor-to-command latency across the real processes on vcan: from the TPDO that completes a
//! SYNC cycle arriving on the bus to the RPDO that carries the answer, with the share of each
//! hop. The robot stands (no motion command): the chain runs at the control rate all the same.
//!
//! Stamps, all `CLOCK_MONOTONIC` (one clock for every process):
//! - `tpdo`: this process's raw socket receiving the cycle's last TPDO (the sniffer);
//! - `sensor`: canio's publish stamp of that cycle's `SensorFrame`;
//! - `estimate`: the estimator's publish stamp of the `StateEstimate` with that `sensor_seq`;
//! - `command`: control's publish stamp of the `ActuatorCommand` with that `sensor_seq`;
//! - `rpdo`: the sniffer receiving the first wheel-left RPDO (0x201) after `command`: canio sends
//!   commands with the next SYNC, so this hop includes waiting for it (up to one period).
//!
//! Build on the host, run where vcan exists:
//! `cargo bench -p porter-e2e --bench stack_latency --no-run` (prints the binary), then
//! `tests/vcan/with-vcan --env PORTER_BIN_DIR -- <binary> [SECONDS]` with
//! `PORTER_BIN_DIR=$PWD/target/release` (after `cargo build --release --workspace`).
//! `PORTER_BENCH_RATES=shipped` keeps the shipped 500 Hz and real-time scheduling in the guest
//! (else the guest's [`porter_e2e::GUEST_RATES`], no real-time scheduling: run as root); `PORTER_BENCH_JSON=FILE` also writes the figures there,
//! `PORTER_BENCH_SAMPLES=FILE` every matched cycle's hops (CSV, ns).

use std::collections::HashMap;
use std::time::Duration;

use porter_e2e::{
    Proc, ScratchRoot, Sniffer, iface, logdir, percentile, write_stack_config,
    write_stack_config_shipped,
};
use porter_topics::{
    ACTUATOR_COMMAND, IpcNode, SENSOR_FRAME, STATE_ESTIMATE, monotonic_ns, process,
};

fn main() {
    let secs: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
    let iface = iface();
    if porter_canbus::CanBus::open(&iface).is_err() {
        println!(
            "stack_latency: skipped ({iface} not available; run through tests/vcan/with-vcan)"
        );
        return;
    }
    let root = ScratchRoot::new("latency");
    let dir = logdir("latency");
    let cfg = if std::env::var("PORTER_BENCH_RATES").is_ok_and(|v| v == "shipped") {
        write_stack_config_shipped(&dir)
    } else {
        write_stack_config(&dir)
    };
    let rate_hz = porter_config::Config::load(&cfg)
        .unwrap()
        .can
        .control_rate_hz;
    let c = cfg.to_str().unwrap();
    let sniffer = Sniffer::start(&iface).unwrap();
    let mut procs = Vec::new();
    // The launcher's stack up to control: no MPC (nothing to turn; control runs on its own).
    for spec in porter_sim::up::stack(&iface, "mpc")
        .iter()
        .filter(|p| p.name != "mpc")
    {
        let mut args = vec!["--config", c];
        args.extend(spec.args.iter().map(String::as_str));
        procs.push(Proc::spawn_as(spec.name, spec.binary, &args, &root, &dir).unwrap());
    }
    let node = IpcNode::open(process::STATUS, root.config()).unwrap();
    let sensor = node.subscriber(SENSOR_FRAME).unwrap();
    let estimate = node.subscriber(STATE_ESTIMATE).unwrap();
    let command = node.subscriber(ACTUATOR_COMMAND).unwrap();

    // Warm up until commands flow, then record.
    let t_warm = std::time::Instant::now();
    loop {
        let mut seen = false;
        command.drain(|c| seen |= c.is_enabled()).unwrap();
        if seen || t_warm.elapsed() > Duration::from_secs(60) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let t0 = monotonic_ns();
    let mut sensor_stamp: HashMap<u64, (u64, u64)> = HashMap::new(); // seq -> (stamp, sync_stamp)
    let mut est_stamp: HashMap<u64, u64> = HashMap::new(); // sensor_seq -> stamp
    let mut cmds: Vec<(u64, u64)> = Vec::new(); // (sensor_seq, stamp)
    let end = t0 + (secs * 1e9) as u64;
    while monotonic_ns() < end {
        sensor
            .drain(|f| {
                if f.missing == 0 {
                    sensor_stamp.insert(f.header.seq, (f.header.stamp_ns, f.sync_stamp_ns));
                }
            })
            .unwrap();
        estimate
            .drain(|e| {
                est_stamp.insert(e.sensor_seq, e.header.stamp_ns);
            })
            .unwrap();
        command
            .drain(|c| cmds.push((c.sensor_seq, c.header.stamp_ns)))
            .unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    let frames = sniffer.snapshot();
    for p in procs.iter_mut().rev() {
        p.stop();
    }

    // The sniffer's frames in time order: SYNC (0x080), TPDOs (0x180..0x4ff), RPDO 0x201.
    let syncs: Vec<u64> = frames
        .iter()
        .filter(|s| s.frame.id() == 0x080)
        .map(|s| s.t_ns)
        .collect();
    let rpdos: Vec<u64> = frames
        .iter()
        .filter(|s| s.frame.id() == 0x201)
        .map(|s| s.t_ns)
        .collect();
    let tpdo = |s: &porter_e2e::Seen| (0x181..0x500).contains(&s.frame.id());
    let (mut hop_in, mut hop_est, mut hop_ctl, mut hop_out, mut total) =
        (vec![], vec![], vec![], vec![], vec![]);
    let mut samples =
        vec!["sensor_seq,tpdo_ns,canio_ns,estimator_ns,control_ns,to_rpdo_ns".to_owned()];
    for (seq, t_cmd) in &cmds {
        let (Some(&(t_sensor, _)), Some(&t_est)) = (sensor_stamp.get(seq), est_stamp.get(seq))
        else {
            continue;
        };
        // The SYNC that opened this cycle: the last one seen before canio published.
        let Some(i) = syncs.iter().rposition(|&t| t < t_sensor) else {
            continue;
        };
        let (s0, s1) = (syncs[i], syncs.get(i + 1).copied().unwrap_or(u64::MAX));
        let Some(t_tpdo) = frames
            .iter()
            .filter(|s| s.t_ns >= s0 && s.t_ns < s1.min(t_sensor + 1) && tpdo(s))
            .map(|s| s.t_ns)
            .max()
        else {
            continue;
        };
        let Some(&t_rpdo) = rpdos.iter().find(|&&t| t > *t_cmd) else {
            continue;
        };
        if t_sensor < t_tpdo || t_est < t_sensor || *t_cmd < t_est {
            continue;
        }
        samples.push(format!(
            "{seq},{t_tpdo},{},{},{},{}",
            t_sensor - t_tpdo,
            t_est - t_sensor,
            *t_cmd - t_est,
            t_rpdo - *t_cmd
        ));
        hop_in.push((t_sensor - t_tpdo) as f64 / 1e3);
        hop_est.push((t_est - t_sensor) as f64 / 1e3);
        hop_ctl.push((t_cmd - t_est) as f64 / 1e3);
        hop_out.push((t_rpdo - t_cmd) as f64 / 1e3);
        total.push((t_rpdo - t_tpdo) as f64 / 1e3);
    }
    let mut processing: Vec<f64> = (0..hop_in.len())
        .map(|i| hop_in[i] + hop_est[i] + hop_ctl[i])
        .collect();
    println!(
        "stack_latency: {} commands over {secs} s, {} matched to their cycle ({} SYNCs seen)",
        cmds.len(),
        total.len(),
        syncs.len()
    );
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        (percentile(v, 0.5), percentile(v, 0.99))
    };
    let (t50, t99) = med(&mut total);
    println!("| hop | p50 µs | p99 µs | share of the p50 total |");
    println!("|---|---|---|---|");
    let mut json = vec![format!(
        "\"rate_hz\": {rate_hz}, \"commands\": {}, \"matched\": {}, \"total_p50_us\": {t50:.3}, \"total_p99_us\": {t99:.3}",
        cmds.len(),
        total.len()
    )];
    for (key, name, v) in [
        (
            "canio",
            "last TPDO on the bus → SensorFrame published (canio)",
            &mut hop_in,
        ),
        (
            "estimator",
            "SensorFrame → StateEstimate published (estimator)",
            &mut hop_est,
        ),
        (
            "control",
            "StateEstimate → ActuatorCommand published (control)",
            &mut hop_ctl,
        ),
        (
            "to_rpdo",
            "ActuatorCommand → RPDO on the bus (canio, waits for the next SYNC)",
            &mut hop_out,
        ),
    ] {
        let (p50, p99) = med(v);
        json.push(format!(
            "\"{key}_p50_us\": {p50:.3}, \"{key}_p99_us\": {p99:.3}"
        ));
        println!(
            "| {name} | {p50:.0} | {p99:.0} | {:.0} % |",
            100.0 * p50 / t50
        );
    }
    println!("| **total: last TPDO → answering RPDO** | {t50:.0} | {t99:.0} | 100 % |");
    let (p50, p99) = med(&mut processing);
    println!(
        "processing only (last TPDO → ActuatorCommand published): p50 {p50:.0} µs, p99 {p99:.0} µs"
    );
    json.push(format!(
        "\"processing_p50_us\": {p50:.3}, \"processing_p99_us\": {p99:.3}"
    ));
    if let Some(path) = std::env::var_os("PORTER_BENCH_SAMPLES") {
        std::fs::write(&path, samples.join("\n") + "\n").unwrap();
        println!("wrote {}", std::path::Path::new(&path).display());
    }
    if let Some(path) = std::env::var_os("PORTER_BENCH_JSON") {
        std::fs::write(&path, format!("{{{}}}\n", json.join(", "))).unwrap();
        println!("wrote {}", std::path::Path::new(&path).display());
    }
}
