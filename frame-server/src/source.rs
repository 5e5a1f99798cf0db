//! The source trait and the synthetic and image-replay sources.

use std::path::{Path, PathBuf};

use schemas::{CameraIntrinsics, PixelFormat, SourceKind};

/// Why a source could not be opened or could not produce a frame. Each variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{path}: {what}")]
    Dataset { path: PathBuf, what: String },
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot decode {path}: {detail}")]
    Decode { path: PathBuf, detail: String },
    #[error("invalid frame size: {0}")]
    Size(String),
    #[error("simulator: {0}")]
    Sim(String),
    #[error("iceoryx2: {0}")]
    Ipc(String),
    #[error("screen capture: {0}")]
    Capture(#[from] screen_capture::CaptureError),
}

/// Size and pixel format of every frame of a source.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSpec {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
}

impl FrameSpec {
    pub fn new(width: u32, height: u32, format: PixelFormat) -> Result<Self, SourceError> {
        schemas::frame_len(width, height, format).map_err(|e| SourceError::Size(e.to_string()))?;
        Ok(Self {
            width,
            height,
            format,
        })
    }

    pub fn bytes(&self) -> usize {
        self.width as usize * self.height as usize * self.format.bytes_per_pixel()
    }
}

/// What a source knows about the frame it prepared, besides its pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameInfo {
    /// World time for the simulator; `None` = use the capture time.
    pub world_ns: Option<u64>,
    /// Ego speed in m/s, NaN when unknown.
    pub ego_speed_mps: f32,
    /// Ego yaw rate in rad/s (positive turning right), NaN when unknown.
    pub ego_yaw_rate_rps: f32,
    pub camera: CameraIntrinsics,
}

impl Default for FrameInfo {
    fn default() -> Self {
        Self {
            world_ns: None,
            ego_speed_mps: f32::NAN,
            ego_yaw_rate_rps: f32::NAN,
            camera: CameraIntrinsics::UNKNOWN,
        }
    }
}

/// A camera. The server calls, per frame: [`Source::prepare`] (I/O, simulation), then
/// [`Source::fill`] with the loaned shared-memory pixels (render or copy straight into them),
/// then [`Source::published`] after the frame went out.
pub trait Source {
    fn kind(&self) -> SourceKind;
    fn spec(&self) -> FrameSpec;
    /// The rate the source was recorded at, when it has one (image datasets).
    fn recorded_fps(&self) -> Option<f64> {
        None
    }
    /// Whether the server should pace frames on the wall clock (false for a lockstep world, which
    /// is paced by the actuator's answers).
    fn wall_clock_paced(&self) -> bool {
        true
    }
    /// Gets the next frame ready. `Ok(None)` when the source has ended.
    fn prepare(&mut self, seq: u64) -> Result<Option<FrameInfo>, SourceError>;
    /// Writes the prepared frame's pixels: exactly `spec().bytes()` bytes.
    fn fill(&mut self, pixels: &mut [u8]);
    /// Called after frame `seq` was published (the lockstep world waits for its answer here).
    fn published(&mut self, _seq: u64) -> Result<(), SourceError> {
        Ok(())
    }
    /// Whether the scene moves (false while a lockstep world waits for the models to load); the
    /// PNG strip only counts moving frames.
    fn moving(&self) -> bool {
        true
    }
    /// A JSON summary of the run for the log and `--summary` (the simulator's drive statistics).
    fn summary(&self) -> serde_json::Value {
        serde_json::json!({})
    }
    /// A one-line progress report for the periodic log, if the source has one.
    fn progress(&self) -> Option<String> {
        None
    }
}

/// A deterministic moving road-like pattern: sky, a road in perspective whose curvature drifts
/// with time, dashed lane markings that scroll towards the camera, grass verges. Frame `n` is the
/// same in every run.
pub struct Synthetic {
    spec: FrameSpec,
    fps: f64,
    t: f64,
}

impl Synthetic {
    pub fn new(spec: FrameSpec, fps: f64) -> Self {
        Self { spec, fps, t: 0.0 }
    }

    /// Pixel value (gray) and an RGB tint at (x, y) for time `t`.
    fn shade(&self, x: u32, y: u32) -> [u8; 3] {
        let w = self.spec.width as f64;
        let h = self.spec.height as f64;
        let horizon = 0.45 * h;
        let yf = y as f64 + 0.5;
        if yf < horizon {
            // Sky: a vertical gradient.
            let g = 150.0 + 80.0 * (yf / horizon);
            return [(g * 0.8) as u8, (g * 0.9) as u8, g.min(255.0) as u8];
        }
        // Ground: depth from the row, lateral position in metres.
        let dy = (yf - horizon).max(0.5);
        let z = 1.4 * h / dy; // metres ahead
        let focal = 0.8 * w;
        let curvature = 0.012 * (self.t * 0.35).sin();
        let centre_m = 0.5 * curvature * z * z + 0.6 * (self.t * 0.9).sin();
        let x_m = (x as f64 + 0.5 - w / 2.0) * z / focal - centre_m;
        let half = 3.6;
        let travelled = self.t * 15.0;
        if x_m.abs() < half {
            let dash = ((z + travelled) / 3.0).rem_euclid(2.0) < 1.0;
            let on_mark = |c: f64| (x_m - c).abs() < 0.08 * (1.0 + z / 40.0);
            let edge = on_mark(-half + 0.1) || on_mark(half - 0.1);
            let centre = on_mark(0.0) && dash;
            if edge || centre {
                return [235, 235, 225];
            }
            let g = 70.0 + 10.0 * ((z * 0.7).sin());
            return [g as u8, g as u8, (g + 4.0) as u8];
        }
        let g = 95.0 + 25.0 * ((z * 1.3 + x_m * 0.5).sin());
        [(g * 0.6) as u8, g as u8, (g * 0.5) as u8]
    }
}

impl Source for Synthetic {
    fn kind(&self) -> SourceKind {
        SourceKind::Synthetic
    }
    fn spec(&self) -> FrameSpec {
        self.spec
    }
    fn prepare(&mut self, seq: u64) -> Result<Option<FrameInfo>, SourceError> {
        self.t = seq as f64 / self.fps.max(1e-3);
        Ok(Some(FrameInfo::default()))
    }
    fn fill(&mut self, pixels: &mut [u8]) {
        let bpp = self.spec.format.bytes_per_pixel();
        let w = self.spec.width as usize;
        for (i, px) in pixels.chunks_exact_mut(bpp).enumerate() {
            let rgb = self.shade((i % w) as u32, (i / w) as u32);
            match self.spec.format {
                PixelFormat::Gray8 => px[0] = gray(rgb),
                PixelFormat::Rgb8 => px.copy_from_slice(&rgb),
            }
        }
    }
}

/// 0.299 R + 0.587 G + 0.114 B, the conversion the models' metadata declares.
pub fn gray(rgb: [u8; 3]) -> u8 {
    (0.299 * rgb[0] as f32 + 0.587 * rgb[1] as f32 + 0.114 * rgb[2] as f32).round() as u8
}

/// One frame of a recorded dataset.
#[derive(Debug, Clone)]
struct Entry {
    path: PathBuf,
    speed_mps: f32,
}

/// Replays a dataset written by `sim collect` (docs/interfaces.md), in `labels.csv` order, at its
/// recorded rate or flat-out. Frames whose PNG is missing are skipped (a reader trusts rows whose
/// PNG exists). A dataset without `labels.csv` replays `frames/*.png` in name order.
pub struct Images {
    dir: PathBuf,
    spec: FrameSpec,
    dataset_format: PixelFormat,
    fps: Option<f64>,
    camera: CameraIntrinsics,
    entries: Vec<Entry>,
    next: usize,
    /// Decoded pixels of the prepared frame, in the dataset's format.
    decoded: Vec<u8>,
}

fn dataset_err(path: &Path, what: impl Into<String>) -> SourceError {
    SourceError::Dataset {
        path: path.to_path_buf(),
        what: what.into(),
    }
}

fn read_json(path: &Path) -> Result<serde_json::Value, SourceError> {
    let text = std::fs::read_to_string(path).map_err(|source| SourceError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| dataset_err(path, format!("not valid JSON: {e}")))
}

impl Images {
    /// Opens `dir`. `want` overrides the output format (gray ↔ rgb conversion is done); the size
    /// must match the dataset's.
    pub fn open(
        dir: &Path,
        want_format: Option<PixelFormat>,
        want_size: Option<(u32, u32)>,
    ) -> Result<Self, SourceError> {
        if !dir.is_dir() {
            return Err(dataset_err(
                dir,
                "is not a directory (expected a dataset written by `sim collect`)",
            ));
        }
        let meta_path = dir.join("dataset.json");
        let (mut width, mut height, mut format, mut fps) = (None, None, None, None);
        if meta_path.exists() {
            let meta = read_json(&meta_path)?;
            if meta.get("format").and_then(|f| f.as_str()) != Some("dualdrive-dataset") {
                return Err(dataset_err(
                    &meta_path,
                    "\"format\" is not \"dualdrive-dataset\"",
                ));
            }
            width = meta.get("width").and_then(|v| v.as_u64()).map(|v| v as u32);
            height = meta
                .get("height")
                .and_then(|v| v.as_u64())
                .map(|v| v as u32);
            format = match meta.get("pixel_format").and_then(|v| v.as_str()) {
                Some("gray8") => Some(PixelFormat::Gray8),
                Some("rgb8") => Some(PixelFormat::Rgb8),
                Some(other) => {
                    return Err(dataset_err(
                        &meta_path,
                        format!("unknown pixel_format {other:?} (gray8|rgb8)"),
                    ))
                }
                None => None,
            };
            fps = meta
                .get("fps")
                .and_then(|v| v.as_f64())
                .filter(|f| *f > 0.0);
        }
        let camera = Self::camera(&dir.join("camera.json"))?;
        let entries = Self::entries(dir)?;
        let first = entries.first().ok_or_else(|| {
            dataset_err(
                dir,
                "has no frames (labels.csv rows with an existing PNG, or frames/*.png)",
            )
        })?;
        // Size and format from the first PNG where dataset.json does not say.
        let (w0, h0, f0) = png_header(&first.path)?;
        let width = width.unwrap_or(w0);
        let height = height.unwrap_or(h0);
        let dataset_format = format.unwrap_or(f0);
        if (w0, h0) != (width, height) {
            return Err(dataset_err(
                &first.path,
                format!("is {w0}x{h0} but dataset.json says {width}x{height}"),
            ));
        }
        if let Some((w, h)) = want_size {
            if (w, h) != (width, height) {
                return Err(dataset_err(
                    dir,
                    format!("frames are {width}x{height}; --width/--height {w}x{h} do not match (omit them to use the dataset's size)"),
                ));
            }
        }
        let spec = FrameSpec::new(width, height, want_format.unwrap_or(dataset_format))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            spec,
            dataset_format,
            fps,
            camera,
            entries,
            next: 0,
            decoded: Vec::new(),
        })
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    fn camera(path: &Path) -> Result<CameraIntrinsics, SourceError> {
        if !path.exists() {
            return Ok(CameraIntrinsics::UNKNOWN);
        }
        let cam = read_json(path)?;
        let f = |k: &str| {
            cam.get(k)
                .and_then(|v| v.as_f64())
                .map(|v| v as f32)
                .ok_or_else(|| dataset_err(path, format!("missing number {k:?}")))
        };
        Ok(CameraIntrinsics {
            known: 1,
            fx: f("fx")?,
            fy: f("fy")?,
            cx: f("cx")?,
            cy: f("cy")?,
            height_m: f("height_m")?,
            pitch_rad: f("pitch_rad")?,
        })
    }

    fn entries(dir: &Path) -> Result<Vec<Entry>, SourceError> {
        let labels = dir.join("labels.csv");
        if labels.exists() {
            let text = std::fs::read_to_string(&labels).map_err(|source| SourceError::Io {
                path: labels.clone(),
                source,
            })?;
            let mut lines = text.lines();
            let header: Vec<&str> = lines
                .next()
                .ok_or_else(|| dataset_err(&labels, "is empty (expected a header row)"))?
                .split(',')
                .map(str::trim)
                .collect();
            let col = |name: &str| header.iter().position(|h| *h == name);
            let frame_col =
                col("frame").ok_or_else(|| dataset_err(&labels, "has no \"frame\" column"))?;
            let speed_col = col("speed_mps");
            let mut entries = Vec::new();
            for line in lines.filter(|l| !l.trim().is_empty()) {
                let fields: Vec<&str> = line.split(',').collect();
                let Some(frame) = fields.get(frame_col) else {
                    continue;
                };
                let path = dir.join(frame.trim());
                if !path.exists() {
                    continue; // an interrupted collection: trust rows whose PNG exists
                }
                let speed_mps = speed_col
                    .and_then(|c| fields.get(c))
                    .and_then(|s| s.trim().parse::<f32>().ok())
                    .unwrap_or(f32::NAN);
                entries.push(Entry { path, speed_mps });
            }
            return Ok(entries);
        }
        let frames = dir.join("frames");
        let read = std::fs::read_dir(&frames).map_err(|source| SourceError::Io {
            path: frames.clone(),
            source,
        })?;
        let mut paths: Vec<PathBuf> = read
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
            .collect();
        paths.sort();
        Ok(paths
            .into_iter()
            .map(|path| Entry {
                path,
                speed_mps: f32::NAN,
            })
            .collect())
    }
}

/// Width, height and format of a PNG, from its header.
fn png_header(path: &Path) -> Result<(u32, u32, PixelFormat), SourceError> {
    let reader = image::ImageReader::open(path)
        .map_err(|source| SourceError::Io {
            path: path.to_path_buf(),
            source,
        })?
        .with_guessed_format()
        .map_err(|source| SourceError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    let decoder = reader.into_decoder().map_err(|e| SourceError::Decode {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })?;
    use image::ImageDecoder;
    let (w, h) = decoder.dimensions();
    let format = match decoder.color_type() {
        image::ColorType::L8 => PixelFormat::Gray8,
        image::ColorType::Rgb8 => PixelFormat::Rgb8,
        other => {
            return Err(SourceError::Decode {
                path: path.to_path_buf(),
                detail: format!("pixel type {other:?}; expected 8-bit gray or RGB"),
            })
        }
    };
    Ok((w, h, format))
}

impl Source for Images {
    fn kind(&self) -> SourceKind {
        SourceKind::Images
    }
    fn spec(&self) -> FrameSpec {
        self.spec
    }
    fn recorded_fps(&self) -> Option<f64> {
        Some(self.fps.unwrap_or(10.0))
    }
    fn prepare(&mut self, _seq: u64) -> Result<Option<FrameInfo>, SourceError> {
        let Some(entry) = self.entries.get(self.next).cloned() else {
            return Ok(None);
        };
        self.next += 1;
        let img = image::ImageReader::open(&entry.path)
            .map_err(|source| SourceError::Io {
                path: entry.path.clone(),
                source,
            })?
            .with_guessed_format()
            .map_err(|source| SourceError::Io {
                path: entry.path.clone(),
                source,
            })?
            .decode()
            .map_err(|e| SourceError::Decode {
                path: entry.path.clone(),
                detail: e.to_string(),
            })?;
        if (img.width(), img.height()) != (self.spec.width, self.spec.height) {
            return Err(dataset_err(
                &entry.path,
                format!(
                    "is {}x{}, the dataset is {}x{}",
                    img.width(),
                    img.height(),
                    self.spec.width,
                    self.spec.height
                ),
            ));
        }
        // The decoder needs its own buffer to validate the whole file before anything is
        // published; the copy into shared memory happens in `fill`.
        self.decoded = match self.spec.format {
            PixelFormat::Gray8 => img.into_luma8().into_raw(),
            PixelFormat::Rgb8 => img.into_rgb8().into_raw(),
        };
        let _ = self.dataset_format;
        Ok(Some(FrameInfo {
            ego_speed_mps: entry.speed_mps,
            camera: self.camera,
            ..FrameInfo::default()
        }))
    }
    fn fill(&mut self, pixels: &mut [u8]) {
        let n = pixels.len().min(self.decoded.len());
        pixels[..n].copy_from_slice(&self.decoded[..n]);
    }
    fn summary(&self) -> serde_json::Value {
        serde_json::json!({"dataset": self.dir.display().to_string(), "frames_in_dataset": self.entries.len(), "frames_replayed": self.next})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> FrameSpec {
        FrameSpec::new(160, 120, PixelFormat::Gray8).expect("spec")
    }

    #[test]
    fn synthetic_is_deterministic_and_moves() {
        let mut a = Synthetic::new(spec(), 30.0);
        let mut b = Synthetic::new(spec(), 30.0);
        let (mut fa, mut fb, mut fc) = (vec![0u8; 19_200], vec![0u8; 19_200], vec![0u8; 19_200]);
        a.prepare(5).expect("prepare");
        a.fill(&mut fa);
        b.prepare(5).expect("prepare");
        b.fill(&mut fb);
        assert_eq!(fa, fb);
        a.prepare(20).expect("prepare");
        a.fill(&mut fc);
        assert_ne!(fa, fc, "the pattern moves");
        // Road-like: the bottom rows are darker (asphalt) in the middle than the sky at the top.
        assert!(fa[119 * 160 + 80] < fa[80]);
    }

    #[test]
    fn synthetic_rgb_fills_three_bytes_per_pixel() {
        let spec = FrameSpec::new(64, 48, PixelFormat::Rgb8).expect("spec");
        let mut s = Synthetic::new(spec, 30.0);
        let mut px = vec![0u8; spec.bytes()];
        s.prepare(0).expect("prepare");
        s.fill(&mut px);
        assert!(px.chunks(3).any(|c| c[0] != c[2]), "coloured");
    }

    #[test]
    fn frame_spec_refuses_oversize() {
        assert!(FrameSpec::new(641, 480, PixelFormat::Gray8).is_err());
        assert!(FrameSpec::new(0, 480, PixelFormat::Gray8).is_err());
    }

    fn write_dataset(dir: &Path, n: usize, missing: Option<usize>) {
        std::fs::create_dir_all(dir.join("frames")).expect("mkdir");
        std::fs::write(
            dir.join("dataset.json"),
            r#"{"format":"dualdrive-dataset","version":1,"width":8,"height":6,"pixel_format":"gray8","fps":10,"frames":3,"drives":[]}"#,
        )
        .expect("write");
        std::fs::write(
            dir.join("camera.json"),
            r#"{"width":8,"height":6,"fx":7.0,"fy":7.0,"cx":4.0,"cy":3.0,"height_m":1.35,"pitch_rad":0.07,"hfov_deg":60}"#,
        )
        .expect("write");
        let mut labels = String::from("frame,drive,tick,time_s,steering,expert_steering,speed_mps,lateral_offset_m,heading_error_rad,curvature_1pm,road,time_of_day,weather,seed\n");
        for i in 0..n {
            let name = format!("frames/{i:06}.png");
            if Some(i) != missing {
                let img = image::GrayImage::from_pixel(8, 6, image::Luma([i as u8 * 10]));
                img.save(dir.join(&name)).expect("png");
            }
            labels.push_str(&format!(
                "{name},0,{i},{},0.0,0.0,{}.5,0,0,0,highway,day,sunny,1\n",
                i as f32 / 10.0,
                i
            ));
        }
        std::fs::write(dir.join("labels.csv"), labels).expect("write");
    }

    fn tempdir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("fs-test-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn images_replays_in_order_and_skips_missing_pngs() {
        let dir = tempdir("replay");
        write_dataset(&dir, 4, Some(2));
        let mut src = Images::open(&dir, None, None).expect("open");
        assert_eq!(src.len(), 3);
        assert_eq!(src.recorded_fps(), Some(10.0));
        assert_eq!(
            src.spec(),
            FrameSpec::new(8, 6, PixelFormat::Gray8).expect("spec")
        );
        let mut values = Vec::new();
        let mut speeds = Vec::new();
        let mut px = vec![0u8; 48];
        while let Some(info) = src.prepare(0).expect("prepare") {
            src.fill(&mut px);
            values.push(px[0]);
            speeds.push(info.ego_speed_mps);
            assert_eq!(info.camera.known, 1);
            assert_eq!(info.camera.fx, 7.0);
        }
        assert_eq!(values, vec![0, 10, 30]);
        assert_eq!(speeds, vec![0.5, 1.5, 3.5]);
        // Gray dataset replayed as RGB.
        let mut rgb = Images::open(&dir, Some(PixelFormat::Rgb8), None).expect("open");
        let mut px = vec![0u8; 8 * 6 * 3];
        rgb.prepare(0).expect("prepare").expect("frame");
        rgb.prepare(0).expect("prepare").expect("frame");
        rgb.fill(&mut px);
        assert_eq!(&px[..3], &[10, 10, 10]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn images_bad_input_is_a_clear_error() {
        let dir = tempdir("bad");
        assert!(matches!(
            Images::open(&dir, None, None),
            Err(SourceError::Dataset { .. })
        ));
        write_dataset(&dir, 2, None);
        let err = Images::open(&dir, None, Some((160, 120)))
            .err()
            .expect("size mismatch");
        assert!(err.to_string().contains("do not match"), "{err}");
        // A truncated PNG: opened fine (header), refused at its frame with its name.
        let bad = dir.join("frames/000001.png");
        let bytes = std::fs::read(&bad).expect("read");
        std::fs::write(&bad, &bytes[..bytes.len() / 2]).expect("truncate");
        let mut src = Images::open(&dir, None, None).expect("open");
        src.prepare(0).expect("first frame fine");
        let err = src.prepare(1).expect_err("truncated");
        assert!(err.to_string().contains("000001.png"), "{err}");
        std::fs::write(dir.join("dataset.json"), "{not json").expect("write");
        let err = Images::open(&dir, None, None).err().expect("bad json");
        assert!(err.to_string().contains("dataset.json"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
