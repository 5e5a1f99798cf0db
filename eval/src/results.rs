//! Reading what one session left in its run directory: the frame-server's summary (the
//! simulator's ground-truth statistics), the actuator's summary (latency) and the per-tick trace.

use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::Value;

use crate::plan::Session;

#[derive(Debug, thiserror::Error)]
pub enum ResultError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not JSON: {detail}")]
    Json { path: PathBuf, detail: String },
    #[error("{path}: field {field}: expected {expected}, found {found}")]
    Field {
        path: PathBuf,
        field: String,
        expected: &'static str,
        found: String,
    },
    #[error("{path}: line {line}: {detail}")]
    Trace {
        path: PathBuf,
        line: usize,
        detail: String,
    },
}

/// The numbers of one session, as the report shows them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionResult {
    pub session: String,
    pub kind: &'static str,
    pub scene: String,
    pub scenario: String,
    pub model: String,
    pub brake_mode: &'static str,
    pub seed: u64,
    pub target_speed_mps: f32,
    pub world_seconds: f64,
    pub interventions: u64,
    pub autonomy_pct: f64,
    pub collisions: u64,
    pub brake_events_needed: u64,
    pub brake_events_false: u64,
    /// World seconds with the brake on (space duty above 5%), needed or not: the count of
    /// events alone rewards one long stop over a few short dabs.
    pub braking_s: f64,
    pub mean_abs_offset_m: f64,
    pub p95_abs_offset_m: f64,
    pub mean_speed_mps: f64,
    pub distance_m: f64,
    pub lockstep_timeouts: u64,
    /// Interventions that began within [`CORNER_WINDOW_S`] after the road ahead curved at
    /// least [`CORNER_CURVATURE_1PM`] (from the trace; `None` when the trace lacks curvature).
    pub interventions_at_corners: Option<u64>,
    /// Actuator: capture → key decision, µs.
    pub frame_to_key_p50_us: f64,
    pub frame_to_key_p99_us: f64,
    pub wall_seconds: f64,
}

fn read_json(path: &Path) -> Result<Value, ResultError> {
    let text = std::fs::read_to_string(path).map_err(|source| ResultError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| ResultError::Json {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })
}

fn number(v: &Value, path: &Path, field: &str) -> Result<f64, ResultError> {
    let mut cur = v;
    for key in field.split('.') {
        cur = cur.get(key).ok_or_else(|| ResultError::Field {
            path: path.to_path_buf(),
            field: field.to_string(),
            expected: "a number",
            found: "nothing (missing)".into(),
        })?;
    }
    cur.as_f64().ok_or_else(|| ResultError::Field {
        path: path.to_path_buf(),
        field: field.to_string(),
        expected: "a number",
        found: cur.to_string(),
    })
}

/// A made-up autonomy result, for the report's and the plots' tests.
#[cfg(test)]
pub(crate) fn sample(scene: &str, model: &str, interventions: u64, autonomy: f64) -> SessionResult {
    SessionResult {
        session: format!("{model}-{scene}-geometric"),
        kind: "autonomy",
        scene: scene.into(),
        scenario: "free".into(),
        model: model.into(),
        brake_mode: "geometric",
        seed: 1,
        target_speed_mps: 14.0,
        world_seconds: 300.0,
        interventions,
        autonomy_pct: autonomy,
        collisions: 0,
        brake_events_needed: 0,
        brake_events_false: 0,
        braking_s: 0.0,
        mean_abs_offset_m: 0.1,
        p95_abs_offset_m: 0.2,
        mean_speed_mps: 12.0,
        distance_m: 3600.0,
        lockstep_timeouts: 0,
        interventions_at_corners: None,
        frame_to_key_p50_us: 4000.0,
        frame_to_key_p99_us: 8000.0,
        wall_seconds: 40.0,
    }
}

/// Reads `frame-server-summary.json` and `actuator-summary.json` in `run_dir`.
pub fn read_session(
    session: &Session,
    run_dir: &Path,
    wall_seconds: f64,
) -> Result<SessionResult, ResultError> {
    let fs_path = run_dir.join("frame-server-summary.json");
    let fs = read_json(&fs_path)?;
    let n = |field: &str| number(&fs, &fs_path, &format!("source_summary.{field}"));
    let act_path = run_dir.join("actuator-summary.json");
    let act = read_json(&act_path)?;
    let lat = |field: &str| {
        number(
            &act,
            &act_path,
            &format!("latency_capture_to_key_us.{field}"),
        )
    };
    Ok(SessionResult {
        session: session.name(),
        kind: match session.kind {
            crate::plan::Kind::Autonomy => "autonomy",
            crate::plan::Kind::Braking => "braking",
        },
        scene: session.scene.clone(),
        scenario: session.scenario.clone(),
        model: session.model.label.clone(),
        brake_mode: session.brake.name(),
        seed: session.seed,
        target_speed_mps: session.target_speed_mps,
        world_seconds: n("world_seconds")?,
        interventions: n("interventions")? as u64,
        autonomy_pct: n("autonomy_pct")?,
        collisions: n("collisions")? as u64,
        brake_events_needed: n("brake_events_needed")? as u64,
        brake_events_false: n("brake_events_false")? as u64,
        braking_s: n("braking_s")?,
        mean_abs_offset_m: n("mean_abs_lateral_offset_m")?,
        p95_abs_offset_m: n("p95_abs_lateral_offset_m")?,
        mean_speed_mps: n("mean_speed_mps")?,
        distance_m: n("distance_m")?,
        lockstep_timeouts: n("lockstep_timeouts")? as u64,
        interventions_at_corners: None,
        frame_to_key_p50_us: lat("p50")?,
        frame_to_key_p99_us: lat("p99")?,
        wall_seconds,
    })
}

/// A corner: the mean curvature of the next 20 m of road (the trace's `curvature_1pm`) at least
/// this, i.e. a radius of 33 m or less (the city's corners have 13-18 m radii; the highway's
/// curves stay under 0.01).
pub const CORNER_CURVATURE_1PM: f64 = 0.03;
/// An intervention counts as "at a corner" when the road curved that much within this long
/// before it.
pub const CORNER_WINDOW_S: f64 = 3.0;

/// The trace's columns by name, as numbers per row.
fn trace_columns(path: &Path, names: &[&str]) -> Result<Vec<Vec<f64>>, ResultError> {
    let text = std::fs::read_to_string(path).map_err(|source| ResultError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let mut lines = text.lines().enumerate();
    let header = lines.next().map(|(_, h)| h).unwrap_or("");
    let cols: Vec<&str> = header.split(',').collect();
    let index: Vec<usize> = names
        .iter()
        .map(|name| {
            cols.iter()
                .position(|c| c == name)
                .ok_or_else(|| ResultError::Trace {
                    path: path.to_path_buf(),
                    line: 1,
                    detail: format!("header has no column {name:?}"),
                })
        })
        .collect::<Result<_, _>>()?;
    let mut out = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        let row = index
            .iter()
            .map(|&c| {
                fields
                    .get(c)
                    .and_then(|f| f.parse::<f64>().ok())
                    .ok_or_else(|| ResultError::Trace {
                        path: path.to_path_buf(),
                        line: i + 1,
                        detail: format!("column {} is not a number: {line:?}", c + 1),
                    })
            })
            .collect::<Result<Vec<f64>, _>>()?;
        out.push(row);
    }
    Ok(out)
}

/// How many of the trace's interventions began at a corner (see [`CORNER_CURVATURE_1PM`]).
pub fn interventions_at_corners(path: &Path) -> Result<u64, ResultError> {
    let rows = trace_columns(path, &["time_s", "interventions", "curvature_1pm"])?;
    let mut at_corners = 0;
    let mut previous = 0.0;
    for (i, row) in rows.iter().enumerate() {
        let (t, count) = (row[0], row[1]);
        if count > previous {
            let curved = rows[..=i]
                .iter()
                .rev()
                .take_while(|r| r[0] >= t - CORNER_WINDOW_S)
                .any(|r| r[2].abs() >= CORNER_CURVATURE_1PM);
            if curved {
                at_corners += (count - previous) as u64;
            }
        }
        previous = count;
    }
    Ok(at_corners)
}

/// Time (s) and lateral offset (m) of every tick of a session's trace.
pub fn read_offsets(path: &Path) -> Result<Vec<(f64, f64)>, ResultError> {
    let text = std::fs::read_to_string(path).map_err(|source| ResultError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let mut lines = text.lines().enumerate();
    let header = lines.next().map(|(_, h)| h).unwrap_or("");
    let cols: Vec<&str> = header.split(',').collect();
    let col = |name: &str| {
        cols.iter()
            .position(|c| *c == name)
            .ok_or_else(|| ResultError::Trace {
                path: path.to_path_buf(),
                line: 1,
                detail: format!("header has no column {name:?}"),
            })
    };
    let (t_col, off_col) = (col("time_s")?, col("lateral_offset_m")?);
    let mut out = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        let get = |c: usize| -> Result<f64, ResultError> {
            fields
                .get(c)
                .and_then(|f| f.parse::<f64>().ok())
                .ok_or_else(|| ResultError::Trace {
                    path: path.to_path_buf(),
                    line: i + 1,
                    detail: format!("column {} is not a number: {line:?}", c + 1),
                })
        };
        out.push((get(t_col)?, get(off_col)?));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::{BrakeMode, Kind, SteerModel};

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("eval-results-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("scratch");
        d
    }

    fn session() -> Session {
        Session {
            kind: Kind::Autonomy,
            scene: "city-day-sunny".into(),
            scenario: "free".into(),
            model: SteerModel::from_path("m/pilotnet_modified.onnx".into()),
            brake: BrakeMode::Geometric,
            seed: 3,
            seconds: 60.0,
            traffic: 1.0,
            target_speed_mps: 6.0,
            world_speed_limit_mps: None,
        }
    }

    const FS: &str = r#"{"frames_published": 10, "source_summary": {"world_seconds": 60.0,
        "interventions": 1, "autonomy_pct": 90.0, "collisions": 0, "brake_events_needed": 2,
        "brake_events_false": 1, "braking_s": 2.5, "mean_abs_lateral_offset_m": 0.1, "p95_abs_lateral_offset_m": 0.3,
        "mean_speed_mps": 6.1, "distance_m": 360.0, "lockstep_timeouts": 0}}"#;
    const ACT: &str =
        r#"{"latency_capture_to_key_us": {"count": 5, "p50": 4000, "p99": 9000, "max": 9500}}"#;

    #[test]
    fn a_session_is_read_from_its_summaries() {
        let d = scratch("ok");
        std::fs::write(d.join("frame-server-summary.json"), FS).expect("write");
        std::fs::write(d.join("actuator-summary.json"), ACT).expect("write");
        let r = read_session(&session(), &d, 12.0).expect("read");
        assert_eq!(r.interventions, 1);
        assert_eq!(r.autonomy_pct, 90.0);
        assert_eq!(r.brake_events_needed, 2);
        assert_eq!(r.braking_s, 2.5);
        assert_eq!(r.frame_to_key_p99_us, 9000.0);
        assert_eq!(r.model, "pilotnet_modified");
        assert_eq!(r.session, "pilotnet_modified-city-day-sunny-geometric");
    }

    #[test]
    fn a_missing_field_or_file_is_named() {
        let d = scratch("bad");
        std::fs::write(
            d.join("frame-server-summary.json"),
            FS.replace("\"collisions\": 0,", ""),
        )
        .expect("write");
        std::fs::write(d.join("actuator-summary.json"), ACT).expect("write");
        let msg = read_session(&session(), &d, 1.0)
            .expect_err("missing field")
            .to_string();
        assert!(msg.contains("frame-server-summary.json"), "{msg}");
        assert!(msg.contains("source_summary.collisions"), "{msg}");
        std::fs::remove_file(d.join("actuator-summary.json")).expect("rm");
        std::fs::write(d.join("frame-server-summary.json"), FS).expect("write");
        let msg = read_session(&session(), &d, 1.0)
            .expect_err("missing file")
            .to_string();
        assert!(msg.contains("actuator-summary.json"), "{msg}");
    }

    #[test]
    fn interventions_are_classed_by_the_curvature_before_them() {
        let d = scratch("corners");
        let p = d.join("trace.csv");
        // 10 Hz: a corner (0.06 1/m) from 1.0 s to 1.5 s; interventions at 2.0 s (0.5 s after
        // the corner: counts), at 6.0 s (4.5 s after: does not) and two at once at 8.0 s on a
        // straight.
        let mut text = String::from("tick,time_s,interventions,collisions,curvature_1pm\n");
        for i in 0..100 {
            let t = i as f64 * 0.1;
            let k = if (1.0..=1.5).contains(&t) {
                -0.06
            } else {
                0.002
            };
            let n = match t {
                t if t >= 7.95 => 4,
                t if t >= 5.95 => 2,
                t if t >= 1.95 => 1,
                _ => 0,
            };
            text.push_str(&format!("{i},{t:.3},{n},0,{k}\n"));
        }
        std::fs::write(&p, text).expect("write");
        assert_eq!(interventions_at_corners(&p).expect("trace"), 1);
        // An older trace without the column: a clear error, never a guess.
        std::fs::write(&p, "tick,time_s,interventions\n1,0.1,0\n").expect("write");
        let msg = interventions_at_corners(&p)
            .expect_err("no column")
            .to_string();
        assert!(msg.contains("curvature_1pm"), "{msg}");
    }

    #[test]
    fn the_trace_is_read_by_column_name_and_bad_rows_are_named() {
        let d = scratch("trace");
        let p = d.join("trace.csv");
        std::fs::write(
            &p,
            "tick,time_s,lateral_offset_m\n1,0.033,0.1\n2,0.067,-0.2\n",
        )
        .expect("write");
        assert_eq!(
            read_offsets(&p).expect("trace"),
            vec![(0.033, 0.1), (0.067, -0.2)]
        );
        std::fs::write(&p, "tick,time_s,lateral_offset_m\n1,0.033,x\n").expect("write");
        let msg = read_offsets(&p).expect_err("bad row").to_string();
        assert!(msg.contains("line 2"), "{msg}");
        std::fs::write(&p, "tick,time_s\n").expect("write");
        let msg = read_offsets(&p).expect_err("bad header").to_string();
        assert!(msg.contains("lateral_offset_m"), "{msg}");
    }
}
