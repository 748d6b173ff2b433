"""Open-loop detection and motion metrics (notes/metrics.md), as pure functions over arrays.

Detection follows nuScenes with the simulator's single class (vehicle):
* matching by bird's-eye centre distance, predictions taken in descending score over all frames,
  each to the closest unmatched ground truth of its frame within the threshold;
* AP: precision interpolated at 101 recall points (np.interp, 0 beyond the largest recall), the
  bins with recall <= 0.1 dropped, precision reduced by 0.1 and clipped at 0, mean rescaled by
  1 / (1 - 0.1); mAP = mean over thresholds {0.5, 1, 2, 4} m (one class);
* true-positive errors at 2 m, each the cumulative mean over TPs interpolated on the same recall
  grid and averaged over the bins from recall 0.1 to the largest recall reached (1.0 when that
  is below 0.1): ATE (centre distance [m]), ASE (1 - IoU after aligning centre and heading),
  AOE (|yaw difference| wrapped to [0, pi] [rad]), AVE (velocity difference [m/s]);
* NDS = (5 mAP + sum over the TP errors used of (1 - min(1, err))) / 10, with the four errors
  ATE, ASE, AOE, AVE (no attribute error in the simulator), so its maximum here is 0.9.
Range: predictions and ground truth farther than `max_range_m` (50 m) from the ego are dropped.

Motion, on the detection TPs at 2 m: minADE / minFDE over K modes [m] (masked by the future's
validity; FDE at the last valid step) and MR: share of matched objects whose best mode's final
error exceeds 2 m.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

DIST_THRESHOLDS_M = (0.5, 1.0, 2.0, 4.0)
TP_THRESHOLD_M = 2.0
MIN_RECALL = 0.1
MIN_PRECISION = 0.1
MISS_THRESHOLD_M = 2.0


@dataclass(frozen=True)
class FrameDetections:
    """One frame's predictions and ground truth, ego frame.

    pred_boxes (D, 9) [x, y, z, l, w, h, yaw, vx, vy]; pred_scores (D,); pred_traj (D, K, S, 2)
    or None; gt_boxes (G, 9); gt_future (G, S, 2) or None; gt_future_mask (G, S) or None.
    """

    pred_boxes: np.ndarray
    pred_scores: np.ndarray
    gt_boxes: np.ndarray
    pred_traj: np.ndarray | None = None
    gt_future: np.ndarray | None = None
    gt_future_mask: np.ndarray | None = None


def _in_range(boxes: np.ndarray, max_range_m: float) -> np.ndarray:
    return np.hypot(boxes[:, 0], boxes[:, 1]) <= max_range_m if len(boxes) else np.zeros(0, bool)


def match_frames(frames: list[FrameDetections], threshold_m: float) -> tuple[np.ndarray, np.ndarray, list[tuple]]:
    """Greedy nuScenes matching across frames. Returns (scores sorted descending, tp flags, and
    for every TP (frame index, pred index, gt index, distance))."""
    entries = [(float(s), fi, pi) for fi, fr in enumerate(frames) for pi, s in enumerate(fr.pred_scores)]
    entries.sort(key=lambda e: -e[0])
    taken = [np.zeros(len(fr.gt_boxes), bool) for fr in frames]
    scores = np.array([e[0] for e in entries])
    tp = np.zeros(len(entries), bool)
    matches = []
    for k, (_, fi, pi) in enumerate(entries):
        gt = frames[fi].gt_boxes
        if not len(gt):
            continue
        d = np.hypot(gt[:, 0] - frames[fi].pred_boxes[pi, 0], gt[:, 1] - frames[fi].pred_boxes[pi, 1])
        d[taken[fi]] = np.inf
        j = int(np.argmin(d))
        if d[j] < threshold_m:
            taken[fi][j] = True
            tp[k] = True
            matches.append((fi, pi, j, float(d[j])))
    return scores, tp, matches


def precision_recall(tp: np.ndarray, n_gt: int) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative precision and recall over predictions sorted by score."""
    ctp = np.cumsum(tp)
    cfp = np.cumsum(~tp)
    prec = ctp / np.maximum(ctp + cfp, 1)
    rec = ctp / max(n_gt, 1)
    return prec, rec


def average_precision(tp: np.ndarray, n_gt: int, min_recall: float = MIN_RECALL,
                      min_precision: float = MIN_PRECISION) -> float:
    """nuScenes AP from TP flags (sorted by descending score) and the number of ground truths."""
    if n_gt == 0 or len(tp) == 0:
        return 0.0
    prec, rec = precision_recall(tp, n_gt)
    grid = np.linspace(0, 1, 101)
    p = np.interp(grid, rec, prec, right=0)
    p = p[round(100 * min_recall) + 1:]
    p = np.clip(p - min_precision, 0, None)
    return float(np.mean(p) / (1 - min_precision))


def box_iou_aligned(pred_size: np.ndarray, gt_size: np.ndarray) -> np.ndarray:
    """3-D IoU of boxes with the same centre and heading: sizes (n, 3) [l, w, h]."""
    inter = np.prod(np.minimum(pred_size, gt_size), axis=1)
    union = np.prod(pred_size, axis=1) + np.prod(gt_size, axis=1) - inter
    return inter / np.maximum(union, 1e-9)


def yaw_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| wrapped to [0, pi] [rad]."""
    d = np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)
    return d


def tp_error_curve(errors: np.ndarray, tp: np.ndarray, n_gt: int, min_recall: float = MIN_RECALL) -> float:
    """nuScenes TP metric: cumulative mean of the TP errors on the 101-point recall grid, averaged
    from recall min_recall to the largest recall reached; 1.0 when that is below min_recall."""
    if n_gt == 0 or not tp.any():
        return 1.0
    _, rec = precision_recall(tp, n_gt)
    tp_rec = rec[tp]
    cum = np.cumsum(errors) / np.arange(1, len(errors) + 1)
    grid = np.linspace(0, 1, 101)
    max_rec = tp_rec[-1]
    if max_rec < min_recall:
        return 1.0
    interp = np.interp(grid, tp_rec, cum, right=np.nan)
    first = round(100 * min_recall) + 1
    last = int(np.floor(max_rec * 100 + 1e-9))
    vals = interp[first:last + 1]
    vals = vals[np.isfinite(vals)]
    return float(np.mean(vals)) if len(vals) else float(cum[-1])


def detection_metrics(frames: list[FrameDetections], max_range_m: float = 50.0) -> dict[str, float]:
    """mAP, NDS, mATE, mASE, mAOE, mAVE (see the module docstring) over frames."""
    frames = [_filter(fr, max_range_m) for fr in frames]
    n_gt = sum(len(fr.gt_boxes) for fr in frames)
    aps = {}
    tp_at = None
    for thr in DIST_THRESHOLDS_M:
        scores, tp, matches = match_frames(frames, thr)
        aps[thr] = average_precision(tp, n_gt)
        if thr == TP_THRESHOLD_M:
            tp_at = (tp, matches)
    mAP = float(np.mean(list(aps.values())))
    tp, matches = tp_at
    errs = {"mATE": [], "mASE": [], "mAOE": [], "mAVE": []}
    for fi, pi, gi, d in matches:
        p, g = frames[fi].pred_boxes[pi], frames[fi].gt_boxes[gi]
        errs["mATE"].append(d)
        errs["mASE"].append(1 - float(box_iou_aligned(p[None, 3:6], g[None, 3:6])[0]))
        errs["mAOE"].append(float(yaw_diff(np.array([p[6]]), np.array([g[6]]))[0]))
        errs["mAVE"].append(float(np.hypot(p[7] - g[7], p[8] - g[8])))
    out = {"mAP": mAP}
    for k, v in errs.items():
        out[k] = tp_error_curve(np.array(v), tp, n_gt)
    out["NDS"] = nds(mAP, [out[k] for k in errs])
    out["AP_per_threshold"] = {str(k): v for k, v in aps.items()}
    out["num_gt"] = n_gt
    out["NDS_tp_errors"] = ["mATE", "mASE", "mAOE", "mAVE"]
    return out


def nds(mAP: float, tp_errors: list[float]) -> float:
    """(5 mAP + sum(1 - min(1, err))) / 10 over the TP errors used."""
    return float((5 * mAP + sum(1 - min(1.0, e) for e in tp_errors)) / 10)


def motion_metrics(frames: list[FrameDetections], max_range_m: float = 50.0,
                   threshold_m: float = TP_THRESHOLD_M) -> dict[str, float]:
    """minADE, minFDE [m] and MR (best mode's final error > 2 m) over TP matches at 2 m."""
    frames = [_filter(fr, max_range_m) for fr in frames]
    _, _, matches = match_frames(frames, threshold_m)
    ades, fdes = [], []
    for fi, pi, gi, _ in matches:
        fr = frames[fi]
        if fr.pred_traj is None or fr.gt_future is None:
            continue
        mask = fr.gt_future_mask[gi] if fr.gt_future_mask is not None else np.ones(fr.gt_future.shape[1], bool)
        if not mask.any():
            continue
        ade, fde = min_ade_fde(fr.pred_traj[pi], fr.gt_future[gi], mask)
        ades.append(ade)
        fdes.append(fde)
    if not ades:
        return {"minADE": float("nan"), "minFDE": float("nan"), "MR": float("nan"), "num_matched": 0}
    fdes_a = np.array(fdes)
    return {"minADE": float(np.mean(ades)), "minFDE": float(np.mean(fdes_a)),
            "MR": float(np.mean(fdes_a > MISS_THRESHOLD_M)), "num_matched": len(ades)}


def min_ade_fde(traj: np.ndarray, future: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """traj (K, S, 2), future (S, 2), mask (S,) -> (min over modes of ADE, min over modes of FDE) [m]."""
    err = np.linalg.norm(traj - future[None], axis=-1)  # (K, S)
    ade = (err * mask[None]).sum(-1) / mask.sum()
    last = int(np.nonzero(mask)[0][-1])
    return float(ade.min()), float(err[:, last].min())


def _filter(fr: FrameDetections, max_range_m: float) -> FrameDetections:
    kp = _in_range(fr.pred_boxes, max_range_m)
    kg = _in_range(fr.gt_boxes, max_range_m)
    return FrameDetections(
        fr.pred_boxes[kp], fr.pred_scores[kp], fr.gt_boxes[kg],
        None if fr.pred_traj is None else fr.pred_traj[kp],
        None if fr.gt_future is None else fr.gt_future[kg],
        None if fr.gt_future_mask is None else fr.gt_future_mask[kg],
    )


def lateral_column_bias(frames: list[FrameDetections], column_spacing_m: float, *, column_origin_m: float = 0.0,
                        score_threshold: float = 0.3,
                        max_abs_x_m: float = 25.0, max_abs_y_m: float = 10.0, match_radius_m: float = 4.0,
                        between_m: float = 1.0) -> dict[str, Any]:
    """Do detections snap to the anchor columns (lateral offsets column_origin_m + k *
    column_spacing_m in the ego frame)? For each ground-truth box with |x| < max_abs_x_m and |y| < max_abs_y_m, the nearest
    detection (score >= score_threshold) within match_radius_m [m]. Returns {matched,
    gt_offset_mean_m, pred_offset_mean_m (mean distance to the nearest column), between_columns /
    on_columns: {n, lateral_error_m}} where a truth more than between_m from every column is
    'between' (the ego mid lane change). A detector that snaps has pred_offset << gt_offset and a
    large lateral error between the columns. A diagnostic, not a metrics.md metric."""
    gt_y, pred_y = [], []
    for f in frames:
        keep = f.pred_scores >= score_threshold
        pred = f.pred_boxes[keep]
        if not len(pred) or not len(f.gt_boxes):
            continue
        near = (np.abs(f.gt_boxes[:, 0]) < max_abs_x_m) & (np.abs(f.gt_boxes[:, 1]) < max_abs_y_m)
        for g in f.gt_boxes[near]:
            d = np.hypot(pred[:, 0] - g[0], pred[:, 1] - g[1])
            j = int(np.argmin(d))
            if d[j] < match_radius_m:
                gt_y.append(g[1])
                pred_y.append(pred[j, 1])
    gt_y, pred_y = np.asarray(gt_y, float), np.asarray(pred_y, float)
    half = column_spacing_m / 2
    off = lambda y: np.abs((y - column_origin_m + half) % column_spacing_m - half)
    between = off(gt_y) > between_m
    err = np.abs(pred_y - gt_y)
    mean = lambda v: float(v.mean()) if len(v) else None  # None, not NaN: metrics.json stays valid JSON
    part = lambda m: {"n": int(m.sum()), "lateral_error_m": mean(err[m])}
    return {"matched": int(len(gt_y)), "column_spacing_m": column_spacing_m, "column_origin_m": column_origin_m,
            "gt_offset_mean_m": mean(off(gt_y)), "pred_offset_mean_m": mean(off(pred_y)),
            "between_columns": part(between), "on_columns": part(~between)}


def _range_bins(ranges: np.ndarray, bins_m: tuple[float, ...]):
    """("<lo>-<hi> m", mask) per range bin [lo, hi), the last one closed (as _in_range keeps a truth
    at exactly the detection range)."""
    last = len(bins_m) - 2
    for i, (lo, hi) in enumerate(zip(bins_m[:-1], bins_m[1:])):
        yield f"{lo:g}-{hi:g} m", (ranges >= lo) & ((ranges <= hi) if i == last else (ranges < hi))


def _match_distances(gt: np.ndarray, pred: np.ndarray, radius_m: float) -> np.ndarray:
    """Per truth (G,): the centre distance [m] to the detection `_greedy_centre_pairs` pairs it
    with, inf where none."""
    err = np.full(len(gt), np.inf)
    for g, _, dist in _greedy_centre_pairs(gt, pred, radius_m):
        err[g] = dist
    return err


def _greedy_centre_pairs(gt: np.ndarray, pred: np.ndarray, radius_m: float) -> list[tuple[int, int, float]]:
    """One-to-one pairs (truth index, detection index, centre distance [m]) of one frame, nearest
    pairs first, distances strictly below radius_m."""
    if not len(gt) or not len(pred):
        return []
    d = np.hypot(gt[:, None, 0] - pred[None, :, 0], gt[:, None, 1] - pred[None, :, 1])
    gi, pi = np.unravel_index(np.argsort(d, axis=None), d.shape)
    used_g, used_p, pairs = set(), set(), []
    for g, q in zip(gi, pi):
        if d[g, q] >= radius_m:
            break
        if g in used_g or q in used_p:
            continue
        used_g.add(g)
        used_p.add(q)
        pairs.append((int(g), int(q), float(d[g, q])))
    return pairs


def range_bias_by_range(frames: list[FrameDetections], *, range_bins_m: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, 50.0),
                        score_threshold: float = 0.3, match_radius_m: float = 4.0) -> dict[str, Any]:
    """Are cars reported too far or too near? Per frame, truths and detections (score >=
    score_threshold) are paired one to one, nearest pairs first, centres closer than
    match_radius_m [m] (as recall_by_range: a missed car does not borrow its neighbour's
    detection); each pair's signed radial error, detection range minus truth range [m] (> 0:
    reported too far), by the truth's range bin
    [lo, hi) (the last one closed). Returns {"<lo>-<hi> m": {n (matched), range_error_median_m,
    range_error_mean_m, too_far_fraction}} and the matching parameters. A planner brakes late for
    a car reported too far; the AP's centre-distance thresholds do not say which way a box is off.
    The radius is wider than recall_by_range's so that the errors it measures are not cut off at
    2 m. A diagnostic, not a metrics.md metric."""
    errs: list[tuple[float, float]] = []  # (truth range, signed radial error)
    for f in frames:
        pred = f.pred_boxes[f.pred_scores >= score_threshold]
        if not len(f.gt_boxes) or not len(pred):
            continue
        rng_g = np.hypot(f.gt_boxes[:, 0], f.gt_boxes[:, 1])
        rng_p = np.hypot(pred[:, 0], pred[:, 1])
        pairs = _greedy_centre_pairs(f.gt_boxes, pred, match_radius_m)
        errs.extend((float(rng_g[g]), float(rng_p[q] - rng_g[g])) for g, q, _ in pairs)
    arr = np.asarray(errs, float).reshape(-1, 2)
    out: dict[str, Any] = {"score_threshold": score_threshold, "match_radius_m": match_radius_m}
    for name, m in _range_bins(arr[:, 0], range_bins_m):
        e = arr[m, 1]
        out[name] = {"n": int(m.sum()),
                     "range_error_median_m": float(np.median(e)) if len(e) else None,
                     "range_error_mean_m": float(np.mean(e)) if len(e) else None,
                     "too_far_fraction": float(np.mean(e > 0)) if len(e) else None}
    return out


CROSSING_MIN_ANGLE_RAD = 0.5  # cars heading this far off the ego's heading ...
CROSSING_MIN_SPEED_MPS = 2.0  # ... and moving: crossing (or oncoming) traffic


def is_crossing(yaw_offset, speed):
    """Crossing (or oncoming) traffic: heading more than CROSSING_MIN_ANGLE_RAD off the ego's
    (yaw_offset [rad], any wrap) and faster than CROSSING_MIN_SPEED_MPS (speed [m/s]). Arrays
    or floats; the one definition the detection and tracking diagnostics share."""
    off = np.abs((np.asarray(yaw_offset, dtype=float) + np.pi) % (2 * np.pi) - np.pi)
    return (off > CROSSING_MIN_ANGLE_RAD) & (np.asarray(speed, dtype=float) > CROSSING_MIN_SPEED_MPS)


def recall_by_lateral_offset(frames: list[FrameDetections], *, lateral_bins_m: tuple[float, ...] = (0.0, 6.0, 12.0, 20.0, 35.0, 50.0),
                             max_range_m: float = 50.0, score_threshold: float = 0.3,
                             match_radius_m: float = 2.0) -> dict[str, Any]:
    """How often a ground-truth car within max_range_m [m] is found, by its ego-frame lateral
    offset |y| [m], for crossing (and oncoming) cars (`is_crossing`) and for the others apart. Matching as recall_by_range.
    Returns {"crossing" | "along": {"<lo>-<hi> m": {n, recall}}} and the matching parameters.
    Why: the detector's queries start within +-anchor_y_range_m of the ego, and the cars beyond
    -- the traffic crossing a junction ahead -- are the ones `full` met too late. A diagnostic,
    not a metrics.md metric."""
    rows: list[tuple[float, bool, bool]] = []  # (|y|, crossing, found)
    for f in frames:
        gt = f.gt_boxes[_in_range(f.gt_boxes, max_range_m)] if len(f.gt_boxes) else f.gt_boxes
        if not len(gt):
            continue
        found = np.isfinite(_match_distances(gt, f.pred_boxes[f.pred_scores >= score_threshold], match_radius_m))
        crossing = is_crossing(gt[:, 6], np.hypot(gt[:, 7], gt[:, 8]))
        rows.extend(zip(np.abs(gt[:, 1]).tolist(), crossing.tolist(), found.tolist()))
    arr = np.asarray(rows, float).reshape(-1, 3)
    out: dict[str, Any] = {"score_threshold": score_threshold, "match_radius_m": match_radius_m, "max_range_m": max_range_m}
    for name, group in (("crossing", arr[:, 1] > 0.5), ("along", arr[:, 1] < 0.5)):
        part = {}
        for bin_name, m in _range_bins(arr[:, 0], lateral_bins_m):
            m = m & group
            part[bin_name] = {"n": int(m.sum()), "recall": float(arr[m, 2].mean()) if m.any() else None}
        out[name] = part
    return out


def recall_by_range(frames: list[FrameDetections], *, range_bins_m: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, 50.0),
                    score_threshold: float = 0.3, match_radius_m: float = 2.0) -> dict[str, Any]:
    """How often a ground-truth car is found, by its range from the ego. Per frame, each truth is
    matched greedily (nearest pairs first, one detection per truth) to a detection with score >=
    score_threshold whose centre lies closer than match_radius_m [m] (strictly, as match_frames).
    Returns {"<lo>-<hi> m": {n, recall, centre_error_median_m}} for the range bins [lo, hi) (the
    last one closed, as _in_range keeps a truth at exactly the detection range) and the matching
    parameters. Near cars are the ones a planner must place right; the range-averaged AP hides
    them. Its own matching (one frame at a time, no score order) rather than match_frames': a
    recall per truth, not a precision-recall curve. A diagnostic, not a metrics.md metric."""
    found: list[tuple[float, float]] = []  # (range, centre error or inf)
    for f in frames:
        if not len(f.gt_boxes):
            continue
        rng = np.hypot(f.gt_boxes[:, 0], f.gt_boxes[:, 1])
        err = _match_distances(f.gt_boxes, f.pred_boxes[f.pred_scores >= score_threshold], match_radius_m)
        found.extend(zip(rng.tolist(), err.tolist()))
    arr = np.asarray(found, float).reshape(-1, 2)
    out: dict[str, Any] = {"score_threshold": score_threshold, "match_radius_m": match_radius_m}
    for name, m in _range_bins(arr[:, 0], range_bins_m):
        hit = arr[m, 1][np.isfinite(arr[m, 1])]
        out[name] = {"n": int(m.sum()), "recall": float(len(hit) / m.sum()) if m.any() else None,
                     "centre_error_median_m": float(np.median(hit)) if len(hit) else None}
    return out
