//! The live view (`porter-status --watch`) drawn into ratatui's `TestBackend` from snapshots
//! built from synthetic samples: a healthy stack at OK, a DEGRADED one whose mpc died, an
//! EMERGENCY with a faulted drive, and nothing running; at 120x40 (the panels side by side) and
//! 80x24 (the compact column), and tiny sizes that must not panic.

use porter_status::snapshot::{Observations, Snapshot};
use porter_status::view::{self, ViewState};
use porter_topics::{
    BusState, Cia402State, DriveStatus, FallbackKind, Generator, Header, MasterPhase, MpcReference,
    NmtState, NodeInfo, NodeLiveness, NodeRole, QuickStopReason, Rates, SafetyLevel, SafetyReason,
    SafetyState, SolverStatus, StateEstimate, TOPICS,
};
use ratatui::Terminal;
use ratatui::backend::TestBackend;
use ratatui::buffer::Buffer;
use ratatui::style::Color;

const MS: u64 = 1_000_000;
const START: u64 = 500_000 * MS;
/// A 2 s window: 12.5 Hz comes out whole (25 references).
const NOW: u64 = START + 2_000 * MS;
const ROOT: &str = "/tmp/porter/iox2/";

fn index_of(name: &str) -> usize {
    TOPICS.iter().position(|t| t.name == name).unwrap()
}

fn header(seq: u64, stamp_ns: u64) -> Header {
    let mut h = Header {
        seq,
        stamp_ns,
        ..Header::default()
    };
    h.set_valid(true);
    h
}

/// `n` samples `period_ms` apart, the newest `age_ms` before NOW; `note` records each.
fn stream(n: u64, period_ms: u64, age_ms: u64, mut note: impl FnMut(Header)) {
    for i in 0..n {
        let stamp = NOW - age_ms * MS - (n - 1 - i) * period_ms * MS;
        assert!(stamp >= START, "the fixture stays inside the window");
        note(header(i + 1, stamp));
    }
}

/// Headers only (no typed value the safety values read).
fn plain(obs: &mut Observations, name: &str, n: u64, period_ms: u64, age_ms: u64) {
    let i = index_of(name);
    stream(n, period_ms, age_ms, |h| obs.topics[i].note(&h));
}

fn node(name: &str, pid: i32, liveness: NodeLiveness) -> NodeInfo {
    NodeInfo {
        id: format!("id-{name}-{pid}"),
        name: Some(name.to_owned()),
        pid: Some(pid),
        executable: None,
        liveness,
    }
}

fn reference(h: Header) -> MpcReference {
    let mut r = MpcReference {
        header: h,
        step_time_ns: 300_000 + (h.seq % 4) * 100_000, // 300 … 600 µs
        theta_ref: -0.12,
        omega_ref: 1.1,
        omega_refc: 1.766,
        q_y_peak: 0.0712,
        tau_peak: 9.5,
        predicted: 1,
        iterations: 11,
        rounds: 1,
        estimate_seq: 480,
        ..MpcReference::default()
    };
    r.set_path(porter_topics::SolvePath::WorkingSet);
    r.set_status(SolverStatus::Solved);
    r.set_fallback(FallbackKind::None);
    r.set_generator(Generator::Mpc);
    r
}

fn drive_status(h: Header) -> DriveStatus {
    let mut d = DriveStatus {
        header: h,
        ..DriveStatus::default()
    };
    d.set_phase(MasterPhase::Operational);
    d.set_quick_stop(QuickStopReason::None);
    d.set_bus(BusState::ErrorActive);
    for role in NodeRole::ALL {
        let n = d.node_mut(*role);
        n.node_id = *role as u8 + 1;
        n.set_nmt(NmtState::Operational);
        n.set_cia402(if *role == NodeRole::Imu {
            Cia402State::NotApplicable
        } else {
            Cia402State::OperationEnabled
        });
        n.statusword = if *role == NodeRole::Imu { 0 } else { 0x0237 };
        n.heartbeat_age_ns = 40 * MS;
    }
    d.bus.frames_rx = 1_000_000;
    d.bus.frames_tx = 998_000;
    d.bus.error_frames = 3;
    d
}

fn safety(
    h: Header,
    level: SafetyLevel,
    reason: SafetyReason,
    text: &str,
    since: u64,
) -> SafetyState {
    let mut s = SafetyState {
        header: h,
        since_ns: since,
        ..SafetyState::default()
    };
    s.set_level(level);
    s.set_reason(reason);
    s.set_reason_text(text);
    s
}

/// Every porter process alive (sim absent: a real robot), every topic at its nominal rate;
/// `safety` and `drive` make the watchdog's and canio's samples.
fn stack(
    safety: &dyn Fn(Header) -> SafetyState,
    drive: &dyn Fn(Header) -> DriveStatus,
) -> Observations {
    let mut obs = Observations::new(ROOT, Rates::new(500.0, 0.08), 0.08, START);
    obs.now_ns = NOW;
    plain(&mut obs, "porter/sensor_frame", 1000, 2, 2);
    plain(&mut obs, "porter/actuator_command", 1000, 2, 1);
    plain(&mut obs, "porter/motion_command", 40, 50, 20);
    let est = index_of("porter/state_estimate");
    stream(1000, 2, 2, |h| {
        let e = StateEstimate {
            header: h,
            q_y: -0.05,
            ..StateEstimate::default()
        };
        obs.note(est, &e);
    });
    let mpc = index_of("porter/mpc_reference");
    stream(25, 80, 30, |h| obs.note(mpc, &reference(h)));
    let drive_i = index_of("porter/drive_status");
    stream(100, 20, 10, |h| obs.note(drive_i, &drive(h)));
    let safety_i = index_of("porter/safety_state");
    stream(200, 10, 5, |h| obs.note(safety_i, &safety(h)));
    for t in &mut obs.topics {
        t.publishers = usize::from(t.received > 0);
    }
    obs.nodes = vec![
        node("canio", 101, NodeLiveness::Alive),
        node("estimator", 102, NodeLiveness::Alive),
        node("mpc", 103, NodeLiveness::Alive),
        node("control", 104, NodeLiveness::Alive),
        node("watchdog", 105, NodeLiveness::Alive),
        node("status", 106, NodeLiveness::Alive),
        node("motion", 107, NodeLiveness::Alive),
    ];
    obs.own_node_id = Some("id-status-106".to_owned());
    obs
}

/// OK since a minute before the window (entered from UNKNOWN at the watchdog's start).
fn healthy() -> Observations {
    stack(
        &|h| {
            safety(
                h,
                SafetyLevel::Ok,
                SafetyReason::None,
                "",
                START - 60_000 * MS,
            )
        },
        &drive_status,
    )
}

/// The watchdog's state: `level` from `since` on, OK before.
fn turning(
    h: Header,
    level: SafetyLevel,
    reason: SafetyReason,
    text: &str,
    since: u64,
) -> SafetyState {
    if h.stamp_ns < since {
        return safety(
            h,
            SafetyLevel::Ok,
            SafetyReason::None,
            "",
            START - 60_000 * MS,
        );
    }
    let mut s = safety(h, level, reason, text, since);
    s.previous_level = SafetyLevel::Ok.code();
    s
}

/// mpc SIGKILLed 600 ms ago (its node dead, its references stopped); the watchdog went
/// DEGRADED 500 ms ago.
fn degraded() -> Observations {
    let mut obs = stack(
        &|h| {
            turning(
                h,
                SafetyLevel::Degraded,
                SafetyReason::MpcStale,
                "porter/mpc_reference stale 600 ms",
                NOW - 500 * MS,
            )
        },
        &drive_status,
    );
    let mpc = index_of("porter/mpc_reference");
    obs.topics[mpc] = porter_status::snapshot::TopicLog::new(TOPICS[mpc], START);
    obs.topics[mpc].publishers = 1;
    obs.mpc = Default::default();
    stream(18, 80, 600, |h| obs.note(mpc, &reference(h)));
    for n in &mut obs.nodes {
        if n.name.as_deref() == Some("mpc") {
            n.liveness = NodeLiveness::Dead;
        }
    }
    obs
}

/// The posture drive faulted (EMCY 0x2310) and the IMU's heartbeat was lost 1.2 s ago:
/// EMERGENCY.
fn emergency() -> Observations {
    const FAULT: u64 = NOW - 1_200 * MS;
    stack(
        &|h| {
            turning(
                h,
                SafetyLevel::Emergency,
                SafetyReason::DriveFault,
                "posture: EMCY 0x2310",
                FAULT,
            )
        },
        &|h| {
            let mut d = drive_status(h);
            if h.stamp_ns >= FAULT {
                d.set_quick_stop(QuickStopReason::DriveFault);
                let p = d.node_mut(NodeRole::Posture);
                p.set_cia402(Cia402State::Fault);
                p.statusword = 0x0218;
                p.last_emcy_code = 0x2310;
                p.emcy_error_register = 0x03;
                p.emcy_count = 2;
                d.node_mut(NodeRole::Imu).heartbeat_lost = 1;
                d.bus.bus_off_events = 1;
            }
            d
        },
    )
}

/// An empty root: only this tool's own node.
fn nothing() -> Observations {
    let mut obs = Observations::new(ROOT, Rates::new(500.0, 0.08), 0.08, START);
    obs.now_ns = NOW;
    obs.nodes = vec![node("status", 106, NodeLiveness::Alive)];
    obs.own_node_id = Some("id-status-106".to_owned());
    obs
}

fn state() -> ViewState {
    ViewState {
        root: ROOT.to_owned(),
        interval_s: 0.5,
        // 2024-05-01 12:34:56 UTC.
        refreshed_unix_s: Some(1_714_566_896),
        refreshes: 42,
        error: None,
    }
}

fn render(snapshot: Option<&Snapshot>, state: &ViewState, w: u16, h: u16) -> Buffer {
    let mut terminal = Terminal::new(TestBackend::new(w, h)).unwrap();
    terminal.draw(|f| view::draw(f, snapshot, state)).unwrap();
    terminal.backend().buffer().clone()
}

fn lines(buf: &Buffer) -> Vec<String> {
    let a = buf.area;
    (a.top()..a.bottom())
        .map(|y| {
            (a.left()..a.right())
                .map(|x| buf[(x, y)].symbol())
                .collect::<String>()
        })
        .collect()
}

/// The one line containing `key`.
fn line_with<'a>(screen: &'a [String], key: &str) -> &'a str {
    let found: Vec<&String> = screen.iter().filter(|l| l.contains(key)).collect();
    assert_eq!(
        found.len(),
        1,
        "{key:?} on {} lines of\n{}",
        found.len(),
        screen.join("\n")
    );
    found[0]
}

fn assert_has(screen: &[String], needle: &str) {
    assert!(
        screen.iter().any(|l| l.contains(needle)),
        "missing {needle:?} in\n{}",
        screen.join("\n")
    );
}

/// Where `needle` starts on the screen (column, row).
fn position(screen: &[String], needle: &str) -> (u16, u16) {
    for (y, l) in screen.iter().enumerate() {
        if let Some(byte) = l.find(needle) {
            return (l[..byte].chars().count() as u16, y as u16);
        }
    }
    panic!("missing {needle:?} in\n{}", screen.join("\n"));
}

#[test]
fn healthy_stack_wide() {
    let s = Snapshot::build(&healthy());
    let buf = render(Some(&s), &state(), 120, 40);
    let screen = lines(&buf);
    println!("{}", screen.join("\n"));

    // Title: root, the 2 s window, the refresh time and count.
    let title = &screen[0];
    assert!(
        title.starts_with(
            "porter status --watch  12:34:56 UTC #42  root /tmp/porter/iox2/  window 2.00 s  \
             every 0.5 s  q quit"
        ),
        "{title}"
    );

    // Safety at row 1: OK (black on green), reason none, 62 s in the level.
    assert!(
        screen[1].starts_with("SAFETY  OK   none  for 1 min 02 s (from UNKNOWN)  resets 0"),
        "{}",
        screen[1]
    );
    let (x, y) = position(&screen, " OK ");
    assert_eq!(buf[(x + 1, y)].bg, Color::Green);
    assert!(
        screen[2].starts_with("6 alive  no topic stale"),
        "{}",
        screen[2]
    );

    // Topic rows: nominal, measured (1000 samples / 2 s), age, valid, stale, missed.
    let frames = line_with(&screen, "porter/sensor_frame");
    assert!(
        frames.contains(
            "porter/sensor_frame           500.0 Hz  500.0 Hz    2.0 ms yes   no         0"
        ),
        "{frames}"
    );
    let mpc = line_with(&screen, "porter/mpc_reference    ");
    assert!(
        mpc.contains("12.5 Hz   12.5 Hz   30.0 ms yes   no"),
        "{mpc}"
    );
    let drive = line_with(&screen, "porter/drive_status");
    assert!(
        drive.contains("50.0 Hz   50.0 Hz   10.0 ms yes   no"),
        "{drive}"
    );
    let reset = line_with(&screen, "porter/safety_reset_request");
    assert!(
        reset.contains("-    0.0 Hz         - -     never"),
        "{reset}"
    );
    let truth = line_with(&screen, "porter/sim/truth");
    assert!(
        truth.contains("500.0 Hz    0.0 Hz         - -     yes"),
        "{truth}"
    );

    // Processes: state and pid; the tool's own node marked.
    assert!(line_with(&screen, "estimator ").contains("estimator  alive   102"));
    assert!(line_with(&screen, "this tool").contains("status     alive   106"));
    assert!(line_with(&screen, "sim ").contains("sim        absent  -"));

    // MPC panel: q_y margin 0.08 − 0.05, predicted 0.08 − 0.0712, step times, solver.
    assert!(
        line_with(&screen, "q_y margin")
            .contains("q_y margin  +0.0300 m  q_y -0.0500 m of ±0.0800 m")
    );
    assert!(line_with(&screen, "MPC peak").contains("+0.0088 m  predicted |q_y| 0.0712 m"));
    // The newest reference is seq 25 (25 % 4 = 1: 400 µs); the largest 600 µs.
    assert!(line_with(&screen, "step time").contains("last 400 µs  max 600 µs"));
    assert!(line_with(&screen, "solver").contains("solved (11 it)  ws×1  fallback none"));
    assert!(line_with(&screen, "generator").contains("mpc  0 unusable in the window"));

    // Drives: CiA 402 state per drive, statusword, EMCY, heartbeat age.
    assert!(
        line_with(&screen, "quick stop")
            .contains("phase operational  quick stop none  bus error-active")
    );
    let left = line_with(&screen, "wheel_left");
    assert!(
        left.contains("wheel_left     1 operational     operation-enabled      0x0237     0x0000    0x00     0   40.0 ms"),
        "{left}"
    );
    assert!(line_with(&screen, "imu ").contains("n/a"));

    // Bus counters.
    assert!(line_with(&screen, "frames rx").contains("frames rx 1000000"));
    assert!(line_with(&screen, "error frames").contains("error frames 3"));
    let (x, y) = position(&screen, "error frames 3");
    assert_eq!(
        buf[(x, y)].fg,
        Color::Yellow,
        "a non-zero error counter stands out"
    );
}

#[test]
fn degraded_with_a_dead_mpc() {
    let s = Snapshot::build(&degraded());
    for (w, h) in [(120, 40), (80, 24)] {
        let buf = render(Some(&s), &state(), w, h);
        let screen = lines(&buf);
        println!("{w}x{h}\n{}", screen.join("\n"));
        // At 80 columns the line wraps: "(from OK)  resets 0" on the next row.
        assert!(
            screen[1].starts_with(
                "SAFETY  DEGRADED   mpc-stale: porter/mpc_reference stale 600 ms  for 0.5 s (from"
            ),
            "{w}x{h}: {}",
            screen[1]
        );
        let (x, y) = position(&screen, " DEGRADED ");
        assert_eq!((y, buf[(x + 1, y)].bg), (1, Color::Yellow));
        // The summary names the dead process and the stale topic its death left.
        let (x, y) = position(&screen, "5 alive  dead: mpc  stale: mpc_reference");
        assert_eq!((x, y), (0, if w == 80 { 3 } else { 2 }));
        // 18 references in 2 s, the newest 600 ms old: stale (> 3 · 80 ms).
        let mpc = line_with(&screen, "porter/mpc_reference    ");
        assert!(
            mpc.contains("12.5 Hz    9.0 Hz  600.0 ms yes   yes"),
            "{mpc}"
        );
    }
    let screen = lines(&render(Some(&s), &state(), 120, 40));
    assert!(line_with(&screen, "not cleaned").contains("mpc        dead    103"));
    // The MPC panel still shows the newest reference, marked stale.
    assert!(line_with(&screen, "MPC · q_y").contains("┌ MPC · q_y ─"));
    assert!(line_with(&screen, "MPC · q_y").contains("STALE: newest 600.0 ms old"));
    assert!(line_with(&screen, "safety_state ").contains("100.0 Hz  100.0 Hz    5.0 ms yes   no"));
}

#[test]
fn emergency_with_a_faulted_drive() {
    let s = Snapshot::build(&emergency());
    let buf = render(Some(&s), &state(), 120, 40);
    let screen = lines(&buf);
    println!("{}", screen.join("\n"));
    assert!(
        screen[1].starts_with(
            "SAFETY  EMERGENCY   drive-fault: posture: EMCY 0x2310  for 1.2 s (from OK)"
        ),
        "{}",
        screen[1]
    );
    let (x, y) = position(&screen, " EMERGENCY ");
    assert_eq!(buf[(x + 1, y)].bg, Color::Red);
    assert!(line_with(&screen, "quick stop").contains("quick stop drive-fault"));
    let posture = line_with(&screen, "posture    ");
    assert!(
        posture.contains("posture        3 operational     fault                  0x0218     0x2310    0x03     2"),
        "{posture}"
    );
    assert!(line_with(&screen, "imu ").contains("LOST"));
    assert!(line_with(&screen, "bus-off").contains("bus-off 1"));

    // The compact layout keeps the drive states too.
    let screen = lines(&render(Some(&s), &state(), 80, 24));
    println!("{}", screen.join("\n"));
    assert!(screen[1].starts_with("SAFETY  EMERGENCY "));
    let posture = line_with(&screen, "posture    ");
    assert!(
        posture.starts_with(
            "posture     operational     fault                  EMCY 0x2310 (2) hb 40.0 ms"
        ),
        "{posture}"
    );
}

#[test]
fn nothing_running_says_so() {
    let s = Snapshot::build(&nothing());
    for (w, h) in [(120, 40), (80, 24)] {
        let screen = lines(&render(Some(&s), &state(), w, h));
        println!("{w}x{h}\n{}", screen.join("\n"));
        assert!(
            screen[1].starts_with("SAFETY no safety state received (is porter-watchdog running?)"),
            "{}",
            screen[1]
        );
        // Wraps at 80 columns: the first line is what counts.
        assert!(
            screen[2].starts_with("NOTHING RUNNING: no porter process under /tmp/porter/iox2/"),
            "{}",
            screen[2]
        );
        let frames = line_with(&screen, "porter/sensor_frame");
        assert!(
            frames.contains("500.0 Hz    0.0 Hz         - -     yes"),
            "{frames}"
        );
    }
    let screen = lines(&render(Some(&s), &state(), 120, 40));
    assert_has(&screen, "waiting for the stack (refreshing every 0.5 s)");
    assert_has(&screen, "no reference received");
    assert_has(&screen, "- (no state estimate)");
    assert!(line_with(&screen, "│canio ").contains("canio      absent  -"));
}

#[test]
fn dead_processes_only() {
    let mut obs = nothing();
    obs.nodes.push(node("watchdog", 105, NodeLiveness::Dead));
    let s = Snapshot::build(&obs);
    let screen = lines(&render(Some(&s), &state(), 120, 40));
    assert!(
        screen[2].starts_with("NO PORTER PROCESS ALIVE under /tmp/porter/iox2/; dead: watchdog"),
        "{}",
        screen[2]
    );
}

#[test]
fn small_terminal_keeps_the_safety_level() {
    let s = Snapshot::build(&degraded());
    let screen = lines(&render(Some(&s), &state(), 80, 24));
    // The compact column: topics first, then processes, q_y and the MPC, canio's drives.
    assert_has(
        &screen,
        "porter/sensor_frame           500.0 Hz  500.0 Hz    2.0 ms yes   no",
    );
    assert!(line_with(&screen, "processes").contains("mpc dead"));
    assert!(line_with(&screen, "margin").contains("margin +0.0300 m (MPC peak +0.0088 m)"));
    assert!(line_with(&screen, "wheel_left").contains("operation-enabled"));

    // Smaller still: cut off, never a panic, the level first.
    for (w, h) in [(60, 10), (40, 3), (20, 2), (1, 1), (0, 0)] {
        let buf = render(Some(&s), &state(), w, h);
        let screen = lines(&buf);
        if h >= 2 && w >= 20 {
            assert!(
                screen[1].starts_with("SAFETY  DEGRADED"),
                "{w}x{h}: {screen:?}"
            );
        }
    }
    render(None, &state(), 10, 2);
}

#[test]
fn before_the_first_refresh_and_after_an_error() {
    let st = ViewState {
        refreshed_unix_s: None,
        refreshes: 0,
        ..state()
    };
    let screen = lines(&render(None, &st, 80, 24));
    assert_eq!(
        screen[0].trim_end(),
        "porter status --watch  root /tmp/porter/iox2/  every 0.5 s  q quit"
    );
    assert!(screen[1].starts_with("sampling the first window under /tmp/porter/iox2/"));

    let st = ViewState {
        error: Some("cannot list the nodes under /tmp/porter/iox2/".to_owned()),
        ..state()
    };
    let s = Snapshot::build(&healthy());
    let screen = lines(&render(Some(&s), &st, 120, 40));
    assert!(screen[1].starts_with("SAFETY  OK "));
    assert!(
        screen[3].starts_with("refresh failed: cannot list the nodes under /tmp/porter/iox2/"),
        "{}",
        screen[3]
    );
}

#[test]
fn durations_and_clock() {
    assert_eq!(view::duration(0.5), "0.5 s");
    assert_eq!(view::duration(62.0), "1 min 02 s");
    assert_eq!(view::duration(7_260.0), "2 h 01 min");
    assert_eq!(view::duration(f64::NAN), "?");
    assert_eq!(view::utc_clock(1_714_566_896), "12:34:56");
    assert_eq!(view::level_label("safe-stop"), "SAFE_STOP");
}

/// A step the working set's certified prediction answered (no clarabel solve: 0 iterations,
/// 0 rounds) says so instead of "ws×0".
#[test]
fn a_certified_step_says_so() {
    let mut obs = healthy();
    let mpc = index_of("porter/mpc_reference");
    stream(1, 80, 1, |h| {
        let mut r = reference(Header { seq: 26, ..h });
        r.iterations = 0;
        r.rounds = 0;
        obs.note(mpc, &r);
    });
    let s = Snapshot::build(&obs);
    let screen = lines(&render(Some(&s), &state(), 120, 40));
    assert!(
        line_with(&screen, "solver").contains("solved (0 it)  ws certified  fallback none"),
        "{}",
        line_with(&screen, "solver")
    );
}
