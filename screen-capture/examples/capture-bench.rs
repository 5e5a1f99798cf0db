//! Benchmark: screen grab latency (640x480, MIT-SHM vs plain GetImage, and the whole
//! grab + convert to the 160x120 gray frame) and key-event latency from the decision to the X
//! server (XTest send + round trip) and to an X client that receives the event.
//!
//!     cargo run --release -p screen-capture --example capture-bench -- --iterations 1000
//!
//! Starts its own Xvfb unless `--display` is given. Targets: grab p99 <= 1 ms, key p99 <= 2 ms.

use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;
use os_keys::{Key, KeyMap, KeyboardOptions, KeyboardOutput};
use screen_capture::x11::X11Capture;
use screen_capture::xvfb::{TestWindow, Xvfb};
use screen_capture::{OutputSpec, PixelFormat, ScaleFilter, ScreenSource, Target};

#[derive(Debug, Parser)]
#[command(
    about = "Grab and key-event latency on X11 (starts a private Xvfb unless --display is given)"
)]
struct Args {
    /// X display to use (an Xvfb of our own when absent).
    #[arg(long)]
    display: Option<String>,
    /// Grabs per method (key round trips: half of it).
    #[arg(long, default_value_t = 1000)]
    iterations: usize,
    #[arg(long, default_value_t = 640)]
    width: u16,
    #[arg(long, default_value_t = 480)]
    height: u16,
}

struct Summary {
    p50: f64,
    p99: f64,
    max: f64,
}

fn summarise(mut us: Vec<f64>) -> Summary {
    us.sort_by(f64::total_cmp);
    let at = |p: f64| us[((p * us.len() as f64).ceil() as usize).clamp(1, us.len()) - 1];
    Summary {
        p50: at(0.5),
        p99: at(0.99),
        max: us[us.len() - 1],
    }
}

fn report(name: &str, us: Vec<f64>, target_ms: Option<f64>) {
    let n = us.len();
    let s = summarise(us);
    let verdict = target_ms.map_or(String::new(), |t| {
        if s.p99 <= t * 1000.0 {
            format!("  (target p99 <= {t} ms: met)")
        } else {
            format!("  (target p99 <= {t} ms: MISSED)")
        }
    });
    println!(
        "{name:<46} n={n:<5} p50 {:>8.3} ms  p99 {:>8.3} ms  max {:>8.3} ms{verdict}",
        s.p50 / 1000.0,
        s.p99 / 1000.0,
        s.max / 1000.0
    );
}

fn time_us(f: impl FnOnce() -> Result<()>) -> Result<f64> {
    let t = Instant::now();
    f()?;
    Ok(t.elapsed().as_secs_f64() * 1e6)
}

fn main() -> Result<()> {
    let args = Args::parse();
    if args.iterations < 10 {
        bail!("--iterations must be at least 10");
    }
    let _own;
    let display = match &args.display {
        Some(d) => d.clone(),
        None => {
            let x = Xvfb::start(1024, 768)
                .map_err(|e| anyhow!(e))
                .context("starting Xvfb")?;
            let d = x.display().to_string();
            _own = x;
            d
        }
    };
    let (w, h) = (args.width, args.height);
    let win = TestWindow::create(&display, "capture-bench", 0, 0, w, h).map_err(|e| anyhow!(e))?;
    let mut seed = 0x1234_5678u32;
    let noise: Vec<u8> = (0..w as usize * h as usize * 3)
        .map(|_| {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            seed as u8
        })
        .collect();
    win.paint_rgb(&noise).map_err(|e| anyhow!(e))?;
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "display {display}, window {w}x{h}, load average {}",
        load.trim()
    );

    let mut cap = X11Capture::open(Some(&display), &Target::Window("capture-bench".into()))?;
    println!("source: {}", cap.describe());
    let n = args.iterations;
    for _ in 0..20 {
        cap.grab_raw()?;
    }
    let shm: Vec<f64> = (0..n)
        .map(|_| time_us(|| Ok(cap.grab_raw().map(|_| ())?)))
        .collect::<Result<_>>()?;
    report(&format!("grab {w}x{h} MIT-SHM (raw BGRX)"), shm, Some(1.0));

    let gray = OutputSpec {
        width: 160,
        height: 120,
        format: PixelFormat::Gray8,
        crop: None,
        filter: ScaleFilter::Area,
    };
    let mut out = vec![0u8; w as usize * h as usize * 3];
    let full: Vec<f64> = (0..n)
        .map(|_| time_us(|| Ok(cap.grab_into(&mut out, &gray)?)))
        .collect::<Result<_>>()?;
    report(
        &format!("grab {w}x{h} MIT-SHM + area to gray 160x120"),
        full,
        None,
    );
    let bilinear = OutputSpec {
        filter: ScaleFilter::Bilinear,
        ..gray
    };
    let bl: Vec<f64> = (0..n)
        .map(|_| time_us(|| Ok(cap.grab_into(&mut out, &bilinear)?)))
        .collect::<Result<_>>()?;
    report(
        &format!("grab {w}x{h} MIT-SHM + bilinear to gray 160x120"),
        bl,
        None,
    );
    let rgb = OutputSpec {
        width: w as u32,
        height: h as u32,
        format: PixelFormat::Rgb8,
        ..gray
    };
    let rgbt: Vec<f64> = (0..n)
        .map(|_| time_us(|| Ok(cap.grab_into(&mut out, &rgb)?)))
        .collect::<Result<_>>()?;
    report(
        &format!("grab {w}x{h} MIT-SHM + to rgb8 {w}x{h}"),
        rgbt,
        None,
    );

    cap.set_use_shm(false);
    let plain: Vec<f64> = (0..n / 4)
        .map(|_| time_us(|| Ok(cap.grab_raw().map(|_| ())?)))
        .collect::<Result<_>>()?;
    report(
        &format!("grab {w}x{h} plain GetImage (raw BGRX)"),
        plain,
        None,
    );

    // Keys: decision (set_held) → X server (returns after XTest + round trip) → X client.
    win.focus().map_err(|e| anyhow!(e))?;
    win.drain().map_err(|e| anyhow!(e))?;
    let mut keys = KeyboardOutput::new(KeyboardOptions {
        display: Some(display.clone()),
        map: KeyMap::default(),
    })?;
    let (mut to_server, mut to_client) = (Vec::new(), Vec::new());
    for i in 0..n / 2 {
        let bits = if i % 2 == 0 { Key::W.bit() } else { 0 };
        let t0 = Instant::now();
        keys.set_held(bits)?;
        to_server.push(t0.elapsed().as_secs_f64() * 1e6);
        win.next_key(Duration::from_secs(1))
            .map_err(|e| anyhow!(e))?
            .context("the X client never received the key event")?;
        to_client.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    keys.release_all()?;
    report(
        "key decision -> X server (XTest + sync)",
        to_server,
        Some(2.0),
    );
    report(
        "key decision -> X client receives event",
        to_client,
        Some(2.0),
    );
    Ok(())
}
