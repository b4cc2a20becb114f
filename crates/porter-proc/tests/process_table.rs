//! The process table (`porter_topics::PROCESSES`) against what deploys the processes: the
//! systemd units under `systemd/` and the shipped configuration's `[realtime.*]` tables. A
//! unit the table does not know, a table process without its unit, a unit that runs another
//! program or arguments, or a real-time mismatch fails here.

use std::collections::BTreeSet;
use std::path::PathBuf;

use porter_topics::{PROCESSES, SYSTEM_UNITS, find_process};

fn systemd_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../systemd")
}

/// `key=value` lines of a unit file (comments and sections dropped).
fn directives(text: &str) -> Vec<(String, String)> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.starts_with('#') && !l.starts_with('['))
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.trim().to_owned(), v.trim().to_owned()))
        .collect()
}

fn values<'a>(d: &'a [(String, String)], key: &str) -> Vec<&'a str> {
    d.iter()
        .filter(|(k, _)| k == key)
        .map(|(_, v)| v.as_str())
        .collect()
}

/// The units the process table names.
fn table_units() -> BTreeSet<String> {
    PROCESSES
        .iter()
        .filter_map(|p| p.unit.map(str::to_owned))
        .collect()
}

#[test]
fn every_unit_runs_a_table_process_and_every_table_unit_exists() {
    let mut seen = BTreeSet::new();
    for entry in std::fs::read_dir(systemd_dir()).expect("systemd/") {
        let path = entry.unwrap().path();
        let file = path.file_name().unwrap().to_str().unwrap().to_owned();
        if !file.ends_with(".service") {
            continue;
        }
        let d = directives(&std::fs::read_to_string(&path).unwrap());
        if SYSTEM_UNITS.iter().any(|(u, _)| *u == file) {
            assert!(
                !values(&d, "ExecStart")
                    .iter()
                    .any(|e| e.starts_with("/usr/bin/porter-")),
                "{file}: a system unit runs a porter process: give it a row in PROCESSES"
            );
            continue;
        }
        let p = PROCESSES
            .iter()
            .find(|p| p.unit == Some(file.as_str()))
            .unwrap_or_else(|| {
                panic!("{file}: no process of porter_topics::PROCESSES has this unit")
            });
        seen.insert(file.clone());

        // ExecStart= is the table's command plus `--config /etc/porter/porter.toml`.
        let exec = values(&d, "ExecStart");
        assert_eq!(exec.len(), 1, "{file}: one ExecStart=, got {exec:?}");
        let mut words: Vec<&str> = exec[0].split_whitespace().collect();
        let at = words
            .iter()
            .position(|w| *w == "--config")
            .unwrap_or_else(|| panic!("{file}: ExecStart= without --config: {}", exec[0]));
        assert_eq!(
            words.get(at + 1),
            Some(&"/etc/porter/porter.toml"),
            "{file}"
        );
        words.drain(at..at + 2);
        let program = words[0]
            .strip_prefix("/usr/bin/")
            .unwrap_or_else(|| panic!("{file}: not a /usr/bin program: {}", words[0]));
        words[0] = program;
        match p.command {
            Some(c) => assert_eq!(words, c, "{file}: ExecStart= against the table's command"),
            // A role: the simulated deployment's stand-in is one of porter's programs.
            None => assert!(program.starts_with("porter-"), "{file}: {program}"),
        }

        // Real-time exactly for the real-time processes: LimitRTPRIO= lets them ask, and
        // RestrictRealtime=yes would refuse it.
        let limit = values(&d, "LimitRTPRIO");
        let restrict = values(&d, "RestrictRealtime").contains(&"yes");
        if p.realtime {
            assert_eq!(
                limit.len(),
                1,
                "{file}: a real-time process needs LimitRTPRIO="
            );
            assert!(
                !restrict,
                "{file}: RestrictRealtime=yes on a real-time process"
            );
        } else {
            assert!(limit.is_empty(), "{file}: LimitRTPRIO= on a normal process");
        }
    }
    let table = table_units();
    assert_eq!(seen, table, "systemd/*.service against the table's units");
}

#[test]
fn the_targets_want_every_process_unit() {
    let mut wanted = BTreeSet::new();
    for target in ["porter.target", "porter-sim.target"] {
        let text = std::fs::read_to_string(systemd_dir().join(target)).unwrap();
        for w in values(&directives(&text), "Wants") {
            wanted.extend(w.split_whitespace().map(str::to_owned));
        }
    }
    let table = table_units();
    assert_eq!(
        wanted, table,
        "Wants= of porter.target and porter-sim.target"
    );
}

#[test]
fn the_shipped_config_has_a_realtime_table_exactly_for_the_realtime_processes() {
    let cfg = porter_config::Config::shipped().expect("the shipped config");
    for p in &PROCESSES {
        assert_eq!(
            cfg.realtime.of(p.name).is_some(),
            p.realtime,
            "[realtime.{}] against the table",
            p.name
        );
    }
    let text = std::fs::read_to_string(porter_config::SHIPPED_CONFIG).unwrap();
    for line in text.lines() {
        if let Some(name) = line
            .trim()
            .strip_prefix("[realtime.")
            .and_then(|r| r.strip_suffix(']'))
        {
            let p = find_process(name)
                .unwrap_or_else(|| panic!("[realtime.{name}]: not a process of the table"));
            assert!(
                p.realtime,
                "[realtime.{name}]: the table says not real-time"
            );
        }
    }
}
