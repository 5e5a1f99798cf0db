//! Braking process: MobileNet-SSD vehicle detection on every newest frame and the brake decision.
//!
//! Waits for frames in an iceoryx2 WaitSet, always takes the newest one (counting the frames it
//! never looked at), runs the detector (exported without NMS) with tract, decodes and suppresses
//! boxes in Rust, keeps in-lane vehicles and decides the brake in the paper's or the geometric
//! mode. Publishes one `BrakeCommand` per processed frame, and one `DetectionList` (the boxes
//! after NMS with in-lane flags and distances, plus the ego-lane polygon) for the viewer.

#[cfg(test)]
use std::path::Path;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use brake_proc::ttc::TrackConfig;
use brake_proc::{
    add_second_look, detection_list, generate_anchors, lane_polygon, vehicle_mask, Camera,
    ClassScores, Decider, DecisionConfig, Detection, EgoPath, EstimateConfig, LaneRegion,
    PostConfig, Postprocessor, SecondLookFusion, Tracker, DEFAULT_PAPER_REACH_M,
    DEFAULT_VEHICLE_CLASSES,
};
use clap::Parser;
use inference::process::{LoopArgs, Plan};
use inference::{
    elapsed_us, serve, Expect, ExpectedOutput, FrameStats, Model, ModelFile, Preprocessor,
    ProcessStats, Region, Service, Task,
};
use schemas::text::FixedText;
use schemas::{BrakeCommand, BrakeMode, CommandStatus, DetectionList, Frame, SCHEMA_VERSION};

const DEFAULT_MODEL: &str = "models/detector.onnx";

/// Braking process of dualdrive: reads camera frames from the frame-server over iceoryx2, runs an
/// SSD vehicle detector (ONNX without NMS: cls_logits [1,A,C], bbox_regression [1,A,4]) on the
/// newest one, keeps the vehicles in the ego lane and publishes a brake command (0..1) per
/// processed frame. Logging follows RUST_LOG (default "info").
///
/// Coordinates of the lane region are normalised image coordinates: x 0 = left edge, 1 = right
/// edge; y 0 = top, 1 = bottom. A vehicle is in the lane when the bottom-centre of its box is
/// inside the trapezoid; a box cut by the left or right image edge (a vehicle beside the ego)
/// must also reach into the middle half of the lane at its bottom row.
#[derive(Debug, Parser)]
#[command(version, about, long_about)]
struct Args {
    /// ONNX detector (dualdrive metadata with classes and anchors). A relative path is taken from
    /// the current directory; the default is also looked up next to the repository the binary
    /// was built in.
    #[arg(long, default_value = DEFAULT_MODEL, env = "DUALDRIVE_BRAKE_MODEL")]
    model: PathBuf,

    /// How tract optimises the plan: by-cpu (the default: plain with our kernels where the CPU
    /// has AVX-512 - measured 17-28% faster than nhwc there for the shipped detector,
    /// docs/bench/tract-profile.md, and a start-up race on a busy machine can pick wrong - and
    /// auto elsewhere), plain, nhwc (channels-last convolutions, checked against plain at
    /// start) or auto (build tract's plain and nhwc plans - with AVX2 also plain with our
    /// kernels, all or depthwise only - check they agree, keep the fastest in a short race at
    /// start; the log's "model loaded" line names the winner).
    #[arg(long, value_enum, default_value_t = Plan::ByCpu)]
    plan: Plan,

    /// Braking rule: paper (a confident in-lane vehicle means "too close": brake 1) or geometric
    /// (ground-plane distance and time to collision against speed-dependent thresholds, graded).
    #[arg(long, value_enum, default_value_t = Mode::Geometric)]
    brake_mode: Mode,

    /// How class probabilities become detections: per-class (torchvision's SSD post-processing:
    /// a candidate and an NMS per class) or merged (one vehicle candidate per anchor, scored by
    /// the summed probability of the --vehicle-classes, one NMS over all). With the previous
    /// 120x160 detector it found more (score 0.5, sim-v5's held-out drives, in-lane vehicles
    /// within 40 m: recall 0.748 -> 0.770 at a precision there of 0.952 -> 0.955) but braked
    /// falsely more often in the braking scenarios (28 vs 21); the shipped 192x256 detector
    /// reaches recall 0.962 at precision 0.961 per class, so per-class stays the default.
    #[arg(long, value_enum, default_value_t = ClassScoresArg::PerClass)]
    class_scores: ClassScoresArg,

    /// Second look: also run the detector on --second-look-window, magnified to the model input,
    /// and fuse its boxes with the full frame's (NMS). Far vehicles near the road's vanishing
    /// point get more pixels: with the previous 120x160 detector the in-lane vehicles within
    /// 40 m found at score 0.5 (sim-v5's held-out drives) went 0.75 -> 0.97 (30-40 m: 0.42 ->
    /// 0.82) at a precision there of 0.952 -> 0.945 (with --class-scores merged and the default
    /// --second-look-support), but in closed loop it braked more often for nothing (Table IV,
    /// PilotNet, seed 1: 150 false brake events vs one look's 96). The shipped detector reads
    /// the whole frame at 1.6x (192x256) and finds 0.96 with one look, so this stays off by
    /// default (the README has its numbers with the shipped file). on: always; auto: in
    /// geometric mode only (the paper's rule takes every confident in-lane vehicle as too close,
    /// so the detector's reach is its distance threshold). Costs a second inference per frame.
    #[arg(long, value_enum, default_value_t = SecondLook::Off)]
    second_look: SecondLook,

    /// The second look's window of the frame: x1,y1,x2,y2 (normalised). The default is the
    /// road ahead, magnified 1.6x.
    #[arg(
        long,
        value_delimiter = ',',
        value_name = "X1,Y1,X2,Y2",
        default_values_t = [0.1875, 0.2, 0.8125, 0.825]
    )]
    second_look_window: Vec<f32>,

    /// A box of the second look joins only where the full frame has a candidate scoring above
    /// this that overlaps it (IoU >= 0.3); 0 lets every box join. The magnified view also
    /// reads road texture as vehicles the full frame does not score at all (a dark wet patch
    /// on a rainy night road: a "car" 7 m ahead for a few frames, a false brake event each).
    #[arg(long, default_value_t = 0.1, value_name = "SCORE")]
    second_look_support: f32,

    /// Score above which a detection is kept (see --class-scores).
    #[arg(long, default_value_t = 0.5)]
    score_threshold: f32,

    /// IoU above which a lower-scored overlapping box is suppressed (NMS).
    #[arg(long, default_value_t = 0.45)]
    nms_iou: f32,

    /// Comma list of class names (from the model's dualdrive.classes) that count as vehicles.
    #[arg(long, value_delimiter = ',', default_value = DEFAULT_VEHICLE_CLASSES)]
    vehicle_classes: Vec<String>,

    /// Paper mode: confidence at or above which the most confident in-lane vehicle is "too
    /// close".
    #[arg(long, default_value_t = 0.8)]
    paper_threshold: f32,

    /// Paper mode: once braking, keep braking while the most confident in-lane vehicle scores
    /// at least this (hysteresis against a flickering score; set it equal to
    /// --paper-threshold for the paper's rule without hysteresis). At most --paper-threshold.
    #[arg(long, default_value_t = 0.5)]
    paper_release: f32,

    /// Paper mode: only in-lane vehicles that the ground-plane estimate places within this
    /// distance count; 0 = every in-lane vehicle, the paper's rule as published. The paper took
    /// the detector's confidence for proximity; ours is as confident at 40 m as at 10 m, and
    /// without a reach the rule stopped the car 37 m short of a vehicle and held it there until
    /// traffic ran into it. Vehicles without an estimate always count.
    #[arg(long, default_value_t = DEFAULT_PAPER_REACH_M, value_name = "M")]
    paper_reach_m: f32,

    /// Lane region: y of the top edge (normalised, 0 = top of the image).
    #[arg(long, default_value_t = 0.45)]
    lane_top_y: f32,

    /// Lane region: left,right x of the top edge (normalised).
    #[arg(long, value_delimiter = ',', default_values_t = [0.45, 0.55], allow_negative_numbers = true)]
    lane_top_x: Vec<f32>,

    /// Lane region: y of the bottom edge (normalised, 1 = bottom of the image).
    #[arg(long, default_value_t = 1.0)]
    lane_bottom_y: f32,

    /// Lane region: left,right x of the bottom edge (normalised).
    #[arg(long, value_delimiter = ',', default_values_t = [0.1, 0.9], allow_negative_numbers = true)]
    lane_bottom_x: Vec<f32>,

    /// Keep the lane region straight ahead even where frames carry the ego's yaw rate (the
    /// simulator does). By default the region bends along the path that the yaw rate and speed
    /// predict, so that a car parked on the outside of a curve ahead is not in the lane.
    #[arg(long)]
    straight_lane: bool,

    /// Camera height above the road in metres, used when the frame does not carry its camera
    /// (the defaults are the simulator's hood camera).
    #[arg(long, default_value_t = 1.35)]
    camera_height_m: f32,

    /// Camera downward pitch in degrees (positive looks down), used when the frame does not carry
    /// its camera.
    #[arg(long, default_value_t = 4.0, allow_negative_numbers = true)]
    camera_pitch_deg: f32,

    /// Horizontal field of view in degrees (gives the focal length, centred principal point),
    /// used when the frame does not carry its camera.
    #[arg(long, default_value_t = 60.0)]
    camera_hfov_deg: f32,

    /// Nominal car width in metres, for the box-width distance cross-check.
    #[arg(long, default_value_t = 1.8)]
    car_width_m: f32,

    /// Largest ratio between the ground-plane and the width distance that still counts as
    /// agreement (they are averaged); beyond it the nearer one is used.
    #[arg(long, default_value_t = 1.5)]
    estimate_tolerance: f32,

    /// Ego speed in m/s, used when the frame does not carry it.
    #[arg(long, default_value_t = 15.0)]
    speed_mps: f32,

    /// Geometric mode: gap in metres that always means full braking (at standstill).
    #[arg(long, default_value_t = 3.0, allow_negative_numbers = true)]
    min_gap_m: f32,

    /// Geometric mode: full braking at or below min-gap + speed × this many seconds.
    #[arg(long, default_value_t = 0.5)]
    headway_full_s: f32,

    /// Geometric mode: braking starts below 1.5 × min-gap + speed × this many seconds.
    #[arg(long, default_value_t = 1.5)]
    headway_start_s: f32,

    /// Geometric mode: full braking at or below this time to collision (s).
    #[arg(long, default_value_t = 1.5)]
    ttc_full_s: f32,

    /// Geometric mode: braking starts below this time to collision (s).
    #[arg(long, default_value_t = 3.0)]
    ttc_start_s: f32,

    /// Seconds of distance history fitted for the closing speed.
    #[arg(long, default_value_t = 0.6)]
    ttc_window_s: f32,

    /// Geometric mode: brake for a vehicle only once it has been measured in this many frames
    /// of its track (1 = at first sight). Many of the detector's phantoms last one frame (7 of
    /// the 14 false brake events of a second-look drive, highway night rain); a real vehicle is
    /// seen again in the next one (the cost: one frame of reaction).
    #[arg(long, default_value_t = brake_proc::decide::DEFAULT_CONFIRM_FRAMES, value_name = "N")]
    confirm_frames: u32,

    /// Name of this process's iceoryx2 node.
    #[arg(long, default_value = "brake-proc")]
    node_name: String,

    #[command(flatten)]
    common: LoopArgs,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum Mode {
    Paper,
    Geometric,
}

impl From<Mode> for BrakeMode {
    fn from(mode: Mode) -> Self {
        match mode {
            Mode::Paper => BrakeMode::Paper,
            Mode::Geometric => BrakeMode::Geometric,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, clap::ValueEnum)]
enum SecondLook {
    Auto,
    On,
    Off,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum ClassScoresArg {
    Merged,
    PerClass,
}

impl From<ClassScoresArg> for ClassScores {
    fn from(arg: ClassScoresArg) -> Self {
        match arg {
            ClassScoresArg::Merged => ClassScores::Merged,
            ClassScoresArg::PerClass => ClassScores::PerClass,
        }
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    inference::process::main("brake-proc", args.common.log_json, || run(args))
}

/// The loaded detector with its post-processing.
struct Detector {
    model: Model,
    prep: Preprocessor,
    post: Postprocessor,
    /// The second look's window and buffers, when it is on.
    second_look: Option<SecondLookState>,
}

/// The second look's preprocessor (its window) and buffers reused between frames.
struct SecondLookState {
    prep: Preprocessor,
    fusion: SecondLookFusion,
    /// The second look's detections (normalised to its window).
    zoomed: Vec<Detection>,
    /// The first look's candidates down to the support score.
    support: Vec<Detection>,
}

fn load_detector(args: &Args) -> Result<Detector> {
    let path = inference::process::resolve_model_path(&args.model, DEFAULT_MODEL);
    let file = ModelFile::read(&path).context("cannot use the detector model")?;
    let meta = file.metadata();
    if meta.task != Task::Detection {
        anyhow::bail!(
            "cannot use the detector model: model {}: wrong kind of model: metadata dualdrive.task is {:?} \
             with outputs {}; brake-proc needs task \"detection\" with outputs cls_logits [1,A,C] and \
             bbox_regression [1,A,4]",
            path.display(),
            meta.task.name(),
            file.declared_outputs().join(", ")
        );
    }
    let detection = meta
        .detection()
        .map_err(|e| anyhow::anyhow!("model {}: {e}", path.display()))
        .context("cannot use the detector model")?;
    let anchors = generate_anchors(&detection.anchors);
    let classes = detection.classes.len();
    let expect = Expect {
        task: Task::Detection,
        outputs: vec![
            ExpectedOutput {
                name: Some("cls_logits".to_string()),
                shape: vec![1, anchors.len(), classes],
            },
            ExpectedOutput {
                name: Some("bbox_regression".to_string()),
                shape: vec![1, anchors.len(), 4],
            },
        ],
    };
    let mask = vehicle_mask(&detection.classes, &args.vehicle_classes)
        .map_err(|e| anyhow::anyhow!("model {}: {e}", path.display()))
        .context("cannot use the detector model")?;
    let model = file
        .into_model(&expect, args.plan.into())
        .context("cannot use the detector model")?;
    let prep = Preprocessor::new(&model.metadata().input);
    let second_look = second_look_region(args)?.map(|region| SecondLookState {
        prep: Preprocessor::with_region(&model.metadata().input, region),
        fusion: SecondLookFusion {
            support_score: args.second_look_support,
        },
        zoomed: Vec::new(),
        support: Vec::new(),
    });
    let post = Postprocessor::new(
        anchors,
        detection.box_coder_weights,
        mask,
        PostConfig {
            class_scores: args.class_scores.into(),
            score_threshold: args.score_threshold,
            iou_threshold: args.nms_iou,
            ..PostConfig::default()
        },
    );
    tracing::info!(
        classes = %detection.classes.join(","),
        anchors = post.anchors().len(),
        second_look = ?second_look.as_ref().map(|l| l.prep.region()),
        second_look_support = ?second_look.as_ref().map(|l| l.fusion.support_score),
        "detector ready"
    );
    Ok(Detector {
        model,
        prep,
        post,
        second_look,
    })
}

/// The checked --second-look-window when the second look is on (see --second-look).
fn second_look_region(args: &Args) -> Result<Option<Region>> {
    let [x1, y1, x2, y2] = args.second_look_window[..] else {
        anyhow::bail!(
            "--second-look-window has {} value(s), expected four: X1,Y1,X2,Y2 (e.g. 0.1875,0.2,0.8125,0.825)",
            args.second_look_window.len()
        );
    };
    let region = Region { x1, y1, x2, y2 }
        .validated()
        .context("--second-look-window")?;
    let on = match args.second_look {
        SecondLook::On => true,
        SecondLook::Off => false,
        SecondLook::Auto => matches!(args.brake_mode, Mode::Geometric),
    };
    Ok(on.then_some(region))
}

fn check_args(args: &Args) -> Result<(LaneRegion, DecisionConfig, TrackConfig)> {
    let in_unit = |name: &str, v: f32| -> Result<()> {
        anyhow::ensure!(
            (0.0..=1.0).contains(&v),
            "--{name} is {v}, expected a value in [0, 1]"
        );
        Ok(())
    };
    in_unit("score-threshold", args.score_threshold)?;
    in_unit("nms-iou", args.nms_iou)?;
    in_unit("second-look-support", args.second_look_support)?;
    in_unit("paper-threshold", args.paper_threshold)?;
    in_unit("paper-release", args.paper_release)?;
    anyhow::ensure!(
        args.paper_release <= args.paper_threshold,
        "--paper-release is {}, expected at most --paper-threshold ({})",
        args.paper_release,
        args.paper_threshold
    );
    let positive = |name: &str, v: f32| -> Result<()> {
        anyhow::ensure!(
            v.is_finite() && v > 0.0,
            "--{name} is {v}, expected a positive number"
        );
        Ok(())
    };
    positive("camera-height-m", args.camera_height_m)?;
    positive("camera-hfov-deg", args.camera_hfov_deg)?;
    anyhow::ensure!(
        args.camera_hfov_deg < 179.0,
        "--camera-hfov-deg is {}, expected less than 179",
        args.camera_hfov_deg
    );
    positive("car-width-m", args.car_width_m)?;
    positive("ttc-window-s", args.ttc_window_s)?;
    for (name, v) in [
        ("min-gap-m", args.min_gap_m),
        ("headway-full-s", args.headway_full_s),
        ("ttc-full-s", args.ttc_full_s),
        ("paper-reach-m", args.paper_reach_m),
    ] {
        anyhow::ensure!(
            v.is_finite() && v >= 0.0,
            "--{name} is {v}, expected a finite number of 0 or more"
        );
    }
    anyhow::ensure!(
        args.estimate_tolerance >= 1.0,
        "--estimate-tolerance is {}, expected at least 1",
        args.estimate_tolerance
    );
    anyhow::ensure!(
        args.speed_mps.is_finite() && args.speed_mps >= 0.0,
        "--speed-mps is {}, expected a speed of 0 or more",
        args.speed_mps
    );
    anyhow::ensure!(
        args.ttc_full_s < args.ttc_start_s,
        "--ttc-full-s ({}) must be below --ttc-start-s ({})",
        args.ttc_full_s,
        args.ttc_start_s
    );
    anyhow::ensure!(
        args.headway_full_s < args.headway_start_s,
        "--headway-full-s ({}) must be below --headway-start-s ({})",
        args.headway_full_s,
        args.headway_start_s
    );
    for (name, xs) in [
        ("lane-top-x", &args.lane_top_x),
        ("lane-bottom-x", &args.lane_bottom_x),
    ] {
        anyhow::ensure!(
            xs.len() == 2,
            "--{name} has {} value(s), expected two: LEFT,RIGHT (e.g. 0.45,0.55)",
            xs.len()
        );
    }
    let lane = LaneRegion {
        top_y: args.lane_top_y,
        top_left_x: args.lane_top_x[0],
        top_right_x: args.lane_top_x[1],
        bottom_y: args.lane_bottom_y,
        bottom_left_x: args.lane_bottom_x[0],
        bottom_right_x: args.lane_bottom_x[1],
    }
    .validated()?;
    let decision = DecisionConfig {
        mode: args.brake_mode.into(),
        paper_threshold: args.paper_threshold,
        paper_release: args.paper_release,
        paper_reach_m: args.paper_reach_m,
        min_gap_m: args.min_gap_m,
        headway_full_s: args.headway_full_s,
        headway_start_s: args.headway_start_s,
        ttc_full_s: args.ttc_full_s,
        ttc_start_s: args.ttc_start_s,
        confirm_frames: args.confirm_frames.max(1),
        estimate: EstimateConfig {
            car_width_m: args.car_width_m,
            tolerance: args.estimate_tolerance,
        },
    };
    let track = TrackConfig {
        window_s: args.ttc_window_s,
        ..TrackConfig::default()
    };
    Ok((lane, decision, track))
}

/// The camera of this frame: its own when the source knows it, else the configured one.
fn frame_camera(frame: &Frame, args: &Args) -> Camera {
    let c = &frame.camera;
    let (w, h) = (frame.width as f32, frame.height as f32);
    if c.known != 0 {
        let camera = Camera {
            width_px: w,
            height_px: h,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            height_m: c.height_m,
            pitch_rad: c.pitch_rad,
        };
        if camera.is_usable() {
            return camera;
        }
    }
    Camera::from_hfov(
        w,
        h,
        args.camera_hfov_deg,
        args.camera_height_m,
        args.camera_pitch_deg.to_radians(),
    )
}

/// Counters for the periodic summary.
struct Stats {
    frames: FrameStats,
    braking: u64,
}

impl Stats {
    fn new() -> Self {
        Self {
            frames: FrameStats::new(),
            braking: 0,
        }
    }
}

impl ProcessStats for Stats {
    fn frames(&mut self) -> &mut FrameStats {
        &mut self.frames
    }

    fn log(&mut self) {
        let w = self.frames.take();
        tracing::info!(
            fps = w.fps,
            processed = w.processed,
            skipped = w.skipped,
            invalid = w.invalid,
            braking = self.braking,
            inference_p50_us = w.inference.p50,
            inference_p99_us = w.inference.p99,
            post_p50_us = w.stage.p50,
            capture_to_start_p50_us = w.capture_to_start.p50,
            capture_to_publish_p50_us = w.capture_to_publish.p50,
            capture_to_publish_p99_us = w.capture_to_publish.p99,
            total_processed = w.total_processed,
            total_skipped = w.total_skipped,
            "braking summary"
        );
        self.braking = 0;
    }
}

fn run(args: Args) -> Result<()> {
    let (lane, decision_config, track_config) = check_args(&args)?;
    let mut detector = load_detector(&args)?;
    let model_name = FixedText::<32>::new(detector.model.name());

    if let Some(runs) = args.common.bench.map(|n| n as usize) {
        inference::process::print_bench(&mut detector.model, &mut detector.prep, runs)
            .context("benchmark run failed")?;
        return Ok(());
    }

    let mut decider = Decider::new(decision_config, lane, Tracker::new(track_config));
    let service = Service {
        name: "brake-proc",
        node_name: &args.node_name,
        output: schemas::braking,
        command: "brake command",
        tick_ms: args.common.tick_ms,
        summary_secs: args.common.summary_secs,
    };
    let shown_path = detector.model.path().display().to_string();
    let name = detector.model.name().to_string();
    let mode = decider.config.mode;
    let mut detections: Vec<Detection> = Vec::with_capacity(256);
    let mut warned = 0u64;
    // The boxes go out on their own topic (for the viewer), from a node of their own: the
    // braking data path stays one BrakeCommand per frame.
    let boxes_node = schemas::create_node(&format!("{}-detections", args.node_name))
        .context("cannot start iceoryx2 for the detections topic")?;
    let boxes_out = schemas::detections(&boxes_node)
        .and_then(|t| t.publisher())
        .context("cannot open the detections topic")?;
    let mut boxes_warned = 0u64;
    serve(
        &service,
        &mut Stats::new(),
        || {
            tracing::info!(
                model = %shown_path,
                name,
                mode = ?mode,
                "brake-proc ready, waiting for frames on {}",
                schemas::FRAMES
            )
        },
        |frame, skipped, stats| {
            let command = process_frame(
                frame,
                skipped,
                &mut detector,
                &mut decider,
                &args,
                model_name,
                stats,
                &mut warned,
                &mut detections,
            );
            let list = detections_of(frame, &command, &detections, &decider, &args);
            if let Err(e) = boxes_out.send(list) {
                boxes_warned += 1;
                if inference::process::worth_logging(boxes_warned) {
                    tracing::warn!(
                        occurrence = boxes_warned,
                        "cannot publish the detections: {e}"
                    );
                }
            }
            command
        },
    )
}

/// One frame → one command (invalid when the frame or the model output is unusable).
#[allow(clippy::too_many_arguments)]
fn process_frame(
    frame: &Frame,
    skipped: u64,
    detector: &mut Detector,
    decider: &mut Decider,
    args: &Args,
    model_name: FixedText<32>,
    stats: &mut Stats,
    warned: &mut u64,
    detections: &mut Vec<Detection>,
) -> BrakeCommand {
    let mut command = BrakeCommand {
        version: SCHEMA_VERSION,
        status: CommandStatus::Invalid,
        frame_seq: frame.seq,
        frame_capture_ns: frame.capture_ns,
        publish_ns: 0,
        brake: 0.0,
        nearest_distance_m: f32::NAN,
        ttc_s: f32::INFINITY,
        confidence: 0.0,
        detections: 0,
        in_lane: 0,
        inference_us: 0,
        mode: decider.config.mode,
        frames_skipped: skipped,
        model_name,
    };
    stats.frames.start_frame(frame, skipped);
    match infer(detector, frame, &mut command.inference_us, detections) {
        Ok(()) => {
            let started = Instant::now();
            let camera = frame_camera(frame, args);
            let speed = if frame.ego_speed_mps.is_finite() && frame.ego_speed_mps >= 0.0 {
                frame.ego_speed_mps
            } else {
                args.speed_mps
            };
            let time_s = frame.world_ns as f64 * 1e-9;
            let path = frame_path(frame, args);
            let d = decider.decide_on_path(detections, &camera, time_s, speed, path);
            stats.frames.stage.record(elapsed_us(started));
            command.status = CommandStatus::Valid;
            command.brake = d.brake;
            command.nearest_distance_m = d.distance_m;
            command.ttc_s = d.ttc_s;
            command.confidence = d.confidence;
            command.detections = d.detections;
            command.in_lane = d.in_lane;
            if d.brake > 0.0 {
                stats.braking += 1;
            }
        }
        Err(e) => {
            stats.frames.invalid += 1;
            *warned += 1;
            if inference::process::worth_logging(*warned) {
                tracing::warn!(
                    occurrence = *warned,
                    "frame {}: {e:#}: published as invalid",
                    frame.seq
                );
            }
        }
    }
    stats.frames.inference.record(command.inference_us);
    command.publish_ns = schemas::monotonic_ns();
    tracing::debug!(
        seq = command.frame_seq,
        status = ?command.status,
        brake = command.brake,
        distance_m = command.nearest_distance_m,
        ttc_s = command.ttc_s,
        confidence = command.confidence,
        detections = command.detections,
        in_lane = command.in_lane,
        inference_us = command.inference_us,
        "brake command"
    );
    command
}

/// The ego's path from the frame's speed and yaw rate (straight where either is unknown, or
/// with --straight-lane).
fn frame_path(frame: &Frame, args: &Args) -> EgoPath {
    if args.straight_lane {
        EgoPath::STRAIGHT
    } else {
        EgoPath::from_motion(frame.ego_speed_mps, frame.ego_yaw_rate_rps)
    }
}

/// The detection list of a processed frame: the boxes of `vehicles` (after NMS) when the
/// command is valid, none when the frame was unusable; always the lane polygon.
fn detections_of(
    frame: &Frame,
    command: &BrakeCommand,
    vehicles: &[Detection],
    decider: &Decider,
    args: &Args,
) -> DetectionList {
    let mut list = if command.status == CommandStatus::Valid {
        detection_list(
            vehicles,
            &decider.lane,
            &frame_path(frame, args),
            &frame_camera(frame, args),
            &decider.config.estimate,
        )
    } else {
        DetectionList {
            lane_polygon: lane_polygon(
                &decider.lane,
                &frame_path(frame, args),
                &frame_camera(frame, args),
            ),
            ..DetectionList::default()
        }
    };
    list.frame_seq = frame.seq;
    list.frame_capture_ns = frame.capture_ns;
    list.publish_ns = schemas::monotonic_ns();
    list
}

/// Prepares the frame, runs the detector and post-processes; a NaN/inf in the outputs makes the
/// frame invalid (never a silent "no vehicle").
fn infer(
    detector: &mut Detector,
    frame: &Frame,
    inference_us: &mut u32,
    detections: &mut Vec<Detection>,
) -> Result<()> {
    let Detector {
        model,
        prep,
        post,
        second_look,
    } = detector;
    let Some(look) = second_look else {
        *inference_us = detect_in(model, prep, post, None, frame, detections)?;
        return Ok(());
    };
    // The first look keeps its weaker candidates too, as support for the second's boxes.
    let threshold = post.config().score_threshold;
    let support_score = look.fusion.support_score;
    let low = (support_score > 0.0).then_some(support_score.min(threshold));
    *inference_us = detect_in(model, prep, post, low, frame, &mut look.support)?;
    detections.clear();
    detections.extend(look.support.iter().filter(|d| d.score > threshold));
    *inference_us += detect_in(model, &mut look.prep, post, None, frame, &mut look.zoomed)?;
    let window = look
        .prep
        .region()
        .snapped(frame.width as usize, frame.height as usize);
    add_second_look(
        detections,
        &look.support,
        &look.zoomed,
        &window,
        post.config(),
        &look.fusion,
    );
    Ok(())
}

/// One detector pass over what `prep` takes of the frame; returns the inference time (us).
fn detect_in(
    model: &mut Model,
    prep: &mut Preprocessor,
    post: &mut Postprocessor,
    score_threshold: Option<f32>,
    frame: &Frame,
    detections: &mut Vec<Detection>,
) -> Result<u32> {
    model.fill_input(|input| prep.prepare_frame(frame, input))??;
    let started = Instant::now();
    model.run()?;
    let took = elapsed_us(started);
    let (cls, boxes) = (model.output(0), model.output(1));
    anyhow::ensure!(
        cls.iter().chain(boxes).all(|v| v.is_finite()),
        "detector output holds NaN/inf"
    );
    match score_threshold {
        Some(t) => post.run_above(t, cls, boxes, detections),
        None => post.run(cls, boxes, detections),
    }
    Ok(took)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// A synthetic detector with 2 anchors at the image centre (sizes 0.3 and sqrt(0.3 × 0.6)):
    /// anchor 0 is a confident car whose box bottom-centre (0.5, 0.65) is in the default lane,
    /// anchor 1 background. `car_logit` sets the car's confidence.
    fn detector_file(name: &str, car_logit: f32) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("brake-proc-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let anchors = r#"{"feature_maps": [[1, 1]], "scales": [0.3, 0.6], "aspect_ratios": [[]], "clip": true}"#;
        let meta = inference::synthetic::detector_metadata(12, 16, "background,car,truck", anchors);
        let cls = [0.0, car_logit, 0.0, 5.0, 0.0, 0.0];
        let path = dir.join(name);
        std::fs::write(
            &path,
            inference::synthetic::detector_model(&meta, 12, 16, &cls, 3, &[0.0; 8]),
        )
        .unwrap();
        path
    }

    fn rgb_frame(seq: u64) -> Box<Frame> {
        // SAFETY: Frame is plain numbers and arrays of them; all-zero is a valid value.
        let mut frame: Box<Frame> = unsafe { Box::new_zeroed().assume_init() };
        frame.version = SCHEMA_VERSION;
        frame.format = schemas::PixelFormat::Rgb8 as u32;
        frame.width = 320;
        frame.height = 240;
        frame.seq = seq;
        frame.capture_ns = 5;
        frame.world_ns = seq * 33_333_333;
        frame.ego_speed_mps = f32::NAN;
        frame.ego_yaw_rate_rps = f32::NAN;
        frame.camera = schemas::CameraIntrinsics::UNKNOWN;
        frame
    }

    fn run_once(extra: &[&str], model: &Path) -> BrakeCommand {
        run_frames(extra, model, 1).remove(0)
    }

    /// `n` consecutive frames (seq 4, 5, ..., 1/30 s apart) through one brake-proc.
    fn run_frames(extra: &[&str], model: &Path, n: u64) -> Vec<BrakeCommand> {
        let mut argv = vec!["brake-proc", "--model", model.to_str().unwrap()];
        argv.extend_from_slice(extra);
        let args = Args::try_parse_from(argv).unwrap();
        let (lane, decision, track) = check_args(&args).unwrap();
        let mut detector = load_detector(&args).unwrap();
        let mut decider = Decider::new(decision, lane, Tracker::new(track));
        let name = FixedText::new(detector.model.name());
        let mut detections = Vec::new();
        (4..4 + n)
            .map(|seq| {
                process_frame(
                    &rgb_frame(seq),
                    1,
                    &mut detector,
                    &mut decider,
                    &args,
                    name,
                    &mut Stats::new(),
                    &mut 0,
                    &mut detections,
                )
            })
            .collect()
    }

    #[test]
    fn paper_mode_brakes_for_a_confident_car_ahead() {
        let model = detector_file("confident.onnx", 6.0);
        let cmd = run_once(&["--brake-mode", "paper"], &model);
        assert_eq!(cmd.status, CommandStatus::Valid);
        assert_eq!(cmd.mode, BrakeMode::Paper);
        assert_eq!((cmd.detections, cmd.in_lane), (1, 1));
        assert!(cmd.confidence > 0.99);
        assert_eq!(cmd.brake, 1.0);
        assert_eq!((cmd.frame_seq, cmd.frames_skipped), (4, 1));
        // Below the paper threshold: detected, no braking. Logits (0, 0.8, 0): car 0.53, truck
        // 0.24 (merged vehicle score 0.76), both < 0.8.
        let model = detector_file("unsure.onnx", 0.8);
        let cmd = run_once(
            &["--brake-mode", "paper", "--score-threshold", "0.3"],
            &model,
        );
        assert_eq!((cmd.detections, cmd.brake), (1, 0.0));
    }

    #[test]
    fn geometric_mode_measures_the_car_ahead() {
        // Box bottom at y = 0.65 of a 240-row frame; camera 1.2 m high, pitch 0, hfov 70°:
        // fy = 160 / tan 35° = 228.5 px, row 156 is 36 px below the centre → ground 7.6 m; the box
        // is 96 px wide → width estimate 228.5 × 1.8 / 96 = 4.3 m. They disagree by more than
        // 1.5x, so the nearer one is used.
        let model = detector_file("geometric.onnx", 6.0);
        let camera = [
            "--camera-height-m",
            "1.2",
            "--camera-pitch-deg",
            "0",
            "--camera-hfov-deg",
            "70",
        ];
        let cmd = run_once(&camera, &model);
        assert_eq!(cmd.mode, BrakeMode::Geometric);
        assert!(
            (cmd.nearest_distance_m - 4.28).abs() < 0.05,
            "{}",
            cmd.nearest_distance_m
        );
        // With a wider tolerance the two are averaged.
        let cmd = run_once(
            &[&camera[..], &["--estimate-tolerance", "2"]].concat(),
            &model,
        );
        assert!(
            (cmd.nearest_distance_m - 5.95).abs() < 0.1,
            "{}",
            cmd.nearest_distance_m
        );
        assert!(cmd.ttc_s.is_infinite());
        // 15 m/s default speed: full braking below 3 + 7.5 = 10.5 m, once the car is confirmed
        // (seen in two frames; --confirm-frames 1 brakes at first sight).
        assert_eq!(cmd.brake, 0.0, "first sight");
        let two = run_frames(&camera, &model, 2);
        assert_eq!((two[0].brake, two[1].brake), (0.0, 1.0));
        let first = run_once(&[&camera[..], &["--confirm-frames", "1"]].concat(), &model);
        assert_eq!(first.brake, 1.0);
    }

    #[test]
    fn the_frames_own_camera_wins_over_the_flags() {
        let args = Args::try_parse_from(["brake-proc"]).unwrap();
        let mut frame = rgb_frame(0);
        let fallback = frame_camera(&frame, &args);
        assert_eq!((fallback.width_px, fallback.height_px), (320.0, 240.0));
        assert_eq!(
            (fallback.cx, fallback.cy, fallback.height_m),
            (160.0, 120.0, 1.35)
        );
        assert!((fallback.fx - 160.0 / 30f32.to_radians().tan()).abs() < 1e-3);
        frame.camera = schemas::CameraIntrinsics {
            known: 1,
            fx: 200.0,
            fy: 210.0,
            cx: 150.0,
            cy: 110.0,
            height_m: 1.5,
            pitch_rad: 0.05,
        };
        let own = frame_camera(&frame, &args);
        assert_eq!(
            (own.fx, own.fy, own.cx, own.cy),
            (200.0, 210.0, 150.0, 110.0)
        );
        assert_eq!((own.height_m, own.pitch_rad), (1.5, 0.05));
        // Known but unusable (zero focal length): the flags again.
        frame.camera.fx = 0.0;
        assert_eq!(frame_camera(&frame, &args), fallback);
    }

    #[test]
    fn the_detection_list_carries_the_box_and_the_lane() {
        let model = detector_file("list.onnx", 6.0);
        // One look: the synthetic detector's one box (the second look would add its copy).
        let args = Args::try_parse_from([
            "brake-proc",
            "--model",
            model.to_str().unwrap(),
            "--second-look",
            "off",
        ])
        .unwrap();
        let (lane, decision, track) = check_args(&args).unwrap();
        let mut detector = load_detector(&args).unwrap();
        let mut decider = Decider::new(decision, lane, Tracker::new(track));
        let mut detections = Vec::new();
        let frame = rgb_frame(7);
        let cmd = process_frame(
            &frame,
            0,
            &mut detector,
            &mut decider,
            &args,
            FixedText::new("m"),
            &mut Stats::new(),
            &mut 0,
            &mut detections,
        );
        let list = detections_of(&frame, &cmd, &detections, &decider, &args);
        assert_eq!(
            (list.version, list.frame_seq, list.count),
            (SCHEMA_VERSION, 7, 1)
        );
        let b = list.boxes()[0];
        // The anchor at the centre, size 0.3: (0.35, 0.35)-(0.65, 0.65), a car in the lane.
        for (got, want) in [(b.x0, 0.35), (b.y0, 0.35), (b.x1, 0.65), (b.y1, 0.65)] {
            assert!((got - want).abs() < 1e-3, "{b:?}");
        }
        assert_eq!((b.class, b.in_lane), (1, 1));
        assert!(b.score > 0.99 && b.distance_m.is_finite(), "{b:?}");
        let straight = lane_polygon(
            &LaneRegion::default(),
            &EgoPath::STRAIGHT,
            &frame_camera(&frame, &args),
        );
        assert_eq!(list.lane_polygon, straight);
        // An unusable frame: no boxes, the lane still there.
        let mut bad = cmd;
        bad.status = CommandStatus::Invalid;
        let list = detections_of(&frame, &bad, &detections, &decider, &args);
        assert_eq!(list.count, 0);
        assert_eq!(list.lane_polygon, straight);
    }

    #[test]
    fn the_second_look_sees_the_centre_again_magnified() {
        // The synthetic detector answers every input with the same centred box (0.35-0.65):
        // the second look's copy of it maps to 0.41-0.59 of the frame (window 0.1875-0.8125,
        // 0.2-0.825), overlapping the first by IoU 0.39 < 0.45, so both are kept.
        let model = detector_file("twice.onnx", 6.0);
        let once = run_once(&["--brake-mode", "paper"], &model);
        assert_eq!(
            (once.detections, once.in_lane),
            (1, 1),
            "auto: off in paper mode"
        );
        let once = run_once(&["--second-look", "off"], &model);
        assert_eq!(once.detections, 1);
        let twice = run_once(&["--brake-mode", "paper", "--second-look", "on"], &model);
        assert_eq!((twice.detections, twice.in_lane), (2, 2));
        assert_eq!(twice.brake, 1.0);
        let twice = run_once(&["--second-look", "auto"], &model);
        assert_eq!(twice.detections, 2, "auto: on in geometric mode");
        let once = run_once(&[], &model);
        assert_eq!(once.detections, 1, "off by default");
        // The full frame's candidate (0.995) supports the magnified copy only down to its
        // score: asking for more support drops the copy.
        let unsupported = run_once(
            &["--second-look", "on", "--second-look-support", "0.999"],
            &model,
        );
        assert_eq!(unsupported.detections, 1);
        // A window that covers the whole frame finds the same box: fused into one.
        let whole = run_once(
            &["--second-look", "on", "--second-look-window", "0,0,1,1"],
            &model,
        );
        assert_eq!(whole.detections, 1);
    }

    #[test]
    fn a_bad_second_look_window_is_named() {
        let model = detector_file("window.onnx", 6.0);
        let load = |extra: &[&str]| {
            let mut argv = vec!["brake-proc", "--model", model.to_str().unwrap()];
            argv.extend_from_slice(extra);
            let args = Args::try_parse_from(argv).unwrap();
            load_detector(&args).map(|_| ()).unwrap_err()
        };
        let err = format!("{:#}", load(&["--second-look-window", "0.2,0.2,0.8"]));
        assert!(
            err.contains("--second-look-window has 3 value(s), expected four"),
            "{err}"
        );
        let err = format!("{:#}", load(&["--second-look-window", "0.8,0.2,0.2,0.8"]));
        assert!(
            err.contains("--second-look-window") && err.contains("x1 < x2"),
            "{err}"
        );
        let args = Args::try_parse_from([
            "brake-proc",
            "--model",
            model.to_str().unwrap(),
            "--second-look-support",
            "1.5",
        ])
        .unwrap();
        let err = format!("{:#}", check_args(&args).unwrap_err());
        assert!(
            err.contains("--second-look-support is 1.5, expected a value in [0, 1]"),
            "{err}"
        );
    }

    #[test]
    fn a_nan_detector_output_is_published_invalid() {
        let model = detector_file("nan.onnx", f32::NAN);
        let cmd = run_once(&["--brake-mode", "paper"], &model);
        assert_eq!(cmd.status, CommandStatus::Invalid);
        assert_eq!(cmd.brake, 0.0);
    }

    #[test]
    fn help_explains_every_flag() {
        Args::command().debug_assert();
        let help = Args::command().render_long_help().to_string();
        for flag in [
            "--model",
            "--brake-mode",
            "--nms-iou",
            "--class-scores",
            "--second-look",
            "--second-look-window",
            "--lane-top-x",
            "--camera-pitch-deg",
            "--speed-mps",
            "--ttc-full-s",
            "--bench",
        ] {
            assert!(help.contains(flag), "{flag} missing from --help");
        }
        assert!(help.contains(DEFAULT_MODEL));
    }

    #[test]
    fn defaults_are_consistent() {
        let args = Args::parse_from(["brake-proc"]);
        let (lane, decision, _) = check_args(&args).expect("defaults valid");
        assert_eq!(lane, LaneRegion::default());
        assert_eq!(decision.mode, BrakeMode::Geometric);
        let args = Args::try_parse_from(["brake-proc", "--lane-top-x", "0.6,0.4"]).unwrap();
        assert!(check_args(&args).is_err());
        let args = Args::try_parse_from(["brake-proc", "--lane-top-x", "0.4"]).unwrap();
        assert!(check_args(&args)
            .unwrap_err()
            .to_string()
            .contains("lane-top-x"));
        let args = Args::try_parse_from(["brake-proc", "--min-gap-m", "-1"]).unwrap();
        assert!(check_args(&args)
            .unwrap_err()
            .to_string()
            .contains("min-gap-m"));
        let args = Args::try_parse_from(["brake-proc", "--lane-bottom-x", "0.0,1.0"]).unwrap();
        assert_eq!(check_args(&args).unwrap().0.bottom_right_x, 1.0);
        assert_eq!(
            (decision.paper_threshold, decision.paper_release),
            (0.8, 0.5)
        );
        let args = Args::try_parse_from(["brake-proc", "--paper-release", "0.9"]).unwrap();
        let err = check_args(&args).unwrap_err().to_string();
        assert!(
            err.contains("--paper-release is 0.9") && err.contains("--paper-threshold (0.8)"),
            "{err}"
        );
        let args = Args::parse_from([
            "brake-proc",
            "--camera-pitch-deg",
            "-2",
            "--brake-mode",
            "paper",
        ]);
        assert_eq!(check_args(&args).unwrap().1.mode, BrakeMode::Paper);
        assert_eq!(
            check_args(&args).unwrap().1.paper_reach_m,
            DEFAULT_PAPER_REACH_M
        );
        let args = Args::parse_from(["brake-proc", "--paper-reach-m", "0"]);
        assert_eq!(check_args(&args).unwrap().1.paper_reach_m, 0.0);
        let args = Args::parse_from(["brake-proc", "--paper-reach-m=-1"]);
        let err = check_args(&args).unwrap_err().to_string();
        assert!(
            err.contains("--paper-reach-m is -1, expected a finite number of 0 or more"),
            "{err}"
        );
    }
}
