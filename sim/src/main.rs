//! `sim`: collect datasets, render frames, drive by hand, benchmark, balance and mirror datasets.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use sim::dataset::{self, DatasetWriter, DriveInfo};
use sim::{CameraConfig, Condition, PixelLayout, Scenario, World, WorldConfig};

mod drive;
mod hud;
mod window;

#[derive(Parser)]
#[command(
    name = "sim",
    about = "dualdrive's driving world: a deterministic CPU-rendered driving simulator",
    long_about = "dualdrive's driving world: a deterministic CPU-rendered driving simulator.\n\n\
Conditions are written road-time-weather: highway|city, day|night, sunny|rain (day) or clear|rain (night), \
e.g. highway-day-sunny or city-night-rain; `all` means the paper's eight.\n\n\
Logging follows RUST_LOG (e.g. RUST_LOG=sim=debug)."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Drive the expert through the world and write a dataset (docs/interfaces.md) at 10 fps.
    Collect(CollectArgs),
    /// Render one frame of a condition to a PNG.
    Render(RenderArgs),
    /// Render all eight conditions (320x240 RGB) into a directory, plus a montage `all.png`.
    Gallery(GalleryArgs),
    /// Drop most straight-driving frames of a dataset into a new one; prints histograms.
    Balance(BalanceArgs),
    /// Write a dataset plus horizontally flipped copies (negated steering) into a new one.
    Mirror(MirrorArgs),
    /// Drive yourself in a window: W/A/S/D steer and pedals, space handbrake, R toggles recording, Esc quits.
    Drive(drive::DriveArgs),
    /// The world as a game in a real window driven by the real keyboard (W/A/S/D/space) on the
    /// wall clock, 30 ticks/s: the camera image only, for screen capture + OS keys (the paper's
    /// loop); writes a JSON summary (--summary) on exit, SIGTERM included.
    Window(window::WindowArgs),
    /// Frames per second of the renderer on one core in the busiest city-night-rain scene.
    Bench(BenchArgs),
}

/// Camera options shared by the commands that render.
#[derive(Args, Clone, Debug)]
pub struct CameraArgs {
    /// Image width in pixels (16..=640).
    #[arg(long, default_value_t = 160)]
    pub width: u32,
    /// Image height in pixels (12..=480).
    #[arg(long, default_value_t = 120)]
    pub height: u32,
    /// Pixel format: gray (8-bit grayscale, as in the paper) or rgb.
    #[arg(long, default_value = "gray")]
    pub format: String,
    /// Horizontal field of view in degrees.
    #[arg(long, default_value_t = 60.0)]
    pub hfov: f32,
    /// Camera height above the road in metres.
    #[arg(long, default_value_t = 1.35)]
    pub cam_height: f32,
    /// Camera pitch in degrees, positive looks down.
    #[arg(long, default_value_t = 4.0)]
    pub pitch: f32,
}

impl CameraArgs {
    pub fn config(&self) -> Result<CameraConfig> {
        let layout: PixelLayout = self.format.parse().context("--format")?;
        let c = CameraConfig {
            width: self.width,
            height: self.height,
            layout,
            hfov_deg: self.hfov,
            height_m: self.cam_height,
            pitch_deg: self.pitch,
        };
        c.validate().context("camera options")?;
        Ok(c)
    }
}

#[derive(Args)]
struct CollectArgs {
    /// Dataset directory; an existing dataset there is extended with new drives.
    #[arg(long)]
    out: PathBuf,
    /// Frames to write in this run (split evenly across the conditions).
    #[arg(long)]
    frames: u64,
    /// Base seed; each drive's world seed is derived from it and the drive id.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Comma list of conditions, or `all`.
    #[arg(long, default_value = "all")]
    conditions: String,
    #[command(flatten)]
    camera: CameraArgs,
    /// Frames per drive at most (a new world, seed and drive id after that many).
    #[arg(long, default_value_t = 1200)]
    drive_frames: u64,
    /// Traffic density, 0 (empty) to 3.
    #[arg(long, default_value_t = 1.0)]
    traffic: f32,
    /// free, lead-vehicle-stops, cut-in, or mixed (drives rotate through the three).
    #[arg(long, default_value = "mixed")]
    scenario: String,
    /// Strength of the expert's steering noise injection (0 = none); the recoveries are data.
    #[arg(long, default_value_t = 1.0)]
    noise: f32,
    /// The expert's speed limit on highways in m/s (default: the world's, 27). Record at the
    /// speed the pilot will cruise at: the steering a curve needs depends on the speed.
    #[arg(long)]
    highway_speed_limit: Option<f32>,
    /// The expert's speed limit in the city in m/s (default: the world's, 13).
    #[arg(long)]
    city_speed_limit: Option<f32>,
}

#[derive(Args)]
struct RenderArgs {
    /// Condition, e.g. city-night-rain.
    #[arg(long)]
    scene: String,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Seconds the expert drives before the frame is taken.
    #[arg(long, default_value_t = 8.0)]
    time: f64,
    #[command(flatten)]
    camera: CameraArgs,
    /// Output PNG file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct GalleryArgs {
    /// Output directory (one PNG per condition and all.png).
    #[arg(long, default_value = "docs/gallery")]
    out: PathBuf,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Seconds the expert drives before each shot.
    #[arg(long, default_value_t = 40.0)]
    time: f64,
}

#[derive(Args)]
struct BalanceArgs {
    /// Input dataset directory.
    #[arg(long = "in")]
    input: PathBuf,
    /// Output dataset directory (must not hold a dataset yet).
    #[arg(long)]
    out: PathBuf,
    /// |steering| below this counts as straight driving.
    #[arg(long, default_value_t = 0.04)]
    straight: f32,
    /// Fraction of the straight-driving frames to keep.
    #[arg(long, default_value_t = 0.25)]
    keep_straight: f32,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(Args)]
struct MirrorArgs {
    #[arg(long = "in")]
    input: PathBuf,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct BenchArgs {
    /// Frames rendered per configuration.
    #[arg(long, default_value_t = 2000)]
    frames: u32,
    /// Condition to render.
    #[arg(long, default_value = "city-night-rain")]
    scene: String,
    /// Traffic density (the default is the busiest allowed road).
    #[arg(long, default_value_t = 2.0)]
    traffic: f32,
    /// Which configurations: gray160 (160x120 gray, target 1000 fps), rgb320 (320x240 RGB,
    /// target 300 fps), or both.
    #[arg(long, default_value = "both")]
    only: String,
}

fn main() {
    logging::init("info", false);
    let cli = Cli::parse();
    let res = match cli.cmd {
        Cmd::Collect(a) => collect(a),
        Cmd::Render(a) => render(a),
        Cmd::Gallery(a) => gallery(a),
        Cmd::Balance(a) => balance(a),
        Cmd::Mirror(a) => mirror(a),
        Cmd::Drive(a) => drive::run(a),
        Cmd::Window(a) => window::run(a),
        Cmd::Bench(a) => bench(a),
    };
    if let Err(e) = res {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// Seed of drive `drive` in a collection with base seed `seed`.
fn drive_seed(seed: u64, drive: u32) -> u64 {
    // 32 bits, so every CSV/JSON reader keeps it exact.
    sim::rng::mix64(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (drive as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03),
    ) >> 32
}

fn collect(a: CollectArgs) -> Result<()> {
    let conds = Condition::parse_list(&a.conditions).context("--conditions")?;
    if conds.is_empty() {
        bail!("--conditions lists no condition");
    }
    if a.drive_frames == 0 {
        bail!("--drive-frames must be at least 1");
    }
    let scenarios: Vec<Scenario> = if a.scenario == "mixed" {
        vec![Scenario::Free, Scenario::LeadVehicleStops, Scenario::CutIn]
    } else {
        vec![a
            .scenario
            .parse()
            .context("--scenario (free, lead-vehicle-stops, cut-in or mixed)")?]
    };
    let camera = a.camera.config()?;
    let mut writer = DatasetWriter::open(&a.out, &camera)
        .with_context(|| format!("opening dataset {}", a.out.display()))?;
    let existing = writer.frames();
    if existing > 0 {
        tracing::info!(
            frames = existing,
            "extending existing dataset {}",
            a.out.display()
        );
    }
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))
            .context("installing the Ctrl-C handler")?;
    }
    // Frames per condition, then drives of at most drive_frames each.
    let n = conds.len() as u64;
    let mut plan: Vec<(Condition, u64)> = Vec::new();
    for (i, c) in conds.iter().enumerate() {
        let mut share = a.frames / n + u64::from((i as u64) < a.frames % n);
        while share > 0 {
            let k = share.min(a.drive_frames);
            plan.push((*c, k));
            share -= k;
        }
    }
    let bar = indicatif::ProgressBar::new(a.frames);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames {per_sec} eta {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let mut written = 0u64;
    let ticks_per_frame = (World::TICK_HZ / dataset::FPS as f64).round() as usize;
    let dt = 1.0 / World::TICK_HZ;
    let mut pixels = vec![0u8; camera.frame_bytes()];
    'drives: for (k, (cond, frames)) in plan.iter().enumerate() {
        let drive_id = writer.next_drive_id();
        let seed = drive_seed(a.seed, drive_id);
        let scenario = scenarios[(drive_id as usize + k) % scenarios.len()];
        let mut cfg = WorldConfig::new(seed, *cond);
        cfg.camera = camera;
        cfg.traffic = a.traffic;
        cfg.scenario = scenario;
        cfg.expert_noise = a.noise;
        let limit = match cond.road {
            sim::Road::Highway => a.highway_speed_limit,
            sim::Road::City => a.city_speed_limit,
        };
        if let Some(v) = limit {
            cfg.speed_limit_mps = v;
        }
        let mut world =
            World::new(cfg).with_context(|| format!("building the world for {cond}"))?;
        let id = writer.begin_drive(DriveInfo {
            id: 0,
            condition: cond.to_string(),
            seed,
            scenario: scenario.to_string(),
            traffic: a.traffic,
            expert_noise: a.noise,
            derived: None,
        });
        bar.set_message(format!("drive {id} {cond}"));
        for _ in 0..*frames {
            if stop.load(Ordering::SeqCst) {
                break 'drives;
            }
            for _ in 0..ticks_per_frame {
                let input = world.expert_input();
                world.step(&input, dt);
            }
            world.render(&mut pixels);
            let gt = world.ground_truth();
            let (row, boxes) = dataset::row_from_truth(&gt, id, *cond, seed);
            writer
                .write_frame(&pixels, row, boxes)
                .with_context(|| format!("writing a frame to {}", a.out.display()))?;
            written += 1;
            bar.inc(1);
        }
        let st = world.stats();
        tracing::info!(drive = id, condition = %cond, seed, scenario = %scenario, interventions = st.interventions, collisions = st.collisions, distance_m = st.distance_m as u64, "drive done");
    }
    bar.finish_and_clear();
    let total = writer
        .finish()
        .with_context(|| format!("finalising {}", a.out.display()))?;
    let secs = started.elapsed().as_secs_f64();
    if stop.load(Ordering::SeqCst) {
        eprintln!("interrupted: wrote {written} frames; {} now holds {total} valid frames (rerun to extend)", a.out.display());
    } else {
        eprintln!(
            "wrote {written} frames in {secs:.1} s ({:.0} frames/s); {} holds {total} frames",
            written as f64 / secs.max(1e-9),
            a.out.display()
        );
    }
    Ok(())
}

fn render_scene(
    cond: Condition,
    seed: u64,
    time: f64,
    camera: CameraConfig,
) -> Result<(World, Vec<u8>)> {
    let mut cfg = WorldConfig::new(seed, cond);
    cfg.camera = camera;
    let mut world = World::new(cfg)?;
    let steps = (time.max(0.0) * World::TICK_HZ).round() as usize;
    for _ in 0..steps {
        let i = world.expert_input();
        world.step(&i, 1.0 / World::TICK_HZ);
    }
    let mut buf = vec![0u8; camera.frame_bytes()];
    world.render(&mut buf);
    Ok((world, buf))
}

fn save_png(path: &Path, buf: &[u8], camera: &CameraConfig) -> Result<()> {
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
    }
    dataset::write_png(path, buf, camera.width, camera.height, camera.layout)
        .with_context(|| format!("writing {}", path.display()))
}

fn render(a: RenderArgs) -> Result<()> {
    let cond: Condition = a.scene.parse().context("--scene")?;
    let camera = a.camera.config()?;
    let (world, buf) = render_scene(cond, a.seed, a.time, camera)?;
    save_png(&a.out, &buf, &camera)?;
    let gt = world.ground_truth();
    println!(
        "{}: {cond} seed {} t={:.1}s speed {:.1} m/s steering {:+.3} offset {:+.2} m, {} vehicles visible",
        a.out.display(),
        a.seed,
        gt.time_s,
        gt.speed_mps,
        gt.steering,
        gt.lateral_offset_m,
        gt.vehicles.len()
    );
    Ok(())
}

fn gallery(a: GalleryArgs) -> Result<()> {
    let camera = CameraConfig {
        width: 320,
        height: 240,
        layout: PixelLayout::Rgb8,
        ..CameraConfig::default()
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let (cols, rows) = (4usize, 2usize);
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut montage = vec![0u8; cols * w * rows * h * 3];
    for (k, cond) in Condition::paper_eight().iter().enumerate() {
        let (_, buf) = render_scene(*cond, a.seed, a.time, camera)?;
        let path = a.out.join(format!("{cond}.png"));
        save_png(&path, &buf, &camera)?;
        let (ox, oy) = ((k % cols) * w, (k / cols) * h);
        for y in 0..h {
            let src = &buf[y * w * 3..(y + 1) * w * 3];
            let dst = ((oy + y) * cols * w + ox) * 3;
            montage[dst..dst + w * 3].copy_from_slice(src);
        }
        println!("{}", path.display());
    }
    let mc = CameraConfig {
        width: (cols * w) as u32,
        height: (rows * h) as u32,
        ..camera
    };
    let path = a.out.join("all.png");
    dataset::write_png(&path, &montage, mc.width, mc.height, PixelLayout::Rgb8)
        .with_context(|| format!("writing {}", path.display()))?;
    println!("{}", path.display());
    Ok(())
}

fn balance(a: BalanceArgs) -> Result<()> {
    if !(0.0..=1.0).contains(&a.keep_straight) {
        bail!(
            "--keep-straight must be in [0, 1], found {}",
            a.keep_straight
        );
    }
    let r = dataset::balance(&a.input, &a.out, a.straight, a.keep_straight, a.seed)
        .with_context(|| format!("balancing {} into {}", a.input.display(), a.out.display()))?;
    println!(
        "steering histogram before ({} frames):\n{}",
        r.total,
        dataset::format_histogram(&r.before)
    );
    println!(
        "after ({} frames kept):\n{}",
        r.kept,
        dataset::format_histogram(&r.after)
    );
    Ok(())
}

fn mirror(a: MirrorArgs) -> Result<()> {
    let r = dataset::mirror(&a.input, &a.out)
        .with_context(|| format!("mirroring {} into {}", a.input.display(), a.out.display()))?;
    println!(
        "steering histogram before ({} frames):\n{}",
        r.total,
        dataset::format_histogram(&r.before)
    );
    println!(
        "after ({} frames):\n{}",
        r.kept,
        dataset::format_histogram(&r.after)
    );
    Ok(())
}

fn bench(a: BenchArgs) -> Result<()> {
    let cond: Condition = a.scene.parse().context("--scene")?;
    println!(
        "rendering {} frames per configuration of {cond}, traffic {}, one thread",
        a.frames, a.traffic
    );
    let all = [
        (160u32, 120u32, PixelLayout::Gray8, 1000.0, "gray160"),
        (320, 240, PixelLayout::Rgb8, 300.0, "rgb320"),
    ];
    if !matches!(a.only.as_str(), "both" | "gray160" | "rgb320") {
        bail!("--only must be gray160, rgb320 or both, found {:?}", a.only);
    }
    for (w, h, layout, target, name) in all {
        if a.only != "both" && a.only != name {
            continue;
        }
        let mut cfg = WorldConfig::new(7, cond);
        cfg.camera = CameraConfig {
            width: w,
            height: h,
            layout,
            ..CameraConfig::default()
        };
        cfg.traffic = a.traffic;
        let mut world = World::new(cfg)?;
        // Drive a little first so the view is full of traffic.
        for _ in 0..300 {
            let i = world.expert_input();
            world.step(&i, 1.0 / 30.0);
        }
        let mut buf = vec![0u8; cfg_bytes(w, h, layout)];
        let mut render_s = 0.0;
        let mut render_cpu = 0.0;
        let mut step_s = 0.0;
        for _ in 0..a.frames {
            let t0 = Instant::now();
            let i = world.expert_input();
            world.step(&i, 1.0 / 30.0);
            let t1 = Instant::now();
            let c1 = thread_cpu_s();
            world.render(&mut buf);
            render_cpu += thread_cpu_s() - c1;
            render_s += t1.elapsed().as_secs_f64();
            step_s += (t1 - t0).as_secs_f64();
        }
        let fps = a.frames as f64 / render_s;
        let cpu_fps = a.frames as f64 / render_cpu.max(1e-9);
        println!(
            "{w}x{h} {:?}: {cpu_fps:.0} frames/s per CPU-second ({fps:.0} by wall clock), target >= {target}: {}; world step {:.1} us/tick; {} vehicles in view",
            layout,
            if cpu_fps >= target { "ok" } else { "BELOW TARGET" },
            step_s / a.frames as f64 * 1e6,
            world.ground_truth().vehicles.len(),
        );
    }
    Ok(())
}

/// CPU time of this thread: on a shared machine it measures the one core we used, not the
/// time other processes took from us.
fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_THREAD_CPUTIME_ID is always valid on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn cfg_bytes(w: u32, h: u32, layout: PixelLayout) -> usize {
    w as usize * h as usize * layout.bytes_per_pixel()
}
