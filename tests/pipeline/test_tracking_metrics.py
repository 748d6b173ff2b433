"""Tracking metrics: hand-worked CLEAR-MOT, cross-checked against py-motmetrics."""

import numpy as np
import pytest

from pipeline.tracking_metrics import FrameObjects, amota, clear_mot


def _frame(gt, hyp):
    gt_ids = np.array([g[0] for g in gt], dtype=int)
    gt_xy = np.array([g[1:] for g in gt], dtype=float).reshape(-1, 2)
    hyp_ids = np.array([h[0] for h in hyp], dtype=int)
    hyp_xy = np.array([h[1:3] for h in hyp], dtype=float).reshape(-1, 2)
    scores = np.array([h[3] if len(h) > 3 else 1.0 for h in hyp], dtype=float)
    return FrameObjects(gt_ids, gt_xy, hyp_ids, hyp_xy, scores)


def test_hand_worked_switch_fp_and_miss():
    frames = [
        _frame([(1, 0, 0), (2, 10, 0)], [(7, 0.2, 0), (8, 10, 0.5)]),
        _frame([(1, 1, 0), (2, 11, 0)], [(9, 1.1, 0), (8, 11, 0), (5, 30, 0)]),  # switch 7->9, one FP
        _frame([(1, 2, 0), (2, 12, 0)], [(9, 2, 0)]),  # gt 2 missed
    ]
    m = clear_mot(frames)
    assert (m.num_gt, m.tp, m.fp, m.fn, m.ids) == (6, 5, 1, 1, 1)
    assert m.mota == pytest.approx(1 - 3 / 6)


def test_matches_py_motmetrics_on_random_sequences():
    mm = pytest.importorskip("motmetrics")
    rng = np.random.default_rng(0)
    for trial in range(5):
        frames = []
        acc = mm.MOTAccumulator(auto_id=True)
        for t in range(30):
            n = 6
            gt_xy = np.stack([np.arange(n) * 6.0 + 0.3 * t, rng.normal(0, 0.1, n)], axis=1)
            keep = rng.random(n) > 0.15
            hyp_xy = gt_xy[keep] + rng.normal(0, 0.8, (keep.sum(), 2))
            hyp_ids = np.flatnonzero(keep) + 100 * (rng.random(keep.sum()) < 0.05)  # occasional id swaps
            extra = rng.random() < 0.3
            if extra:
                hyp_xy = np.vstack([hyp_xy, rng.uniform(0, 40, (1, 2))])
                hyp_ids = np.append(hyp_ids, 999)
            frames.append(FrameObjects(np.arange(n), gt_xy, hyp_ids, hyp_xy, np.ones(len(hyp_ids))))
            d2 = mm.distances.norm2squared_matrix(gt_xy, hyp_xy, max_d2=4.0)
            acc.update(list(range(n)), list(hyp_ids), np.sqrt(d2))
        ours = clear_mot(frames)
        ref = mm.metrics.create().compute(acc, metrics=["mota", "num_switches", "num_false_positives", "num_misses"], name="x")
        assert ours.ids == int(ref["num_switches"].iloc[0]), trial
        assert ours.fp == int(ref["num_false_positives"].iloc[0])
        assert ours.fn == int(ref["num_misses"].iloc[0])
        assert ours.mota == pytest.approx(float(ref["mota"].iloc[0]))


def test_amota_perfect_and_empty():
    frames = [_frame([(1, t, 0)], [(1, t, 0, 0.9)]) for t in range(10)]
    res = amota(frames)
    assert res["AMOTA"] == pytest.approx(1.0) and res["AMOTP"] == pytest.approx(0.0) and res["IDS"] == 0
    res = amota([_frame([(1, 0, 0)], [])])
    assert res["AMOTA"] == 0.0 and res["AMOTP"] == 2.0


def test_velocity_errors_summarise_all_and_crossing_pairs():
    from pipeline.open_loop import velocity_errors

    out = velocity_errors([0.5, 1.0, 4.0, 6.0], [False, False, True, True])
    assert out["all"] == {"median": 2.5, "mean": 2.875, "share_over_3": 0.5, "n": 4}
    assert out["crossing"] == {"median": 5.0, "mean": 5.0, "share_over_3": 1.0, "n": 2}
    empty = velocity_errors([], [])
    assert empty["all"]["n"] == 0 and empty["all"]["median"] is None and empty["crossing"]["n"] == 0
    assert "crossing_by_track_hits" not in out and "along_track_median_m" not in out["all"]


def test_velocity_errors_split_crossing_cars_by_track_age_and_report_the_lag():
    from pipeline.open_loop import velocity_errors

    out = velocity_errors([8.0, 6.0, 1.0, 0.5, 9.0], [True, True, True, True, False], hits=[2, 5, 7, 30, 1],
                          along_track_m=[-1.0, -0.6, -0.2, 0.0, 3.0])
    bins = out["crossing_by_track_hits"]
    assert list(bins) == ["1-5", "6-10", "11+"]
    assert bins["1-5"]["n"] == 2 and bins["1-5"]["median"] == 7.0 and bins["1-5"]["along_track_median_m"] == -0.8
    assert bins["6-10"]["n"] == 1 and bins["11+"]["n"] == 1 and bins["11+"]["median"] == 0.5
    assert out["crossing"]["along_track_median_m"] == pytest.approx(-0.4)
    assert out["all"]["along_track_median_m"] == -0.2  # the non-crossing pair counts for "all" only
    none = velocity_errors([1.0], [False], hits=[3], along_track_m=[0.0])["crossing_by_track_hits"]["1-5"]
    assert none == {"median": None, "mean": None, "share_over_3": None, "n": 0, "along_track_median_m": None}
    # A standing car has no direction (NaN): its velocity error counts, its lag is left out.
    standing = velocity_errors([1.0, 2.0], [False, False], along_track_m=[float("nan"), -0.5])["all"]
    assert standing["n"] == 2 and standing["along_track_median_m"] == -0.5
    assert velocity_errors([1.0], [False], along_track_m=[float("nan")])["all"]["along_track_median_m"] is None
