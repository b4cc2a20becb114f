//! Fault injection, case 8: a broken configuration (unknown key or table, NaN / infinity, wrong
//! type, out of range, missing key, TOML syntax error, empty or missing file) → every process
//! refuses to start, on its own, with exit code 1 and one error line naming the file, the key
//! path and the reason; nothing half-starts (no iceoryx2 root or resource, no output directory,
//! no child process left, nothing on stdout).
//!
//! A host test (no CAN): every binary loads and validates its configuration before it opens a
//! socket or an iceoryx2 resource. Each broken text is first checked in-process to fail at the
//! expected key (`porter_config`), so a binary is never handed a valid configuration (canio and
//! the simulator are also pointed at an interface that does not exist, in case one were).
//!
//! The binaries come from `PORTER_BIN_DIR`, else the workspace's target/{release,debug}
//! (`porter_e2e::bin`). `porter-watchdog` is skipped (with a note on stderr) while its binary
//! does not exist.
//!
//! Only this one `#[test]` lives in this file: the stray-process check counts every child of
//! the test process (made a child subreaper, so the orphans of a half-started `porter-sim up`
//! come back to it).

use std::fmt::Write as _;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use porter_config::{Config, ConfigError};
use porter_e2e::{ScratchRoot, bin, config_path, logdir};

/// Stands for the broken file's path in [`TARGETS`]' arguments.
const CONFIG: &str = "{config}";
/// Stands for an output directory that must not be created.
const OUT: &str = "{out}";
/// A CAN interface that does not exist (only reached if a binary ignored a broken config).
const NO_IFACE: &str = "porter-nocan0";
/// Each run must exit on its own within this.
const EXIT_TIMEOUT: Duration = Duration::from_secs(20);
/// The missing-file case.
const MISSING: &str = "/nonexistent/porter.toml";

/// A process as it is started: its binary and command line.
struct Target {
    binary: &'static str,
    args: &'static [&'static str],
    /// Skipped (with a note) while the binary does not exist; tested once it does.
    optional: bool,
}

const fn target(binary: &'static str, args: &'static [&'static str]) -> Target {
    Target {
        binary,
        args,
        optional: false,
    }
}

const TARGETS: &[Target] = &[
    target("porter-canio", &["--config", CONFIG, "--iface", NO_IFACE]),
    target("porter-estimator", &["--config", CONFIG]),
    target("porter-control", &["--config", CONFIG]),
    target("porter-mpc", &["--config", CONFIG]),
    target(
        "porter-mpc",
        &["--config", CONFIG, "--generator", "conventional"],
    ),
    target("porter-status", &["--config", CONFIG, "--window", "0.1"]),
    // It takes --config too: a broken one must not be ignored.
    target(
        "porter-status",
        &["--config", CONFIG, "reset", "--timeout", "0.5"],
    ),
    Target {
        binary: "porter-watchdog",
        args: &["--config", CONFIG],
        optional: true,
    },
    target(
        "porter-sim",
        &["drives", "--config", CONFIG, "--iface", NO_IFACE],
    ),
    target(
        "porter-sim",
        &["scenario", "stand", "--config", CONFIG, "--out", OUT],
    ),
    target(
        "porter-sim",
        &["up", "--config", CONFIG, "--iface", NO_IFACE, "--out", OUT],
    ),
    // The global flag before the subcommand.
    target("porter-sim", &["--config", CONFIG, "paper", "--out", OUT]),
];

/// How the shipped config/porter.toml is broken.
enum Break {
    /// `key = value` in `[table]`, replacing the key's line.
    Set {
        table: &'static str,
        key: &'static str,
        value: &'static str,
    },
    /// A line inserted right after the `[table]` header.
    Insert {
        table: &'static str,
        line: &'static str,
    },
    /// The key's line removed from `[table]`.
    Remove {
        table: &'static str,
        key: &'static str,
    },
    /// Text appended to the file.
    Append(&'static str),
    /// The file is empty.
    Empty,
    /// `--config` names [`MISSING`].
    Missing,
}

struct Case {
    kind: &'static str,
    how: Break,
    /// `ConfigError::key()`: the dotted key path the error must name.
    key: &'static str,
    /// Further substrings of the error (the reason).
    expect: &'static [&'static str],
    /// Part of the reason that must appear exactly once (the cause is not printed twice).
    once: &'static str,
    /// The error names the line of the edit (`line N`, TOML parse errors).
    line: bool,
}

const CASES: &[Case] = &[
    Case {
        kind: "unknown key",
        how: Break::Insert {
            table: "mpc",
            line: "q_yy = 1.0",
        },
        key: "mpc.q_yy",
        expect: &["unknown field `q_yy`"],
        once: "unknown field",
        line: true,
    },
    Case {
        kind: "unknown table",
        how: Break::Append("\n[mpc_tuning]\nq_yy = 1.0\n"),
        key: "mpc_tuning",
        expect: &["unknown field `mpc_tuning`"],
        once: "unknown field",
        line: false,
    },
    Case {
        kind: "unknown nested table",
        how: Break::Append(
            "\n[can.wheel_middle]\nnode_id = 5\nrated_torque_nm = 10.0\ncounts_per_rev = 65536\n",
        ),
        key: "can.wheel_middle",
        expect: &["unknown field `wheel_middle`"],
        once: "unknown field",
        line: false,
    },
    Case {
        kind: "NaN",
        how: Break::Set {
            table: "mpc.presets.robot-80ms",
            key: "Ts",
            value: "nan",
        },
        key: "mpc.presets.robot-80ms.Ts",
        expect: &["NaN"],
        once: "must be a finite number",
        line: false,
    },
    Case {
        kind: "infinity",
        how: Break::Set {
            table: "mpc.bounds",
            key: "q_y_max",
            value: "inf",
        },
        key: "mpc.bounds.q_y_max",
        expect: &["inf"],
        once: "must be a finite number",
        line: false,
    },
    Case {
        kind: "wrong type (string for a number)",
        how: Break::Set {
            table: "mpc.presets.robot-80ms",
            key: "Ts",
            value: "\"fast\"",
        },
        key: "mpc.presets.robot-80ms.Ts",
        expect: &["string \"fast\"", "f64"],
        once: "invalid type",
        line: true,
    },
    Case {
        kind: "wrong type (float for an integer)",
        how: Break::Set {
            table: "mpc.presets.robot-80ms",
            key: "Np",
            value: "30.5",
        },
        key: "mpc.presets.robot-80ms.Np",
        expect: &["30.5"],
        once: "invalid type",
        line: true,
    },
    Case {
        kind: "wrong type (string for a boolean)",
        how: Break::Set {
            table: "mpc.solver",
            key: "equilibrate",
            value: "\"yes\"",
        },
        key: "mpc.solver.equilibrate",
        expect: &["string \"yes\""],
        once: "invalid type",
        line: true,
    },
    Case {
        kind: "out of range (negative Ts)",
        how: Break::Set {
            table: "mpc.presets.robot-80ms",
            key: "Ts",
            value: "-0.08",
        },
        key: "mpc.presets.robot-80ms.Ts",
        expect: &["-0.08"],
        once: "must be > 0",
        line: false,
    },
    Case {
        kind: "out of range (node id)",
        how: Break::Set {
            table: "can.imu",
            key: "node_id",
            value: "200",
        },
        key: "can.imu.node_id",
        expect: &["200"],
        once: "1..=127",
        line: false,
    },
    Case {
        kind: "out of range (integer type)",
        how: Break::Set {
            table: "mpc.presets.robot-80ms",
            key: "Np",
            value: "-3",
        },
        key: "mpc.presets.robot-80ms.Np",
        expect: &["-3"],
        once: "invalid value",
        line: true,
    },
    Case {
        kind: "inconsistent (plant_dt does not divide Ts)",
        how: Break::Set {
            table: "scenario",
            key: "plant_dt",
            value: "0.003",
        },
        key: "scenario.plant_dt",
        expect: &["0.003"],
        once: "whole multiple",
        line: false,
    },
    Case {
        kind: "missing key",
        how: Break::Remove {
            table: "mpc.presets.robot-80ms",
            key: "Np",
        },
        key: "mpc.presets.robot-80ms",
        expect: &[],
        once: "missing field `Np`",
        line: false,
    },
    Case {
        kind: "TOML syntax error",
        how: Break::Set {
            table: "mpc.presets.robot-80ms",
            key: "Ts",
            value: "= 0.08",
        },
        key: "<root>",
        expect: &[],
        once: "TOML parse error",
        line: true,
    },
    Case {
        kind: "TOML syntax error (unterminated string)",
        how: Break::Set {
            table: "mpc",
            key: "preset",
            value: "\"paper",
        },
        key: "<root>",
        expect: &[],
        once: "TOML parse error",
        line: true,
    },
    Case {
        kind: "empty file",
        how: Break::Empty,
        key: "<root>",
        expect: &[],
        once: "missing field `robot`",
        line: false,
    },
    Case {
        kind: "missing file",
        how: Break::Missing,
        key: "<file>",
        expect: &["cannot read config file"],
        once: "No such file or directory",
        line: false,
    },
];

/// The byte range of each line of `text` with the table it is in (`""` before the first
/// header; a header line belongs to its own table).
fn lines_with_tables(text: &str) -> Vec<(std::ops::Range<usize>, String)> {
    let mut out = Vec::new();
    let mut table = String::new();
    let mut start = 0;
    for line in text.split_inclusive('\n') {
        let t = line.trim_start();
        if t.starts_with('[')
            && !t.starts_with("[[")
            && let Some(end) = t.find(']')
        {
            table = t[1..end].trim().to_owned();
        }
        out.push((
            start..start + line.trim_end_matches('\n').len(),
            table.clone(),
        ));
        start += line.len();
    }
    out
}

/// The range of `key`'s line in `[table]` and its 1-based line number.
fn key_line(text: &str, table: &str, key: &str) -> (std::ops::Range<usize>, usize) {
    lines_with_tables(text)
        .into_iter()
        .enumerate()
        .find(|(_, (r, t))| {
            let l = text[r.clone()].trim_start();
            t == table
                && l.strip_prefix(key)
                    .is_some_and(|rest| rest.trim_start().starts_with('='))
        })
        .map(|(i, (r, _))| (r, i + 1))
        .unwrap_or_else(|| panic!("no `{key}` in [{table}] of the shipped config"))
}

/// The shipped text broken as `how` says; with the 1-based line of the edit.
fn broken_text(shipped: &str, how: &Break) -> (String, Option<usize>) {
    let mut text = shipped.to_owned();
    let line = match *how {
        Break::Set { table, key, value } => {
            let (r, n) = key_line(&text, table, key);
            text.replace_range(r, &format!("{key} = {value}"));
            Some(n)
        }
        Break::Insert { table, line } => {
            let (i, (r, _)) = lines_with_tables(&text)
                .into_iter()
                .enumerate()
                .find(|(_, (r, t))| t == table && text[r.clone()].trim_start().starts_with('['))
                .unwrap_or_else(|| panic!("no [{table}] in the shipped config"));
            text.insert_str(r.end + 1, &format!("{line}\n"));
            Some(i + 2)
        }
        Break::Remove { table, key } => {
            let (r, n) = key_line(&text, table, key);
            text.replace_range(r.start..r.end + 1, "");
            Some(n)
        }
        Break::Append(extra) => {
            text.push_str(extra);
            None
        }
        Break::Empty => {
            text.clear();
            None
        }
        Break::Missing => unreachable!("no text for a missing file"),
    };
    (text, line)
}

/// What one run showed.
struct Run {
    code: Option<i32>,
    timed_out: bool,
    elapsed: Duration,
    stdout: String,
    stderr: String,
}

fn kill(pid: i32) {
    // SAFETY: kill(2) on the PID of a process this test started (or its orphan).
    unsafe {
        libc::kill(pid, libc::SIGKILL);
    }
}

/// Runs `binary args` on `root` with stdin null; SIGKILL by PID after [`EXIT_TIMEOUT`].
fn run(binary: &Path, args: &[String], root: &ScratchRoot, dir: &Path) -> Run {
    use std::os::unix::process::ExitStatusExt;
    let (out_path, err_path) = (dir.join("stdout"), dir.join("stderr"));
    let (k, v) = root.env();
    let t0 = Instant::now();
    let mut child = Command::new(binary)
        .args(args)
        .env(k, v)
        .env_remove("PORTER_CONFIG")
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(File::create(&out_path).unwrap())
        .stderr(File::create(&err_path).unwrap())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {}: {e}", binary.display()));
    let mut timed_out = false;
    let status = loop {
        if let Some(st) = child.try_wait().expect("waitpid") {
            break st;
        }
        if t0.elapsed() > EXIT_TIMEOUT {
            timed_out = true;
            kill(child.id() as i32);
            break child.wait().expect("waitpid");
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    Run {
        code: status.code().or_else(|| status.signal().map(|s| 128 + s)),
        timed_out,
        elapsed: t0.elapsed(),
        stdout: std::fs::read_to_string(out_path).unwrap_or_default(),
        stderr: std::fs::read_to_string(err_path).unwrap_or_default(),
    }
}

/// Processes left behind: children of this test (orphans come back to it, a subreaper), and
/// any process whose command line or environment names `needles` (the scratch root, the
/// case's directory). Killed by PID (and reaped when ours).
fn kill_strays(needles: &[&str]) -> Vec<String> {
    let me = std::process::id() as i32;
    let mut found = Vec::new();
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return found;
    };
    for e in rd.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else {
            continue;
        };
        if pid == me {
            continue;
        }
        let dir = e.path();
        let Ok(stat) = std::fs::read_to_string(dir.join("stat")) else {
            continue;
        };
        // pid (comm) state ppid ...
        let ppid = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse::<i32>().ok());
        let read = |f: &str| {
            std::fs::read(dir.join(f))
                .map(|b| String::from_utf8_lossy(&b).replace('\0', " "))
                .unwrap_or_default()
        };
        let cmdline = read("cmdline");
        let environ = read("environ");
        let ours = ppid == Some(me);
        if ours
            || needles
                .iter()
                .any(|n| cmdline.contains(n) || environ.contains(n))
        {
            found.push(format!("pid {pid} (ppid {ppid:?}): {}", cmdline.trim()));
            kill(pid);
            if ours {
                // SAFETY: waitpid(2) on a child of this process, to reap it.
                unsafe {
                    libc::waitpid(pid, std::ptr::null_mut(), 0);
                }
            }
        }
    }
    found
}

fn count(haystack: &str, needle: &str) -> usize {
    haystack.matches(needle).count()
}

/// What is wrong with one run (empty: it refused as it must).
#[allow(clippy::too_many_arguments)]
fn problems(
    binary: &str,
    r: &Run,
    case: &Case,
    path: &str,
    line: Option<usize>,
    root: &ScratchRoot,
    out: &Path,
    strays: &[String],
) -> Vec<String> {
    let mut p = Vec::new();
    let err = &r.stderr;
    if r.timed_out {
        p.push(format!(
            "did not exit within {EXIT_TIMEOUT:?} (SIGKILLed by PID)"
        ));
    }
    match r.code {
        Some(1) => {}
        Some(101) => p.push("exit code 101 (a panic), not 1".into()),
        c => p.push(format!("exit code {c:?}, not 1")),
    }
    if err.contains("panicked") {
        p.push("stderr says \"panicked\"".into());
    }
    let head = format!("{binary}: error: ");
    if count(err, &head) != 1 {
        p.push(format!(
            "{} lines start with {head:?}, not exactly 1",
            count(err, &head)
        ));
    }
    if !err.contains(path) {
        p.push(format!("the file {path} is not named"));
    }
    if case.key != "<file>" && !err.contains(&format!("{}: ", case.key)) {
        p.push(format!("the key path `{}` is not named", case.key));
    }
    for s in case.expect {
        if !err.contains(s) {
            p.push(format!("no {s:?} in the reason"));
        }
    }
    match count(err, case.once) {
        1 => {}
        0 => p.push(format!("the reason {:?} is not given", case.once)),
        n => p.push(format!("the reason {:?} is printed {n} times", case.once)),
    }
    if let Some(n) = line
        && !err.contains(&format!("line {n}"))
    {
        p.push(format!("the line ({n}) is not named"));
    }
    if !r.stdout.trim().is_empty() {
        p.push(format!("wrote to stdout: {:?}", r.stdout.trim()));
    }
    // Nothing half-started.
    if Path::new(root.config().root()).exists() {
        p.push(format!(
            "created the iceoryx2 root {}",
            root.config().root()
        ));
    }
    match porter_topics::leftover_resources(root.config()) {
        Ok(left) if left.is_empty() => {}
        Ok(left) => p.push(format!("left iceoryx2 resources: {}", left.join(", "))),
        Err(e) => p.push(format!("listing the iceoryx2 resources: {e}")),
    }
    if out.exists() {
        p.push(format!("created its output directory {}", out.display()));
    }
    if !strays.is_empty() {
        p.push(format!(
            "left processes running (killed): {}",
            strays.join("; ")
        ));
    }
    p
}

#[test]
fn broken_config_every_process_refuses_to_start() {
    let t_start = Instant::now();
    // Orphans of a binary under test (a half-started launcher's children) come back here.
    // SAFETY: prctl(2) on this process only.
    let rc = unsafe { libc::prctl(libc::PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) };
    assert_eq!(rc, 0, "prctl(PR_SET_CHILD_SUBREAPER)");

    let shipped = std::fs::read_to_string(config_path()).expect("the shipped config");
    Config::from_toml_str(&shipped, &config_path())
        .expect("the shipped config is valid (only the breaks below may fail it)");
    assert!(!Path::new(MISSING).exists(), "{MISSING} exists");

    let dir = logdir("broken_config");
    let mut targets = Vec::new();
    for t in TARGETS {
        let path = bin(t.binary);
        if path.is_file() {
            targets.push((t, path));
        } else if t.optional {
            eprintln!(
                "broken_config: {} not built ({}), skipped",
                t.binary,
                path.display()
            );
        } else {
            panic!(
                "{} not found: build the workspace (cargo build --workspace --bins) or set PORTER_BIN_DIR",
                path.display()
            );
        }
    }

    let mut failures = String::new();
    let mut runs = 0;
    let mut slowest = (Duration::ZERO, String::new());
    for (ci, case) in CASES.iter().enumerate() {
        let case_dir = dir.join(format!("case{ci:02}"));
        std::fs::create_dir_all(&case_dir).unwrap();
        // The file, checked in-process to fail at the expected key with the expected reason.
        let (config, line) = match case.how {
            Break::Missing => (PathBuf::from(MISSING), None),
            ref how => {
                let (text, line) = broken_text(&shipped, how);
                let p = case_dir.join("porter.toml");
                std::fs::write(&p, text).unwrap();
                (p, line)
            }
        };
        let line = line.filter(|_| case.line);
        let e: ConfigError = match Config::load(&config) {
            Ok(_) => panic!("{}: the broken config loads", case.kind),
            Err(e) => e,
        };
        let key = e.key().to_string();
        // The whole chain, as the binaries print it (`{:#}`).
        let shown = format!("{:#}", anyhow::Error::from(e));
        assert_eq!(key, case.key, "{}: the library's error: {shown}", case.kind);
        for s in case.expect.iter().chain([&case.once]) {
            assert!(
                shown.contains(s),
                "{}: the library's error lacks {s:?}: {shown}",
                case.kind
            );
        }

        let path = config.display().to_string();
        for (ti, (t, binary)) in targets.iter().enumerate() {
            let run_dir = case_dir.join(format!("run{ti:02}"));
            std::fs::create_dir_all(&run_dir).unwrap();
            let out = run_dir.join("out");
            let args: Vec<String> = t
                .args
                .iter()
                .map(|a| match *a {
                    CONFIG => path.clone(),
                    OUT => out.display().to_string(),
                    a => a.to_owned(),
                })
                .collect();
            let root = ScratchRoot::new("brokencfg");
            let r = run(binary, &args, &root, &run_dir);
            let strays = kill_strays(&[root.config().root(), &case_dir.display().to_string()]);
            runs += 1;
            let name = format!("{} {}", t.binary, t.args.join(" "));
            println!(
                "{name} [{}]: exit {:?} after {} ms\n  {}",
                case.kind,
                r.code,
                r.elapsed.as_millis(),
                r.stderr.trim().replace('\n', "\n  ")
            );
            if r.elapsed > slowest.0 {
                slowest = (r.elapsed, format!("{name} [{}]", case.kind));
            }
            let p = problems(t.binary, &r, case, &path, line, &root, &out, &strays);
            if !p.is_empty() {
                let _ = writeln!(
                    failures,
                    "\n* {name} [{}] (config {path}):\n    - {}\n    stderr:\n      {}",
                    case.kind,
                    p.join("\n    - "),
                    r.stderr.trim().replace('\n', "\n      ")
                );
            }
        }
    }
    println!(
        "{runs} runs ({} cases x {} processes) in {:.1} s; slowest {} ms: {}",
        CASES.len(),
        targets.len(),
        t_start.elapsed().as_secs_f64(),
        slowest.0.as_millis(),
        slowest.1
    );
    assert!(
        failures.is_empty(),
        "processes that did not refuse a broken config cleanly (logs under {}):{failures}",
        dir.display()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
