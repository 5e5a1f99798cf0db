//! frame-server: captures frames from a source (synthetic pattern, a recorded dataset,
//! dualdrive's simulator, or a game window / screen region) and publishes them over iceoryx2 with loan → fill in place → send.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::{Parser, ValueEnum};
use frame_server::source::{FrameSpec, Images, Source, Synthetic};
use frame_server::strip::Strip;
use frame_server::{request_stop, stop_requested};
use schemas::{FrameHeader, PixelFormat};
use serde_json::json;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum SourceArg {
    /// A deterministic moving road-like pattern (for tests).
    Synthetic,
    /// Replays a dataset written by `sim collect` (--dir), in order.
    Images,
    /// dualdrive's simulator, closed loop with the actuator's `--output sim`.
    Sim,
    /// A game window (--window TITLE) or a screen region (--region X,Y,W,H), or the whole
    /// screen with neither; X11 MIT-SHM capture.
    Screen,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum FormatArg {
    Gray8,
    Rgb8,
}

/// Publishes camera frames for steer-proc, brake-proc and the actuator.
///
/// Examples:
///   frame-server --source synthetic --fps 30 --duration 10
///   frame-server --source images --dir data/drive1 --flat-out
///   frame-server --source sim --scene city-night-rain --seed 3 --clock lockstep --summary s.json
///   frame-server --source screen --window "Grand Theft Auto V" --fps 30
///   frame-server --source screen --region 0,0,800,600 --width 200 --height 150 --format rgb8
#[derive(Debug, Parser)]
#[command(version, about, long_about, verbatim_doc_comment)]
struct Cli {
    /// Where frames come from.
    #[arg(long, value_enum, default_value = "synthetic")]
    source: SourceArg,
    /// Dataset directory for `--source images` (dataset.json, labels.csv, frames/*.png).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// `--source screen`: capture the top-level window with this title (exact match first,
    /// else the one window whose title contains it, case-insensitive).
    #[arg(long, conflicts_with = "region")]
    window: Option<String>,
    /// `--source screen`: capture this region of the screen, X,Y,W,H in pixels (e.g.
    /// 0,0,800,600). Without --window or --region the whole screen is captured.
    #[arg(long)]
    region: Option<screen_capture::Rect>,
    /// `--source screen`: keep only this part of the captured area, X,Y,W,H in pixels of the
    /// window or region (e.g. to cut off a game's HUD), before scaling to --width x --height.
    #[arg(long)]
    crop: Option<screen_capture::Rect>,
    /// `--source screen`: how to scale to --width x --height: area (mean, the default) or
    /// bilinear.
    #[arg(long, default_value = "area")]
    scale_filter: screen_capture::ScaleFilter,
    /// `--source screen`: X11 display to capture (default: $DISPLAY).
    #[arg(long)]
    display: Option<String>,
    /// Frames per second: the wall-clock rate (synthetic, images, screen, sim realtime) or the world's
    /// tick rate (sim lockstep). Default 30, or the dataset's recorded rate for images.
    #[arg(long)]
    fps: Option<f64>,
    /// Publish as fast as possible instead of at --fps / the recorded rate (synthetic, images,
    /// screen).
    #[arg(long)]
    flat_out: bool,
    /// Frame size and format (images: the size must match the dataset, gray↔rgb is converted;
    /// screen: the captured window/region, after --crop, is scaled to it). Default 160x120 gray8.
    #[arg(long)]
    width: Option<u32>,
    #[arg(long)]
    height: Option<u32>,
    #[arg(long, value_enum)]
    format: Option<FormatArg>,
    /// Stop after this many seconds: wall clock, or world time for the simulator.
    #[arg(long)]
    duration: Option<f64>,
    /// Stop after this many frames.
    #[arg(long)]
    frames: Option<u64>,
    /// Free number carried in every frame to tell sources apart.
    #[arg(long, default_value_t = 0)]
    source_id: u32,
    /// Simulator condition: road-time-weather, e.g. highway-day-sunny, city-night-rain.
    #[arg(long, default_value = "highway-day-sunny")]
    scene: String,
    /// Simulator seed (same seed + same keys = same drive).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Simulator clock: lockstep (the world waits for the actuator's keys for every frame) or
    /// realtime (ticks at --fps, applies the newest keys).
    #[cfg(feature = "sim")]
    #[arg(long, value_enum, default_value = "lockstep")]
    clock: frame_server::simsource::Clock,
    /// Simulator traffic density, 0 (empty road) to 3.
    #[arg(long, default_value_t = 1.0)]
    traffic: f32,
    /// Simulator scenario: free, lead-vehicle-stops, cut-in.
    #[arg(long, default_value = "free")]
    scenario: String,
    /// Simulator speed limit in m/s (default: the road's).
    #[arg(long)]
    speed_limit: Option<f32>,
    /// Simulator camera: horizontal field of view (deg), height (m), downward pitch (deg).
    #[arg(long)]
    hfov: Option<f32>,
    #[arg(long)]
    camera_height: Option<f32>,
    #[arg(long)]
    pitch: Option<f32>,
    /// Lockstep: how long to wait for the actuator's answer to a frame (ms) before stepping
    /// with no key down (counted).
    #[arg(long, default_value_t = 1000)]
    lockstep_timeout_ms: u64,
    /// Lockstep: keep the world still until the actuator reports `normal` (models loaded), at
    /// most this long (s). 0 starts at once.
    #[arg(long, default_value_t = 60.0)]
    warmup_s: f64,
    /// Realtime sim: key states older than this (ms) count as no key down.
    #[arg(long, default_value_t = 300)]
    key_deadline_ms: u64,
    /// Write a JSON summary of the run here at exit (frames, and the drive's statistics).
    #[arg(long)]
    summary: Option<PathBuf>,
    /// Simulator: write one CSV row per world tick here (lateral offset, speed, keys applied,
    /// takeover, lead vehicle gap, interventions); `eval` plots it.
    #[arg(long)]
    trace: Option<PathBuf>,
    /// Simulator: record the pilot's own drive into this dataset directory (created, or
    /// appended to as one more drive): the frames it saw while it drove, labelled with the
    /// expert's command for each state (on-policy / DAgger training data; takeovers are left
    /// out). Same layout as `sim collect`, so `sim balance`/`mirror` and training read it.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Simulator: record every N-th tick (3 at 30 fps gives the datasets' 10 fps).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..))]
    record_every: u64,
    /// Write a PNG strip of the drive here at exit (a few frames side by side).
    #[arg(long)]
    strip: Option<PathBuf>,
    /// How many frames the strip holds.
    #[arg(long, default_value_t = 6)]
    strip_frames: usize,
    /// Seconds between progress lines in the log.
    #[arg(long, default_value_t = 5.0)]
    report_every_s: f64,
    /// iceoryx2 node name.
    #[arg(long, default_value = "frame-server")]
    node_name: String,
}

fn spec_of(cli: &Cli) -> Result<FrameSpec> {
    let format = match cli.format.unwrap_or(FormatArg::Gray8) {
        FormatArg::Gray8 => PixelFormat::Gray8,
        FormatArg::Rgb8 => PixelFormat::Rgb8,
    };
    FrameSpec::new(cli.width.unwrap_or(160), cli.height.unwrap_or(120), format)
        .context("invalid --width/--height")
}

fn build_source(cli: &Cli, node: &schemas::IpcNode) -> Result<Box<dyn Source>> {
    if let Some(fps) = cli.fps {
        if !(fps.is_finite() && fps > 0.0 && fps <= 10_000.0) {
            bail!("--fps must be in (0, 10000], got {fps}");
        }
    }
    if cli.source != SourceArg::Screen
        && (cli.window.is_some() || cli.region.is_some() || cli.crop.is_some())
    {
        bail!("--window, --region and --crop are for --source screen");
    }
    Ok(match cli.source {
        SourceArg::Synthetic => Box::new(Synthetic::new(spec_of(cli)?, cli.fps.unwrap_or(30.0))),
        SourceArg::Images => {
            let dir = cli
                .dir
                .as_ref()
                .ok_or_else(|| anyhow!("--source images needs --dir DATASET_DIR"))?;
            let format = cli.format.map(|f| match f {
                FormatArg::Gray8 => PixelFormat::Gray8,
                FormatArg::Rgb8 => PixelFormat::Rgb8,
            });
            let size = match (cli.width, cli.height) {
                (None, None) => None,
                (w, h) => Some((w.unwrap_or(160), h.unwrap_or(120))),
            };
            let src = Images::open(dir, format, size)?;
            tracing::info!(frames = src.len(), dir = %dir.display(), "dataset opened");
            Box::new(src)
        }
        #[cfg(feature = "sim")]
        SourceArg::Sim => {
            use frame_server::simsource::{SimOptions, SimSource};
            let opts = SimOptions {
                scene: cli.scene.clone(),
                seed: cli.seed,
                clock: cli.clock,
                fps: cli.fps.unwrap_or(30.0),
                traffic: cli.traffic,
                scenario: cli.scenario.clone(),
                speed_limit_mps: cli.speed_limit,
                hfov_deg: cli.hfov,
                camera_height_m: cli.camera_height,
                pitch_deg: cli.pitch,
                lockstep_timeout: Duration::from_millis(cli.lockstep_timeout_ms.max(1)),
                warmup: Duration::from_secs_f64(cli.warmup_s.clamp(0.0, 3600.0)),
                key_deadline: Duration::from_millis(cli.key_deadline_ms),
                trace: cli.trace.clone(),
                record: cli
                    .record
                    .clone()
                    .map(|dir| frame_server::simsource::RecordOptions {
                        dir,
                        every: cli.record_every,
                    }),
            };
            Box::new(
                SimSource::new(node, spec_of(cli)?, opts).context("cannot start the simulator")?,
            )
        }
        #[cfg(not(feature = "sim"))]
        SourceArg::Sim => bail!("this frame-server was built without the `sim` feature"),
        SourceArg::Screen => {
            use screen_capture::Target;
            let target = match (&cli.window, cli.region) {
                (Some(title), _) => Target::Window(title.clone()),
                (None, Some(rect)) => Target::Region(rect),
                (None, None) => Target::Screen,
            };
            let src = frame_server::screen::Screen::open(
                cli.display.as_deref(),
                &target,
                spec_of(cli)?,
                cli.crop,
                cli.scale_filter,
            )
            .with_context(|| format!("cannot capture {target:?}"))?;
            tracing::info!(source = %src.describe(), "capturing the screen");
            Box::new(src)
        }
    })
}

fn main() {
    logging::init("info", false);
    let cli = Cli::parse();
    if let Err(e) = run(&cli) {
        tracing::error!("{e:#}");
        eprintln!("frame-server: error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: &Cli) -> Result<()> {
    ctrlc::set_handler(request_stop).context("cannot install the SIGINT/SIGTERM handler")?;
    let node = schemas::create_node(&cli.node_name)?;
    let outbox = schemas::frames(&node)?.publisher()?;
    let mut source = build_source(cli, &node)?;
    let spec = source.spec();
    let fps = match (cli.fps, source.recorded_fps()) {
        (Some(f), _) => f,
        (None, Some(f)) => f,
        (None, None) => 30.0,
    };
    let paced = source.wall_clock_paced() && !cli.flat_out;
    let period = Duration::from_secs_f64(1.0 / fps);
    let total = match (cli.frames, cli.duration) {
        (Some(n), _) => Some(n),
        (None, Some(d)) => Some((d * fps).round() as u64),
        _ => None,
    };
    let mut strip = cli.strip.as_ref().map(|_| {
        Strip::new(
            spec,
            cli.strip_frames,
            total,
            (fps * 5.0).round().max(1.0) as u64,
        )
    });
    tracing::info!(
        source = ?source.kind(),
        width = spec.width,
        height = spec.height,
        format = ?spec.format,
        fps,
        paced,
        "frame-server publishing on {}",
        schemas::FRAMES
    );

    let started = Instant::now();
    let mut next_due = started;
    let mut last_report = started;
    let (mut published, mut unconsumed, mut late) = (0u64, 0u64, 0u64);
    let mut unconsumed_since_report = 0u64;
    let mut ended_by = "stopped by signal";
    let mut seq = 0u64;
    // Frames of the moving scene (the strip's clock: a lockstep warm-up does not count).
    let mut drive_seq = 0u64;
    while !stop_requested() {
        if cli.frames.is_some_and(|n| published >= n) {
            ended_by = "--frames reached";
            break;
        }
        if let Some(d) = cli.duration {
            let elapsed = source
                .summary()
                .get("world_seconds")
                .and_then(|v| v.as_f64())
                .unwrap_or_else(|| started.elapsed().as_secs_f64());
            // Half a frame of tolerance: world time is a sum of 1/fps steps.
            if elapsed + 0.5 / fps >= d {
                ended_by = "--duration reached";
                break;
            }
        }
        if paced {
            let now = Instant::now();
            if now < next_due {
                std::thread::sleep(next_due - now);
                if stop_requested() {
                    break;
                }
            } else if now - next_due > period {
                late += 1;
                next_due = now;
            }
            next_due += period;
        }
        let capture_ns = schemas::monotonic_ns();
        let Some(info) = source.prepare(seq)? else {
            ended_by = "source ended";
            break;
        };
        let header = FrameHeader {
            source_kind: source.kind(),
            source_id: cli.source_id,
            format: spec.format,
            width: spec.width,
            height: spec.height,
            seq,
            capture_ns,
            world_ns: info.world_ns.unwrap_or(capture_ns),
            ego_speed_mps: info.ego_speed_mps,
            ego_yaw_rate_rps: info.ego_yaw_rate_rps,
            camera: info.camera,
        };
        let moving = source.moving();
        let keep = moving && strip.as_ref().is_some_and(|s| s.wants(drive_seq));
        let receivers = outbox.publish(&header, |pixels| {
            source.fill(pixels);
            if keep {
                if let Some(s) = strip.as_mut() {
                    s.keep(drive_seq, pixels);
                }
            }
        })?;
        if moving {
            drive_seq += 1;
        }
        published += 1;
        if receivers == 0 {
            unconsumed += 1;
            unconsumed_since_report += 1;
        }
        source.published(seq)?;
        seq += 1;

        if last_report.elapsed().as_secs_f64() >= cli.report_every_s {
            last_report = Instant::now();
            let rate = published as f64 / started.elapsed().as_secs_f64().max(1e-9);
            if unconsumed_since_report > 0 {
                tracing::warn!(
                    "{unconsumed_since_report} frames since the last report had no subscriber"
                );
            }
            unconsumed_since_report = 0;
            match source.progress() {
                Some(p) => tracing::info!(
                    "{published} frames ({rate:.1}/s, {unconsumed} unconsumed, {late} late); {p}"
                ),
                None => tracing::info!(
                    "{published} frames ({rate:.1}/s, {unconsumed} unconsumed, {late} late)"
                ),
            }
        }
    }
    let wall = started.elapsed().as_secs_f64();
    let summary = json!({
        "source": format!("{:?}", source.kind()).to_lowercase(),
        "ended_by": ended_by,
        "width": spec.width,
        "height": spec.height,
        "format": format!("{:?}", spec.format).to_lowercase(),
        "fps_target": fps,
        "paced": paced,
        "frames_published": published,
        "frames_unconsumed": unconsumed,
        "frames_late": late,
        "wall_seconds": wall,
        "fps_achieved": published as f64 / wall.max(1e-9),
        "source_summary": source.summary(),
    });
    tracing::info!(%summary, "frame-server stopped: {ended_by}");
    if let Some(path) = &cli.summary {
        std::fs::write(path, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("cannot write the summary {}", path.display()))?;
    }
    if let (Some(path), Some(strip)) = (&cli.strip, &strip) {
        if strip.is_empty() {
            tracing::warn!("no frame was kept for the strip {}", path.display());
        } else {
            strip
                .write(path)
                .with_context(|| format!("cannot write the strip {}", path.display()))?;
            tracing::info!(frames = strip.len(), "strip written to {}", path.display());
        }
    }
    Ok(())
}
