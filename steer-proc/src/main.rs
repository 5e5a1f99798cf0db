//! Steering process: PilotNet (or the modified PilotNet) on every newest frame.
//!
//! Waits for frames in an iceoryx2 WaitSet, always takes the newest one (counting the frames it
//! never looked at), turns it into the model input as the model's ONNX metadata declares, runs the
//! model with tract and publishes one `SteerCommand` per processed frame. A NaN/inf output is
//! published as `CommandStatus::Invalid` with angle 0, never as a valid angle.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use inference::process::{LoopArgs, Plan};
use inference::{
    elapsed_us, serve, Expect, FrameStats, Model, Preprocessor, ProcessStats, Service,
};
use schemas::text::FixedText;
use schemas::{CommandStatus, Frame, SteerCommand, SCHEMA_VERSION};

const DEFAULT_MODEL: &str = "models/pilotnet_modified.onnx";

/// Steering process of dualdrive: reads camera frames from the frame-server over iceoryx2, runs a
/// PilotNet ONNX model on the newest one and publishes a steering command (angle in [-1, 1],
/// -1 = full left) per processed frame. Logging follows RUST_LOG (default "info").
#[derive(Debug, Parser)]
#[command(version, about, long_about)]
struct Args {
    /// ONNX steering model (dualdrive metadata, input 1,C,H,W, output [1,1]). A relative path is
    /// taken from the current directory; the default is also looked up next to the repository
    /// the binary was built in.
    #[arg(long, default_value = DEFAULT_MODEL, env = "DUALDRIVE_STEER_MODEL")]
    model: PathBuf,

    /// How tract optimises the plan: by-cpu (plain with our kernels where the CPU has AVX-512,
    /// auto elsewhere), plain (tract's default), nhwc (channels-last convolutions, checked
    /// against plain at start) or auto (build tract's plain and nhwc plans - with AVX2 also
    /// plain with our kernels, all or depthwise only - and keep the fastest in a short race at
    /// start; the log's "model loaded" line names the winner).
    #[arg(long, value_enum, default_value_t = Plan::ByCpu)]
    plan: Plan,

    /// Mirror averaging (on by default): also run the model on the horizontally mirrored frame
    /// and publish (angle − angle of the mirror) / 2. A steering model must turn the mirror image
    /// the other way; averaging the two cancels its left/right bias (held-out test drives: mean
    /// squared error 0.00066 → 0.00059 for PilotNet, 0.00102 → 0.00087 for the modified model;
    /// closed loop, Table IV: 19 → 15 and 14 → 12 interventions). Costs a second inference per
    /// frame. `--mirror-average false` (or DUALDRIVE_STEER_MIRROR_AVERAGE=0) runs the model once.
    #[arg(
        long,
        env = "DUALDRIVE_STEER_MIRROR_AVERAGE",
        default_value_t = true,
        action = clap::ArgAction::Set,
        num_args = 0..=1,
        default_missing_value = "true",
        value_parser = clap::builder::FalseyValueParser::new()
    )]
    mirror_average: bool,

    /// Name of this process's iceoryx2 node.
    #[arg(long, default_value = "steer-proc")]
    node_name: String,

    #[command(flatten)]
    common: LoopArgs,
}

/// What to publish for a raw model output: a finite value is clamped to [-1, 1]; NaN/inf is
/// `Invalid` with angle 0 (a consumer that ignores the status still steers straight).
fn decide(raw: f32) -> (CommandStatus, f32) {
    if raw.is_finite() {
        (CommandStatus::Valid, raw.clamp(-1.0, 1.0))
    } else {
        (CommandStatus::Invalid, 0.0)
    }
}

/// Counters for the periodic summary.
struct Stats(FrameStats);

impl Stats {
    fn new() -> Self {
        Self(FrameStats::new())
    }
}

impl ProcessStats for Stats {
    fn frames(&mut self) -> &mut FrameStats {
        &mut self.0
    }

    fn log(&mut self) {
        let w = self.0.take();
        tracing::info!(
            fps = w.fps,
            processed = w.processed,
            skipped = w.skipped,
            invalid = w.invalid,
            inference_p50_us = w.inference.p50,
            inference_p99_us = w.inference.p99,
            prepare_p50_us = w.stage.p50,
            capture_to_start_p50_us = w.capture_to_start.p50,
            capture_to_publish_p50_us = w.capture_to_publish.p50,
            capture_to_publish_p99_us = w.capture_to_publish.p99,
            total_processed = w.total_processed,
            total_skipped = w.total_skipped,
            "steering summary"
        );
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    inference::process::main("steer-proc", args.common.log_json, || run(args))
}

fn run(args: Args) -> Result<()> {
    let path = inference::process::resolve_model_path(&args.model, DEFAULT_MODEL);
    let mut model = Model::load(&path, &Expect::steering(), args.plan.into())
        .context("cannot use the steering model")?;
    let mut prep = Preprocessor::new(&model.metadata().input);
    let model_name = FixedText::<32>::new(model.name());

    if let Some(runs) = args.common.bench.map(|n| n as usize) {
        inference::process::print_bench(&mut model, &mut prep, runs)
            .context("benchmark run failed")?;
        return Ok(());
    }

    let service = Service {
        name: "steer-proc",
        node_name: &args.node_name,
        output: schemas::steering,
        command: "steering command",
        tick_ms: args.common.tick_ms,
        summary_secs: args.common.summary_secs,
    };
    let (shown_path, name) = (model.path().display().to_string(), model.name().to_string());
    if args.mirror_average {
        tracing::info!("mirror averaging on: each frame is also run mirrored");
    }
    let mut warned_frames = 0u64;
    serve(
        &service,
        &mut Stats::new(),
        || {
            tracing::info!(
                model = %shown_path,
                name,
                "steer-proc ready, waiting for frames on {}",
                schemas::FRAMES
            )
        },
        |frame, skipped, stats| {
            process_frame(
                frame,
                skipped,
                &mut model,
                &mut prep,
                model_name,
                args.mirror_average,
                stats,
                &mut warned_frames,
            )
        },
    )
}

/// Reverses every row of an NCHW input in place (`width` values per row): the mirror image.
fn mirror_rows(input: &mut [f32], width: usize) {
    if width > 1 {
        for row in input.chunks_exact_mut(width) {
            row.reverse();
        }
    }
}

/// Runs the model on the prepared input; with `mirror_average` also on its mirror image, and
/// returns (raw − raw of the mirror) / 2.
fn infer_angle(model: &mut Model, mirror_average: bool) -> Result<f32> {
    model.run()?;
    let raw = model.output(0).first().copied().unwrap_or(f32::NAN);
    if !mirror_average {
        return Ok(raw);
    }
    let width = model.metadata().input.shape()[3];
    model.fill_input(|x| mirror_rows(x, width))?;
    model.run()?;
    let mirrored = model.output(0).first().copied().unwrap_or(f32::NAN);
    Ok(0.5 * (raw - mirrored))
}

#[allow(clippy::too_many_arguments)]
fn process_frame(
    frame: &Frame,
    skipped: u64,
    model: &mut Model,
    prep: &mut Preprocessor,
    model_name: FixedText<32>,
    mirror_average: bool,
    stats: &mut Stats,
    warned: &mut u64,
) -> SteerCommand {
    let mut command = SteerCommand {
        version: SCHEMA_VERSION,
        status: CommandStatus::Invalid,
        frame_seq: frame.seq,
        frame_capture_ns: frame.capture_ns,
        publish_ns: 0,
        angle: 0.0,
        inference_us: 0,
        frames_skipped: skipped,
        model_name,
    };
    let stats = &mut stats.0;
    stats.start_frame(frame, skipped);

    let started = Instant::now();
    let prepared = model.fill_input(|input| prep.prepare_frame(frame, input));
    stats.stage.record(elapsed_us(started));
    let outcome = match prepared {
        Ok(Ok(())) => {
            let started = Instant::now();
            let run = infer_angle(model, mirror_average);
            command.inference_us = elapsed_us(started);
            stats.inference.record(command.inference_us);
            run
        }
        Ok(Err(e)) => Err(anyhow::Error::from(e).context(format!("frame {}", frame.seq))),
        Err(e) => Err(e.into()),
    };
    match outcome {
        Ok(raw) => {
            let (status, angle) = decide(raw);
            command.status = status;
            command.angle = angle;
            if status == CommandStatus::Invalid {
                stats.invalid += 1;
                warn_sometimes(
                    warned,
                    &format!(
                        "model output {raw} for frame {} is not finite: published as invalid",
                        frame.seq
                    ),
                );
            }
        }
        Err(e) => {
            stats.invalid += 1;
            warn_sometimes(warned, &format!("{e:#}: published as invalid"));
        }
    }
    command.publish_ns = schemas::monotonic_ns();
    tracing::debug!(
        seq = command.frame_seq,
        status = ?command.status,
        angle = command.angle,
        inference_us = command.inference_us,
        skipped = command.frames_skipped,
        "steer command"
    );
    command
}

/// Warns for the first few problems, then every 100th, so a stream of bad frames cannot flood
/// the log.
fn warn_sometimes(count: &mut u64, message: &str) {
    *count += 1;
    if inference::process::worth_logging(*count) {
        tracing::warn!(occurrence = *count, "{message}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use inference::Optimisation;

    #[test]
    fn finite_outputs_are_clamped_and_valid() {
        assert_eq!(decide(0.25), (CommandStatus::Valid, 0.25));
        assert_eq!(decide(3.0), (CommandStatus::Valid, 1.0));
        assert_eq!(decide(-1.5), (CommandStatus::Valid, -1.0));
    }

    #[test]
    fn nan_and_inf_are_never_valid() {
        for raw in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let (status, angle) = decide(raw);
            assert_eq!(status, CommandStatus::Invalid);
            assert_eq!(angle, 0.0);
        }
    }

    /// A zeroed frame on the heap (900 KB is too big for a test thread's stack).
    fn gray_frame(seq: u64, width: u32, height: u32, value: u8) -> Box<Frame> {
        // SAFETY: Frame is plain numbers and arrays of them; all-zero is a valid value.
        let mut frame: Box<Frame> = unsafe { Box::new_zeroed().assume_init() };
        frame.version = SCHEMA_VERSION;
        frame.format = schemas::PixelFormat::Gray8 as u32;
        frame.width = width;
        frame.height = height;
        frame.seq = seq;
        frame.capture_ns = 1_000 + seq;
        frame.pixels[..(width * height) as usize].fill(value);
        frame
    }

    fn synthetic_model(gain: f32, bias: f32) -> Model {
        let dir = std::env::temp_dir().join(format!("steer-proc-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(format!("gain-{gain}-bias-{bias}.onnx"));
        let meta = inference::synthetic::steering_metadata("synthetic", 12, 16);
        std::fs::write(
            &path,
            inference::synthetic::steering_model(&meta, [1, 1, 12, 16], 1, gain, bias),
        )
        .unwrap();
        Model::load(&path, &Expect::steering(), Optimisation::Plain).unwrap()
    }

    fn process(model: &mut Model, frame: &Frame) -> SteerCommand {
        process_with(model, frame, false)
    }

    fn process_with(model: &mut Model, frame: &Frame, mirror_average: bool) -> SteerCommand {
        let mut prep = Preprocessor::new(&model.metadata().input);
        let name = FixedText::new(model.name());
        process_frame(
            frame,
            2,
            model,
            &mut prep,
            name,
            mirror_average,
            &mut Stats::new(),
            &mut 0,
        )
    }

    #[test]
    fn mirror_averaging_is_on_by_default_and_can_be_turned_off() {
        let parse = |args: &[&str]| {
            let mut argv = vec!["steer-proc"];
            argv.extend_from_slice(args);
            Args::try_parse_from(argv).unwrap().mirror_average
        };
        if std::env::var_os("DUALDRIVE_STEER_MIRROR_AVERAGE").is_none() {
            assert!(parse(&[]), "on by default");
        }
        assert!(parse(&["--mirror-average"]));
        assert!(parse(&["--mirror-average", "true"]));
        assert!(!parse(&["--mirror-average", "false"]));
        assert!(!parse(&["--mirror-average", "0"]));
        assert!(!parse(&["--mirror-average=false"]));
    }

    #[test]
    fn mirror_rows_reverses_each_row() {
        let mut x = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        mirror_rows(&mut x, 3);
        assert_eq!(x, [3.0, 2.0, 1.0, 6.0, 5.0, 4.0]);
    }

    #[test]
    fn mirror_averaging_turns_the_mirror_image_exactly_the_other_way() {
        // The shipped modified PilotNet on an asymmetric frame (a bright band on the left, a
        // ramp on the right) and on its mirror image.
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models/pilotnet_modified.onnx");
        let mut model = Model::load(&path, &Expect::steering(), Optimisation::Plain).unwrap();
        let mut frame = gray_frame(1, 160, 120, 90);
        for y in 0..120usize {
            for x in 0..160usize {
                let v = if x < 30 {
                    230
                } else {
                    60 + (x as u32 * y as u32 % 97) as u8
                };
                frame.pixels[y * 160 + x] = v;
            }
        }
        let mut mirror = gray_frame(2, 160, 120, 0);
        for y in 0..120usize {
            for x in 0..160usize {
                mirror.pixels[y * 160 + x] = frame.pixels[y * 160 + 159 - x];
            }
        }
        let plain = process_with(&mut model, &frame, false).angle;
        let plain_mirror = process_with(&mut model, &mirror, false).angle;
        let averaged = process_with(&mut model, &frame, true);
        let averaged_mirror = process_with(&mut model, &mirror, true).angle;
        assert_eq!(averaged.status, CommandStatus::Valid);
        assert!(
            (averaged.angle + averaged_mirror).abs() < 1e-6,
            "{} vs {averaged_mirror}",
            averaged.angle
        );
        assert!((averaged.angle - 0.5 * (plain - plain_mirror)).abs() < 1e-6);
        // The model alone is not exactly antisymmetric, which is what the averaging fixes.
        assert!(
            (plain + plain_mirror).abs() > 1e-5,
            "{plain} {plain_mirror}"
        );
    }

    #[test]
    fn a_symmetric_frame_steers_straight_with_mirror_averaging() {
        // The synthetic model sees only the mean, which the mirror keeps: (f - f) / 2 = 0.
        let mut model = synthetic_model(3.0, -1.0);
        let cmd = process_with(&mut model, &gray_frame(5, 160, 120, 200), true);
        assert_eq!((cmd.status, cmd.angle), (CommandStatus::Valid, 0.0));
        let mut nan = synthetic_model(f32::NAN, 0.0);
        let cmd = process_with(&mut nan, &gray_frame(6, 160, 120, 200), true);
        assert_eq!(cmd.status, CommandStatus::Invalid);
    }

    #[test]
    fn a_frame_becomes_a_clamped_valid_command() {
        // angle = 3 * mean(pixel / 255) - 1: a white 160x120 frame (resized to 16x12) gives 2 → 1.
        let mut model = synthetic_model(3.0, -1.0);
        let cmd = process(&mut model, &gray_frame(7, 160, 120, 255));
        assert_eq!(cmd.status, CommandStatus::Valid);
        assert_eq!(cmd.angle, 1.0);
        assert_eq!(
            (cmd.frame_seq, cmd.frame_capture_ns, cmd.frames_skipped),
            (7, 1_007, 2)
        );
        assert_eq!(cmd.model_name.as_str(), "synthetic");
        assert!(cmd.publish_ns > 0);
        // Mid-gray 51/255 = 0.2 → 3 * 0.2 - 1 = -0.4.
        let cmd = process(&mut model, &gray_frame(8, 64, 48, 51));
        assert_eq!(cmd.status, CommandStatus::Valid);
        assert!((cmd.angle + 0.4).abs() < 1e-5, "{}", cmd.angle);
    }

    #[test]
    fn a_nan_model_output_is_published_invalid() {
        let mut model = synthetic_model(f32::NAN, 0.0);
        let cmd = process(&mut model, &gray_frame(1, 160, 120, 100));
        assert_eq!(cmd.status, CommandStatus::Invalid);
        assert_eq!(cmd.angle, 0.0);
        let mut model = synthetic_model(f32::INFINITY, 0.0);
        let cmd = process(&mut model, &gray_frame(2, 160, 120, 100));
        assert_eq!(cmd.status, CommandStatus::Invalid);
    }

    #[test]
    fn a_bad_frame_header_is_published_invalid() {
        let mut model = synthetic_model(1.0, 0.0);
        let mut frame = gray_frame(3, 160, 120, 100);
        frame.format = 9;
        assert_eq!(process(&mut model, &frame).status, CommandStatus::Invalid);
        let mut frame = gray_frame(4, 160, 120, 100);
        frame.version = SCHEMA_VERSION + 1;
        assert_eq!(process(&mut model, &frame).status, CommandStatus::Invalid);
    }

    #[test]
    fn help_explains_every_flag() {
        use clap::CommandFactory;
        Args::command().debug_assert();
        let help = Args::command().render_long_help().to_string();
        for flag in [
            "--model",
            "--plan",
            "--node-name",
            "--mirror-average",
            "--summary-secs",
            "--tick-ms",
            "--bench",
        ] {
            assert!(help.contains(flag), "{flag} missing from --help");
        }
        assert!(help.contains(DEFAULT_MODEL));
        assert!(help.contains("[default: by-cpu]"), "{help}");
    }
}
