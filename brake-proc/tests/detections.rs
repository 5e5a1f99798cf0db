//! The real brake-proc binary publishes a `schemas::DetectionList` per processed frame: a
//! synthetic detector (one confident car box at the image centre) on frames published by the
//! test comes back as that box, normalised, in the lane, with the lane polygon and the frame's
//! sequence number. Runs in an iceoryx2 namespace of its own (config prefix per test process).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use schemas::{CameraIntrinsics, FrameHeader, PixelFormat, SourceKind};

struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn brake_proc_publishes_the_boxes_of_each_frame() {
    let dir = std::env::temp_dir().join(format!("brake-proc-detections-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("config")).expect("scratch dir");
    let config = dir.join("config").join("iceoryx2.toml");
    std::fs::write(
        &config,
        format!("[global]\nprefix = \"bpd{}_\"\n", std::process::id()),
    )
    .expect("iceoryx2 config");
    {
        use iceoryx2::prelude::SemanticString;
        let path = iceoryx2::prelude::FilePath::new(config.to_string_lossy().as_bytes())
            .expect("config path");
        iceoryx2::config::Config::setup_global_config_from_file(&path).expect("load config");
    }
    // Two anchors at the centre (sizes 0.3 and sqrt(0.18)); anchor 0 a confident car.
    let anchors =
        r#"{"feature_maps": [[1, 1]], "scales": [0.3, 0.6], "aspect_ratios": [[]], "clip": true}"#;
    let meta = inference::synthetic::detector_metadata(12, 16, "background,car,truck", anchors);
    let cls = [0.0, 6.0, 0.0, 5.0, 0.0, 0.0];
    let model = dir.join("detector.onnx");
    std::fs::write(
        &model,
        inference::synthetic::detector_model(&meta, 12, 16, &cls, 3, &[0.0; 8]),
    )
    .expect("model");

    let node = schemas::create_node("brake-proc-detections-test").expect("node");
    let frames = schemas::frames(&node)
        .expect("frames")
        .publisher()
        .expect("frame publisher");
    let boxes = schemas::detections(&node)
        .expect("detections")
        .subscriber()
        .expect("detections subscriber");
    let log = dir.join("brake-proc.log");
    let out = std::fs::File::create(&log).expect("log");
    let _proc = Killed(
        Command::new(env!("CARGO_BIN_EXE_brake-proc"))
            .args(["--model", model.to_str().expect("utf-8"), "--plan", "plain"])
            .args(["--second-look", "on"])
            .current_dir(&dir)
            .env("IOX2_LOG_LEVEL", "Error")
            .stdin(Stdio::null())
            .stdout(out.try_clone().expect("log"))
            .stderr(out)
            .spawn()
            .expect("start brake-proc"),
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut seq = 0u64;
    let mut got = None;
    while got.is_none() && Instant::now() < deadline {
        let now = schemas::monotonic_ns();
        let header = FrameHeader {
            source_kind: SourceKind::Synthetic,
            source_id: 0,
            format: PixelFormat::Gray8,
            width: 160,
            height: 120,
            seq,
            capture_ns: now,
            world_ns: now,
            ego_speed_mps: f32::NAN,
            ego_yaw_rate_rps: f32::NAN,
            camera: CameraIntrinsics::UNKNOWN,
        };
        frames
            .publish(&header, |px| px.fill(90))
            .expect("publish frame");
        seq += 1;
        std::thread::sleep(Duration::from_millis(50));
        while let Ok(Some(sample)) = boxes.receive() {
            got = Some(*sample);
        }
    }
    let list = got.unwrap_or_else(|| {
        panic!(
            "no DetectionList within 60 s; brake-proc log:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        )
    });
    assert_eq!(list.version, schemas::SCHEMA_VERSION);
    assert!(list.frame_seq < seq, "{list:?}");
    assert!(list.publish_ns >= list.frame_capture_ns);
    // The synthetic detector answers every input with the same centred box: once for the whole
    // frame, once for the second look (`--second-look on`), whose window
    // (0.1875, 0.2)-(0.8125, 0.825) maps it to (0.406, 0.419)-(0.594, 0.606) of the frame.
    assert_eq!(list.count, 2, "{list:?}");
    let mut boxes = list.boxes().to_vec();
    boxes.sort_by(|a, b| a.x0.total_cmp(&b.x0));
    for (b, want) in boxes.iter().zip([
        [0.35, 0.35, 0.65, 0.65],
        [0.40625, 0.41875, 0.59375, 0.60625],
    ]) {
        for (got, want) in [b.x0, b.y0, b.x1, b.y1].into_iter().zip(want) {
            assert!((got - want).abs() < 1e-3, "{b:?}");
        }
        assert_eq!((b.class, b.in_lane), (1, 1));
        assert!(b.score > 0.99);
    }
    // The default lane, straight (these frames carry no yaw rate): up the left edge from
    // the bottom left corner, down the right edge to the bottom right corner.
    let want = schemas::trapezoid_outline([0.1, 1.0], [0.45, 0.45], [0.55, 0.45], [0.9, 1.0]);
    for (got, want) in list.lane_polygon.iter().zip(want) {
        assert!(
            (got[0] - want[0]).abs() < 1e-5 && (got[1] - want[1]).abs() < 1e-5,
            "{:?}",
            list.lane_polygon
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
