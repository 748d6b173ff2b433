"""planner.types geometry: the separating-axis box test, vectorised and one-stage."""

import math

import numpy as np

from planner.types import box_corners, boxes_overlap, oriented_boxes_overlap


def _corners_overlap(a, b) -> bool:
    """The reference: both boxes' corners projected on each of the four edge normals."""
    ca_, cb = box_corners(*a), box_corners(*b)
    for h in (a[2], a[2] + math.pi / 2, b[2], b[2] + math.pi / 2):
        axis = np.array([math.cos(h), math.sin(h)])
        pa, pb = ca_ @ axis, cb @ axis
        if pa.max() < pb.min() or pb.max() < pa.min():
            return False
    return True


def test_oriented_boxes_overlap_matches_the_corner_projections():
    rng = np.random.default_rng(3)
    K = 400
    d = rng.uniform(-7.0, 7.0, size=(K, 2))
    ha, hb = rng.uniform(-math.pi, math.pi, size=(2, K))
    got = oriented_boxes_overlap(d, ha, (2.5, 1.0), hb, (3.0, 1.2))
    want = [_corners_overlap((d[k, 0], d[k, 1], ha[k], 5.0, 2.0), (0.0, 0.0, hb[k], 6.0, 2.4)) for k in range(K)]
    assert got.tolist() == want
    assert 0 < got.sum() < K  # both outcomes exercised
    assert [boxes_overlap((d[k, 0], d[k, 1], ha[k], 5.0, 2.0), (0.0, 0.0, hb[k], 6.0, 2.4)) for k in range(K)] == want


def test_touching_boxes_overlap():
    """Two aligned 4 x 2 boxes 4 m apart touch end to end: overlapping; 1 mm more, apart. A box
    crossing another at 90 degrees reaches its half-length plus the other's half-width."""
    zero = np.zeros(1)
    assert oriented_boxes_overlap(np.array([[4.0, 0.0]]), zero, (2.0, 1.0), zero, (2.0, 1.0))[0]
    assert not oriented_boxes_overlap(np.array([[4.001, 0.0]]), zero, (2.0, 1.0), zero, (2.0, 1.0))[0]
    assert boxes_overlap((0.0, 3.4, math.pi / 2, 5.0, 2.0), (0.0, 0.0, 0.0, 5.0, 2.0))  # 2.5 + 1 = 3.5 across
    assert not boxes_overlap((0.0, 3.6, math.pi / 2, 5.0, 2.0), (0.0, 0.0, 0.0, 5.0, 2.0))


def test_a_box_with_a_non_finite_number_counts_as_overlapping():
    """A diverged plan (NaN position or heading) must not pass a collision check: counted as a
    hit, as the corner-projection test always answered; the finite rows are unaffected."""
    d = np.array([[np.nan, 0.0], [100.0, 0.0], [100.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    ha = np.array([0.0, np.nan, 0.0, 0.0, np.nan])  # the last: near, its heading NaN
    assert oriented_boxes_overlap(d, ha, (2.5, 1.0), np.zeros(5), (2.5, 1.0)).tolist() == [True, True, False, True, True]
    assert oriented_boxes_overlap(d[2:4], ha[2:4], (np.nan, 1.0), np.zeros(2), (2.5, 1.0)).tolist() == [True, True]
    assert boxes_overlap((np.nan, 0.0, 0.0, 5.0, 2.0), (100.0, 0.0, 0.0, 5.0, 2.0))
    assert boxes_overlap((0.0, 0.0, 0.0, np.nan, 2.0), (100.0, 0.0, 0.0, 5.0, 2.0))
