//! System tests of the running pipeline (real release binaries, synthetic frames):
//! (1) accounting at 30 fps, (2) steer-proc killed → failsafe, (3) brake-proc killed → degraded,
//! (4) frame-server killed → failsafe, (6) no key stays held, plus the actuator's exit paths.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use schemas::{keys, ActuatorMode};
use system_tests::*;

const DEADLINE_MS: u64 = 150;
const FAILSAFE_BRAKE_MS: u64 = 800;
/// Slack for a loaded 2-core machine on top of the deadline (wake-ups, scheduling).
const SLACK_MS: u64 = 250;
const MODEL_LOAD: Duration = Duration::from_secs(120);

struct Pipeline {
    scratch: Scratch,
    obs: Observer,
    actuator: Proc,
    steer: Proc,
    brake: Proc,
    fs: Option<Proc>,
    key_log: PathBuf,
}

fn steer_args() -> Vec<String> {
    vec![
        "--model".into(),
        model("pilotnet_modified.onnx").display().to_string(),
    ]
}

fn brake_args() -> Vec<String> {
    vec![
        "--model".into(),
        model("detector.onnx").display().to_string(),
    ]
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn start_models(scratch: &Scratch, which: &str) -> Proc {
    match which {
        "steer-proc" => spawn(scratch, "steer-proc", &strs(&steer_args())),
        _ => spawn(scratch, "brake-proc", &strs(&brake_args())),
    }
}

fn start_frames(scratch: &Scratch, extra: &[&str]) -> Proc {
    let mut args = vec!["--source", "synthetic", "--fps", "30"];
    args.extend_from_slice(extra);
    spawn(scratch, "frame-server", &args)
}

/// Actuator + both models, warmed up, then (unless `fs_extra` is None) the frame-server;
/// returns once the actuator is normal.
fn start(test: &str, fs_extra: Option<&[&str]>) -> Pipeline {
    let scratch = Scratch::new(test);
    let key_log = scratch.path("keys.jsonl");
    let mut obs = Observer::new("test-observer", true);
    let summary = scratch.path("actuator-summary.json");
    let actuator = spawn(
        &scratch,
        "actuator",
        &[
            "--output",
            "log",
            "--log-file",
            key_log.to_str().expect("utf-8 path"),
            "--summary",
            summary.to_str().expect("utf-8 path"),
            "--deadline-ms",
            &DEADLINE_MS.to_string(),
            "--failsafe-brake-ms",
            &FAILSAFE_BRAKE_MS.to_string(),
        ],
    );
    let steer = start_models(&scratch, "steer-proc");
    let brake = start_models(&scratch, "brake-proc");
    let warm = warm_up_models(&mut obs, MODEL_LOAD);
    report(
        &scratch,
        &format!("[{test}] models answered after {:.1} s", warm.as_secs_f64()),
    );
    let fs = fs_extra.map(|extra| start_frames(&scratch, extra));
    if fs.is_some() {
        let normal = obs.wait_state(Duration::from_secs(30), |s| s.mode == ActuatorMode::Normal);
        assert!(
            normal.is_some(),
            "actuator never reached normal; last state {:?}\nactuator log:\n{}",
            obs.last_state(),
            actuator.log_text()
        );
    }
    Pipeline {
        scratch,
        obs,
        actuator,
        steer,
        brake,
        fs,
        key_log,
    }
}

impl Pipeline {
    /// Stops the actuator with SIGTERM and checks its last word: every key released.
    fn stop_actuator(&mut self) -> serde_json::Value {
        let status = self
            .actuator
            .terminate(Duration::from_secs(10))
            .expect("actuator exits on SIGTERM");
        assert!(
            status.success(),
            "actuator exit {status:?}:\n{}",
            self.actuator.log_text()
        );
        let log = read_log(&self.key_log);
        let tl = held_timeline(&log);
        assert_eq!(
            tl.last().map(|(_, h)| h.clone()).unwrap_or_default(),
            Vec::<String>::new(),
            "keys still held at exit"
        );
        let release = log
            .iter()
            .rev()
            .find(|l| l["event"] == "release_all")
            .expect("release_all");
        assert_eq!(release["why"], "signal (SIGINT/SIGTERM)");
        let text = std::fs::read_to_string(self.scratch.path("actuator-summary.json"))
            .expect("actuator summary");
        serde_json::from_str(&text).expect("summary json")
    }
}

const DRIVE_KEYS: u32 = keys::W | keys::A | keys::D | keys::S;

/// (2)/(4)/(6): after `t_fail`, failsafe brakes with space only, then releases everything.
/// `t_fail` is when the test saw the actuator's first failsafe state.
fn check_failsafe_keys(p: &mut Pipeline, t_fail: u64, who: &str) {
    let brake_end = t_fail + FAILSAFE_BRAKE_MS * 1_000_000;
    // Watch until well past the braking time.
    let wait_ms = FAILSAFE_BRAKE_MS + 2 * SLACK_MS + 200;
    p.obs.watch(Duration::from_millis(wait_ms));
    let after: Vec<_> = p.obs.states.iter().filter(|s| s.rx_ns >= t_fail).collect();
    assert!(!after.is_empty(), "no actuator state after {who} died");
    for s in &after {
        assert_eq!(
            s.state.mode,
            ActuatorMode::Failsafe,
            "left failsafe while {who} is dead"
        );
        assert_eq!(
            s.state.keys_held & DRIVE_KEYS,
            0,
            "steering/throttle key held in failsafe: {}",
            keys::names(s.state.keys_held)
        );
    }
    let braking = after
        .iter()
        .filter(|s| s.rx_ns < brake_end.saturating_sub(100_000_000))
        .all(|s| s.state.keys_held & keys::SPACE != 0);
    assert!(
        braking,
        "failsafe must brake (space) while the speed is unknown"
    );
    // The key log agrees: space only, then nothing, and nothing stays held.
    let log = read_log(&p.key_log);
    let tl = held_timeline(&log);
    let end = schemas::monotonic_ns();
    let mid = held_at(&tl, t_fail + 50_000_000);
    assert_eq!(
        mid,
        vec!["space".to_string()],
        "keys 50 ms into failsafe ({who} dead)"
    );
    let settled = brake_end + SLACK_MS * 1_000_000;
    for key in ["W", "A", "S", "D", "space"] {
        let held = longest_hold(&tl, key, settled, end);
        assert_eq!(
            held,
            0,
            "{key} still held {} ms after the failsafe braking ended",
            held / 1_000_000
        );
    }
    report(
        &p.scratch,
        &format!(
            "[{who} dead] failsafe: space held then every key released; {} states checked",
            after.len()
        ),
    );
}

fn mode_latency_ms(t_event: u64, t_seen: u64) -> f64 {
    t_seen.saturating_sub(t_event) as f64 / 1e6
}

#[test]
fn accounting_at_30_fps_for_10_s() {
    let _serial = serial();
    // The frame-server is started after the models are warm and the counters are snapshot.
    let mut p = start("accounting", None);
    p.obs.watch(Duration::from_millis(400));
    let before = *p.obs.last_state().expect("a state");
    let steer0 = p.obs.steer.len();
    let brake0 = p.obs.brake.len();
    let fs_summary = p.scratch.path("frame-server-summary.json");
    let t0 = Instant::now();
    let mut fs = start_frames(
        &p.scratch,
        &[
            "--frames",
            "300",
            "--summary",
            fs_summary.to_str().expect("utf-8"),
        ],
    );
    let status = loop {
        p.obs.poll();
        if let Ok(Some(status)) = fs.child.try_wait() {
            break status;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(40),
            "frame-server did not finish 300 frames"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let run_s = t0.elapsed().as_secs_f64();
    assert!(status.success(), "frame-server failed:\n{}", fs.log_text());
    p.obs.watch(Duration::from_millis(800));
    let after = *p.obs.last_state().expect("a state");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&fs_summary).expect("fs summary"))
            .expect("json");
    let published = summary["frames_published"]
        .as_u64()
        .expect("frames_published");
    assert_eq!(published, 300);

    // Commands answering this run's frames (seq 0..300 with a capture time after the snapshot).
    let steer: Vec<_> = p.obs.steer[steer0..].iter().map(|(_, c)| *c).collect();
    let brake: Vec<_> = p.obs.brake[brake0..].iter().map(|(_, c)| *c).collect();
    let mut steer_seqs: Vec<u64> = steer
        .iter()
        .map(|c| c.frame_seq)
        .filter(|s| *s < 300)
        .collect();
    let mut brake_seqs: Vec<u64> = brake
        .iter()
        .map(|c| c.frame_seq)
        .filter(|s| *s < 300)
        .collect();
    steer_seqs.sort_unstable();
    steer_seqs.dedup();
    brake_seqs.sort_unstable();
    brake_seqs.dedup();
    let steer_skipped: u64 = steer.iter().map(|c| c.frames_skipped).sum();
    let brake_skipped: u64 = brake.iter().map(|c| c.frames_skipped).sum();
    let d_frames = after.frames_seen - before.frames_seen;
    let d_steer = after.steer_commands - before.steer_commands;
    let d_brake = after.brake_commands - before.brake_commands;
    let a = p.stop_actuator();
    let lat = &a["latency_capture_to_key_us"];
    report(
        &p.scratch,
        &format!(
            "[accounting] {published} frames in {run_s:.1} s; steer commands for {} frames ({} skipped), \
             brake commands for {} frames ({} skipped); actuator saw {d_frames} frames (missed {}), \
             {d_steer} steer and {d_brake} brake commands; frame→key p50 {} µs p99 {} µs",
            steer_seqs.len(),
            steer_skipped,
            brake_seqs.len(),
            brake_skipped,
            a["frames_missed"],
            lat["p50"],
            lat["p99"],
        ),
    );
    // Every frame reached the actuator.
    assert_eq!(
        d_frames + a["frames_missed"].as_u64().unwrap_or(0),
        300,
        "actuator frame accounting"
    );
    assert!(
        d_frames >= 297,
        "actuator saw only {d_frames} of 300 frames"
    );
    // Every command the models published reached the actuator.
    assert_eq!(
        d_steer,
        steer.len() as u64,
        "steer commands published vs seen by the actuator"
    );
    assert_eq!(
        d_brake,
        brake.len() as u64,
        "brake commands published vs seen by the actuator"
    );
    // Every frame got a steering and a brake command (a frame skipped under load is reported).
    assert!(
        steer_seqs.len() as u64 + steer_skipped >= 297,
        "steering accounting"
    );
    assert!(
        brake_seqs.len() as u64 + brake_skipped >= 297,
        "braking accounting"
    );
    assert!(
        steer_seqs.len() >= 285,
        "steering answered only {} of 300 frames",
        steer_seqs.len()
    );
    assert!(
        brake_seqs.len() >= 285,
        "braking answered only {} of 300 frames",
        brake_seqs.len()
    );
}

#[test]
fn steer_proc_killed_means_failsafe_then_normal_after_restart() {
    let _serial = serial();
    let mut p = start("steer-killed", Some(&[]));
    p.obs.watch(Duration::from_millis(500));
    let t_kill = schemas::monotonic_ns();
    p.steer.kill9();
    let t_fs = p
        .obs
        .wait_state(Duration::from_secs(3), |s| s.mode == ActuatorMode::Failsafe)
        .expect("failsafe after steer-proc died");
    let ms = mode_latency_ms(t_kill, t_fs);
    let reason = p
        .obs
        .last_state()
        .map(|s| s.reason.to_string())
        .unwrap_or_default();
    report(
        &p.scratch,
        &format!(
            "[steer-proc kill -9] failsafe after {ms:.0} ms (deadline {DEADLINE_MS} ms): {reason}"
        ),
    );
    assert!(
        ms <= (DEADLINE_MS + SLACK_MS) as f64,
        "failsafe took {ms:.0} ms"
    );
    assert!(reason.contains("steer-proc"), "reason {reason:?}");
    check_failsafe_keys(&mut p, t_fs, "steer-proc");
    p.steer = start_models(&p.scratch, "steer-proc");
    let t_restart = schemas::monotonic_ns();
    let t_normal = p
        .obs
        .wait_state(MODEL_LOAD, |s| s.mode == ActuatorMode::Normal)
        .expect("normal again after steer-proc restarted");
    report(
        &p.scratch,
        &format!(
            "[steer-proc restarted] normal after {:.1} s",
            mode_latency_ms(t_restart, t_normal) / 1e3
        ),
    );
    p.stop_actuator();
}

#[test]
fn brake_proc_killed_means_degraded_steering_continues() {
    let _serial = serial();
    let mut p = start("brake-killed", Some(&[]));
    p.obs.watch(Duration::from_millis(500));
    let t_kill = schemas::monotonic_ns();
    p.brake.kill9();
    let t_deg = p
        .obs
        .wait_state(Duration::from_secs(3), |s| s.mode == ActuatorMode::Degraded)
        .expect("degraded after brake-proc died");
    let ms = mode_latency_ms(t_kill, t_deg);
    let reason = p
        .obs
        .last_state()
        .map(|s| s.reason.to_string())
        .unwrap_or_default();
    assert!(
        ms <= (DEADLINE_MS + SLACK_MS) as f64,
        "degraded took {ms:.0} ms"
    );
    assert!(
        reason.contains("brake-proc"),
        "the warning names brake-proc: {reason:?}"
    );
    // Steering keeps following the frames.
    let frames0 = p.obs.frames.len();
    let steer0 = p.obs.steer.len();
    let states0 = p.obs.states.len();
    p.obs.watch(Duration::from_millis(1500));
    let frames: Vec<u64> = p.obs.frames[frames0..].iter().map(|f| f.1).collect();
    let steer: Vec<u64> = p.obs.steer[steer0..]
        .iter()
        .map(|(_, c)| c.frame_seq)
        .collect();
    let answered = frames.iter().filter(|f| steer.contains(f)).count();
    report(
        &p.scratch,
        &format!(
            "[brake-proc kill -9] degraded after {ms:.0} ms: {reason}; steering answered {answered} of {} frames meanwhile",
            frames.len()
        ),
    );
    assert!(frames.len() >= 30, "frames kept coming ({})", frames.len());
    assert!(
        answered * 10 >= frames.len() * 9,
        "steering answered {answered} of {} frames",
        frames.len()
    );
    let states = &p.obs.states[states0..];
    for s in states {
        assert_eq!(s.state.mode, ActuatorMode::Degraded);
        assert_eq!(
            s.state.keys_held & keys::SPACE,
            0,
            "degraded does not brake by itself"
        );
        assert!(
            s.state.throttle_target <= 0.3 + 1e-6,
            "speed held low: throttle {}",
            s.state.throttle_target
        );
        let lag = s
            .state
            .last_frame_seq
            .saturating_sub(s.state.last_steer_seq);
        assert!(lag <= 5, "steering lags the frames by {lag}");
    }
    // (6) No key is stuck: W pulses at the low duty, never held for a whole period.
    let log = read_log(&p.key_log);
    let tl = held_timeline(&log);
    let w = longest_hold(&tl, "W", t_deg + 100_000_000, schemas::monotonic_ns());
    assert!(
        w <= 60_000_000,
        "W held {} ms at a stretch in degraded mode",
        w / 1_000_000
    );
    p.brake = start_models(&p.scratch, "brake-proc");
    let t_restart = schemas::monotonic_ns();
    let t_normal = p
        .obs
        .wait_state(MODEL_LOAD, |s| s.mode == ActuatorMode::Normal)
        .expect("normal again after brake-proc restarted");
    report(
        &p.scratch,
        &format!(
            "[brake-proc restarted] normal after {:.1} s",
            mode_latency_ms(t_restart, t_normal) / 1e3
        ),
    );
    p.stop_actuator();
}

#[test]
fn frame_server_killed_means_failsafe() {
    let _serial = serial();
    let mut p = start("frames-killed", Some(&[]));
    p.obs.watch(Duration::from_millis(500));
    let t_kill = schemas::monotonic_ns();
    if let Some(mut fs) = p.fs.take() {
        fs.kill9();
    }
    let t_fs = p
        .obs
        .wait_state(Duration::from_secs(3), |s| s.mode == ActuatorMode::Failsafe)
        .expect("failsafe after frame-server died");
    let ms = mode_latency_ms(t_kill, t_fs);
    let reason = p
        .obs
        .last_state()
        .map(|s| s.reason.to_string())
        .unwrap_or_default();
    report(
        &p.scratch,
        &format!("[frame-server kill -9] failsafe after {ms:.0} ms: {reason}"),
    );
    assert!(
        ms <= (DEADLINE_MS + SLACK_MS) as f64 + 50.0,
        "failsafe took {ms:.0} ms"
    );
    assert!(reason.contains("frames"), "reason {reason:?}");
    check_failsafe_keys(&mut p, t_fs, "frame-server");
    // A new frame-server (frame numbers from 0 again) brings normal back.
    p.fs = Some(start_frames(&p.scratch, &[]));
    p.obs
        .wait_state(Duration::from_secs(30), |s| s.mode == ActuatorMode::Normal)
        .expect("normal again with a new frame-server");
    p.stop_actuator();
}

#[test]
fn actuator_releases_every_key_on_panic_and_bad_input() {
    let _serial = serial();
    let scratch = Scratch::new("actuator-exits");
    let key_log = scratch.path("keys.jsonl");
    // Frames and a fake steady command stream are not needed: failsafe braking is not on at
    // start, so feed frames and commands from this test to get keys down, then panic.
    let node = schemas::create_node("test-feeder").expect("node");
    let frames = schemas::frames(&node)
        .and_then(|t| t.publisher())
        .expect("frames");
    let steer = schemas::steering(&node)
        .and_then(|t| t.publisher())
        .expect("steer");
    let brake = schemas::braking(&node)
        .and_then(|t| t.publisher())
        .expect("brake");
    let mut actuator = spawn(
        &scratch,
        "actuator",
        &[
            "--output",
            "log",
            "--log-file",
            key_log.to_str().expect("utf-8"),
            "--panic-after-ms",
            "2500",
        ],
    );
    let header = schemas::FrameHeader {
        source_kind: schemas::SourceKind::Synthetic,
        source_id: 0,
        format: schemas::PixelFormat::Gray8,
        width: 16,
        height: 12,
        seq: 0,
        capture_ns: 0,
        world_ns: 0,
        ego_speed_mps: f32::NAN,
        ego_yaw_rate_rps: f32::NAN,
        camera: schemas::CameraIntrinsics::UNKNOWN,
    };
    let mut seq = 0;
    let exited = wait_for(Duration::from_secs(15), || {
        let now = schemas::monotonic_ns();
        let _ = frames.publish(
            &schemas::FrameHeader {
                seq,
                capture_ns: now,
                world_ns: now,
                ..header
            },
            |px| px.fill(0),
        );
        let mut s = schemas::SteerCommand::new();
        s.frame_seq = seq;
        s.frame_capture_ns = now;
        s.angle = -0.6;
        let _ = steer.send(s);
        let mut b = schemas::BrakeCommand::new();
        b.frame_seq = seq;
        b.frame_capture_ns = now;
        let _ = brake.send(b);
        seq += 1;
        std::thread::sleep(Duration::from_millis(20));
        matches!(actuator.child.try_wait(), Ok(Some(_)))
    });
    assert!(exited, "the actuator's test panic did not end it");
    let status = actuator.child.wait().expect("status");
    assert!(!status.success(), "a panic exits non-zero");
    let log = read_log(&key_log);
    let tl = held_timeline(&log);
    assert!(
        tl.iter()
            .any(|(_, h)| h.contains(&"A".to_string()) && h.contains(&"W".to_string())),
        "keys were down before the panic"
    );
    assert_eq!(
        tl.last().map(|(_, h)| h.clone()).unwrap_or_default(),
        Vec::<String>::new(),
        "keys held after the panic"
    );
    let last = log.last().expect("log lines");
    assert_eq!(last["event"], "release_all");
    assert_eq!(last["why"], "panic");
    assert!(actuator.log_text().contains("releasing every key"));

    // Bad input: a clear error and a non-zero exit, never a hang.
    let mut bad = spawn_as(&scratch, "actuator-bad", "actuator", &["--dead-band", "3"]);
    let status = bad.wait_exit(Duration::from_secs(10)).expect("exits");
    assert!(!status.success());
    assert!(
        bad.log_text().contains("--dead-band must be in [0, 1]"),
        "{}",
        bad.log_text()
    );
    let mut kb = spawn_as(
        &scratch,
        "actuator-kb",
        "actuator",
        &["--output", "keyboard"],
    );
    let status = kb.wait_exit(Duration::from_secs(10)).expect("exits");
    assert!(!status.success());
    assert!(kb.log_text().contains("keyboard"), "{}", kb.log_text());
}
