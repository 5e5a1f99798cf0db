//! Issue test (5) for steer-proc: missing, empty, truncated, random-bytes and wrong-shape ONNX
//! files make the real binary exit non-zero within seconds, with stderr naming the file and the
//! problem.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_steer-proc");

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

/// A scratch directory removed when dropped.
struct TempDir(PathBuf);

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn temp_dir(test: &str) -> TempDir {
    let dir = std::env::temp_dir().join(format!("steer-proc-{test}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    TempDir(dir)
}

/// Runs steer-proc on `model`; returns (exit code, stderr). Fails when it runs past 20 s.
fn run_with(model: &Path) -> (i32, String) {
    let mut child = Command::new(BIN)
        .arg("--model")
        .arg(model)
        .env("RUST_LOG", "warn")
        .env("IOX2_LOG_LEVEL", "Error")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start steer-proc");
    let started = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait") {
            let mut stderr = String::new();
            use std::io::Read;
            child
                .stderr
                .take()
                .expect("stderr")
                .read_to_string(&mut stderr)
                .expect("read stderr");
            return (status.code().unwrap_or(-1), stderr);
        }
        if started.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
            panic!(
                "steer-proc still running after 20 s with model {}",
                model.display()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn assert_refused(model: &Path, problem: &str) {
    let (code, stderr) = run_with(model);
    assert_ne!(code, 0, "steer-proc accepted {}: {stderr}", model.display());
    let name = model.file_name().unwrap().to_string_lossy();
    assert!(
        stderr.contains(&*name),
        "stderr does not name {name}: {stderr}"
    );
    assert!(
        stderr.to_lowercase().contains(problem),
        "stderr does not say {problem:?}: {stderr}"
    );
    println!("{name}: exit {code}: {}", stderr.trim());
}

#[test]
fn missing_file() {
    assert_refused(&temp_dir("missing").join("no-such-model.onnx"), "not found");
}

#[test]
fn empty_file() {
    let dir = temp_dir("empty");
    let path = dir.join("empty.onnx");
    std::fs::write(&path, b"").unwrap();
    assert_refused(&path, "empty");
}

#[test]
fn truncated_file() {
    let bytes = std::fs::read(models().join("pilotnet_modified.onnx")).expect("shipped model");
    let dir = temp_dir("truncated");
    for (i, cut) in [bytes.len() / 2, bytes.len() - 100, 200]
        .into_iter()
        .enumerate()
    {
        let path = dir.join(format!("truncated-{i}.onnx"));
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let (code, stderr) = run_with(&path);
        assert_ne!(code, 0, "accepted a truncated model: {stderr}");
        assert!(stderr.contains(&format!("truncated-{i}.onnx")), "{stderr}");
        println!("cut at {cut}: {}", stderr.trim());
    }
}

#[test]
fn random_bytes() {
    let mut x = 0x9e37_79b9u32;
    let bytes: Vec<u8> = (0..100_000)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x >> 7) as u8
        })
        .collect();
    let dir = temp_dir("random");
    let path = dir.join("random.onnx");
    std::fs::write(&path, bytes).unwrap();
    assert_refused(&path, "onnx");
}

#[test]
fn detector_is_the_wrong_shape() {
    assert_refused(&models().join("detector.onnx"), "output");
}

#[test]
fn shipped_models_are_accepted() {
    for name in ["pilotnet.onnx", "pilotnet_modified.onnx"] {
        let out = Command::new(BIN)
            .arg("--model")
            .arg(models().join(name))
            .args(["--bench", "3"])
            .env("RUST_LOG", "warn")
            .output()
            .expect("run steer-proc");
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(String::from_utf8_lossy(&out.stdout).contains("p99"));
    }
}

#[test]
fn input_shape_disagreeing_with_metadata() {
    let meta = inference::synthetic::steering_metadata("tiny", 120, 160);
    let bytes = inference::synthetic::steering_model(&meta, [1, 1, 66, 200], 1, 1.0, 0.0);
    let dir = temp_dir("input-shape");
    let path = dir.join("input-shape.onnx");
    std::fs::write(&path, bytes).unwrap();
    assert_refused(&path, "shape");
}

#[test]
fn output_shape_wrong() {
    let meta = inference::synthetic::steering_metadata("tiny", 120, 160);
    let bytes = inference::synthetic::steering_model(&meta, [1, 1, 120, 160], 2, 1.0, 0.0);
    let dir = temp_dir("output-shape");
    let path = dir.join("output-shape.onnx");
    std::fs::write(&path, bytes).unwrap();
    assert_refused(&path, "shape");
}
