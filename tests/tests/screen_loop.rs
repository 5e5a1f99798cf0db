//! The paper's loop with real OS input and output, under a private Xvfb:
//!
//! ```text
//! sim window → frame-server --source screen (MIT-SHM) → steer-proc + brake-proc
//!            → actuator --output keyboard (XTest) → key events → sim window
//! ```
//!
//! Phase 1 drives highway-day-sunny (speed limit 20 m/s) for 60 s of world time on the wall clock (the world waits
//! for the first key, so model loading is not counted) with the shipped models and asserts
//! autonomy >= 95% from the sim window's own statistics and that real key presses arrived.
//! Phase 2 kills steer-proc with SIGKILL mid-drive and asserts, from the X server's key state
//! (QueryKeymap) and the actuator's key log, that within the actuator deadline (+ one control
//! period + scheduling slack) no steering or throttle key (W/A/S/D) is held any more; space is
//! the failsafe brake, which must be released after --failsafe-brake-ms.
//!
//! Skips (prints SKIP) only where Xvfb cannot be started. The release binaries must be built:
//! `cargo build --release -p sim -p supervisor -p frame-server -p steer-proc -p brake-proc -p actuator`.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use screen_capture::xvfb::{focus_window, KeyProbe, Xvfb};
use system_tests::*;

const TITLE: &str = "dualdrive screen loop test";
const DRIVE_S: f64 = 60.0;
const DEADLINE_MS: u64 = 150;
const CONTROL_PERIOD_MS: u64 = 50;
const FAILSAFE_BRAKE_MS: u64 = 800;
/// Scheduling slack on a loaded 2-core machine (as in pipeline.rs).
const SLACK_MS: u64 = 250;
/// Keysyms of w, a, s, d, space.
const KEYSYMS: [u32; 5] = [0x77, 0x61, 0x73, 0x64, 0x20];
const NAMES: [&str; 5] = ["w", "a", "s", "d", "space"];

fn say(msg: &str) {
    let _ = writeln!(std::io::stderr(), "screen_loop: {msg}");
}

fn read_json(path: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// Starts a release binary in the scratch dir on X display `display`.
fn spawn_on(scratch: &Scratch, display: &str, name: &str, args: &[&str]) -> Proc {
    let log = scratch.path(&format!("{name}.log"));
    let out = std::fs::File::create(&log).expect("log file");
    let err = out.try_clone().expect("log handle");
    let child = Command::new(bin(name))
        .args(args)
        .current_dir(&scratch.dir)
        .env("DISPLAY", display)
        .env("IOX2_LOG_LEVEL", "Error")
        .env(
            "RUST_LOG",
            std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()),
        )
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
    Proc {
        name: name.to_string(),
        child,
        log,
    }
}

#[test]
fn sim_window_is_driven_through_screen_capture_and_os_keys() {
    const TEST: &str = "sim_window_is_driven_through_screen_capture_and_os_keys";
    let _serial = serial();
    let Some(xvfb) = Xvfb::start_or_skip(TEST) else {
        return;
    };
    let d = xvfb.display().to_string();
    let t_test = Instant::now();
    let scratch = Scratch::new("screen_loop");
    let summary = scratch.path("sim-window.json");
    let run = scratch.path("run");

    // The "game": 160x120 gray camera shown 4x (640x480), world held until the first key.
    let mut sim = spawn_on(
        &scratch,
        &d,
        "sim",
        &[
            "window",
            "--scene",
            "highway-day-sunny",
            "--seed",
            "1",
            // The screen gives no speedometer, so the actuator's W is a fixed duty and the
            // game's limiter sets the speed: 20 m/s (72 km/h). At the highway default of 27 m/s
            // the realtime loop loses the lane about every second run in the first right-hand
            // curve (the model under-steers there and the loop has ~50 ms more latency than
            // lockstep); see the report in the README section on `sim window`.
            "--speed-limit",
            "20",
            "--title",
            TITLE,
            "--start-on-key",
            "--exit-after",
            "120",
            "--checkpoint-s",
            "5",
            "--summary",
            summary.to_str().expect("utf-8 path"),
            "--trace",
            scratch
                .path("sim-window-trace.csv")
                .to_str()
                .expect("utf-8 path"),
        ],
    );
    let mut focused = None;
    assert!(
        wait_for(Duration::from_secs(15), || {
            focused = focus_window(&d, TITLE).ok();
            focused.is_some()
        }),
        "the sim window never appeared; sim log:\n{}",
        sim.log_text()
    );

    let steer_model = model("pilotnet_modified.onnx");
    let brake_model = model("detector.onnx");
    let mut sup = spawn_on(
        &scratch,
        &d,
        "supervisor",
        &[
            "--source",
            "screen",
            "--window",
            TITLE,
            "--output",
            "keyboard",
            "--viewer",
            "off",
            "--quiet",
            "--steer-model",
            steer_model.to_str().expect("utf-8 path"),
            "--brake-model",
            brake_model.to_str().expect("utf-8 path"),
            "--deadline-ms",
            &DEADLINE_MS.to_string(),
            "--actuator-args",
            &format!("--failsafe-brake-ms {FAILSAFE_BRAKE_MS}"),
            // Phase 2 watches the keys after steer-proc's death: restart it only afterwards.
            "--backoff-base-ms",
            "6000",
            "--run-dir",
            run.to_str().expect("utf-8 path"),
        ],
    );
    let logs = |sim: &Proc, sup: &Proc| {
        let mut s = format!(
            "sim window:\n{}\nsupervisor:\n{}",
            sim.log_text(),
            sup.log_text()
        );
        for p in ["frame-server", "steer-proc", "brake-proc", "actuator"] {
            let text = std::fs::read_to_string(run.join(format!("{p}.log"))).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(15).collect();
            s += &format!("\n{p} (last lines):\n");
            for l in tail.into_iter().rev() {
                s += l;
                s += "\n";
            }
        }
        s
    };

    // Phase 1: the world starts with the first key the actuator sends.
    assert!(
        wait_for(Duration::from_secs(60), || sim
            .log_text()
            .contains("first key press")),
        "no key press reached the sim window; {}",
        logs(&sim, &sup)
    );
    let t_start = Instant::now();
    say(&format!(
        "world started {:.1} s after the test began (model loading)",
        t_test.elapsed().as_secs_f64()
    ));
    let mut at_60 = None;
    let ok = wait_for(Duration::from_secs_f64(DRIVE_S + 20.0), || {
        let Some(v) = read_json(&summary) else {
            return false;
        };
        at_60 = v["checkpoints"]
            .as_array()
            .and_then(|c| {
                c.iter()
                    .find(|c| c["world_s"].as_f64().unwrap_or(0.0) >= DRIVE_S - 1e-6)
            })
            .cloned();
        at_60.is_some()
    });
    assert!(
        ok,
        "no checkpoint at {DRIVE_S} s of world time after {:.0} s; {}",
        t_start.elapsed().as_secs_f64(),
        logs(&sim, &sup)
    );
    let c = at_60.expect("checkpoint");
    let full = read_json(&summary).expect("summary");
    say(&format!(
        "{DRIVE_S} s driven in {:.1} s of wall clock: {c}",
        t_start.elapsed().as_secs_f64()
    ));
    say(&format!(
        "key presses so far {}, late ticks {}, dropped ticks {}, frames shown {}",
        full["key_presses"], full["late_ticks"], full["dropped_ticks"], full["frames_shown"]
    ));
    let fs_log = std::fs::read_to_string(run.join("frame-server.log")).unwrap_or_default();
    if let Some(l) = fs_log.lines().rev().find(|l| l.contains("unconsumed")) {
        say(&format!("frame-server: {l}"));
    }
    let autonomy = c["autonomy_pct"].as_f64().unwrap_or(0.0);
    let presses = c["key_presses_total"].as_u64().unwrap_or(0);
    assert!(presses > 0, "no key presses seen by the sim window: {full}");
    for k in ["w", "a", "d"] {
        assert!(
            full["key_presses"][k].as_u64().unwrap_or(0) > 0,
            "key {k} never pressed: {full}"
        );
    }
    assert!(
        autonomy >= 95.0,
        "autonomy {autonomy:.1}% < 95% over {DRIVE_S} s: {c}; {}",
        logs(&sim, &sup)
    );

    // Phase 2: kill -9 steer-proc mid-drive; the actuator must let go of W/A/S/D in time.
    let probe = KeyProbe::connect(&d).expect("key probe");
    let steer_pid: i32 = std::fs::read_to_string(run.join("steer-proc.pid"))
        .expect("steer-proc.pid")
        .trim()
        .parse()
        .expect("pid");
    let kill_ns = schemas::monotonic_ns();
    // SAFETY: kill(2) on the steer-proc that the supervisor started for this test.
    unsafe { libc::kill(steer_pid, libc::SIGKILL) };
    let watch = Duration::from_millis(FAILSAFE_BRAKE_MS + DEADLINE_MS + 1200);
    let t_kill = Instant::now();
    let mut last_down_ms = [None::<f64>; 5];
    let mut first_down_ms = [None::<f64>; 5];
    let mut samples = 0u32;
    while t_kill.elapsed() < watch {
        let down = probe.down(&KEYSYMS).expect("query keymap");
        let ms = t_kill.elapsed().as_secs_f64() * 1e3;
        for (k, &dn) in down.iter().enumerate() {
            if dn {
                last_down_ms[k] = Some(ms);
                first_down_ms[k].get_or_insert(ms);
            }
        }
        samples += 1;
        std::thread::sleep(Duration::from_millis(2));
    }
    let limit_ms = (DEADLINE_MS + CONTROL_PERIOD_MS + SLACK_MS) as f64;
    say(&format!(
        "after kill -9 of steer-proc ({samples} keymap samples): last down (ms) {:?}, space first down {:?}",
        NAMES.iter().zip(last_down_ms).collect::<Vec<_>>(),
        first_down_ms[4]
    ));
    for k in 0..4 {
        if let Some(ms) = last_down_ms[k] {
            assert!(
                ms <= limit_ms,
                "{} still held {ms:.0} ms after steer-proc was killed (limit {limit_ms} ms: deadline {DEADLINE_MS} + period {CONTROL_PERIOD_MS} + slack {SLACK_MS})",
                NAMES[k]
            );
        }
    }
    let brake_end = (FAILSAFE_BRAKE_MS + DEADLINE_MS + CONTROL_PERIOD_MS + SLACK_MS) as f64;
    assert!(
        first_down_ms[4].is_some(),
        "the failsafe never pressed space (brake)"
    );
    assert!(
        last_down_ms[4].is_some_and(|ms| ms <= brake_end),
        "space (failsafe brake) still held {:?} ms after the kill (limit {brake_end} ms)",
        last_down_ms[4]
    );
    let now = probe.down(&KEYSYMS).expect("query keymap");
    assert_eq!(now, [false; 5], "keys held at the end of phase 2");

    // The actuator's key log agrees: failsafe within the deadline, W/A/S/D released.
    let key_log = std::fs::read_to_string(run.join("keys.jsonl")).unwrap_or_default();
    let mut failsafe_ms = None;
    let mut held_after = String::new();
    for line in key_log.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let t = v["t_ns"].as_u64().unwrap_or(0);
        if t < kill_ns {
            continue;
        }
        let ms = (t - kill_ns) as f64 / 1e6;
        if v["event"] == "mode" && v["to"] == "failsafe" && failsafe_ms.is_none() {
            failsafe_ms = Some(ms);
        }
        if v["event"] == "key" && ms <= limit_ms + 50.0 {
            held_after = v["held"].as_str().unwrap_or("").to_string();
        }
    }
    say(&format!(
        "key log: failsafe {failsafe_ms:?} ms after the kill; held at {limit_ms} ms: {held_after:?}"
    ));
    assert!(
        failsafe_ms.is_some_and(|ms| ms <= limit_ms),
        "the actuator log shows no failsafe within {limit_ms} ms of the kill: {failsafe_ms:?}"
    );
    for k in ["w", "a", "s", "d"] {
        assert!(
            !held_after
                .split(['+', ' ', ','])
                .any(|n| n.eq_ignore_ascii_case(k)),
            "key log still holds {k}: {held_after:?}"
        );
    }

    // Stop: the supervisor first (releases keys), then the window writes its final summary.
    let _ = sup.terminate(Duration::from_secs(10));
    let status = sim.terminate(Duration::from_secs(5));
    assert!(
        status.is_some_and(|s| s.success()),
        "sim window did not exit cleanly on SIGTERM: {status:?}; {}",
        sim.log_text()
    );
    let end = read_json(&summary).expect("final summary");
    assert_eq!(end["exit"], "signal", "{end}");
    say(&format!(
        "final: {:.1} s world, {:.0} m, {} interventions, {} collisions, autonomy {:.1}%, key presses {}; test took {:.0} s",
        end["world_s"].as_f64().unwrap_or(0.0),
        end["distance_m"].as_f64().unwrap_or(0.0),
        end["interventions"],
        end["collisions"],
        end["autonomy_pct"].as_f64().unwrap_or(0.0),
        end["key_presses"],
        t_test.elapsed().as_secs_f64()
    ));
    drop(xvfb);
}
