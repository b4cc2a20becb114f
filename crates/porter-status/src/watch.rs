//! `porter-status --watch`: the shell around [`porter_status::view`]. It owns the terminal (raw
//! mode, alternate screen, restored on every way out: return, error, panic), keeps one
//! [`Probe`] — the node `status` and its subscribers — open for the whole session, drains it
//! every [`TICK`] while waiting for keys, and at each refresh builds a [`Snapshot`] of the
//! newest window ([`Windows`]) and draws it.

use std::io::{IsTerminal, Stdout, Write};
use std::time::{Duration, Instant, SystemTime};

use anyhow::Context;
use porter_status::view::{self, ViewState};
use porter_status::windows::{Windows, intervals_per_window};
use porter_status::{Probe, Settings, Snapshot};
use porter_topics::{IpcConfig, monotonic_ns, termination_requested};
use ratatui::Terminal;
use ratatui::backend::CrosstermBackend;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use ratatui::crossterm::{cursor, execute, terminal};

/// How often the subscribers are drained (and SIGTERM looked at) between key presses: well
/// inside the smallest subscriber buffer (8 samples of the 100 Hz safety state = 80 ms).
const TICK: Duration = Duration::from_millis(20);

/// Most windows open at once (a window of `--window` spans this many `--interval`s at most).
pub const MAX_INTERVALS_PER_WINDOW: usize = 20;

/// Raw mode and the alternate screen for as long as it lives.
struct Screen {
    terminal: Terminal<CrosstermBackend<Stdout>>,
}

fn restore() {
    // Best effort, every step: this runs on the way out, also from the panic hook.
    let _ = terminal::disable_raw_mode();
    let mut out = std::io::stdout();
    let _ = execute!(out, terminal::LeaveAlternateScreen, cursor::Show);
    let _ = out.flush();
}

impl Screen {
    fn enter() -> anyhow::Result<Self> {
        // A panic restores the terminal before its message is printed (the unwinding drop of
        // the Screen then restores again, harmlessly).
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            restore();
            previous(info);
        }));
        terminal::enable_raw_mode().context("cannot switch the terminal to raw mode")?;
        let rest = execute!(std::io::stdout(), terminal::EnterAlternateScreen)
            .context("cannot enter the alternate screen")
            .and_then(|()| {
                Terminal::new(CrosstermBackend::new(std::io::stdout()))
                    .context("cannot read the terminal size")
            });
        match rest {
            Ok(terminal) => Ok(Self { terminal }),
            Err(e) => {
                restore();
                Err(e)
            }
        }
    }
}

impl Drop for Screen {
    fn drop(&mut self) {
        restore();
    }
}

fn is_quit(k: &KeyEvent) -> bool {
    k.kind == KeyEventKind::Press
        && match k.code {
            KeyCode::Char('q') | KeyCode::Char('Q') | KeyCode::Esc => true,
            KeyCode::Char('c') => k.modifiers.contains(KeyModifiers::CONTROL),
            _ => false,
        }
}

/// What the key events since the last look ask for.
#[derive(Debug, Default)]
struct Input {
    quit: bool,
    redraw: bool,
}

/// Waits up to `timeout` for input, then takes every pending event without waiting again.
fn input(timeout: Duration) -> anyhow::Result<Input> {
    let mut got = Input::default();
    let mut wait = timeout;
    while event::poll(wait).context("reading the terminal")? {
        match event::read().context("reading the terminal")? {
            Event::Key(k) if is_quit(&k) => got.quit = true,
            Event::Resize(..) => got.redraw = true,
            _ => {}
        }
        wait = Duration::ZERO;
    }
    Ok(got)
}

fn draw(screen: &mut Screen, snapshot: Option<&Snapshot>, state: &ViewState) -> anyhow::Result<()> {
    screen
        .terminal
        .draw(|f| view::draw(f, snapshot, state))
        .map(|_| ())
        .context("drawing the screen")
}

fn unix_now_s() -> Option<u64> {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .ok()
        .map(|d| d.as_secs())
}

/// Runs the live view until q / Esc / Ctrl-C (or SIGTERM / SIGINT).
pub fn run(ipc: &IpcConfig, settings: &Settings, interval: Duration) -> anyhow::Result<()> {
    anyhow::ensure!(
        std::io::stdout().is_terminal(),
        "--watch draws on a terminal, and stdout is not one; use --json for a script"
    );
    // main checked it against MAX_INTERVALS_PER_WINDOW.
    let per_view = intervals_per_window(settings.window.as_secs_f64(), interval.as_secs_f64());
    // Opened before the screen, so a failure prints on the ordinary terminal.
    let probe = Probe::open(ipc)?;
    let mut windows = Windows::new(probe.observations(settings, monotonic_ns()), per_view);
    let mut state = ViewState {
        root: ipc.root().to_owned(),
        interval_s: interval.as_secs_f64(),
        ..ViewState::default()
    };
    let mut snapshot: Option<Snapshot> = None;

    // iceoryx2 logs to stderr, which is this terminal: inside the screen its lines would tear
    // the picture. Errors still reach the screen (and stderr after it) through the Results.
    if std::io::stderr().is_terminal() {
        iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Fatal);
    }
    let mut screen = Screen::enter()?;
    draw(&mut screen, None, &state)?;

    let mut next_refresh = Instant::now() + interval;
    let mut error: Option<String> = None;
    let mut nodes = Vec::new();
    loop {
        if termination_requested().is_some() {
            return Ok(());
        }
        let now = Instant::now();
        if now >= next_refresh {
            if let Err(e) = probe.drain(windows.open_mut()) {
                error = Some(e.to_string());
            }
            let mut obs = windows.refresh(monotonic_ns());
            match probe.conclude(&mut obs) {
                Ok(()) => nodes.clone_from(&obs.nodes),
                // Keep showing the last node list read rather than an empty one.
                Err(e) => {
                    obs.nodes.clone_from(&nodes);
                    error = Some(e.to_string());
                }
            }
            snapshot = Some(Snapshot::build(&obs));
            state.refreshed_unix_s = unix_now_s();
            state.refreshes += 1;
            state.error = error.take();
            draw(&mut screen, snapshot.as_ref(), &state)?;
            // After a stall (a suspended terminal, a loaded machine) start again from now
            // rather than refreshing in a burst.
            next_refresh += interval;
            if next_refresh <= now {
                next_refresh = now + interval;
            }
            continue;
        }
        let keys = input(TICK.min(next_refresh - now))?;
        if keys.quit {
            return Ok(());
        }
        if keys.redraw {
            draw(&mut screen, snapshot.as_ref(), &state)?;
        }
        if let Err(e) = probe.drain(windows.open_mut()) {
            error = Some(e.to_string());
        }
    }
}
