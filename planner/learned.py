"""The learned planner: an ego planning query (SparseDrive-style) with region-level flow
enhancement (FlowAD paper 3.3), command-conditioned multi-mode 3 s trajectories with mode
scores, optional collision-aware rescoring against the obstacles' forecasts.

It reads the perception model's scene features, handed over by the stack in
`PlanningInput.features` (this package never imports the perception):

- regions (1, W, C): the current frame's coarsest feature ring, one token per ring column;
- region_flow (1, W, C) or None: the flow unit covering each column (None: no flow modules);
- agent_queries (1, M, C), agent_boxes (1, M, 10) normalised box codes, agent_logits (1, M): the
  detection decoder's final object queries;
- ego_poses (3, 3): the executed ego poses t-2, t-1, t (x, y, heading) -- odometry, no ground
  truth -- from which the ego status (speed, lateral speed, yaw rate, acceleration) is derived.

Region-level enhancement (the flag `region_enhancement`): each region token is concatenated with
its flow unit and reduced by a linear map (a 1x1 convolution over the ring), as the paper does for
the ego query; without flow features (the baseline perception) the region tokens are used as is.

Trajectories are in the ego frame (x forward, y right, metres) at dt_s .. num_steps * dt_s, a
constant-velocity rollout of the current speed plus a learned residual. There is one group of
`num_modes` modes per lateral command side (left, none, right: the side decides which group is
read), and the command's kind also conditions the query.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from planner.config import from_dict, read_toml
from planner.control import steering_for_curvature
from planner.types import (CommandKind, EgoState, PlanningInput, PlanResult, PlanStats, PlanStatus, Trajectory, braking_trajectory,
                           path_headings)

SCENE_KEYS = ("regions", "region_flow", "agent_queries", "agent_boxes", "agent_logits", "ego_poses")
ROUTE_POINTS = 16  # the command's reference lane ahead, every ROUTE_SPACING_M from the ego
ROUTE_SPACING_M = 5.0
COMMANDS = tuple(CommandKind)
NUM_GROUPS = 3  # lateral side of the command: left, none, right
EGO_STATUS_DIM = 4
MAX_REGIONS = 256
# Options a run may change on a trained planner (how its modes are chosen, not the network).
RUNTIME_OPTIONS = ("rescoring", "collision_margin_m", "collision_penalty")


@dataclass(frozen=True)
class LearnedPlannerConfig:
    """The ego planning head and how it is used at run time.

    embed_dim: feature width C (must equal the perception model's); num_modes: trajectories per
    command group; num_steps at dt_s [s] (30 x 0.1 s = 3 s); num_layers / num_heads of the ego
    query's decoder; dropout: in its attention and MLPs (the logs are small);
    region_enhancement: concatenate region features with their flow units (needs a perception
    model with flow); use_agents: the query also attends to the detection queries; use_route:
    the query also reads the command's reference lane ahead (map + command, as every planner gets
    them) and the modes start from driving along it at the current speed (off: along the current
    heading); rescoring: collision-aware rescoring of the modes against the obstacles' forecasts
    at run time; collision_margin_m [m]: extra clearance in that check; collision_penalty: score
    (logit) subtracted from a colliding mode, scaled by the forecast's probability.
    """

    embed_dim: int = 64
    num_modes: int = 6
    num_steps: int = 30
    dt_s: float = 0.1
    num_layers: int = 2
    num_heads: int = 4
    dropout: float = 0.1
    region_enhancement: bool = True
    use_agents: bool = True
    use_route: bool = True
    rescoring: bool = True
    collision_margin_m: float = 0.3
    collision_penalty: float = 20.0

    def __post_init__(self) -> None:
        for name in ("embed_dim", "num_modes", "num_steps", "num_layers", "num_heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"learned.{name} must be >= 1")
        if self.embed_dim % self.num_heads:
            raise ValueError("learned.embed_dim must be a multiple of learned.num_heads")
        if not self.dt_s > 0:
            raise ValueError("learned.dt_s must be > 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("learned.dropout must be in [0, 1)")
        if self.collision_margin_m < 0 or self.collision_penalty < 0:
            raise ValueError("learned.collision_margin_m and collision_penalty must be >= 0")


@dataclass(frozen=True)
class LearnedTrainConfig:
    """Imitation training on cached (frozen) perception features: steps, batch_size, lr,
    weight_decay, cls_weight (mode score cross-entropy vs winner-takes-all L1), grad_clip."""

    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    cls_weight: float = 0.5
    grad_clip: float = 5.0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("train.steps and train.batch_size must be >= 1")
        if not self.lr > 0:
            raise ValueError("train.lr must be > 0")


@dataclass(frozen=True)
class LearnedConfigFile:
    """configs/learned/*.toml: [planner] and [train] tables."""

    planner: LearnedPlannerConfig = field(default_factory=LearnedPlannerConfig)
    train: LearnedTrainConfig = field(default_factory=LearnedTrainConfig)

    @classmethod
    def from_toml(cls, path: str | Path) -> "LearnedConfigFile":
        return from_dict(cls, read_toml(path))


def command_group(kind: CommandKind | str) -> int:
    """0 left, 1 none (keep lane / go straight), 2 right (highway-env: right is +y)."""
    kind = CommandKind(kind)
    if kind in (CommandKind.CHANGE_LEFT, CommandKind.TURN_LEFT):
        return 0
    if kind in (CommandKind.CHANGE_RIGHT, CommandKind.TURN_RIGHT, CommandKind.TAKE_EXIT):
        return 2
    return 1


def ego_status_from_poses(poses: torch.Tensor, dt_s: float) -> torch.Tensor:
    """Executed poses (..., 3, 3) [x, y, heading] of t-2, t-1, t -> (..., 4): forward and lateral
    speed of t-1 -> t in the current ego frame [m/s] / 10, yaw rate [rad/s], and the change of
    forward speed [m/s^2] / 5 (scaled to order one)."""
    d1 = poses[..., 2, :2] - poses[..., 1, :2]
    d0 = poses[..., 1, :2] - poses[..., 0, :2]
    h = poses[..., 2, 2]
    c, s = torch.cos(h), torch.sin(h)
    v_fwd = (c * d1[..., 0] + s * d1[..., 1]) / dt_s
    v_lat = (-s * d1[..., 0] + c * d1[..., 1]) / dt_s
    yaw_rate = torch.remainder(poses[..., 2, 2] - poses[..., 1, 2] + np.pi, 2 * np.pi) - np.pi
    accel = (torch.linalg.norm(d1, dim=-1) - torch.linalg.norm(d0, dim=-1)) / dt_s**2
    return torch.stack([v_fwd / 10.0, v_lat / 10.0, yaw_rate / dt_s, accel / 5.0], dim=-1)


def route_points(reference, ego: EgoState) -> np.ndarray:
    """The reference lane (a planner.types.LanePath) ahead of the ego in the ego frame (x forward,
    y right): ROUTE_POINTS points every ROUTE_SPACING_M of arc length from the ego's projection,
    (ROUTE_POINTS, 2) [m]; beyond the lane's end the last point repeats."""
    s0, _, _ = reference.project(np.array([ego.x, ego.y]))
    pts, _ = reference.sample(s0 + ROUTE_SPACING_M * np.arange(ROUTE_POINTS))
    return to_ego_frame(ego, pts)


def to_ego_frame(ego: EgoState, points: np.ndarray) -> np.ndarray:
    """World points (N, 2) [m] in the ego frame (x forward, y right)."""
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    d = np.asarray(points, dtype=float) - np.array([ego.x, ego.y])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)


def along_route(route: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
    """Points at arc lengths distance (B, S) [m] along polylines route (B, P, 2) starting at the
    origin (the ego), linearly interpolated and extrapolated along the last segment: (B, S, 2)."""
    pts = torch.cat([torch.zeros_like(route[:, :1]), route], dim=1)  # (B, P+1, 2)
    seg = pts[:, 1:] - pts[:, :-1]
    seg_len = torch.linalg.norm(seg, dim=-1).clamp_min(1e-3)  # (B, P)
    cum = torch.cat([torch.zeros_like(seg_len[:, :1]), torch.cumsum(seg_len, dim=1)], dim=1)  # (B, P+1)
    idx = (torch.searchsorted(cum.contiguous(), distance.contiguous(), right=True) - 1).clamp(0, seg.shape[1] - 1)
    start = torch.gather(pts[:, :-1], 1, idx[..., None].expand(-1, -1, 2))
    direction = torch.gather(seg / seg_len[..., None], 1, idx[..., None].expand(-1, -1, 2))
    offset = distance - torch.gather(cum[:, :-1], 1, idx)
    return start + direction * offset[..., None]


class EgoDecoderLayer(nn.Module):
    """Pre-norm cross-attention of the ego query (B, 1, C) over scene tokens (B, S, C), then an MLP."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(2 * dim, dim))

    def forward(self, query: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        kv = self.norm_kv(tokens)
        query = query + self.attn(self.norm_q(query), kv, kv, need_weights=False)[0]
        return query + self.ff(self.norm_ff(query))


class EgoPlanningHead(nn.Module):
    """Ego query -> (trajectories (B, G, K, S, 2) ego frame [m], scores (B, G, K) logits)."""

    def __init__(self, config: LearnedPlannerConfig, has_flow: bool) -> None:
        super().__init__()
        C = config.embed_dim
        self.config = config
        self.has_flow = has_flow
        # Region-level enhancement: [region | flow unit] -> C (a 1x1 convolution over the ring).
        self.region_reduce = nn.Linear(2 * C, C) if (config.region_enhancement and has_flow) else None
        self.region_pos = nn.Parameter(torch.zeros(MAX_REGIONS, C))
        self.agent_pos = nn.Sequential(nn.Linear(11, C), nn.GELU(), nn.Linear(C, C)) if config.use_agents else None
        self.ego_mlp = nn.Sequential(nn.Linear(EGO_STATUS_DIM, C), nn.GELU(), nn.Linear(C, C))
        # Route tokens: each reference-lane point (ego frame, / 20 m) with its index embedding.
        self.route_mlp = nn.Sequential(nn.Linear(2, C), nn.GELU(), nn.Linear(C, C)) if config.use_route else None
        self.route_pos = nn.Parameter(torch.zeros(ROUTE_POINTS, C)) if config.use_route else None
        self.command_embed = nn.Embedding(len(COMMANDS), C)
        self.query = nn.Parameter(torch.zeros(1, 1, C))
        self.layers = nn.ModuleList(EgoDecoderLayer(C, config.num_heads, config.dropout) for _ in range(config.num_layers))
        self.norm = nn.LayerNorm(C)
        G, K, S = NUM_GROUPS, config.num_modes, config.num_steps
        self.traj_head = nn.Sequential(nn.Linear(C, 2 * C), nn.GELU(), nn.Dropout(config.dropout), nn.Linear(2 * C, G * K * S * 2))
        self.score_head = nn.Linear(C, G * K)
        nn.init.normal_(self.region_pos, std=0.02)
        nn.init.normal_(self.query, std=0.02)
        # Start at the constant-velocity rollout with a little spread between modes.
        nn.init.normal_(self.traj_head[-1].weight, std=1e-3)
        nn.init.normal_(self.traj_head[-1].bias, std=0.05)

    def forward(self, features: Mapping[str, Any], command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """features: SCENE_KEYS tensors with batch B (ego_poses (B, 3, 3)); command (B,) long
        index into COMMANDS."""
        cfg = self.config
        regions = features["regions"]  # (B, W, C)
        B, W, C = regions.shape
        if W > MAX_REGIONS or C != cfg.embed_dim:
            raise ValueError(f"regions must be (B, <= {MAX_REGIONS}, {cfg.embed_dim}), got {tuple(regions.shape)}")
        flow = features.get("region_flow")
        if self.region_reduce is not None:
            if flow is None:
                raise ValueError("this planner was trained with region-level flow enhancement: region_flow is missing")
            regions = self.region_reduce(torch.cat([regions, flow], dim=-1))
        tokens = [regions + self.region_pos[:W]]
        if self.agent_pos is not None:
            boxes = features["agent_boxes"]  # (B, M, 10)
            score = torch.sigmoid(features["agent_logits"])[..., None]  # (B, M, 1)
            tokens.append(features["agent_queries"] + self.agent_pos(torch.cat([boxes, score], dim=-1)))
        if self.route_mlp is not None:
            route = features.get("route")
            if route is None:
                raise ValueError("this planner reads the route ahead: features lack 'route'")
            tokens.append(self.route_mlp(route / 20.0) + self.route_pos)
        tokens = torch.cat(tokens, dim=1)
        status = ego_status_from_poses(features["ego_poses"], cfg.dt_s)  # (B, 4)
        query = self.query.expand(B, -1, -1) + (self.ego_mlp(status) + self.command_embed(command))[:, None]
        for layer in self.layers:
            query = layer(query, tokens)
        q = self.norm(query[:, 0])
        G, K, S = NUM_GROUPS, cfg.num_modes, cfg.num_steps
        steps = self.traj_head(q).reshape(B, G, K, S, 2)
        t = cfg.dt_s * torch.arange(1, S + 1, dtype=q.dtype)
        speed = 10.0 * status[:, 0].clamp_min(0.0)  # m/s
        if self.route_mlp is not None:
            # Keep the speed, follow the lane: from the ego straight to the point 10 m ahead, then along
            # it (a lane change then starts as a gentle diagonal, not a sideways jump to the lane).
            base = along_route(features["route"][:, 2:], speed[:, None] * t)
        else:
            base = torch.stack([speed[:, None] * t, torch.zeros_like(speed[:, None] * t)], dim=-1)  # (B, S, 2)
        traj = base[:, None, None] + torch.cumsum(steps, dim=3)
        return traj, self.score_head(q).reshape(B, G, K)


def planning_loss(traj: torch.Tensor, scores: torch.Tensor, target: torch.Tensor, group: torch.Tensor,
                  cls_weight: float) -> dict[str, torch.Tensor]:
    """Winner-takes-all L1 over the commanded group's modes plus mode-score cross-entropy.

    traj (B, G, K, S, 2), scores (B, G, K), target (B, S, 2) expert future [m], group (B,) long."""
    idx = torch.arange(traj.shape[0])
    modes = traj[idx, group]  # (B, K, S, 2)
    err = (modes - target[:, None]).abs().sum(-1).mean(-1)  # (B, K)
    best = err.argmin(dim=1)
    reg = err[idx, best].mean()
    cls = nn.functional.cross_entropy(scores[idx, group], best)
    return {"planning_l1": reg, "planning_cls": cls_weight * cls}


def collision_rescore(modes: np.ndarray, scores: np.ndarray, agents: list[tuple[np.ndarray, float, float, float]],
                      ego_length: float, ego_width: float, margin_m: float, penalty: float) -> np.ndarray:
    """Lower the score of modes that come within a car's size of an agent's forecast.

    modes (K, S, 2) ego frame; agents: (positions (S', 2) ego frame at the same times, length,
    width, probability). A mode collides with an agent when, at a common step, the two boxes,
    taken as aligned with the ego's heading now (cars on a road mostly are), overlap after
    growing by the margin. Each collision subtracts penalty x the forecast's probability."""
    out = scores.astype(float).copy()
    if not agents:
        return out
    for pos, length, width, prob in agents:
        n = min(pos.shape[0], modes.shape[1])
        d = modes[:, :n] - pos[None, :n]  # (K, n, 2)
        # Ego-frame axes: x along the lane, y across it; boxes roughly aligned with the lane.
        hit = (np.abs(d[..., 0]) < 0.5 * (ego_length + length) + margin_m) & (np.abs(d[..., 1]) < 0.5 * (ego_width + width) + margin_m)
        out -= penalty * prob * hit.any(axis=1)
    return out


def trajectory_from_ego_points(ego: EgoState, points: np.ndarray, dt_s: float) -> Trajectory:
    """Ego-frame future positions (S, 2) at dt_s .. S dt_s -> a world-frame Trajectory from now,
    with heading, speed, acceleration and steering (kinematic bicycle) from finite differences."""
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    pts = np.vstack([[0.0, 0.0], points])
    x = ego.x + c * pts[:, 0] - s * pts[:, 1]
    y = ego.y + s * pts[:, 0] + c * pts[:, 1]
    seg = np.hypot(np.diff(x), np.diff(y))
    xy = np.column_stack([x, y])
    heading = np.unwrap(np.concatenate([[ego.heading], path_headings(xy[1:], xy[0], ego.heading)]))
    speed = np.concatenate([[max(ego.speed, 0.0)], seg / dt_s])
    accel = np.concatenate([np.diff(speed) / dt_s, [0.0]])
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(seg > 0.05, np.diff(heading) / np.maximum(seg, 1e-6), 0.0)
    steer = np.clip(steering_for_curvature(np.concatenate([kappa, kappa[-1:]])), -np.pi / 4, np.pi / 4)
    t = dt_s * np.arange(x.size)
    return Trajectory(t, x, y, heading, speed, accel, steer)


class LearnedPlannerError(ValueError):
    """A learned-planner checkpoint is missing, unreadable or does not match."""


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_planner(path: str | Path, head: EgoPlanningHead, *, perception_sha256: str, extra: dict | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": "egoflow-learned-planner-1", "config": asdict(head.config), "has_flow": head.has_flow,
            "perception_sha256": perception_sha256, "state_dict": head.state_dict(), "extra": extra or {}}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)


def load_planner(path: str | Path, runtime: Mapping[str, Any] | None = None, *,
                 perception_checkpoint: str | Path | None = None) -> tuple[EgoPlanningHead, dict]:
    """The head and the checkpoint's metadata. runtime: RUNTIME_OPTIONS replacing the stored
    ones (any other key is an error: the network is fixed by training); perception_checkpoint:
    the perception file it will read features from, which must be the one it was trained on.
    Raises LearnedPlannerError naming the problem."""
    path = Path(path)
    if not path.is_file():
        raise LearnedPlannerError(f"learned planner checkpoint not found: {path} (train one with egoflow train-planner)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise LearnedPlannerError(f"learned planner checkpoint {path} is unreadable: {type(exc).__name__}: {str(exc)[:100]}") from None
    if not isinstance(blob, dict) or blob.get("format") != "egoflow-learned-planner-1":
        raise LearnedPlannerError(f"{path} is not a learned planner checkpoint (no 'format': egoflow-learned-planner-1)")
    if perception_checkpoint is not None and blob["perception_sha256"] != file_sha256(perception_checkpoint):
        raise LearnedPlannerError(f"learned planner {path} was trained on another perception model's features than {perception_checkpoint}")
    stored = from_dict(LearnedPlannerConfig, blob["config"])
    if runtime:
        fixed = sorted(set(runtime) - set(RUNTIME_OPTIONS))
        if fixed:
            raise LearnedPlannerError(f"{path}: {', '.join(fixed)} is fixed by training (run-time options: {', '.join(RUNTIME_OPTIONS)})")
        stored = replace(stored, **runtime)
    head = EgoPlanningHead(stored, bool(blob["has_flow"]))
    try:
        head.load_state_dict(blob["state_dict"])
    except RuntimeError as exc:
        raise LearnedPlannerError(f"{path}: weights do not fit the model: {str(exc).splitlines()[0][:120]}") from None
    return head.eval(), blob


@dataclass(frozen=True)
class LearnedPlannerState:
    """The last plan made from features (world frame), when, and how many frames in a row the
    shifted copy has stood in for a new one."""

    plan: Trajectory | None = None
    time_s: float = 0.0
    shifted: int = 0


class LearnedPlanner:
    """Implements planner.types.Planner with the ego planning head.

    Reads PlanningInput.features (SCENE_KEYS); missing or malformed features, or a NaN ego state,
    give INVALID_INPUT and a braking trajectory. The chosen mode is the commanded group's best
    score after collision-aware rescoring against the obstacles' forecasts (when enabled)."""

    def __init__(self, head: EgoPlanningHead, *, name: str = "learned", max_shifted_fallbacks: int = 5) -> None:
        self.head = head.eval()
        self.name = name
        self.max_shifted_fallbacks = max_shifted_fallbacks
        self.state = LearnedPlannerState()

    @property
    def config(self) -> LearnedPlannerConfig:
        return self.head.config

    def reset(self) -> None:
        """Forget the previous plan (the fallback) at an episode start."""
        self.state = LearnedPlannerState()

    def _check(self, inp: PlanningInput) -> str | None:
        e = inp.ego
        if not all(np.isfinite(v) for v in (e.x, e.y, e.heading, e.speed)):
            return "ego state has NaN or inf"
        f = inp.features
        if not isinstance(f, Mapping):
            return "no scene features (the learned planner needs the perception's features)"
        needed = [k for k in SCENE_KEYS if k != "region_flow" and f.get(k) is None]
        if needed:
            return f"scene features lack {', '.join(needed)}"
        for k in SCENE_KEYS:
            v = f.get(k)
            if v is not None and not bool(torch.isfinite(torch.as_tensor(v)).all()):
                return f"scene feature '{k}' has NaN or inf"
        if tuple(torch.as_tensor(f["ego_poses"]).shape) != (3, 3):
            return f"ego_poses must be (3, 3), got {tuple(torch.as_tensor(f['ego_poses']).shape)}"
        return None

    def _forward(self, inp: PlanningInput) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.config
        with torch.no_grad():
            feats = {k: torch.as_tensor(inp.features[k]).float() for k in SCENE_KEYS if k != "ego_poses" and inp.features.get(k) is not None}
            feats["ego_poses"] = torch.as_tensor(inp.features["ego_poses"]).float()[None]
            if cfg.use_route:
                route = route_points(inp.reference, inp.ego)
                if not np.isfinite(route).all():
                    raise ValueError("the reference lane ahead is not finite")
                feats["route"] = torch.from_numpy(route).float()[None]
            cmd = torch.tensor([COMMANDS.index(CommandKind(inp.command))])
            return self.head(feats, cmd)

    def plan(self, inp: PlanningInput) -> PlanResult:
        t0 = time.perf_counter()
        cfg = self.config
        try:
            reason = self._check(inp)
            if reason is None:
                traj, scores = self._forward(inp)
                if not (bool(torch.isfinite(traj).all()) and bool(torch.isfinite(scores).all())):
                    reason = "the planner's output is not finite (features far outside the training range?)"
        except Exception as exc:  # any malformed input: a typed status, never an exception (the protocol)
            reason = f"scene features do not fit the planner: {type(exc).__name__}: {str(exc).splitlines()[0][:100] if str(exc) else ''}"
        if reason is not None:
            return self._fallback(inp, reason, t0)
        notes = []
        g = command_group(inp.command)
        if not inp.command_feasible:
            # No lane on the commanded side: keep the lane (as the MPC does), and say so.
            g = command_group(CommandKind.KEEP_LANE)
            notes.append(f"command infeasible: no lane for {CommandKind(inp.command).value}; keeping the lane")
        modes = traj[0, g].numpy().astype(float)  # (K, S, 2)
        raw = scores[0, g].numpy().astype(float)
        final = raw
        if cfg.rescoring and inp.obstacles:
            final = collision_rescore(modes, raw, self._agents_ego_frame(inp), inp.ego.length, inp.ego.width, cfg.collision_margin_m, cfg.collision_penalty)
            if int(np.argmax(final)) != int(np.argmax(raw)):
                notes.append("rescoring changed the mode")
        k = int(np.argmax(final))
        plan = trajectory_from_ego_points(inp.ego, modes[k], cfg.dt_s)
        if not plan.is_finite():
            return self._fallback(inp, "the chosen mode gives a non-finite trajectory", t0)
        probs = np.exp(final - final.max())
        probs /= probs.sum()
        stats = PlanStats(1e3 * (time.perf_counter() - t0), iterations=1,
                          cost_terms={"mode": float(k), "mode_probability": float(probs[k])},
                          reason="; ".join(notes), solver="learned")
        status = PlanStatus.OK if inp.command_feasible else PlanStatus.COMMAND_INFEASIBLE
        self.state = LearnedPlannerState(plan, inp.time_s, 0)
        return PlanResult(status, plan, stats)

    def _fallback(self, inp: PlanningInput, reason: str, t0: float) -> PlanResult:
        """Missing/malformed features: the previous plan shifted to now (a few frames at most),
        else braking; a non-finite ego state always brakes."""
        cfg, st = self.config, self.state
        e = inp.ego
        ego_ok = all(np.isfinite(v) for v in (e.x, e.y, e.heading, e.speed))
        if ego_ok and st.plan is not None and st.shifted < self.max_shifted_fallbacks and np.isfinite(inp.time_s):
            steps = int(round((inp.time_s - st.time_s) / cfg.dt_s))
            if 0 < steps < st.plan.t_s.size - 1:
                plan = st.plan.shifted(steps)
                self.state = LearnedPlannerState(st.plan, st.time_s, st.shifted + 1)
                return PlanResult(PlanStatus.FALLBACK_SHIFTED, plan, PlanStats(1e3 * (time.perf_counter() - t0), fallback="shifted", reason=reason, solver="learned"))
        brake = braking_trajectory(e, cfg.num_steps * cfg.dt_s, cfg.dt_s)
        status = PlanStatus.INVALID_INPUT if not ego_ok or st.plan is None else PlanStatus.FALLBACK_BRAKE
        return PlanResult(status, brake, PlanStats(1e3 * (time.perf_counter() - t0), fallback="brake", reason=reason, solver="learned"))

    def _agents_ego_frame(self, inp: PlanningInput) -> list[tuple[np.ndarray, float, float, float]]:
        """Obstacle forecasts (world) in the ego frame, one entry per forecast mode."""
        e = inp.ego
        out = []
        for ob in inp.obstacles:
            for f in ob.forecasts:
                local = to_ego_frame(e, f.positions)
                if np.isfinite(local).all():
                    out.append((local, ob.length, ob.width, float(f.probability)))
        return out
