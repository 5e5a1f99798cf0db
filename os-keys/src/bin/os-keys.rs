//! Hold, tap or release dualdrive's keys from the command line: to check a key map against a
//! game, and to release every key after a process that held them was killed (SIGKILL).

use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use os_keys::{Key, KeyMap, KeyboardOptions, KeyboardOutput};

#[derive(Debug, Parser)]
#[command(
    name = "os-keys",
    version,
    about = "Send real OS key events for dualdrive's keys (W, A, S, D, space) through the same path the actuator uses",
    long_about = "Send real OS key events for dualdrive's keys (W, A, S, D, space) through the same path the actuator uses \
(XTest on X11, hardware scancodes on Windows).\n\nExamples:\n  os-keys hold w+a --seconds 2     # accelerate and steer left for 2 s\n  \
os-keys --map w=up,s=down tap w   # check a remapped key\n  os-keys release                  # release every mapped key (after a kill -9)"
)]
struct Args {
    /// X11 display (default: $DISPLAY). Ignored on Windows.
    #[arg(long, global = true)]
    display: Option<String>,

    /// Key map: inline (w=W,a=left,space=keysym:0x20/scancode:0x39) or a .json / key = "name" file.
    #[arg(long, global = true, default_value = "w=w,a=a,s=s,d=d,space=space")]
    map: String,

    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Hold keys (e.g. w+a) for a while, then release them (also on Ctrl-C/SIGTERM).
    Hold {
        /// Keys joined by '+': w, a, s, d, space.
        keys: String,
        #[arg(long, default_value_t = 1.0)]
        seconds: f64,
    },
    /// Press and release keys once.
    Tap {
        keys: String,
        /// How long to hold them, milliseconds.
        #[arg(long, default_value_t = 50)]
        ms: u64,
    },
    /// Release every key of the map, whether or not anything holds it.
    Release,
}

fn parse_keys(text: &str) -> Result<u32> {
    let mut bits = 0;
    for name in text.split('+').filter(|n| !n.trim().is_empty()) {
        bits |= Key::from_name(name)?.bit();
    }
    if bits == 0 {
        bail!("no keys in {text:?}: give e.g. w, w+a or space");
    }
    Ok(bits)
}

fn run(args: Args) -> Result<()> {
    let map = KeyMap::load(&args.map).context("reading --map")?;
    let options = KeyboardOptions {
        display: args.display.clone(),
        map,
    };
    match args.command {
        Cmd::Release => {
            os_keys::emergency_release(args.display.as_deref(), &map)?;
            println!("released w, a, s, d and space ({map})");
        }
        Cmd::Hold { keys, seconds } => {
            if !(seconds >= 0.0 && seconds.is_finite()) {
                bail!("--seconds {seconds} must be a non-negative number");
            }
            let bits = parse_keys(&keys)?;
            os_keys::install_panic_hook();
            os_keys::install_signal_handler()?;
            let mut out = KeyboardOutput::new(options)?;
            out.set_held(bits)?;
            println!("holding {} for {seconds} s", schemas::keys::names(bits));
            std::thread::sleep(Duration::from_secs_f64(seconds));
            out.release_all()?;
        }
        Cmd::Tap { keys, ms } => {
            let bits = parse_keys(&keys)?;
            os_keys::install_panic_hook();
            os_keys::install_signal_handler()?;
            let mut out = KeyboardOutput::new(options)?;
            out.set_held(bits)?;
            std::thread::sleep(Duration::from_millis(ms));
            out.release_all()?;
        }
    }
    Ok(())
}

fn main() {
    logging::init("warn,enigo=off", false);
    if let Err(e) = run(Args::parse()) {
        eprintln!("os-keys: error: {e:#}");
        std::process::exit(2);
    }
}
