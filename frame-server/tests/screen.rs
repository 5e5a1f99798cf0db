//! `frame-server --source screen` against a private Xvfb: a window painted with a known pattern
//! comes back in the published frames; a missing window or display is a clear start-up error.
//! Skips (prints SKIP, passes) where Xvfb cannot be started.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use screen_capture::xvfb::{TestWindow, Xvfb};

const W: u16 = 320;
const H: u16 = 240;
const TITLE: &str = "dualdrive frame-server screen test";

/// Distinct colours, constant over 2x2 blocks (so the 2x area downscale is exact).
fn pattern() -> Vec<u8> {
    let mut v = Vec::with_capacity(W as usize * H as usize * 3);
    for y in 0..H as u32 {
        for x in 0..W as u32 {
            let (bx, by) = (x / 2, y / 2);
            v.extend_from_slice(&[(bx * 3) as u8, (by * 2) as u8, ((bx + by) * 7) as u8]);
        }
    }
    v
}

/// A scratch directory whose `config/iceoryx2.toml` gives the frame-server and this test
/// process an iceoryx2 prefix of their own (iceoryx2 reads it from the working directory).
fn scratch(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("fs-{test}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("config")).expect("scratch dir");
    let file = dir.join("config").join("iceoryx2.toml");
    std::fs::write(
        &file,
        format!("[global]\nprefix = \"fst{}_\"\n", std::process::id()),
    )
    .expect("iceoryx2 config");
    use iceoryx2::prelude::SemanticString;
    let path = iceoryx2::prelude::FilePath::new(file.to_string_lossy().as_bytes()).expect("path");
    // Only the first call in this process takes effect; every test uses the same prefix.
    let _ = iceoryx2::config::Config::setup_global_config_from_file(&path);
    dir
}

struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn frame_server(dir: &PathBuf, display: &str, args: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_frame-server"));
    cmd.args(args)
        .current_dir(dir)
        .env("DISPLAY", display)
        .env("IOX2_LOG_LEVEL", "Error")
        .stdin(Stdio::null());
    cmd
}

#[test]
fn screen_source_publishes_the_window_pattern() {
    let Some(xvfb) = Xvfb::start_or_skip("screen_source_publishes_the_window_pattern") else {
        return;
    };
    let d = xvfb.display();
    let win = TestWindow::create(d, TITLE, 40, 30, W, H).expect("test window");
    let painted = pattern();
    win.paint_rgb(&painted).expect("paint");
    let dir = scratch("pattern");

    let node = schemas::create_node("fs-screen-test").expect("node");
    let inbox = schemas::frames(&node)
        .expect("frames topic")
        .subscriber()
        .expect("subscriber");
    let log = std::fs::File::create(dir.join("frame-server.log")).expect("log");
    let child = frame_server(
        &dir,
        d,
        &[
            "--source", "screen", "--window", TITLE, "--width", "160", "--height", "120",
            "--format", "rgb8", "--fps", "30",
        ],
    )
    .stdout(log.try_clone().expect("log"))
    .stderr(log)
    .spawn()
    .expect("start frame-server");
    let mut fs = Running(child);

    let expected: Vec<u8> = (0..120usize)
        .flat_map(|y| (0..160usize).map(move |x| (y, x)))
        .flat_map(|(y, x)| {
            let i = ((y * 2) * W as usize + x * 2) * 3;
            painted[i..i + 3].to_vec()
        })
        .collect();
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut frames = 0u32;
    let mut last_seq = None;
    while frames < 3 {
        assert!(
            Instant::now() < deadline,
            "only {frames} screen frames within 20 s; log:\n{}",
            std::fs::read_to_string(dir.join("frame-server.log")).unwrap_or_default()
        );
        if let Ok(Some(status)) = fs.0.try_wait() {
            panic!(
                "frame-server exited ({status}); log:\n{}",
                std::fs::read_to_string(dir.join("frame-server.log")).unwrap_or_default()
            );
        }
        match inbox.receive().expect("receive") {
            Some(frame) => {
                assert_eq!(frame.source_kind, schemas::SourceKind::Screen as u32);
                assert_eq!((frame.width, frame.height), (160, 120));
                assert!(frame.ego_speed_mps.is_nan());
                assert_eq!(frame.camera.known, 0);
                if let Some(prev) = last_seq {
                    assert!(frame.seq > prev, "seq {} after {prev}", frame.seq);
                }
                last_seq = Some(frame.seq);
                let (format, px) = frame.image().expect("valid frame");
                assert_eq!(format, schemas::PixelFormat::Rgb8);
                let wrong = px.iter().zip(&expected).filter(|(a, b)| a != b).count();
                assert_eq!(wrong, 0, "{wrong} bytes of frame {} differ", frame.seq);
                frames += 1;
            }
            None => std::thread::sleep(Duration::from_millis(5)),
        }
    }
    drop(fs);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_missing_window_or_display_is_a_clear_error() {
    let Some(xvfb) = Xvfb::start_or_skip("a_missing_window_or_display_is_a_clear_error") else {
        return;
    };
    let d = xvfb.display();
    let _win = TestWindow::create(d, TITLE, 0, 0, 64, 48).expect("test window");
    // A prefix of its own: these start-up failures never meet the other test's processes.
    let dir = std::env::temp_dir().join(format!("fs-errors-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("config")).expect("scratch dir");
    std::fs::write(
        dir.join("config").join("iceoryx2.toml"),
        format!("[global]\nprefix = \"fse{}_\"\n", std::process::id()),
    )
    .expect("iceoryx2 config");

    let out = frame_server(
        &dir,
        d,
        &[
            "--source",
            "screen",
            "--window",
            "no such game",
            "--frames",
            "1",
        ],
    )
    .output()
    .expect("run frame-server");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("no window titled \"no such game\"") && err.contains(TITLE),
        "the error names the windows that exist: {err}"
    );
    assert!(!err.contains("panicked"), "{err}");

    let out = frame_server(
        &dir,
        ":4093",
        &[
            "--source",
            "screen",
            "--region",
            "0,0,64,48",
            "--frames",
            "1",
        ],
    )
    .output()
    .expect("run frame-server");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("cannot connect to X display"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
