//! The live view of `porter-status --watch`: a [`Snapshot`] (and a little [`ViewState`]) drawn
//! into a ratatui buffer. Pure: no terminal, no clock, no IPC — the shell (`src/watch.rs`)
//! owns those, and the tests draw into a `TestBackend`.
//!
//! Two layouts: panels side by side from [`WIDE`] up, one compact column below it. Both put the
//! title, the safety level and the stack's one-line summary first, so a small terminal cuts off
//! detail, never the level.

use ratatui::Frame;
use ratatui::buffer::Buffer;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Cell, Paragraph, Row, Table, Widget, Wrap};

use crate::format::{ms, opt, us};
use crate::snapshot::{ProcessState, Snapshot, TopicRow};
use porter_topics::process;

/// The smallest terminal (columns, rows) the side-by-side layout is used from.
pub const WIDE: (u16, u16) = (120, 32);

/// What the view shows besides the snapshot.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ViewState {
    /// The iceoryx2 root watched.
    pub root: String,
    /// Refresh period, s.
    pub interval_s: f64,
    /// Wall-clock time of the last refresh, s since the UNIX epoch (shown as UTC).
    pub refreshed_unix_s: Option<u64>,
    /// Refreshes so far.
    pub refreshes: u64,
    /// Why the last refresh failed (the view keeps the previous snapshot and keeps trying).
    pub error: Option<String>,
}

/// The whole screen: `frame.render_widget(Screen { .. }, frame.area())`.
#[derive(Debug, Clone, Copy)]
pub struct Screen<'a> {
    /// The newest snapshot (None before the first refresh).
    pub snapshot: Option<&'a Snapshot>,
    pub state: &'a ViewState,
}

/// Draws the screen into `frame`.
pub fn draw(frame: &mut Frame, snapshot: Option<&Snapshot>, state: &ViewState) {
    frame.render_widget(Screen { snapshot, state }, frame.area());
}

impl Widget for Screen<'_> {
    fn render(self, area: Rect, buf: &mut Buffer) {
        let mut rest = area;
        title(self.state, self.snapshot).render(take(&mut rest, 1), buf);
        let Some(s) = self.snapshot else {
            Paragraph::new(vec![
                Line::from(format!(
                    "sampling the first window under {} …",
                    self.state.root
                )),
                Line::from("q / Esc / Ctrl-C: quit"),
            ])
            .render(rest, buf);
            return;
        };
        // The level and the stack's summary wrap onto a second row rather than lose their end.
        for line in [safety_line(s), summary_line(s, self.state)] {
            let h = if line.width() > usize::from(area.width) {
                2
            } else {
                1
            };
            Paragraph::new(line)
                .wrap(Wrap { trim: true })
                .render(take(&mut rest, h), buf);
        }
        if let Some(e) = &self.state.error {
            Paragraph::new(Line::styled(format!("refresh failed: {e}"), bad()))
                .wrap(Wrap { trim: true })
                .render(take(&mut rest, 2), buf);
        }
        if area.width >= WIDE.0 && area.height >= WIDE.1 {
            wide(s, rest, buf);
        } else {
            compact(s, rest, buf);
        }
    }
}

/// The top `h` rows of `area` (fewer if it has fewer), removed from it.
fn take(area: &mut Rect, h: u16) -> Rect {
    let h = h.min(area.height);
    let top = Rect { height: h, ..*area };
    area.y += h;
    area.height -= h;
    top
}

fn good() -> Style {
    Style::new().fg(Color::Green)
}

fn warn() -> Style {
    Style::new().fg(Color::Yellow)
}

fn bad() -> Style {
    Style::new().fg(Color::Red).add_modifier(Modifier::BOLD)
}

fn dim() -> Style {
    Style::new().fg(Color::DarkGray)
}

fn bold() -> Style {
    Style::new().add_modifier(Modifier::BOLD)
}

/// `degraded` → `DEGRADED`, `safe-stop` → `SAFE_STOP` (DESIGN's spelling).
pub fn level_label(level: &str) -> String {
    level.to_uppercase().replace('-', "_")
}

fn level_style(level: &str) -> Style {
    let base = Style::new().add_modifier(Modifier::BOLD);
    match level {
        "ok" => base.fg(Color::Black).bg(Color::Green),
        "degraded" => base.fg(Color::Black).bg(Color::Yellow),
        "safe-stop" => base.fg(Color::Black).bg(Color::LightRed),
        _ => base.fg(Color::White).bg(Color::Red),
    }
}

/// HH:MM:SS of a UNIX time, UTC.
pub fn utc_clock(unix_s: u64) -> String {
    let day = unix_s % 86_400;
    format!("{:02}:{:02}:{:02}", day / 3600, day % 3600 / 60, day % 60)
}

/// A duration for a person: `12.3 s`, `4 min 05 s`, `2 h 07 min`.
pub fn duration(s: f64) -> String {
    if !s.is_finite() || s < 0.0 {
        "?".to_owned()
    } else if s < 60.0 {
        format!("{s:.1} s")
    } else if s < 3600.0 {
        let whole = s as u64;
        format!("{} min {:02} s", whole / 60, whole % 60)
    } else {
        let whole = s as u64;
        format!("{} h {:02} min", whole / 3600, whole % 3600 / 60)
    }
}

fn title<'a>(state: &ViewState, s: Option<&Snapshot>) -> Line<'a> {
    let mut spans = vec![Span::styled("porter status --watch", bold())];
    // The clock first: a person sees at a glance that the view is alive.
    if let Some(t) = state.refreshed_unix_s {
        spans.push(Span::raw(format!(
            "  {} UTC #{}",
            utc_clock(t),
            state.refreshes
        )));
    }
    spans.push(Span::raw(format!("  root {}", state.root)));
    if let Some(s) = s {
        spans.push(Span::raw(format!("  window {:.2} s", s.window_s)));
    }
    spans.push(Span::raw(format!("  every {:.1} s", state.interval_s)));
    spans.push(Span::styled("  q quit", dim()));
    Line::from(spans)
}

fn topic<'s>(s: &'s Snapshot, name: &str) -> Option<&'s TopicRow> {
    s.topics.iter().find(|t| t.name == name)
}

/// ` SAFETY  DEGRADED  mpc-failing: 3 fallbacks in 1 s  for 12.3 s (from OK)  resets 0`.
fn safety_line(s: &Snapshot) -> Line<'static> {
    let mut spans = vec![Span::styled("SAFETY ", bold())];
    let row = topic(s, porter_topics::SAFETY_STATE.name());
    match &s.values.safety {
        None => spans.push(Span::styled(
            "no safety state received (is porter-watchdog running?)",
            bad(),
        )),
        Some(v) => {
            spans.push(Span::styled(
                format!(" {} ", level_label(&v.level)),
                level_style(&v.level),
            ));
            let mut reason = format!("  {}", v.reason);
            if !v.reason_text.is_empty() {
                reason.push_str(": ");
                reason.push_str(&v.reason_text);
            }
            spans.push(Span::raw(reason));
            if let Some(t) = v.in_level_s {
                spans.push(Span::raw(format!(
                    "  for {} (from {})",
                    duration(t),
                    level_label(&v.previous_level)
                )));
            }
            spans.push(Span::raw(format!("  resets {}", v.reset_count)));
            if v.effective_level != v.level {
                spans.push(Span::styled(
                    format!("  acts as {}", level_label(&v.effective_level)),
                    bad(),
                ));
            }
            if !v.valid {
                spans.push(Span::styled("  NOT VALID", bad()));
            }
            if let Some(r) = row.filter(|r| r.stale) {
                spans.push(Span::styled(
                    format!("  STALE: last {} ago", opt(r.age_s, duration)),
                    bad(),
                ));
            }
        }
    }
    Line::from(spans)
}

/// The stack's porter processes (not this tool's kind, not foreign node names): alive and dead.
fn stack(s: &Snapshot) -> (Vec<&str>, Vec<&str>) {
    let of = |state: ProcessState| {
        s.processes
            .iter()
            .filter(|p| p.registered && p.name != process::STATUS && p.state == state)
            .map(|p| p.name.as_str())
            .collect::<Vec<_>>()
    };
    (of(ProcessState::Alive), of(ProcessState::Dead))
}

/// One line on the stack: nothing running (clearly), or who lives, who died and what is stale.
fn summary_line(s: &Snapshot, state: &ViewState) -> Line<'static> {
    let (alive, dead) = stack(s);
    if alive.is_empty() {
        let mut text = if dead.is_empty() {
            format!("NOTHING RUNNING: no porter process under {}", s.root)
        } else {
            format!(
                "NO PORTER PROCESS ALIVE under {}; dead: {}",
                s.root,
                dead.join(", ")
            )
        };
        text.push_str(&format!(
            " — waiting for the stack (refreshing every {:.1} s)",
            state.interval_s
        ));
        return Line::styled(text, bad());
    }
    let mut spans = vec![Span::styled(
        format!("{} alive", alive.len()),
        good().add_modifier(Modifier::BOLD),
    )];
    if !dead.is_empty() {
        spans.push(Span::styled(format!("  dead: {}", dead.join(", ")), bad()));
    }
    // Stale topics whose publisher is (or was) there: a topic of an absent process is expected
    // to be silent.
    let present = |name: &str| {
        s.processes
            .iter()
            .any(|p| p.name == name && p.state != ProcessState::Absent)
    };
    let stale: Vec<&str> = s
        .topics
        .iter()
        .filter(|t| t.stale && present(t.publisher))
        .map(|t| t.name.strip_prefix("porter/").unwrap_or(t.name))
        .collect();
    if stale.is_empty() {
        spans.push(Span::styled("  no topic stale", good()));
    } else {
        spans.push(Span::styled(
            format!("  stale: {}", stale.join(", ")),
            bad(),
        ));
    }
    Line::from(spans)
}

fn state_style(state: ProcessState) -> Style {
    match state {
        ProcessState::Alive => good(),
        ProcessState::Dead => bad(),
        ProcessState::Unknown => warn(),
        ProcessState::Absent => dim(),
    }
}

use crate::format::pids;

fn processes_table(s: &Snapshot) -> Table<'static> {
    let rows = s.processes.iter().map(|p| {
        let note = if p.this_tool {
            "this tool"
        } else if !p.registered {
            "not porter"
        } else if p.state == ProcessState::Dead {
            "not cleaned"
        } else {
            ""
        };
        Row::new(vec![
            Cell::new(p.name.clone()),
            Cell::new(p.state.name()).style(state_style(p.state)),
            Cell::new(pids(p)),
            Cell::new(note).style(dim()),
        ])
    });
    Table::new(
        rows,
        [
            Constraint::Length(10),
            Constraint::Length(7),
            Constraint::Length(7),
            Constraint::Min(0),
        ],
    )
    .header(Row::new(["PROCESS", "STATE", "PID", ""]).style(bold()))
}

fn rate_style(t: &TopicRow) -> Style {
    match t.nominal_hz {
        Some(_) if t.measured_hz == 0.0 => dim(),
        Some(n) if (t.measured_hz - n).abs() > 0.2 * n => warn(),
        _ => Style::new(),
    }
}

fn topics_table(s: &Snapshot) -> Table<'static> {
    let rows = s.topics.iter().map(|t| {
        let (stale, stale_style) = match (t.stale_after_s, t.stale) {
            (None, _) => ("never", dim()),
            (Some(_), true) => ("yes", bad()),
            (Some(_), false) => ("no", good()),
        };
        let valid = match t.valid {
            None => Cell::new("-").style(dim()),
            Some(true) => Cell::new("yes").style(good()),
            Some(false) => Cell::new("no").style(warn()),
        };
        Row::new(vec![
            Cell::new(t.name),
            Cell::new(Line::from(opt(t.nominal_hz, |hz| format!("{hz:.1} Hz"))).right_aligned()),
            Cell::new(Line::from(format!("{:.1} Hz", t.measured_hz)).right_aligned())
                .style(rate_style(t)),
            Cell::new(Line::from(opt(t.age_s, ms)).right_aligned()),
            valid,
            Cell::new(stale).style(stale_style),
            Cell::new(Line::from(t.missed.to_string()).right_aligned()).style(if t.missed > 0 {
                warn()
            } else {
                Style::new()
            }),
        ])
    });
    Table::new(
        rows,
        [
            Constraint::Length(28),
            Constraint::Length(9),
            Constraint::Length(9),
            Constraint::Length(9),
            Constraint::Length(5),
            Constraint::Length(5),
            Constraint::Length(6),
        ],
    )
    .header(
        Row::new(vec![
            Cell::new("TOPIC"),
            Cell::new(Line::from("NOMINAL").right_aligned()),
            Cell::new(Line::from("RATE").right_aligned()),
            Cell::new(Line::from("AGE").right_aligned()),
            Cell::new("VALID"),
            Cell::new("STALE"),
            Cell::new(Line::from("MISSED").right_aligned()),
        ])
        .style(bold()),
    )
}

fn margin_style(margin: f64, q_y_max: f64) -> Style {
    if margin < 0.0 {
        bad()
    } else if margin < 0.2 * q_y_max {
        warn()
    } else {
        good()
    }
}

fn metres(m: f64) -> String {
    format!("{m:+.4} m")
}

/// q_y margins, MPC step time, solver status and fallback, the references.
fn mpc_lines(s: &Snapshot) -> Vec<Line<'static>> {
    let v = &s.values;
    let key = |k: &str| Span::styled(format!("{k:<12}"), bold());
    let mut margin = vec![key("q_y margin")];
    match v.q_y_margin {
        None => margin.push(Span::styled("- (no state estimate)", dim())),
        Some(m) => {
            margin.push(Span::styled(metres(m), margin_style(m, v.q_y_max)));
            margin.push(Span::raw(format!(
                "  q_y {} of ±{:.4} m",
                opt(v.q_y, metres),
                v.q_y_max
            )));
            if v.estimate_valid == Some(false) {
                margin.push(Span::styled("  estimate NOT valid", warn()));
            }
        }
    }
    let mut lines = vec![Line::from(margin)];
    let Some(m) = &v.mpc else {
        lines.push(Line::from(vec![
            key("MPC"),
            Span::styled("no reference received", bad()),
        ]));
        return lines;
    };
    let mut peak = vec![key("MPC peak")];
    match v.predicted_q_y_margin {
        Some(pm) => {
            peak.push(Span::styled(metres(pm), margin_style(pm, v.q_y_max)));
            peak.push(Span::raw(format!(
                "  predicted |q_y| {}",
                opt(m.predicted_q_y_peak, |p| format!("{p:.4} m"))
            )));
        }
        None => peak.push(Span::styled("- (nothing predicted)", dim())),
    }
    lines.push(Line::from(peak));
    lines.push(Line::from(vec![
        key("step time"),
        Span::raw(format!(
            "last {}  max {}",
            us(m.step_time_last_ns),
            opt(m.step_time_max_ns, us)
        )),
    ]));
    let usable = matches!(m.solver_status.as_str(), "solved" | "almost-solved");
    lines.push(Line::from(vec![
        key("solver"),
        Span::styled(
            m.solver_status.clone(),
            if usable { good() } else { warn() },
        ),
        Span::raw(format!(" ({} it)  ", m.iterations)),
        // The working set and its solves, the complete QP, or why the working set gave up.
        Span::styled(
            match m.solve_path.as_str() {
                // No clarabel solve: the working set's certified prediction answered.
                "working-set" if m.rounds == 0 => "ws certified".to_owned(),
                "working-set" => format!("ws×{}", m.rounds),
                "complete" => "qp".to_owned(),
                other => other.to_owned(),
            },
            if m.solve_path == "working-set" || m.solve_path == "complete" {
                good()
            } else {
                warn()
            },
        ),
        Span::raw("  fallback "),
        Span::styled(
            m.fallback.clone(),
            if m.fallback == "none" { good() } else { warn() },
        ),
    ]));
    let generator = vec![
        key("generator"),
        Span::raw(m.generator.clone()),
        Span::styled(
            format!("  {} unusable in the window", m.unusable_in_window),
            if m.unusable_in_window > 0 {
                warn()
            } else {
                Style::new()
            },
        ),
        Span::styled(if m.valid { "" } else { "  NOT valid" }, warn()),
    ];
    lines.push(Line::from(generator));
    lines.push(Line::from(vec![
        key("payload"),
        match &v.payload {
            None => Span::styled("no estimate".to_owned(), dim()),
            Some(p) => Span::styled(
                format!(
                    "{:.2} ± {:.2} kg {}{}, {:+.3} kg·m{}",
                    p.mass,
                    p.std,
                    p.status,
                    if p.fault { " (FAULT)" } else { "" },
                    p.moment,
                    if p.moment_identified { "" } else { "?" }
                ),
                if p.confident {
                    good()
                } else if p.fault {
                    bad()
                } else {
                    warn()
                },
            ),
        },
        Span::raw(format!(
            "  plans with {:.2} kg, {:+.3} kg·m ({}){}",
            m.planned_payload_mass,
            m.planned_payload_moment,
            m.payload_plan,
            if m.excitation { "  wiggle" } else { "" }
        )),
    ]));
    lines.push(Line::from(vec![
        key("references"),
        Span::raw(format!(
            "θ {:+.4} rad  ω {:+.4} rad/s",
            m.theta_ref, m.omega_ref
        )),
    ]));
    lines
}

/// `STALE: newest 600.0 ms old` when the topic's newest sample is past its deadline (nothing
/// when none was ever received: the panel says so itself).
fn stale_note(s: &Snapshot, name: &str) -> Option<Span<'static>> {
    topic(s, name)
        .filter(|t| t.stale)
        .and_then(|t| t.age_s)
        .map(|age| Span::styled(format!("STALE: newest {} old", ms(age)), bad()))
}

fn cia402_style(state: &str) -> Style {
    match state {
        "operation-enabled" | "n/a" => good(),
        "fault" | "fault-reaction-active" | "quick-stop-active" => bad(),
        _ => warn(),
    }
}

fn heartbeat(d: &crate::snapshot::DriveView) -> (String, Style) {
    if d.heartbeat_lost {
        ("LOST".to_owned(), bad())
    } else {
        (opt(d.heartbeat_age_s, ms), Style::new())
    }
}

/// canio's phase, quick stop and bus state; `stale_of` adds the drive status's staleness (the
/// compact layout, which has no panel title to carry it).
fn canio_head(stale_of: Option<&Snapshot>, c: &crate::snapshot::CanioView) -> Line<'static> {
    let mut line = Line::from(vec![
        Span::raw(format!("phase {}  quick stop ", c.phase)),
        Span::styled(
            c.quick_stop_reason.clone(),
            if c.quick_stop_reason == "none" {
                good()
            } else {
                bad()
            },
        ),
        Span::raw("  bus "),
        Span::styled(
            c.bus_state.clone(),
            if c.bus_state == "error-active" {
                good()
            } else {
                warn()
            },
        ),
        Span::styled(if c.valid { "" } else { "  NOT valid" }, warn()),
    ]);
    if let Some(note) = stale_of.and_then(|s| stale_note(s, porter_topics::DRIVE_STATUS.name())) {
        line.spans.extend([Span::raw("  "), note]);
    }
    line
}

fn drives_table(c: &crate::snapshot::CanioView) -> Table<'static> {
    let rows = c.drives.iter().map(|d| {
        let (hb, hb_style) = heartbeat(d);
        Row::new(vec![
            Cell::new(d.role),
            Cell::new(Line::from(d.node_id.to_string()).right_aligned()),
            Cell::new(d.nmt.clone()),
            Cell::new(d.cia402.clone()).style(cia402_style(&d.cia402)),
            Cell::new(format!("0x{:04x}", d.statusword)),
            Cell::new(format!("0x{:04x}", d.last_emcy_code)).style(if d.last_emcy_code != 0 {
                bad()
            } else {
                Style::new()
            }),
            Cell::new(format!("0x{:02x}", d.last_emcy_error_register)),
            Cell::new(Line::from(d.emcy_count.to_string()).right_aligned()),
            Cell::new(Line::from(hb).right_aligned()).style(hb_style),
        ])
    });
    Table::new(
        rows,
        [
            Constraint::Length(11),
            Constraint::Length(4),
            Constraint::Length(15),
            Constraint::Length(22),
            Constraint::Length(10),
            Constraint::Length(9),
            Constraint::Length(4),
            Constraint::Length(5),
            Constraint::Length(9),
        ],
    )
    .header(
        Row::new(vec![
            Cell::new("DRIVE"),
            Cell::new(Line::from("NODE").right_aligned()),
            Cell::new("NMT"),
            Cell::new("CIA 402"),
            Cell::new("STATUSWORD"),
            Cell::new("LAST EMCY"),
            Cell::new("REG"),
            Cell::new(Line::from("EMCYS").right_aligned()),
            Cell::new(Line::from("HEARTBEAT").right_aligned()),
        ])
        .style(bold()),
    )
}

/// canio's bus-wide counters as `name value` pairs; error counters above zero stand out.
fn bus_counters(c: &crate::snapshot::CanioView) -> Vec<(&'static str, u64, bool)> {
    let b = &c.bus_counters;
    vec![
        ("frames rx", b.frames_rx, false),
        ("frames tx", b.frames_tx, false),
        ("error frames", b.error_frames, true),
        ("bus-off", b.bus_off_events, true),
        ("reopens", b.reopens, true),
        ("tx dropped", b.tx_dropped, true),
        ("rx dropped", b.rx_dropped, true),
        ("malformed", b.malformed, true),
        ("unknown id", b.unknown_id, true),
        ("sdo aborts", b.sdo_aborts, true),
        ("incomplete", b.incomplete_cycles, true),
        ("emcys", b.emcys, true),
    ]
}

fn counter_span(name: &str, value: u64, is_error: bool, width: usize) -> Span<'static> {
    let text = format!("{name} {value}");
    let style = if is_error && value > 0 {
        warn()
    } else {
        Style::new()
    };
    Span::styled(format!("{text:<width$}"), style)
}

fn bus_lines(s: &Snapshot, per_line: usize) -> Vec<Line<'static>> {
    let Some(c) = &s.values.canio else {
        return vec![Line::styled("no drive status received", bad())];
    };
    let mut lines = vec![Line::from(vec![
        Span::raw("state "),
        Span::styled(
            c.bus_state.clone(),
            if c.bus_state == "error-active" {
                good()
            } else {
                warn()
            },
        ),
    ])];
    for chunk in bus_counters(c).chunks(per_line.max(1)) {
        lines.push(Line::from(
            chunk
                .iter()
                .map(|&(n, v, e)| counter_span(n, v, e, 22))
                .collect::<Vec<_>>(),
        ));
    }
    lines
}

fn panel(title: &str) -> Block<'static> {
    Block::bordered().title(Span::styled(format!(" {title} "), bold()))
}

/// A panel whose title also says that its topic is stale.
fn panel_of(title: &str, s: &Snapshot, topic: &str) -> Block<'static> {
    let block = panel(title);
    match stale_note(s, topic) {
        Some(note) => block.title(Line::from(vec![Span::raw(" "), note, Span::raw(" ")])),
        None => block,
    }
}

fn wide(s: &Snapshot, mut rest: Rect, buf: &mut Buffer) {
    let rows = (s.processes.len().max(s.topics.len()) as u16).saturating_add(3);
    let [procs, topics] = Layout::horizontal([Constraint::Length(40), Constraint::Min(0)])
        .areas(take(&mut rest, rows));
    processes_table(s)
        .block(panel("PROCESSES"))
        .render(procs, buf);
    topics_table(s).block(panel("TOPICS")).render(topics, buf);

    let [mpc, bus] =
        Layout::horizontal([Constraint::Length(56), Constraint::Min(0)]).areas(take(&mut rest, 8));
    Paragraph::new(mpc_lines(s))
        .block(panel_of(
            "MPC · q_y",
            s,
            porter_topics::MPC_REFERENCE.name(),
        ))
        .render(mpc, buf);
    Paragraph::new(bus_lines(s, 3))
        .block(panel("BUS · canio counters"))
        .render(bus, buf);

    let drives = take(&mut rest, 8);
    match &s.values.canio {
        None => Paragraph::new(Line::styled("no drive status received", bad()))
            .block(panel("DRIVES"))
            .render(drives, buf),
        Some(c) => {
            let block = panel_of("DRIVES", s, porter_topics::DRIVE_STATUS.name());
            let mut inner = block.inner(drives);
            block.render(drives, buf);
            canio_head(None, c).render(take(&mut inner, 1), buf);
            drives_table(c).render(inner, buf);
        }
    }
}

fn section(name: &str) -> Span<'static> {
    Span::styled(format!("{name:<10}"), bold())
}

fn compact(s: &Snapshot, mut rest: Rect, buf: &mut Buffer) {
    let topics_h = (s.topics.len() as u16).saturating_add(1);
    topics_table(s).render(take(&mut rest, topics_h), buf);

    let mut procs = vec![section("processes")];
    for p in &s.processes {
        procs.push(Span::raw(format!("{} ", p.name)));
        procs.push(Span::styled(p.state.name(), state_style(p.state)));
        procs.push(Span::raw("  "));
    }
    Paragraph::new(Line::from(procs))
        .wrap(Wrap { trim: true })
        .render(take(&mut rest, 2), buf);

    let v = &s.values;
    let mut mpc = vec![
        section("q_y"),
        Span::raw("margin "),
        match v.q_y_margin {
            Some(m) => Span::styled(metres(m), margin_style(m, v.q_y_max)),
            None => Span::styled("-", dim()),
        },
        Span::raw(format!(
            " (MPC peak {})  ",
            opt(v.predicted_q_y_margin, metres)
        )),
    ];
    match &v.mpc {
        None => mpc.push(Span::styled("MPC: no reference received", bad())),
        Some(m) => mpc.push(Span::raw(format!(
            "MPC {} ({} it, {}), fallback {}, step {} (max {}), {} unusable",
            m.solver_status,
            m.iterations,
            m.solve_path,
            m.fallback,
            us(m.step_time_last_ns),
            opt(m.step_time_max_ns, us),
            m.unusable_in_window
        ))),
    }
    if let Some(note) = stale_note(s, porter_topics::MPC_REFERENCE.name()) {
        mpc.extend([Span::raw("  "), note]);
    }
    Paragraph::new(Line::from(mpc))
        .wrap(Wrap { trim: true })
        .render(take(&mut rest, 2), buf);

    let Some(c) = &v.canio else {
        Line::from(vec![
            section("drives"),
            Span::styled("no drive status received", bad()),
        ])
        .render(take(&mut rest, 1), buf);
        return;
    };
    let mut head = canio_head(Some(s), c);
    head.spans.insert(0, section("canio"));
    head.render(take(&mut rest, 1), buf);
    for d in &c.drives {
        let (hb, hb_style) = heartbeat(d);
        Line::from(vec![
            Span::raw(format!("{:<11} {:<15} ", d.role, d.nmt)),
            Span::styled(format!("{:<22}", d.cia402), cia402_style(&d.cia402)),
            Span::styled(
                format!(" EMCY 0x{:04x} ({})", d.last_emcy_code, d.emcy_count),
                if d.last_emcy_code != 0 {
                    bad()
                } else {
                    Style::new()
                },
            ),
            Span::raw(" hb "),
            Span::styled(hb, hb_style),
        ])
        .render(take(&mut rest, 1), buf);
    }
    let mut bus = vec![section("bus")];
    bus.extend(
        bus_counters(c)
            .into_iter()
            .filter(|&(_, _, e)| e)
            .map(|(n, v, e)| counter_span(n, v, e, 0))
            .flat_map(|span| [span, Span::raw("  ")]),
    );
    Paragraph::new(Line::from(bus))
        .wrap(Wrap { trim: true })
        .render(take(&mut rest, 2), buf);
}
