//! `actuator --output keyboard` against a private Xvfb: steering/braking commands from this
//! test become real key presses at a focused X window, and every key is released when the
//! steering stream goes silent, on SIGTERM and on a panic. Skips (prints SKIP, passes) where
//! Xvfb cannot be started.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use schemas::{BrakeCommand, CommandStatus, FrameHeader, PixelFormat, SourceKind, SteerCommand};
use screen_capture::xvfb::{TestWindow, Xvfb};

const XK_SPACE: u32 = 0x20;
const XK_A: u32 = 0x61;
const XK_D: u32 = 0x64;

/// A scratch directory whose `config/iceoryx2.toml` gives the actuator and this test process an
/// iceoryx2 prefix of their own (iceoryx2 reads it from the working directory).
fn scratch(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("act-{test}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("config")).expect("scratch dir");
    let file = dir.join("config").join("iceoryx2.toml");
    std::fs::write(
        &file,
        format!("[global]\nprefix = \"akt{}_\"\n", std::process::id()),
    )
    .expect("iceoryx2 config");
    use iceoryx2::prelude::SemanticString;
    let path = iceoryx2::prelude::FilePath::new(file.to_string_lossy().as_bytes()).expect("path");
    // Only the first call in this process takes effect; every test uses the same prefix.
    let _ = iceoryx2::config::Config::setup_global_config_from_file(&path);
    dir
}

fn log_of(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("actuator.log")).unwrap_or_default()
}

/// Publishes frames and (optionally) steering/braking like the pipeline would.
struct Feed {
    frames: schemas::Outbox<schemas::Frame>,
    steer: schemas::Outbox<SteerCommand>,
    brake: schemas::Outbox<BrakeCommand>,
    seq: u64,
    _node: schemas::IpcNode,
}

impl Feed {
    fn new(name: &str) -> Self {
        let node = schemas::create_node(name).expect("node");
        Self {
            frames: schemas::frames(&node)
                .expect("frames")
                .publisher()
                .expect("frames publisher"),
            steer: schemas::steering(&node)
                .expect("steering")
                .publisher()
                .expect("steering publisher"),
            brake: schemas::braking(&node)
                .expect("braking")
                .publisher()
                .expect("braking publisher"),
            seq: 0,
            _node: node,
        }
    }

    /// One frame, plus the commands for it when `steer` is given.
    fn tick(&mut self, steer: Option<f32>, brake: f32) {
        let now = schemas::monotonic_ns();
        let header = FrameHeader {
            source_kind: SourceKind::Screen,
            source_id: 0,
            format: PixelFormat::Gray8,
            width: 16,
            height: 12,
            seq: self.seq,
            capture_ns: now,
            world_ns: now,
            ego_speed_mps: f32::NAN,
            ego_yaw_rate_rps: f32::NAN,
            camera: schemas::CameraIntrinsics::UNKNOWN,
        };
        self.frames
            .publish(&header, |px| px.fill(100))
            .expect("publish frame");
        let mut b = BrakeCommand::new();
        b.status = CommandStatus::Valid;
        b.frame_seq = self.seq;
        b.frame_capture_ns = now;
        b.publish_ns = now;
        b.brake = brake;
        self.brake.send(b).expect("publish brake");
        if let Some(angle) = steer {
            let mut s = SteerCommand::new();
            s.status = CommandStatus::Valid;
            s.frame_seq = self.seq;
            s.frame_capture_ns = now;
            s.publish_ns = now;
            s.angle = angle;
            self.steer.send(s).expect("publish steering");
        }
        self.seq += 1;
    }
}

/// What the test window has seen: the keysyms down now, and every keysym ever pressed.
#[derive(Default)]
struct Seen {
    down: BTreeSet<u32>,
    pressed: BTreeSet<u32>,
}

/// Feeds at ~40 Hz while reading the window's key events, until `done(seen)` or `timeout`.
fn pump(
    win: &TestWindow,
    feed: &mut Feed,
    seen: &mut Seen,
    steer: Option<f32>,
    brake: f32,
    timeout: Duration,
    done: impl Fn(&Seen) -> bool,
) -> bool {
    let deadline = Instant::now() + timeout;
    let mut next_tick = Instant::now();
    loop {
        if done(seen) {
            return true;
        }
        let now = Instant::now();
        if now >= deadline {
            return false;
        }
        if now >= next_tick {
            feed.tick(steer, brake);
            next_tick = now + Duration::from_millis(25);
        }
        let wait = next_tick
            .min(deadline)
            .saturating_duration_since(Instant::now());
        if let Some(ev) = win.next_key(wait).expect("read key events") {
            if ev.press {
                seen.down.insert(ev.keysym);
                seen.pressed.insert(ev.keysym);
            } else {
                seen.down.remove(&ev.keysym);
            }
        }
    }
}

/// Reads key events without feeding (the actuator exiting), until `done` or `timeout`.
fn watch(win: &TestWindow, seen: &mut Seen, timeout: Duration, done: impl Fn(&Seen) -> bool) {
    let deadline = Instant::now() + timeout;
    while !done(seen) && Instant::now() < deadline {
        let left = deadline.saturating_duration_since(Instant::now());
        if let Some(ev) = win
            .next_key(left.min(Duration::from_millis(50)))
            .expect("keys")
        {
            if ev.press {
                seen.down.insert(ev.keysym);
                seen.pressed.insert(ev.keysym);
            } else {
                seen.down.remove(&ev.keysym);
            }
        }
    }
}

fn actuator(dir: &Path, display: &str, extra: &[&str]) -> Child {
    let log = std::fs::File::create(dir.join("actuator.log")).expect("log");
    Command::new(env!("CARGO_BIN_EXE_actuator"))
        .args([
            "--output",
            "keyboard",
            // Generous deadlines: a loaded 2-core machine must not flicker into failsafe.
            "--deadline-ms",
            "1000",
            "--failsafe-brake-ms",
            "300",
        ])
        .args(extra)
        .current_dir(dir)
        .env("DISPLAY", display)
        .env("IOX2_LOG_LEVEL", "Error")
        .stdin(Stdio::null())
        .stdout(log.try_clone().expect("log"))
        .stderr(log)
        .spawn()
        .expect("start the actuator")
}

fn wait_exit(child: &mut Child, timeout: Duration) -> Option<std::process::ExitStatus> {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Ok(Some(s)) = child.try_wait() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

#[test]
fn keyboard_output_presses_keys_and_releases_them_on_silence_sigterm_and_panic() {
    let Some(xvfb) = Xvfb::start_or_skip(
        "keyboard_output_presses_keys_and_releases_them_on_silence_sigterm_and_panic",
    ) else {
        return;
    };
    let d = xvfb.display();
    let win = TestWindow::create(d, "dualdrive actuator keyboard test", 0, 0, 200, 150)
        .expect("test window");
    let dir = scratch("keys");
    let mut feed = Feed::new("actuator-keyboard-test");
    let mut seen = Seen::default();

    // Hard right and full brake: D and space held, never A.
    let mut act = actuator(&dir, d, &[]);
    let both = |s: &Seen| s.down.contains(&XK_D) && s.down.contains(&XK_SPACE);
    let ok = pump(
        &win,
        &mut feed,
        &mut seen,
        Some(1.0),
        1.0,
        Duration::from_secs(15),
        both,
    );
    assert!(
        ok,
        "D and space not both held (down {:?}); log:\n{}",
        seen.down,
        log_of(&dir)
    );
    assert!(
        !seen.pressed.contains(&XK_A),
        "A pressed while steering right"
    );

    // Steering goes silent (frames and braking go on): failsafe, and once its short brake is
    // over nothing is held.
    let ok = pump(
        &win,
        &mut feed,
        &mut seen,
        None,
        0.0,
        Duration::from_secs(10),
        |s| s.down.is_empty(),
    );
    assert!(
        ok,
        "keys still held after the steering went silent: {:?}; log:\n{}",
        seen.down,
        log_of(&dir)
    );

    // Steering back (left now, no brake): A held again; then SIGTERM releases it.
    let ok = pump(
        &win,
        &mut feed,
        &mut seen,
        Some(-1.0),
        0.0,
        Duration::from_secs(10),
        |s| s.down.contains(&XK_A),
    );
    assert!(
        ok,
        "A not held after steering resumed; log:\n{}",
        log_of(&dir)
    );
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(act.id() as libc::pid_t, libc::SIGTERM) };
    let status = wait_exit(&mut act, Duration::from_secs(10));
    watch(&win, &mut seen, Duration::from_secs(2), |s| {
        s.down.is_empty()
    });
    assert!(
        seen.down.is_empty(),
        "keys held after SIGTERM: {:?}; log:\n{}",
        seen.down,
        log_of(&dir)
    );
    assert_eq!(status.and_then(|s| s.code()), Some(0), "{}", log_of(&dir));

    // A panic (the hidden test hook) while D is held releases it too.
    win.drain().expect("drain");
    let mut act = actuator(&dir, d, &["--panic-after-ms", "2500"]);
    let mut seen = Seen::default();
    let ok = pump(
        &win,
        &mut feed,
        &mut seen,
        Some(1.0),
        0.0,
        Duration::from_secs(15),
        |s| s.down.contains(&XK_D),
    );
    assert!(ok, "D not held before the panic; log:\n{}", log_of(&dir));
    let status = wait_exit(&mut act, Duration::from_secs(15));
    watch(&win, &mut seen, Duration::from_secs(2), |s| {
        s.down.is_empty()
    });
    assert!(
        seen.down.is_empty(),
        "keys held after the panic: {:?}; log:\n{}",
        seen.down,
        log_of(&dir)
    );
    assert!(
        status.is_some_and(|s| !s.success()),
        "the panicking actuator should fail: {status:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_key_map_or_missing_display_is_a_clear_error() {
    // A prefix of its own: these start-up failures never meet the other test's processes.
    let dir = std::env::temp_dir().join(format!("act-errors-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("config")).expect("scratch dir");
    std::fs::write(
        dir.join("config").join("iceoryx2.toml"),
        format!("[global]\nprefix = \"acte{}_\"\n", std::process::id()),
    )
    .expect("iceoryx2 config");
    let out = Command::new(env!("CARGO_BIN_EXE_actuator"))
        .args(["--output", "keyboard", "--key-map", "w=nosuchkey"])
        .current_dir(&dir)
        .env("DISPLAY", ":4093")
        .env("IOX2_LOG_LEVEL", "Error")
        .output()
        .expect("run the actuator");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("--key-map") && err.contains("nosuchkey"),
        "{err}"
    );

    let out = Command::new(env!("CARGO_BIN_EXE_actuator"))
        .args(["--output", "keyboard"])
        .current_dir(&dir)
        .env("DISPLAY", ":4093")
        .env("IOX2_LOG_LEVEL", "Error")
        .output()
        .expect("run the actuator");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains(":4093"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
