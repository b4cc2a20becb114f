//! Each instruction-count benchmark measures the path it names: the setups bring every core
//! to the robot about to turn, and the measured calls run the turn's nominal path (no fault,
//! no fallback), on the committed fixture.

use porter_config::Config;
use porter_perf::fixture::{self, Fixture};
use porter_perf::setups::{self, *};
use porter_topics::{MasterPhase, QuickStopReason, SafetyLevel};

fn config() -> Config {
    Config::load(&porter_perf::config_path()).unwrap()
}

#[test]
fn the_fixture_holds_the_turn_s_start_at_the_shipped_rate() {
    let cfg = config();
    let f = Fixture::load(&fixture::dir()).unwrap();
    assert_eq!(f.meta.control_rate_hz, cfg.can.control_rate_hz);
    let (warm, turn) = f.split_topics();
    let frames = |e: &[porter_simrobot::full::TapEvent]| {
        e.iter()
            .filter(|e| matches!(e, porter_simrobot::full::TapEvent::SensorFrame(_)))
            .count()
    };
    // 0.2 s on each side of the ω_refc step at 500 Hz.
    assert_eq!((frames(warm), frames(turn)), (100, 100));
    let syncs = f.frames.iter().filter(|(_, fr)| fr.id() == 0x080).count();
    assert_eq!(syncs, 200);
}

#[test]
fn every_setup_runs_the_nominal_path() {
    let cfg = config();
    let f = Fixture::load(&fixture::dir()).unwrap();

    let mut e = EstimatorBench::new(&cfg, &f).unwrap();
    assert_eq!(e.frames.len(), 100);
    assert!(e.run().is_finite());

    let mut c = ControlBench::new(&cfg, &f).unwrap();
    assert_eq!(c.estimates, 100);
    assert!(c.run().is_finite());
    assert_eq!(c.control.source().name(), "mpc");

    let mut k = CanioBench::new(&cfg, &f).unwrap();
    assert_eq!(k.cycles.len(), 100);
    // Per cycle: the SYNC and three RPDOs out, four nodes' TPDOs in (frames counted: sent +
    // completed sensor frames).
    let counted = k.run();
    assert!(counted >= 100 * 5, "{counted}");
    let s = k.core.summary(k.cycles.last().unwrap().sync_ns);
    assert_eq!(s.phase, MasterPhase::Operational);
    assert_eq!(s.quick_stop, QuickStopReason::None);

    let mut w = WatchdogBench::new(&cfg, &f).unwrap();
    assert_eq!(w.ticks.len(), 20);
    let levels = w.run();
    assert_eq!(
        levels,
        20 * SafetyLevel::Ok as u32,
        "{:?}",
        w.watchdog.state()
    );

    for (id, d) in MPC_DESIGNS {
        let mut m = MpcBench::new(&cfg, d).unwrap();
        let n = (cfg.scenario.duration / m.mpc.params().ts).round() as usize;
        assert_eq!(m.inputs.len(), n, "{id}");
        // Leaning into the left turn (ω_refc > 0) is θ_ref < 0 (Fig. 7).
        assert!(m.run() < 0.0, "{id}: the robot leans into the turn");
        assert_eq!(
            setups::calls(&format!("mpc_step.{id}"), &cfg, &f).unwrap(),
            n as u64
        );
    }
    assert!(setups::calls("nope.x", &cfg, &f).is_err());
}
