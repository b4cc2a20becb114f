//! The stall probe (issue 11, docs/vcan.md): how late a process of this machine wakes up.
//!
//! Sleeps to absolute deadlines one period apart (CLOCK_MONOTONIC, TIMER_ABSTIME) and records
//! each wake-up's lateness. A live test's reaction bound is its configured deadline plus what
//! the machine adds to it: this measures the latter where the tests run (tests/vcan/run-tests
//! runs it at the start of each guest and prints it with the results).
//!
//!   stall-probe [--seconds S] [--period-us P] [--label L] [--out FILE.json]

use std::io::Write;

use anyhow::{Context, Result, bail};

struct Args {
    seconds: f64,
    period_us: u64,
    label: String,
    out: Option<std::path::PathBuf>,
}

fn parse() -> Result<Args> {
    let mut a = Args {
        seconds: 5.0,
        period_us: 1000,
        label: "this machine".into(),
        out: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut v = || it.next().with_context(|| format!("{k} needs a value"));
        match k.as_str() {
            "--seconds" => a.seconds = v()?.parse().context("--seconds")?,
            "--period-us" => a.period_us = v()?.parse().context("--period-us")?,
            "--label" => a.label = v()?,
            "--out" => a.out = Some(v()?.into()),
            other => bail!(
                "unknown argument {other:?} (stall-probe [--seconds S] [--period-us P] [--label L] [--out FILE])"
            ),
        }
    }
    if !(a.seconds > 0.0 && a.seconds <= 600.0) {
        bail!("--seconds {} is outside (0, 600]", a.seconds);
    }
    if a.period_us == 0 || a.period_us > 1_000_000 {
        bail!("--period-us {} is outside [1, 1000000]", a.period_us);
    }
    Ok(a)
}

fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec to fill.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn sleep_until(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: a valid timespec; EINTR just ends this sleep early (the lateness stays honest).
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        )
    };
}

fn main() -> Result<()> {
    let a = parse()?;
    let period_ns = a.period_us * 1000;
    let n = (a.seconds * 1e9 / period_ns as f64).ceil() as usize;
    let mut late_ns = Vec::with_capacity(n);
    let start = now_ns() + period_ns;
    let mut deadline = start;
    for _ in 0..n {
        sleep_until(deadline);
        let t = now_ns();
        late_ns.push(t.saturating_sub(deadline));
        // The next deadline on the grid after now: a stall is one long lateness, not a burst
        // of zero-length sleeps catching up.
        deadline += period_ns;
        if t >= deadline {
            deadline += (t - deadline) / period_ns * period_ns + period_ns;
        }
    }
    let wall_s = (now_ns() - start) as f64 * 1e-9;
    late_ns.sort_unstable();
    let q = |p: f64| late_ns[((late_ns.len() - 1) as f64 * p).round() as usize] as f64 * 1e-6;
    let over_10ms = late_ns.iter().filter(|&&l| l > 10_000_000).count();
    let (p50, p99, p999, max) = (q(0.5), q(0.99), q(0.999), q(1.0));
    println!(
        "stall probe ({}): {} wake-ups {} µs apart over {wall_s:.1} s: lateness p50 {p50:.3} / p99 {p99:.3} / p99.9 {p999:.3} / max {max:.3} ms; {over_10ms} above 10 ms",
        a.label,
        late_ns.len(),
        a.period_us
    );
    if let Some(out) = &a.out {
        let j = serde_json::json!({
            "label": a.label,
            "period_us": a.period_us,
            "wake_ups": late_ns.len(),
            "wall_s": wall_s,
            "late_p50_ms": p50,
            "late_p99_ms": p99,
            "late_p999_ms": p999,
            "late_max_ms": max,
            "above_10ms": over_10ms,
        });
        let mut f =
            std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
        writeln!(f, "{j:#}").with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}
