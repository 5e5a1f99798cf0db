//! Detector post-processing in Rust (the ONNX export has none): anchors as torchvision's
//! `DefaultBoxGenerator` makes them, box decoding as its SSD `BoxCoder`, softmax scores, score
//! threshold and per-class non-maximum suppression as `SSD.postprocess_detections` - or, for
//! braking, one "vehicle" score per anchor (the kept classes' probabilities summed) and one NMS
//! over all of them ([`ClassScores::Merged`]).
//!
//! Coordinates are normalised to the model input (0..1 left→right, top→bottom); since the input
//! is a stretch of the whole frame, they are also normalised frame coordinates.

use inference::AnchorSpec;

/// torchvision's `bbox_xform_clip`: dw/dh are clamped to log(1000/16) before `exp`.
pub const BBOX_XFORM_CLIP: f32 = 4.135_166_6; // ln(1000 / 16)

/// An anchor: centre and size, normalised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anchor {
    pub cx: f32,
    pub cy: f32,
    pub w: f32,
    pub h: f32,
}

/// An axis-aligned box, normalised corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxF {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
}

impl BoxF {
    pub fn width(&self) -> f32 {
        (self.x2 - self.x1).max(0.0)
    }

    pub fn height(&self) -> f32 {
        (self.y2 - self.y1).max(0.0)
    }

    pub fn area(&self) -> f32 {
        self.width() * self.height()
    }

    /// Intersection over union; 0 for empty boxes.
    pub fn iou(&self, other: &BoxF) -> f32 {
        let w = (self.x2.min(other.x2) - self.x1.max(other.x1)).max(0.0);
        let h = (self.y2.min(other.y2) - self.y1.max(other.y1)).max(0.0);
        let inter = w * h;
        let union = self.area() + other.area() - inter;
        if union <= 0.0 {
            0.0
        } else {
            inter / union
        }
    }

    /// Bottom-centre: where the vehicle touches the road.
    pub fn bottom_centre(&self) -> (f32, f32) {
        (0.5 * (self.x1 + self.x2), self.y2)
    }
}

/// One detection after NMS.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Class index into the model's `dualdrive.classes` (0 = background never appears).
    pub class: usize,
    pub score: f32,
    pub bbox: BoxF,
}

/// All anchors in the order the head emits them: per feature map, per location (row-major), per
/// width/height pair (`s_k`, `sqrt(s_k s_k+1)`, then `(s_k sqrt r, s_k / sqrt r)` and
/// `(s_k / sqrt r, s_k sqrt r)` for each ratio `r`), sizes clamped to [0, 1] when `clip`.
pub fn generate_anchors(spec: &AnchorSpec) -> Vec<Anchor> {
    let mut anchors = Vec::with_capacity(spec.count());
    for (k, &[fh, fw]) in spec.feature_maps.iter().enumerate() {
        let s_k = spec.scales[k];
        let s_prime = (s_k * spec.scales[k + 1]).sqrt();
        let mut pairs = vec![(s_k, s_k), (s_prime, s_prime)];
        for &ratio in spec.aspect_ratios.get(k).map_or(&[][..], Vec::as_slice) {
            let sq = ratio.sqrt();
            let (w, h) = (s_k * sq, s_k / sq);
            pairs.push((w, h));
            pairs.push((h, w));
        }
        if spec.clip {
            for pair in &mut pairs {
                pair.0 = pair.0.clamp(0.0, 1.0);
                pair.1 = pair.1.clamp(0.0, 1.0);
            }
        }
        for i in 0..fh {
            // torchvision computes the shifts in float32.
            let cy = (i as f32 + 0.5) / fh as f32;
            for j in 0..fw {
                let cx = (j as f32 + 0.5) / fw as f32;
                for &(w, h) in &pairs {
                    anchors.push(Anchor {
                        cx,
                        cy,
                        w: w as f32,
                        h: h as f32,
                    });
                }
            }
        }
    }
    anchors
}

/// Decodes one regression `(dx, dy, dw, dh)` against its anchor (torchvision
/// `BoxCoder.decode_single`), clipped to the image.
pub fn decode_box(anchor: &Anchor, rel: &[f32], weights: &[f32; 4]) -> BoxF {
    let dx = rel[0] / weights[0];
    let dy = rel[1] / weights[1];
    let dw = (rel[2] / weights[2]).min(BBOX_XFORM_CLIP);
    let dh = (rel[3] / weights[3]).min(BBOX_XFORM_CLIP);
    let cx = dx * anchor.w + anchor.cx;
    let cy = dy * anchor.h + anchor.cy;
    let w = dw.exp() * anchor.w;
    let h = dh.exp() * anchor.h;
    BoxF {
        x1: (cx - 0.5 * w).clamp(0.0, 1.0),
        y1: (cy - 0.5 * h).clamp(0.0, 1.0),
        x2: (cx + 0.5 * w).clamp(0.0, 1.0),
        y2: (cy + 0.5 * h).clamp(0.0, 1.0),
    }
}

/// Numerically stable softmax of `logits` into `out`. Non-finite logits give all-zero scores
/// (nothing detected) rather than NaN.
pub fn softmax(logits: &[f32], out: &mut [f32]) {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() || logits.iter().any(|v| v.is_nan()) {
        out.fill(0.0);
        return;
    }
    let mut sum = 0.0;
    for (o, &l) in out.iter_mut().zip(logits) {
        *o = (l - max).exp();
        sum += *o;
    }
    for o in out.iter_mut() {
        *o /= sum;
    }
}

/// Greedy NMS in place: sorts by score (descending) and keeps a box only when its IoU with every
/// kept box is at most `iou_threshold`.
pub fn nms(detections: &mut Vec<Detection>, iou_threshold: f32) {
    detections.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept = 0;
    for i in 0..detections.len() {
        let candidate = detections[i];
        if detections[..kept]
            .iter()
            .all(|k| k.bbox.iou(&candidate.bbox) <= iou_threshold)
        {
            detections[kept] = candidate;
            kept += 1;
        }
    }
    detections.truncate(kept);
}

/// How an anchor's class probabilities become detections.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClassScores {
    /// One candidate per kept class, scored by that class's probability, NMS per class
    /// (torchvision's `SSD.postprocess_detections`). The default.
    #[default]
    PerClass,
    /// One candidate per anchor, scored by the summed probability of the kept classes (for
    /// braking a car and a truck are both "a vehicle"), labelled with the likelier of them, one
    /// NMS over all. An anchor split between car and truck (0.3 / 0.3) is a confident vehicle
    /// here and two weak candidates per class: on sim-v5's held-out drives this found more of
    /// the in-lane vehicles within 40 m at the same precision there with the previous 120x160
    /// detector (score >= 0.5: recall 0.748 -> 0.770, precision 0.952 -> 0.955).
    Merged,
}

/// How far (normalised to the window) a box may come to the window's edge and still count as
/// whole: a box cut by the window's edge shows part of a vehicle that the full frame sees whole.
pub const WINDOW_EDGE_MARGIN: f32 = 0.01;

/// How a second look's boxes join the full frame's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SecondLookFusion {
    /// A box of the second look joins only where the first look saw something too: a
    /// first-look candidate scoring above this overlaps it (IoU >= [`SUPPORT_IOU`]). 0 lets
    /// every box join. Why: the magnified view also sees vehicles in road texture that the
    /// full frame does not score at all (a dark wet patch on a rainy night road read as a car
    /// 7 m ahead, 0.74, for two to four frames, where the full frame had no candidate over it
    /// even down to 0.05), and each such phantom was a false brake event; the vehicles the
    /// second look adds are mostly ones the first look scored too low (0.1-0.5), not ones it
    /// missed outright (sim-v5's held-out drives, score 0.5: recall 0.965 with or without
    /// support, phantom frames 22 -> 13 of 8,076).
    pub support_score: f32,
}

impl Default for SecondLookFusion {
    fn default() -> Self {
        Self { support_score: 0.1 }
    }
}

/// IoU at which a first-look candidate supports a second-look box (see [`SecondLookFusion`]).
pub const SUPPORT_IOU: f32 = 0.3;

/// Adds the detections of a second look at `window` of the frame (boxes normalised to the
/// window's input) to the full frame's `detections`, then suppresses the overlaps between the
/// two looks (one NMS over all with [`ClassScores::Merged`], per class otherwise) and keeps the
/// `max_detections` best. Boxes cut by the window's edge are dropped (the full frame has them),
/// and so are boxes without the first look's support: `support` holds the full frame's
/// candidates down to `fusion.support_score` (see [`SecondLookFusion`]).
pub fn add_second_look(
    detections: &mut Vec<Detection>,
    support: &[Detection],
    zoomed: &[Detection],
    window: &inference::Region,
    config: &PostConfig,
    fusion: &SecondLookFusion,
) {
    let (w, h) = (window.x2 - window.x1, window.y2 - window.y1);
    let m = WINDOW_EDGE_MARGIN;
    let supported = |b: &BoxF| {
        fusion.support_score <= 0.0
            || support
                .iter()
                .any(|s| s.score > fusion.support_score && s.bbox.iou(b) >= SUPPORT_IOU)
    };
    detections.extend(
        zoomed
            .iter()
            .filter(|d| {
                d.bbox.x1 > m && d.bbox.y1 > m && d.bbox.x2 < 1.0 - m && d.bbox.y2 < 1.0 - m
            })
            .map(|d| Detection {
                bbox: BoxF {
                    x1: window.x1 + d.bbox.x1 * w,
                    y1: window.y1 + d.bbox.y1 * h,
                    x2: window.x1 + d.bbox.x2 * w,
                    y2: window.y1 + d.bbox.y2 * h,
                },
                ..*d
            })
            .filter(|d| supported(&d.bbox)),
    );
    match config.class_scores {
        ClassScores::Merged => nms(detections, config.iou_threshold),
        ClassScores::PerClass => {
            // Group by class (stable), suppress within each group, then best first again.
            detections.sort_by_key(|d| d.class);
            let mut fused = Vec::with_capacity(detections.len());
            for class in detections.chunk_by(|a, b| a.class == b.class) {
                let mut group = class.to_vec();
                nms(&mut group, config.iou_threshold);
                fused.extend(group);
            }
            *detections = fused;
            detections.sort_by(|x, y| y.score.total_cmp(&x.score));
        }
    }
    detections.truncate(config.max_detections);
}

/// Settings of [`Postprocessor`].
#[derive(Debug, Clone, PartialEq)]
pub struct PostConfig {
    /// Per-class candidates or one merged vehicle candidate per anchor.
    pub class_scores: ClassScores,
    /// Keep detections whose softmax score is above this.
    pub score_threshold: f32,
    /// NMS IoU threshold (per class, or over all with [`ClassScores::Merged`]).
    pub iou_threshold: f32,
    /// At most this many candidates per class (or in all, merged) enter NMS (torchvision
    /// `topk_candidates`).
    pub top_k: usize,
    /// At most this many detections in all, best first (torchvision `detections_per_img`).
    pub max_detections: usize,
}

impl Default for PostConfig {
    fn default() -> Self {
        Self {
            class_scores: ClassScores::default(),
            score_threshold: 0.5,
            iou_threshold: 0.45,
            top_k: 400,
            max_detections: 200,
        }
    }
}

/// Decodes, scores, thresholds and suppresses one frame's raw outputs, reusing its buffers.
#[derive(Debug, Clone)]
pub struct Postprocessor {
    anchors: Vec<Anchor>,
    weights: [f32; 4],
    classes: usize,
    /// Which classes to keep (index 0, background, never).
    keep_class: Vec<bool>,
    config: PostConfig,
    scores: Vec<f32>,
    candidates: Vec<Detection>,
}

impl Postprocessor {
    pub fn new(
        anchors: Vec<Anchor>,
        weights: [f32; 4],
        keep_class: Vec<bool>,
        config: PostConfig,
    ) -> Self {
        let classes = keep_class.len();
        Self {
            scores: vec![0.0; anchors.len() * classes],
            candidates: Vec::with_capacity(config.top_k),
            anchors,
            weights,
            classes,
            keep_class,
            config,
        }
    }

    pub fn anchors(&self) -> &[Anchor] {
        &self.anchors
    }

    pub fn config(&self) -> &PostConfig {
        &self.config
    }

    /// `cls_logits` is `[A, C]`, `bbox_regression` `[A, 4]`, both flattened. Detections of the
    /// kept classes are written to `out`, best first.
    pub fn run(&mut self, cls_logits: &[f32], bbox_regression: &[f32], out: &mut Vec<Detection>) {
        self.run_above(
            self.config.score_threshold,
            cls_logits,
            bbox_regression,
            out,
        );
    }

    /// [`Self::run`] keeping candidates scored above `score_threshold` instead of the
    /// configured one. Greedy NMS handles the boxes best first, so the detections above the
    /// configured threshold are the same as [`Self::run`]'s when this threshold is lower; the
    /// rest are the weak candidates a second look asks for support (see [`SecondLookFusion`]).
    pub fn run_above(
        &mut self,
        score_threshold: f32,
        cls_logits: &[f32],
        bbox_regression: &[f32],
        out: &mut Vec<Detection>,
    ) {
        out.clear();
        let c = self.classes;
        let a = self.anchors.len();
        if cls_logits.len() != a * c || bbox_regression.len() != a * 4 {
            return;
        }
        for (logits, scores) in cls_logits
            .chunks_exact(c)
            .zip(self.scores.chunks_exact_mut(c))
        {
            softmax(logits, scores);
        }
        match self.config.class_scores {
            ClassScores::PerClass => {
                for class in 1..c {
                    if !self.keep_class[class] {
                        continue;
                    }
                    self.candidates.clear();
                    for index in 0..a {
                        let score = self.scores[index * c + class];
                        self.push_candidate(index, class, score, score_threshold, bbox_regression);
                    }
                    self.suppress(out);
                }
            }
            ClassScores::Merged => {
                self.candidates.clear();
                for index in 0..a {
                    let probs = &self.scores[index * c..index * c + c];
                    let (mut score, mut class, mut best) = (0.0f32, 0usize, f32::NEG_INFINITY);
                    for (k, &p) in probs.iter().enumerate().skip(1) {
                        if self.keep_class[k] {
                            score += p;
                            if p > best {
                                (class, best) = (k, p);
                            }
                        }
                    }
                    if class != 0 {
                        self.push_candidate(index, class, score, score_threshold, bbox_regression);
                    }
                }
                self.suppress(out);
            }
        }
        out.sort_by(|x, y| y.score.total_cmp(&x.score));
        out.truncate(self.config.max_detections);
    }

    /// Adds anchor `index`'s decoded box as a candidate of `class` if `score` passes.
    fn push_candidate(
        &mut self,
        index: usize,
        class: usize,
        score: f32,
        score_threshold: f32,
        bbox_regression: &[f32],
    ) {
        if score > score_threshold {
            let rel = &bbox_regression[index * 4..index * 4 + 4];
            self.candidates.push(Detection {
                class,
                score,
                bbox: decode_box(&self.anchors[index], rel, &self.weights),
            });
        }
    }

    /// Keeps the `top_k` best candidates, suppresses overlaps and appends the rest to `out`.
    fn suppress(&mut self, out: &mut Vec<Detection>) {
        if self.candidates.len() > self.config.top_k {
            self.candidates
                .select_nth_unstable_by(self.config.top_k, |x, y| y.score.total_cmp(&x.score));
            self.candidates.truncate(self.config.top_k);
        }
        nms(&mut self.candidates, self.config.iou_threshold);
        out.extend_from_slice(&self.candidates);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(json: &str) -> AnchorSpec {
        serde_json_like(json)
    }

    /// Builds an AnchorSpec the way inference's metadata parser would (scales padded).
    fn serde_json_like(json: &str) -> AnchorSpec {
        let mut raw = inference::synthetic::detector_metadata(8, 8, "background,car", json);
        raw.insert("dualdrive.model_name".into(), "t".into());
        inference::ModelMetadata::parse(raw)
            .unwrap()
            .detection()
            .unwrap()
            .anchors
    }

    #[test]
    fn anchors_follow_default_box_generator_order_and_sizes() {
        let s = spec(
            r#"{"feature_maps": [[2, 3], [1, 1]], "scales": [0.2, 0.5, 0.8], "aspect_ratios": [[2], []], "clip": true}"#,
        );
        let anchors = generate_anchors(&s);
        assert_eq!(anchors.len(), 2 * 3 * 4 + 2);
        // First location of map 0: centre (0.5/3, 0.5/2); pairs s, sqrt(s s'), (s√2, s/√2), (s/√2, s√2).
        let a = &anchors[..4];
        for anchor in a {
            assert!((anchor.cx - 0.5 / 3.0).abs() < 1e-7 && (anchor.cy - 0.25).abs() < 1e-7);
        }
        assert!((a[0].w - 0.2).abs() < 1e-7 && (a[0].h - 0.2).abs() < 1e-7);
        let sp = (0.2f64 * 0.5).sqrt() as f32;
        assert!((a[1].w - sp).abs() < 1e-7 && (a[1].h - sp).abs() < 1e-7);
        let r = 2f64.sqrt();
        assert!(
            (a[2].w - (0.2 * r) as f32).abs() < 1e-7 && (a[2].h - (0.2 / r) as f32).abs() < 1e-7
        );
        assert!(
            (a[3].w - (0.2 / r) as f32).abs() < 1e-7 && (a[3].h - (0.2 * r) as f32).abs() < 1e-7
        );
        // Row-major: the second location is the next column.
        assert!((anchors[4].cx - 1.5 / 3.0).abs() < 1e-7 && (anchors[4].cy - 0.25).abs() < 1e-7);
        // Second row starts at location 3.
        assert!((anchors[12].cy - 0.75).abs() < 1e-7);
        // Map 1: one location, s = 0.5 and sqrt(0.5 * 0.8).
        let last = &anchors[24..];
        assert!((last[0].cx - 0.5).abs() < 1e-7 && (last[0].w - 0.5).abs() < 1e-7);
        assert!((last[1].w - (0.4f64).sqrt() as f32).abs() < 1e-7);
    }

    #[test]
    fn clip_limits_anchor_sizes() {
        let clipped = spec(
            r#"{"feature_maps": [[1, 1]], "scales": [0.9, 1.0], "aspect_ratios": [[3]], "clip": true}"#,
        );
        let free = spec(
            r#"{"feature_maps": [[1, 1]], "scales": [0.9, 1.0], "aspect_ratios": [[3]], "clip": false}"#,
        );
        assert!(generate_anchors(&clipped)
            .iter()
            .all(|a| a.w <= 1.0 && a.h <= 1.0));
        assert!(generate_anchors(&free).iter().any(|a| a.w > 1.0));
    }

    #[test]
    fn decoding_zero_regression_gives_the_anchor() {
        let anchor = Anchor {
            cx: 0.5,
            cy: 0.4,
            w: 0.2,
            h: 0.1,
        };
        let b = decode_box(&anchor, &[0.0; 4], &[10.0, 10.0, 5.0, 5.0]);
        assert!((b.x1 - 0.4).abs() < 1e-6 && (b.x2 - 0.6).abs() < 1e-6);
        assert!((b.y1 - 0.35).abs() < 1e-6 && (b.y2 - 0.45).abs() < 1e-6);
    }

    #[test]
    fn decoding_applies_weights_and_clamps() {
        let anchor = Anchor {
            cx: 0.5,
            cy: 0.5,
            w: 0.2,
            h: 0.2,
        };
        let weights = [10.0, 10.0, 5.0, 5.0];
        // dx = 1/10 of the width to the right, dw = ln 2 → twice as wide.
        let b = decode_box(&anchor, &[1.0, 0.0, 5.0 * 2f32.ln(), 0.0], &weights);
        assert!((0.5 * (b.x1 + b.x2) - 0.52).abs() < 1e-6);
        assert!((b.width() - 0.4).abs() < 1e-6);
        // A huge dw is clamped to exp(ln(1000/16)) = 62.5 x, then clipped to the image.
        let b = decode_box(&anchor, &[0.0, 0.0, 1000.0, 0.0], &weights);
        assert_eq!((b.x1, b.x2), (0.0, 1.0));
        assert!((b.height() - 0.2).abs() < 1e-6);
    }

    #[test]
    fn softmax_is_stable_and_safe() {
        let mut out = [0.0; 3];
        softmax(&[1000.0, 1000.0, 1000.0], &mut out);
        assert!(out.iter().all(|v| (v - 1.0 / 3.0).abs() < 1e-6));
        softmax(&[0.0, 2f32.ln(), 0.0], &mut out);
        assert!((out[1] - 0.5).abs() < 1e-6);
        softmax(&[f32::NAN, 0.0, 0.0], &mut out);
        assert_eq!(out, [0.0; 3]);
    }

    fn det(class: usize, score: f32, x1: f32, x2: f32) -> Detection {
        Detection {
            class,
            score,
            bbox: BoxF {
                x1,
                y1: 0.0,
                x2,
                y2: 1.0,
            },
        }
    }

    #[test]
    fn nms_keeps_the_best_of_overlapping_boxes() {
        let mut d = vec![
            det(1, 0.6, 0.0, 0.5),
            det(1, 0.9, 0.05, 0.55),
            det(1, 0.8, 0.6, 0.9),
        ];
        nms(&mut d, 0.45);
        let scores: Vec<f32> = d.iter().map(|x| x.score).collect();
        assert_eq!(scores, vec![0.9, 0.8]);
        // A looser threshold keeps the overlapping box too (IoU 0.818).
        let mut d = vec![det(1, 0.6, 0.0, 0.5), det(1, 0.9, 0.05, 0.55)];
        nms(&mut d, 0.85);
        assert_eq!(d.len(), 2);
    }

    #[test]
    fn iou_of_known_boxes() {
        let a = BoxF {
            x1: 0.0,
            y1: 0.0,
            x2: 2.0,
            y2: 2.0,
        };
        let b = BoxF {
            x1: 1.0,
            y1: 1.0,
            x2: 3.0,
            y2: 3.0,
        };
        assert!((a.iou(&b) - 1.0 / 7.0).abs() < 1e-6);
        assert_eq!(
            a.iou(&BoxF {
                x1: 5.0,
                y1: 5.0,
                x2: 6.0,
                y2: 6.0
            }),
            0.0
        );
    }

    #[test]
    fn postprocessing_is_per_class_and_skips_unkept_classes() {
        // 3 anchors, classes background, car, person.
        let anchors = vec![
            Anchor {
                cx: 0.3,
                cy: 0.5,
                w: 0.2,
                h: 0.2,
            },
            Anchor {
                cx: 0.31,
                cy: 0.5,
                w: 0.2,
                h: 0.2,
            },
            Anchor {
                cx: 0.7,
                cy: 0.5,
                w: 0.2,
                h: 0.2,
            },
        ];
        let mut post = Postprocessor::new(
            anchors,
            [10.0, 10.0, 5.0, 5.0],
            vec![false, true, false],
            PostConfig {
                class_scores: ClassScores::PerClass,
                ..PostConfig::default()
            },
        );
        let cls = [
            0.0, 3.0, 0.0, // car, strong
            0.0, 2.5, 0.0, // car, overlaps the first: suppressed
            0.0, 0.0, 4.0, // person: not kept
        ];
        let mut out = Vec::new();
        post.run(&cls, &[0.0; 12], &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].class, 1);
        assert!((out[0].bbox.x1 - 0.2).abs() < 1e-6);
        // Wrong-sized inputs give nothing rather than a panic.
        post.run(&cls[..6], &[0.0; 12], &mut out);
        assert!(out.is_empty());
    }

    fn three_anchors() -> Vec<Anchor> {
        [0.3, 0.31, 0.7]
            .into_iter()
            .map(|cx| Anchor {
                cx,
                cy: 0.5,
                w: 0.2,
                h: 0.2,
            })
            .collect()
    }

    #[test]
    fn merged_scores_sum_the_vehicle_classes_and_suppress_across_them() {
        // Classes background, car, truck, person; car and truck are vehicles.
        let keep = vec![false, true, true, false];
        // Anchor 0: split between car and truck (0.35 each): neither passes 0.5 alone.
        // Anchor 1: overlaps anchor 0, a weaker vehicle (0.55, suppressed). Anchor 2: a person, never kept.
        let ln = f32::ln;
        let cls = [
            ln(0.3),
            ln(0.36),
            ln(0.34),
            ln(1e-6),
            ln(0.45),
            ln(0.15),
            ln(0.4),
            ln(1e-6),
            ln(0.05),
            ln(1e-6),
            ln(1e-6),
            ln(0.95),
        ];
        let mut out = Vec::new();
        let config = |class_scores| PostConfig {
            class_scores,
            ..PostConfig::default()
        };
        let mut per_class = Postprocessor::new(
            three_anchors(),
            [10.0, 10.0, 5.0, 5.0],
            keep.clone(),
            config(ClassScores::PerClass),
        );
        per_class.run(&cls, &[0.0; 12], &mut out);
        assert!(out.is_empty(), "no single class reaches 0.5: {out:?}");

        let mut merged = Postprocessor::new(
            three_anchors(),
            [10.0, 10.0, 5.0, 5.0],
            keep,
            config(ClassScores::Merged),
        );
        merged.run(&cls, &[0.0; 12], &mut out);
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(
            out[0].class, 1,
            "labelled with the likelier class (car 0.36 > truck 0.34)"
        );
        assert!((out[0].score - 0.70).abs() < 1e-5, "{}", out[0].score);
        assert!(
            (out[0].bbox.x1 - 0.2).abs() < 1e-6,
            "anchor 0 wins over anchor 1"
        );
        // A frame of background only gives nothing, and wrong-sized inputs give nothing.
        let background: Vec<f32> = (0..12)
            .map(|i| if i % 4 == 0 { 5.0 } else { 0.0 })
            .collect();
        merged.run(&background, &[0.0; 12], &mut out);
        assert!(out.is_empty());
        merged.run(&cls[..8], &[0.0; 12], &mut out);
        assert!(out.is_empty());
    }

    fn boxed(class: usize, score: f32, [x1, y1, x2, y2]: [f32; 4]) -> Detection {
        Detection {
            class,
            score,
            bbox: BoxF { x1, y1, x2, y2 },
        }
    }

    /// The second look's window in these tests: the frame's centre, 2x.
    fn test_window() -> inference::Region {
        inference::Region {
            x1: 0.25,
            y1: 0.2,
            x2: 0.75,
            y2: 0.7,
        }
    }

    /// A second look without the support rule.
    fn every_box() -> SecondLookFusion {
        SecondLookFusion { support_score: 0.0 }
    }

    #[test]
    fn a_second_look_maps_its_boxes_into_the_frame_and_fuses_with_the_first() {
        let every_box = every_box();
        let window = test_window();
        // Full frame: a near car low in the image, and a weak far one at the centre.
        let full = vec![
            boxed(1, 0.9, [0.3, 0.6, 0.7, 0.95]),
            boxed(1, 0.55, [0.45, 0.40, 0.55, 0.50]),
        ];
        let zoomed = vec![
            // The far car, magnified: (0.4, 0.4, 0.6, 0.6) of the window = (0.45, 0.4, 0.55, 0.5).
            boxed(1, 0.8, [0.4, 0.4, 0.6, 0.6]),
            // A car only the magnified view finds.
            boxed(2, 0.7, [0.1, 0.1, 0.2, 0.2]),
            // The near car cut by the window's lower edge: dropped.
            boxed(1, 0.95, [0.1, 0.8, 0.9, 1.0]),
        ];
        for class_scores in [ClassScores::Merged, ClassScores::PerClass] {
            let config = PostConfig {
                class_scores,
                ..PostConfig::default()
            };
            let mut dets = full.clone();
            add_second_look(&mut dets, &[], &zoomed, &window, &config, &every_box);
            assert_eq!(dets.len(), 3, "{class_scores:?}: {dets:?}");
            assert_eq!(dets[0].score, 0.9, "best first");
            // The far car kept once (the near car starts at 0.6, the new one ends at 0.3), with the magnified look's score and box.
            let far: Vec<_> = dets
                .iter()
                .filter(|d| d.bbox.y1 > 0.35 && d.bbox.y2 < 0.51)
                .collect();
            assert_eq!(far.len(), 1, "{dets:?}");
            assert_eq!(far[0].score, 0.8);
            let b = far[0].bbox;
            assert!(
                (b.x1 - 0.45).abs() < 1e-6 && (b.y1 - 0.4).abs() < 1e-6,
                "{b:?}"
            );
            assert!(
                (b.x2 - 0.55).abs() < 1e-6 && (b.y2 - 0.5).abs() < 1e-6,
                "{b:?}"
            );
            let new = dets
                .iter()
                .find(|d| d.class == 2)
                .expect("the second look's own car");
            assert!((new.bbox.x1 - 0.3).abs() < 1e-6 && (new.bbox.y1 - 0.25).abs() < 1e-6);
        }
        // max_detections holds after fusing.
        let mut dets = full.clone();
        let one = PostConfig {
            max_detections: 1,
            ..PostConfig::default()
        };
        add_second_look(&mut dets, &[], &zoomed, &window, &one, &every_box);
        assert_eq!(dets.len(), 1);
    }

    #[test]
    fn a_second_look_box_joins_only_where_the_first_look_saw_something() {
        let window = test_window();
        // Window boxes: a far car at (0.45, 0.4)-(0.55, 0.5) of the frame, and a "car" in road
        // texture at (0.35, 0.45)-(0.65, 0.65).
        let zoomed = vec![
            boxed(1, 0.8, [0.4, 0.4, 0.6, 0.6]),
            boxed(1, 0.74, [0.2, 0.5, 0.8, 0.9]),
        ];
        // The first look: nothing above 0.5, a weak candidate (0.2) on the far car only (IoU
        // with the mapped box 0.63), and a 0.05 one on the texture (below the support score).
        let support = vec![
            boxed(1, 0.2, [0.44, 0.41, 0.54, 0.52]),
            boxed(1, 0.05, [0.35, 0.45, 0.65, 0.65]),
        ];
        let config = PostConfig {
            class_scores: ClassScores::Merged,
            ..PostConfig::default()
        };
        let mut dets = Vec::new();
        add_second_look(
            &mut dets,
            &support,
            &zoomed,
            &window,
            &config,
            &SecondLookFusion::default(),
        );
        assert_eq!(dets.len(), 1, "{dets:?}");
        assert_eq!(dets[0].score, 0.8);
        assert!((dets[0].bbox.y1 - 0.4).abs() < 1e-6, "{dets:?}");
        // Support below SUPPORT_IOU does not count: the weak candidate shifted off the car.
        let shifted = vec![boxed(1, 0.2, [0.5, 0.45, 0.6, 0.55])];
        assert!(
            BoxF {
                x1: 0.45,
                y1: 0.4,
                x2: 0.55,
                y2: 0.5
            }
            .iou(&shifted[0].bbox)
                < SUPPORT_IOU
        );
        let mut dets = Vec::new();
        let fusion = SecondLookFusion::default();
        add_second_look(&mut dets, &shifted, &zoomed, &window, &config, &fusion);
        assert!(dets.is_empty(), "{dets:?}");
        // A support score of 0 lets both boxes join.
        let mut dets = Vec::new();
        add_second_look(&mut dets, &[], &zoomed, &window, &config, &every_box());
        assert_eq!(dets.len(), 2, "{dets:?}");
    }

    #[test]
    fn running_above_a_lower_threshold_adds_the_weak_candidates_only() {
        // Two anchors at the same place: a confident car and, beside it, a weak one.
        let anchors = vec![
            Anchor {
                cx: 0.3,
                cy: 0.5,
                w: 0.2,
                h: 0.2,
            },
            Anchor {
                cx: 0.7,
                cy: 0.5,
                w: 0.2,
                h: 0.2,
            },
        ];
        let logits = [0.0, 3.0, -5.0, 0.0, -1.0, -5.0]; // car 0.95 / car 0.27
        for class_scores in [ClassScores::PerClass, ClassScores::Merged] {
            let config = PostConfig {
                class_scores,
                ..PostConfig::default()
            };
            let mut post = Postprocessor::new(
                anchors.clone(),
                [10.0, 10.0, 5.0, 5.0],
                vec![false, true, true],
                config,
            );
            let (mut strong, mut all) = (Vec::new(), Vec::new());
            post.run(&logits, &[0.0; 8], &mut strong);
            post.run_above(0.1, &logits, &[0.0; 8], &mut all);
            assert_eq!(strong.len(), 1, "{class_scores:?}");
            assert_eq!(all.len(), 2, "{class_scores:?}");
            assert_eq!(all[0], strong[0], "the strong detection first, unchanged");
            assert!(all[1].score > 0.1 && all[1].score < 0.5);
        }
    }
}
