//! The dataset format of `docs/interfaces.md`: PNG frames, `labels.csv`, `camera.json`,
//! `dataset.json` and COCO `detections.json`, written so that the directory is valid after
//! every completed frame:
//! - each PNG is written to a temporary name and renamed, so a PNG that exists is complete;
//! - each `labels.csv` row is appended with one `write` call after its PNG exists, then flushed;
//! - each frame's boxes are appended to the journal `detections.log.jsonl` the same way, and
//!   `detections.json` / `dataset.json` are rewritten atomically (temp + rename) at checkpoints
//!   and at the end. Reopening a directory rebuilds them from `labels.csv` + the journal, so a
//!   killed collection loses at most the frame being written.

use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::camera::{CameraConfig, PixelLayout};
use crate::error::SimError;
use crate::world::GroundTruth;

pub const LABELS_HEADER: &str = "frame,drive,tick,time_s,steering,expert_steering,speed_mps,lateral_offset_m,heading_error_rad,curvature_1pm,road,time_of_day,weather,seed";
pub const JOURNAL: &str = "detections.log.jsonl";
pub const FPS: u32 = 10;

/// One `labels.csv` row.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelRow {
    pub frame: String,
    pub drive: u32,
    pub tick: u64,
    pub time_s: f64,
    pub steering: f32,
    pub expert_steering: f32,
    pub speed_mps: f32,
    pub lateral_offset_m: f32,
    pub heading_error_rad: f32,
    pub curvature_1pm: f32,
    pub road: String,
    pub time_of_day: String,
    pub weather: String,
    pub seed: u64,
}

impl LabelRow {
    pub fn to_csv(&self) -> String {
        format!(
            "{},{},{},{:.3},{:.6},{:.6},{:.4},{:.4},{:.5},{:.6},{},{},{},{}\n",
            self.frame,
            self.drive,
            self.tick,
            self.time_s,
            self.steering,
            self.expert_steering,
            self.speed_mps,
            self.lateral_offset_m,
            self.heading_error_rad,
            self.curvature_1pm,
            self.road,
            self.time_of_day,
            self.weather,
            self.seed
        )
    }

    fn parse(line: &str, path: &Path, lineno: usize) -> Result<LabelRow, SimError> {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 14 {
            return Err(SimError::dataset(
                path,
                format!("line {lineno}: expected 14 fields, found {}", f.len()),
            ));
        }
        fn num<T: std::str::FromStr>(
            v: &str,
            name: &str,
            path: &Path,
            lineno: usize,
        ) -> Result<T, SimError> {
            v.trim().parse().map_err(|_| {
                SimError::dataset(
                    path,
                    format!("line {lineno}: field {name}: not a number: {v:?}"),
                )
            })
        }
        Ok(LabelRow {
            frame: f[0].to_string(),
            drive: num(f[1], "drive", path, lineno)?,
            tick: num(f[2], "tick", path, lineno)?,
            time_s: num(f[3], "time_s", path, lineno)?,
            steering: num(f[4], "steering", path, lineno)?,
            expert_steering: num(f[5], "expert_steering", path, lineno)?,
            speed_mps: num(f[6], "speed_mps", path, lineno)?,
            lateral_offset_m: num(f[7], "lateral_offset_m", path, lineno)?,
            heading_error_rad: num(f[8], "heading_error_rad", path, lineno)?,
            curvature_1pm: num(f[9], "curvature_1pm", path, lineno)?,
            road: f[10].to_string(),
            time_of_day: f[11].to_string(),
            weather: f[12].to_string(),
            seed: num(f[13], "seed", path, lineno)?,
        })
    }
}

/// One vehicle box of a frame (a COCO annotation without its ids).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxLabel {
    pub vehicle_id: u32,
    pub category_id: u32,
    pub bbox: [f32; 4],
    pub distance_m: f32,
    pub in_ego_lane: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct JournalLine {
    file_name: String,
    boxes: Vec<BoxLabel>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveInfo {
    pub id: u32,
    pub condition: String,
    pub seed: u64,
    pub scenario: String,
    pub traffic: f32,
    pub expert_noise: f32,
    /// Where this drive came from when a tool derived it (`balance`, `mirror`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub derived: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub format: String,
    pub version: u32,
    pub width: u32,
    pub height: u32,
    pub pixel_format: String,
    pub fps: u32,
    pub frames: u64,
    pub drives: Vec<DriveInfo>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraJson {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub height_m: f32,
    pub pitch_rad: f32,
    pub hfov_deg: f32,
}

impl CameraJson {
    pub fn from_camera(c: &CameraConfig) -> CameraJson {
        let i = c.intrinsics();
        CameraJson {
            width: c.width,
            height: c.height,
            fx: i.fx,
            fy: i.fy,
            cx: i.cx,
            cy: i.cy,
            height_m: i.height_m,
            pitch_rad: i.pitch_rad,
            hfov_deg: c.hfov_deg,
        }
    }
}

#[derive(Serialize, Deserialize)]
struct CocoImage {
    id: u64,
    file_name: String,
    width: u32,
    height: u32,
}

#[derive(Serialize, Deserialize)]
struct CocoAnnotation {
    id: u64,
    image_id: u64,
    category_id: u32,
    bbox: [f32; 4],
    area: f32,
    iscrowd: u32,
    distance_m: f32,
    in_ego_lane: bool,
    vehicle_id: u32,
}

#[derive(Serialize, Deserialize)]
struct CocoCategory {
    id: u32,
    name: String,
}

#[derive(Serialize, Deserialize)]
struct Coco {
    images: Vec<CocoImage>,
    annotations: Vec<CocoAnnotation>,
    categories: Vec<CocoCategory>,
}

/// A dataset as read back: rows whose PNG exists, and every frame's boxes.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub dir: PathBuf,
    pub meta: DatasetMeta,
    pub camera: CameraJson,
    pub rows: Vec<LabelRow>,
    /// Boxes by frame file name (frames without an entry have no vehicles).
    pub boxes: BTreeMap<String, Vec<BoxLabel>>,
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, SimError> {
    let text = fs::read_to_string(path).map_err(|e| SimError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| SimError::Json {
        path: path.to_path_buf(),
        err: e,
    })
}

/// Writes `bytes` to `path` atomically (temp file in the same directory, then rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SimError> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = File::create(&tmp).map_err(|e| SimError::io(&tmp, e))?;
        f.write_all(bytes).map_err(|e| SimError::io(&tmp, e))?;
    }
    fs::rename(&tmp, path).map_err(|e| SimError::io(path, e))
}

/// Parses `labels.csv`, keeping rows whose PNG exists. A torn last line (no newline) is
/// reported as `Some(valid_len)` so a writer can cut it off.
fn read_labels(dir: &Path) -> Result<(Vec<LabelRow>, Option<u64>), SimError> {
    let path = dir.join("labels.csv");
    let mut text = String::new();
    File::open(&path)
        .and_then(|mut f| f.read_to_string(&mut text))
        .map_err(|e| SimError::io(&path, e))?;
    let mut torn = None;
    let body = if !text.is_empty() && !text.ends_with('\n') {
        let cut = text.rfind('\n').map(|i| i + 1).unwrap_or(0);
        torn = Some(cut as u64);
        &text[..cut]
    } else {
        &text[..]
    };
    let mut lines = body.lines();
    match lines.next() {
        Some(h) if h.trim() == LABELS_HEADER => {}
        Some(h) => {
            return Err(SimError::dataset(
                &path,
                format!("header is {h:?}, expected {LABELS_HEADER:?}"),
            ));
        }
        None => return Ok((Vec::new(), torn)),
    }
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let row = LabelRow::parse(line, &path, i + 2)?;
        if dir.join(&row.frame).is_file() {
            rows.push(row);
        }
    }
    Ok((rows, torn))
}

fn read_journal(dir: &Path) -> Result<BTreeMap<String, Vec<BoxLabel>>, SimError> {
    let path = dir.join(JOURNAL);
    let mut map = BTreeMap::new();
    let text = match fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(map),
        Err(e) => return Err(SimError::io(&path, e)),
    };
    for line in text.lines() {
        // A torn last line is skipped: its frame's row cannot exist yet (rows come after).
        if let Ok(j) = serde_json::from_str::<JournalLine>(line) {
            map.insert(j.file_name, j.boxes);
        }
    }
    Ok(map)
}

impl Dataset {
    pub fn read(dir: &Path) -> Result<Dataset, SimError> {
        let meta: DatasetMeta = read_json(&dir.join("dataset.json"))?;
        if meta.format != "dualdrive-dataset" {
            return Err(SimError::dataset(
                dir.join("dataset.json"),
                format!(
                    "format is {:?}, expected \"dualdrive-dataset\"",
                    meta.format
                ),
            ));
        }
        let camera: CameraJson = read_json(&dir.join("camera.json"))?;
        let (rows, _) = read_labels(dir)?;
        let mut boxes = read_journal(dir)?;
        if boxes.is_empty() && dir.join("detections.json").is_file() {
            // A dataset written by another tool: take the boxes from the COCO file.
            let coco: Coco = read_json(&dir.join("detections.json"))?;
            let names: BTreeMap<u64, String> = coco
                .images
                .iter()
                .map(|i| (i.id, i.file_name.clone()))
                .collect();
            for a in coco.annotations {
                if let Some(n) = names.get(&a.image_id) {
                    boxes
                        .entry(n.clone())
                        .or_insert_with(Vec::new)
                        .push(BoxLabel {
                            vehicle_id: a.vehicle_id,
                            category_id: a.category_id,
                            bbox: a.bbox,
                            distance_m: a.distance_m,
                            in_ego_lane: a.in_ego_lane,
                        });
                }
            }
        }
        Ok(Dataset {
            dir: dir.to_path_buf(),
            meta,
            camera,
            rows,
            boxes,
        })
    }

    pub fn layout(&self) -> PixelLayout {
        if self.meta.pixel_format == "rgb8" {
            PixelLayout::Rgb8
        } else {
            PixelLayout::Gray8
        }
    }
}

/// Appends frames to a dataset directory (creating it, or extending an existing one).
pub struct DatasetWriter {
    dir: PathBuf,
    labels: File,
    journal: File,
    meta: DatasetMeta,
    camera: CameraJson,
    /// Frame file names in order, with their boxes (for detections.json).
    frames: Vec<(String, u64)>,
    boxes: BTreeMap<String, Vec<BoxLabel>>,
    next_index: u64,
    since_checkpoint: u32,
    layout: PixelLayout,
}

/// How often (frames) `detections.json` and `dataset.json` are rewritten.
pub const CHECKPOINT_EVERY: u32 = 500;

impl DatasetWriter {
    /// Opens `dir` for appending. An existing dataset must have the same size and pixel format.
    pub fn open(dir: &Path, camera: &CameraConfig) -> Result<DatasetWriter, SimError> {
        fs::create_dir_all(dir.join("frames")).map_err(|e| SimError::io(dir.join("frames"), e))?;
        let cam = CameraJson::from_camera(camera);
        let labels_path = dir.join("labels.csv");
        let meta_path = dir.join("dataset.json");
        let (meta, rows, boxes) = if labels_path.is_file() {
            let meta: DatasetMeta = if meta_path.is_file() {
                read_json(&meta_path)?
            } else {
                new_meta(camera)
            };
            if meta.width != camera.width
                || meta.height != camera.height
                || meta.pixel_format != camera.layout.dataset_name()
            {
                return Err(SimError::dataset(
                    &meta_path,
                    format!(
                        "existing dataset is {}x{} {}, this collection is {}x{} {}: use another --out",
                        meta.width,
                        meta.height,
                        meta.pixel_format,
                        camera.width,
                        camera.height,
                        camera.layout.dataset_name()
                    ),
                ));
            }
            let (rows, torn) = read_labels(dir)?;
            if let Some(len) = torn {
                // Cut off a row torn by a kill so appended rows start on a fresh line.
                let f = OpenOptions::new()
                    .write(true)
                    .open(&labels_path)
                    .map_err(|e| SimError::io(&labels_path, e))?;
                f.set_len(len).map_err(|e| SimError::io(&labels_path, e))?;
                tracing::warn!(path = %labels_path.display(), "cut off a torn last row");
            }
            let boxes = read_journal(dir)?;
            (meta, rows, boxes)
        } else {
            write_atomic(&labels_path, format!("{LABELS_HEADER}\n").as_bytes())?;
            (new_meta(camera), Vec::new(), BTreeMap::new())
        };
        let mut labels = OpenOptions::new()
            .append(true)
            .open(&labels_path)
            .map_err(|e| SimError::io(&labels_path, e))?;
        labels
            .seek(SeekFrom::End(0))
            .map_err(|e| SimError::io(&labels_path, e))?;
        let jpath = dir.join(JOURNAL);
        let journal = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&jpath)
            .map_err(|e| SimError::io(&jpath, e))?;
        let mut next_index = 0;
        let mut frames = Vec::with_capacity(rows.len());
        for r in &rows {
            let idx = frame_index(&r.frame).unwrap_or(next_index);
            next_index = next_index.max(idx + 1);
            frames.push((r.frame.clone(), idx));
        }
        let mut meta = meta;
        // Drives that left no rows are forgotten; the rest keep their ids. A drive killed before
        // its first checkpoint is rebuilt from its rows.
        let used: std::collections::BTreeSet<u32> = rows.iter().map(|r| r.drive).collect();
        meta.drives.retain(|d| used.contains(&d.id));
        for &id in &used {
            if !meta.drives.iter().any(|d| d.id == id) {
                if let Some(r) = rows.iter().find(|r| r.drive == id) {
                    meta.drives.push(DriveInfo {
                        id,
                        condition: format!("{}-{}-{}", r.road, r.time_of_day, r.weather),
                        seed: r.seed,
                        scenario: "unknown".into(),
                        traffic: f32::NAN,
                        expert_noise: f32::NAN,
                        derived: Some("recovered from labels.csv after an interrupted run".into()),
                    });
                }
            }
        }
        meta.drives.sort_by_key(|d| d.id);
        meta.frames = rows.len() as u64;
        let mut w = DatasetWriter {
            dir: dir.to_path_buf(),
            labels,
            journal,
            meta,
            camera: cam,
            frames,
            boxes,
            next_index,
            since_checkpoint: 0,
            layout: camera.layout,
        };
        w.checkpoint()?;
        Ok(w)
    }

    pub fn frames(&self) -> u64 {
        self.meta.frames
    }

    /// Registers a new drive and returns its id (one above every id in the dataset). The drive
    /// list on disk is updated at once so an interrupted drive keeps its description.
    pub fn begin_drive(&mut self, mut info: DriveInfo) -> u32 {
        let id = self.next_drive_id();
        info.id = id;
        self.meta.drives.push(info);
        if let Err(e) = self.write_meta() {
            tracing::warn!("could not update dataset.json: {e}");
        }
        id
    }

    fn write_meta(&self) -> Result<(), SimError> {
        let path = self.dir.join("dataset.json");
        let meta = serde_json::to_vec_pretty(&self.meta).map_err(|e| SimError::Json {
            path: path.clone(),
            err: e,
        })?;
        write_atomic(&path, &meta)
    }

    /// Next drive id that `begin_drive` would hand out.
    pub fn next_drive_id(&self) -> u32 {
        self.meta.drives.iter().map(|d| d.id + 1).max().unwrap_or(0)
    }

    /// Writes one frame (image, row, boxes). On return the dataset includes it.
    pub fn write_frame(
        &mut self,
        pixels: &[u8],
        mut row: LabelRow,
        boxes: Vec<BoxLabel>,
    ) -> Result<String, SimError> {
        let name = format!("frames/{:06}.png", self.next_index);
        let path = self.dir.join(&name);
        write_png(
            &path,
            pixels,
            self.meta.width,
            self.meta.height,
            self.layout,
        )?;
        row.frame = name.clone();
        self.append(row, boxes)?;
        Ok(name)
    }

    /// Adds a row whose image (named in `row.frame`) the caller has already put in place.
    pub fn append(&mut self, row: LabelRow, boxes: Vec<BoxLabel>) -> Result<(), SimError> {
        let name = row.frame.clone();
        let jline = serde_json::to_string(&JournalLine {
            file_name: name.clone(),
            boxes: boxes.clone(),
        })
        .map_err(|e| SimError::Json {
            path: self.dir.join(JOURNAL),
            err: e,
        })?;
        // Journal first, then the row: a row always has its boxes on disk.
        self.journal
            .write_all(format!("{jline}\n").as_bytes())
            .map_err(|e| SimError::io(self.dir.join(JOURNAL), e))?;
        self.labels
            .write_all(row.to_csv().as_bytes())
            .map_err(|e| SimError::io(self.dir.join("labels.csv"), e))?;
        self.labels
            .flush()
            .map_err(|e| SimError::io(self.dir.join("labels.csv"), e))?;
        let idx = frame_index(&name).unwrap_or(self.next_index);
        self.next_index = self.next_index.max(idx + 1);
        self.frames.push((name.clone(), idx));
        self.boxes.insert(name, boxes);
        self.meta.frames += 1;
        self.since_checkpoint += 1;
        if self.since_checkpoint >= CHECKPOINT_EVERY {
            self.checkpoint()?;
        }
        Ok(())
    }

    /// Next free frame index (for callers that place images themselves).
    pub fn reserve_index(&mut self) -> u64 {
        let i = self.next_index;
        self.next_index += 1;
        i
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Rewrites `camera.json`, `dataset.json` and `detections.json` atomically.
    pub fn checkpoint(&mut self) -> Result<(), SimError> {
        self.since_checkpoint = 0;
        let cam = serde_json::to_vec_pretty(&self.camera).map_err(|e| SimError::Json {
            path: self.dir.join("camera.json"),
            err: e,
        })?;
        write_atomic(&self.dir.join("camera.json"), &cam)?;
        let mut images = Vec::with_capacity(self.frames.len());
        let mut annotations = Vec::new();
        // Image ids are positions in labels.csv order (1-based): unique even for mirrored copies.
        for (pos, (name, _)) in self.frames.iter().enumerate() {
            let idx = &(pos as u64 + 1);
            images.push(CocoImage {
                id: *idx,
                file_name: name.clone(),
                width: self.meta.width,
                height: self.meta.height,
            });
            if let Some(bs) = self.boxes.get(name) {
                for b in bs {
                    annotations.push(CocoAnnotation {
                        id: annotations.len() as u64 + 1,
                        image_id: *idx,
                        category_id: b.category_id,
                        bbox: b.bbox,
                        area: b.bbox[2] * b.bbox[3],
                        iscrowd: 0,
                        distance_m: b.distance_m,
                        in_ego_lane: b.in_ego_lane,
                        vehicle_id: b.vehicle_id,
                    });
                }
            }
        }
        let coco = Coco {
            images,
            annotations,
            categories: vec![
                CocoCategory {
                    id: 1,
                    name: "car".into(),
                },
                CocoCategory {
                    id: 2,
                    name: "truck".into(),
                },
            ],
        };
        let det = serde_json::to_vec(&coco).map_err(|e| SimError::Json {
            path: self.dir.join("detections.json"),
            err: e,
        })?;
        write_atomic(&self.dir.join("detections.json"), &det)?;
        self.write_meta()
    }

    pub fn finish(mut self) -> Result<u64, SimError> {
        self.checkpoint()?;
        Ok(self.meta.frames)
    }
}

fn new_meta(camera: &CameraConfig) -> DatasetMeta {
    DatasetMeta {
        format: "dualdrive-dataset".into(),
        version: 1,
        width: camera.width,
        height: camera.height,
        pixel_format: camera.layout.dataset_name().into(),
        fps: FPS,
        frames: 0,
        drives: Vec::new(),
    }
}

/// `frames/000123.png` -> 123 (also `frames/m000123.png`).
fn frame_index(name: &str) -> Option<u64> {
    let stem = Path::new(name).file_stem()?.to_str()?;
    stem.trim_start_matches(|c: char| !c.is_ascii_digit())
        .parse()
        .ok()
}

/// Encodes and writes a PNG atomically (temp + rename): a PNG that exists is complete.
pub fn write_png(
    path: &Path,
    pixels: &[u8],
    width: u32,
    height: u32,
    layout: PixelLayout,
) -> Result<(), SimError> {
    use image::ImageEncoder;
    let mut buf = Vec::with_capacity(pixels.len() / 2);
    let color = match layout {
        PixelLayout::Gray8 => image::ExtendedColorType::L8,
        PixelLayout::Rgb8 => image::ExtendedColorType::Rgb8,
    };
    image::codecs::png::PngEncoder::new_with_quality(
        &mut buf,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(pixels, width, height, color)
    .map_err(|e| SimError::Image {
        path: path.to_path_buf(),
        err: e,
    })?;
    let tmp = path.with_extension("png.tmp");
    fs::write(&tmp, &buf).map_err(|e| SimError::io(&tmp, e))?;
    fs::rename(&tmp, path).map_err(|e| SimError::io(path, e))
}

/// Reads a PNG as raw pixels in `layout`.
pub fn read_png(path: &Path, layout: PixelLayout) -> Result<(u32, u32, Vec<u8>), SimError> {
    let img = image::open(path).map_err(|e| SimError::Image {
        path: path.to_path_buf(),
        err: e,
    })?;
    Ok(match layout {
        PixelLayout::Gray8 => {
            let g = img.to_luma8();
            (g.width(), g.height(), g.into_raw())
        }
        PixelLayout::Rgb8 => {
            let g = img.to_rgb8();
            (g.width(), g.height(), g.into_raw())
        }
    })
}

/// The row and boxes of a frame from the world's ground truth.
pub fn row_from_truth(
    gt: &GroundTruth,
    drive: u32,
    cond: crate::condition::Condition,
    seed: u64,
) -> (LabelRow, Vec<BoxLabel>) {
    let row = LabelRow {
        frame: String::new(),
        drive,
        tick: gt.tick,
        time_s: gt.time_s,
        steering: gt.steering,
        expert_steering: gt.expert_steering,
        speed_mps: gt.speed_mps,
        lateral_offset_m: gt.lateral_offset_m,
        heading_error_rad: gt.heading_error_rad,
        curvature_1pm: gt.curvature_1pm,
        road: cond.road.to_string(),
        time_of_day: cond.time.to_string(),
        weather: cond.weather.to_string(),
        seed,
    };
    let boxes = gt
        .vehicles
        .iter()
        .map(|v| BoxLabel {
            vehicle_id: v.id as u32,
            category_id: v.category.coco_id(),
            bbox: v.bbox,
            distance_m: v.distance_m,
            in_ego_lane: v.in_ego_lane,
        })
        .collect();
    (row, boxes)
}

/// Steering histogram: `bins` equal bins over [-1, 1].
pub fn histogram(rows: &[LabelRow], bins: usize) -> Vec<u64> {
    let mut h = vec![0u64; bins];
    for r in rows {
        let f = ((r.steering.clamp(-1.0, 1.0) + 1.0) * 0.5 * bins as f32) as usize;
        h[f.min(bins - 1)] += 1;
    }
    h
}

/// Prints a histogram as text bars.
pub fn format_histogram(h: &[u64]) -> String {
    let max = h.iter().copied().max().unwrap_or(1).max(1);
    let bins = h.len();
    let mut s = String::new();
    for (i, &c) in h.iter().enumerate() {
        let lo = -1.0 + 2.0 * i as f32 / bins as f32;
        let hi = lo + 2.0 / bins as f32;
        let bar = "#".repeat(((c as f64 / max as f64) * 50.0).round() as usize);
        s.push_str(&format!("[{lo:+.2}, {hi:+.2}) {c:>8} {bar}\n"));
    }
    s
}

/// Links (or copies, across file systems) a frame image into another dataset.
fn link_or_copy(from: &Path, to: &Path) -> Result<(), SimError> {
    if to.exists() {
        fs::remove_file(to).map_err(|e| SimError::io(to, e))?;
    }
    if fs::hard_link(from, to).is_err() {
        fs::copy(from, to).map_err(|e| SimError::io(to, e))?;
    }
    Ok(())
}

fn derived_writer(src: &Dataset, out: &Path, how: &str) -> Result<DatasetWriter, SimError> {
    if out.join("labels.csv").exists() {
        return Err(SimError::dataset(
            out,
            "already holds a dataset; choose an empty --out",
        ));
    }
    let cam = CameraConfig {
        width: src.meta.width,
        height: src.meta.height,
        layout: src.layout(),
        hfov_deg: src.camera.hfov_deg,
        height_m: src.camera.height_m,
        pitch_deg: src.camera.pitch_rad.to_degrees(),
    };
    let mut w = DatasetWriter::open(out, &cam)?;
    w.camera = src.camera;
    for d in &src.meta.drives {
        let mut d = d.clone();
        d.derived = Some(format!("{how} of {}", src.dir.display()));
        w.meta.drives.push(d);
    }
    Ok(w)
}

/// Result of `balance`: the histograms before and after.
pub struct BalanceReport {
    pub before: Vec<u64>,
    pub after: Vec<u64>,
    pub kept: usize,
    pub total: usize,
}

/// Drops most straight-driving frames: a frame with |steering| < `straight` is kept with
/// probability `keep_straight` (deterministic in `seed`), every other frame is kept.
pub fn balance(
    input: &Path,
    out: &Path,
    straight: f32,
    keep_straight: f32,
    seed: u64,
) -> Result<BalanceReport, SimError> {
    let src = Dataset::read(input)?;
    let mut w = derived_writer(&src, out, "balance")?;
    let mut rng = crate::rng::Rng::new(seed);
    let mut kept = Vec::new();
    for r in &src.rows {
        let keep = r.steering.abs() >= straight || rng.chance(keep_straight);
        if keep {
            link_or_copy(&src.dir.join(&r.frame), &out.join(&r.frame))?;
            w.append(
                r.clone(),
                src.boxes.get(&r.frame).cloned().unwrap_or_default(),
            )?;
            kept.push(r.clone());
        }
    }
    w.finish()?;
    Ok(BalanceReport {
        before: histogram(&src.rows, 20),
        after: histogram(&kept, 20),
        kept: kept.len(),
        total: src.rows.len(),
    })
}

/// Writes the dataset plus a horizontally flipped copy of every frame (angle, offset, heading
/// and curvature negated, boxes mirrored). Mirrored frames keep their drive id so a split by
/// drive keeps both copies on the same side.
pub fn mirror(input: &Path, out: &Path) -> Result<BalanceReport, SimError> {
    let src = Dataset::read(input)?;
    let mut w = derived_writer(&src, out, "mirror")?;
    let layout = src.layout();
    let bpp = layout.bytes_per_pixel();
    let mut all = Vec::with_capacity(src.rows.len() * 2);
    for r in &src.rows {
        link_or_copy(&src.dir.join(&r.frame), &out.join(&r.frame))?;
        let boxes = src.boxes.get(&r.frame).cloned().unwrap_or_default();
        w.append(r.clone(), boxes.clone())?;
        all.push(r.clone());
    }
    for r in &src.rows {
        let (wd, ht, px) = read_png(&src.dir.join(&r.frame), layout)?;
        let mut flipped = vec![0u8; px.len()];
        let (wd_u, ht_u) = (wd as usize, ht as usize);
        for y in 0..ht_u {
            for x in 0..wd_u {
                let a = (y * wd_u + x) * bpp;
                let b = (y * wd_u + (wd_u - 1 - x)) * bpp;
                flipped[b..b + bpp].copy_from_slice(&px[a..a + bpp]);
            }
        }
        let name = match Path::new(&r.frame).file_name().and_then(|n| n.to_str()) {
            Some(n) => format!("frames/m{n}"),
            None => {
                return Err(SimError::dataset(
                    &src.dir,
                    format!("odd frame name {:?}", r.frame),
                ))
            }
        };
        write_png(&out.join(&name), &flipped, wd, ht, layout)?;
        let mut m = r.clone();
        m.frame = name;
        m.steering = -m.steering;
        m.expert_steering = -m.expert_steering;
        m.lateral_offset_m = -m.lateral_offset_m;
        m.heading_error_rad = -m.heading_error_rad;
        m.curvature_1pm = -m.curvature_1pm;
        let boxes = src
            .boxes
            .get(&r.frame)
            .map(|bs| {
                bs.iter()
                    .map(|b| BoxLabel {
                        bbox: [
                            wd as f32 - b.bbox[0] - b.bbox[2],
                            b.bbox[1],
                            b.bbox[2],
                            b.bbox[3],
                        ],
                        ..b.clone()
                    })
                    .collect()
            })
            .unwrap_or_default();
        w.append(m.clone(), boxes)?;
        all.push(m);
    }
    w.finish()?;
    Ok(BalanceReport {
        before: histogram(&src.rows, 20),
        after: histogram(&all, 20),
        kept: all.len(),
        total: src.rows.len(),
    })
}
