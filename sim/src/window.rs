//! `sim window`: the simulator as a "game" in a real window that the real keyboard drives — the
//! paper's loop with dualdrive's world in place of GTA V:
//!
//! ```text
//! sim window → screen capture (frame-server --source screen) → steer-proc + brake-proc
//!            → actuator --output keyboard → OS key presses (XTest) → sim window
//! ```
//!
//! The window shows the camera image only (no HUD over it): by default the world renders the
//! model camera itself (160x120 gray) and every camera pixel becomes a `--scale` x `--scale`
//! block, so frame-server's area downscale of the window gives back exactly the frame the models
//! were trained on (gray → equal RGB → the same gray; a block's mean is its value). The world
//! ticks on the wall clock at 30 ticks/s; each tick applies, as a duty cycle, the fraction of the
//! tick each of W/A/S/D/space was held in the window (key events are taken from the X
//! connection every `--poll-ms`, so an actuator's duty-cycled presses are integrated, not
//! sampled). Interventions, collisions and autonomy are the world's own statistics. On exit
//! (`--exit-after`, Esc, the window closed, SIGINT/SIGTERM) a JSON summary is written.

use std::cell::RefCell;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, ValueEnum};
use minifb::{InputCallback, Key, Window, WindowOptions};
use serde_json::json;
use sim::{CameraConfig, Condition, DriverInput, PixelLayout, Scenario, World, WorldConfig};

use crate::hud;

/// The default window title (what `frame-server --source screen --window` looks for).
pub const DEFAULT_TITLE: &str = "dualdrive sim window";

/// Our keys in the order of a [`DriverInput::Keys`] duty array.
const KEYS: [(Key, &str); 5] = [
    (Key::W, "w"),
    (Key::A, "a"),
    (Key::S, "s"),
    (Key::D, "d"),
    (Key::Space, "space"),
];

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RenderMode {
    /// Render the model camera (--width/--height/--format, default 160x120 gray) and show each
    /// pixel as a --scale x --scale block: a capture scaled back down is exactly that frame.
    Camera,
    /// Render the world at the window's full resolution in colour (nicer to look at, ~4x the
    /// CPU; a capture scaled down is then a supersampled, not the trained-on, image).
    View,
}

#[derive(Args)]
pub struct WindowArgs {
    /// Condition, e.g. highway-day-sunny or city-night-rain.
    #[arg(long, default_value = "highway-day-sunny")]
    scene: String,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Traffic density, 0 to 3.
    #[arg(long, default_value_t = 1.0)]
    traffic: f32,
    /// free, lead-vehicle-stops or cut-in.
    #[arg(long, default_value = "free")]
    scenario: String,
    /// The ego's speed limit in m/s (default: the world's, 27 on highways, 13 in the city).
    #[arg(long)]
    speed_limit: Option<f32>,
    /// The camera the world renders (with --render camera also what the window shows, scaled).
    #[command(flatten)]
    camera: crate::CameraArgs,
    /// Window pixels per camera pixel: 4 gives a 640x480 window for the 160x120 camera.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=8))]
    scale: u32,
    /// camera: the model camera upscaled (what the models were trained on); view: a full
    /// resolution colour rendering.
    #[arg(long, value_enum, default_value = "camera")]
    render: RenderMode,
    /// Window title, for `frame-server --source screen --window TITLE`.
    #[arg(long, default_value = DEFAULT_TITLE)]
    title: String,
    /// Window position on the screen, X,Y in pixels (a window manager may override it). Keep
    /// the window unobscured (X11 cannot capture covered parts) and focused (keys go to the
    /// focused window).
    #[arg(long, default_value = "0,0", value_parser = parse_position)]
    position: (isize, isize),
    /// A status line under the image (speed, interventions, autonomy, keys). It is outside the
    /// camera image: capture with `--crop 0,0,W,H` (W,H = the image size) so it stays out of
    /// the frames.
    #[arg(long)]
    status_bar: bool,
    /// Hold the world at its first frame until the first key press arrives (so a controller
    /// that is still loading its models does not lose the first seconds).
    #[arg(long)]
    start_on_key: bool,
    /// Quit after this many seconds of world time.
    #[arg(long)]
    exit_after: Option<f64>,
    /// Write a JSON summary here: at exit (however it exits, SIGTERM included) and at every
    /// --checkpoint-s of world time, with the statistics at each checkpoint.
    #[arg(long)]
    summary: Option<PathBuf>,
    /// World seconds between checkpoints in the summary (0 = none).
    #[arg(long, default_value_t = 10.0)]
    checkpoint_s: f64,
    /// Write one CSV line per tick here (world time, lateral offset, heading error, speed,
    /// wheel, curvature, the five key duties, interventions): for diagnosing a drive.
    #[arg(long)]
    trace: Option<PathBuf>,
    /// Milliseconds between reads of the window's key events within a tick (1-16). A press and
    /// its release read in the same batch count as no time held, so keep this well under the
    /// shortest key pulse (the actuator's duty cycles send pulses of a few ms).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=16))]
    poll_ms: u64,
}

/// Key transitions as the window reports them, stamped when they were read.
#[derive(Default)]
struct KeyEvents {
    events: Vec<(Instant, usize, bool)>,
    escape: bool,
}

struct Recorder(Rc<RefCell<KeyEvents>>);

impl InputCallback for Recorder {
    fn add_char(&mut self, _uni_char: u32) {}

    fn set_key_state(&mut self, key: Key, state: bool) {
        let mut ev = self.0.borrow_mut();
        if key == Key::Escape && state {
            ev.escape = true;
        }
        if let Some(i) = KEYS.iter().position(|(k, _)| *k == key) {
            ev.events.push((Instant::now(), i, state));
        }
    }
}

/// Integrates held time per key over ticks, and counts presses (up → down transitions; X
/// autorepeat's repeated presses of a held key are not counted).
#[derive(Debug, Clone, Default)]
pub struct KeyIntegrator {
    down: [bool; 5],
    since: [Option<Instant>; 5],
    held_ns: [u64; 5],
    pub presses: [u64; 5],
    pub held_total_s: [f64; 5],
}

impl KeyIntegrator {
    /// Applies one transition at `t` (within the current tick, which began at `tick_start`).
    pub fn event(&mut self, t: Instant, key: usize, down: bool, tick_start: Instant) {
        if key >= 5 || self.down[key] == down {
            return;
        }
        if down {
            self.presses[key] += 1;
            self.since[key] = Some(t.max(tick_start));
        } else if let Some(s) = self.since[key].take() {
            let ns = t.saturating_duration_since(s).as_nanos() as u64;
            self.held_ns[key] += ns;
        }
        self.down[key] = down;
    }

    /// The duty of each key over [`tick_start`, `tick_end`], and starts the next tick there.
    #[allow(clippy::needless_range_loop)] // k indexes four parallel arrays
    pub fn finish_tick(&mut self, tick_start: Instant, tick_end: Instant) -> [f32; 5] {
        let len = tick_end.saturating_duration_since(tick_start).as_nanos() as f64;
        let mut duty = [0.0f32; 5];
        for k in 0..5 {
            if self.down[k] {
                let s = self.since[k].unwrap_or(tick_start).max(tick_start);
                self.held_ns[k] += tick_end.saturating_duration_since(s).as_nanos() as u64;
                self.since[k] = Some(tick_end);
            }
            duty[k] = if len > 0.0 {
                (self.held_ns[k] as f64 / len).clamp(0.0, 1.0) as f32
            } else {
                0.0
            };
            self.held_total_s[k] += self.held_ns[k] as f64 * 1e-9;
            self.held_ns[k] = 0;
        }
        duty
    }

    pub fn held_bits(&self) -> u32 {
        self.down
            .iter()
            .enumerate()
            .filter(|(_, d)| **d)
            .map(|(i, _)| 1 << i)
            .sum()
    }
}

/// Running statistics of the drive besides the world's own.
#[derive(Debug, Clone, Default)]
struct Tally {
    ticks: u64,
    abs_offset_sum: f64,
    max_abs_offset: f64,
    frames: u64,
    late_ticks: u64,
    dropped_ticks: u64,
    checkpoints: Vec<serde_json::Value>,
}

fn stats_json(world: &World, tally: &Tally) -> serde_json::Value {
    let s = world.stats();
    json!({
        "world_s": s.elapsed_s,
        "distance_m": s.distance_m,
        "interventions": s.interventions,
        "collisions": s.collisions,
        "autonomy_pct": s.autonomy_pct,
        "mean_abs_offset_m": if tally.ticks > 0 { tally.abs_offset_sum / tally.ticks as f64 } else { 0.0 },
    })
}

#[allow(clippy::too_many_arguments)]
fn summary_json(
    a: &WindowArgs,
    cond: Condition,
    world: &World,
    tally: &Tally,
    keys: &KeyIntegrator,
    wall_s: f64,
    exit: &str,
    window: (usize, usize),
) -> serde_json::Value {
    let mut v = stats_json(world, tally);
    let presses: serde_json::Map<String, serde_json::Value> = KEYS
        .iter()
        .zip(keys.presses)
        .map(|((_, n), c)| (n.to_string(), json!(c)))
        .collect();
    let held: serde_json::Map<String, serde_json::Value> = KEYS
        .iter()
        .zip(keys.held_total_s)
        .map(|((_, n), s)| (n.to_string(), json!(s)))
        .collect();
    let extra = json!({
        "scene": cond.to_string(),
        "seed": a.seed,
        "traffic": a.traffic,
        "scenario": a.scenario,
        "title": a.title,
        "window": [window.0, window.1],
        "render": format!("{:?}", a.render).to_lowercase(),
        "wall_s": wall_s,
        "ticks": tally.ticks,
        "frames_shown": tally.frames,
        "late_ticks": tally.late_ticks,
        "dropped_ticks": tally.dropped_ticks,
        "max_abs_offset_m": tally.max_abs_offset,
        "key_presses": presses,
        "key_presses_total": keys.presses.iter().sum::<u64>(),
        "key_held_s": held,
        "exit": exit,
        "checkpoints": tally.checkpoints,
    });
    if let (Some(o), serde_json::Value::Object(e)) = (v.as_object_mut(), extra) {
        o.extend(e);
    }
    v
}

/// Writes `value` to `path` atomically (a temporary file renamed over it).
fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(value).context("encoding the summary")?;
    std::fs::write(&tmp, text + "\n").with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming onto {}", path.display()))
}

/// Copies a rendered camera frame into the window buffer, each pixel a `scale` x `scale` block.
pub fn upscale_into(
    px: &[u8],
    cam: &CameraConfig,
    scale: usize,
    frame: &mut [u32],
    frame_w: usize,
) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let bpp = cam.layout.bytes_per_pixel();
    for y in 0..h {
        let src = &px[y * w * bpp..(y + 1) * w * bpp];
        let row0 = y * scale * frame_w;
        {
            let out = &mut frame[row0..row0 + w * scale];
            for (x, p) in src.chunks_exact(bpp).enumerate() {
                let c = if bpp == 1 {
                    let g = p[0] as u32;
                    g << 16 | g << 8 | g
                } else {
                    (p[0] as u32) << 16 | (p[1] as u32) << 8 | p[2] as u32
                };
                out[x * scale..(x + 1) * scale].fill(c);
            }
        }
        for r in 1..scale {
            let (a, b) = frame.split_at_mut(row0 + r * frame_w);
            b[..w * scale].copy_from_slice(&a[row0..row0 + w * scale]);
        }
    }
}

pub fn run(a: WindowArgs) -> Result<()> {
    if std::env::var_os("DISPLAY").is_none() && std::env::var_os("WAYLAND_DISPLAY").is_none() {
        bail!("sim window needs a display: DISPLAY is not set (run it on a desktop, or under Xvfb: `xvfb-run sim window`)");
    }
    if let Some(t) = a.exit_after {
        if !(t.is_finite() && t > 0.0) {
            bail!("--exit-after must be a positive number of seconds, got {t}");
        }
    }
    if !(a.checkpoint_s.is_finite() && a.checkpoint_s >= 0.0) {
        bail!("--checkpoint-s must be 0 or more, got {}", a.checkpoint_s);
    }
    let cond: Condition = a.scene.parse().context("--scene")?;
    let scenario: Scenario = a
        .scenario
        .parse()
        .context("--scenario (free, lead-vehicle-stops or cut-in)")?;
    let camera = a.camera.config()?;
    let scale = a.scale as usize;
    let (iw, ih) = (
        camera.width as usize * scale,
        camera.height as usize * scale,
    );
    let view = CameraConfig {
        width: iw as u32,
        height: ih as u32,
        layout: PixelLayout::Rgb8,
        ..camera
    };
    if a.render == RenderMode::View {
        view.validate()
            .context("--render view: the window size is the view camera (at most 640x480)")?;
    }
    let mut cfg = WorldConfig::new(a.seed, cond);
    cfg.camera = camera;
    cfg.traffic = a.traffic;
    cfg.scenario = scenario;
    if let Some(v) = a.speed_limit {
        cfg.speed_limit_mps = v;
    }
    let mut world = World::new(cfg).context("building the world")?;

    let bar_h = if a.status_bar {
        8 * (iw / 320).max(1)
    } else {
        0
    };
    let (w, h) = (iw, ih + bar_h);
    let mut window = Window::new(&a.title, w, h, WindowOptions::default())
        .map_err(|e| anyhow!("cannot open a window: {e} (is there a display? try xvfb-run)"))?;
    window.set_position(a.position.0, a.position.1);
    // We pace ourselves; minifb's default 4 ms rate limit would add sleeps to every update.
    window.set_target_fps(0);
    let events = Rc::new(RefCell::new(KeyEvents::default()));
    window.set_input_callback(Box::new(Recorder(events.clone())));

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))
            .context("installing the SIGINT/SIGTERM handler")?;
    }
    tracing::info!(title = %a.title, width = w, height = h, image_w = iw, image_h = ih, scene = %cond, seed = a.seed, "sim window open");

    let mut cam_px = vec![0u8; camera.frame_bytes()];
    let mut view_px = vec![
        0u8;
        if a.render == RenderMode::View {
            view.frame_bytes()
        } else {
            0
        }
    ];
    let mut frame = vec![0u32; w * h];
    let mut keys = KeyIntegrator::default();
    let mut tally = Tally::default();
    let dt = 1.0 / World::TICK_HZ;
    let tick = Duration::from_secs_f64(dt);
    let poll = Duration::from_millis(a.poll_ms);
    let mut started = !a.start_on_key;
    let wall0 = Instant::now();
    let mut tick_start = Instant::now();
    let mut next_checkpoint = a.checkpoint_s;
    let mut trace = match &a.trace {
        Some(p) => {
            let f =
                std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?;
            let mut w = std::io::BufWriter::new(f);
            writeln!(w, "t_s,wall_s,offset_m,heading_rad,speed_mps,wheel,curvature,w,a,s,d,space,interventions")?;
            Some(w)
        }
        None => None,
    };
    let mut draw = |world: &mut World,
                    window: &mut Window,
                    frame: &mut Vec<u32>,
                    keys: &KeyIntegrator|
     -> Result<()> {
        match a.render {
            RenderMode::Camera => {
                world.render(&mut cam_px);
                upscale_into(&cam_px, &camera, scale, frame, w);
            }
            RenderMode::View => {
                world
                    .render_view(&view, &mut view_px)
                    .context("rendering the view")?;
                for (o, p) in frame.iter_mut().zip(view_px.chunks_exact(3)) {
                    *o = (p[0] as u32) << 16 | (p[1] as u32) << 8 | p[2] as u32;
                }
            }
        }
        if bar_h > 0 {
            let st = world.stats();
            let gt = world.ground_truth();
            hud::fill(frame, w, h, 0, ih, w, bar_h, 0x101010);
            let line = format!(
                "{:>3.0} KM/H  INT {}  AUT {:.0}%  T {:.0}S  KEYS {}",
                gt.speed_mps * 3.6,
                st.interventions,
                st.autonomy_pct,
                st.elapsed_s,
                schemas_free_key_names(keys.held_bits())
            );
            let s = (w / 320).max(1);
            hud::text(frame, w, h, 2 * s, ih + s, s, 0xffffff, &line);
        }
        window
            .update_with_buffer(frame, w, h)
            .map_err(|e| anyhow!("window update failed: {e}"))
    };

    let result: Result<&str> = (|| {
        draw(&mut world, &mut window, &mut frame, &keys)?;
        tally.frames += 1;
        loop {
            if stop.load(Ordering::SeqCst) {
                return Ok("signal");
            }
            if !window.is_open() {
                return Ok("window closed");
            }
            if a.exit_after.is_some_and(|t| world.time_s() + 1e-9 >= t) {
                return Ok("exit-after");
            }
            // Read key events until the tick is over.
            loop {
                window.update();
                let pending: Vec<(Instant, usize, bool)> =
                    std::mem::take(&mut events.borrow_mut().events);
                for (t, k, down) in pending {
                    if !started && down {
                        started = true;
                        tick_start = t;
                        tracing::info!("first key press: the world starts");
                    }
                    keys.event(t, k, down, tick_start);
                }
                if events.borrow().escape {
                    return Ok("escape");
                }
                if stop.load(Ordering::SeqCst) || !window.is_open() {
                    break;
                }
                let now = Instant::now();
                if started && now >= tick_start + tick {
                    break;
                }
                let left = if started {
                    (tick_start + tick).saturating_duration_since(now)
                } else {
                    poll
                };
                std::thread::sleep(left.min(poll));
            }
            if !started {
                continue;
            }
            let deadline = tick_start + tick;
            let duty = keys.finish_tick(tick_start, deadline);
            world.step(&DriverInput::Keys { duty }, dt);
            let gt = world.ground_truth();
            let off = gt.lateral_offset_m.abs() as f64;
            if let Some(t) = trace.as_mut() {
                writeln!(
                    t,
                    "{:.4},{:.4},{:.4},{:.5},{:.3},{:.4},{:.5},{:.3},{:.3},{:.3},{:.3},{:.3},{}",
                    gt.time_s,
                    wall0.elapsed().as_secs_f64(),
                    gt.lateral_offset_m,
                    gt.heading_error_rad,
                    gt.speed_mps,
                    gt.steering,
                    gt.curvature_1pm,
                    duty[0],
                    duty[1],
                    duty[2],
                    duty[3],
                    duty[4],
                    world.stats().interventions
                )?;
            }
            tally.ticks += 1;
            tally.abs_offset_sum += off;
            tally.max_abs_offset = tally.max_abs_offset.max(off);
            tick_start = deadline;
            let behind = Instant::now().saturating_duration_since(tick_start);
            if behind > tick {
                tally.late_ticks += 1;
            }
            if behind > 8 * tick {
                // Far behind (the machine is overloaded): drop the backlog instead of racing
                // through it, so the world stays on the wall clock.
                let n = (behind.as_secs_f64() / dt).floor() as u64;
                tally.dropped_ticks += n;
                tick_start += tick * n as u32;
                tracing::warn!(dropped = n, "fell behind the wall clock: ticks dropped");
            }
            if a.checkpoint_s > 0.0 && world.time_s() + 1e-9 >= next_checkpoint {
                next_checkpoint += a.checkpoint_s;
                let mut c = stats_json(&world, &tally);
                if let Some(o) = c.as_object_mut() {
                    o.insert(
                        "key_presses_total".into(),
                        json!(keys.presses.iter().sum::<u64>()),
                    );
                    o.insert("wall_s".into(), json!(wall0.elapsed().as_secs_f64()));
                }
                tally.checkpoints.push(c);
                if let Some(path) = &a.summary {
                    let v = summary_json(
                        &a,
                        cond,
                        &world,
                        &tally,
                        &keys,
                        wall0.elapsed().as_secs_f64(),
                        "running",
                        (w, h),
                    );
                    write_json(path, &v)?;
                }
            }
            // Only draw when not behind: a late tick is stepped first.
            if Instant::now() < tick_start + tick {
                draw(&mut world, &mut window, &mut frame, &keys)?;
                tally.frames += 1;
            }
        }
    })();
    if let Some(mut t) = trace.take() {
        t.flush().context("writing the trace")?;
    }
    let exit = match &result {
        Ok(e) => *e,
        Err(_) => "error",
    };
    let v = summary_json(
        &a,
        cond,
        &world,
        &tally,
        &keys,
        wall0.elapsed().as_secs_f64(),
        exit,
        (w, h),
    );
    if let Some(path) = &a.summary {
        write_json(path, &v)?;
    }
    let s = world.stats();
    eprintln!(
        "sim window ({exit}): {:.1} s world time, {:.0} m, {} interventions, {} collisions, autonomy {:.1}%, key presses {}",
        s.elapsed_s,
        s.distance_m,
        s.interventions,
        s.collisions,
        s.autonomy_pct,
        keys.presses.iter().sum::<u64>()
    );
    result.map(|_| ())
}

fn parse_position(s: &str) -> Result<(isize, isize), String> {
    let (x, y) = s
        .split_once(',')
        .ok_or_else(|| format!("position {s:?}: expected X,Y (e.g. 0,0)"))?;
    let p = |v: &str| {
        v.trim()
            .parse::<isize>()
            .map_err(|_| format!("position {s:?}: {v:?} is not an integer"))
    };
    Ok((p(x)?, p(y)?))
}

/// "W+D" style names of held key bits (bit order W, A, S, D, space).
fn schemas_free_key_names(bits: u32) -> String {
    let names: Vec<&str> = KEYS
        .iter()
        .enumerate()
        .filter(|(i, _)| bits & (1 << i) != 0)
        .map(|(_, (_, n))| *n)
        .collect();
    if names.is_empty() {
        "-".into()
    } else {
        names.join("+").to_uppercase()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn duty_is_the_held_fraction_of_each_tick() {
        let t0 = Instant::now();
        let ms = |n: u64| t0 + Duration::from_millis(n);
        let mut k = KeyIntegrator::default();
        // A held 10 ms of a 40 ms tick, W held throughout (pressed before the tick).
        k.event(t0, 0, true, t0);
        k.event(ms(5), 1, true, t0);
        k.event(ms(15), 1, false, t0);
        let d = k.finish_tick(t0, ms(40));
        assert!((d[0] - 1.0).abs() < 1e-6, "{d:?}");
        assert!((d[1] - 0.25).abs() < 1e-3, "{d:?}");
        // Next tick: W still held, a repeat press is ignored, then released half-way.
        k.event(ms(45), 0, true, ms(40));
        k.event(ms(60), 0, false, ms(40));
        let d = k.finish_tick(ms(40), ms(80));
        assert!((d[0] - 0.5).abs() < 1e-3, "{d:?}");
        assert_eq!(k.presses, [1, 1, 0, 0, 0]);
        assert!((k.held_total_s[0] - 0.06).abs() < 1e-6);
        assert_eq!(k.held_bits(), 0);
    }

    #[test]
    fn upscaled_gray_blocks_average_back_to_the_frame() {
        let cam = CameraConfig {
            width: 16,
            height: 12,
            layout: PixelLayout::Gray8,
            ..CameraConfig::default()
        };
        let px: Vec<u8> = (0..16 * 12).map(|i| (i * 7 % 256) as u8).collect();
        let mut frame = vec![0u32; 64 * 48];
        upscale_into(&px, &cam, 4, &mut frame, 64);
        for y in 0..12 {
            for x in 0..16 {
                let g = px[y * 16 + x] as u32;
                for dy in 0..4 {
                    for dx in 0..4 {
                        assert_eq!(frame[(y * 4 + dy) * 64 + x * 4 + dx], g << 16 | g << 8 | g);
                    }
                }
            }
        }
    }

    #[test]
    fn positions_parse() {
        assert_eq!(parse_position("10, 20"), Ok((10, 20)));
        assert!(parse_position("10").is_err());
        assert!(parse_position("a,1").is_err());
    }

    #[test]
    fn key_names() {
        assert_eq!(schemas_free_key_names(0), "-");
        assert_eq!(schemas_free_key_names(0b1001), "W+D");
    }
}
