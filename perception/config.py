"""Typed configuration of the FlowAD perception model and its training, loaded from TOML.

Every section is a frozen dataclass; `load_config(path)` reads a TOML file whose tables are
`model`, `flow`, `loss` and `train`. An unknown key, a wrong type or a value out of range raises
`ConfigError` naming the key (e.g. ``flow.size_power``). All ablation switches of the paper live
in `FlowConfig`; with every switch off the model is the plain sparse-query baseline.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints


FRAME_FUSIONS = ("sum", "concat")  # model.frame_fusion


class ConfigError(ValueError):
    """A configuration key is unknown, has the wrong type, or is out of range."""


def _check(cond: bool, key: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"{key}: {msg}")


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the network. Image size in pixels; ranges in metres."""

    image_height: int = 64
    image_width: int = 128
    num_cameras: int = 6
    embed_dim: int = 64  # C, shared by FPN levels, flow units and queries
    backbone_channels: tuple[int, ...] = (16, 24, 48, 64, 96)  # stem + 4 stages (strides 4..32)
    num_frames: int = 3  # T frames per clip (current one last)
    num_queries: int = 49
    num_decoder_layers: int = 2
    num_learned_points: int = 3  # adaptive keypoints per query on top of the 5 fixed ones
    num_heads: int = 4
    motion_modes: int = 6  # K
    motion_steps: int = 30  # 3 s at 0.1 s
    detection_range_m: float = 50.0  # anchors are spread over [-range, range]^2 ... see heads
    anchor_grid: tuple[int, int] = (7, 7)  # anchors along x (forward) and y (right)
    anchor_y_range_m: float = 12.0
    anchor_speed_mps: float = 20.0  # initial anchor velocity along x (ego frame, absolute) [m/s]
    # Every other anchor row shifted by half a column (wrapping at the edge). With columns on the
    # lane centres only, the detector reports cars between lanes (the ego mid lane change) on a
    # lane centre: 1.5 m lateral error on held-out highway / highway-dense frames, 0.3 m for
    # lane-centred cars (model trained with data/dagger). Staggered, same data and steps: 1.16 m
    # between lanes but 0.57 m lane-centred and worse within 10 m, and `full` collided more
    # (0.51 vs 0.38). Off by default.
    anchor_stagger: bool = False
    # Anchor rows at x = sign(u) |u|^p 0.9 range for u evenly spaced in [-1, 1]. p = 1: evenly
    # (every 15 m with 7 rows); p > 1 packs the rows near the ego. A car 5 m from every anchor
    # projects onto a different part of the images when it is near, so near rows matter most
    # for the keypoint sampling -- and near cars are the ones the planner must place right.
    # Measured (p = 1.5, data/percep, 3,600 steps, held-out mAP; docs/history.md, "Anchor rows packed"):
    # FlowAD 0.107 / 0.269 at seeds 0 / 1 (even: 0.249 / 0.230), baseline 0.268 at seed 0 (even:
    # 0.138 / 0.236). Seed 1 finds more cars within 10 m (recall 0.76 vs 0.59) but `full` on it
    # collided more in closed loop (0.150 vs 0.100, 80 episodes), so even stays.
    anchor_x_power: float = 1.0
    # Extra anchor columns on each side of the lane columns, evenly spaced from anchor_y_range_m
    # (exclusive) to 0.9 detection range (inclusive), on the rows at x >= 0 (the crossing traffic
    # the planner must see is ahead, and every query adds training time),
    # velocity 0 (a car out there may drive any way); model.num_queries must hold them; 0 = off.
    # Why: every query starts within +-anchor_y_range_m, and cars farther out sideways -- the
    # traffic crossing a junction ahead -- were rarely found (shipped model, held-out
    # `diagnostics.recall_by_lateral_offset` of crossing cars: 0.63 within 6 m aside, 0.38 at 12-20
    # m, 0.12 at 20-35 m, 0.06 at 35-50 m), and `full` entered a junction in front of a car it first
    # saw 7 m away (intersection-straight, seed 110). Measured (stop 26, today's data/percep, seed
    # 0, held-out; 2 columns = +-28.5 and +-45 m, 65 queries; 6 of the 16 lie beyond 50 m, where
    # cars come from but are not scored): from scratch (3,600 steps) mAP 0.317 against 0.244
    # without, crossing recall at 20-35 / 35-50 m 0.14 / 0.12 against 0.02 / 0.06; but warm-started
    # from the shipped model (1,200 steps, `egoflow train --init-from`) 0.371 against 0.381 for the
    # same fine-tune without, 0.14 / 0.13 against 0.21 / 0.19, minFDE 4.81 against 4.30 m, and
    # `full` on seeds 130-139 crashed in 6 of 80 episodes, as with the shipped model (9 with the
    # fine-tune without; README, "Measured results", stop 26). So off.
    side_anchor_columns: int = 0
    # How the decoder combines the keypoint features it samples from the T cached frames (each
    # frame's keypoints moved back by the query's velocity and into that frame's ego frame):
    # "sum": one softmax over frames, points and levels and a weighted sum, so a feature no
    # longer says which frame it came from; "concat": a softmax over points and levels per
    # frame, and the T per-frame features, oldest first, concatenated and mapped back to C
    # (Sparse4D's order-aware temporal fusion). Why: with the sum, a car's displacement between
    # frames -- the one cue for its velocity that a single frame lacks -- is invisible to the
    # head: the shipped model's velocity for crossing cars was 2 m/s where they drove 8-15 m/s.
    # Measured (stop 25, today's data/percep, seed 0, 3,600 steps, held-out mAP): FlowAD 0.293
    # against 0.244 with "sum", the baseline 0.238 against 0.212, but mAVE no better (3.08 vs
    # 3.00 m/s) and both below the shipped "sum" checkpoints, so "sum" stays (docs/history.md, "Stop 25").
    frame_fusion: str = "sum"

    @property
    def lane_anchor_count(self) -> int:
        """Anchors of the lane grid: anchor_grid[0] rows x anchor_grid[1] columns."""
        return self.anchor_grid[0] * self.anchor_grid[1]

    @property
    def forward_anchor_rows(self) -> int:
        """The grid rows at x >= 0, the last ones (the rows are symmetric about x = 0)."""
        return (self.anchor_grid[0] + 1) // 2

    @property
    def side_anchor_count(self) -> int:
        """Anchors of side_anchor_columns: that many columns per side on the forward rows."""
        return 2 * self.side_anchor_columns * self.forward_anchor_rows

    def validate(self) -> None:
        _check(self.image_height % 32 == 0 and self.image_width % 32 == 0, "model.image_height/width",
               "must be multiples of 32 (four FPN levels, stride 32)")
        _check(self.num_cameras >= 2 and self.num_cameras % 2 == 0, "model.num_cameras", "must be even and >= 2")
        _check(self.embed_dim > 0 and self.embed_dim % self.num_heads == 0, "model.embed_dim",
               "must be positive and divisible by model.num_heads")
        _check(len(self.backbone_channels) == 5, "model.backbone_channels", "needs 5 entries (stem + 4 stages)")
        _check(self.num_frames >= 1, "model.num_frames", "must be >= 1")
        _check(self.num_queries >= 1, "model.num_queries", "must be >= 1")
        _check(self.side_anchor_columns >= 0, "model.side_anchor_columns", "must be >= 0")
        lane, side = self.lane_anchor_count, self.side_anchor_count
        _check(lane + side <= self.num_queries, "model.anchor_grid",
               f"more anchors (with model.side_anchor_columns) than model.num_queries: {lane} lane + {side} side "
               f"anchors need {lane + side} queries, model.num_queries is {self.num_queries}")
        _check(self.side_anchor_columns == 0 or self.anchor_y_range_m < 0.9 * self.detection_range_m,
               "model.side_anchor_columns", "needs model.anchor_y_range_m below 0.9 model.detection_range_m")
        _check(self.num_decoder_layers >= 1, "model.num_decoder_layers", "must be >= 1")
        _check(self.motion_modes >= 1 and self.motion_steps >= 1, "model.motion_modes", "must be >= 1")
        _check(self.detection_range_m > 0, "model.detection_range_m", "must be > 0")
        _check(math.isfinite(self.anchor_x_power) and self.anchor_x_power > 0, "model.anchor_x_power", "must be finite and > 0")
        _check(self.frame_fusion in FRAME_FUSIONS, "model.frame_fusion", f"must be one of {', '.join(FRAME_FUSIONS)}")


@dataclass(frozen=True)
class FlowConfig:
    """FlowAD modules (paper 3.1-3.3). Each boolean is one row of the paper's ablation table."""

    start_point: bool = True  # partition start from executed poses t-1 -> t (else: front centre)
    multi_level: bool = False  # flow on every FPN level (else: only the coarsest; the default, for latency)
    aggregation: bool = True  # local aggregation over neighbouring units
    size_adjustment: bool = True  # steering-circle dynamic unit sizes
    spatial: bool = True  # spatial flow prediction
    temporal: bool = True  # temporal flow prediction
    prediction_losses: bool = True  # balanced-KL losses on the predictions
    object_enhancement: bool = True  # object queries cross-attend to covering flow units

    unit_sizes: tuple[int, ...] = (8, 4, 2, 1)  # P per level, fine -> coarse [feature columns]
    aggregation_range: int = 3  # units concatenated (odd): 1, 3, 5, 7
    aggregation_levels: tuple[int, ...] = (0, 1, 2, 3)  # levels with the range*P -> P linear map
    aggregation_attn_levels: tuple[int, ...] = (2, 3)  # levels that also self-attend over range*P columns
    size_power: int = 2  # 1 linear, 2 quadratic (paper default), 3 cubic
    max_size_scale: float = 2.0  # dynamic size clamp: 1 <= P' <= max_size_scale * P
    ego_width_m: float = 2.0  # highway-env vehicle width
    flow_rows: int = 2  # each unit is summarised by this many row tokens for prediction
    latent_dim: int = 16  # C' of the Gaussian latent states
    kl_alpha: float = 0.75  # Dreamer balance
    kl_weight: float = 0.25  # per loss (spatial, temporal)

    @property
    def any_prediction(self) -> bool:
        return self.spatial or self.temporal

    @property
    def active(self) -> bool:
        """True when the flow branch runs at all (the baseline reads raw FPN features)."""
        return self.spatial or self.temporal or self.aggregation

    def flow_levels(self, num_levels: int = 4) -> tuple[int, ...]:
        return tuple(range(num_levels)) if self.multi_level else (num_levels - 1,)

    def validate(self) -> None:
        _check(len(self.unit_sizes) == 4 and all(p >= 1 for p in self.unit_sizes), "flow.unit_sizes",
               "needs 4 sizes >= 1 (one per FPN level)")
        _check(self.aggregation_range >= 1 and self.aggregation_range % 2 == 1, "flow.aggregation_range",
               "must be odd and >= 1")
        _check(all(0 <= lvl < 4 for lvl in self.aggregation_attn_levels), "flow.aggregation_attn_levels",
               "levels must be in 0..3")
        _check(all(0 <= lvl < 4 for lvl in self.aggregation_levels), "flow.aggregation_levels",
               "levels must be in 0..3")
        _check(self.size_power in (1, 2, 3), "flow.size_power", "must be 1 (linear), 2 (quadratic) or 3 (cubic)")
        _check(self.max_size_scale >= 1.0, "flow.max_size_scale", "must be >= 1")
        _check(self.ego_width_m > 0, "flow.ego_width_m", "must be > 0")
        _check(self.flow_rows >= 1, "flow.flow_rows", "must be >= 1")
        _check(self.latent_dim >= 1, "flow.latent_dim", "must be >= 1")
        _check(0.0 <= self.kl_alpha <= 1.0, "flow.kl_alpha", "must be in [0, 1]")
        _check(self.kl_weight >= 0, "flow.kl_weight", "must be >= 0")


@dataclass(frozen=True)
class LossConfig:
    """Weights of the training losses (dimensionless) and focal-loss parameters."""

    cls_weight: float = 2.0
    box_weight: float = 0.25
    motion_reg_weight: float = 0.2
    motion_cls_weight: float = 0.2
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    match_cls_weight: float = 2.0
    match_box_weight: float = 0.25
    box_code_weights: tuple[float, ...] = (1.0, 1.0, 0.5, 1.0, 1.0, 0.5, 1.0, 1.0, 0.5, 0.5)
    # Training only: a dense per-camera head on the current frame's FPN levels predicts where car
    # centres project (CenterNet heatmap, penalty-reduced focal loss) and their log depth there
    # (the dense depth supervision of Sparse4D v2 / SparseDrive). The sparse head alone reaches the
    # backbone only through 49 queries' sampled points; the dense loss trains every pixel. 0: off
    # (no head). The shipped TOMLs set 1; the default stays 0, what every config written before
    # the head existed was trained with, so such runs load as they were and are never mistaken
    # for runs of today's recipe. Inference never runs the head. Measured (data/percep, 3,600
    # steps, held-out mAP, seeds 0 / 1): FlowAD 0.287 / 0.311 with it, 0.249 / 0.230 without.
    dense_weight: float = 0.0
    dense_depth_weight: float = 0.5  # of the log-depth L1 at the centre cells, relative to the heatmap
    dense_levels: tuple[int, ...] = (0, 1, 2)  # FPN levels supervised (strides 4, 8, 16)

    def validate(self) -> None:
        _check(len(self.box_code_weights) == 10, "loss.box_code_weights", "needs 10 entries")
        _check(len(self.dense_levels) >= 1 and all(0 <= lv < 4 for lv in self.dense_levels)
               and len(set(self.dense_levels)) == len(self.dense_levels), "loss.dense_levels",
               "needs distinct levels in 0..3")
        for f in ("cls_weight", "box_weight", "motion_reg_weight", "motion_cls_weight", "focal_alpha",
                  "focal_gamma", "match_cls_weight", "match_box_weight", "dense_weight", "dense_depth_weight"):
            _check(getattr(self, f) >= 0, f"loss.{f}", "must be >= 0")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings. lr [1], batch in clips, intervals in optimiser steps."""

    batch_size: int = 4
    lr: float = 2e-3
    weight_decay: float = 1e-4
    grad_clip: float = 10.0
    warmup_steps: int = 50
    checkpoint_every: int = 200
    log_every: int = 10
    val_fraction: float = 0.2
    split_seed: int = 0  # seeds the held-out episode split (fixed across training seeds)
    history_grad: bool = False  # backprop through past frames' backbone (slower)
    # Training only: each clip's anchors move by a uniform offset in [-x, x] x [-y, y] metres
    # (forward, right) before the first decoder layer. Cars in the recorded data sit mostly on
    # lane centres, which is where the anchor columns are, so without it the regression rarely
    # has to move a query sideways and the detector snaps cars between lanes onto a column.
    # Measured with [3, 2] (data/percep, 3,600 steps, seed 0, the 19 held-out episodes): mAP
    # 0.089 vs 0.249 without, and no gain between lanes (1.40 vs 1.42 m lateral error). Off.
    anchor_jitter_m: tuple[float, float] = (0.0, 0.0)

    def validate(self) -> None:
        _check(self.batch_size >= 1, "train.batch_size", "must be >= 1")
        _check(self.lr > 0, "train.lr", "must be > 0")
        _check(self.checkpoint_every >= 1, "train.checkpoint_every", "must be >= 1")
        _check(self.log_every >= 1, "train.log_every", "must be >= 1")
        _check(0.0 <= self.val_fraction < 1.0, "train.val_fraction", "must be in [0, 1)")
        _check(self.split_seed >= 0, "train.split_seed", "must be >= 0")
        _check(len(self.anchor_jitter_m) == 2 and all(math.isfinite(v) and v >= 0 for v in self.anchor_jitter_m),
               "train.anchor_jitter_m", "needs two finite values >= 0 [m] (forward, right)")


@dataclass(frozen=True)
class PerceptionConfig:
    """The whole perception configuration (one TOML file)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        self.model.validate()
        self.flow.validate()
        self.loss.validate()
        self.train.validate()
        for lvl, p in enumerate(self.flow.unit_sizes):
            w = self.model.image_width // (4 * 2**lvl)
            _check(w % p == 0, "flow.unit_sizes", f"level {lvl} width {w} columns is not a multiple of P={p}")
        ks = {self.model.image_width // (4 * 2**lvl) // p for lvl, p in enumerate(self.flow.unit_sizes)}
        _check(len(ks) == 1, "flow.unit_sizes", f"every level needs the same unit count K per camera, got {sorted(ks)}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **sections: Any) -> PerceptionConfig:
        return dataclasses.replace(self, **sections)


_SECTIONS = {"model": ModelConfig, "flow": FlowConfig, "loss": LossConfig, "train": TrainConfig}


def _coerce(cls: type, prefix: str, raw: dict[str, Any]) -> Any:
    hints = get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in raw.items():
        full = f"{prefix}.{key}"
        if key not in names:
            raise ConfigError(f"{full}: unknown key (allowed: {', '.join(sorted(names))})")
        typ = hints[key]
        if get_origin(typ) is tuple:
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{full}: expected a list, got {type(value).__name__}")
            args = get_args(typ)
            elem = args[0]
            if elem is float:
                ok = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
                value = tuple(float(v) for v in value) if ok else None
            else:
                ok = all(isinstance(v, elem) and not isinstance(v, bool) for v in value)
                value = tuple(value) if ok else None
            if value is None:
                raise ConfigError(f"{full}: expected a list of {elem.__name__}")
            if len(args) == 2 and args[1] is not Ellipsis and len(value) != len(args):
                raise ConfigError(f"{full}: expected {len(args)} entries")
        elif typ is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{full}: expected true/false, got {value!r}")
        elif typ is int:
            if not isinstance(value, int) or isinstance(value, bool):
                raise ConfigError(f"{full}: expected an integer, got {value!r}")
        elif typ is float:
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ConfigError(f"{full}: expected a number, got {value!r}")
            value = float(value)
        kwargs[key] = value
    return cls(**kwargs)


def config_from_dict(raw: dict[str, Any]) -> PerceptionConfig:
    """Build a config from nested dicts (TOML tables); unknown keys raise ConfigError naming them."""
    sections = {}
    for name, value in raw.items():
        if name not in _SECTIONS:
            raise ConfigError(f"{name}: unknown section (allowed: {', '.join(_SECTIONS)})")
        if not isinstance(value, dict):
            raise ConfigError(f"{name}: expected a table")
        sections[name] = _coerce(_SECTIONS[name], name, value)
    return PerceptionConfig(**sections)


def load_config(path: str | Path) -> PerceptionConfig:
    """Read a perception TOML file (see configs/perception/flowad.toml)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from exc
    return config_from_dict(raw)


def apply_overrides(config: PerceptionConfig, overrides: list[str]) -> PerceptionConfig:
    """Apply `section.key=value` strings (value parsed as TOML, bare words as strings)."""
    raw = config.to_dict()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"{item}: expected section.key=value")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) != 2:
            raise ConfigError(f"{key}: expected section.key")
        try:
            parsed = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value
        if parts[0] not in raw:
            raise ConfigError(f"{parts[0]}: unknown section (allowed: {', '.join(_SECTIONS)})")
        raw[parts[0]][parts[1]] = parsed
    return config_from_dict(raw)


def baseline_config(config: PerceptionConfig | None = None) -> PerceptionConfig:
    """The same sizes with every FlowAD module off."""
    config = config or PerceptionConfig()
    flow = dataclasses.replace(config.flow, start_point=False, multi_level=False, aggregation=False,
                               size_adjustment=False, spatial=False, temporal=False,
                               prediction_losses=False, object_enhancement=False)
    return config.replace(flow=flow)


def normalised_config_dict(raw: Any) -> Any:
    """A stored config dict with the current defaults filled in (keys added since it was written),
    for comparing a saved run's config with today's; an unreadable one is returned as stored (so
    the comparison refuses it)."""
    try:
        return config_from_dict(raw).to_dict()
    except (ConfigError, TypeError, AttributeError):
        return raw
