//! Grabs one frame of a window or region into a PNG (to check what frame-server would see):
//!
//!     cargo run --release -p screen-capture --example grab-png -- --window "dualdrive sim" out.png
//!     cargo run --release -p screen-capture --example grab-png -- --region 0,0,640,480 --width 160 --height 120 --gray out.png

use anyhow::{Context, Result};
use clap::Parser;
use screen_capture::{OutputSpec, PixelFormat, Rect, ScaleFilter, Target};

#[derive(Debug, Parser)]
#[command(about = "Grab one frame of a window or screen region into a PNG")]
struct Args {
    /// Window title (exact, or a unique case-insensitive part of it).
    #[arg(long, conflicts_with = "region")]
    window: Option<String>,
    /// Screen region X,Y,W,H.
    #[arg(long)]
    region: Option<Rect>,
    /// X display (default $DISPLAY).
    #[arg(long)]
    display: Option<String>,
    /// Output size (default: the captured size).
    #[arg(long)]
    width: Option<u32>,
    #[arg(long)]
    height: Option<u32>,
    /// Gray8 instead of RGB8.
    #[arg(long)]
    gray: bool,
    /// Bilinear instead of area averaging.
    #[arg(long)]
    bilinear: bool,
    out: std::path::PathBuf,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let target = match (&args.window, args.region) {
        (Some(t), _) => Target::Window(t.clone()),
        (None, Some(r)) => Target::Region(r),
        (None, None) => Target::Screen,
    };
    let mut source = screen_capture::open(args.display.as_deref(), &target)?;
    let (sw, sh) = source.source_size();
    let spec = OutputSpec {
        width: args.width.unwrap_or(sw),
        height: args.height.unwrap_or(sh),
        format: if args.gray {
            PixelFormat::Gray8
        } else {
            PixelFormat::Rgb8
        },
        crop: None,
        filter: if args.bilinear {
            ScaleFilter::Bilinear
        } else {
            ScaleFilter::Area
        },
    };
    let mut buf = vec![0u8; spec.len()];
    source.grab_into(&mut buf, &spec)?;
    let colour = if args.gray {
        image::ExtendedColorType::L8
    } else {
        image::ExtendedColorType::Rgb8
    };
    image::save_buffer(&args.out, &buf, spec.width, spec.height, colour)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{} -> {} ({}x{})",
        source.describe(),
        args.out.display(),
        spec.width,
        spec.height
    );
    Ok(())
}
