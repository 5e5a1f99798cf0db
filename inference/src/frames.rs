//! The frame loop both model processes share: sleep in an iceoryx2 WaitSet on the frame topic's
//! listener (no unbounded busy polling) plus a periodic wake for shutdown checks and summaries,
//! always take the newest frame, and count the frames never looked at. Once frames come at a
//! steady rate the loop spins for a short budget across each expected arrival
//! (`DUALDRIVE_SPIN_US`, default [`schemas::DEFAULT_SPIN`], 0 = off) so the frame is taken
//! without the wake-up latency of a sleeping process.

use std::fmt::{Debug, Display};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::prelude::*;
use schemas::{
    ArrivalPredictor, BrakeCommand, Frame, Inbox, Ipc, IpcNode, OpenError, ReceiveError,
    SteerCommand, Topic,
};

use crate::{Every, LatencyWindow, Summary};

/// Why the frame loop stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum FrameLoopError<E: Debug + Display> {
    #[error("cannot create the WaitSet: {0}")]
    WaitSet(String),
    #[error("cannot attach {what} to the WaitSet: {detail}")]
    Attach { what: &'static str, detail: String },
    #[error("WaitSet wait failed: {0}")]
    Wait(String),
    #[error(transparent)]
    Receive(#[from] ReceiveError),
    #[error("{0}")]
    Handler(E),
}

/// Counts frames that were never processed, from the sequence numbers (this also counts frames
/// the subscriber's buffer overwrote), falling back to the drain count when the sequence restarts
/// (a restarted frame-server).
#[derive(Debug, Clone, Default)]
pub struct SkipCounter {
    last_seq: Option<u64>,
    pub total: u64,
}

impl SkipCounter {
    /// Frames skipped before `seq`; `drained` is how many older frames the drain dropped.
    pub fn observe(&mut self, seq: u64, drained: u64) -> u64 {
        let skipped = match self.last_seq {
            Some(last) if seq > last => (seq - last - 1).max(drained),
            _ => drained,
        };
        self.last_seq = Some(seq);
        self.total += skipped;
        skipped
    }
}

/// What woke the loop.
pub enum Wake<'a> {
    /// The newest frame and how many frames before it were never processed.
    Frame { frame: &'a Frame, skipped: u64 },
    /// The periodic wake (no new frame).
    Tick,
}

/// Runs until `running` turns false (checked at least every `tick`) or `handle` fails; sleeps in
/// the WaitSet without spinning (see [`run_frame_loop_spin`]).
pub fn run_frame_loop<E: Debug + Display>(
    inbox: &Inbox<Frame>,
    tick: Duration,
    running: &AtomicBool,
    handle: impl FnMut(Wake<'_>) -> Result<(), E>,
) -> Result<(), FrameLoopError<E>> {
    run_frame_loop_spin(inbox, tick, Duration::ZERO, running, handle).map(|_| ())
}

/// How the spin-then-block wait did over a whole run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SpinReport {
    /// Frames that arrived while spinning (no wake-up paid).
    pub caught: u64,
    /// Frames found after a wake-up (early, late, or while the process was busy).
    pub woken: u64,
}

/// Like [`run_frame_loop`], with a spin-then-block wait ([`Inbox::wait_expected`]) when `spin`
/// is not zero: once the frames arrive at a steady rate, the loop sleeps until `spin / 2` before
/// the next expected frame, polls the subscriber for at most `spin` across the expected arrival
/// (so a frame that arrives then is taken without the sleeping receiver's wake-up latency, ~60 µs
/// on a VM), and then sleeps in the WaitSet again. CPU use is bounded by `spin` per frame (100 µs at
/// 30 fps is 0.3% of a core); frames that come early or late are woken as before.
pub fn run_frame_loop_spin<E: Debug + Display>(
    inbox: &Inbox<Frame>,
    tick: Duration,
    spin: Duration,
    running: &AtomicBool,
    mut handle: impl FnMut(Wake<'_>) -> Result<(), E>,
) -> Result<SpinReport, FrameLoopError<E>> {
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| FrameLoopError::WaitSet(format!("{e:?}")))?;
    let _frames =
        waitset
            .attach_notification(inbox.listener())
            .map_err(|e| FrameLoopError::Attach {
                what: "the frame listener",
                detail: format!("{e:?}"),
            })?;
    let _tick = waitset
        .attach_interval(tick)
        .map_err(|e| FrameLoopError::Attach {
            what: "the periodic wake",
            detail: format!("{e:?}"),
        })?;
    if !spin.is_zero() {
        // The last stretch before a spin window is a precise sleep.
        schemas::set_timer_slack(Duration::from_micros(5));
    }
    let mut predictor = ArrivalPredictor::new();
    let mut skips = SkipCounter::default();
    while running.load(Ordering::SeqCst) {
        if spin.is_zero() {
            waitset
                .wait_and_process_once(|_| CallbackProgression::Stop)
                .map_err(|e| FrameLoopError::Wait(format!("{e:?}")))?;
        } else {
            inbox.wait_expected(&waitset, &mut predictor, spin, tick)?;
        }
        if !running.load(Ordering::SeqCst) {
            break;
        }
        match inbox.latest()? {
            Some(latest) => {
                let frame: &Frame = &latest.sample;
                let skipped = skips.observe(frame.seq, latest.skipped);
                handle(Wake::Frame { frame, skipped }).map_err(FrameLoopError::Handler)?;
            }
            None => handle(Wake::Tick).map_err(FrameLoopError::Handler)?,
        }
    }
    let (caught, woken) = predictor.counts();
    let report = SpinReport { caught, woken };
    Ok(report)
}

/// The counters both model processes keep for their periodic summary: frames processed, skipped
/// and invalid in the current window (and in total), and the latencies of the model run, of the
/// process's own stage around it (input preparation or post-processing), from capture to the
/// start of processing and from capture to publishing.
pub struct FrameStats {
    window_start: Instant,
    pub processed: u64,
    pub skipped: u64,
    pub invalid: u64,
    pub inference: LatencyWindow,
    pub stage: LatencyWindow,
    pub capture_to_start: LatencyWindow,
    pub capture_to_publish: LatencyWindow,
    pub total_processed: u64,
    pub total_skipped: u64,
}

/// One summary window of [`FrameStats`], taken by [`FrameStats::take`].
pub struct WindowSummary {
    /// Processed frames per second over the window, formatted with one decimal.
    pub fps: String,
    pub processed: u64,
    pub skipped: u64,
    pub invalid: u64,
    pub inference: Summary,
    pub stage: Summary,
    pub capture_to_start: Summary,
    pub capture_to_publish: Summary,
    pub total_processed: u64,
    pub total_skipped: u64,
}

impl Default for FrameStats {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameStats {
    pub fn new() -> Self {
        Self {
            window_start: Instant::now(),
            processed: 0,
            skipped: 0,
            invalid: 0,
            inference: LatencyWindow::new(4096),
            stage: LatencyWindow::new(4096),
            capture_to_start: LatencyWindow::new(4096),
            capture_to_publish: LatencyWindow::new(4096),
            total_processed: 0,
            total_skipped: 0,
        }
    }

    /// Counts a frame whose processing starts now, `skipped` frames after the previous one.
    pub fn start_frame(&mut self, frame: &Frame, skipped: u64) {
        let start_us = schemas::monotonic_ns().saturating_sub(frame.capture_ns) / 1000;
        self.capture_to_start
            .record(u32::try_from(start_us).unwrap_or(u32::MAX));
        self.processed += 1;
        self.total_processed += 1;
        self.skipped += skipped;
        self.total_skipped += skipped;
    }

    /// Records the capture-to-publish latency of a published command.
    pub fn published(&mut self, command: &impl Published) {
        let us = command
            .publish_ns()
            .saturating_sub(command.frame_capture_ns())
            / 1000;
        self.capture_to_publish
            .record(u32::try_from(us).unwrap_or(u32::MAX));
    }

    /// The window so far; starts the next one.
    pub fn take(&mut self) -> WindowSummary {
        let secs = self.window_start.elapsed().as_secs_f64();
        let summary = WindowSummary {
            fps: format!("{:.1}", self.processed as f64 / secs.max(1e-9)),
            processed: self.processed,
            skipped: self.skipped,
            invalid: self.invalid,
            inference: self.inference.take(),
            stage: self.stage.take(),
            capture_to_start: self.capture_to_start.take(),
            capture_to_publish: self.capture_to_publish.take(),
            total_processed: self.total_processed,
            total_skipped: self.total_skipped,
        };
        self.window_start = Instant::now();
        self.processed = 0;
        self.skipped = 0;
        self.invalid = 0;
        summary
    }
}

/// A process's statistics: the shared [`FrameStats`] and how the process logs its summary.
pub trait ProcessStats {
    fn frames(&mut self) -> &mut FrameStats;
    /// Logs the summary of the current window and starts the next one.
    fn log(&mut self);
}

/// A command published once per processed frame.
pub trait Published: Debug + Copy + ZeroCopySend + 'static {
    fn frame_capture_ns(&self) -> u64;
    fn publish_ns(&self) -> u64;
}

impl Published for SteerCommand {
    fn frame_capture_ns(&self) -> u64 {
        self.frame_capture_ns
    }
    fn publish_ns(&self) -> u64 {
        self.publish_ns
    }
}

impl Published for BrakeCommand {
    fn frame_capture_ns(&self) -> u64 {
        self.frame_capture_ns
    }
    fn publish_ns(&self) -> u64 {
        self.publish_ns
    }
}

/// How a model process serves: its name (for the log), its iceoryx2 node, the topic it publishes
/// and its loop timing.
pub struct Service<'a, C: Published> {
    /// The binary's name, e.g. `steer-proc`.
    pub name: &'a str,
    pub node_name: &'a str,
    /// Opens the topic the commands go to.
    pub output: fn(&IpcNode) -> Result<Topic<C>, OpenError>,
    /// What a published message is, for the error when publishing fails (e.g. `steering command`).
    pub command: &'a str,
    /// Milliseconds between wake-ups without frames (at least 1).
    pub tick_ms: u64,
    /// Seconds between summaries in the log (0 or invalid = never).
    pub summary_secs: f64,
}

/// The periodic summary timer for `secs` (none for 0 or a value that is not a duration).
pub fn summary_timer(secs: f64) -> Option<Every> {
    Duration::try_from_secs_f64(secs)
        .ok()
        .filter(|d| !d.is_zero())
        .map(Every::new)
}

/// Runs a model process until SIGINT/SIGTERM: opens the node, the frame topic and the command
/// topic, calls `ready` (to log that it is ready), then turns every newest frame into one
/// command with `process` and publishes it, logging a summary every `summary_secs` and once at
/// the end.
pub fn serve<C: Published, S: ProcessStats>(
    service: &Service<'_, C>,
    stats: &mut S,
    ready: impl FnOnce(),
    mut process: impl FnMut(&Frame, u64, &mut S) -> C,
) -> anyhow::Result<()> {
    let running = crate::process::shutdown_flag()?;
    let node = schemas::create_node(service.node_name).context("cannot start iceoryx2")?;
    let frames = schemas::frames(&node)?.subscriber()?;
    let output = (service.output)(&node)?.publisher()?;
    ready();

    // The first window starts when the process is ready, not when `stats` was made.
    stats.frames().window_start = Instant::now();
    let mut summary = summary_timer(service.summary_secs);
    let spin = schemas::spin_budget_from_env();
    tracing::info!(
        spin_us = spin.as_micros() as u64,
        "frame wait: spin-then-block ({} to change, 0 = sleep only)",
        schemas::SPIN_ENV
    );
    let report = run_frame_loop_spin(
        &frames,
        Duration::from_millis(service.tick_ms.max(1)),
        spin,
        &running,
        |wake| -> anyhow::Result<()> {
            if let Wake::Frame { frame, skipped } = wake {
                let command = process(frame, skipped, stats);
                output
                    .send(command)
                    .with_context(|| format!("cannot publish the {}", service.command))?;
                stats.frames().published(&command);
            }
            if summary.as_mut().is_some_and(Every::due) {
                stats.log();
            }
            Ok(())
        },
    )?;
    stats.log();
    tracing::info!(
        spin_us = spin.as_micros() as u64,
        caught = report.caught,
        woken = report.woken,
        "spin-then-block: frames caught while spinning"
    );
    tracing::info!("{} stopped", service.name);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skips_follow_sequence_gaps_and_restarts() {
        let mut s = SkipCounter::default();
        assert_eq!(s.observe(0, 0), 0);
        assert_eq!(s.observe(1, 0), 0);
        assert_eq!(s.observe(5, 1), 3); // 2, 3, 4 never seen
        assert_eq!(s.observe(0, 0), 0); // frame-server restarted
        assert_eq!(s.observe(2, 1), 1);
        assert_eq!(s.total, 4);
    }
}
