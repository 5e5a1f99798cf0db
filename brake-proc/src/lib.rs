//! Braking for dualdrive: MobileNet-SSD post-processing (anchors, box decoding, softmax, NMS),
//! the ego-lane filter, monocular distance, time to collision, and the brake decision in the
//! paper's mode and the geometric mode. The process itself is `src/main.rs`.

pub mod decide;
pub mod detect;
pub mod geometry;
pub mod lane;
pub mod publish;
pub mod ttc;

pub use decide::{Decider, Decision, DecisionConfig, DEFAULT_PAPER_REACH_M};
pub use detect::{
    add_second_look, generate_anchors, Anchor, BoxF, ClassScores, Detection, PostConfig,
    Postprocessor, SecondLookFusion, SUPPORT_IOU,
};
pub use geometry::{Camera, EstimateConfig};
pub use lane::{EgoPath, LaneRegion};
pub use publish::{detection_list, lane_polygon};
pub use ttc::{TrackConfig, Tracker};

/// Class names that count as vehicles by default.
pub const DEFAULT_VEHICLE_CLASSES: &str = "car,truck,bus,van,motorcycle,vehicle";

/// Why the detector's classes do not fit the vehicle list.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("none of the model's classes {classes:?} is a vehicle class of {wanted:?} (set --vehicle-classes)")]
pub struct NoVehicleClass {
    pub classes: Vec<String>,
    pub wanted: Vec<String>,
}

/// Per class index: whether it is one of `wanted` (never index 0, background).
pub fn vehicle_mask(classes: &[String], wanted: &[String]) -> Result<Vec<bool>, NoVehicleClass> {
    let mask: Vec<bool> = classes
        .iter()
        .enumerate()
        .map(|(i, c)| i > 0 && wanted.iter().any(|w| w.eq_ignore_ascii_case(c)))
        .collect();
    if mask.iter().any(|&k| k) {
        Ok(mask)
    } else {
        Err(NoVehicleClass {
            classes: classes.to_vec(),
            wanted: wanted.to_vec(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn strings(s: &str) -> Vec<String> {
        s.split(',').map(str::to_string).collect()
    }

    #[test]
    fn vehicle_mask_picks_named_classes() {
        let classes = strings("background,car,person,Truck");
        let mask = vehicle_mask(&classes, &strings(DEFAULT_VEHICLE_CLASSES)).unwrap();
        assert_eq!(mask, vec![false, true, false, true]);
        assert!(vehicle_mask(&strings("background,person"), &strings("car")).is_err());
        // "background" itself never counts.
        assert!(vehicle_mask(&strings("background,person"), &strings("background")).is_err());
    }
}
