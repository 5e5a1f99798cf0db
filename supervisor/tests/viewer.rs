//! The viewer joins a run only where a display exists (`--viewer auto`) or when asked
//! (`--viewer on`), and a viewer that fails never ends or restarts the drive. Runs the real
//! release binaries (the supervisor, frame-server, actuator, viewer) with synthetic frames under
//! a private Xvfb and a private iceoryx2 prefix; skips (prints SKIP, passes) where a binary or
//! Xvfb is missing.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use screen_capture::xvfb::Xvfb;

fn skip(test: &str, why: &str) {
    let _ = writeln!(std::io::stderr(), "SKIP {test}: {why}");
}

fn missing_binaries(bin_dir: &Path) -> Option<String> {
    ["frame-server", "actuator", "viewer"]
        .iter()
        .find(|b| !bin_dir.join(b).exists())
        .map(|b| {
            format!("no {b} next to the supervisor (cargo build --release --workspace --bins)")
        })
}

/// Runs a short synthetic drive (frame-server + actuator, keys to a log) with `extra` flags and
/// `display` as $DISPLAY; returns the exit success, the processes started and the logs.
fn run(name: &str, display: Option<&str>, extra: &[&str]) -> (bool, Vec<String>, String) {
    let supervisor = PathBuf::from(env!("CARGO_BIN_EXE_supervisor"));
    let dir = std::env::temp_dir().join(format!("sup-viewer-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("config")).expect("scratch");
    std::fs::write(
        dir.join("config").join("iceoryx2.toml"),
        format!("[global]\nprefix = \"svw{}{name}_\"\n", std::process::id()),
    )
    .expect("iceoryx2 config");
    let run = dir.join("run");
    let mut cmd = Command::new(&supervisor);
    cmd.args(["--source", "synthetic", "--output", "log", "--fps", "20"])
        .args(["--only", "frame-server", "--only", "actuator"])
        .args(["--duration", "3", "--quiet", "--run-dir"])
        .arg(&run)
        .args(extra)
        .current_dir(&dir)
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .env("IOX2_LOG_LEVEL", "Error")
        .stdin(Stdio::null());
    if let Some(d) = display {
        cmd.env("DISPLAY", d);
    }
    let out = cmd.output().expect("run the supervisor");
    let events = std::fs::read_to_string(run.join("events.jsonl")).unwrap_or_default();
    let started = events
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["event"] == "start")
        .filter_map(|v| v["process"].as_str().map(str::to_string))
        .collect();
    let logs = format!(
        "supervisor stderr:\n{}\nevents:\n{events}\nviewer.log:\n{}",
        String::from_utf8_lossy(&out.stderr),
        std::fs::read_to_string(run.join("viewer.log")).unwrap_or_default()
    );
    let _ = std::fs::remove_dir_all(&dir);
    (out.status.success(), started, logs)
}

#[test]
fn the_viewer_joins_only_where_a_display_exists_and_never_ends_the_drive() {
    const TEST: &str = "the_viewer_joins_only_where_a_display_exists_and_never_ends_the_drive";
    let supervisor = PathBuf::from(env!("CARGO_BIN_EXE_supervisor"));
    let Some(bin_dir) = supervisor.parent() else {
        return skip(TEST, "the supervisor binary has no directory");
    };
    if let Some(why) = missing_binaries(bin_dir) {
        return skip(TEST, &why);
    }

    // No display: auto leaves the viewer out.
    let (ok, started, logs) = run("nodisplay", None, &[]);
    assert!(ok, "the drive failed without a display; {logs}");
    assert!(started.iter().any(|p| p == "frame-server"), "{logs}");
    assert!(!started.iter().any(|p| p == "viewer"), "{logs}");

    // --viewer on with a display that does not exist: the viewer fails, the drive does not.
    let (ok, started, logs) = run("baddisplay", Some(":4242"), &["--viewer", "on"]);
    assert!(ok, "a failed viewer ended the drive; {logs}");
    assert_eq!(
        started.iter().filter(|p| *p == "viewer").count(),
        1,
        "the viewer must be started once and never restarted; {logs}"
    );

    let Some(xvfb) = Xvfb::start_or_skip(TEST) else {
        return;
    };
    // A display: auto starts the viewer next to the drive.
    let (ok, started, logs) = run("display", Some(xvfb.display()), &[]);
    assert!(ok, "the drive with the viewer failed; {logs}");
    assert!(started.iter().any(|p| p == "viewer"), "{logs}");
}
