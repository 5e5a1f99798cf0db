"""A small MobileNetV1-style SSD vehicle detector (classes: background, car, truck).

Designed for latency in tract on one core: a 1x120x160 gray input (the same frame the steering
models see), depthwise-separable backbone with a width multiplier, five feature maps
(stride 4, 8, 16, 32, 64) and SSDLite-style heads (depthwise 3x3 + pointwise 1x1).
Exported without NMS: ``cls_logits`` [1, A, C] and ``bbox_regression`` [1, A, 4]; the anchors
follow torchvision's ``DefaultBoxGenerator`` (order: feature map, row, column, anchor) and are
written into the ONNX metadata so the Rust side can rebuild them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

CLASSES = ("background", "car", "truck")
BOX_CODER_WEIGHTS = (10.0, 10.0, 5.0, 5.0)


@dataclass
class AnchorSpec:
    """torchvision DefaultBoxGenerator parameters (what goes into ``dualdrive.anchors``)."""

    feature_maps: list[list[int]]
    scales: list[float]
    aspect_ratios: list[list[float]]
    clip: bool = True

    def to_json_dict(self) -> dict:
        return {"feature_maps": [list(map(int, f)) for f in self.feature_maps],
                "scales": [float(s) for s in self.scales],
                "aspect_ratios": [[float(a) for a in ar] for ar in self.aspect_ratios],
                "clip": bool(self.clip)}

    def anchors_per_location(self) -> list[int]:
        return [2 + 2 * len(ar) for ar in self.aspect_ratios]


def generate_anchors(spec: AnchorSpec) -> torch.Tensor:
    """[A, 4] anchors as (cx, cy, w, h), normalised, exactly as torchvision generates them."""
    out = []
    for k, (fh, fw) in enumerate(spec.feature_maps):
        s_k = spec.scales[k]
        s_prime = math.sqrt(spec.scales[k] * spec.scales[k + 1])
        wh = [[s_k, s_k], [s_prime, s_prime]]
        for ar in spec.aspect_ratios[k]:
            sq = math.sqrt(ar)
            wh.extend([[s_k * sq, s_k / sq], [s_k / sq, s_k * sq]])
        wh_t = torch.tensor(wh, dtype=torch.float32)
        if spec.clip:
            wh_t = wh_t.clamp(min=0, max=1)
        xs = (torch.arange(fw, dtype=torch.float32) + 0.5) / fw
        ys = (torch.arange(fh, dtype=torch.float32) + 0.5) / fh
        sy, sx = torch.meshgrid(ys, xs, indexing="ij")
        centres = torch.stack([sx.reshape(-1), sy.reshape(-1)], dim=-1)  # [HW, 2]
        na = len(wh)
        c = centres.repeat_interleave(na, dim=0)
        w = wh_t.repeat(fh * fw, 1)
        out.append(torch.cat([c, w], dim=1))
    return torch.cat(out, dim=0)


def cxcywh_to_xyxy(b: torch.Tensor) -> torch.Tensor:
    return torch.cat([b[..., :2] - b[..., 2:] / 2, b[..., :2] + b[..., 2:] / 2], dim=-1)


def encode(gt_xyxy: torch.Tensor, anchors_cxcywh: torch.Tensor,
           weights=BOX_CODER_WEIGHTS) -> torch.Tensor:
    """torchvision BoxCoder.encode: gt boxes relative to anchors -> (dx, dy, dw, dh)."""
    wx, wy, ww, wh = weights
    gw = gt_xyxy[..., 2] - gt_xyxy[..., 0]
    gh = gt_xyxy[..., 3] - gt_xyxy[..., 1]
    gcx = gt_xyxy[..., 0] + 0.5 * gw
    gcy = gt_xyxy[..., 1] + 0.5 * gh
    acx, acy, aw, ah = anchors_cxcywh.unbind(-1)
    return torch.stack([wx * (gcx - acx) / aw, wy * (gcy - acy) / ah,
                        ww * torch.log(gw / aw), wh * torch.log(gh / ah)], dim=-1)


def decode(rel: torch.Tensor, anchors_cxcywh: torch.Tensor,
           weights=BOX_CODER_WEIGHTS) -> torch.Tensor:
    """torchvision BoxCoder.decode_single -> xyxy in the anchors' (normalised) units."""
    wx, wy, ww, wh = weights
    clamp = math.log(1000.0 / 16)
    acx, acy, aw, ah = anchors_cxcywh.unbind(-1)
    dx, dy = rel[..., 0] / wx, rel[..., 1] / wy
    dw = (rel[..., 2] / ww).clamp(max=clamp)
    dh = (rel[..., 3] / wh).clamp(max=clamp)
    cx, cy = dx * aw + acx, dy * ah + acy
    w, h = torch.exp(dw) * aw, torch.exp(dh) * ah
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=-1)


# ------------------------------------------------------------------------------ the network
def _conv_bn(cin: int, cout: int, k: int, stride: int, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _dw_sep(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(_conv_bn(cin, cin, 3, stride, groups=cin), _conv_bn(cin, cout, 1, 1))


def _make_div(c: float, d: int = 8) -> int:
    return max(d, int(c + d / 2) // d * d)


class _Head(nn.Sequential):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(_conv_bn(cin, cin, 3, 1, groups=cin), nn.Conv2d(cin, cout, 1))


@dataclass
class DetectorConfig:
    width_mult: float = 0.5
    input_hw: tuple[int, int] = (120, 160)
    in_channels: int = 1
    num_classes: int = len(CLASSES)
    # stride 4 (30x40): 2 square-ish anchors for far vehicles (a car at 40 m is ~6x5 px);
    # strides 8..64: 4 anchors (s, s', 2:1, 1:2).
    scales: list[float] = field(default_factory=lambda: [0.03, 0.06, 0.13, 0.28, 0.5, 0.85])
    aspect_ratios: list[list[float]] = field(
        default_factory=lambda: [[], [2.0], [2.0], [2.0], [2.0]])


class MobileNetSSD(nn.Module):
    """MobileNetV1-SSD with width multiplier; forward -> (cls_logits [N,A,C], bbox_reg [N,A,4])."""

    def __init__(self, cfg: DetectorConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or DetectorConfig()
        c = lambda n: _make_div(n * cfg.width_mult)  # noqa: E731
        # MobileNetV1 without its stride-1 block at /2 (2.7x faster to train on CPU here).
        self.stem = nn.Sequential(
            _conv_bn(cfg.in_channels, c(32), 3, 2),      # /2
            _dw_sep(c(32), c(64), 2),                    # /4
            _dw_sep(c(64), c(128), 1),
        )
        self.stage8 = nn.Sequential(_dw_sep(c(128), c(256), 2), _dw_sep(c(256), c(256), 1))
        self.stage16 = nn.Sequential(_dw_sep(c(256), c(512), 2), _dw_sep(c(512), c(512), 1),
                                     _dw_sep(c(512), c(512), 1))
        self.stage32 = _dw_sep(c(512), c(512), 2)
        self.stage64 = _dw_sep(c(512), c(256), 2)
        chans = [c(128), c(256), c(512), c(512), c(256)]
        nas = [2 + 2 * len(ar) for ar in cfg.aspect_ratios]
        self.cls_heads = nn.ModuleList(_Head(ch, na * cfg.num_classes) for ch, na in zip(chans, nas))
        self.reg_heads = nn.ModuleList(_Head(ch, na * 4) for ch, na in zip(chans, nas))
        with torch.no_grad():
            was = self.training
            self.eval()
            fms = self._features(torch.zeros(1, cfg.in_channels, *cfg.input_hw))
            self.train(was)
        self.anchor_spec = AnchorSpec(feature_maps=[list(f.shape[-2:]) for f in fms],
                                      scales=list(cfg.scales),
                                      aspect_ratios=[list(a) for a in cfg.aspect_ratios])
        self.register_buffer("anchors", generate_anchors(self.anchor_spec), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        # Background prior: start with low object confidence (focal-loss style prior).
        for h in self.cls_heads:
            last = h[-1]
            nn.init.normal_(last.weight, std=0.01)
            b = last.bias.data.view(-1, self.cfg.num_classes)
            b.zero_()
            b[:, 0] = math.log(99.0 * (self.cfg.num_classes - 1))

    def _features(self, x: torch.Tensor) -> list[torch.Tensor]:
        f4 = self.stem(x)
        f8 = self.stage8(f4)
        f16 = self.stage16(f8)
        f32 = self.stage32(f16)
        f64 = self.stage64(f32)
        return [f4, f8, f16, f32, f64]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fms = self._features(x)
        n = x.shape[0]
        cls, reg = [], []
        for f, hc, hr in zip(fms, self.cls_heads, self.reg_heads):
            # torchvision SSDHead layout: [N, A*K, H, W] -> [N, H, W, A, K] -> [N, H*W*A, K]
            c = hc(f)
            r = hr(f)
            cls.append(c.permute(0, 2, 3, 1).reshape(n, -1, self.cfg.num_classes))
            reg.append(r.permute(0, 2, 3, 1).reshape(n, -1, 4))
        return torch.cat(cls, dim=1), torch.cat(reg, dim=1)


# --------------------------------------------------------------------------------- training
def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    lt = torch.max(a[:, None, :2], b[None, :, :2])
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp(min=1e-9)


def ssd_loss(cls_logits: torch.Tensor, bbox_reg: torch.Tensor, targets: list[dict],
             anchors: torch.Tensor, *, iou_threshold: float = 0.5, neg_ratio: int = 3,
             neg_iou_threshold: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """torchvision-SSD loss: IoU matching (+ best anchor per box), smooth-L1 on matched anchors,
    cross-entropy with 3:1 hard-negative mining; both normalised by the number of positives.

    ``neg_iou_threshold`` (RetinaNet's ignore zone): anchors whose best IoU with a box lies in
    [neg_iou_threshold, iou_threshold) are neither positive nor negative. Without it the hardest
    negatives that mining picks are the near-copies of a positive one cell away, which look like the
    vehicle and pull its score down.

    ``targets[i]``: {"boxes": [n, 4] xyxy normalised, "labels": [n] int64 (1..C-1)}.
    """
    anchors_xyxy = cxcywh_to_xyxy(anchors)
    b, a, _ = cls_logits.shape
    labels = torch.zeros(b, a, dtype=torch.long)
    reg_t = torch.zeros(b, a, 4)
    ignored = torch.zeros(b, a, dtype=torch.bool)
    for i, t in enumerate(targets):
        boxes = t["boxes"]
        if len(boxes) == 0:
            continue
        iou = box_iou(boxes, anchors_xyxy)                    # [n, A]
        best_iou, best_gt = iou.max(dim=0)
        if neg_iou_threshold is not None:
            ignored[i] = (best_iou >= neg_iou_threshold) & (best_iou < iou_threshold)
        best_anchor = iou.argmax(dim=1)
        best_gt[best_anchor] = torch.arange(len(boxes))
        best_iou[best_anchor] = 1.0
        pos = best_iou >= iou_threshold
        labels[i, pos] = t["labels"][best_gt[pos]]
        reg_t[i, pos] = encode(boxes[best_gt[pos]], anchors[pos])
    pos = labels > 0
    ignored &= ~pos
    n_pos = pos.sum().clamp(min=1).float()
    box_loss = F.smooth_l1_loss(bbox_reg[pos], reg_t[pos], reduction="sum", beta=1.0) / n_pos
    ce = F.cross_entropy(cls_logits.reshape(-1, cls_logits.shape[-1]), labels.reshape(-1),
                         reduction="none").view(b, a)
    neg_ce = ce.detach().clone()
    neg_ce[pos | ignored] = -float("inf")
    k = (pos.sum(dim=1, keepdim=True) * neg_ratio).clamp(min=neg_ratio)  # images w/o boxes too
    order = neg_ce.sort(dim=1, descending=True)[1]
    rank = order.sort(dim=1)[1]
    hard_neg = (rank < k) & ~ignored
    cls_loss = (ce[pos].sum() + ce[hard_neg & ~pos].sum()) / n_pos
    return cls_loss, box_loss


@torch.no_grad()
def postprocess(cls_logits: torch.Tensor, bbox_reg: torch.Tensor, anchors: torch.Tensor, *,
                score_thresh: float = 0.05, nms_thresh: float = 0.45, max_det: int = 50,
                merged: bool = False) -> list[dict]:
    """Decode + NMS (what the Rust side does). Boxes normalised xyxy.

    ``merged=False``: a candidate per class, NMS per class (torchvision's SSD). ``merged=True``:
    brake-proc's default (``--class-scores merged``): one candidate per anchor scored by the
    summed vehicle probability (1 - background), labelled with the likelier class, one NMS.
    """
    from torchvision.ops import batched_nms

    out = []
    probs = cls_logits.softmax(-1)
    for i in range(cls_logits.shape[0]):
        boxes = decode(bbox_reg[i], anchors).clamp(0, 1)
        sc = probs[i, :, 1:]
        if merged:
            s_all = sc.sum(-1)
            a_idx = torch.nonzero(s_all > score_thresh).flatten()
            c_idx = sc[a_idx].argmax(-1)
            s = s_all[a_idx]
        else:
            keep = sc > score_thresh
            a_idx, c_idx = torch.nonzero(keep, as_tuple=True)
            s = sc[a_idx, c_idx]
        bx = boxes[a_idx]
        if len(s) > 400:
            top = s.topk(400).indices
            a_idx, c_idx, s, bx = a_idx[top], c_idx[top], s[top], bx[top]
        groups = torch.zeros_like(c_idx) if merged else c_idx
        k = batched_nms(bx, s, groups, nms_thresh)[:max_det]
        out.append({"boxes": bx[k], "scores": s[k], "labels": c_idx[k] + 1})
    return out


# brake-proc's default --second-look window (x1, y1, x2, y2, normalised): the road ahead, 1.6x.
SECOND_LOOK = (0.1875, 0.2, 0.8125, 0.825)
# A box this close (normalised to the window) to the window's edge is a cut-off view.
WINDOW_EDGE_MARGIN = 0.01
# brake-proc --second-look-support: a second-look box joins only where a first-look candidate
# scoring above this overlaps it by IoU >= SUPPORT_IOU (detect.rs SecondLookFusion).
SECOND_LOOK_SUPPORT = 0.1
SUPPORT_IOU = 0.3


def window_pixels(region: tuple[float, float, float, float], width: int, height: int
                  ) -> tuple[int, int, int, int]:
    """The pixel window x0, y0, x1, y1 of ``region``: brake-proc's ``Region::pixels``."""
    def span(a: float, b: float, n: int) -> tuple[int, int]:
        start = min(int(a * n), n - 1)
        return start, min(max(int(b * n), start + 1), n)
    x0, x1 = span(region[0], region[2], width)
    y0, y1 = span(region[1], region[3], height)
    return x0, y0, x1, y1


def crop_to_input(images01: torch.Tensor, region: tuple[float, float, float, float],
                  size: tuple[int, int] | None = None
                  ) -> tuple[torch.Tensor, tuple[float, float, float, float]]:
    """The window of [N, C, H, W] images resized to ``size`` (the model input; default H x W)
    with half-pixel bilinear, as brake-proc's preprocessor, and the window snapped to whole
    pixels (normalised)."""
    h, w = images01.shape[-2:]
    x0, y0, x1, y1 = window_pixels(region, w, h)
    crop = images01[..., y0:y1, x0:x1]
    zoomed = F.interpolate(crop, size=tuple(size or (h, w)), mode="bilinear",
                           align_corners=False)
    return zoomed, (x0 / w, y0 / h, x1 / w, y1 / h)


def add_second_look(dets: dict, zoomed: dict, window: tuple[float, float, float, float], *,
                    merged: bool = True, nms_thresh: float = 0.45, max_det: int = 50,
                    support: dict | None = None, support_score: float = 0.0) -> dict:
    """brake-proc's ``add_second_look`` for one image: the window's detections (boxes
    normalised to the window) mapped into the frame, those cut by the window's edge dropped,
    and, when ``support_score`` > 0, those that no first-look candidate of ``support`` (scored
    above ``support_score``) overlaps by IoU >= SUPPORT_IOU; then fused with the full frame's by
    NMS (over all when ``merged``, else per class)."""
    from torchvision.ops import batched_nms, box_iou

    b = zoomed["boxes"]
    m = WINDOW_EDGE_MARGIN
    whole = (b[:, 0] > m) & (b[:, 1] > m) & (b[:, 2] < 1 - m) & (b[:, 3] < 1 - m)
    x1, y1, x2, y2 = window
    scale = torch.tensor([x2 - x1, y2 - y1, x2 - x1, y2 - y1])
    shift = torch.tensor([x1, y1, x1, y1])
    zb = b[whole] * scale + shift
    zs, zl = zoomed["scores"][whole], zoomed["labels"][whole]
    if support_score > 0 and len(zb):
        ok = torch.zeros(len(zb), dtype=torch.bool)
        if support is not None:
            strong = support["scores"] > support_score
            if strong.any():
                ok = box_iou(zb, support["boxes"][strong]).max(1).values >= SUPPORT_IOU
        zb, zs, zl = zb[ok], zs[ok], zl[ok]
    boxes = torch.cat([dets["boxes"], zb])
    scores = torch.cat([dets["scores"], zs])
    labels = torch.cat([dets["labels"], zl])
    groups = torch.zeros_like(labels) if merged else labels
    k = batched_nms(boxes, scores, groups, nms_thresh)[:max_det]
    return {"boxes": boxes[k], "scores": scores[k], "labels": labels[k]}


def average_precision(scores: list[float], tp: list[bool], n_gt: int) -> float:
    """VOC all-point interpolated AP."""
    if n_gt == 0:
        return float("nan")
    if not scores:
        return 0.0
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    tps = torch.tensor([float(tp[i]) for i in order])
    ctp = tps.cumsum(0)
    cfp = (1 - tps).cumsum(0)
    rec = ctp / n_gt
    prec = ctp / (ctp + cfp)
    mrec = torch.cat([torch.tensor([0.0]), rec, torch.tensor([1.0])])
    mpre = torch.cat([torch.tensor([0.0]), prec, torch.tensor([0.0])])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = torch.nonzero(mrec[1:] != mrec[:-1]).flatten()
    return float(((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]).sum())


# brake-proc's default ego-lane region (normalised image coordinates; brake-proc --lane-*).
LANE_REGION_TOP_Y, LANE_REGION_TOP_X = 0.45, (0.45, 0.55)
LANE_REGION_BOTTOM_Y, LANE_REGION_BOTTOM_X = 1.0, (0.1, 0.9)


# brake-proc/src/lane.rs: a box cut by the left or right image edge must also reach the middle
# EGO_PATH_SHARE of the lane at its bottom row (a vehicle beside the ego is not in its lane).
EGO_PATH_SHARE, EDGE_MARGIN = 0.5, 0.01


def in_lane_region(boxes_xyxy: torch.Tensor) -> torch.Tensor:
    """Whether brake-proc's default lane region takes each box as in the lane: the bottom centre
    in the trapezoid and, for a box cut by one side of the image, its inner side in the ego's
    path (brake-proc/src/lane.rs, the same rule)."""
    x = (boxes_xyxy[:, 0] + boxes_xyxy[:, 2]) / 2
    y = boxes_xyxy[:, 3]
    f = ((y - LANE_REGION_TOP_Y) / (LANE_REGION_BOTTOM_Y - LANE_REGION_TOP_Y)).clamp(0, 1)
    left = LANE_REGION_TOP_X[0] + (LANE_REGION_BOTTOM_X[0] - LANE_REGION_TOP_X[0]) * f
    right = LANE_REGION_TOP_X[1] + (LANE_REGION_BOTTOM_X[1] - LANE_REGION_TOP_X[1]) * f
    inside = (y >= LANE_REGION_TOP_Y) & (y <= LANE_REGION_BOTTOM_Y) & (x >= left) & (x <= right)
    cut_left = boxes_xyxy[:, 0] <= EDGE_MARGIN
    cut_right = boxes_xyxy[:, 2] >= 1.0 - EDGE_MARGIN
    centre, half_path = (left + right) / 2, EGO_PATH_SHARE * (right - left) / 2
    reaches = torch.where(cut_right, boxes_xyxy[:, 0] <= centre + half_path,
                          boxes_xyxy[:, 2] >= centre - half_path)
    return inside & ((cut_left == cut_right) | reaches)


def evaluate_detections(dets: list[dict], gts: list[dict], *, iou_thr: float = 0.5,
                        score_thr: float = 0.5, near_m: float = 40.0,
                        conditions: list[str] | None = None,
                        lane_dets: list[dict] | None = None) -> dict:
    """mAP@0.5 per class, and class-agnostic recall/precision for in-lane vehicles within
    ``near_m`` at ``score_thr``.

    gts[i]: {"boxes", "labels", "in_lane" (bool tensor), "distance" (float tensor)}.
    Precision: TP = a detection (score >= thr) matched (IoU >= thr) to an in-lane GT within
    near_m; FP = a detection matched to no GT at all, anywhere in the image; detections matched to
    other vehicles are not counted (they are correct, but outside the region of interest).
    Precision "there" (``_precision_there``) counts only the unmatched detections in the region:
    those overlapping (IoU >= 0.1) an in-lane GT within near_m, or whose bottom centre lies in
    brake-proc's lane region - the false alarms that braking would see. The first mixes a
    region's hits with the whole image's misses (mostly loose boxes of vehicles in other lanes).
    ``lane_dets`` (default ``dets``): the detections for the in-lane numbers, e.g. brake-proc's
    merged vehicle scores (``postprocess(merged=True)``) while mAP stays per class.
    """
    ap = {}
    for c in range(1, len(CLASSES)):
        scores, tps, n_gt = [], [], 0
        for d, g in zip(dets, gts):
            gm = g["labels"] == c
            gb = g["boxes"][gm]
            n_gt += len(gb)
            dm = d["labels"] == c
            db, ds = d["boxes"][dm], d["scores"][dm]
            used = torch.zeros(len(gb), dtype=torch.bool)
            if len(db):
                order = ds.argsort(descending=True)
                iou = box_iou(db[order], gb) if len(gb) else torch.zeros(len(db), 0)
                for r, j in enumerate(order.tolist()):
                    scores.append(float(ds[j]))
                    hit = False
                    if iou.shape[1]:
                        v, m = iou[r].masked_fill(used, -1).max(0)
                        if v >= iou_thr:
                            used[m] = True
                            hit = True
                    tps.append(hit)
        ap[CLASSES[c]] = average_precision(scores, tps, n_gt)
    valid = [v for v in ap.values() if not math.isnan(v)]
    # in-lane within near_m, class-agnostic
    tp_n = fn_n = fp_n = fp_there = 0
    bin_edges = [0.0, 10.0, 20.0, 30.0, near_m]
    bin_hit = [0] * (len(bin_edges) - 1)
    bin_n = [0] * (len(bin_edges) - 1)
    cond_hit: dict[str, list[int]] = {}
    for n_img, (d, g) in enumerate(zip(dets if lane_dets is None else lane_dets, gts)):
        keep = d["scores"] >= score_thr
        db = d["boxes"][keep]
        roi = g["in_lane"] & (g["distance"] <= near_m)
        if len(g["boxes"]) and len(db):
            iou = box_iou(g["boxes"], db)  # [G, D]
        else:
            iou = torch.zeros(len(g["boxes"]), len(db))
        # recall: ROI GT covered by some detection
        if roi.any():
            covered = (iou[roi] >= iou_thr).any(dim=1) if len(db) else torch.zeros(int(roi.sum()), dtype=torch.bool)
            tp_n += int(covered.sum())
            fn_n += int((~covered).sum())
            if conditions is not None:
                c = cond_hit.setdefault(conditions[n_img], [0, 0])
                c[0] += int(covered.sum())
                c[1] += len(covered)
            # Which distances are missed (far, small boxes or near, truncated ones).
            for dist, hit in zip(g["distance"][roi].tolist(), covered.tolist()):
                k = next((i for i in range(len(bin_n)) if dist < bin_edges[i + 1]),
                         len(bin_n) - 1)
                bin_n[k] += 1
                bin_hit[k] += int(hit)
        if len(db):
            best_iou, best_g = (iou.max(dim=0) if len(g["boxes"]) else
                                (torch.zeros(len(db)), torch.zeros(len(db), dtype=torch.long)))
            matched = best_iou >= iou_thr
            fp_n += int((~matched).sum())
            # "there": an unmatched box that overlaps a region-of-interest vehicle (a bad box of
            # the right vehicle) or stands where the run-time lane region would take it.
            if len(g["boxes"]) and roi.any():
                near_roi = (iou[roi] >= 0.1).any(dim=0)
            else:
                near_roi = torch.zeros(len(db), dtype=torch.bool)
            fp_there += int((~matched & (near_roi | in_lane_region(db))).sum())
    # precision: TP detections counted per covered GT (one per GT), FP = unmatched detections
    recall = tp_n / (tp_n + fn_n) if tp_n + fn_n else float("nan")
    precision = tp_n / (tp_n + fp_n) if tp_n + fp_n else float("nan")
    precision_there = tp_n / (tp_n + fp_there) if tp_n + fp_there else float("nan")
    out = {"mAP@0.5": sum(valid) / len(valid) if valid else float("nan"),
            "AP@0.5": ap,
            f"in_lane_{int(near_m)}m_recall": recall,
            f"in_lane_{int(near_m)}m_precision": precision,
            f"in_lane_{int(near_m)}m_precision_there": precision_there,
            f"in_lane_{int(near_m)}m_gt": tp_n + fn_n,
            f"in_lane_{int(near_m)}m_recall_by_distance": {
                f"{bin_edges[i]:.0f}-{bin_edges[i + 1]:.0f}m":
                    (bin_hit[i] / bin_n[i] if bin_n[i] else float("nan"))
                for i in range(len(bin_n))},
            "score_threshold": score_thr}
    if conditions is not None:
        out[f"in_lane_{int(near_m)}m_recall_by_condition"] = {
            c: {"recall": h / n if n else float("nan"), "n": n}
            for c, (h, n) in sorted(cond_hit.items())}
    return out
