//! Which sessions an evaluation runs.

use std::path::PathBuf;

/// The paper's eight conditions, in the order of its Table IV.
pub const PAPER_CONDITIONS: [&str; 8] = [
    "highway-day-sunny",
    "highway-day-rain",
    "highway-night-clear",
    "highway-night-rain",
    "city-day-sunny",
    "city-day-rain",
    "city-night-clear",
    "city-night-rain",
];

/// The braking scenarios and the decision modes they are run with.
pub const BRAKE_SCENARIOS: [&str; 2] = ["lead-vehicle-stops", "cut-in"];

/// How braking is decided in a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BrakeMode {
    /// brake-proc's ground-plane distance and time to collision.
    Geometric,
    /// The paper's rule: a confident in-lane vehicle is "too close".
    Paper,
    /// brake-proc runs, but the actuator never presses space (shows what braking avoids).
    Off,
}

impl BrakeMode {
    pub fn name(self) -> &'static str {
        match self {
            BrakeMode::Geometric => "geometric",
            BrakeMode::Paper => "paper",
            BrakeMode::Off => "off",
        }
    }
}

/// A steering model under test.
#[derive(Debug, Clone, PartialEq)]
pub struct SteerModel {
    /// Short label for tables (the file stem: `pilotnet`, `pilotnet_modified`).
    pub label: String,
    pub path: PathBuf,
}

impl SteerModel {
    pub fn from_path(path: PathBuf) -> Self {
        let label = path
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| path.display().to_string());
        Self { label, path }
    }
}

/// What kind of session: a Table IV drive or a braking scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Autonomy,
    Braking,
}

/// One closed-loop drive.
#[derive(Debug, Clone, PartialEq)]
pub struct Session {
    pub kind: Kind,
    pub scene: String,
    pub scenario: String,
    pub model: SteerModel,
    pub brake: BrakeMode,
    pub seed: u64,
    pub seconds: f64,
    pub traffic: f32,
    /// The pilot's cruise speed (actuator --target-speed), m/s.
    pub target_speed_mps: f32,
    /// The world's speed limit (traffic's reference speed), when not the road's default.
    pub world_speed_limit_mps: Option<f32>,
}

impl Session {
    /// A file-name-safe unique name.
    pub fn name(&self) -> String {
        let base = format!("{}-{}-{}", self.model.label, self.scene, self.brake.name());
        match self.kind {
            Kind::Autonomy => base,
            Kind::Braking => format!("{base}-{}", self.scenario),
        }
    }

    pub fn road(&self) -> &str {
        self.scene.split('-').next().unwrap_or("")
    }
}

/// The inputs of a plan (from the command line).
#[derive(Debug, Clone)]
pub struct PlanSpec {
    pub conditions: Vec<String>,
    pub models: Vec<SteerModel>,
    pub brake: BrakeMode,
    pub seed: u64,
    pub minutes: f64,
    pub traffic: f32,
    pub highway_speed_mps: f32,
    pub city_speed_mps: f32,
    /// Braking scenarios: which scenes, how long, with which steering model (the first model).
    pub scenario_scenes: Vec<String>,
    pub scenario_minutes: f64,
    pub scenario_modes: Vec<BrakeMode>,
    /// Traffic density of the braking scenarios.
    pub scenario_traffic: f32,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    #[error("condition {0:?} is not road-time-weather with road highway|city, time day|night, weather sunny|rain|clear")]
    Condition(String),
    #[error("no steering model given")]
    NoModel,
    #[error("{field} must be positive and finite, found {value}")]
    NotPositive { field: &'static str, value: f64 },
}

/// Checks a `road-time-weather` name.
pub fn check_condition(name: &str) -> Result<(), PlanError> {
    let parts: Vec<&str> = name.split('-').collect();
    let ok = parts.len() == 3
        && matches!(parts[0], "highway" | "city")
        && matches!(parts[1], "day" | "night")
        && matches!(parts[2], "sunny" | "rain" | "clear");
    if ok {
        Ok(())
    } else {
        Err(PlanError::Condition(name.to_string()))
    }
}

/// Parses `all`, `none` (braking scenarios only) or a comma list of conditions.
pub fn parse_conditions(list: &str) -> Result<Vec<String>, PlanError> {
    if list.trim() == "all" {
        return Ok(PAPER_CONDITIONS.iter().map(|s| s.to_string()).collect());
    }
    if list.trim() == "none" {
        return Ok(Vec::new());
    }
    list.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| check_condition(s).map(|_| s.to_string()))
        .collect()
}

fn positive(field: &'static str, value: f64) -> Result<(), PlanError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(PlanError::NotPositive { field, value })
    }
}

/// Every session of an evaluation: conditions x models, then the braking scenarios.
pub fn build(spec: &PlanSpec) -> Result<Vec<Session>, PlanError> {
    if spec.models.is_empty() {
        return Err(PlanError::NoModel);
    }
    positive("--minutes", spec.minutes)?;
    positive("--highway-speed", spec.highway_speed_mps as f64)?;
    positive("--city-speed", spec.city_speed_mps as f64)?;
    let speed = |scene: &str| {
        if scene.starts_with("city") {
            spec.city_speed_mps
        } else {
            spec.highway_speed_mps
        }
    };
    let mut out = Vec::new();
    for scene in &spec.conditions {
        check_condition(scene)?;
        for model in &spec.models {
            out.push(Session {
                kind: Kind::Autonomy,
                scene: scene.clone(),
                scenario: "free".into(),
                model: model.clone(),
                brake: spec.brake,
                seed: spec.seed,
                seconds: spec.minutes * 60.0,
                traffic: spec.traffic,
                target_speed_mps: speed(scene),
                world_speed_limit_mps: None,
            });
        }
    }
    if !spec.scenario_scenes.is_empty() && !spec.scenario_modes.is_empty() {
        positive("--scenario-minutes", spec.scenario_minutes)?;
        for scene in &spec.scenario_scenes {
            check_condition(scene)?;
            for scenario in BRAKE_SCENARIOS {
                for mode in &spec.scenario_modes {
                    out.push(Session {
                        kind: Kind::Braking,
                        scene: scene.clone(),
                        scenario: scenario.into(),
                        model: spec.models[0].clone(),
                        brake: *mode,
                        seed: spec.seed,
                        seconds: spec.scenario_minutes * 60.0,
                        traffic: spec.scenario_traffic,
                        target_speed_mps: speed(scene),
                        // Traffic a little faster than the pilot, so vehicles stay ahead of
                        // it (at the road's limit they drive away and no event happens).
                        world_speed_limit_mps: Some(speed(scene) + 1.0),
                    });
                }
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> PlanSpec {
        PlanSpec {
            conditions: parse_conditions("all").expect("all"),
            models: vec![
                SteerModel::from_path("models/pilotnet.onnx".into()),
                SteerModel::from_path("models/pilotnet_modified.onnx".into()),
            ],
            brake: BrakeMode::Geometric,
            seed: 1,
            minutes: 5.0,
            traffic: 1.0,
            highway_speed_mps: 14.0,
            city_speed_mps: 6.0,
            scenario_scenes: vec!["highway-day-sunny".into()],
            scenario_minutes: 2.0,
            scenario_modes: vec![BrakeMode::Geometric, BrakeMode::Paper, BrakeMode::Off],
            scenario_traffic: 2.0,
        }
    }

    #[test]
    fn the_full_plan_is_eight_conditions_times_two_models_plus_the_scenarios() {
        let plan = build(&spec()).expect("plan");
        let autonomy = plan.iter().filter(|s| s.kind == Kind::Autonomy).count();
        let braking = plan.iter().filter(|s| s.kind == Kind::Braking).count();
        assert_eq!(autonomy, 16);
        assert_eq!(braking, 2 * 3);
        let names: std::collections::BTreeSet<String> = plan.iter().map(Session::name).collect();
        assert_eq!(names.len(), plan.len(), "session names are unique");
        let city = plan
            .iter()
            .find(|s| s.scene == "city-day-rain")
            .expect("city");
        assert_eq!(city.target_speed_mps, 6.0);
        assert_eq!(plan[0].target_speed_mps, 14.0);
        assert_eq!(plan[0].seconds, 300.0);
        assert_eq!(plan[0].model.label, "pilotnet");
    }

    #[test]
    fn bad_inputs_are_named() {
        assert_eq!(
            parse_conditions("highway-day-sunny,moon-day-rain"),
            Err(PlanError::Condition("moon-day-rain".into()))
        );
        let mut s = spec();
        s.minutes = 0.0;
        assert!(matches!(
            build(&s),
            Err(PlanError::NotPositive {
                field: "--minutes",
                ..
            })
        ));
        s.minutes = 5.0;
        s.models.clear();
        assert_eq!(build(&s), Err(PlanError::NoModel));
    }
}
