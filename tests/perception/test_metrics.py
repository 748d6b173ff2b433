"""Detection and motion metrics on cases worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from perception.metrics import (FrameDetections, average_precision, box_iou_aligned, detection_metrics,
                                match_frames, min_ade_fde, motion_metrics, nds, tp_error_curve, yaw_diff)


def _box(x, y, l=5.0, w=2.0, h=1.5, yaw=0.0, vx=0.0, vy=0.0):
    return [x, y, 0.75, l, w, h, yaw, vx, vy]


def test_perfect_detections_give_map_one_and_zero_errors():
    gt = np.array([_box(10, 0, vx=20), _box(-20, 4, vx=15)])
    fr = FrameDetections(gt.copy(), np.array([0.9, 0.8]), gt)
    m = detection_metrics([fr])
    assert m["mAP"] == pytest.approx(1.0)
    assert m["mATE"] == pytest.approx(0.0) and m["mASE"] == pytest.approx(0.0)
    assert m["mAOE"] == pytest.approx(0.0) and m["mAVE"] == pytest.approx(0.0)
    assert m["NDS"] == pytest.approx((5 + 4) / 10)


def test_ap_hand_case_half_recall():
    # 2 GT, one TP at the top score and one FP: precision 1 up to recall 0.5, then the curve has
    # (rec 0.5, prec 0.5); np.interp right=0 gives 0 beyond recall 0.5.
    tp = np.array([True, False])
    ap = average_precision(tp, n_gt=2)
    grid = np.linspace(0, 1, 101)[11:]
    p = np.interp(grid, [0.5, 0.5], [1.0, 0.5], right=0)
    expect = np.clip(p - 0.1, 0, None).mean() / 0.9
    assert ap == pytest.approx(expect)
    assert 0.4 < ap < 0.5


def test_matching_thresholds_and_greedy_order():
    gt = np.array([_box(0, 0)])
    preds = np.array([_box(0.8, 0), _box(0.1, 0)])  # the higher score takes the GT even if farther
    fr = FrameDetections(preds, np.array([0.9, 0.5]), gt)
    scores, tp, matches = match_frames([fr], 1.0)
    assert tp.tolist() == [True, False] and matches[0][1] == 0
    _, tp05, _ = match_frames([fr], 0.5)
    assert tp05.tolist() == [False, True]
    m = detection_metrics([fr])
    # thresholds 1, 2, 4: (TP, FP) with 1 GT; at 0.5: (FP, TP) -> precision 0.5 at recall 1
    ap_tp_fp = average_precision(np.array([True, False]), 1)
    ap05 = average_precision(np.array([False, True]), 1)
    # np.interp at the duplicated recall 1.0 takes the later precision (0.5) for the last bin only
    assert ap_tp_fp == pytest.approx((89 * 0.9 + 0.4) / 90 / 0.9)
    # (FP, TP): curve from (recall 0, precision 0) to (1, 0.5), linear in between
    assert ap05 == pytest.approx(np.clip(0.5 * np.linspace(0, 1, 101)[11:] - 0.1, 0, None).mean() / 0.9)
    assert m["AP_per_threshold"]["0.5"] == pytest.approx(ap05)
    assert m["mAP"] == pytest.approx((3 * ap_tp_fp + ap05) / 4)
    assert m["mATE"] == pytest.approx(0.8)


def test_range_filter_drops_far_objects():
    gt = np.array([_box(10, 0), _box(60, 0)])
    fr = FrameDetections(np.array([_box(10, 0)]), np.array([0.9]), gt)
    assert detection_metrics([fr], max_range_m=50.0)["mAP"] == pytest.approx(1.0)
    assert detection_metrics([fr], max_range_m=100.0)["mAP"] < 1.0


def test_tp_errors_hand_values():
    assert float(box_iou_aligned(np.array([[4.0, 2.0, 1.0]]), np.array([[2.0, 2.0, 1.0]]))[0]) == pytest.approx(0.5)
    assert float(yaw_diff(np.array([3.0]), np.array([-3.0]))[0]) == pytest.approx(2 * np.pi - 6.0)
    # every TP has error 0.3 -> the curve is flat at 0.3
    assert tp_error_curve(np.array([0.3, 0.3]), np.array([True, True]), 2) == pytest.approx(0.3)
    assert tp_error_curve(np.array([]), np.array([], bool), 2) == 1.0
    assert nds(0.5, [0.2, 0.5, 2.0, 0.0]) == pytest.approx((2.5 + 0.8 + 0.5 + 0.0 + 1.0) / 10)


def test_ase_aoe_ave_on_one_match():
    gt = np.array([_box(0, 0, l=4, w=2, h=1, yaw=0.0, vx=10)])
    pred = np.array([_box(0.5, 0, l=2, w=2, h=1, yaw=0.5, vx=13, vy=4)])
    m = detection_metrics([FrameDetections(pred, np.array([0.9]), gt)])
    assert m["mATE"] == pytest.approx(0.5)
    assert m["mASE"] == pytest.approx(0.5)
    assert m["mAOE"] == pytest.approx(0.5)
    assert m["mAVE"] == pytest.approx(5.0)


def test_min_ade_fde_and_miss_rate():
    t = np.arange(1, 31)[:, None] * np.array([[1.0, 0.0]])
    future = t.copy()
    traj = np.stack([t + [0.0, 1.0], t + [0.0, 3.0]])  # offsets 1 m and 3 m
    ade, fde = min_ade_fde(traj, future, np.ones(30, bool))
    assert (ade, fde) == pytest.approx((1.0, 1.0))
    mask = np.zeros(30, bool)
    mask[:10] = True  # FDE at the last valid step
    assert min_ade_fde(traj + np.linspace(0, 1, 30)[None, :, None] * [1, 0], future, mask)[1] == pytest.approx(
        np.hypot(9 / 29, 1.0))
    gt = np.array([_box(0, 0), _box(20, 0)])
    fr = FrameDetections(gt.copy(), np.array([0.9, 0.8]), gt,
                         pred_traj=np.stack([traj, traj + [0.0, 2.0]]),
                         gt_future=np.stack([future, future]), gt_future_mask=np.ones((2, 30), bool))
    mm = motion_metrics([fr])
    assert mm["minADE"] == pytest.approx(2.0) and mm["minFDE"] == pytest.approx(2.0)
    assert mm["MR"] == pytest.approx(0.5)  # second object: best final error 3 m > 2 m


def test_lateral_column_bias_detects_snapping_to_anchor_columns():
    from perception.metrics import lateral_column_bias

    def box(x, y):
        return [x, y, 0.75, 5, 2, 1.5, 0, 0, 0]

    gt = np.array([box(10, 2.0), box(15, -4.0), box(40, 1.0)])  # mid-lane, on a column, too far ahead
    snapped = FrameDetections(np.array([box(10.5, 4.0), box(15, -4.2), box(40, 1.0)]), np.array([0.9, 0.9, 0.9]), gt)
    res = lateral_column_bias([snapped], 4.0)
    assert res["matched"] == 2  # the car 40 m ahead is outside |x| < 25 m
    assert res["gt_offset_mean_m"] == pytest.approx(1.0) and res["pred_offset_mean_m"] == pytest.approx(0.1)
    assert res["between_columns"] == {"n": 1, "lateral_error_m": pytest.approx(2.0)}
    assert res["on_columns"] == {"n": 1, "lateral_error_m": pytest.approx(0.2)}
    low = FrameDetections(snapped.pred_boxes, np.array([0.1, 0.1, 0.1]), gt)  # below the score threshold
    assert lateral_column_bias([low], 4.0)["matched"] == 0


def test_recall_by_range_counts_each_truth_once_per_range_bin():
    from perception.metrics import recall_by_range

    def box(x, y):
        return [x, y, 0.75, 5, 2, 1.5, 0, 0, 0]

    gt = np.array([box(6, 0), box(7, 2.5), box(15, 4), box(40, 0)])
    # One detection between the two near cars (1.0 and 1.8 m away): it finds the closer one only.
    # The 15 m car is found 0.5 m off; the far one is missed; a faint detection does not count.
    pred = np.array([box(6, 1.0), box(15.5, 4), box(40, 0)])
    res = recall_by_range([FrameDetections(pred, np.array([0.9, 0.9, 0.1]), gt)])
    assert res["0-10 m"] == {"n": 2, "recall": 0.5, "centre_error_median_m": pytest.approx(1.0)}
    assert res["10-20 m"] == {"n": 1, "recall": 1.0, "centre_error_median_m": pytest.approx(0.5)}
    assert res["20-30 m"] == {"n": 0, "recall": None, "centre_error_median_m": None}
    assert res["30-50 m"] == {"n": 1, "recall": 0.0, "centre_error_median_m": None}
    assert (res["score_threshold"], res["match_radius_m"]) == (0.3, 2.0)
    # A truth at exactly 50 m counts in the last bin; a detection exactly 2 m off does not match.
    edge = recall_by_range([FrameDetections(np.array([box(50, 2.0)]), np.array([0.9]), np.array([box(50, 0)]))])
    assert edge["30-50 m"] == {"n": 1, "recall": 0.0, "centre_error_median_m": None}


def test_recall_by_lateral_offset_splits_crossing_from_along_traffic():
    from perception.metrics import recall_by_lateral_offset

    def box(x, y, yaw=0.0, vx=0.0, vy=0.0):
        return [x, y, 0.75, 5, 2, 1.5, yaw, vx, vy]

    gt = np.array([
        box(10, 0, vx=20),                # along, in the ego's lane: found
        box(20, 8, vx=20),                # along, 8 m aside: missed
        box(25, -30, yaw=1.57, vy=8),     # crossing, 30 m to the left: found 1 m off
        box(30, 15, yaw=-1.57, vy=-8),    # crossing, 15 m to the right: only a faint detection
        box(5, 14, yaw=1.57, vy=1.0),     # across but standing (1 m/s): along traffic
        box(40, 40, yaw=1.57, vy=8),      # 56.6 m away: beyond the range, not counted
        box(-20, 3, yaw=3.1, vx=-15),     # oncoming, 3 m aside: crossing traffic, missed
        box(-10, -3, yaw=2 * np.pi - 0.1, vx=20),  # along (its yaw wraps to -0.1): missed
    ])
    pred = np.array([box(10, 0.5), box(25, -29), box(30, 15), box(40, 40)])
    res = recall_by_lateral_offset([FrameDetections(pred, np.array([0.9, 0.9, 0.1, 0.9]), gt)])
    assert res["along"]["0-6 m"] == {"n": 2, "recall": 0.5}
    assert res["along"]["6-12 m"] == {"n": 1, "recall": 0.0}
    assert res["along"]["12-20 m"] == {"n": 1, "recall": 0.0}
    assert res["crossing"]["12-20 m"] == {"n": 1, "recall": 0.0}
    assert res["crossing"]["20-35 m"] == {"n": 1, "recall": 1.0}
    assert res["crossing"]["0-6 m"] == {"n": 1, "recall": 0.0}
    assert res["crossing"]["6-12 m"] == {"n": 0, "recall": None}
    assert sum(b["n"] for part in ("along", "crossing") for b in res[part].values()) == 7
    # No frames, or none with cars: every bin empty.
    assert recall_by_lateral_offset([])["crossing"]["0-6 m"] == {"n": 0, "recall": None}
    assert (res["score_threshold"], res["match_radius_m"], res["max_range_m"]) == (0.3, 2.0, 50.0)


def test_range_bias_by_range_signs_the_radial_error_per_truth_range_bin():
    from perception.metrics import range_bias_by_range

    def box(x, y):
        return [x, y, 0.75, 5, 2, 1.5, 0, 0, 0]

    # A near car reported 3 m too far; at 10-20 m one too far (along its ray) and one too near; a
    # car behind 2.5 m too far (range grows backwards too); the 40 m car's only detection is 5 m
    # off (beyond the 4 m radius); a faint detection beside the 15 m car does not count.
    gt = np.array([box(6, 0), box(8, 8), box(15, -4), box(-25, 0), box(40, 0)])
    pred = np.array([box(9, 0), box(9, 9), box(13, -4), box(-27.5, 0), box(45, 0), box(15.2, -4)])
    scores = np.array([0.9, 0.9, 0.9, 0.9, 0.9, 0.1])
    res = range_bias_by_range([FrameDetections(pred, scores, gt)])
    assert res["0-10 m"] == {"n": 1, "range_error_median_m": pytest.approx(3.0), "range_error_mean_m": pytest.approx(3.0),
                             "too_far_fraction": 1.0}
    far, near = np.hypot(9, 9) - np.hypot(8, 8), np.hypot(13, 4) - np.hypot(15, 4)
    assert res["10-20 m"] == {"n": 2, "range_error_median_m": pytest.approx((far + near) / 2),
                              "range_error_mean_m": pytest.approx((far + near) / 2), "too_far_fraction": 0.5}
    assert res["20-30 m"]["n"] == 1 and res["20-30 m"]["range_error_median_m"] == pytest.approx(2.5)
    assert res["30-50 m"] == {"n": 0, "range_error_median_m": None, "range_error_mean_m": None, "too_far_fraction": None}
    assert (res["score_threshold"], res["match_radius_m"]) == (0.3, 4.0)
    # Two cars side by side, one detected: the missed one does not borrow its neighbour's
    # detection (one-to-one pairs); three errors in a bin give a median apart from the mean.
    pair = range_bias_by_range([FrameDetections(np.array([box(20.5, 0)]), np.array([0.9]), np.array([box(20, 0), box(20, 3.5)]))])
    assert pair["20-30 m"]["n"] == 1 and pair["20-30 m"]["range_error_median_m"] == pytest.approx(0.5)
    three = range_bias_by_range([FrameDetections(np.array([box(x, 0)]), np.array([0.9]), np.array([box(25, 0)]))
                                 for x in (25.5, 26.0, 28.0)])
    assert three["20-30 m"]["range_error_median_m"] == pytest.approx(1.0)
    assert three["20-30 m"]["range_error_mean_m"] == pytest.approx(4.5 / 3)
    # No detections at all: every bin empty, no error.
    empty = range_bias_by_range([FrameDetections(np.zeros((0, 9)), np.zeros(0), gt)])
    assert all(empty[k]["n"] == 0 for k in ("0-10 m", "10-20 m", "20-30 m", "30-50 m"))
