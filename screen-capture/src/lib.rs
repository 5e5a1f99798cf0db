//! Grabs a window (found by title) or a screen region as gray8/rgb8 frames, cropped and scaled
//! into a caller-provided buffer, so a frame server can fill a shared-memory sample in place.
//!
//! * X11 ([`x11::X11Capture`]): one persistent x11rb connection and MIT-SHM (`XShmGetImage`
//!   into a segment that is reused every grab); plain `GetImage` with a logged warning where
//!   MIT-SHM is unavailable (a remote display).
//! * Windows (`windows::GdiCapture`, `cfg(windows)`): GDI `BitBlt` into a DIB section. Written
//!   to the Win32 documentation but **never built or run** by this project's CI (Linux only);
//!   see the README.
//!
//! ```no_run
//! use screen_capture::{open, OutputSpec, PixelFormat, ScaleFilter, ScreenSource, Target};
//! let mut source = open(None, &Target::Window("dualdrive sim".into()))?;
//! let spec = OutputSpec { width: 160, height: 120, format: PixelFormat::Gray8, crop: None,
//!                         filter: ScaleFilter::Area };
//! let mut frame = vec![0u8; spec.len()];
//! source.grab_into(&mut frame, &spec)?;
//! # Ok::<(), screen_capture::CaptureError>(())
//! ```

use std::fmt;
use std::str::FromStr;

pub mod convert;
#[cfg(windows)]
pub mod windows;
#[cfg(all(unix, not(target_os = "macos")))]
pub mod x11;
#[cfg(all(unix, not(target_os = "macos")))]
pub mod xvfb;

pub use schemas::PixelFormat;

/// A rectangle in pixels. As a screen region its origin is the screen's top-left corner; as a
/// crop, the captured area's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl fmt::Display for Rect {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{},{},{},{}", self.x, self.y, self.width, self.height)
    }
}

/// Why `X,Y,W,H` did not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("region {input:?}: {reason} (expected X,Y,W,H in pixels, e.g. 0,0,640,480)")]
pub struct ParseRectError {
    pub input: String,
    pub reason: String,
}

impl FromStr for Rect {
    type Err = ParseRectError;

    /// Parses `X,Y,W,H` (pixels; W and H at least 1).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |reason: String| ParseRectError {
            input: s.to_string(),
            reason,
        };
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        if parts.len() != 4 {
            return Err(err(format!("{} numbers instead of 4", parts.len())));
        }
        let mut v = [0u32; 4];
        for (slot, (part, name)) in v.iter_mut().zip(parts.iter().zip(["X", "Y", "W", "H"])) {
            *slot = part
                .parse()
                .map_err(|_| err(format!("{name} = {part:?} is not a non-negative integer")))?;
        }
        if v[2] == 0 || v[3] == 0 {
            return Err(err("width and height must be at least 1".into()));
        }
        Ok(Rect {
            x: v[0],
            y: v[1],
            width: v[2],
            height: v[3],
        })
    }
}

/// What to capture.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// A top-level window by title: an exact match first, else the one window whose title
    /// contains this text (case-insensitive).
    Window(String),
    /// A window by its native id (X11 window id, Windows HWND value).
    WindowId(u64),
    /// A region of the whole screen.
    Region(Rect),
    /// The whole screen.
    Screen,
}

/// How to scale the (cropped) capture to the output size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ScaleFilter {
    /// Mean of the source pixels each output pixel covers (best for downscaling; the default).
    #[default]
    Area,
    /// Bilinear interpolation of the four nearest source pixels (cheaper, sharper, aliases when
    /// shrinking a lot).
    Bilinear,
}

impl FromStr for ScaleFilter {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "area" => Ok(Self::Area),
            "bilinear" => Ok(Self::Bilinear),
            other => Err(format!("scale filter {other:?}: expected area or bilinear")),
        }
    }
}

/// The frame to produce from each grab.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputSpec {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// Part of the captured area to keep (pixels of the captured area), `None` = all of it.
    pub crop: Option<Rect>,
    pub filter: ScaleFilter,
}

impl OutputSpec {
    /// Bytes one output frame takes (rows tightly packed).
    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize * self.format.bytes_per_pixel()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks the spec against a captured area of `source_w` x `source_h` (see
    /// [`ScreenSource::source_size`]): non-empty output, crop inside.
    pub fn check(&self, source_w: u32, source_h: u32) -> Result<(), CaptureError> {
        convert::effective_crop(self, source_w, source_h).map(|_| ())
    }
}

/// Why capturing failed.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("cannot connect to X display {display:?}: {detail} (is an X server running and DISPLAY set?)")]
    NoDisplay { display: String, detail: String },
    #[error(
        "no window titled {title:?}; windows that exist: {}",
        list_titles(available)
    )]
    WindowNotFound {
        title: String,
        available: Vec<String>,
    },
    #[error(
        "several windows match {title:?}: {}; give the exact title",
        list_titles(matches)
    )]
    AmbiguousWindow { title: String, matches: Vec<String> },
    #[error("window {0:#x} does not exist (closed?)")]
    WindowGone(u64),
    #[error("window {id:#x} cannot be captured: {reason}")]
    WindowUnavailable { id: u64, reason: String },
    #[error("region {region} is not inside the {screen_width}x{screen_height} screen")]
    RegionOffScreen {
        region: Rect,
        screen_width: u32,
        screen_height: u32,
    },
    #[error("crop {crop} is empty or not inside the {width}x{height} captured area")]
    CropOutside { crop: Rect, width: u32, height: u32 },
    #[error("invalid output: {0}")]
    InvalidSpec(String),
    #[error("output buffer has {got} bytes, the frame needs {needed}")]
    BufferTooSmall { needed: usize, got: usize },
    #[error("unsupported pixel format: {0}")]
    UnsupportedFormat(String),
    #[error("screen capture is not implemented on this platform")]
    UnsupportedPlatform,
    #[error("X11 request failed: {0}")]
    X11(String),
    #[error("Windows API call {call} failed: {detail}")]
    Windows { call: &'static str, detail: String },
}

fn list_titles(titles: &[String]) -> String {
    if titles.is_empty() {
        "(none)".to_string()
    } else {
        titles
            .iter()
            .map(|t| format!("{t:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// A screen source: something that can be grabbed repeatedly into caller buffers.
pub trait ScreenSource {
    /// Size in pixels of the captured area (the window's or the region's) as of the last grab
    /// or open; crops in [`OutputSpec`] are relative to it.
    fn source_size(&self) -> (u32, u32);

    /// Grabs the current contents into the source's own buffer (the MIT-SHM segment on X11, a
    /// DIB section on Windows). Take the frame's capture time right after this returns.
    fn grab(&mut self) -> Result<(), CaptureError>;

    /// Crops, scales and converts the last grab into one `spec` frame: exactly `spec.len()`
    /// bytes at the start of `out`. Fails only for a spec that does not fit the grab (crop
    /// outside, empty size) or a short buffer, so a publisher can check the spec with
    /// [`OutputSpec::check`] first and then convert straight into a loaned sample.
    fn convert_last(&mut self, out: &mut [u8], spec: &OutputSpec) -> Result<(), CaptureError>;

    /// [`grab`](Self::grab) then [`convert_last`](Self::convert_last).
    fn grab_into(&mut self, out: &mut [u8], spec: &OutputSpec) -> Result<(), CaptureError> {
        self.grab()?;
        self.convert_last(out, spec)
    }

    /// A short description for logs ("window 0x400001 \"sim\" via MIT-SHM").
    fn describe(&self) -> String;
}

/// Opens the platform's screen source for `target`. `display` is the X11 display name
/// (`None` = `$DISPLAY`); it is ignored on Windows.
pub fn open(display: Option<&str>, target: &Target) -> Result<Box<dyn ScreenSource>, CaptureError> {
    #[cfg(all(unix, not(target_os = "macos")))]
    {
        Ok(Box::new(x11::X11Capture::open(display, target)?))
    }
    #[cfg(windows)]
    {
        let _ = display;
        Ok(Box::new(windows::GdiCapture::open(target)?))
    }
    #[cfg(not(any(windows, all(unix, not(target_os = "macos")))))]
    {
        let _ = (display, target);
        Err(CaptureError::UnsupportedPlatform)
    }
}

/// Picks the window for `wanted` among `(id, title)` pairs: exact title first, else the only
/// case-insensitive substring match. Shared by the backends.
pub fn pick_window(wanted: &str, windows: &[(u64, String)]) -> Result<u64, CaptureError> {
    if let Some((id, _)) = windows.iter().find(|(_, t)| t == wanted) {
        return Ok(*id);
    }
    let lower = wanted.to_lowercase();
    let matches: Vec<&(u64, String)> = windows
        .iter()
        .filter(|(_, t)| t.to_lowercase().contains(&lower))
        .collect();
    match matches.as_slice() {
        [(id, _)] => Ok(*id),
        [] => {
            let mut available: Vec<String> = windows.iter().map(|(_, t)| t.clone()).collect();
            available.sort();
            available.dedup();
            Err(CaptureError::WindowNotFound {
                title: wanted.to_string(),
                available,
            })
        }
        many => Err(CaptureError::AmbiguousWindow {
            title: wanted.to_string(),
            matches: many.iter().map(|(_, t)| t.clone()).collect(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rect_parses_and_refuses_bad_input() {
        assert_eq!(
            "10, 20,640,480".parse::<Rect>(),
            Ok(Rect {
                x: 10,
                y: 20,
                width: 640,
                height: 480
            })
        );
        let e = "1,2,3".parse::<Rect>().unwrap_err();
        assert!(e.to_string().contains("3 numbers"), "{e}");
        let e = "1,2,-3,4".parse::<Rect>().unwrap_err();
        assert!(e.to_string().contains("W = \"-3\""), "{e}");
        assert!("1,2,0,4".parse::<Rect>().is_err());
    }

    #[test]
    fn window_choice_prefers_exact_then_unique_substring() {
        let w = vec![
            (1, "Grand Theft Auto V".to_string()),
            (2, "dualdrive sim".to_string()),
            (3, "dualdrive sim (2)".to_string()),
        ];
        assert_eq!(pick_window("dualdrive sim", &w).ok(), Some(2));
        assert_eq!(pick_window("grand theft", &w).ok(), Some(1));
        assert!(matches!(
            pick_window("dualdrive", &w),
            Err(CaptureError::AmbiguousWindow { .. })
        ));
        let e = pick_window("nope", &w).unwrap_err().to_string();
        assert!(
            e.contains("\"Grand Theft Auto V\"") && e.contains("nope"),
            "{e}"
        );
    }
}
