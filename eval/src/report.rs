//! The report: Table IV in Markdown (laid out like the paper's), the braking scenarios, a CSV.

use std::fmt::Write as _;

use crate::plan::PAPER_CONDITIONS;
use crate::results::SessionResult;

/// (condition, PilotNet (interventions, autonomy %), modified (interventions, autonomy %)).
pub type PaperRow = (&'static str, (u32, f64), (u32, f64));

/// The paper's Table IV: (condition, PilotNet (interventions, autonomy %), modified (...)),
/// 5-minute sessions in GTA V. The fourth and eighth rows are printed "Day, Rain" in the paper;
/// by the table's pattern they are night + rain.
pub const PAPER_TABLE_IV: [PaperRow; 8] = [
    ("highway-day-sunny", (0, 100.0), (0, 100.0)),
    ("highway-day-rain", (7, 86.0), (6, 88.0)),
    ("highway-night-clear", (4, 92.0), (3, 94.0)),
    ("highway-night-rain", (11, 78.0), (12, 76.0)),
    ("city-day-sunny", (5, 90.0), (4, 92.0)),
    ("city-day-rain", (12, 76.0), (14, 72.0)),
    ("city-night-clear", (7, 86.0), (7, 86.0)),
    ("city-night-rain", (17, 66.0), (20, 60.0)),
];

/// The paper's figure for a condition and one of its two models, by our model label.
pub fn paper_figure(scene: &str, model: &str) -> Option<(u32, f64)> {
    let row = PAPER_TABLE_IV.iter().find(|r| r.0 == scene)?;
    match model {
        "pilotnet" => Some(row.1),
        "pilotnet_modified" => Some(row.2),
        _ => None,
    }
}

fn title(scene: &str) -> (String, String, String) {
    let mut it = scene.split('-').map(|s| {
        let mut c = s.chars();
        c.next()
            .map(|f| f.to_uppercase().collect::<String>() + c.as_str())
            .unwrap_or_default()
    });
    (
        it.next().unwrap_or_default(),
        it.next().unwrap_or_default(),
        it.next().unwrap_or_default(),
    )
}

/// Models in first-seen order.
fn models_of(results: &[&SessionResult]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for r in results {
        if !out.contains(&r.model) {
            out.push(r.model.clone());
        }
    }
    out
}

/// Conditions in the paper's order, then any others.
fn scenes_of(results: &[&SessionResult]) -> Vec<String> {
    let mut out: Vec<String> = PAPER_CONDITIONS
        .iter()
        .filter(|c| results.iter().any(|r| r.scene == **c))
        .map(|c| c.to_string())
        .collect();
    for r in results {
        if !out.contains(&r.scene) {
            out.push(r.scene.clone());
        }
    }
    out
}

/// Table IV: one row per condition, per model interventions and autonomy, the paper's figures
/// beside them; then the details of every session.
pub fn table_iv(results: &[SessionResult]) -> String {
    let rows: Vec<&SessionResult> = results.iter().filter(|r| r.kind == "autonomy").collect();
    let mut md = String::new();
    if rows.is_empty() {
        md.push_str("No autonomy session finished.\n");
        return md;
    }
    let models = models_of(&rows);
    let minutes = rows.iter().map(|r| r.world_seconds).fold(0.0, f64::max) / 60.0;
    let _ = writeln!(
        md,
        "Closed loop in dualdrive's simulator, {minutes:.0}-minute sessions (world time), seed {}, \
         braking {}; an intervention (|lateral offset| > 1 m or a collision) hands the car to the \
         expert for 6 s and counts 6 s: autonomy = 100 x (1 - interventions x 6 s / elapsed). \
         Paper: GTA V, 5-minute sessions.\n",
        rows[0].seed, rows[0].brake_mode
    );
    let mut header = String::from("| road | time | weather |");
    let mut rule = String::from("|---|---|---|");
    for m in &models {
        let _ = write!(header, " {m}: interventions | {m}: autonomy |");
        rule.push_str("---:|---:|");
        if paper_figure(PAPER_CONDITIONS[0], m).is_some() {
            let _ = write!(header, " paper {m} |");
            rule.push_str("---:|");
        }
    }
    let _ = writeln!(md, "{header}\n{rule}");
    for scene in scenes_of(&rows) {
        let (road, time, weather) = title(&scene);
        let mut line = format!("| {road} | {time} | {weather} |");
        for m in &models {
            match rows.iter().find(|r| r.scene == scene && &r.model == m) {
                Some(r) => {
                    let _ = write!(line, " {} | {:.1}% |", r.interventions, r.autonomy_pct);
                }
                None => line.push_str(" - | - |"),
            }
            if paper_figure(PAPER_CONDITIONS[0], m).is_some() {
                match paper_figure(&scene, m) {
                    Some((n, a)) => {
                        let _ = write!(line, " {n}, {a:.0}% |");
                    }
                    None => line.push_str(" - |"),
                }
            }
        }
        let _ = writeln!(md, "{line}");
    }
    let mut mean = String::from("| **mean** | | |");
    for m in &models {
        let rs: Vec<&&SessionResult> = rows.iter().filter(|r| &r.model == m).collect();
        let n: u64 = rs.iter().map(|r| r.interventions).sum();
        let a = rs.iter().map(|r| r.autonomy_pct).sum::<f64>() / rs.len().max(1) as f64;
        let _ = write!(mean, " {n} | **{a:.1}%** |");
        if paper_figure(PAPER_CONDITIONS[0], m).is_some() {
            let ps: Vec<f64> = rs
                .iter()
                .filter_map(|r| paper_figure(&r.scene, m).map(|p| p.1))
                .collect();
            let pa = ps.iter().sum::<f64>() / ps.len().max(1) as f64;
            let _ = write!(mean, " {pa:.1}% |");
        }
    }
    let _ = writeln!(md, "{mean}");
    md.push('\n');
    let classed: Vec<&&SessionResult> = rows
        .iter()
        .filter(|r| r.interventions_at_corners.is_some())
        .collect();
    if !classed.is_empty() {
        for road in ["city", "highway"] {
            let of_road: Vec<&&&SessionResult> = classed
                .iter()
                .filter(|r| r.scene.starts_with(road))
                .collect();
            let total: u64 = of_road.iter().map(|r| r.interventions).sum();
            let corners: u64 = of_road
                .iter()
                .filter_map(|r| r.interventions_at_corners)
                .sum();
            if !of_road.is_empty() {
                let _ = writeln!(
                    md,
                    "- {road}: {corners} of {total} interventions began within {:.0} s after a corner (road curvature ≥ {} 1/m over the next 20 m, radius ≤ {:.0} m)",
                    crate::results::CORNER_WINDOW_S,
                    crate::results::CORNER_CURVATURE_1PM,
                    1.0 / crate::results::CORNER_CURVATURE_1PM
                );
            }
        }
        md.push('\n');
    }
    md.push_str(&details(&rows));
    md
}

fn details(rows: &[&SessionResult]) -> String {
    let mut md = String::from(
        "| session | world s | distance m | mean speed m/s | mean \\|offset\\| m | p95 \\|offset\\| m | collisions | interventions at corners | brake events needed / false | braking s | frame→key p50 / p99 ms | wall s |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let corners = r
            .interventions_at_corners
            .map_or("–".to_string(), |n| format!("{n} of {}", r.interventions));
        let _ = writeln!(
            md,
            "| {} | {:.0} | {:.0} | {:.1} | {:.3} | {:.3} | {} | {corners} | {} / {} | {:.1} | {:.1} / {:.1} | {:.0} |",
            r.session,
            r.world_seconds,
            r.distance_m,
            r.mean_speed_mps,
            r.mean_abs_offset_m,
            r.p95_abs_offset_m,
            r.collisions,
            r.brake_events_needed,
            r.brake_events_false,
            r.braking_s,
            r.frame_to_key_p50_us / 1000.0,
            r.frame_to_key_p99_us / 1000.0,
            r.wall_seconds
        );
    }
    md
}

/// The braking scenarios: collisions per scene, scenario and brake mode.
pub fn braking_table(results: &[SessionResult]) -> String {
    let rows: Vec<&SessionResult> = results.iter().filter(|r| r.kind == "braking").collect();
    if rows.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "| scene | scenario | brake mode | collisions | interventions | brake events needed / false | braking s | mean speed m/s |\n\
         |---|---|---|---:|---:|---:|---:|---:|\n",
    );
    for r in &rows {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} / {} | {:.1} | {:.1} |",
            r.scene,
            r.scenario,
            r.brake_mode,
            r.collisions,
            r.interventions,
            r.brake_events_needed,
            r.brake_events_false,
            r.braking_s,
            r.mean_speed_mps
        );
    }
    md
}

/// One CSV row per session (header first).
pub fn csv(results: &[SessionResult]) -> String {
    let mut out = String::from(
        "session,kind,scene,scenario,model,brake_mode,seed,target_speed_mps,world_seconds,interventions,autonomy_pct,collisions,brake_events_needed,brake_events_false,braking_s,mean_abs_offset_m,p95_abs_offset_m,mean_speed_mps,distance_m,lockstep_timeouts,interventions_at_corners,frame_to_key_p50_us,frame_to_key_p99_us,wall_seconds\n",
    );
    for r in results {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{:.3},{},{:.3},{},{},{},{:.2},{:.4},{:.4},{:.3},{:.1},{},{},{:.0},{:.0},{:.1}",
            r.session,
            r.kind,
            r.scene,
            r.scenario,
            r.model,
            r.brake_mode,
            r.seed,
            r.target_speed_mps,
            r.world_seconds,
            r.interventions,
            r.autonomy_pct,
            r.collisions,
            r.brake_events_needed,
            r.brake_events_false,
            r.braking_s,
            r.mean_abs_offset_m,
            r.p95_abs_offset_m,
            r.mean_speed_mps,
            r.distance_m,
            r.lockstep_timeouts,
            r.interventions_at_corners
                .map_or(String::new(), |n| n.to_string()),
            r.frame_to_key_p50_us,
            r.frame_to_key_p99_us,
            r.wall_seconds
        );
    }
    out
}

/// Each target of the evaluation issue, checked: (what, met).
pub fn targets(results: &[SessionResult]) -> Vec<(String, bool)> {
    let mut out = Vec::new();
    let auto: Vec<&SessionResult> = results.iter().filter(|r| r.kind == "autonomy").collect();
    for m in models_of(&auto) {
        let rs: Vec<&&SessionResult> = auto.iter().filter(|r| r.model == m).collect();
        let day = rs.iter().filter(|r| r.scene.contains("-day-"));
        let worst_day = day.map(|r| r.autonomy_pct).fold(f64::INFINITY, f64::min);
        if worst_day.is_finite() {
            out.push((
                format!("{m}: autonomy >= 98% in every day condition (worst {worst_day:.1}%)"),
                worst_day >= 98.0,
            ));
        }
        let below: Vec<String> = rs
            .iter()
            .filter(|r| paper_figure(&r.scene, "pilotnet_modified").is_some())
            .filter(|r| {
                let paper = paper_figure(&r.scene, &m)
                    .or_else(|| paper_figure(&r.scene, "pilotnet_modified"));
                paper.is_some_and(|p| r.autonomy_pct < p.1)
            })
            .map(|r| r.scene.clone())
            .collect();
        out.push((
            format!(
                "{m}: autonomy >= the paper's in every condition{}",
                if below.is_empty() {
                    String::new()
                } else {
                    format!(" (below in {})", below.join(", "))
                }
            ),
            below.is_empty(),
        ));
    }
    let braking: Vec<&SessionResult> = results
        .iter()
        .filter(|r| r.kind == "braking" && r.brake_mode != "off")
        .collect();
    if !braking.is_empty() {
        let hits: u64 = braking.iter().map(|r| r.collisions).sum();
        out.push((
            format!("zero collisions in the braking scenarios with braking on ({hits})"),
            hits == 0,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(scene: &str, model: &str, interventions: u64, autonomy: f64) -> SessionResult {
        crate::results::sample(scene, model, interventions, autonomy)
    }

    #[test]
    fn table_iv_puts_both_models_and_the_paper_side_by_side() {
        let rs = vec![
            result("highway-day-sunny", "pilotnet", 0, 100.0),
            result("highway-day-sunny", "pilotnet_modified", 0, 100.0),
            result("city-night-rain", "pilotnet", 2, 96.0),
            result("city-night-rain", "pilotnet_modified", 5, 90.0),
        ];
        let md = table_iv(&rs);
        assert!(
            md.contains("| Highway | Day | Sunny | 0 | 100.0% | 0, 100% | 0 | 100.0% | 0, 100% |"),
            "{md}"
        );
        assert!(
            md.contains("| City | Night | Rain | 2 | 96.0% | 17, 66% | 5 | 90.0% | 20, 60% |"),
            "{md}"
        );
        assert!(md.contains("**98.0%**"), "{md}");
        let t = targets(&rs);
        assert!(t.iter().all(|(_, met)| *met), "{t:?}");
    }

    #[test]
    fn targets_fail_when_a_day_condition_is_under_98_or_under_the_paper() {
        let rs = vec![
            result("city-day-sunny", "pilotnet_modified", 4, 92.0),
            result("city-day-rain", "pilotnet_modified", 8, 84.0),
        ];
        let t = targets(&rs);
        assert_eq!(t.len(), 2);
        assert!(!t[0].1, "{t:?}");
        assert!(t[0].0.contains("worst 84.0%"), "{t:?}");
        // 92% equals the paper's 92% (met), 84% beats its 72% (met).
        assert!(t[1].1, "{t:?}");
        let rs = vec![result("city-day-sunny", "pilotnet_modified", 6, 88.0)];
        let t = targets(&rs);
        assert!(!t[1].1 && t[1].0.contains("city-day-sunny"), "{t:?}");
    }

    #[test]
    fn csv_has_one_row_per_session_and_matching_columns() {
        let rs = vec![
            result("highway-day-sunny", "pilotnet", 0, 100.0),
            result("city-day-sunny", "pilotnet", 1, 98.0),
        ];
        let text = csv(&rs);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        let n = lines[0].split(',').count();
        assert!(lines.iter().all(|l| l.split(',').count() == n), "{text}");
    }

    #[test]
    fn braking_scenarios_count_collisions_with_braking_on_only() {
        let mut a = result("highway-day-sunny", "pilotnet_modified", 0, 100.0);
        a.kind = "braking";
        a.scenario = "cut-in".into();
        let mut off = a.clone();
        off.brake_mode = "off";
        off.collisions = 3;
        let rs = vec![a, off];
        let t = targets(&rs);
        assert!(
            t.iter()
                .any(|(w, met)| w.contains("zero collisions") && *met),
            "{t:?}"
        );
        assert!(braking_table(&rs).contains("| highway-day-sunny | cut-in | off | 3 |"));
    }
}
