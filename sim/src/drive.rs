//! `sim drive`: a person drives in a window (minifb), as the paper's human driver did, and can
//! record a dataset while driving.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use minifb::{Key, Window, WindowOptions};
use sim::dataset::{self, DatasetWriter, DriveInfo};
use sim::{CameraConfig, Condition, DriverInput, PixelLayout, World, WorldConfig};

use crate::hud;

#[derive(Args)]
pub struct DriveArgs {
    /// Condition, e.g. city-day-sunny.
    #[arg(long, default_value = "highway-day-sunny")]
    scene: String,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Window (view) size; the recorded frames use the dataset camera options below.
    #[arg(long, default_value_t = 640)]
    view_width: u32,
    #[arg(long, default_value_t = 480)]
    view_height: u32,
    /// Record a dataset into this directory (R toggles recording; extends an existing one).
    #[arg(long)]
    record: Option<PathBuf>,
    #[command(flatten)]
    camera: crate::CameraArgs,
    /// Traffic density, 0 to 3.
    #[arg(long, default_value_t = 1.0)]
    traffic: f32,
    /// Start with the expert driving (E toggles it at any time).
    #[arg(long)]
    expert: bool,
    /// Start recording at once (needs --record).
    #[arg(long)]
    recording: bool,
    /// Quit by itself after this many simulated seconds (for scripted runs).
    #[arg(long)]
    exit_after: Option<f64>,
    /// Save the last window frame, HUD included, to this PNG on exit.
    #[arg(long)]
    screenshot: Option<PathBuf>,
}

pub fn run(a: DriveArgs) -> Result<()> {
    if std::env::var_os("DISPLAY").is_none() && std::env::var_os("WAYLAND_DISPLAY").is_none() {
        bail!("sim drive needs a display: DISPLAY is not set (run it on a desktop, or under Xvfb: `xvfb-run sim drive`)");
    }
    let cond: Condition = a.scene.parse().context("--scene")?;
    let rec_camera = a.camera.config()?;
    let view = CameraConfig {
        width: a.view_width,
        height: a.view_height,
        layout: PixelLayout::Rgb8,
        ..rec_camera
    };
    view.validate().context("--view-width/--view-height")?;
    let mut cfg = WorldConfig::new(a.seed, cond);
    cfg.camera = rec_camera;
    cfg.traffic = a.traffic;
    let mut world = World::new(cfg).context("building the world")?;
    let (w, h) = (view.width as usize, view.height as usize);
    let mut window = Window::new(
        "dualdrive sim  W/A/S/D drive, space handbrake, E expert, R record, Esc quit",
        w,
        h,
        WindowOptions::default(),
    )
    .map_err(|e| anyhow::anyhow!("cannot open a window: {e} (is there a display? try xvfb-run)"))?;
    let mut writer = match &a.record {
        Some(dir) => Some(
            DatasetWriter::open(dir, &rec_camera)
                .with_context(|| format!("opening {}", dir.display()))?,
        ),
        None => None,
    };
    let mut drive_id = None;
    if a.recording && a.record.is_none() {
        bail!("--recording needs --record DIR");
    }
    let mut recording = a.recording;
    let mut expert = a.expert;
    let mut rgb = vec![0u8; view.frame_bytes()];
    let mut rec_px = vec![0u8; rec_camera.frame_bytes()];
    let mut frame = vec![0u32; w * h];
    let dt = 1.0 / World::TICK_HZ;
    let ticks_per_frame = (World::TICK_HZ / dataset::FPS as f64).round() as u64;
    let mut last = Instant::now();
    let mut prev_r = false;
    let mut prev_e = false;
    while window.is_open()
        && !window.is_key_down(Key::Escape)
        && a.exit_after.is_none_or(|t| world.time_s() < t)
    {
        let r = window.is_key_down(Key::R);
        if r && !prev_r && writer.is_some() {
            recording = !recording;
        }
        prev_r = r;
        let e = window.is_key_down(Key::E);
        if e && !prev_e {
            expert = !expert;
        }
        prev_e = e;
        let key = |k: Key| if window.is_key_down(k) { 1.0f32 } else { 0.0 };
        let input = if expert {
            world.expert_input()
        } else {
            DriverInput::Keys {
                duty: [
                    key(Key::W),
                    key(Key::A),
                    key(Key::S),
                    key(Key::D),
                    key(Key::Space),
                ],
            }
        };
        world.step(&input, dt);
        if recording && world.tick() % ticks_per_frame == 0 {
            if let Some(wr) = writer.as_mut() {
                let id = *drive_id.get_or_insert_with(|| {
                    wr.begin_drive(DriveInfo {
                        id: 0,
                        condition: cond.to_string(),
                        seed: a.seed,
                        scenario: "free".into(),
                        traffic: a.traffic,
                        expert_noise: 0.0,
                        derived: Some("human driver (sim drive)".into()),
                    })
                });
                world.render(&mut rec_px);
                let gt = world.ground_truth();
                let (row, boxes) = dataset::row_from_truth(&gt, id, cond, a.seed);
                wr.write_frame(&rec_px, row, boxes)
                    .context("recording a frame")?;
            }
        }
        world
            .render_view(&view, &mut rgb)
            .context("rendering the view")?;
        for (o, p) in frame.iter_mut().zip(rgb.chunks_exact(3)) {
            *o = (p[0] as u32) << 16 | (p[1] as u32) << 8 | p[2] as u32;
        }
        draw_hud(&mut frame, w, h, &world, expert, recording, cond);
        window
            .update_with_buffer(&frame, w, h)
            .map_err(|e| anyhow::anyhow!("window update failed: {e}"))?;
        // Real-time pacing at the tick rate.
        let next = last + Duration::from_secs_f64(dt);
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
        last = Instant::now().max(next);
    }
    if let Some(path) = &a.screenshot {
        let px: Vec<u8> = frame
            .iter()
            .flat_map(|p| [(p >> 16) as u8, (p >> 8) as u8, *p as u8])
            .collect();
        dataset::write_png(path, &px, w as u32, h as u32, PixelLayout::Rgb8)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(wr) = writer {
        let n = wr.finish().context("finalising the recording")?;
        eprintln!("recording holds {n} frames");
    }
    let s = world.stats();
    eprintln!(
        "drove {:.0} m in {:.0} s, {} interventions, autonomy {:.0}%",
        s.distance_m, s.elapsed_s, s.interventions, s.autonomy_pct
    );
    Ok(())
}

fn draw_hud(
    frame: &mut [u32],
    w: usize,
    h: usize,
    world: &World,
    expert: bool,
    recording: bool,
    cond: Condition,
) {
    let gt = world.ground_truth();
    let st = world.stats();
    let scale = (w / 320).max(1);
    let white = 0xffffff;
    hud::fill(frame, w, h, 0, 0, w, 8 * scale, 0x101010);
    let mode = if expert { "EXPERT" } else { "MANUAL" };
    let line = format!(
        "{:>3.0} KM/H  {mode}  {cond}  INT {}  AUT {:.0}%{}",
        gt.speed_mps * 3.6,
        st.interventions,
        st.autonomy_pct,
        if recording { "  REC" } else { "" }
    );
    hud::text(frame, w, h, 2 * scale, 2 * scale, scale, white, &line);
    // Steering bar: centre mark and the wheel position.
    let bw = w / 3;
    let bx = (w - bw) / 2;
    let by = h - 6 * scale;
    hud::fill(frame, w, h, bx, by, bw, 2 * scale, 0x404040);
    hud::fill(
        frame,
        w,
        h,
        bx + bw / 2,
        by - scale,
        scale,
        4 * scale,
        white,
    );
    let pos = ((gt.steering + 1.0) * 0.5 * bw as f32) as usize;
    hud::fill(
        frame,
        w,
        h,
        bx + pos.min(bw - 1),
        by - 2 * scale,
        2 * scale,
        6 * scale,
        0xffa020,
    );
}
