"""Steering circle, dynamic unit sizes, partition start point, transforms and projection."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from perception.geometry import (dynamic_unit_sizes, ego_to_world, make_camera_rig, partition_start_column,
                                 project_points, start_unit_index, steering_circle, world_to_ego)
from perception.heads import relative_transforms


def _t(*xy):
    return torch.tensor(xy, dtype=torch.float64)


def test_circle_through_three_points_on_unit_circle():
    # (1, 0), (0, 1), (-1, 0) lie on the unit circle centred at the origin.
    xc, yc, r = steering_circle(_t(1.0, 0.0), _t(0.0, 1.0), _t(-1.0, 0.0))
    assert float(xc) == pytest.approx(0.0, abs=1e-12)
    assert float(yc) == pytest.approx(0.0, abs=1e-12)
    assert float(r) == pytest.approx(1.0)


def test_circle_hand_computed_offset_centre():
    # Circle centre (3, -2), radius 5: points at angles 0, 90, 180 deg.
    pts = [(8.0, -2.0), (3.0, 3.0), (-2.0, -2.0)]
    xc, yc, r = steering_circle(_t(*pts[0]), _t(*pts[1]), _t(*pts[2]))
    assert (float(xc), float(yc), float(r)) == pytest.approx((3.0, -2.0, 5.0))


@pytest.mark.parametrize("pts", [
    [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0)],          # straight along x
    [(0.0, 0.0), (1.0, 1.0), (3.0, 3.0)],          # straight diagonal, uneven steps
    [(5.0, 5.0), (5.0, 5.0), (5.0, 5.0)],          # standstill
    [(0.0, 0.0), (0.0, 0.0), (1.0, 0.0)],          # started moving
])
def test_circle_collinear_or_stationary_is_infinite(pts):
    xc, yc, r = steering_circle(*(_t(*p) for p in pts))
    assert math.isinf(float(r)) and math.isnan(float(xc)) and math.isnan(float(yc))


def test_dynamic_sizes_right_turn_quadratic():
    # Right turn (positive heading change, +y is right): radius 10 m centred at (0, 10).
    r = 10.0
    ang = torch.tensor([-0.2, -0.1, 0.0])
    xy = torch.stack([r * torch.sin(ang), r - r * torch.cos(ang)], -1)
    poses = torch.cat([xy, ang[:, None]], -1)[None].double()  # heading follows the tangent
    p_l, p_r = dynamic_unit_sizes(poses, 8, ego_width_m=2.0, power=2, max_scale=2.0, enabled=True)
    assert int(p_l) == round(8 * (11 / 10) ** 2)  # outer (left) side: 9.68 -> 10
    assert int(p_r) == round(8 * (9 / 10) ** 2)  # inner (right) side: 6.48 -> 6


def test_dynamic_sizes_left_turn_linear_and_cubic():
    r = 5.0
    ang = torch.tensor([0.2, 0.1, 0.0])
    xy = torch.stack([r * torch.sin(-ang), -(r - r * torch.cos(ang))], -1)  # centre at (0, -5): left
    poses = torch.cat([xy, -ang[:, None]], -1)[None].double()
    for power in (1, 3):
        p_l, p_r = dynamic_unit_sizes(poses, 8, ego_width_m=2.0, power=power, max_scale=3.0, enabled=True)
        assert int(p_r) == round(8 * (6 / 5) ** power)  # outer = right on a left turn
        assert int(p_l) == round(8 * (4 / 5) ** power)


def test_dynamic_sizes_unchanged_when_straight_stationary_or_disabled():
    straight = torch.tensor([[[0.0, 0, 0], [2, 0, 0], [4, 0, 0]]])
    still = torch.tensor([[[3.0, 1, 0.3], [3, 1, 0.3], [3, 1, 0.3]]])
    curve = torch.tensor([[[0.0, 0, 0], [2, 0.2, 0.1], [4, 0.8, 0.2]]])
    for poses, enabled in ((straight, True), (still, True), (curve, False)):
        p_l, p_r = dynamic_unit_sizes(poses, 4, ego_width_m=2.0, power=2, max_scale=2.0, enabled=enabled)
        assert (int(p_l), int(p_r)) == (4, 4)


def test_dynamic_sizes_clamped():
    r = 1.2  # tighter than the ego's half width allows: inner side -> clamp at 1, outer at 2P
    ang = torch.tensor([-0.4, -0.2, 0.0])
    xy = torch.stack([r * torch.sin(ang), r - r * torch.cos(ang)], -1)
    poses = torch.cat([xy, ang[:, None]], -1)[None]
    p_l, p_r = dynamic_unit_sizes(poses, 2, ego_width_m=2.0, power=2, max_scale=2.0, enabled=True)
    assert (int(p_l), int(p_r)) == (4, 1)


def _poses_with_motion(heading_ego: float, step: float = 2.0) -> torch.Tensor:
    """Ego at the origin with heading 0; it moved along direction heading_ego (ego frame) from t-1."""
    d = torch.tensor([math.cos(heading_ego), math.sin(heading_ego)]) * step
    return torch.tensor([[[-2 * d[0], -2 * d[1], 0.0], [-d[0], -d[1], 0.0], [0.0, 0.0, 0.0]]])


@pytest.mark.parametrize("heading_deg, unit", [
    (0.0, 2),      # straight ahead: front camera's centre column 64 -> unit 2 of camera 0 (K=4)
    (-20.0, 0),    # 20 deg left: front camera, u = 64 - f tan 20 = 23.7 -> its first unit
    (60.0, 6),     # front-right camera's centre -> camera 1, unit 2 -> ring unit 6
    (180.0, 14),   # reversing: back camera (3) centre -> 3 * 4 + 2
    (-75.0, 21),   # FL camera (yaw -60): 15 deg left of its axis, u = 34.3 -> camera 5, unit 1
    (10.0, 2),     # 10 deg right: u = 64 + f tan 10 = 83.5 -> still unit 2
])
def test_start_point_unit_for_known_headings(heading_deg, unit):
    intr, extr = make_camera_rig()
    poses = _poses_with_motion(math.radians(heading_deg))
    col = partition_start_column(poses, intr[None], extr[None], 128, enabled=True)
    assert int(start_unit_index(col, 128, 4)[0]) == unit


def test_start_point_disabled_or_stationary_is_front_centre():
    intr, extr = make_camera_rig()
    col = partition_start_column(_poses_with_motion(1.0), intr[None], extr[None], 128, enabled=False)
    assert float(col) == pytest.approx(64.0)
    still = torch.zeros(1, 3, 3)
    col = partition_start_column(still, intr[None], extr[None], 128, enabled=True)
    assert float(col) == pytest.approx(64.0)


def test_start_point_uses_ego_frame_not_world():
    # World heading 90 deg (driving along +y), moving along +y: straight ahead in the ego frame.
    intr, extr = make_camera_rig()
    poses = torch.tensor([[[0.0, -4.0, math.pi / 2], [0.0, -2.0, math.pi / 2], [0.0, 0.0, math.pi / 2]]])
    col = partition_start_column(poses, intr[None], extr[None], 128, enabled=True)
    assert float(col) == pytest.approx(64.0, abs=1e-3)


def test_world_ego_round_trip_and_relative_transforms():
    g = torch.Generator().manual_seed(1)
    poses = torch.rand(2, 3, 3, generator=g) * torch.tensor([50.0, 50.0, 3.0])
    pts = torch.rand(2, 7, 2, generator=g) * 20
    back = world_to_ego(ego_to_world(pts, poses[:, -1]), poses[:, -1])
    assert torch.allclose(back, pts, atol=1e-4)
    A, b = relative_transforms(poses)
    for t in range(3):
        expect = world_to_ego(ego_to_world(pts, poses[:, -1]), poses[:, t])
        got = torch.einsum("bij,bpj->bpi", A[:, t], pts) + b[:, t, None]
        assert torch.allclose(got, expect, atol=1e-3)


def test_projection_front_and_right():
    intr, extr = make_camera_rig()
    pts = torch.tensor([[[10.0, 0.0, 1.5], [10.0, 1.0, 1.5], [0.0, 10.0, 1.5], [-10.0, 0.0, 1.5]]])
    uv, valid = project_points(pts, intr[None], extr[None])
    assert valid[0, 0, :2].all() and not valid[0, 0, 3]
    assert float(uv[0, 0, 0, 0]) == pytest.approx(64.0) and float(uv[0, 0, 0, 1]) == pytest.approx(32.0)
    assert float(uv[0, 0, 1, 0]) > 64.0  # +y is right: right of the image centre
    # a point 90 deg right is at the FR/BR seam: FR's right half or BR's left half
    assert valid[0, 1, 2] or valid[0, 2, 2]
    assert valid[0, 3, 3] and float(uv[0, 3, 3, 0]) == pytest.approx(64.0)
    assert np.isfinite(uv.numpy()).all()


def test_single_frame_geometry_matches_batched():
    """The scalar inference path (model._geometry_one) equals the batched tensor geometry."""
    import math

    import numpy as np

    from perception.config import PerceptionConfig
    from perception.geometry import make_camera_rig, partition_start_column, scaled_unit_sizes, unit_size_scales
    from perception.model import _geometry_one

    fl = PerceptionConfig().flow
    intr, extr = make_camera_rig(6, 64, 128)
    g = torch.Generator().manual_seed(0)
    for i in range(300):
        h0 = float(torch.rand(1, generator=g)) * 6.28 - 3.14
        step = float(torch.rand(1, generator=g)) * 3
        dh = (0.0, 0.05, -0.2, 1.0)[i % 4] * float(torch.rand(1, generator=g))
        hs = [h0, h0 + dh, h0 + 2 * dh]
        pts = [(0.0, 0.0)]
        for k in range(2):
            pts.append((pts[-1][0] + step * math.cos(hs[k + 1]), pts[-1][1] + step * math.sin(hs[k + 1])))
        poses = torch.tensor([[p[0] - pts[-1][0], p[1] - pts[-1][1], h] for p, h in zip(pts, hs)])[None].float()
        if i % 25 == 0:
            poses[:, :, :2] = 0  # standstill
        st = partition_start_column(poses, intr[None], extr[None], 128, enabled=True)
        sz = unit_size_scales(poses, ego_width_m=fl.ego_width_m, power=fl.size_power, enabled=True)
        sf, szf = _geometry_one(poses[0], intr, extr, 128, fl)
        assert float(sf) == pytest.approx(float(st[0]), abs=1e-3)
        for P in (8, 1):
            pl, pr = scaled_unit_sizes(sz, P, fl.max_size_scale)
            hi = max(1.0, math.floor(fl.max_size_scale * P))
            fast = [int(min(max(round(float(np.float32(P) * s)), 1), hi)) for s in szf]
            assert fast == [int(pl), int(pr)]


def test_fused_attention_projections_match():
    from perception.partition import MultiHeadAttention

    torch.manual_seed(0)
    mha = MultiHeadAttention(16, 4)
    x, y = torch.randn(3, 5, 16), torch.randn(3, 7, 16)
    ref_self, ref_cross = mha(x, x, y[:, :5]), mha(x, y, y)
    with torch.no_grad():
        assert torch.allclose(mha(x, x, y[:, :5]), ref_self, atol=1e-5)
        assert torch.allclose(mha(x, y, y), ref_cross, atol=1e-5)
