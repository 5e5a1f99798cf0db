//! With `--output keyboard`, a kill -9 of the actuator (which cannot release its keys itself)
//! leaves no key down: the supervisor releases every mapped key before restarting it. Runs
//! under a private Xvfb with the release actuator binary next to the supervisor; skips (prints
//! SKIP, passes) where either is missing.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use schemas::{BrakeCommand, CommandStatus, FrameHeader, PixelFormat, SourceKind, SteerCommand};
use screen_capture::xvfb::{TestWindow, Xvfb};

const XK_SPACE: u32 = 0x20;

fn skip(test: &str, why: &str) {
    let _ = writeln!(std::io::stderr(), "SKIP {test}: {why}");
}

/// Frames, steering and full braking, as the pipeline would publish them.
struct Feed {
    frames: schemas::Outbox<schemas::Frame>,
    steer: schemas::Outbox<SteerCommand>,
    brake: schemas::Outbox<BrakeCommand>,
    seq: u64,
    _node: schemas::IpcNode,
}

impl Feed {
    fn new() -> Self {
        let node = schemas::create_node("supervisor-keyboard-test").expect("node");
        Self {
            frames: schemas::frames(&node)
                .expect("frames")
                .publisher()
                .expect("pub"),
            steer: schemas::steering(&node)
                .expect("steer")
                .publisher()
                .expect("pub"),
            brake: schemas::braking(&node)
                .expect("brake")
                .publisher()
                .expect("pub"),
            seq: 0,
            _node: node,
        }
    }

    fn tick(&mut self) {
        let now = schemas::monotonic_ns();
        let header = FrameHeader {
            source_kind: SourceKind::Synthetic,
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
            .publish(&header, |px| px.fill(0))
            .expect("frame");
        let mut s = SteerCommand::new();
        s.status = CommandStatus::Valid;
        s.frame_seq = self.seq;
        s.frame_capture_ns = now;
        self.steer.send(s).expect("steer");
        let mut b = BrakeCommand::new();
        b.status = CommandStatus::Valid;
        b.frame_seq = self.seq;
        b.frame_capture_ns = now;
        b.brake = 1.0;
        self.brake.send(b).expect("brake");
        self.seq += 1;
    }
}

/// Waits for `space` to be down (`want`) or up at the window, feeding the actuator meanwhile
/// when `feed` is given.
fn wait_space(
    win: &TestWindow,
    mut feed: Option<&mut Feed>,
    down: &mut bool,
    want: bool,
    timeout: Duration,
) -> bool {
    let deadline = Instant::now() + timeout;
    while *down != want {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return false;
        }
        if let Some(f) = feed.as_deref_mut() {
            f.tick();
        }
        if let Some(ev) = win
            .next_key(left.min(Duration::from_millis(25)))
            .expect("key events")
        {
            if ev.keysym == XK_SPACE {
                *down = ev.press;
            }
        }
    }
    true
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

#[test]
fn keys_are_released_after_the_actuator_is_killed() {
    const TEST: &str = "keys_are_released_after_the_actuator_is_killed";
    let supervisor = PathBuf::from(env!("CARGO_BIN_EXE_supervisor"));
    let Some(bin_dir) = supervisor.parent() else {
        return skip(TEST, "the supervisor binary has no directory");
    };
    if !bin_dir.join("actuator").exists() {
        return skip(
            TEST,
            "no actuator binary next to the supervisor (cargo build --release -p actuator)",
        );
    }
    let Some(xvfb) = Xvfb::start_or_skip(TEST) else {
        return;
    };
    let d = xvfb.display();
    let win = TestWindow::create(d, "dualdrive supervisor keyboard test", 0, 0, 200, 150)
        .expect("test window");
    let dir = std::env::temp_dir().join(format!("sup-keys-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("config")).expect("scratch");
    std::fs::write(
        dir.join("config").join("iceoryx2.toml"),
        format!("[global]\nprefix = \"skt{}_\"\n", std::process::id()),
    )
    .expect("iceoryx2 config");
    let run = dir.join("run");
    let log = std::fs::File::create(dir.join("supervisor.log")).expect("log");
    let mut sup = Command::new(&supervisor)
        .args(["--source", "synthetic", "--only", "actuator", "--output"])
        .args(["keyboard", "--key-map", "space=space", "--quiet"])
        .args(["--actuator-args", "--deadline-ms 1000"])
        .args([
            "--backoff-base-ms",
            "2000",
            "--grace-ms",
            "2000",
            "--run-dir",
        ])
        .arg(&run)
        .current_dir(&dir)
        .env("DISPLAY", d)
        .env("IOX2_LOG_LEVEL", "Error")
        .stdin(Stdio::null())
        .stdout(log.try_clone().expect("log"))
        .stderr(log)
        .spawn()
        .expect("start the supervisor");
    let file = dir.join("config").join("iceoryx2.toml");
    use iceoryx2::prelude::SemanticString;
    let path = iceoryx2::prelude::FilePath::new(file.to_string_lossy().as_bytes()).expect("path");
    iceoryx2::config::Config::setup_global_config_from_file(&path).expect("iceoryx2 config");
    let mut feed = Feed::new();
    let logs = || {
        format!(
            "supervisor:\n{}\nactuator:\n{}",
            read(&dir.join("supervisor.log")),
            read(&run.join("actuator.log"))
        )
    };

    let mut down = false;
    assert!(
        wait_space(
            &win,
            Some(&mut feed),
            &mut down,
            true,
            Duration::from_secs(15)
        ),
        "the actuator never pressed space; {}",
        logs()
    );
    let pid: i32 = read(&run.join("actuator.pid"))
        .trim()
        .parse()
        .expect("actuator.pid");
    // Space is held on the actuator's full-brake command; kill it without a chance to release.
    // SAFETY: kill(2) on the actuator the supervisor started for this test.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    assert!(
        wait_space(&win, None, &mut down, false, Duration::from_secs(5)),
        "space still held after kill -9 of the actuator; {}",
        logs()
    );
    // The supervisor logs the release right after it went out: poll for the record.
    let deadline = Instant::now() + Duration::from_secs(5);
    let mut events = read(&run.join("events.jsonl"));
    while !events.contains("\"keys_released\"") && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
        events = read(&run.join("events.jsonl"));
    }
    assert!(events.contains("\"keys_released\""), "{events}");

    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(sup.id() as libc::pid_t, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline && matches!(sup.try_wait(), Ok(None)) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = sup.kill();
    let _ = sup.wait();
    let _ = std::fs::remove_dir_all(&dir);
}
