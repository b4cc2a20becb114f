//! The replay's report as text.

use crate::compare::FieldDiff;

use super::ReplayReport;

/// The report as text: the recording's channels, then per process the counts, the fields that
/// differed, and the known sources of non-determinism.
pub fn render(r: &ReplayReport) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let rec = &r.recording;
    let _ = writeln!(
        s,
        "recording {}: {:.1} s, {} messages, {} bytes ({:.0} bytes/min; {} bytes of JSON), missed {}",
        rec.path,
        rec.duration_s,
        rec.messages,
        rec.file_bytes,
        rec.bytes_per_minute,
        rec.json_bytes,
        rec.missed
            .map_or_else(|| "unknown".to_owned(), |m| m.to_string()),
    );
    let _ = writeln!(
        s,
        "  porter {}, configuration {} ({})",
        rec.porter_version.as_deref().unwrap_or("?"),
        rec.config_path.as_deref().unwrap_or("?"),
        rec.config_source
    );
    let _ = writeln!(
        s,
        "  {:<30} {:>8} {:>9} {:>9} {:>7} {:>6} {:>9} {:>7}",
        "topic", "messages", "rate Hz", "nominal", "missed", "gaps", "reversals", "schema"
    );
    for c in &rec.channels {
        let _ = writeln!(
            s,
            "  {:<30} {:>8} {:>9.1} {:>9} {:>7} {:>6} {:>9} {:>7}",
            c.topic,
            c.messages,
            c.rate_hz,
            c.nominal_rate_hz
                .map_or_else(|| "-".to_owned(), |h| format!("{h:.1}")),
            c.missed.map_or_else(|| "?".to_owned(), |m| m.to_string()),
            c.sequence_gaps,
            c.log_time_reversals,
            if c.schema_mismatches == 0 {
                "ok".to_owned()
            } else {
                format!("{} bad", c.schema_mismatches)
            },
        );
    }
    for p in &r.processes {
        let _ = writeln!(
            s,
            "\n{} ({}): {} of {} outputs compared, {} identical, {} differ, {} not replayed",
            p.process, p.library, p.compared, p.recorded, p.identical, p.differing, p.not_replayed
        );
        let _ = writeln!(
            s,
            "  reads {}; publishes {}",
            p.inputs.join(", "),
            p.outputs.join(", ")
        );
        for run in &p.runs {
            let _ = writeln!(
                s,
                "  run from seq {}: {} outputs{}",
                run.first_seq,
                run.outputs,
                if run.started_before_recording {
                    " (began before the recording)"
                } else {
                    ""
                }
            );
        }
        let differing: Vec<&FieldDiff> = p.fields.iter().filter(|f| f.differing > 0).collect();
        if differing.is_empty() {
            let _ = writeln!(s, "  every compared field ({}) identical", p.fields.len());
        } else {
            let _ = writeln!(
                s,
                "  {:<28} {:>9} {:>14}",
                "field", "differing", "max |diff|"
            );
            for f in differing {
                let _ = writeln!(
                    s,
                    "  {:<28} {:>9} {:>14}",
                    f.field,
                    f.differing,
                    f.max_abs_diff
                        .map_or_else(|| "n/a".to_owned(), |d| format!("{d:.3e}"))
                );
            }
        }
        if let Some(d) = &p.first_difference {
            let _ = writeln!(
                s,
                "  first difference: output {} (stamp {} ns): {}",
                d.index,
                d.stamp_ns,
                d.fields.join(", ")
            );
        }
        for n in &p.notes {
            let _ = writeln!(s, "  note: {n}");
        }
        let _ = writeln!(s, "  not compared: {}", p.excluded_fields.join("; "));
        for n in &p.nondeterminism {
            let _ = writeln!(s, "  non-determinism: {n}");
        }
    }
    s
}
