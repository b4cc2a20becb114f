//! Instruction counts of porter's hot paths under Valgrind's callgrind (gungraun), over fixed
//! inputs (`tests/perf/src/setups.rs` says what each runs; `tests/perf/fixtures/` holds the
//! recorded bus traffic and messages). Each benchmark's setup (the process core brought to
//! the robot about to turn) is not measured; one run of the measured calls is.
//!
//! Run through `tests/perf/gate` (installs Valgrind and gungraun-runner, compares with the
//! baselines), or by hand: `PATH=$PWD/target/tools/bin:$PATH cargo bench -p porter-perf
//! --bench instructions`.

use std::hint::black_box;

use gungraun::prelude::*;
use porter_config::Config;
use porter_perf::fixture::{self, Fixture};
use porter_perf::setups::{
    CanioBench, ControlBench, Design, EstimatorBench, MPC_DESIGNS, MpcBench, QpBuildBench,
    WatchdogBench,
};

fn config() -> Config {
    Config::load(&porter_perf::config_path()).expect("config/porter.toml")
}

fn fixture() -> Fixture {
    Fixture::load(&fixture::dir()).expect("tests/perf/fixtures")
}

fn design(id: &str) -> Design {
    MPC_DESIGNS
        .iter()
        .find(|(i, _)| *i == id)
        .map(|(_, d)| *d)
        .expect("an MPC design of setups::MPC_DESIGNS")
}

fn mpc(id: &str) -> MpcBench {
    MpcBench::new(&config(), design(id)).expect("the MPC bench's setup")
}

#[library_benchmark]
#[bench::shipped(setup = mpc, args = ("shipped"))]
#[bench::paper_qp(setup = mpc, args = ("paper_qp"))]
#[bench::preset_paper(setup = mpc, args = ("preset_paper"))]
#[bench::preset_printed(setup = mpc, args = ("preset_printed"))]
#[bench::preset_fast_20ms(setup = mpc, args = ("preset_fast_20ms"))]
#[bench::preset_fast_10ms(setup = mpc, args = ("preset_fast_10ms"))]
fn mpc_step(mut b: MpcBench) -> (f64, MpcBench) {
    (black_box(b.run()), b)
}

fn qp() -> QpBuildBench {
    QpBuildBench::new(&config()).expect("the QP build's setup")
}

#[library_benchmark]
#[bench::shipped(setup = qp)]
fn qp_build(mut b: QpBuildBench) -> (usize, QpBuildBench) {
    (black_box(b.run()), b)
}

fn estimator() -> EstimatorBench {
    EstimatorBench::new(&config(), &fixture()).expect("the estimator's setup")
}

#[library_benchmark]
#[bench::fig7_turn(setup = estimator)]
fn estimator_update(mut b: EstimatorBench) -> (f64, EstimatorBench) {
    (black_box(b.run()), b)
}

fn control() -> ControlBench {
    ControlBench::new(&config(), &fixture()).expect("control's setup")
}

#[library_benchmark]
#[bench::fig7_turn(setup = control)]
fn control_on_estimate(mut b: ControlBench) -> (f64, ControlBench) {
    (black_box(b.run()), b)
}

fn canio() -> CanioBench {
    CanioBench::new(&config(), &fixture()).expect("canio's setup")
}

#[library_benchmark]
#[bench::fig7_turn(setup = canio)]
fn canio_cycle(mut b: CanioBench) -> (u32, CanioBench) {
    (black_box(b.run()), b)
}

fn watchdog() -> WatchdogBench {
    WatchdogBench::new(&config(), &fixture()).expect("the watchdog's setup")
}

#[library_benchmark]
#[bench::fig7_turn(setup = watchdog)]
fn watchdog_tick(mut b: WatchdogBench) -> (u32, WatchdogBench) {
    (black_box(b.run()), b)
}

library_benchmark_group!(name = mpc, benchmarks = [mpc_step, qp_build]);
library_benchmark_group!(
    name = processes,
    benchmarks = [
        estimator_update,
        control_on_estimate,
        canio_cycle,
        watchdog_tick
    ]
);
main!(library_benchmark_groups = mpc, processes);
