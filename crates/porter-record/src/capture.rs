//! The live recording loop: a subscriber of every registry topic, drained every few
//! milliseconds from a WaitSet, each sample's JSON handed to a writer thread that owns the
//! [`Recorder`] (so compressing a chunk or a slow disk never holds up the draining).
//!
//! The streams buffer 128 samples per subscriber (256 ms at 500 Hz): a recorder the scheduler
//! stalls for less loses nothing. What a subscriber did miss shows as a jump in `header.seq`,
//! is warned about on stderr as it happens and counted per channel in the file's summary.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::Duration;

use porter_topics::{
    AnySubscriber, CallbackProgression, Exit, Header, IpcConfig, IpcNode, TopicsError,
    monotonic_ns, run as run_waitset, waitset,
};

use crate::RecordError;
use crate::record::{Recorder, RecorderOptions, RecordingInfo, RecordingSummary};

/// The recorder's iceoryx2 node name (it publishes nothing).
pub const NODE_NAME: &str = porter_topics::process::RECORD;

/// How often the subscribers are drained.
pub const WAKE: Duration = Duration::from_millis(5);

/// How `porter-record record` runs.
#[derive(Debug, Clone)]
pub struct CaptureOptions {
    pub path: PathBuf,
    /// Stop after this long (None: until SIGTERM / SIGINT).
    pub duration: Option<Duration>,
    pub recorder: RecorderOptions,
    /// A progress line on stderr each second.
    pub progress: bool,
}

/// Why the capture failed.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error(transparent)]
    Topics(#[from] TopicsError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("{path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the writer thread stopped unexpectedly")]
    WriterGone,
}

/// What a capture gave.
#[derive(Debug, Clone)]
pub struct Captured {
    pub summary: RecordingSummary,
    pub file_bytes: u64,
    /// Recorder start to stop [s].
    pub duration_s: f64,
}

enum ToWriter {
    Sample {
        topic: usize,
        header: Header,
        json: Vec<u8>,
    },
    Finish {
        ended_monotonic_ns: u64,
        reason: String,
    },
}

type WriterResult = Result<RecordingSummary, RecordError>;

fn spawn_writer(
    recorder: Recorder<BufWriter<File>>,
) -> Result<(mpsc::Sender<ToWriter>, JoinHandle<WriterResult>), std::io::Error> {
    let (tx, rx) = mpsc::channel::<ToWriter>();
    let handle = std::thread::Builder::new()
        .name("porter-record-writer".into())
        .spawn(move || -> WriterResult {
            let mut recorder = recorder;
            for msg in rx {
                match msg {
                    ToWriter::Sample {
                        topic,
                        header,
                        json,
                    } => recorder.write(topic, &header, &json)?,
                    ToWriter::Finish {
                        ended_monotonic_ns,
                        reason,
                    } => {
                        let (summary, w) = recorder.finish(ended_monotonic_ns, &reason)?;
                        let file = w
                            .into_inner()
                            .map_err(|e| RecordError::Write(mcap::McapError::Io(e.into_error())))?;
                        file.sync_all()
                            .map_err(|e| RecordError::Write(mcap::McapError::Io(e)))?;
                        return Ok(summary);
                    }
                }
            }
            Err(RecordError::Write(mcap::McapError::Io(
                std::io::Error::other("the recording loop ended without finishing the file"),
            )))
        })?;
    Ok((tx, handle))
}

fn file_size(path: &Path) -> u64 {
    std::fs::metadata(path).map_or(0, |m| m.len())
}

fn signal_name(signal: i32) -> String {
    match signal {
        libc::SIGTERM => "SIGTERM".to_owned(),
        libc::SIGINT => "SIGINT".to_owned(),
        n => format!("signal {n}"),
    }
}

/// Drains every subscriber into the writer; warns when a topic's missed count grew.
fn drain_all(
    subs: &[Box<dyn AnySubscriber>],
    tx: &mpsc::Sender<ToWriter>,
    missed: &mut [u64],
    sent: &mut u64,
) -> Result<(), CaptureError> {
    let mut gone = false;
    for (topic, sub) in subs.iter().enumerate() {
        sub.drain_json(&mut |header, json| {
            let msg = ToWriter::Sample {
                topic,
                header: *header,
                json: json.as_bytes().to_vec(),
            };
            if tx.send(msg).is_err() {
                gone = true;
            } else {
                *sent += 1;
            }
        })?;
        let now_missed = sub.stats().missed;
        if now_missed > missed[topic] {
            tracing::warn!(
                topic = sub.spec().name,
                missed = now_missed - missed[topic],
                missed_total = now_missed,
                "samples lost: the recorder fell behind (its subscriber buffer of {} overflowed)",
                sub.spec().qos.subscriber_buffer
            );
            missed[topic] = now_missed;
        }
    }
    if gone {
        return Err(CaptureError::WriterGone);
    }
    Ok(())
}

/// Records every registry topic under `ipc` until SIGTERM / SIGINT or the duration.
pub fn capture(
    ipc: &IpcConfig,
    info: RecordingInfo,
    opt: &CaptureOptions,
) -> Result<Captured, CaptureError> {
    let io_err = |source| CaptureError::Io {
        path: opt.path.clone(),
        source,
    };
    // The ports first: a missing root leaves no file behind.
    let node = IpcNode::open(NODE_NAME, ipc)?;
    let subs = node.all_subscribers()?;
    let file = File::create(&opt.path).map_err(io_err)?;
    let recorder = Recorder::new(BufWriter::new(file), &info, opt.recorder)?;
    let (tx, writer) = spawn_writer(recorder).map_err(io_err)?;
    let ws = waitset()?;
    let tick = ws
        .attach_interval(WAKE)
        .map_err(|source| TopicsError::Attach {
            what: "the recorder's interval",
            source,
        })?;
    let started = info.started_monotonic_ns;
    tracing::info!(
        file = %opt.path.display(),
        topics = subs.len(),
        duration_s = opt.duration.map(|d| d.as_secs_f64()),
        compression = opt.recorder.compression.name(),
        "recording"
    );
    let mut missed = vec![0u64; subs.len()];
    let mut sent = 0u64;
    let mut fault: Option<CaptureError> = None;
    let mut by_duration = false;
    let mut next_progress = started + 1_000_000_000;
    let exit = run_waitset(&ws, |id| {
        if !id.has_event_from(&tick) {
            return CallbackProgression::Continue;
        }
        if let Err(e) = drain_all(&subs, &tx, &mut missed, &mut sent) {
            fault = Some(e);
            return CallbackProgression::Stop;
        }
        let now = monotonic_ns();
        if opt.progress && now >= next_progress {
            next_progress = now + 1_000_000_000;
            eprintln!(
                "porter-record: {:.0} s, {sent} messages, {} bytes written, missed {}",
                (now - started) as f64 * 1e-9,
                file_size(&opt.path),
                missed.iter().sum::<u64>()
            );
        }
        if opt
            .duration
            .is_some_and(|d| now.saturating_sub(started) >= d.as_nanos() as u64)
        {
            by_duration = true;
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    // What arrived since the last wake-up, then the file's end.
    let last = drain_all(&subs, &tx, &mut missed, &mut sent);
    let ended = monotonic_ns();
    let reason = match &exit {
        Ok(Exit::Terminated { signal }) => signal_name(*signal),
        Ok(Exit::Stopped) if by_duration => "duration".to_owned(),
        Ok(Exit::Stopped) => "error".to_owned(),
        Err(_) => "error".to_owned(),
    };
    let finish = tx.send(ToWriter::Finish {
        ended_monotonic_ns: ended,
        reason,
    });
    drop(tx);
    let written = writer.join().map_err(|_| CaptureError::WriterGone)?;
    drop(tick);
    drop(ws);
    drop(subs);
    drop(node);
    // The writer's own error says why it stopped; then the loop's.
    let summary = written?;
    if let Some(e) = fault {
        return Err(e);
    }
    exit?;
    last?;
    finish.map_err(|_| CaptureError::WriterGone)?;
    Ok(Captured {
        file_bytes: file_size(&opt.path),
        duration_s: ended.saturating_sub(started) as f64 * 1e-9,
        summary,
    })
}
