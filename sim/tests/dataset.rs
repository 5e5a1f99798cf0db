//! Dataset write/read round trip, torn-row recovery, and the real binary killed mid-collection.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use sim::dataset::{self, Dataset, DatasetWriter, DriveInfo};
use sim::{CameraConfig, Condition, World, WorldConfig};

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sim-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn info() -> DriveInfo {
    DriveInfo {
        id: 0,
        condition: "city-day-rain".into(),
        seed: 4,
        scenario: "free".into(),
        traffic: 1.0,
        expert_noise: 1.0,
        derived: None,
    }
}

#[test]
fn write_then_read_gives_back_rows_boxes_and_pixels() {
    let dir = tmpdir("roundtrip");
    let cond: Condition = "city-day-rain".parse().expect("cond");
    let mut w = World::new(WorldConfig::new(4, cond)).expect("world");
    let cam = *w.camera();
    let mut wr = DatasetWriter::open(&dir, &cam).expect("open");
    let drive = wr.begin_drive(info());
    let mut buf = vec![0u8; cam.frame_bytes()];
    let mut written = Vec::new();
    for _ in 0..12 {
        for _ in 0..3 {
            let i = w.expert_input();
            w.step(&i, 1.0 / 30.0);
        }
        w.render(&mut buf);
        let (row, boxes) = dataset::row_from_truth(&w.ground_truth(), drive, cond, 4);
        let name = wr
            .write_frame(&buf, row.clone(), boxes.clone())
            .expect("frame");
        written.push((name, row, boxes, buf.clone()));
    }
    assert_eq!(wr.finish().expect("finish"), 12);
    let ds = Dataset::read(&dir).expect("read");
    assert_eq!(ds.rows.len(), 12);
    assert_eq!(ds.meta.frames, 12);
    assert_eq!(
        (ds.meta.width, ds.meta.height, ds.meta.pixel_format.as_str()),
        (160, 120, "gray8")
    );
    assert_eq!(ds.camera.fx, cam.intrinsics().fx);
    for ((name, row, boxes, px), got) in written.iter().zip(&ds.rows) {
        assert_eq!(&got.frame, name);
        assert_eq!(got.drive, row.drive);
        assert_eq!(got.tick, row.tick);
        assert!((got.steering - row.steering).abs() < 1e-5);
        assert!((got.lateral_offset_m - row.lateral_offset_m).abs() < 1e-3);
        assert_eq!(
            (
                got.road.as_str(),
                got.time_of_day.as_str(),
                got.weather.as_str()
            ),
            ("city", "day", "rain")
        );
        assert_eq!(ds.boxes.get(name).cloned().unwrap_or_default(), *boxes);
        let (_, _, back) = dataset::read_png(&dir.join(name), ds.layout()).expect("png");
        assert_eq!(&back, px, "{name}: pixels differ after the PNG round trip");
    }
    // The COCO file agrees with the journal.
    let coco: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("detections.json")).expect("coco"))
            .expect("json");
    let n_boxes: usize = written.iter().map(|w| w.2.len()).sum();
    assert_eq!(coco["images"].as_array().map(|a| a.len()), Some(12));
    assert_eq!(
        coco["annotations"].as_array().map(|a| a.len()),
        Some(n_boxes)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_torn_last_row_is_cut_and_the_dataset_extends() {
    let dir = tmpdir("torn");
    let cam = CameraConfig::default();
    let mut wr = DatasetWriter::open(&dir, &cam).expect("open");
    let d = wr.begin_drive(info());
    let px = vec![7u8; cam.frame_bytes()];
    let cond: Condition = "city-day-rain".parse().expect("cond");
    let w = World::new(WorldConfig::new(4, cond)).expect("world");
    let (row, _) = dataset::row_from_truth(&w.ground_truth(), d, cond, 4);
    wr.write_frame(&px, row.clone(), Vec::new()).expect("frame");
    drop(wr); // no finish: as if killed
              // A kill in the middle of a row write.
    let labels = dir.join("labels.csv");
    let mut text = std::fs::read_to_string(&labels).expect("labels");
    text.push_str("frames/000001.png,0,3,0.1");
    std::fs::write(&labels, text).expect("write");
    let ds = Dataset::read(&dir).expect("read with a torn row");
    assert_eq!(ds.rows.len(), 1);
    let mut wr = DatasetWriter::open(&dir, &cam).expect("reopen");
    let d2 = wr.begin_drive(info());
    assert!(d2 > d, "new drives get new ids");
    wr.write_frame(&px, dataset::LabelRow { drive: d2, ..row }, Vec::new())
        .expect("frame");
    wr.finish().expect("finish");
    let ds = Dataset::read(&dir).expect("read");
    assert_eq!(ds.rows.len(), 2);
    assert_eq!(ds.rows[1].drive, d2);
    assert_ne!(ds.rows[0].frame, ds.rows[1].frame);
    // A different size is refused with both sizes named.
    let other = CameraConfig {
        width: 320,
        height: 240,
        ..cam
    };
    let msg = DatasetWriter::open(&dir, &other)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(msg.contains("160x120") && msg.contains("320x240"), "{msg}");
    std::fs::remove_dir_all(&dir).ok();
}

fn count_rows(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("labels.csv"))
        .map(|t| t.lines().count().saturating_sub(1))
        .unwrap_or(0)
}

#[test]
fn a_killed_collection_stays_valid_and_extends() {
    let dir = tmpdir("kill");
    let bin = env!("CARGO_BIN_EXE_sim");
    let mut child = Command::new(bin)
        .args([
            "collect",
            "--frames",
            "100000",
            "--seed",
            "5",
            "--conditions",
            "highway-night-rain,city-day-sunny",
            "--out",
        ])
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn sim");
    let t0 = Instant::now();
    while count_rows(&dir) < 120 && t0.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().expect("kill"); // SIGKILL: no chance to clean up
    child.wait().expect("wait");
    let ds = Dataset::read(&dir).expect("a killed collection must read back");
    let n = ds.rows.len();
    assert!(n >= 120, "only {n} frames before the kill");
    for r in &ds.rows {
        let (w, h, _) =
            dataset::read_png(&dir.join(&r.frame), ds.layout()).expect("every listed PNG decodes");
        assert_eq!((w, h), (160, 120));
    }
    serde_json::from_str::<serde_json::Value>(
        &std::fs::read_to_string(dir.join("detections.json")).expect("coco"),
    )
    .expect("coco parses");
    let old_max = ds.rows.iter().map(|r| r.drive).max().unwrap_or(0);
    // Extend it with a normal run.
    let st = Command::new(bin)
        .args([
            "collect",
            "--frames",
            "30",
            "--seed",
            "5",
            "--conditions",
            "city-night-clear",
            "--out",
        ])
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("run sim");
    assert!(st.success());
    let ds2 = Dataset::read(&dir).expect("read extended");
    assert_eq!(ds2.rows.len(), n + 30);
    assert!(ds2.rows[n..]
        .iter()
        .all(|r| r.drive > old_max && r.time_of_day == "night"));
    assert_eq!(ds2.meta.frames as usize, n + 30);
    let coco: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("detections.json")).expect("coco"))
            .expect("json");
    assert_eq!(
        coco["images"].as_array().map(|a| a.len()),
        Some(n + 30),
        "detections.json rebuilt from the journal"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn balance_and_mirror_write_valid_datasets() {
    let dir = tmpdir("tools-src");
    let bin = env!("CARGO_BIN_EXE_sim");
    let st = Command::new(bin)
        .args([
            "collect",
            "--frames",
            "80",
            "--conditions",
            "city-day-sunny",
            "--out",
        ])
        .arg(&dir)
        .stderr(Stdio::null())
        .status()
        .expect("collect");
    assert!(st.success());
    let bal = tmpdir("tools-bal");
    let r = dataset::balance(&dir, &bal, 0.04, 0.0, 1).expect("balance");
    assert_eq!(r.total, 80);
    let kept = Dataset::read(&bal).expect("balanced reads");
    assert_eq!(kept.rows.len(), r.kept);
    assert!(kept.rows.iter().all(|row| row.steering.abs() >= 0.04));
    let mir = tmpdir("tools-mir");
    let m = dataset::mirror(&dir, &mir).expect("mirror");
    let ds = Dataset::read(&mir).expect("mirrored reads");
    assert_eq!(ds.rows.len(), 160);
    assert_eq!(m.kept, 160);
    let src = Dataset::read(&dir).expect("src");
    for (a, b) in src.rows.iter().zip(&ds.rows[80..]) {
        assert_eq!(b.steering, -a.steering);
        assert_eq!(b.drive, a.drive);
        let (w, _, pa) = dataset::read_png(&dir.join(&a.frame), src.layout()).expect("a");
        let (_, _, pb) = dataset::read_png(&mir.join(&b.frame), src.layout()).expect("b");
        assert_eq!(
            pa[0],
            pb[w as usize - 1],
            "first pixel of a row becomes the last"
        );
        let ba = src.boxes.get(&a.frame).cloned().unwrap_or_default();
        let bb = ds.boxes.get(&b.frame).cloned().unwrap_or_default();
        assert_eq!(ba.len(), bb.len());
        for (x, y) in ba.iter().zip(&bb) {
            assert_eq!(y.bbox[0], w as f32 - x.bbox[0] - x.bbox[2]);
        }
    }
    let again = dataset::balance(&dir, &bal, 0.04, 0.0, 1)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(again.contains("already holds a dataset"), "{again}");
    for d in [dir, bal, mir] {
        std::fs::remove_dir_all(&d).ok();
    }
}
