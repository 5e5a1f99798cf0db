//! Detector post-processing in Rust (the ONNX export has none): anchors as torchvision's
//! `DefaultBoxGenerator` makes them, box decoding as its SSD `BoxCoder`, softmax scores, score
//! threshold and per-class non-maximum suppression as `SSD.postprocess_detections`.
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

/// Settings of [`Postprocessor`].
#[derive(Debug, Clone, PartialEq)]
pub struct PostConfig {
    /// Keep detections whose softmax score is above this.
    pub score_threshold: f32,
    /// Per-class NMS IoU threshold.
    pub iou_threshold: f32,
    /// At most this many candidates per class enter NMS (torchvision `topk_candidates`).
    pub top_k: usize,
    /// At most this many detections in all, best first (torchvision `detections_per_img`).
    pub max_detections: usize,
}

impl Default for PostConfig {
    fn default() -> Self {
        Self {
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
    per_class: Vec<Detection>,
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
            per_class: Vec::with_capacity(config.top_k),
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

    /// `cls_logits` is `[A, C]`, `bbox_regression` `[A, 4]`, both flattened. Detections of the
    /// kept classes are written to `out`, best first.
    pub fn run(&mut self, cls_logits: &[f32], bbox_regression: &[f32], out: &mut Vec<Detection>) {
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
        for class in 1..c {
            if !self.keep_class[class] {
                continue;
            }
            self.per_class.clear();
            for (index, anchor) in self.anchors.iter().enumerate() {
                let score = self.scores[index * c + class];
                if score > self.config.score_threshold {
                    let rel = &bbox_regression[index * 4..index * 4 + 4];
                    self.per_class.push(Detection {
                        class,
                        score,
                        bbox: decode_box(anchor, rel, &self.weights),
                    });
                }
            }
            if self.per_class.len() > self.config.top_k {
                self.per_class
                    .select_nth_unstable_by(self.config.top_k, |x, y| y.score.total_cmp(&x.score));
                self.per_class.truncate(self.config.top_k);
            }
            nms(&mut self.per_class, self.config.iou_threshold);
            out.extend_from_slice(&self.per_class);
        }
        out.sort_by(|x, y| y.score.total_cmp(&x.score));
        out.truncate(self.config.max_detections);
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
            PostConfig::default(),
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
}
