"""Tracking metrics: CLEAR-MOT (MOTA, MOTP, IDS) and nuScenes' AMOTA / AMOTP.

Matching per frame follows CLEAR-MOT as py-motmetrics implements it: a ground-truth object keeps
its previous track while the two stay within the distance threshold; the rest are matched by the
Hungarian method on centre distance (<= threshold). An identity switch is a ground-truth object
matched to a different track than the one it was last matched to.
AMOTA (nuScenes): MOTAR = max(0, 1 - (IDS + FP + FN - (1 - r) P) / (r P)) averaged over recall
levels r in [0.1, 1] (40 points); AMOTP: MOTP averaged over the same levels, with the threshold
distance where a recall level is not reached.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

MATCH_THRESHOLD_M = 2.0
RECALL_LEVELS = np.linspace(0.1, 1.0, 40)


@dataclass(frozen=True)
class FrameObjects:
    """One frame: ground truth ids (G,) and positions (G, 2); hypotheses (track) ids (H,),
    positions (H, 2) and scores (H,)."""

    gt_ids: np.ndarray
    gt_xy: np.ndarray
    hyp_ids: np.ndarray
    hyp_xy: np.ndarray
    hyp_scores: np.ndarray


@dataclass(frozen=True)
class ClearMot:
    num_gt: int
    tp: int
    fp: int
    fn: int
    ids: int
    distance_sum: float

    @property
    def mota(self) -> float:
        return 1.0 - (self.fn + self.fp + self.ids) / self.num_gt if self.num_gt else 0.0

    @property
    def motp(self) -> float:
        return self.distance_sum / self.tp if self.tp else MATCH_THRESHOLD_M

    @property
    def recall(self) -> float:
        return self.tp / self.num_gt if self.num_gt else 0.0


def frame_matches(frame: FrameObjects, previous: dict[int, int], threshold_m: float = MATCH_THRESHOLD_M) -> list[tuple[int, int, float]]:
    """(gt index, hyp index, distance) matches of one frame given last frame's gt->track map."""
    g, h = len(frame.gt_ids), len(frame.hyp_ids)
    if g == 0 or h == 0:
        return []
    dist = np.linalg.norm(frame.gt_xy[:, None, :] - frame.hyp_xy[None, :, :], axis=-1)
    matches = []
    used_g, used_h = set(), set()
    hyp_index = {int(t): j for j, t in enumerate(frame.hyp_ids)}
    for i, gid in enumerate(frame.gt_ids):
        tid = previous.get(int(gid))
        if tid is not None and tid in hyp_index:
            j = hyp_index[tid]
            if dist[i, j] <= threshold_m and j not in used_h:
                matches.append((i, j, float(dist[i, j])))
                used_g.add(i)
                used_h.add(j)
    rest_g = [i for i in range(g) if i not in used_g]
    rest_h = [j for j in range(h) if j not in used_h]
    if rest_g and rest_h:
        sub = dist[np.ix_(rest_g, rest_h)]
        cost = np.where(sub <= threshold_m, sub, 1e9)
        rows, cols = linear_sum_assignment(cost)
        for r, c in zip(rows, cols):
            if cost[r, c] < 1e9:
                matches.append((rest_g[r], rest_h[c], float(sub[r, c])))
    return matches


def clear_mot(frames: list[FrameObjects], threshold_m: float = MATCH_THRESHOLD_M, min_score: float = -np.inf) -> ClearMot:
    """CLEAR-MOT counts over a sequence, keeping only hypotheses with score >= min_score."""
    previous: dict[int, int] = {}
    last_match: dict[int, int] = {}
    num_gt = tp = fp = fn = ids = 0
    dist_sum = 0.0
    for fr in frames:
        keep = fr.hyp_scores >= min_score
        fr = FrameObjects(fr.gt_ids, fr.gt_xy, fr.hyp_ids[keep], fr.hyp_xy[keep], fr.hyp_scores[keep])
        matches = frame_matches(fr, previous, threshold_m)
        current = {}
        for i, j, d in matches:
            gid, tid = int(fr.gt_ids[i]), int(fr.hyp_ids[j])
            if gid in last_match and last_match[gid] != tid:
                ids += 1
            last_match[gid] = tid
            current[gid] = tid
            dist_sum += d
        previous = current
        num_gt += len(fr.gt_ids)
        tp += len(matches)
        fn += len(fr.gt_ids) - len(matches)
        fp += len(fr.hyp_ids) - len(matches)
    return ClearMot(num_gt, tp, fp, fn, ids, dist_sum)


def amota(frames: list[FrameObjects], threshold_m: float = MATCH_THRESHOLD_M, n_thresholds: int = 40) -> dict:
    """AMOTA, AMOTP, and MOTA / IDS at the threshold of best MOTA, nuScenes-style."""
    scores = np.concatenate([f.hyp_scores for f in frames]) if frames else np.zeros(0)
    num_gt = sum(len(f.gt_ids) for f in frames)
    if num_gt == 0:
        return {"AMOTA": 0.0, "AMOTP": threshold_m, "MOTA": 0.0, "IDS": 0, "MOTP": threshold_m, "recall": 0.0}
    thresholds = np.unique(np.quantile(scores, np.linspace(0, 1, n_thresholds))) if scores.size else np.array([0.0])
    curve = []
    for thr in thresholds:
        m = clear_mot(frames, threshold_m, float(thr))
        curve.append((m.recall, m))
    motars, motps = [], []
    for r in RECALL_LEVELS:
        reaching = [m for rec, m in curve if rec >= r]
        if not reaching:
            motars.append(0.0)
            motps.append(threshold_m)
            continue
        # The highest score threshold that still reaches recall r (fewest false positives).
        m = reaching[-1]
        p = m.num_gt
        motar = 1.0 - (m.ids + m.fp + m.fn - (1.0 - r) * p) / (r * p)
        motars.append(min(1.0, max(0.0, motar)))  # a recall above r counts as reaching r exactly
        motps.append(m.motp)
    best = max((m for _, m in curve), key=lambda m: m.mota)
    return {
        "AMOTA": float(np.mean(motars)),
        "AMOTP": float(np.mean(motps)),
        "MOTA": float(best.mota),
        "IDS": int(best.ids),
        "MOTP": float(best.motp),
        "recall": float(best.recall),
    }
