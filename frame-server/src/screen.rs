//! The `screen` source: a game window or a screen region grabbed with [`screen_capture`]
//! (X11 MIT-SHM on one persistent connection), cropped, scaled and converted straight into the
//! loaned iceoryx2 sample.

use schemas::{CameraIntrinsics, SourceKind};
use screen_capture::{OutputSpec, ScaleFilter, ScreenSource, Target};

use crate::source::{FrameInfo, FrameSpec, Source, SourceError};

/// Frames from a window or region of the screen. The camera is unknown (a grab of some game),
/// and so is the ego speed.
pub struct Screen {
    cap: Box<dyn ScreenSource>,
    spec: FrameSpec,
    out: OutputSpec,
    /// Whether the last fill failed (logs a conversion failure once per run of failures).
    failing: bool,
}

impl Screen {
    /// Opens `target` on `display` (`None` = `$DISPLAY`) and checks `spec` against it. A
    /// missing display or window is an error here, naming the windows that exist.
    pub fn open(
        display: Option<&str>,
        target: &Target,
        spec: FrameSpec,
        crop: Option<screen_capture::Rect>,
        filter: ScaleFilter,
    ) -> Result<Self, SourceError> {
        let cap = screen_capture::open(display, target)?;
        let out = OutputSpec {
            width: spec.width,
            height: spec.height,
            format: spec.format,
            crop,
            filter,
        };
        let (w, h) = cap.source_size();
        out.check(w, h)?;
        tracing::info!(source = %cap.describe(), width = w, height = h, "screen capture opened");
        Ok(Self {
            cap,
            spec,
            out,
            failing: false,
        })
    }

    pub fn describe(&self) -> String {
        self.cap.describe()
    }
}

impl Source for Screen {
    fn kind(&self) -> SourceKind {
        SourceKind::Screen
    }

    fn spec(&self) -> FrameSpec {
        self.spec
    }

    fn prepare(&mut self, _seq: u64) -> Result<Option<FrameInfo>, SourceError> {
        self.cap.grab()?;
        let (w, h) = self.cap.source_size();
        self.out.check(w, h)?;
        Ok(Some(FrameInfo {
            world_ns: None,
            ego_speed_mps: f32::NAN,
            ego_yaw_rate_rps: f32::NAN,
            camera: CameraIntrinsics::UNKNOWN,
        }))
    }

    fn fill(&mut self, pixels: &mut [u8]) {
        match self.cap.convert_last(pixels, &self.out) {
            Ok(()) => self.failing = false,
            Err(e) => {
                if !self.failing {
                    tracing::warn!(error = %e, "screen frame conversion failed: publishing black");
                }
                self.failing = true;
                pixels.fill(0);
            }
        }
    }
}
