//! `viewer --headless --snapshot` renders a frame published by the test with the overlay:
//! camera pixels, brake border, ego lane, steering bar, held keys and brake-proc's detected
//! boxes (a published `DetectionList`) where the layout says.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use schemas::{
    keys, ActuatorState, BrakeCommand, CameraIntrinsics, DetectedBox, DetectionList, FrameHeader,
    PixelFormat, SourceKind, SteerCommand,
};
use viewer::render::{self, Lane, Layout};

const W: usize = 160;
const H: usize = 120;

/// The boxes the test publishes: a car in the ego lane and a truck outside it.
fn published_detections() -> DetectionList {
    let mut list = DetectionList {
        count: 2,
        ..DetectionList::default()
    };
    list.boxes[0] = DetectedBox {
        x0: 0.4,
        y0: 0.5,
        x1: 0.6,
        y1: 0.75,
        score: 0.93,
        class: 1,
        in_lane: 1,
        distance_m: 11.0,
    };
    list.boxes[1] = DetectedBox {
        x0: 0.7,
        y0: 0.2,
        x1: 0.9,
        y1: 0.35,
        score: 0.66,
        class: 2,
        in_lane: 0,
        distance_m: f32::NAN,
    };
    let l = Lane::default();
    list.lane_polygon = schemas::trapezoid_outline(
        [l.bottom_left_x, l.bottom_y],
        [l.top_left_x, l.top_y],
        [l.top_right_x, l.top_y],
        [l.bottom_right_x, l.bottom_y],
    );
    list
}

fn pixel(img: &image::RgbImage, (x, y): (usize, usize)) -> u32 {
    let p = img.get_pixel(x as u32, y as u32).0;
    (p[0] as u32) << 16 | (p[1] as u32) << 8 | p[2] as u32
}

/// Kills the viewer if a test fails while it runs.
struct Viewer(std::process::Child);

impl Drop for Viewer {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Runs the viewer with `args` (on X `display` when given) while publishing a known frame,
/// steering +0.5, full braking and W+D held every 40 ms, until the viewer exits. Once `done()`
/// says so, the viewer gets SIGINT. Returns the exit status and the viewer's stderr.
fn run_viewer_with_stack(
    args: &[&std::ffi::OsStr],
    display: Option<&str>,
    mut done: impl FnMut() -> bool,
) -> (std::process::ExitStatus, String) {
    // The topics are process-wide names: one publishing test at a time.
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let node = schemas::create_node(&format!("viewer-test-{}", std::process::id())).expect("node");
    let frames = schemas::frames(&node)
        .expect("frames")
        .publisher()
        .expect("frame publisher");
    let steer = schemas::steering(&node)
        .expect("steering")
        .publisher()
        .expect("steer publisher");
    let brake = schemas::braking(&node)
        .expect("braking")
        .publisher()
        .expect("brake publisher");
    let state = schemas::actuator_state(&node)
        .expect("state")
        .publisher()
        .expect("state publisher");
    let boxes = schemas::detections(&node)
        .expect("detections")
        .publisher()
        .expect("detections publisher");

    let mut command = Command::new(env!("CARGO_BIN_EXE_viewer"));
    command
        .args(args)
        .env("IOX2_LOG_LEVEL", "Error")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    if let Some(d) = display {
        command.env("DISPLAY", d);
    }
    let mut child = Viewer(command.spawn().expect("start viewer"));
    let mut stderr = child.0.stderr.take().expect("stderr pipe");
    let log = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = std::io::Read::read_to_string(&mut stderr, &mut text);
        text
    });
    let mut interrupted = false;
    let mut pixels = vec![100u8; W * H];
    for y in 20..30 {
        for x in 20..30 {
            pixels[y * W + x] = 250;
        }
    }
    let deadline = Instant::now() + Duration::from_secs(25);
    let mut seq = 0u64;
    let status = loop {
        if let Some(status) = child.0.try_wait().expect("viewer status") {
            break status;
        }
        if !interrupted && done() {
            // SAFETY: kill(2) on our own child.
            unsafe { libc::kill(child.0.id() as i32, libc::SIGINT) };
            interrupted = true;
        }
        assert!(Instant::now() < deadline, "viewer did not finish");
        let now = schemas::monotonic_ns();
        let mut s = SteerCommand::new();
        s.angle = 0.5;
        s.frame_capture_ns = now;
        s.publish_ns = now + 3_000_000;
        steer.send(s).expect("steer");
        let mut b = BrakeCommand::new();
        b.brake = 1.0;
        b.nearest_distance_m = 12.5;
        b.ttc_s = 2.0;
        b.confidence = 0.9;
        b.detections = 2;
        b.in_lane = 1;
        brake.send(b).expect("brake");
        let mut a = ActuatorState::new();
        a.keys_held = keys::W | keys::D;
        a.time_ns = now;
        state.send(a).expect("state");
        let mut d = published_detections();
        d.frame_seq = seq;
        d.frame_capture_ns = now;
        d.publish_ns = now + 8_000_000;
        boxes.send(d).expect("detections");
        let header = FrameHeader {
            source_kind: SourceKind::Synthetic,
            source_id: 0,
            format: PixelFormat::Gray8,
            width: W as u32,
            height: H as u32,
            seq,
            capture_ns: now,
            world_ns: now,
            ego_speed_mps: f32::NAN,
            ego_yaw_rate_rps: f32::NAN,
            camera: CameraIntrinsics::UNKNOWN,
        };
        frames
            .publish(&header, |px| px.copy_from_slice(&pixels))
            .expect("frame");
        seq += 1;
        std::thread::sleep(Duration::from_millis(40));
    };
    (status, log.join().unwrap_or_default())
}

#[test]
fn headless_snapshot_shows_frame_and_overlay() {
    let dir = std::env::temp_dir().join(format!("viewer-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let png = dir.join("overlay.png");
    let (status, _) = run_viewer_with_stack(
        &[
            "--headless".as_ref(),
            "--snapshot".as_ref(),
            png.as_os_str(),
            "--frames".as_ref(),
            "3".as_ref(),
            "--scale".as_ref(),
            "2".as_ref(),
            "--timeout-s".as_ref(),
            "20".as_ref(),
        ],
        None,
        || false,
    );
    assert!(status.success(), "viewer exited with {status}");

    let img = image::open(&png).expect("snapshot PNG").to_rgb8();
    let l = Layout::new(W, H, 2);
    assert_eq!(
        (img.width() as usize, img.height() as usize),
        (l.width, l.height)
    );
    // Camera pixels, scaled 2x: the bright square and the background.
    assert_eq!(pixel(&img, l.image_pixel(25, 25)), 0xFAFAFA);
    assert_eq!(pixel(&img, l.image_pixel(60, 20)), 0x646464);
    // Braking: the red border.
    assert_eq!(pixel(&img, (1, 1)), render::BRAKE_ON);
    // Ego lane: the left edge half-way down.
    let lane = Lane::default();
    let t = 0.5;
    let lx = ((lane.top_left_x + t * (lane.bottom_left_x - lane.top_left_x))
        * (l.image_w - 1) as f32) as usize;
    let ly = ((lane.top_y + t * (lane.bottom_y - lane.top_y)) * (l.image_h - 1) as f32) as usize;
    let near_lane =
        (lx - 2..=lx + 2).any(|x| (ly - 2..=ly + 2).any(|y| pixel(&img, (x, y)) == render::LANE));
    assert!(near_lane, "no lane pixel near ({lx}, {ly})");
    // Steering +0.5: the bar is filled right of centre only.
    let centre = l.bar.0 + l.bar.2 / 2;
    assert_eq!(
        pixel(&img, (centre + l.bar.2 / 8, l.bar.1 + 5)),
        render::BAR_FILL
    );
    assert_eq!(
        pixel(&img, (centre - l.bar.2 / 8, l.bar.1 + 5)),
        render::BAR_BACK
    );
    // Held keys W and D lit, A not.
    let ky = l.line_y(3) - 3;
    let cap = |i: usize| pixel(&img, (l.keys_x + i * (l.key_size + 4) + 1, ky));
    assert_eq!(cap(0), render::KEY_HELD);
    assert_eq!(cap(1), render::KEY_IDLE);
    assert_eq!(cap(3), render::KEY_HELD);
    // Detected boxes: the in-lane car highlighted, the truck outside the lane in the other
    // colour, both outlines where the layout puts them, the image inside untouched.
    let list = published_detections();
    let (x, y, w, h) = l.box_rect(&list.boxes[0]);
    assert_eq!(pixel(&img, (x, y + h / 2)), render::BOX_IN_LANE);
    assert_eq!(pixel(&img, (x + w - 1, y + h / 2)), render::BOX_IN_LANE);
    assert_eq!(pixel(&img, (x + w / 2, y)), render::BOX_IN_LANE);
    assert_eq!(pixel(&img, (x + w / 2 - 6, y + h - 1)), render::BOX_IN_LANE);
    assert_eq!(pixel(&img, (x + w / 3, y + h / 2)), 0x646464);
    let (x, y, w, h) = l.box_rect(&list.boxes[1]);
    assert_eq!(pixel(&img, (x, y + h / 2)), render::BOX);
    assert_eq!(pixel(&img, (x + w - 1, y + h / 2)), render::BOX);
    assert_eq!(pixel(&img, (x + w / 2, y + h / 2)), 0x646464);
    if let Ok(keep) = std::env::var("VIEWER_SNAPSHOT_KEEP") {
        let _ = std::fs::copy(&png, keep);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn headless_record_writes_an_animated_gif() {
    let dir = std::env::temp_dir().join(format!("viewer-gif-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let gif_path = dir.join("drive.gif");
    let (status, _) = run_viewer_with_stack(
        &[
            "--headless".as_ref(),
            "--record".as_ref(),
            gif_path.as_os_str(),
            "--record-frames".as_ref(),
            "3".as_ref(),
            "--gif-fps".as_ref(),
            "20".as_ref(),
            "--scale".as_ref(),
            "2".as_ref(),
        ],
        None,
        || false,
    );
    assert!(status.success(), "viewer exited with {status}");
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::RGBA);
    let mut decoder = options
        .read_info(std::fs::File::open(&gif_path).expect("gif file"))
        .expect("gif header");
    let l = Layout::new(W, H, 2);
    assert_eq!(
        (decoder.width() as usize, decoder.height() as usize),
        (l.width, l.height)
    );
    let mut corners = Vec::new();
    while let Some(frame) = decoder.read_next_frame().expect("gif frame") {
        corners.push([frame.buffer[0], frame.buffer[1], frame.buffer[2]]);
    }
    assert_eq!(corners.len(), 3);
    // By the last frame the brake command has arrived: the red border in the top-left corner.
    assert_eq!(corners.last(), Some(&[255, 51, 51]), "{corners:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn window_shows_the_overlay_under_xvfb() {
    use screen_capture::{x11::X11Capture, OutputSpec, ScaleFilter, ScreenSource, Target};
    let Some(xvfb) =
        screen_capture::xvfb::Xvfb::start_or_skip("window_shows_the_overlay_under_xvfb")
    else {
        return;
    };
    let d = xvfb.display().to_string();
    let l = Layout::new(W, H, 2);
    let mut seen = None;
    let (status, log) =
        run_viewer_with_stack(&["--scale".as_ref(), "2".as_ref()], Some(&d), || {
            let Ok(mut cap) =
                X11Capture::open(Some(&d), &Target::Window("dualdrive viewer".into()))
            else {
                return false;
            };
            let (w, h) = cap.source_size();
            let spec = OutputSpec {
                width: w,
                height: h,
                format: PixelFormat::Rgb8,
                crop: None,
                filter: ScaleFilter::Area,
            };
            let mut rgb = vec![0u8; spec.len()];
            if cap.grab_into(&mut rgb, &spec).is_err() {
                return false;
            }
            let at = |(x, y): (usize, usize)| {
                let i = (y * w as usize + x) * 3;
                (rgb[i] as u32) << 16 | (rgb[i + 1] as u32) << 8 | rgb[i + 2] as u32
            };
            let ok = (w as usize, h as usize) == (l.width, l.height)
                && at(l.image_pixel(25, 25)) == 0xFAFAFA
                && at((1, 1)) == render::BRAKE_ON;
            if ok {
                seen = Some((w, h));
            }
            ok
        });
    if !status.success() && log.contains("cannot open a window") {
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "SKIP window_shows_the_overlay_under_xvfb: minifb cannot open a window (libX11/libXcursor missing?): {log}"
        );
        return;
    }
    assert!(status.success(), "viewer exited with {status}: {log}");
    assert_eq!(seen, Some((l.width as u32, l.height as u32)), "{log}");
}

#[test]
fn headless_without_output_is_refused() {
    let out = Command::new(env!("CARGO_BIN_EXE_viewer"))
        .arg("--headless")
        .output()
        .expect("run viewer");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--snapshot"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_viewer"))
        .args(["--headless", "--snapshot", "x.png", "--lane", "0.5,0.5"])
        .output()
        .expect("run viewer");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("6"));
}
