//! The `dualdrive.*` keys of an ONNX model's `metadata_props` (docs/interfaces.md), parsed and
//! checked. Every error names the key, what was expected and what was found.

use std::collections::BTreeMap;

/// Prefix of every dualdrive metadata key.
pub const PREFIX: &str = "dualdrive.";

pub const KEY_TASK: &str = "dualdrive.task";
pub const KEY_MODEL_NAME: &str = "dualdrive.model_name";
pub const KEY_INPUT_LAYOUT: &str = "dualdrive.input_layout";
pub const KEY_INPUT_SHAPE: &str = "dualdrive.input_shape";
pub const KEY_INPUT_COLOR: &str = "dualdrive.input_color";
pub const KEY_INPUT_RESIZE: &str = "dualdrive.input_resize";
pub const KEY_INPUT_MEAN: &str = "dualdrive.input_mean";
pub const KEY_INPUT_STD: &str = "dualdrive.input_std";
pub const KEY_CLASSES: &str = "dualdrive.classes";
pub const KEY_ANCHORS: &str = "dualdrive.anchors";
pub const KEY_BOX_CODER_WEIGHTS: &str = "dualdrive.box_coder_weights";
pub const KEY_SCORE_ACTIVATION: &str = "dualdrive.score_activation";

/// Longest model name a command can carry (`FixedText<32>` minus a safety byte).
pub const MAX_MODEL_NAME_BYTES: usize = 31;

/// Why the metadata does not follow the contract.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetadataError {
    #[error("metadata key {key:?} is missing (expected {expected})")]
    Missing { key: &'static str, expected: String },
    #[error("metadata key {key:?} is {found:?}, expected {expected}")]
    Invalid {
        key: &'static str,
        expected: String,
        found: String,
    },
}

fn invalid(key: &'static str, expected: impl Into<String>, found: &str) -> MetadataError {
    MetadataError::Invalid {
        key,
        expected: expected.into(),
        found: found.to_string(),
    }
}

/// What the model computes, from `dualdrive.task`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    Steering,
    Detection,
}

impl Task {
    pub fn name(self) -> &'static str {
        match self {
            Task::Steering => "steering",
            Task::Detection => "detection",
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Colour of the model input, from `dualdrive.input_color`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputColor {
    /// One channel, gray = 0.299 R + 0.587 G + 0.114 B.
    Gray,
    /// Three channels R, G, B.
    Rgb,
}

impl InputColor {
    pub fn channels(self) -> usize {
        match self {
            InputColor::Gray => 1,
            InputColor::Rgb => 3,
        }
    }
}

/// How a model wants its input tensor made from a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct InputSpec {
    /// Channels, rows, columns of the NCHW input (batch is always 1).
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub color: InputColor,
    /// Per channel: input = (pixel / 255 - mean) / std.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl InputSpec {
    /// `[1, C, H, W]`.
    pub fn shape(&self) -> [usize; 4] {
        [1, self.channels, self.height, self.width]
    }

    pub fn len(&self) -> usize {
        self.channels * self.height * self.width
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The parsed common keys, plus every raw key for callers that need task-specific ones.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelMetadata {
    pub task: Task,
    pub model_name: String,
    pub input: InputSpec,
    /// Every `metadata_props` entry, keys as in the file.
    pub raw: BTreeMap<String, String>,
}

impl ModelMetadata {
    /// Parses the keys every dualdrive model carries.
    pub fn parse(raw: BTreeMap<String, String>) -> Result<Self, MetadataError> {
        let task = match require(&raw, KEY_TASK, "\"steering\" or \"detection\"")? {
            "steering" => Task::Steering,
            "detection" => Task::Detection,
            other => return Err(invalid(KEY_TASK, "\"steering\" or \"detection\"", other)),
        };
        let model_name = require(&raw, KEY_MODEL_NAME, "a short name such as \"pilotnet\"")?;
        if model_name.is_empty() || model_name.len() > MAX_MODEL_NAME_BYTES {
            return Err(invalid(
                KEY_MODEL_NAME,
                format!("1 to {MAX_MODEL_NAME_BYTES} bytes"),
                model_name,
            ));
        }
        let layout = require(&raw, KEY_INPUT_LAYOUT, "\"NCHW\"")?;
        if layout != "NCHW" {
            return Err(invalid(KEY_INPUT_LAYOUT, "\"NCHW\"", layout));
        }
        let shape_text = require(&raw, KEY_INPUT_SHAPE, "\"1,C,H,W\"")?;
        let shape: Vec<usize> = parse_list(KEY_INPUT_SHAPE, shape_text, "\"1,C,H,W\"")?;
        if shape.len() != 4 || shape[0] != 1 || shape[1..].contains(&0) {
            return Err(invalid(
                KEY_INPUT_SHAPE,
                "4 positive dimensions with batch 1, \"1,C,H,W\"",
                shape_text,
            ));
        }
        let color = match require(&raw, KEY_INPUT_COLOR, "\"gray\" or \"rgb\"")? {
            "gray" => InputColor::Gray,
            "rgb" => InputColor::Rgb,
            other => return Err(invalid(KEY_INPUT_COLOR, "\"gray\" or \"rgb\"", other)),
        };
        if shape[1] != color.channels() {
            return Err(invalid(
                KEY_INPUT_SHAPE,
                format!(
                    "{} channel(s) for input_color {:?}",
                    color.channels(),
                    raw[KEY_INPUT_COLOR]
                ),
                shape_text,
            ));
        }
        let resize = require(&raw, KEY_INPUT_RESIZE, "\"stretch\"")?;
        if resize != "stretch" {
            return Err(invalid(KEY_INPUT_RESIZE, "\"stretch\"", resize));
        }
        let per_channel = format!("{} comma-separated number(s), one per channel", shape[1]);
        let mean_text = require(&raw, KEY_INPUT_MEAN, &per_channel)?;
        let mean: Vec<f32> = parse_list(KEY_INPUT_MEAN, mean_text, &per_channel)?;
        if mean.len() != shape[1] || mean.iter().any(|m| !m.is_finite()) {
            return Err(invalid(KEY_INPUT_MEAN, per_channel, mean_text));
        }
        let std_text = require(&raw, KEY_INPUT_STD, &per_channel)?;
        let std: Vec<f32> = parse_list(KEY_INPUT_STD, std_text, &per_channel)?;
        if std.len() != shape[1] || std.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            return Err(invalid(
                KEY_INPUT_STD,
                format!("{per_channel}, each finite and > 0"),
                std_text,
            ));
        }
        let model_name = model_name.to_string();
        Ok(Self {
            task,
            model_name,
            input: InputSpec {
                channels: shape[1],
                height: shape[2],
                width: shape[3],
                color,
                mean,
                std,
            },
            raw,
        })
    }

    /// A raw key's value, or a `Missing` error describing what was expected.
    pub fn require(&self, key: &'static str, expected: &str) -> Result<&str, MetadataError> {
        require(&self.raw, key, expected)
    }

    /// A raw key's value, if present.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.raw.get(key).map(String::as_str)
    }

    /// The detection-specific keys (classes, anchors, box coder, activation).
    pub fn detection(&self) -> Result<DetectionMetadata, MetadataError> {
        DetectionMetadata::parse(self)
    }
}

fn require<'a>(
    raw: &'a BTreeMap<String, String>,
    key: &'static str,
    expected: &str,
) -> Result<&'a str, MetadataError> {
    raw.get(key)
        .map(|v| v.trim())
        .ok_or_else(|| MetadataError::Missing {
            key,
            expected: expected.to_string(),
        })
}

/// Parses a comma list of numbers; whitespace around items is allowed.
pub fn parse_list<T: std::str::FromStr>(
    key: &'static str,
    text: &str,
    expected: &str,
) -> Result<Vec<T>, MetadataError> {
    text.split(',')
        .map(|item| item.trim().parse::<T>())
        .collect::<Result<Vec<T>, _>>()
        .map_err(|_| invalid(key, expected, text))
}

/// torchvision `DefaultBoxGenerator` parameters, from `dualdrive.anchors`.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct AnchorSpec {
    /// `[h, w]` of every feature map, in head order.
    pub feature_maps: Vec<[usize; 2]>,
    /// `s_k`, one per feature map plus the final one used for `sqrt(s_k s_k+1)` of the last map
    /// (torchvision appends 1.0 when it computes the scales itself; a list one short gets 1.0
    /// appended the same way).
    pub scales: Vec<f64>,
    /// Extra aspect ratios per feature map (each adds two boxes per location).
    pub aspect_ratios: Vec<Vec<f64>>,
    /// Clamp anchor widths/heights to [0, 1].
    #[serde(default = "default_clip")]
    pub clip: bool,
}

fn default_clip() -> bool {
    true
}

impl AnchorSpec {
    /// Boxes per location of feature map `k`: 2 + 2 per aspect ratio.
    pub fn boxes_per_location(&self, k: usize) -> usize {
        2 + 2 * self.aspect_ratios.get(k).map_or(0, Vec::len)
    }

    /// Total anchors, `A`.
    pub fn count(&self) -> usize {
        self.feature_maps
            .iter()
            .enumerate()
            .map(|(k, [h, w])| h * w * self.boxes_per_location(k))
            .sum()
    }
}

/// Detection-specific metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionMetadata {
    /// Class names, index 0 = background.
    pub classes: Vec<String>,
    pub anchors: AnchorSpec,
    /// Box coder weights (wx, wy, ww, wh).
    pub box_coder_weights: [f32; 4],
}

impl DetectionMetadata {
    pub fn parse(meta: &ModelMetadata) -> Result<Self, MetadataError> {
        let classes_text =
            meta.require(KEY_CLASSES, "a comma list starting with \"background\"")?;
        let classes: Vec<String> = classes_text
            .split(',')
            .map(|c| c.trim().to_string())
            .collect();
        if classes.len() < 2 || classes[0] != "background" || classes.iter().any(String::is_empty) {
            return Err(invalid(
                KEY_CLASSES,
                "a comma list of at least 2 names, index 0 = \"background\"",
                classes_text,
            ));
        }
        let anchors_text = meta.require(
            KEY_ANCHORS,
            "JSON {\"feature_maps\": [[h, w], ...], \"scales\": [...], \"aspect_ratios\": [[...], ...], \"clip\": true}",
        )?;
        let mut anchors: AnchorSpec = serde_json::from_str(anchors_text).map_err(|e| {
            invalid(
                KEY_ANCHORS,
                format!("JSON with feature_maps, scales, aspect_ratios, clip ({e})"),
                anchors_text,
            )
        })?;
        let maps = anchors.feature_maps.len();
        if maps == 0 || anchors.feature_maps.iter().any(|[h, w]| *h == 0 || *w == 0) {
            return Err(invalid(
                KEY_ANCHORS,
                "at least one feature map, each [h, w] positive",
                anchors_text,
            ));
        }
        if anchors.aspect_ratios.len() != maps {
            return Err(invalid(
                KEY_ANCHORS,
                format!(
                    "one aspect_ratios list per feature map ({maps}), found {}",
                    anchors.aspect_ratios.len()
                ),
                anchors_text,
            ));
        }
        if anchors.scales.len() == maps {
            anchors.scales.push(1.0);
        }
        if anchors.scales.len() != maps + 1 {
            return Err(invalid(
                KEY_ANCHORS,
                format!(
                    "{} scales (one per feature map plus one), found {}",
                    maps + 1,
                    anchors.scales.len()
                ),
                anchors_text,
            ));
        }
        if anchors
            .scales
            .iter()
            .chain(anchors.aspect_ratios.iter().flatten())
            .any(|v| !v.is_finite() || *v <= 0.0)
        {
            return Err(invalid(
                KEY_ANCHORS,
                "scales and aspect ratios finite and > 0",
                anchors_text,
            ));
        }
        let weights_text = meta.get(KEY_BOX_CODER_WEIGHTS).unwrap_or("10,10,5,5");
        let weights: Vec<f32> = parse_list(
            KEY_BOX_CODER_WEIGHTS,
            weights_text,
            "4 numbers such as 10,10,5,5",
        )?;
        let box_coder_weights: [f32; 4] = match weights.as_slice() {
            [a, b, c, d] if weights.iter().all(|w| w.is_finite() && *w > 0.0) => [*a, *b, *c, *d],
            _ => {
                return Err(invalid(
                    KEY_BOX_CODER_WEIGHTS,
                    "4 positive numbers such as 10,10,5,5",
                    weights_text,
                ))
            }
        };
        let activation = meta.get(KEY_SCORE_ACTIVATION).unwrap_or("softmax").trim();
        if activation != "softmax" {
            return Err(invalid(KEY_SCORE_ACTIVATION, "\"softmax\"", activation));
        }
        Ok(Self {
            classes,
            anchors,
            box_coder_weights,
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn steering_raw() -> BTreeMap<String, String> {
        [
            (KEY_TASK, "steering"),
            (KEY_MODEL_NAME, "pilotnet"),
            (KEY_INPUT_LAYOUT, "NCHW"),
            (KEY_INPUT_SHAPE, "1,1,120,160"),
            (KEY_INPUT_COLOR, "gray"),
            (KEY_INPUT_RESIZE, "stretch"),
            (KEY_INPUT_MEAN, "0.5"),
            (KEY_INPUT_STD, "0.25"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
    }

    #[test]
    fn parses_a_steering_model() {
        let meta = ModelMetadata::parse(steering_raw()).expect("valid");
        assert_eq!(meta.task, Task::Steering);
        assert_eq!(meta.model_name, "pilotnet");
        assert_eq!(meta.input.shape(), [1, 1, 120, 160]);
        assert_eq!(meta.input.color, InputColor::Gray);
        assert_eq!(meta.input.mean, vec![0.5]);
        assert_eq!(meta.input.std, vec![0.25]);
    }

    #[test]
    fn names_the_missing_key() {
        let mut raw = steering_raw();
        raw.remove(KEY_INPUT_STD);
        let err = ModelMetadata::parse(raw).unwrap_err();
        assert!(matches!(err, MetadataError::Missing { key, .. } if key == KEY_INPUT_STD));
        assert!(err.to_string().contains("dualdrive.input_std"));
    }

    #[test]
    fn refuses_inconsistent_values() {
        for (key, value) in [
            (KEY_INPUT_SHAPE, "1,3,120,160"), // gray needs 1 channel
            (KEY_INPUT_SHAPE, "2,1,120,160"),
            (KEY_INPUT_SHAPE, "1,1,120"),
            (KEY_INPUT_SHAPE, "one"),
            (KEY_INPUT_MEAN, "0.5,0.5"),
            (KEY_INPUT_STD, "0"),
            (KEY_INPUT_LAYOUT, "NHWC"),
            (KEY_TASK, "segmentation"),
            (KEY_MODEL_NAME, "a_name_that_is_much_longer_than_31_bytes"),
        ] {
            let mut raw = steering_raw();
            raw.insert(key.to_string(), value.to_string());
            let err = ModelMetadata::parse(raw).unwrap_err();
            let text = err.to_string();
            assert!(text.contains(key), "{text}");
            assert!(text.contains(value), "{text}");
        }
    }

    fn detection_raw() -> BTreeMap<String, String> {
        let mut raw = steering_raw();
        for (k, v) in [
            (KEY_TASK, "detection"),
            (KEY_INPUT_SHAPE, "1,3,120,160"),
            (KEY_INPUT_COLOR, "rgb"),
            (KEY_INPUT_MEAN, "0.5,0.5,0.5"),
            (KEY_INPUT_STD, "0.5,0.5,0.5"),
            (KEY_CLASSES, "background,car,truck"),
            (
                KEY_ANCHORS,
                r#"{"feature_maps": [[8, 10], [4, 5]], "scales": [0.2, 0.5, 0.95], "aspect_ratios": [[2, 3], [2]], "clip": true}"#,
            ),
            (KEY_BOX_CODER_WEIGHTS, "10,10,5,5"),
            (KEY_SCORE_ACTIVATION, "softmax"),
        ] {
            raw.insert(k.to_string(), v.to_string());
        }
        raw
    }

    #[test]
    fn parses_detection_keys() {
        let meta = ModelMetadata::parse(detection_raw()).expect("valid");
        let det = meta.detection().expect("valid detection");
        assert_eq!(det.classes, vec!["background", "car", "truck"]);
        assert_eq!(det.anchors.count(), 8 * 10 * 6 + 4 * 5 * 4);
        assert_eq!(det.box_coder_weights, [10.0, 10.0, 5.0, 5.0]);
    }

    #[test]
    fn short_scales_get_torchvisions_final_one() {
        let mut raw = detection_raw();
        raw.insert(
            KEY_ANCHORS.to_string(),
            r#"{"feature_maps": [[8, 10], [4, 5]], "scales": [0.2, 0.5], "aspect_ratios": [[2, 3], [2]]}"#
                .to_string(),
        );
        let det = ModelMetadata::parse(raw).unwrap().detection().unwrap();
        assert_eq!(det.anchors.scales, vec![0.2, 0.5, 1.0]);
        assert!(det.anchors.clip);
    }

    #[test]
    fn refuses_bad_detection_keys() {
        for (key, value) in [
            (KEY_CLASSES, "car,truck"),
            (KEY_ANCHORS, "{not json"),
            (
                KEY_ANCHORS,
                r#"{"feature_maps": [[8, 10]], "scales": [0.2, 0.5, 0.7, 0.9], "aspect_ratios": [[2]]}"#,
            ),
            (
                KEY_ANCHORS,
                r#"{"feature_maps": [[8, 10]], "scales": [0.2, 0.5], "aspect_ratios": [[2], [3]]}"#,
            ),
            (KEY_BOX_CODER_WEIGHTS, "10,10,5"),
            (KEY_SCORE_ACTIVATION, "sigmoid"),
        ] {
            let mut raw = detection_raw();
            raw.insert(key.to_string(), value.to_string());
            let err = ModelMetadata::parse(raw).unwrap().detection().unwrap_err();
            assert!(err.to_string().contains(key), "{err}");
        }
    }
}
