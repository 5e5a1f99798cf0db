//! Smoke test: the bench binary runs a few iterations (no onnxruntime, no processes, no
//! ipc-bench) and writes both reports.

use std::process::Command;

#[test]
fn bench_writes_markdown_and_csv() {
    let out = std::env::temp_dir().join(format!("dualdrive-bench-smoke-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let status = Command::new(env!("CARGO_BIN_EXE_bench"))
        .args([
            "--iterations",
            "5",
            "--skip-ort",
            "--skip-rss",
            "--skip-ipc",
            "--out",
        ])
        .arg(&out)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .status()
        .expect("run the bench binary");
    assert!(status.success(), "bench failed: {status}");
    let md = std::fs::read_to_string(out.join("table3.md")).expect("table3.md");
    let csv = std::fs::read_to_string(out.join("table3.csv")).expect("table3.csv");
    assert!(md.contains("modified PilotNet"), "{md}");
    assert!(md.contains("(paper)"), "{md}");
    assert_eq!(csv.lines().count(), 4, "{csv}");
    assert!(csv.starts_with("model,"), "{csv}");
    let _ = std::fs::remove_dir_all(&out);
}
