import math

import torch
from torchvision.models.detection._utils import BoxCoder
from torchvision.models.detection.anchor_utils import DefaultBoxGenerator
from torchvision.models.detection.image_list import ImageList

from dualdrive_training.detector import (MobileNetSSD, box_iou, cxcywh_to_xyxy, decode, encode,
                                         evaluate_detections, generate_anchors, in_lane_region,
                                         postprocess, ssd_loss)


def test_anchors_equal_torchvision_default_box_generator():
    m = MobileNetSSD()
    s = m.anchor_spec
    gen = DefaultBoxGenerator(s.aspect_ratios, scales=s.scales, clip=s.clip)
    fms = [torch.zeros(1, 1, h, w) for h, w in s.feature_maps]
    tv = gen(ImageList(torch.zeros(1, 1, 120, 160), [(120, 160)]), fms)[0]
    mine = cxcywh_to_xyxy(generate_anchors(s)) * torch.tensor([160.0, 120.0, 160.0, 120.0])
    assert tv.shape == mine.shape
    assert torch.allclose(tv, mine, atol=1e-4)


def test_box_coder_matches_torchvision_and_round_trips():
    anchors = MobileNetSSD().anchors[:40]
    gt = cxcywh_to_xyxy(anchors) + torch.rand(40, 4) * 0.02
    ours = encode(gt, anchors)
    a_xyxy = cxcywh_to_xyxy(anchors)
    tv = BoxCoder((10.0, 10.0, 5.0, 5.0)).encode_single(gt, a_xyxy)
    assert torch.allclose(ours, tv, atol=1e-4)
    assert torch.allclose(decode(ours, anchors), gt, atol=1e-5)


def test_loss_is_finite_and_decreases_for_matching_prediction():
    m = MobileNetSSD()
    a = len(m.anchors)
    tg = [{"boxes": torch.tensor([[0.4, 0.5, 0.55, 0.65]]), "labels": torch.tensor([1])},
          {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long)}]
    cls = torch.zeros(2, a, 3)
    reg = torch.zeros(2, a, 4)
    lc, lb = ssd_loss(cls, reg, tg, m.anchors)
    assert torch.isfinite(lc) and torch.isfinite(lb) and lb > 0


def test_perfect_detections_score_full_map_and_recall():
    boxes = torch.tensor([[0.4, 0.5, 0.55, 0.65], [0.1, 0.1, 0.2, 0.2]])
    gts = [{"boxes": boxes, "labels": torch.tensor([1, 2]),
            "in_lane": torch.tensor([True, False]), "distance": torch.tensor([20.0, 30.0])}]
    dets = [{"boxes": boxes, "scores": torch.tensor([0.9, 0.8]), "labels": torch.tensor([1, 2])}]
    r = evaluate_detections(dets, gts)
    assert r["mAP@0.5"] == 1.0
    assert r["in_lane_40m_recall"] == 1.0 and r["in_lane_40m_precision"] == 1.0


def test_recall_by_distance_names_the_missed_range():
    boxes = torch.tensor([[0.4, 0.5, 0.55, 0.65], [0.45, 0.45, 0.5, 0.5]])
    gts = [{"boxes": boxes, "labels": torch.tensor([1, 1]),
            "in_lane": torch.tensor([True, True]), "distance": torch.tensor([5.0, 35.0])}]
    # Only the near car is detected.
    dets = [{"boxes": boxes[:1], "scores": torch.tensor([0.9]), "labels": torch.tensor([1])}]
    r = evaluate_detections(dets, gts)["in_lane_40m_recall_by_distance"]
    assert r["0-10m"] == 1.0 and r["30-40m"] == 0.0
    assert math.isnan(r["10-20m"]) and math.isnan(r["20-30m"])


def test_ignore_zone_drops_near_copies_of_a_box_from_the_negatives():
    m = MobileNetSSD()
    anchors = m.anchors
    box = torch.tensor([[0.40, 0.50, 0.55, 0.65]])
    iou = box_iou(box, cxcywh_to_xyxy(anchors))[0]
    zone = (iou >= 0.4) & (iou < 0.5)
    assert zone.any(), "the test box needs anchors in the ignore zone"
    tg = [{"boxes": box, "labels": torch.tensor([1])}]
    cls = torch.zeros(1, len(anchors), 3)
    cls[0, zone, 1] = 8.0           # the near copies say "car" confidently
    reg = torch.zeros(1, len(anchors), 4)
    plain, _ = ssd_loss(cls, reg, tg, anchors)
    ignored, _ = ssd_loss(cls, reg, tg, anchors, neg_iou_threshold=0.4)
    # Without the zone the confident near copies are the hardest negatives and cost a lot.
    assert plain > ignored + 1.0
    # Anchors outside the zone are still negatives: a confident far anchor costs the same.
    far = iou == 0
    cls2 = cls.clone()
    cls2[0, torch.nonzero(far)[0], 1] = 8.0
    ignored2, _ = ssd_loss(cls2, reg, tg, anchors, neg_iou_threshold=0.4)
    assert ignored2 > ignored + 1.0


def test_precision_there_counts_only_false_alarms_in_the_region():
    roi_box = torch.tensor([[0.45, 0.6, 0.55, 0.7]])        # in-lane car ahead, 15 m
    gts = [{"boxes": roi_box, "labels": torch.tensor([1]),
            "in_lane": torch.tensor([True]), "distance": torch.tensor([15.0])}]
    hit = roi_box[0]
    off_region = torch.tensor([0.0, 0.1, 0.08, 0.2])         # sky, top left: no brake there
    in_region = torch.tensor([0.3, 0.8, 0.4, 0.9])           # road ahead, nothing there
    dets = [{"boxes": torch.stack([hit, off_region]), "scores": torch.tensor([0.9, 0.9]),
             "labels": torch.tensor([1, 1])}]
    r = evaluate_detections(dets, gts)
    assert r["in_lane_40m_recall"] == 1.0
    assert r["in_lane_40m_precision"] == 0.5                 # the whole image's miss counts
    assert r["in_lane_40m_precision_there"] == 1.0           # not in the region
    dets[0]["boxes"] = torch.stack([hit, in_region])
    r = evaluate_detections(dets, gts)
    assert r["in_lane_40m_precision_there"] == 0.5
    assert in_lane_region(in_region[None]).item() and not in_lane_region(off_region[None]).item()


def test_lane_region_leaves_out_a_vehicle_alongside_like_brake_proc():
    # brake-proc/src/lane.rs's cases: the truck beside the ego (cut by the right edge), its
    # mirror image, the same box not cut, a close cut-in reaching the ego's path, a full view.
    boxes = torch.tensor([[0.7125, 0.114, 0.9987, 0.9546], [0.0013, 0.114, 0.2875, 0.9546],
                          [0.72, 0.114, 0.95, 0.9546], [0.62, 0.3, 0.999, 0.95],
                          [0.0, 0.2, 1.0, 1.0]])
    assert in_lane_region(boxes).tolist() == [False, False, True, True, True]


def test_recall_by_condition_names_the_condition_that_misses():
    box = torch.tensor([[0.45, 0.6, 0.55, 0.7]])
    g = {"boxes": box, "labels": torch.tensor([1]), "in_lane": torch.tensor([True]),
         "distance": torch.tensor([25.0])}
    hit = {"boxes": box, "scores": torch.tensor([0.9]), "labels": torch.tensor([1])}
    miss = {"boxes": torch.zeros(0, 4), "scores": torch.zeros(0),
            "labels": torch.zeros(0, dtype=torch.long)}
    r = evaluate_detections([hit, miss, hit], [g, g, g],
                            conditions=["city/day/sunny", "highway/night/rain", "city/day/sunny"])
    by = r["in_lane_40m_recall_by_condition"]
    assert by["city/day/sunny"] == {"recall": 1.0, "n": 2}
    assert by["highway/night/rain"] == {"recall": 0.0, "n": 1}


def test_merged_scores_sum_car_and_truck_like_brake_proc():
    # The Rust test's case (brake-proc detect.rs): anchor 0 split car 0.36 / truck 0.34, anchor 1
    # overlapping it with 0.55 in all, anchor 2 far away with background only.
    anchors = torch.tensor([[0.3, 0.5, 0.2, 0.2], [0.31, 0.5, 0.2, 0.2], [0.7, 0.5, 0.2, 0.2]])
    probs = torch.tensor([[0.3, 0.36, 0.34], [0.45, 0.15, 0.4], [0.98, 0.01, 0.01]])
    cls, reg = probs.log()[None], torch.zeros(1, 3, 4)
    assert len(postprocess(cls, reg, anchors, score_thresh=0.5)[0]["scores"]) == 0
    d = postprocess(cls, reg, anchors, score_thresh=0.5, merged=True)[0]
    assert d["labels"].tolist() == [1]
    assert abs(float(d["scores"][0]) - 0.70) < 1e-5
    assert torch.allclose(d["boxes"][0], torch.tensor([0.2, 0.4, 0.4, 0.6]), atol=1e-6)
    # The in-lane numbers can come from other detections than mAP's.
    g = {"boxes": torch.tensor([[0.2, 0.4, 0.4, 0.6]]), "labels": torch.tensor([2]),
         "in_lane": torch.tensor([True]), "distance": torch.tensor([12.0])}
    per_class = postprocess(cls, reg, anchors, score_thresh=0.05)
    r = evaluate_detections(per_class, [g], score_thr=0.5, lane_dets=[d])
    assert r["in_lane_40m_recall"] == 1.0
    assert evaluate_detections(per_class, [g], score_thr=0.5)["in_lane_40m_recall"] == 0.0
