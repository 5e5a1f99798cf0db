//! Live viewer: shows what dualdrive sees and decides.
//!
//! Subscribes (iceoryx2, WaitSet wake-ups, no polling) to frames, steering, braking and the
//! actuator state, and brake-proc's detections, and draws the camera image scaled up with the
//! detected boxes (in-lane ones highlighted), the steering needle and bar, the ego-lane region, the brake decision with distance and time to collision, the actuator mode
//! and held keys, and each stream's rate and latency.

use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;
use iceoryx2::prelude::*;
use tracing::{info, warn};

use viewer::render::{self, Canvas, FrameView, Lane, View};
use viewer::stats::StreamStats;

#[derive(Debug, Parser)]
#[command(
    name = "viewer",
    version,
    about = "Live view of dualdrive: camera frames with predicted steering, ego lane, brake decision, actuator mode and per-stream rates",
    long_about = "Live view of dualdrive: camera frames with predicted steering, ego lane, brake decision, actuator mode and per-stream rates.\n\n\
Start it next to a running stack (frame-server, steer-proc, brake-proc, actuator); it only listens, \
so starting or stopping it never disturbs the drive. Streams that are missing are shown as '--'.\n\n\
Examples:\n  viewer                                   # window, image shown 4x\n  \
viewer --record drive.gif --record-seconds 10\n  \
viewer --headless --snapshot overlay.png  # no window: render once and exit\n\n\
Detected boxes come from brake-proc's detections topic (one list per processed frame): in-lane vehicles \
in magenta, others in blue, with score and distance; the ego lane drawn is the polygon brake-proc used \
(--lane only until its first list arrives)."
)]
struct Args {
    /// How many screen pixels per camera pixel (1-8).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=8))]
    scale: u32,

    /// No window: render off-screen (use with --snapshot and/or --record).
    #[arg(long)]
    headless: bool,

    /// Write the overlay as a PNG once --frames frames have arrived (with --headless, then exit).
    #[arg(long, value_name = "FILE.png")]
    snapshot: Option<PathBuf>,

    /// Frames to receive before taking the snapshot.
    #[arg(long, default_value_t = 1, value_name = "N")]
    frames: u64,

    /// Record the overlay as an animated GIF.
    #[arg(long, value_name = "FILE.gif")]
    record: Option<PathBuf>,

    /// GIF frames to record (ignored with --record-seconds).
    #[arg(long, default_value_t = 150, value_name = "N")]
    record_frames: u64,

    /// Record for this many seconds instead of a number of frames.
    #[arg(long, value_name = "S")]
    record_seconds: Option<f64>,

    /// GIF frame rate (the overlay is sampled at this rate).
    #[arg(long, default_value_t = 15.0, value_name = "FPS")]
    gif_fps: f64,

    /// Ego-lane trapezoid, normalised: TOP_Y,TOP_LEFT_X,TOP_RIGHT_X,BOTTOM_Y,BOTTOM_LEFT_X,BOTTOM_RIGHT_X
    /// (brake-proc's LaneRegion fields and defaults). Used until brake-proc's first detection
    /// list arrives; from then on the lane polygon in the list (what brake-proc used) is drawn.
    #[arg(long, default_value = "0.45,0.45,0.55,1.0,0.1,0.9", value_parser = parse_lane)]
    lane: Lane,

    /// Do not draw the ego lane.
    #[arg(long)]
    no_lane: bool,

    /// Most redraws per second.
    #[arg(long, default_value_t = 30.0, value_name = "FPS")]
    fps: f64,

    /// With --headless: give up when no frame arrives within this many seconds.
    #[arg(long, default_value_t = 10.0, value_name = "S")]
    timeout_s: f64,
}

fn parse_lane(s: &str) -> Result<Lane, String> {
    s.parse()
}

/// The four subscriptions.
struct Inputs {
    frames: schemas::Inbox<schemas::Frame>,
    steer: schemas::Inbox<schemas::SteerCommand>,
    brake: schemas::Inbox<schemas::BrakeCommand>,
    actuator: schemas::Inbox<schemas::ActuatorState>,
    detections: schemas::Inbox<schemas::DetectionList>,
}

#[derive(Default)]
struct Streams {
    frames: StreamStats,
    steer: StreamStats,
    brake: StreamStats,
    actuator: StreamStats,
}

impl Streams {
    fn lines(&self, now: u64) -> Vec<(String, u32)> {
        let pair = |a: (String, bool), b: (String, bool)| {
            let colour = if a.1 && b.1 {
                render::TEXT
            } else {
                render::WARN
            };
            (format!("{}  {}", a.0, b.0), colour)
        };
        vec![
            pair(
                self.frames.line("FRAMES", now),
                self.steer.line("STEER", now),
            ),
            pair(
                self.brake.line("BRAKE", now),
                self.actuator.line("ACT", now),
            ),
        ]
    }
}

/// Takes everything pending; returns whether anything new arrived.
fn drain(inputs: &Inputs, view: &mut View, streams: &mut Streams) -> Result<bool> {
    let mut changed = false;
    if let Some(latest) = inputs.frames.latest().context("receiving frames")? {
        let now = schemas::monotonic_ns();
        let f = &*latest.sample;
        match f.image() {
            Ok((format, pixels)) => {
                view.frame = Some(FrameView::from_pixels(
                    f.width as usize,
                    f.height as usize,
                    format,
                    pixels,
                    f.seq,
                ));
                streams.frames.on_message(
                    now,
                    Some(now.saturating_sub(f.capture_ns)),
                    latest.skipped + 1,
                );
                changed = true;
            }
            Err(e) => warn!(error = %e, "dropping a frame"),
        }
    }
    let now = schemas::monotonic_ns();
    // One sample at a time (copied, then released): `Inbox::drain` would hold every pending
    // sample at once and fail with ExceedsMaxBorrows beyond the topic's 2 borrowed samples.
    for s in copy_all(&inputs.steer).context("receiving steering")? {
        let latency = s.publish_ns.saturating_sub(s.frame_capture_ns);
        streams.steer.on_message(now, Some(latency), 1);
        view.steer = Some(s);
        changed = true;
    }
    for b in copy_all(&inputs.brake).context("receiving braking")? {
        let latency = b.publish_ns.saturating_sub(b.frame_capture_ns);
        streams.brake.on_message(now, Some(latency), 1);
        view.brake = Some(b);
        changed = true;
    }
    // Only the newest list matters (the boxes of brake-proc's latest frame).
    if let Some(d) = copy_all(&inputs.detections)
        .context("receiving detections")?
        .pop()
    {
        view.detections = Some(d);
        changed = true;
    }
    for a in copy_all(&inputs.actuator).context("receiving actuator state")? {
        let age = now.saturating_sub(a.time_ns);
        streams.actuator.on_message(now, Some(age), 1);
        view.actuator = Some(a);
        changed = true;
    }
    Ok(changed)
}

/// Messages with a `version` field that can be copied out of shared memory.
trait Versioned: Copy + std::fmt::Debug + ZeroCopySend + 'static {
    fn version(&self) -> u32;
}
impl Versioned for schemas::SteerCommand {
    fn version(&self) -> u32 {
        self.version
    }
}
impl Versioned for schemas::BrakeCommand {
    fn version(&self) -> u32 {
        self.version
    }
}
impl Versioned for schemas::DetectionList {
    fn version(&self) -> u32 {
        self.version
    }
}
impl Versioned for schemas::ActuatorState {
    fn version(&self) -> u32 {
        self.version
    }
}

/// Copies every pending message of this schema version, releasing each sample at once.
fn copy_all<T: Versioned>(inbox: &schemas::Inbox<T>) -> Result<Vec<T>, schemas::ReceiveError> {
    inbox.clear_wakeups();
    let mut all = Vec::new();
    while let Some(sample) = inbox.receive()? {
        let value = *sample;
        drop(sample);
        if value.version() == schemas::SCHEMA_VERSION {
            all.push(value);
        }
    }
    Ok(all)
}

/// An animated GIF being written with a fixed palette.
struct GifRecorder {
    path: PathBuf,
    encoder: gif::Encoder<BufWriter<File>>,
    size: (usize, usize),
    frames_left: Option<u64>,
    until: Option<Instant>,
    interval: Duration,
    next: Instant,
    written: u64,
}

impl GifRecorder {
    fn new(path: PathBuf, size: (usize, usize), args: &Args) -> Result<Self> {
        if !(args.gif_fps > 0.0 && args.gif_fps <= 100.0) {
            bail!("--gif-fps {} must be in (0, 100]", args.gif_fps);
        }
        let (w, h) = (u16::try_from(size.0)?, u16::try_from(size.1)?);
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut encoder = gif::Encoder::new(BufWriter::new(file), w, h, &render::gif_palette())
            .with_context(|| format!("starting GIF {}", path.display()))?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        let until = match args.record_seconds {
            Some(s) if s > 0.0 && s.is_finite() => {
                Some(Instant::now() + Duration::from_secs_f64(s))
            }
            Some(s) => bail!("--record-seconds {s} must be positive"),
            None => None,
        };
        info!(path = %path.display(), "recording GIF");
        Ok(Self {
            path,
            encoder,
            size,
            frames_left: until.is_none().then_some(args.record_frames),
            until,
            interval: Duration::from_secs_f64(1.0 / args.gif_fps),
            next: Instant::now(),
            written: 0,
        })
    }

    /// Adds `canvas` when the next GIF frame is due; returns true when the recording is done.
    fn offer(&mut self, canvas: &Canvas) -> Result<bool> {
        let now = Instant::now();
        if self.until.is_some_and(|u| now >= u) || self.frames_left == Some(0) {
            return Ok(true);
        }
        if now < self.next || (canvas.width, canvas.height) != self.size {
            return Ok(false);
        }
        self.next = now + self.interval;
        let indices: Vec<u8> = canvas
            .pixels
            .iter()
            .map(|&p| render::gif_index(p))
            .collect();
        let mut frame =
            gif::Frame::from_indexed_pixels(self.size.0 as u16, self.size.1 as u16, indices, None);
        frame.delay = (self.interval.as_secs_f64() * 100.0).round().max(1.0) as u16;
        self.encoder
            .write_frame(&frame)
            .with_context(|| format!("writing {}", self.path.display()))?;
        self.written += 1;
        if let Some(left) = self.frames_left.as_mut() {
            *left -= 1;
        }
        Ok(self.frames_left == Some(0))
    }

    fn finish(self) -> Result<()> {
        let path = self.path.clone();
        let written = self.written;
        self.encoder
            .into_inner()
            .with_context(|| format!("finishing {}", path.display()))?;
        info!(path = %path.display(), frames = written, "GIF written");
        Ok(())
    }
}

fn save_png(canvas: &Canvas, path: &PathBuf) -> Result<()> {
    image::save_buffer_with_format(
        path,
        &canvas.to_rgb(),
        canvas.width as u32,
        canvas.height as u32,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .with_context(|| format!("writing snapshot {}", path.display()))?;
    info!(path = %path.display(), "snapshot written");
    Ok(())
}

fn open_window(canvas: &Canvas) -> Result<minifb::Window> {
    let mut window = minifb::Window::new(
        "dualdrive viewer",
        canvas.width,
        canvas.height,
        minifb::WindowOptions::default(),
    )
    .map_err(|e| anyhow!("{e}"))
    .context("cannot open a window (no X display? set DISPLAY or use --headless --snapshot)")?;
    window.set_target_fps(0);
    Ok(window)
}

fn run(args: Args) -> Result<()> {
    if args.headless && args.snapshot.is_none() && args.record.is_none() {
        bail!("--headless needs --snapshot FILE.png and/or --record FILE.gif (nothing to show otherwise)");
    }
    if !(args.fps > 0.0 && args.fps.is_finite()) {
        bail!("--fps {} must be positive", args.fps);
    }
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))
            .context("installing the Ctrl-C handler")?;
    }
    let node = schemas::create_node(&format!("viewer-{}", std::process::id()))?;
    let inputs = Inputs {
        frames: schemas::frames(&node)?.subscriber()?,
        steer: schemas::steering(&node)?.subscriber()?,
        brake: schemas::braking(&node)?.subscriber()?,
        actuator: schemas::actuator_state(&node)?.subscriber()?,
        detections: schemas::detections(&node)?.subscriber()?,
    };
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<schemas::Ipc>()
        .map_err(|e| anyhow!("creating the WaitSet: {e:?}"))?;
    let _guards = [
        waitset.attach_notification(inputs.frames.listener()),
        waitset.attach_notification(inputs.steer.listener()),
        waitset.attach_notification(inputs.brake.listener()),
        waitset.attach_notification(inputs.actuator.listener()),
        waitset.attach_notification(inputs.detections.listener()),
    ]
    .into_iter()
    .collect::<Result<Vec<_>, _>>()
    .map_err(|e| anyhow!("attaching to the WaitSet: {e:?}"))?;
    info!("viewer subscribed to frames, steering, braking, detections and actuator state");

    let lane = (!args.no_lane).then_some(args.lane);
    let scale = args.scale as usize;
    let mut view = View::default();
    let mut streams = Streams::default();
    let mut window = None;
    let mut recorder: Option<GifRecorder> = None;
    let mut record_path = args.record.clone();
    let mut snapshot_path = args.snapshot.clone();
    let mut frames_seen = 0u64;
    let started = Instant::now();
    let frame_interval = Duration::from_secs_f64(1.0 / args.fps);
    let mut last_draw = Instant::now()
        .checked_sub(frame_interval)
        .unwrap_or_else(Instant::now);
    let mut dirty = true;

    if !args.headless {
        window = Some(open_window(&render::render(&view, scale, lane.as_ref()))?);
    }

    while !stop.load(Ordering::SeqCst) {
        waitset
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, frame_interval)
            .map_err(|e| anyhow!("waiting for messages: {e:?}"))?;
        let before = view.frame.as_ref().map(|f| f.seq);
        if drain(&inputs, &mut view, &mut streams)? {
            dirty = true;
        }
        if view.frame.as_ref().map(|f| f.seq) != before {
            frames_seen += 1;
        }
        if args.headless && frames_seen == 0 && started.elapsed().as_secs_f64() > args.timeout_s {
            bail!(
                "no frame arrived on {} within {} s: is frame-server running?",
                schemas::FRAMES,
                args.timeout_s
            );
        }
        // Redraw at most --fps times a second, and at least every 250 ms for the rates.
        let since = last_draw.elapsed();
        if since < frame_interval || (!dirty && since < Duration::from_millis(250)) {
            if let Some(w) = window.as_mut() {
                w.update();
            }
            continue;
        }
        last_draw = Instant::now();
        dirty = false;
        view.stats = streams.lines(schemas::monotonic_ns());
        let canvas = render::render(&view, scale, lane.as_ref());

        if snapshot_path.is_some() && frames_seen >= args.frames {
            if let Some(path) = snapshot_path.take() {
                save_png(&canvas, &path)?;
            }
        }
        if let Some(path) = record_path.take() {
            if view.frame.is_some() {
                recorder = Some(GifRecorder::new(
                    path,
                    (canvas.width, canvas.height),
                    &args,
                )?);
            } else {
                record_path = Some(path); // start with the first frame
            }
        }
        if let Some(rec) = recorder.as_mut() {
            if rec.offer(&canvas)? {
                if let Some(rec) = recorder.take() {
                    rec.finish()?;
                }
            }
        }
        if let Some(w) = window.as_mut() {
            if !w.is_open() {
                break;
            }
            let (ww, wh) = w.get_size();
            if (ww, wh) != (canvas.width, canvas.height) && view.frame.is_some() {
                // The frame size changed: a window of the new size.
                *w = open_window(&canvas)?;
            }
            w.update_with_buffer(&canvas.pixels, canvas.width, canvas.height)
                .map_err(|e| anyhow!("drawing the window: {e}"))?;
        }
        if args.headless && snapshot_path.is_none() && recorder.is_none() && record_path.is_none() {
            break;
        }
    }
    if let Some(rec) = recorder.take() {
        rec.finish()?;
    }
    Ok(())
}

fn main() {
    logging::init("info", false);
    if let Err(e) = run(Args::parse()) {
        eprintln!("viewer: error: {e:#}");
        std::process::exit(1);
    }
}
