//! System tests of the supervisor: restart with exponential back-off after kill -9, clean stop
//! at --duration and on SIGTERM, pid files and per-process logs in the run directory.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use schemas::ActuatorMode;
use system_tests::*;

fn alive(pid: i32) -> bool {
    // SAFETY: kill with signal 0 only checks that the process exists.
    unsafe { libc::kill(pid, 0) == 0 }
}

fn read_pid(run: &Path, name: &str) -> Option<i32> {
    std::fs::read_to_string(run.join(format!("{name}.pid")))
        .ok()?
        .trim()
        .parse()
        .ok()
}

fn events(run: &Path) -> Vec<serde_json::Value> {
    read_log(&run.join("events.jsonl"))
}

fn supervisor(scratch: &Scratch, run: &Path, extra: &[&str]) -> Proc {
    let steer = model("pilotnet_modified.onnx");
    let brake = model("detector.onnx");
    let mut args = vec![
        "--source",
        "synthetic",
        "--output",
        "log",
        "--run-dir",
        run.to_str().expect("utf-8"),
        "--steer-model",
        steer.to_str().expect("utf-8"),
        "--brake-model",
        brake.to_str().expect("utf-8"),
        "--grace-ms",
        "3000",
    ];
    args.extend_from_slice(extra);
    spawn(scratch, "supervisor", &args)
}

const NAMES: [&str; 4] = ["actuator", "steer-proc", "brake-proc", "frame-server"];

#[test]
fn restarts_a_killed_process_with_backoff_and_stops_cleanly_on_sigterm() {
    let _serial = serial();
    let scratch = Scratch::new("supervisor-restart");
    let run = scratch.path("run");
    let mut obs = Observer::new("test-observer", false);
    let mut sup = supervisor(
        &scratch,
        &run,
        &[
            "--backoff-base-ms",
            "400",
            "--backoff-cap-ms",
            "5000",
            "--actuator-args",
            "--failsafe-brake-ms 300",
        ],
    );
    assert!(
        wait_for(Duration::from_secs(20), || NAMES
            .iter()
            .all(|n| read_pid(&run, n).is_some())),
        "pid files missing:\n{}",
        sup.log_text()
    );
    obs.wait_state(Duration::from_secs(120), |s| s.mode == ActuatorMode::Normal)
        .unwrap_or_else(|| panic!("pipeline never normal:\n{}", sup.log_text()));
    for n in NAMES {
        assert!(run.join(format!("{n}.log")).exists(), "{n}.log missing");
    }

    // Two quick kills: back-off 400 ms, then 800 ms.
    let mut delays = Vec::new();
    for round in 0..2 {
        let old = read_pid(&run, "steer-proc").expect("steer-proc pid");
        let killed_at = Instant::now();
        // SAFETY: kill(2) of the supervised steer-proc.
        unsafe {
            libc::kill(old, libc::SIGKILL);
        }
        assert!(
            wait_for(Duration::from_secs(15), || read_pid(&run, "steer-proc")
                .is_some_and(|p| p != old)),
            "steer-proc not restarted (round {round}):\n{}",
            sup.log_text()
        );
        let restarted_after = killed_at.elapsed();
        let backoff: Vec<u64> = events(&run)
            .iter()
            .filter(|e| e["event"] == "backoff" && e["process"] == "steer-proc")
            .filter_map(|e| e["delay_ms"].as_u64())
            .collect();
        assert_eq!(backoff.len(), round + 1, "{backoff:?}");
        let delay = backoff[round];
        assert!(
            restarted_after >= Duration::from_millis(delay),
            "restarted after {restarted_after:?}, before its back-off of {delay} ms"
        );
        delays.push((delay, restarted_after));
    }
    assert_eq!(delays[0].0, 400);
    assert_eq!(delays[1].0, 800, "back-off doubles after a quick failure");
    report(
        &scratch,
        &format!(
            "[supervisor] steer-proc kill -9 twice: back-off {} ms → restarted after {:.2} s, back-off {} ms → {:.2} s",
            delays[0].0,
            delays[0].1.as_secs_f64(),
            delays[1].0,
            delays[1].1.as_secs_f64()
        ),
    );
    obs.wait_state(Duration::from_secs(120), |s| s.mode == ActuatorMode::Normal)
        .unwrap_or_else(|| panic!("not normal after the restarts:\n{}", sup.log_text()));

    // SIGTERM: everything stops, keys released, exit 0.
    let pids: Vec<i32> = NAMES.iter().filter_map(|n| read_pid(&run, n)).collect();
    let t = Instant::now();
    let status = sup
        .terminate(Duration::from_secs(15))
        .expect("supervisor stops on SIGTERM");
    assert!(
        status.success(),
        "supervisor exit {status:?}:\n{}",
        sup.log_text()
    );
    report(
        &scratch,
        &format!(
            "[supervisor] SIGTERM: stopped everything in {:.2} s",
            t.elapsed().as_secs_f64()
        ),
    );
    for pid in pids {
        assert!(!alive(pid), "process {pid} survived the supervisor");
    }
    let keys = read_log(&run.join("keys.jsonl"));
    let tl = held_timeline(&keys);
    assert_eq!(
        tl.last().map(|(_, h)| h.clone()).unwrap_or_default(),
        Vec::<String>::new()
    );
    assert!(keys.iter().any(|l| l["event"] == "release_all"));
    let end = events(&run)
        .into_iter()
        .find(|e| e["event"] == "end")
        .expect("end event");
    assert_eq!(end["restarts"]["steer-proc"], 2);
}

#[test]
fn stops_by_itself_at_duration_and_refuses_bad_flags() {
    let _serial = serial();
    let scratch = Scratch::new("supervisor-duration");
    let run = scratch.path("run");
    let t = Instant::now();
    let mut sup = supervisor(&scratch, &run, &["--duration", "6"]);
    let status = sup
        .wait_exit(Duration::from_secs(150))
        .unwrap_or_else(|| panic!("supervisor did not stop at --duration:\n{}", sup.log_text()));
    let took = t.elapsed().as_secs_f64();
    let out = sup.log_text();
    assert!(status.success(), "exit {status:?}:\n{out}");
    assert!(
        took >= 6.0,
        "stopped after {took:.1} s, before --duration 6"
    );
    assert!(out.contains("dualdrive run: finished"), "{out}");
    let end = events(&run)
        .into_iter()
        .find(|e| e["event"] == "end")
        .expect("end event");
    assert_eq!(end["outcome"], "finished");
    let started: Vec<i32> = events(&run)
        .iter()
        .filter(|e| e["event"] == "start")
        .filter_map(|e| e["pid"].as_i64().map(|p| p as i32))
        .collect();
    assert_eq!(started.len(), 4, "four processes, none restarted");
    for pid in started {
        assert!(!alive(pid), "process {pid} still running");
    }
    for n in NAMES {
        assert!(!run.join(format!("{n}.pid")).exists(), "stale {n}.pid");
    }
    report(
        &scratch,
        &format!("[supervisor] --duration 6: finished in {took:.1} s (incl. model loading)"),
    );

    // Bad flags: a clear message and a non-zero exit.
    let out = Command::new(bin("supervisor"))
        .args(["--source", "synthetic", "--output", "sim", "--run-dir"])
        .arg(scratch.path("bad"))
        .current_dir(&scratch.dir)
        .stdin(Stdio::null())
        .output()
        .expect("run supervisor");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("needs --source sim"), "{err}");
}

#[test]
fn drives_the_simulator_in_lockstep_with_the_shipped_models() {
    let _serial = serial();
    let scratch = Scratch::new("supervisor-sim");
    let run = scratch.path("run");
    let steer = model("pilotnet_modified.onnx");
    let brake = model("detector.onnx");
    let drive = |run: &Path, label: &str, extra: &[&str]| {
        let mut args = vec![
            "--duration",
            "5",
            "--run-dir",
            run.to_str().expect("utf-8"),
            "--steer-model",
            steer.to_str().expect("utf-8"),
            "--brake-model",
            brake.to_str().expect("utf-8"),
        ];
        args.extend_from_slice(extra);
        spawn_as(&scratch, label, "supervisor", &args)
    };
    // The defaults: --source sim (lockstep) and --output sim; only the length is shortened.
    let mut sup = spawn(
        &scratch,
        "supervisor",
        &[
            "--duration",
            "5",
            "--run-dir",
            run.to_str().expect("utf-8"),
            "--steer-model",
            steer.to_str().expect("utf-8"),
            "--brake-model",
            brake.to_str().expect("utf-8"),
        ],
    );
    let status = sup
        .wait_exit(Duration::from_secs(150))
        .unwrap_or_else(|| panic!("the simulator run did not finish:\n{}", sup.log_text()));
    let out = sup.log_text();
    assert!(status.success(), "exit {status:?}:\n{out}");
    let fs: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("frame-server-summary.json"))
            .expect("frame-server summary"),
    )
    .expect("json");
    let s = &fs["source_summary"];
    assert_eq!(fs["source"], "sim");
    assert_eq!(s["clock"], "lockstep");
    assert!(s["world_seconds"].as_f64().unwrap_or(0.0) >= 4.99, "{s}");
    assert_eq!(
        s["ticks"].as_u64(),
        Some(150),
        "one world tick per answered frame: {s}"
    );
    assert_eq!(
        s["lockstep_timeouts"].as_u64(),
        Some(0),
        "every frame answered in time: {s}"
    );
    assert!(
        s["distance_m"].as_f64().unwrap_or(0.0) > 20.0,
        "the car moved: {s}"
    );
    let a: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("actuator-summary.json")).expect("actuator summary"),
    )
    .expect("json");
    assert!(a["steer_commands"].as_u64().unwrap_or(0) >= 150, "{a}");
    assert!(a["brake_commands"].as_u64().unwrap_or(0) >= 100, "{a}");
    assert!(run.join("strip.png").exists(), "strip of the drive");
    assert!(out.contains("autonomy"), "the printed summary: {out}");
    // Lockstep is deterministic: the same seed drives the same way, however long the models
    // took to load.
    // The second run also records the pilot's drive (on-policy data): recording must not change
    // the drive, and the dataset must hold the frames at 10 fps with the expert's labels.
    let run2 = scratch.path("run2");
    let rec = scratch.path("recorded");
    let rec_arg = format!("--record {}", rec.display());
    let mut again = drive(&run2, "supervisor-2", &["--frame-server-args", &rec_arg]);
    let status = again
        .wait_exit(Duration::from_secs(150))
        .expect("second run finishes");
    assert!(status.success(), "{}", again.log_text());
    let fs2: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run2.join("frame-server-summary.json")).expect("summary"),
    )
    .expect("json");
    assert_eq!(
        fs2["source_summary"]["distance_m"], s["distance_m"],
        "same drive twice"
    );
    assert_eq!(fs2["source_summary"]["interventions"], s["interventions"]);
    assert!(
        std::fs::read(run2.join("strip.png")).expect("strip")
            == std::fs::read(run.join("strip.png")).expect("strip"),
        "the same frames twice (strip.png differs between {} and {})",
        run.display(),
        run2.display()
    );
    let labels = std::fs::read_to_string(rec.join("labels.csv")).expect("recorded labels.csv");
    let header: Vec<&str> = labels.lines().next().expect("header").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("no column {name} in {header:?}"))
    };
    let (tick, expert, frame) = (col("tick"), col("expert_steering"), col("frame"));
    let rows: Vec<Vec<&str>> = labels
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    // 150 ticks at 30 fps, every 3rd recorded (the warm-up's still frame is not).
    assert!(
        (48..=51).contains(&rows.len()),
        "{} rows recorded:\n{labels}",
        rows.len()
    );
    for r in &rows {
        let t: u64 = r[tick].parse().expect("tick");
        assert_eq!(t % 3, 0, "every 3rd tick: {r:?}");
        let e: f32 = r[expert].parse().expect("expert_steering");
        assert!(e.is_finite() && e.abs() <= 1.0, "{r:?}");
        assert!(rec.join(r[frame]).is_file(), "frame file of {r:?}");
    }
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(rec.join("dataset.json")).expect("recorded dataset.json"),
    )
    .expect("json");
    assert_eq!(meta["frames"].as_u64(), Some(rows.len() as u64), "{meta}");
    assert_eq!(meta["width"], 160, "{meta}");
    assert!(
        meta["drives"][0]["derived"]
            .as_str()
            .is_some_and(|d| d.contains("on-policy")),
        "{meta}"
    );
    assert_eq!(
        fs2["source_summary"]["recorded_frames"].as_u64(),
        Some(rows.len() as u64)
    );
    report(
        &scratch,
        &format!(
            "[supervisor sim] 5 s lockstep drive (twice, identical): {} ticks, {:.0} m, {} interventions, autonomy {:.1}%, {} frames in {:.1} s wall",
            s["ticks"],
            s["distance_m"].as_f64().unwrap_or(0.0),
            s["interventions"],
            s["autonomy_pct"].as_f64().unwrap_or(0.0),
            fs["frames_published"],
            fs["wall_seconds"].as_f64().unwrap_or(0.0)
        ),
    );
}
