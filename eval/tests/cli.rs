//! Runs the real `eval` binary (and through it the supervisor and the four processes, release
//! builds) on one short session, and checks what it writes.

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("eval-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn eval() -> Command {
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_eval"));
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    assert!(
        dir.join("supervisor").is_file(),
        "{} is missing: build the binaries first (`cargo build --release --workspace --bins`, scripts/test does)",
        dir.join("supervisor").display()
    );
    let mut c = Command::new(exe);
    c.current_dir(workspace());
    c
}

#[test]
fn one_short_session_writes_table_csv_and_plots() {
    let out = scratch("one");
    let o = eval()
        .args([
            "--conditions",
            "highway-day-sunny",
            "--models",
            "models/pilotnet_modified.onnx",
            "--minutes",
            "0.25",
            "--no-scenarios",
            "--no-progress",
            "--out",
        ])
        .arg(&out)
        .output()
        .expect("run eval");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "eval failed:\n{stdout}\n{stderr}");
    let table = std::fs::read_to_string(out.join("table4.md")).expect("table4.md");
    println!("{table}");
    assert!(table.contains("| Highway | Day | Sunny |"), "{table}");
    let csv = std::fs::read_to_string(out.join("sessions.csv")).expect("sessions.csv");
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 2, "{csv}");
    let header: Vec<&str> = lines[0].split(',').collect();
    let row: Vec<&str> = lines[1].split(',').collect();
    let col = |name: &str| {
        row[header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("no column {name}"))]
    };
    let world: f64 = col("world_seconds").parse().expect("world_seconds");
    assert!((world - 15.0).abs() < 0.5, "{csv}");
    let distance: f64 = col("distance_m").parse().expect("distance");
    assert!(distance > 50.0, "the car drove: {csv}");
    for png in ["autonomy.png", "offsets.png"] {
        let img = image::open(out.join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert!(img.width() > 100 && img.height() > 100);
    }
    let trace = out
        .join("sessions")
        .join("pilotnet_modified-highway-day-sunny-geometric")
        .join("trace.csv");
    let ticks = std::fs::read_to_string(&trace)
        .expect("trace")
        .lines()
        .count();
    assert!(
        (440..=460).contains(&ticks),
        "{ticks} trace rows for 15 s at 30 Hz"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_missing_model_or_a_bad_condition_is_named_before_anything_runs() {
    let out = scratch("bad");
    let o = eval()
        .args(["--models", "models/nope.onnx", "--out"])
        .arg(&out)
        .output()
        .expect("run eval");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        stderr.contains("models/nope.onnx") && stderr.contains("does not exist"),
        "{stderr}"
    );
    let o = eval()
        .args(["--conditions", "highway-day-fog", "--out"])
        .arg(&out)
        .output()
        .expect("run eval");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("highway-day-fog"), "{stderr}");
    let _ = std::fs::remove_dir_all(&out);
}
