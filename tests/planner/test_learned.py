"""The learned planner's parts: ego status, command groups, the head's shapes, losses falling on
one batch, rescoring, the trajectory conversion, checkpoints, and fallbacks on bad features."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from planner.learned import (COMMANDS, EgoPlanningHead, LearnedPlanner, LearnedPlannerConfig, LearnedPlannerError,
                             collision_rescore, command_group, ego_status_from_poses, load_planner, planning_loss,
                             save_planner, trajectory_from_ego_points)
from planner.synthetic import constant_velocity_obstacle, lane_input, straight_lanes
from planner.types import CommandKind, EgoState, PlanStatus
from tests.planner.test_planner_contract import scene_features


def _batch(B=4, seed=0):
    f = scene_features(seed)
    out = {k: (v.expand(B, *v.shape[1:]).clone() if torch.is_tensor(v) else None) for k, v in f.items() if k != "ego_poses"}
    out["ego_poses"] = torch.as_tensor(f["ego_poses"]).float()[None].expand(B, 3, 3).clone()
    out["route"] = torch.stack([5.0 * torch.arange(16.0), torch.zeros(16)], -1)[None].expand(B, 16, 2).clone()
    return out


def test_command_order_matches_the_simulator():
    from sims.recorder import COMMAND_ORDER

    assert [c.value for c in COMMANDS] == [c.value for c in COMMAND_ORDER]


def test_command_groups():
    assert command_group(CommandKind.CHANGE_LEFT) == command_group(CommandKind.TURN_LEFT) == 0
    assert command_group(CommandKind.KEEP_LANE) == command_group(CommandKind.GO_STRAIGHT) == 1
    assert command_group(CommandKind.CHANGE_RIGHT) == command_group(CommandKind.TAKE_EXIT) == 2


def test_ego_status_by_hand():
    # 20 m/s along a 30-degree heading, speeding up by 1 m/s per step (10 m/s^2), turning 0.01 rad a step.
    h = math.radians(30)
    d0, d1 = 1.9, 2.0
    p0 = np.zeros(2)
    p1 = p0 + d0 * np.array([math.cos(h), math.sin(h)])
    p2 = p1 + d1 * np.array([math.cos(h), math.sin(h)])
    poses = torch.tensor([[*p0, h - 0.02], [*p1, h - 0.01], [*p2, h]], dtype=torch.float64)
    st = ego_status_from_poses(poses, 0.1)
    assert st[0].item() == pytest.approx(2.0)  # 20 m/s / 10
    assert st[1].item() == pytest.approx(0.0, abs=1e-9)
    assert st[2].item() == pytest.approx(0.1)  # rad/s
    assert st[3].item() == pytest.approx(2.0)  # 10 m/s^2 / 5


def test_head_shapes_and_constant_velocity_start():
    torch.manual_seed(0)
    cfg = LearnedPlannerConfig(dropout=0.0)
    head = EgoPlanningHead(cfg, has_flow=True).eval()
    traj, scores = head(_batch(), torch.zeros(4, dtype=torch.long))
    assert traj.shape == (4, 3, cfg.num_modes, cfg.num_steps, 2)
    assert scores.shape == (4, 3, cfg.num_modes)
    # Untrained, the modes sit near the constant-velocity rollout at 20 m/s: 60 m at 3 s.
    assert abs(float(traj[0, 1, :, -1, 0].mean().detach()) - 60.0) < 5.0


def test_region_enhancement_needs_flow():
    head = EgoPlanningHead(LearnedPlannerConfig(), has_flow=True)
    b = _batch()
    b["region_flow"] = None
    with pytest.raises(ValueError, match="region_flow"):
        head(b, torch.zeros(4, dtype=torch.long))
    # A planner on the baseline perception (no flow) has no reduction layer and ignores it.
    assert EgoPlanningHead(LearnedPlannerConfig(), has_flow=False).region_reduce is None


def test_losses_fall_when_overfitting_one_batch():
    torch.manual_seed(0)
    head = EgoPlanningHead(LearnedPlannerConfig(dropout=0.0), has_flow=True)
    b = _batch(B=8)
    for k in ("regions", "agent_queries"):
        b[k] = b[k] + torch.randn_like(b[k])
    t = 0.1 * torch.arange(1, 31)
    target = torch.stack([18.0 * t[None].expand(8, -1), 0.5 * t[None].expand(8, -1) ** 2], -1)
    group = torch.ones(8, dtype=torch.long)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        traj, scores = head(b, torch.zeros(8, dtype=torch.long))
        losses = planning_loss(traj, scores, target, group, 0.5)
        total = sum(losses.values())
        first = first if first is not None else {k: float(v.detach()) for k, v in losses.items()}
        opt.zero_grad()
        total.backward()
        opt.step()
    assert float(losses["planning_l1"].detach()) < 0.3 * first["planning_l1"]
    assert float(losses["planning_cls"].detach()) < first["planning_cls"]


def test_collision_rescore_penalises_only_colliding_modes():
    t = 0.1 * np.arange(1, 31)
    straight = np.stack([20 * t, 0 * t], -1)
    left = np.stack([20 * t, -np.minimum(t, 1.0) * 3.5], -1)
    modes = np.stack([straight, left])
    lead = np.stack([15 + 10 * t, 0 * t], -1)  # slower car ahead in the ego lane
    out = collision_rescore(modes, np.array([1.0, 0.0]), [(lead, 5.0, 2.0, 1.0)], 5.0, 2.0, 0.3, 20.0)
    assert out[0] == pytest.approx(-19.0)
    assert out[1] == pytest.approx(0.0)
    assert int(np.argmax(out)) == 1


def test_trajectory_from_ego_points_straight_and_turned():
    ego = EgoState(100.0, 8.0, math.pi / 2, 10.0)
    t = 0.1 * np.arange(1, 31)
    pts = np.stack([10 * t, 0 * t], -1)
    traj = trajectory_from_ego_points(ego, pts, 0.1)
    assert traj.t_s.size == 31 and traj.horizon_s == pytest.approx(3.0)
    assert traj.x[-1] == pytest.approx(100.0, abs=1e-9) and traj.y[-1] == pytest.approx(38.0)  # +x ego = +y world here
    assert np.allclose(traj.speed, 10.0)
    assert np.allclose(traj.heading, math.pi / 2)
    assert np.allclose(traj.steering, 0.0, atol=1e-9)


def test_checkpoint_roundtrip_and_errors(tmp_path):
    head = EgoPlanningHead(LearnedPlannerConfig(), has_flow=False)
    path = tmp_path / "planner.pt"
    save_planner(path, head, perception_sha256="abc")
    loaded, blob = load_planner(path)
    assert blob["perception_sha256"] == "abc" and not loaded.has_flow
    for k, v in head.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    with pytest.raises(LearnedPlannerError, match="not found"):
        load_planner(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(LearnedPlannerError, match="unreadable"):
        load_planner(tmp_path / "bad.pt")
    with pytest.raises(LearnedPlannerError, match="num_modes is fixed by training"):
        load_planner(path, {"num_modes": 3})
    relaxed, _ = load_planner(path, {"rescoring": False, "collision_penalty": 5.0})
    assert relaxed.config.rescoring is False and relaxed.config.collision_penalty == 5.0
    assert relaxed.config.num_modes == head.config.num_modes
    (tmp_path / "perception.pt").write_bytes(b"some other perception model")
    with pytest.raises(LearnedPlannerError, match="another perception model"):
        load_planner(path, perception_checkpoint=tmp_path / "perception.pt")


def test_missing_features_shift_the_previous_plan_then_brake():
    torch.manual_seed(0)
    planner = LearnedPlanner(EgoPlanningHead(LearnedPlannerConfig(), has_flow=True), max_shifted_fallbacks=2)
    lanes = straight_lanes(3)

    def inp(t, features):
        return dataclasses.replace(lane_input(t, EgoState(20.0 * t, 4.0, 0.0, 20.0), (), lanes, CommandKind.KEEP_LANE), features=features)

    first = planner.plan(inp(0.0, None))
    assert first.status is PlanStatus.INVALID_INPUT and "no scene features" in first.stats.reason
    assert planner.plan(inp(0.1, scene_features())).status is PlanStatus.OK
    bad = scene_features()
    bad["regions"] = bad["regions"] * float("nan")
    shifted = planner.plan(inp(0.2, bad))
    assert shifted.status is PlanStatus.FALLBACK_SHIFTED and "NaN" in shifted.stats.reason
    assert planner.plan(inp(0.3, {"regions": torch.zeros(1, 24, 64)})).status is PlanStatus.FALLBACK_SHIFTED
    braking = planner.plan(inp(0.4, None))
    assert braking.status is PlanStatus.FALLBACK_BRAKE
    assert braking.trajectory.speed[-1] < braking.trajectory.speed[0]


class _TwoModeHead(torch.nn.Module):
    """A stand-in head: mode 0 straight on at 20 m/s (best score), mode 1 a change to the left
    lane (y - 4 m); every other mode far behind in score."""

    def __init__(self):
        super().__init__()
        self.config = LearnedPlannerConfig(num_modes=2, rescoring=True)

    def forward(self, features, command):
        t = 0.1 * torch.arange(1, 31)
        straight = torch.stack([20 * t, 0 * t], -1)
        left = torch.stack([20 * t, -4.0 * torch.clamp(t / 1.5, max=1.0)], -1)
        traj = torch.stack([straight, left])[None, None].expand(1, 3, 2, 30, 2)
        return traj, torch.tensor([[[2.0, 0.0]] * 3])


def test_rescoring_switches_to_the_mode_that_misses_a_stopped_car():
    lanes = straight_lanes(3)
    ego = EgoState(0.0, 4.0, 0.0, 20.0)
    free = dataclasses.replace(lane_input(0.0, ego, (), lanes, CommandKind.KEEP_LANE), features=scene_features())
    planner = LearnedPlanner(_TwoModeHead())
    assert planner.plan(free).trajectory.y[-1] == pytest.approx(4.0)  # straight on
    blocked = dataclasses.replace(free, obstacles=(constant_velocity_obstacle(7, 40.0, 4.0, 0.0),))
    res = planner.plan(blocked)
    assert "rescoring changed the mode" in res.stats.reason
    assert res.trajectory.y[-1] == pytest.approx(0.0, abs=1e-6)  # the left lane
    planner.head.config = dataclasses.replace(planner.head.config, rescoring=False)
    assert planner.plan(blocked).trajectory.y[-1] == pytest.approx(4.0)


def test_route_points_and_along_route():
    import numpy as np

    from planner.learned import along_route, route_points

    lanes = straight_lanes(3)
    ego = EgoState(10.0, 5.0, 0.0, 20.0)  # 1 m right of lane 1's centreline (y = 4)
    pts = route_points(lanes[1], ego)
    assert pts.shape == (16, 2)
    assert np.allclose(pts[:, 0], 5.0 * np.arange(16))
    assert np.allclose(pts[:, 1], -1.0)  # the lane is 1 m to the left
    route = torch.tensor(pts, dtype=torch.float32)[None]
    # The polyline runs origin -> (0, -1) -> (5, -1) ... (75, -1): 76 m, then extrapolates along +x.
    out = along_route(route, torch.tensor([[0.0, 1.0, 3.5, 100.0]]))
    assert torch.allclose(out[0, 0], torch.zeros(2))
    assert torch.allclose(out[0, 1], torch.tensor([0.0, -1.0]), atol=1e-5)
    assert torch.allclose(out[0, 2], torch.tensor([2.5, -1.0]), atol=1e-5)
    assert torch.allclose(out[0, 3], torch.tensor([99.0, -1.0]), atol=1e-4)


def test_route_is_required_when_configured():
    head = EgoPlanningHead(LearnedPlannerConfig(), has_flow=True)
    b = _batch()
    del b["route"]
    with pytest.raises(ValueError, match="route"):
        head(b, torch.zeros(4, dtype=torch.long))
    assert EgoPlanningHead(LearnedPlannerConfig(use_route=False), has_flow=True)(b, torch.zeros(4, dtype=torch.long))[0].shape[0] == 4
