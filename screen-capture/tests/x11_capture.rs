//! Captures a window with a known pattern under a private Xvfb, by title and by region.
//! Skips (prints SKIP, passes) where Xvfb cannot be started.

use screen_capture::x11::X11Capture;
use screen_capture::xvfb::{TestWindow, Xvfb};
use screen_capture::{
    CaptureError, OutputSpec, PixelFormat, Rect, ScaleFilter, ScreenSource, Target,
};

const W: u16 = 320;
const H: u16 = 240;
const TITLE: &str = "dualdrive capture test";

/// Distinct colours everywhere, constant over 2x2 blocks (so a 2x area downscale is exact).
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

fn spec(w: u32, h: u32, format: PixelFormat) -> OutputSpec {
    OutputSpec {
        width: w,
        height: h,
        format,
        crop: None,
        filter: ScaleFilter::Area,
    }
}

fn luma(p: &[u8]) -> u8 {
    ((77 * p[0] as u32 + 150 * p[1] as u32 + 29 * p[2] as u32 + 128) >> 8) as u8
}

#[test]
fn window_pattern_comes_back_by_title_and_by_region() {
    let Some(xvfb) = Xvfb::start_or_skip("window_pattern_comes_back_by_title_and_by_region") else {
        return;
    };
    let d = xvfb.display();
    let win = TestWindow::create(d, TITLE, 100, 50, W, H).expect("test window");
    let expected = pattern();
    win.paint_rgb(&expected).expect("paint");

    // By title (a substring, any case, also works), full size, rgb8.
    let mut cap =
        X11Capture::open(Some(d), &Target::Window("Capture Test".into())).expect("open by title");
    assert!(cap.uses_shm(), "Xvfb has MIT-SHM");
    assert_eq!(cap.source_size(), (W as u32, H as u32));
    assert!(cap.describe().contains(TITLE), "{}", cap.describe());
    let mut out = vec![0u8; expected.len()];
    cap.grab_into(&mut out, &spec(W as u32, H as u32, PixelFormat::Rgb8))
        .expect("grab");
    assert!(
        out == expected,
        "rgb8 capture differs from the painted pattern"
    );

    // Gray8 identity, and a 2x area downscale (exact on the 2x2 blocks).
    let mut gray = vec![0u8; W as usize * H as usize];
    cap.grab_into(&mut gray, &spec(W as u32, H as u32, PixelFormat::Gray8))
        .expect("grab gray");
    for (g, p) in gray.iter().zip(expected.chunks_exact(3)) {
        assert_eq!(*g, luma(p));
    }
    let mut half = vec![0u8; (W / 2) as usize * (H / 2) as usize * 3];
    cap.grab_into(
        &mut half,
        &spec(W as u32 / 2, H as u32 / 2, PixelFormat::Rgb8),
    )
    .expect("grab half");
    for y in 0..(H / 2) as usize {
        for x in 0..(W / 2) as usize {
            let src = ((y * 2) * W as usize + x * 2) * 3;
            let dst = (y * (W / 2) as usize + x) * 3;
            assert_eq!(&half[dst..dst + 3], &expected[src..src + 3], "at {x},{y}");
        }
    }

    // Crop: a 10x8 patch at (30, 20) of the window.
    let mut s = spec(10, 8, PixelFormat::Rgb8);
    s.crop = Some(Rect {
        x: 30,
        y: 20,
        width: 10,
        height: 8,
    });
    let mut patch = vec![0u8; s.len()];
    cap.grab_into(&mut patch, &s).expect("crop");
    let src = (20 * W as usize + 30) * 3;
    assert_eq!(&patch[..30], &expected[src..src + 30]);

    // The publisher's split: grab (fallible), check the spec, convert into the loaned sample.
    cap.grab().expect("grab");
    let (sw, sh) = cap.source_size();
    let full = spec(W as u32, H as u32, PixelFormat::Rgb8);
    full.check(sw, sh).expect("spec fits");
    let mut sample = vec![0u8; full.len()];
    cap.convert_last(&mut sample, &full).expect("convert");
    assert!(sample == expected);
    let mut bad = full;
    bad.crop = Some(Rect {
        x: 300,
        y: 0,
        width: 40,
        height: 10,
    });
    assert!(matches!(
        bad.check(sw, sh),
        Err(CaptureError::CropOutside { .. })
    ));

    // Plain GetImage gives the same pixels.
    cap.set_use_shm(false);
    let mut plain = vec![0u8; expected.len()];
    cap.grab_into(&mut plain, &spec(W as u32, H as u32, PixelFormat::Rgb8))
        .expect("plain grab");
    assert!(plain == expected, "GetImage capture differs");

    // By region of the screen (no window manager: the window sits exactly at 100,50).
    let region = Rect {
        x: 100,
        y: 50,
        width: W as u32,
        height: H as u32,
    };
    let mut by_region = X11Capture::open(Some(d), &Target::Region(region)).expect("open region");
    let mut out2 = vec![0u8; expected.len()];
    by_region
        .grab_into(&mut out2, &spec(W as u32, H as u32, PixelFormat::Rgb8))
        .expect("grab region");
    assert!(
        out2 == expected,
        "region capture differs from the painted pattern"
    );

    // A too-small buffer is an error, not a panic.
    let mut small = vec![0u8; 10];
    assert!(matches!(
        by_region.grab_into(&mut small, &spec(W as u32, H as u32, PixelFormat::Rgb8)),
        Err(CaptureError::BufferTooSmall { .. })
    ));

    // Errors name what exists.
    let e = X11Capture::open(Some(d), &Target::Window("Grand Theft Auto V".into()))
        .err()
        .expect("not found");
    let text = e.to_string();
    assert!(matches!(e, CaptureError::WindowNotFound { .. }), "{text}");
    assert!(text.contains(TITLE), "{text}");
    let e = X11Capture::open(
        Some(d),
        &Target::Region(Rect {
            x: 900,
            y: 0,
            width: 640,
            height: 480,
        }),
    )
    .err()
    .expect("off screen");
    assert!(
        matches!(
            e,
            CaptureError::RegionOffScreen {
                screen_width: 1024,
                ..
            }
        ),
        "{e}"
    );

    // A resize is followed without reopening.
    let mut win = win;
    win.resize(200, 100).expect("resize");
    let small_pattern: Vec<u8> = (0..200 * 100 * 3).map(|i| (i % 251) as u8).collect();
    win.paint_rgb(&small_pattern).expect("paint small");
    cap.set_use_shm(true);
    cap.grab().expect("grab after resize");
    assert_eq!(cap.source_size(), (200, 100));
    let mut resized = vec![0u8; small_pattern.len()];
    cap.convert_last(&mut resized, &spec(200, 100, PixelFormat::Rgb8))
        .expect("convert after resize");
    assert!(resized == small_pattern, "capture after resize differs");

    // Closing the window is reported as such.
    drop(win);
    std::thread::sleep(std::time::Duration::from_millis(100));
    let mut out3 = vec![0u8; expected.len()];
    let e = cap
        .grab_into(&mut out3, &spec(W as u32, H as u32, PixelFormat::Rgb8))
        .expect_err("gone");
    assert!(matches!(e, CaptureError::WindowGone(_)), "{e}");
}

#[test]
fn no_display_is_a_typed_error() {
    let e = X11Capture::open(Some(":4094"), &Target::Screen)
        .err()
        .expect("no display");
    assert!(matches!(e, CaptureError::NoDisplay { .. }), "{e}");
    assert!(e.to_string().contains(":4094"), "{e}");
}
