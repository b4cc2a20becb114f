//! The human table and the JSON object of a [`Snapshot`].

use core::fmt::Write;

use crate::snapshot::{ProcessState, Snapshot};

/// The snapshot as one JSON object (pretty-printed; non-finite numbers are `null`).
pub fn json(s: &Snapshot) -> String {
    serde_json::to_string_pretty(s).expect("a snapshot always serialises")
}

pub(crate) fn opt<T>(v: Option<T>, f: impl FnOnce(T) -> String) -> String {
    v.map_or_else(|| "-".to_owned(), f)
}

fn yes_no(b: bool) -> &'static str {
    if b { "yes" } else { "no" }
}

pub(crate) fn ms(s: f64) -> String {
    if s < 10.0 {
        format!("{:.1} ms", s * 1e3)
    } else {
        format!("{s:.1} s")
    }
}

pub(crate) fn us(ns: u64) -> String {
    format!("{:.0} µs", ns as f64 / 1e3)
}

/// The snapshot as the table porter-status prints.
pub fn table(s: &Snapshot) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "porter status — root {}  window {:.2} s",
        s.root, s.window_s
    );

    let _ = writeln!(o, "\n{:<11} {:<7} {:<6} PID", "PROCESS", "STATE", "NODES");
    for p in &s.processes {
        let mut note = String::new();
        if p.this_tool {
            note.push_str("  (this tool)");
        }
        if !p.registered {
            note.push_str("  (not a porter process name)");
        }
        if p.state == ProcessState::Dead {
            note.push_str("  (killed; resources not cleaned yet)");
        }
        let pids = pids(p);
        let nodes = if p.dead_nodes > 0 && p.alive_nodes > 0 {
            format!("{}+{}d", p.alive_nodes, p.dead_nodes)
        } else {
            (p.alive_nodes + p.dead_nodes).to_string()
        };
        let _ = writeln!(
            o,
            "{:<11} {:<7} {:<6} {pids}{note}",
            p.name,
            p.state.name(),
            nodes
        );
    }

    let _ = writeln!(
        o,
        "\n{:<28} {:<9} {:>9} {:>9} {:>7} {:>6} {:>9} {:<5} {:<5}",
        "TOPIC", "PUBLISHER", "NOMINAL", "MEASURED", "SAMPLES", "MISSED", "AGE", "VALID", "STALE"
    );
    for t in &s.topics {
        let _ = writeln!(
            o,
            "{:<28} {:<9} {:>9} {:>9} {:>7} {:>6} {:>9} {:<5} {:<5}",
            t.name,
            t.publisher,
            opt(t.nominal_hz, |hz| format!("{hz:.1} Hz")),
            format!("{:.1} Hz", t.measured_hz),
            t.samples,
            t.missed,
            opt(t.age_s, ms),
            opt(t.valid, |v| yes_no(v).to_owned()),
            if t.stale_after_s.is_none() {
                "never"
            } else {
                yes_no(t.stale)
            },
        );
    }

    let v = &s.values;
    let _ = writeln!(o, "\nSAFETY");
    let _ = writeln!(
        o,
        "  q_y margin (estimate)  {}   q_y = {}, q_y_max = {:.4} m{}",
        opt(v.q_y_margin, |m| format!("{m:+.4} m")),
        opt(v.q_y, |q| format!("{q:+.4} m")),
        v.q_y_max,
        match v.estimate_valid {
            Some(false) => ", estimate NOT valid",
            _ => "",
        }
    );
    match &v.mpc {
        None => {
            let _ = writeln!(o, "  MPC                    no reference received");
        }
        Some(m) => {
            let _ = writeln!(
                o,
                "  q_y margin (MPC peak)  {}   predicted peak |q_y| = {}",
                opt(v.predicted_q_y_margin, |m| format!("{m:+.4} m")),
                opt(m.predicted_q_y_peak, |p| format!("{p:.4} m")),
            );
            let _ = writeln!(
                o,
                "  MPC step time          last {}, max {} in the window",
                us(m.step_time_last_ns),
                opt(m.step_time_max_ns, us)
            );
            let _ = writeln!(
                o,
                "  MPC                    generator {}, solver {} ({} iterations, {}, {} clarabel \
                 solve(s)), fallback {}, {} unusable in the window",
                m.generator,
                m.solver_status,
                m.iterations,
                m.solve_path,
                m.rounds,
                m.fallback,
                m.unusable_in_window
            );
            if m.q_y_excess > 0.0 || m.tau_excess > 0.0 {
                let _ = writeln!(
                    o,
                    "  MPC plan beyond bounds q_y by {:.4} m, τ by {:.3} N·m (no plan can hold them)",
                    m.q_y_excess, m.tau_excess
                );
            }
            let _ = writeln!(
                o,
                "  payload                {}; the MPC plans with {:.2} kg, {:+.3} kg·m ({}){}",
                match &v.payload {
                    None => "no estimate".to_owned(),
                    Some(p) => format!(
                        "estimate {:.2} ± {:.2} kg, {}{}, lateral moment {:+.3} ± {:.3} kg·m{}",
                        p.mass,
                        p.std,
                        p.status,
                        if p.fault { " (FAULT)" } else { "" },
                        p.moment,
                        p.moment_std,
                        if p.moment_identified {
                            ""
                        } else {
                            " (identifying)"
                        }
                    ),
                },
                m.planned_payload_mass,
                m.planned_payload_moment,
                m.payload_plan,
                if m.excitation {
                    ", identification wiggle"
                } else {
                    ""
                }
            );
            let _ = writeln!(
                o,
                "  references             θ_ref = {:+.4} rad, ω_ref = {:+.4} rad/s (ω_refc = {:+.4}){}",
                m.theta_ref,
                m.omega_ref,
                m.omega_refc,
                if m.valid { "" } else { ", NOT valid" }
            );
        }
    }
    match &v.safety {
        None => {
            let _ = writeln!(o, "  safety level           no safety state received");
        }
        Some(sv) => {
            let _ = writeln!(
                o,
                "  safety level           {} (effective {}), reason {}{}, resets {}",
                sv.level,
                sv.effective_level,
                sv.reason,
                if sv.reason_text.is_empty() {
                    String::new()
                } else {
                    format!(" \"{}\"", sv.reason_text)
                },
                sv.reset_count
            );
        }
    }
    match &v.canio {
        None => {
            let _ = writeln!(o, "  canio                  no drive status received");
        }
        Some(c) => {
            let _ = writeln!(
                o,
                "  canio                  phase {}, quick stop {}, bus {}{}",
                c.phase,
                c.quick_stop_reason,
                c.bus_state,
                if c.valid { "" } else { ", NOT valid" }
            );
            for d in &c.drives {
                let _ = writeln!(
                    o,
                    "  {:<22} node {:>3}, NMT {}, CiA 402 {}, statusword 0x{:04x}, last EMCY 0x{:04x} \
                     (reg 0x{:02x}, {} total){}",
                    d.role,
                    d.node_id,
                    d.nmt,
                    d.cia402,
                    d.statusword,
                    d.last_emcy_code,
                    d.last_emcy_error_register,
                    d.emcy_count,
                    if d.heartbeat_lost {
                        ", HEARTBEAT LOST"
                    } else {
                        ""
                    }
                );
            }
        }
    }
    // The padded last column leaves trailing blanks.
    o.lines().map(|l| format!("{}\n", l.trim_end())).collect()
}

/// A process row's PIDs, comma-separated, or `-` (the table and the live view).
pub(crate) fn pids(p: &crate::snapshot::ProcessRow) -> String {
    if p.pids.is_empty() {
        "-".to_owned()
    } else {
        p.pids
            .iter()
            .map(i32::to_string)
            .collect::<Vec<_>>()
            .join(",")
    }
}
