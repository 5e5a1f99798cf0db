//! The paper's driving conditions: road x time of day x weather.

use std::fmt;
use std::str::FromStr;

use crate::error::SimError;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Road {
    Highway,
    City,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum TimeOfDay {
    Day,
    Night,
}

/// `Sunny` and `Clear` are both dry: the paper says "sunny" by day and "clear" by night.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Weather {
    Sunny,
    Rain,
    Clear,
}

impl Weather {
    pub fn is_rain(self) -> bool {
        self == Weather::Rain
    }
}

macro_rules! named_enum {
    ($ty:ident, $what:literal, $expected:literal, $($var:ident => $name:literal),+) => {
        impl $ty {
            pub fn as_str(self) -> &'static str {
                match self { $($ty::$var => $name),+ }
            }
        }
        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }
        impl FromStr for $ty {
            type Err = SimError;
            fn from_str(s: &str) -> Result<Self, SimError> {
                match s.trim().to_ascii_lowercase().as_str() {
                    $($name => Ok($ty::$var),)+
                    _ => Err(SimError::Parse { what: $what, expected: $expected, found: s.to_string() }),
                }
            }
        }
    };
}

named_enum!(Road, "road", "highway|city", Highway => "highway", City => "city");
named_enum!(TimeOfDay, "time of day", "day|night", Day => "day", Night => "night");
named_enum!(Weather, "weather", "sunny|rain|clear", Sunny => "sunny", Rain => "rain", Clear => "clear");

/// One driving condition, written `road-time-weather`, e.g. `city-night-rain`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Condition {
    pub road: Road,
    pub time: TimeOfDay,
    pub weather: Weather,
}

impl Condition {
    pub const fn new(road: Road, time: TimeOfDay, weather: Weather) -> Self {
        Condition {
            road,
            time,
            weather,
        }
    }

    /// The eight conditions of the paper's closed-loop table, in its order.
    pub fn paper_eight() -> [Condition; 8] {
        use Road::*;
        use TimeOfDay::*;
        use Weather::*;
        [
            Condition::new(Highway, Day, Sunny),
            Condition::new(Highway, Day, Rain),
            Condition::new(Highway, Night, Clear),
            Condition::new(Highway, Night, Rain),
            Condition::new(City, Day, Sunny),
            Condition::new(City, Day, Rain),
            Condition::new(City, Night, Clear),
            Condition::new(City, Night, Rain),
        ]
    }

    /// Parses a comma list; `all` means [`Condition::paper_eight`].
    pub fn parse_list(s: &str) -> Result<Vec<Condition>, SimError> {
        if s.trim().eq_ignore_ascii_case("all") {
            return Ok(Condition::paper_eight().to_vec());
        }
        s.split(',')
            .filter(|p| !p.trim().is_empty())
            .map(str::parse)
            .collect()
    }
}

impl Default for Condition {
    fn default() -> Self {
        Condition::new(Road::Highway, TimeOfDay::Day, Weather::Sunny)
    }
}

impl fmt::Display for Condition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}-{}-{}", self.road, self.time, self.weather)
    }
}

impl FromStr for Condition {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        let parts: Vec<&str> = s.trim().split('-').collect();
        if parts.len() != 3 {
            return Err(SimError::Parse {
                what: "condition",
                expected: "road-time-weather, e.g. highway-day-sunny or city-night-rain",
                found: s.to_string(),
            });
        }
        Ok(Condition {
            road: parts[0].parse()?,
            time: parts[1].parse()?,
            weather: parts[2].parse()?,
        })
    }
}

/// What the traffic around the ego does, so braking can be tested.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scenario {
    /// Ordinary traffic; lead vehicles still slow down now and then.
    #[default]
    Free,
    /// A vehicle ahead in the ego lane brakes to a stop every so often.
    LeadVehicleStops,
    /// Vehicles from the next lane cut in ahead of the ego every so often.
    CutIn,
}

named_enum!(Scenario, "scenario", "free|lead-vehicle-stops|cut-in", Free => "free", LeadVehicleStops => "lead-vehicle-stops", CutIn => "cut-in");

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn round_trip_and_errors() {
        for c in Condition::paper_eight() {
            assert_eq!(c.to_string().parse::<Condition>().ok(), Some(c));
        }
        assert_eq!(Condition::parse_list("all").map(|v| v.len()).ok(), Some(8));
        let e = "city-dusk-rain"
            .parse::<Condition>()
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("dusk") && e.contains("day|night"), "{e}");
        assert!("highway".parse::<Condition>().is_err());
        assert_eq!("cut-in".parse::<Scenario>().ok(), Some(Scenario::CutIn));
    }
}
