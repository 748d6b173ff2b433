"""The FlowAD perception model: backbone + FPN, ego-guided partition, spatial/temporal flow
prediction and fusion, sparse detection head with object-level enhancement, motion head.

The model is split so each frame runs the backbone once:
  `encode_frame(...) -> FrameState` (per-frame: FPN maps, partition, aggregated flow units),
  `decode(frames) -> dict` (flow prediction over the T cached frames, fusion, heads).
`forward(batch)` does both for a training clip. Every FlowAD module is a `FlowConfig` switch;
all off gives the plain sparse-query baseline that reads raw FPN features.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from perception.backbone import Backbone
from perception.config import ConfigError, PerceptionConfig, config_from_dict
from perception.flow import SpatialFlow, TemporalFlow, TokenFusion, paired_flow_inference
from perception.geometry import partition_start_column, scaled_unit_sizes, unit_size_scales
from perception.heads import (NUM_LEVELS, DecoderLayer, DenseAuxHead, MotionHead, dense_loss, dense_targets,
                              encode_boxes, focal_loss, hungarian_match, relative_transforms)
from perception.partition import (LocalAggregation, PartitionGeometry, cached_on_parameters, extract_units, partition_geometry,
                                  scatter_tokens, scatter_units, to_ring, unit_row_tokens)
from sims.camera import normalised_rig

CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class FrameState:
    """Everything one frame contributes to later frames (the inference cache holds T of these).

    feats: per level (B, N, C, h, w) FPN maps; flats: the same channels-last, (B N h w, C);
    tokens: (B, L, 2, Kh, R, C) flow-unit row tokens of the L flow levels (None for the baseline);
    units: level -> (B, C, h, 2, Kh, P) aggregated units (aggregation levels only); rings: level ->
    (B, C, h, N w) the flow levels' maps as camera rings; geoms: level -> PartitionGeometry; pose
    (B, 3) world (x, y, heading); timestamp (B,) [s]; intrinsics (B, N, 3, 3); extrinsics
    (B, N, 4, 4) ego -> camera.
    """

    feats: tuple[torch.Tensor, ...]
    flats: tuple[torch.Tensor, ...]
    tokens: torch.Tensor | None
    units: dict[int, torch.Tensor]
    rings: dict[int, torch.Tensor]
    geoms: dict[int, PartitionGeometry]
    pose: torch.Tensor
    timestamp: torch.Tensor
    intrinsics: torch.Tensor
    extrinsics: torch.Tensor


class FlowADModel(nn.Module):
    """See the module docstring. Construct with a `PerceptionConfig`."""

    def __init__(self, config: PerceptionConfig) -> None:
        super().__init__()
        self.config = config
        m, fl = config.model, config.flow
        C = m.embed_dim
        self.N = m.num_cameras
        self.K = m.image_width // 4 // fl.unit_sizes[0]  # units per camera, equal on every level
        self.Kh = self.N * self.K // 2
        self.U = 2 * self.Kh
        self.backbone = Backbone(channels=m.backbone_channels, embed_dim=C)
        self.flow_levels = fl.flow_levels(NUM_LEVELS) if fl.active else ()
        self.agg_levels = tuple(lv for lv in self.flow_levels if fl.aggregation and lv in fl.aggregation_levels)
        L = len(self.flow_levels)
        self.aggregation = nn.ModuleDict({
            str(lv): LocalAggregation(dim=C, unit_size=fl.unit_sizes[lv], agg_range=fl.aggregation_range,
                                      attention=lv in fl.aggregation_attn_levels, num_heads=m.num_heads)
            for lv in self.agg_levels})
        self.spatial = SpatialFlow(dim=C, num_levels=L, units_per_half=self.Kh, rows=fl.flow_rows,
                                   num_heads=m.num_heads, latent_dim=fl.latent_dim) if fl.spatial and L else None
        self.temporal = TemporalFlow(dim=C, num_levels=L, num_units=self.U, rows=fl.flow_rows,
                                     num_frames=m.num_frames, num_heads=m.num_heads,
                                     latent_dim=fl.latent_dim) if fl.temporal and L else None
        n_in = int(fl.spatial) + int(fl.temporal)
        self.fusion = TokenFusion(C, n_in) if n_in and L else None
        self.enhancement = fl.object_enhancement and L > 0
        if self.enhancement:
            self.unit_embed = nn.Parameter(torch.randn(L, self.U, C) * 0.02)
            self.unit_proj = nn.Linear(C, C)

        self.query_embed = nn.Parameter(torch.randn(m.num_queries, C) * 0.02)
        self.init_boxes = nn.Parameter(self._initial_boxes())
        self.pos_mlp = nn.Sequential(nn.Linear(10, C), nn.ReLU(), nn.Linear(C, C))
        # Ego motion (velocity in the current ego frame from the executed poses of the cached
        # frames, [m/s] / 10) conditions every query: absolute object velocities = ego + relative.
        self.ego_embed = nn.Linear(2, C)
        self.layers = nn.ModuleList([
            DecoderLayer(dim=C, num_heads=m.num_heads, num_frames=m.num_frames,
                         num_learned_points=m.num_learned_points, enhancement=self.enhancement,
                         frame_fusion=m.frame_fusion)
            for _ in range(m.num_decoder_layers)])
        self.motion = MotionHead(dim=C, modes=m.motion_modes, steps=m.motion_steps)
        # Training-only dense supervision (loss.dense_weight); absent when off, so older
        # checkpoints keep their parameter set.
        self.dense_head = DenseAuxHead(C) if config.loss.dense_weight > 0 else None
        self._geom_cache: dict[tuple[int, int, int, int], PartitionGeometry] = {}

    def _initial_boxes(self) -> torch.Tensor:
        """Anchors on a grid: `anchor_grid[0]` rows along x over +-0.9 detection range (spaced
        by `anchor_x_power`, evenly at 1), and
        `anchor_grid[1]` columns along y over +-anchor_y_range_m (with the default 7 columns over
        +-12 m these sit on the lane centres -12, -8, ..., 12 m around the ego); remaining
        queries random; with `anchor_stagger` odd rows sit half a column to the left (between the
        lanes, from -range - half a column to range - half a column); `side_anchor_columns`
        more columns per side out to 0.9 detection range on the rows at x >= 0, standing
        (velocity 0).
        Velocity starts at `anchor_speed_mps` forward (traffic drives with the ego)."""
        m = self.config.model
        gx, gy = m.anchor_grid
        g = torch.Generator().manual_seed(0)
        u = torch.linspace(-1.0, 1.0, gx) if gx > 1 else torch.zeros(1)
        xs = u.sign() * u.abs().pow(m.anchor_x_power) * 0.9 * m.detection_range_m
        ys = torch.linspace(-1, 1, gy) * m.anchor_y_range_m if gy > 1 else torch.zeros(1)
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="ij"), -1)  # (gx, gy, 2)
        if m.anchor_stagger and gy > 1:
            # Odd rows half a column to the left: -range - half .. range - half.
            grid[1::2, :, 1] = ys - float(ys[1] - ys[0]) / 2
        grid = grid.reshape(-1, 2)
        if m.side_anchor_columns:
            far = 0.9 * m.detection_range_m
            k = torch.arange(1, m.side_anchor_columns + 1, dtype=torch.float32)
            side_y = m.anchor_y_range_m + k * (far - m.anchor_y_range_m) / m.side_anchor_columns
            side_y = torch.cat([-side_y.flip(0), side_y])
            ahead = xs[gx - m.forward_anchor_rows:]  # the crossing traffic that matters is ahead
            grid = torch.cat([grid, torch.stack(torch.meshgrid(ahead, side_y, indexing="ij"), -1).reshape(-1, 2)])
        extra = m.num_queries - grid.shape[0]
        rnd = (torch.rand(extra, 2, generator=g) * 2 - 1) * torch.tensor([m.detection_range_m, m.anchor_y_range_m])
        xy = torch.cat([grid, rnd])
        boxes = torch.zeros(m.num_queries, 10)
        boxes[:, :2] = xy
        boxes[:, 2] = 0.75
        boxes[:, 3:6] = torch.tensor([5.0, 2.0, 1.5]).log()
        boxes[:, 7] = 1.0
        boxes[:, 8] = m.anchor_speed_mps
        side = slice(m.lane_anchor_count, m.lane_anchor_count + m.side_anchor_count)
        boxes[side, 8] = 0.0  # side anchors stand (their heading stays along +x)
        return boxes

    def anchor_columns(self) -> tuple[float, float] | None:
        """(spacing, origin) [m] of the anchor columns `_initial_boxes` lays out (the even rows
        when staggered): lateral offsets origin + k * spacing; None with a single column."""
        m = self.config.model
        gy = m.anchor_grid[1]
        return (2 * m.anchor_y_range_m / (gy - 1), -m.anchor_y_range_m) if gy > 1 else None

    # ------------------------------------------------------------------ per-frame encoding
    def encode_frame(self, images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                     poses: torch.Tensor, timestamp: torch.Tensor) -> FrameState:
        """images (B, N, 3, H, W) in [0, 1]; intrinsics (B, N, 3, 3); extrinsics (B, N, 4, 4);
        poses (B, 3, 3) executed world poses (x, y, heading) at t-2, t-1, t; timestamp (B,) [s]."""
        B, N = images.shape[:2]
        m, fl = self.config.model, self.config.flow
        feats = self.backbone(images.reshape(B * N, *images.shape[2:]))
        feats = tuple(f.reshape(B, N, *f.shape[1:]) for f in feats)
        tokens, units_d, rings, geoms = None, {}, {}, {}
        if self.flow_levels:
            # One frame at inference: the same geometry in scalar float32 arithmetic and the
            # partition memoised by its integer layout (dozens of tiny tensor ops otherwise).
            fast = B == 1 and not self.training and not torch.is_grad_enabled()
            if fast:
                start_f, sizes_f = _geometry_one(poses[0], intrinsics[0], extrinsics[0], m.image_width, fl)
            else:
                start_px = partition_start_column(poses, intrinsics, extrinsics, m.image_width,
                                                  enabled=fl.start_point)
                sizes = unit_size_scales(poses, ego_width_m=fl.ego_width_m, power=fl.size_power,
                                         enabled=fl.size_adjustment)
            toks = []
            for lvl in self.flow_levels:
                P = fl.unit_sizes[lvl]
                w = feats[lvl].shape[-1]
                ring = rings[lvl] = to_ring(feats[lvl])  # (B, C, h, N w)
                if fast:
                    b_i = int(round(float(start_f * np.float32(w) / np.float32(m.image_width)))) % (N * w)
                    hi = max(1.0, math.floor(fl.max_size_scale * P))
                    pl_i, pr_i = (int(min(max(round(float(np.float32(P) * s_)), 1), hi)) for s_ in sizes_f)
                    key = (lvl, b_i, pl_i, pr_i)
                    geom = self._geom_cache.get(key)
                    if geom is None:
                        if len(self._geom_cache) > 4096:
                            self._geom_cache.clear()
                        geom = partition_geometry(torch.tensor([b_i]), torch.tensor([pl_i]), torch.tensor([pr_i]),
                                                  ring_width=N * w, units_per_half=self.Kh, base_size=P)
                        self._geom_cache[key] = geom
                else:
                    boundary = torch.round(start_px * w / m.image_width).long() % (N * w)
                    p_l, p_r = scaled_unit_sizes(sizes, P, fl.max_size_scale)
                    geom = partition_geometry(boundary, p_l, p_r, ring_width=N * w, units_per_half=self.Kh,
                                              base_size=P)
                if lvl in self.agg_levels:
                    units = self.aggregation[str(lvl)](extract_units(ring, geom))  # (B, C, h, 2, Kh, P)
                    units_d[lvl] = units
                    toks.append(unit_row_tokens(units, fl.flow_rows))
                else:
                    # Tokens only: pool rows first, then partition the thin ring (same result, cheaper).
                    thin = _pool_rows(ring, fl.flow_rows)
                    toks.append(unit_row_tokens(extract_units(thin, geom), fl.flow_rows))
                geoms[lvl] = geom
            tokens = torch.stack(toks, dim=1)  # (B, L, 2, Kh, R, C)
        return FrameState(feats, tuple(_flat(f) for f in feats), tokens, units_d, rings, geoms, poses[:, -1], timestamp,
                          intrinsics, extrinsics)

    # ------------------------------------------------------------------ flow + heads over T frames
    def decode(self, frames: list[FrameState], *, scene_features: bool = True) -> dict[str, Any]:
        """frames: the T cached frames, oldest first (repeat the oldest to pad a short history).

        Returns logits (L, B, M), boxes (L, B, M, 10) box codes, motion (B, M, K, S, 2) positions
        relative to the box centre [m], mode_logits (B, M, K), aux losses {spatial_kl, temporal_kl}
        (training with prediction losses only) and planning: the scene features a learned planner
        reads (see `_planning_context`), None with scene_features=False (a detection-only caller
        such as the `full` stack skips their dozen tensor ops per frame).
        """
        m, fl = self.config.model, self.config.flow
        cur = frames[-1]
        B, N = cur.feats[0].shape[:2]
        flats_cur = list(cur.flats)
        aux: dict[str, torch.Tensor] = {}
        flow_tokens, flow_kv, unit_lookup = None, None, {}
        if self.flow_levels:
            tok = cur.tokens  # (B, L, 2, Kh, R, C)
            Lf, R, C = tok.shape[1], tok.shape[4], tok.shape[5]
            preds = []
            if self.spatial is not None and self.temporal is not None and not torch.is_grad_enabled() and not self.training:
                # Inference: both predictions in shared batched calls (same formulas; in
                # training mode the other path also returns the KL terms, with or without grad).
                prev = frames[-2] if len(frames) > 1 else cur
                t = max(1, len(frames) - 1)
                s_pred, t_pred = paired_flow_inference(self.spatial, self.temporal, tok, prev.tokens[:, :, :, 0],
                                                       frames[t - 1].tokens.reshape(B, Lf, self.U, R, C), t)
                preds = [s_pred, t_pred.reshape(tok.shape)]
            else:
                if self.spatial is not None:
                    prev = frames[-2] if len(frames) > 1 else cur
                    s_pred = self.spatial(tok, prev.tokens[:, :, :, 0])
                    if fl.prediction_losses and self.training:
                        aux["spatial_kl"] = self.spatial.loss(s_pred, tok, fl.kl_alpha)
                    preds.append(s_pred)
                if self.temporal is not None:
                    seq = [f.tokens.reshape(B, Lf, self.U, R, C) for f in frames]
                    train_all = self.training and fl.prediction_losses
                    steps = range(1, len(seq)) if train_all else [max(1, len(seq) - 1)]
                    kls = []
                    for t in steps:
                        t_pred = self.temporal.step(seq[t - 1] if len(seq) > 1 else seq[0], t)
                        if train_all:
                            kls.append(self.temporal.loss(t_pred, seq[t], fl.kl_alpha))
                    if kls:
                        aux["temporal_kl"] = torch.stack(kls).mean()
                    preds.append(t_pred.reshape(tok.shape))
            delta = self.fusion(preds) if self.fusion is not None else None  # (B, L, 2, Kh, R, C)
            for i, lvl in enumerate(self.flow_levels):
                geom = cur.geoms[lvl]
                h = cur.feats[lvl].shape[3]
                if lvl not in self.agg_levels and delta is None:
                    continue
                raw_ring = cur.rings[lvl]
                fused = scatter_units(cur.units[lvl], geom, raw_ring) if lvl in self.agg_levels else raw_ring
                if delta is not None:
                    fused = fused + scatter_tokens(delta[:, i], geom, h)
                flats_cur[lvl] = _ring_flat(fused, N)
            # Row means of the observed and predicted tokens, summed (one mean of the sum).
            summary = sum(preds, tok).mean(dim=4)  # (B, L, 2, Kh, C)
            if self.enhancement:
                if torch.is_grad_enabled():
                    flow_tokens = (self.unit_proj(summary.reshape(B, Lf, self.U, C)) + self.unit_embed).reshape(B, -1, C)
                else:
                    flow_kv = self._enhancement_kv(summary.reshape(B, Lf * self.U, C))
                unit_lookup = {lvl: cur.geoms[lvl].col_unit_lookup for lvl in self.flow_levels}

        planning = self._planning_context(cur, flats_cur, summary if self.flow_levels else None) if scene_features else None

        # Head context: channels-last features of every frame, the current one fused.
        flats = [f.flats for f in frames[:-1]]
        flats.append(tuple(flats_cur))
        T = len(frames)
        poses = torch.stack([f.pose for f in frames], dim=1)
        ts = torch.stack([f.timestamp for f in frames], dim=1)
        intr = torch.stack([f.intrinsics for f in frames], 1)  # (B, T, N, 3, 3)
        extr = torch.stack([f.extrinsics for f in frames], 1)  # (B, T, N, 4, 4)
        rel_A, rel_b = relative_transforms(poses)
        rows = [x.shape[0] for x in flats[0]]
        offsets = torch.tensor([[sum(rows[:lvl]) + t * sum(rows) for lvl in range(NUM_LEVELS)] for t in range(T)])
        ctx = {
            "flat_all": torch.cat([x for fr in flats for x in fr], dim=0),
            "offsets": offsets,
            "level_hw_t": torch.tensor([list(f.shape[-2:]) for f in cur.feats]),
            "dt": (ts[:, -1:] - ts).to(poses.dtype),
            "rel_A": rel_A,
            "rel_b": rel_b,
            "proj": intr @ extr[..., :3, :],
            "image_size": (m.image_height, m.image_width),
            "flow_tokens": flow_tokens,
            "unit_lookup": unit_lookup,
            "num_units": self.U,
        }
        if T != m.num_frames:
            raise ValueError(f"decode needs {m.num_frames} frames (model.num_frames), got {T}")
        box = self.init_boxes[None].expand(B, -1, -1)
        jitter = self.config.train.anchor_jitter_m
        if self.training and any(v > 0 for v in jitter):
            # Training only (train.anchor_jitter_m): the global RNG, seeded by the training seed.
            noise = (torch.rand(B, box.shape[1], 2, dtype=box.dtype) * 2 - 1) * torch.tensor(jitter, dtype=box.dtype)
            box = torch.cat([box[..., :2] + noise, box[..., 2:]], dim=-1)
        query = self.query_embed[None] + self.ego_embed(_ego_velocity(poses, ts) / 10.0)[:, None]
        logits, boxes = [], []
        for i, layer in enumerate(self.layers):
            pos = self.pos_mlp(self._normalise(box))
            query, logit, box = layer(query, pos, box, ctx, flow_kv=None if flow_kv is None else flow_kv[i])
            logits.append(logit)
            boxes.append(box)
        traj, mode_logits = self.motion(query, box)
        if planning is not None:
            planning.update(agent_queries=query, agent_boxes=self._normalise(box), agent_logits=logits[-1].detach())
        return {"logits": torch.stack(logits), "boxes": torch.stack(boxes), "motion": traj,
                "mode_logits": mode_logits, "aux": aux, "planning": planning}

    def _enhancement_kv(self, summary: torch.Tensor) -> list[torch.Tensor]:
        """Inference: every decoder layer's object-enhancement keys/values of the flow tokens at
        once. The tokens are unit_proj(summary) + unit_embed and each layer maps them by its own
        kv linear, so the composition is one linear map of the summary (B, L U, C) plus a
        per-unit constant, folded once and cached until a parameter changes (one matrix product
        per frame instead of 1 + layers). Returns per layer (B, L U, 2C)."""
        kvs = lambda: [layer.enhance.kv for layer in self.layers]

        def build():
            w_kv = torch.cat([lin.weight for lin in kvs()])  # (layers 2C, C)
            b_kv = torch.cat([lin.bias for lin in kvs()])
            w = w_kv @ self.unit_proj.weight  # (layers 2C, C)
            const = (self.unit_embed + self.unit_proj.bias) @ w_kv.t() + b_kv  # (L, U, layers 2C)
            return w, const.reshape(-1, w.shape[0])

        params = lambda: (self.unit_proj.weight, self.unit_proj.bias, self.unit_embed) + tuple(
            p for lin in kvs() for p in (lin.weight, lin.bias))
        w, const = cached_on_parameters(self, "enhancement_kv", params, build)
        return list((F.linear(summary, w) + const).chunk(len(self.layers), dim=-1))

    def _planning_context(self, cur: FrameState, flats_cur: list[torch.Tensor], summary: torch.Tensor | None) -> dict[str, Any]:
        """Scene features a learned ego planner reads (region-level enhancement, paper 3.3).

        regions (B, W, C): the current frame's coarsest-level ring (flow-fused where flow runs on
        it), averaged over rows, one token per ring column (camera-major, left to right);
        region_flow (B, W, C) or None: the flow-unit summary covering each column (zero where no
        unit does), None without flow on the coarsest level. The planner concatenates the two and
        reduces them (its own weights); agent queries/boxes are added by decode.
        """
        lvl = NUM_LEVELS - 1
        B, N, C, h, w = cur.feats[lvl].shape
        regions = flats_cur[lvl].reshape(B, N, h, w, C).mean(2).reshape(B, N * w, C)
        region_flow = None
        if summary is not None and lvl in self.flow_levels:
            i = self.flow_levels.index(lvl)
            units = summary.reshape(B, summary.shape[1], self.U, C)[:, i]  # (B, U, C)
            col_unit = cur.geoms[lvl].col_unit  # (B, W)
            gathered = torch.gather(units, 1, col_unit.clamp_min(0)[..., None].expand(B, col_unit.shape[1], C))
            region_flow = gathered * cur.geoms[lvl].col_weight[..., None].to(gathered.dtype)
        return {"regions": regions, "region_flow": region_flow}

    def _normalise(self, box: torch.Tensor) -> torch.Tensor:
        r = self.config.model.detection_range_m
        scale = torch.tensor([r, r, 1, 1, 1, 1, 1, 1, 10, 10], dtype=box.dtype)
        return box.detach() / scale

    # ------------------------------------------------------------------ training clip
    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, Any]:
        """batch: images (B, T, N, 3, H, W), intrinsics (B, T, N, 3, 3), extrinsics (B, T, N, 4, 4),
        ego_poses (B, T + 2, 3) world (x, y, heading), timestamp (B, T)."""
        T = batch["images"].shape[1]
        frames = []
        for t in range(T):
            grad = t == T - 1 or self.config.train.history_grad or not self.training
            with torch.set_grad_enabled(grad and torch.is_grad_enabled()):
                frames.append(self.encode_frame(batch["images"][:, t], batch["intrinsics"][:, t],
                                                batch["extrinsics"][:, t], batch["ego_poses"][:, t:t + 3],
                                                batch["timestamp"][:, t]))
        out = self.decode(frames)
        if self.dense_head is not None and self.training:
            feats = frames[-1].feats
            out["dense"] = {lvl: self.dense_head(feats[lvl].flatten(0, 1)).unflatten(0, feats[lvl].shape[:2])
                            for lvl in self.config.loss.dense_levels}  # level -> (B, N, 2, h, w)
        return out

    # ------------------------------------------------------------------ losses
    def loss(self, out: dict[str, Any], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per-layer Hungarian detection losses, motion WTA losses (last layer), flow KL losses.

        batch: boxes (B, G, 10) [x, y, z, l, w, h, yaw, vx, vy, id], box_mask (B, G),
        agent_future (B, G, S, 2), agent_future_mask (B, G, S).
        """
        lc, fl = self.config.loss, self.config.flow
        code_w = torch.tensor(lc.box_code_weights)
        B = batch["boxes"].shape[0]
        gts = [encode_boxes(batch["boxes"][b][batch["box_mask"][b]].float()) for b in range(B)]
        n_gt = max(1.0, float(sum(g.shape[0] for g in gts)))
        losses: dict[str, torch.Tensor] = {}
        L = out["logits"].shape[0]
        last_match = []
        for layer in range(L):
            logits, boxes = out["logits"][layer], out["boxes"][layer]
            target = torch.zeros_like(logits)
            box_l = logits.new_zeros(())
            matches = []
            for b in range(B):
                pi, gi = hungarian_match(logits[b], boxes[b], gts[b], cls_weight=lc.match_cls_weight,
                                         box_weight=lc.match_box_weight, code_weights=code_w,
                                         alpha=lc.focal_alpha, gamma=lc.focal_gamma)
                matches.append((pi, gi))
                if len(pi):
                    target[b, pi] = 1.0
                    box_l = box_l + ((boxes[b, pi] - gts[b][gi]).abs() * code_w).sum()
            losses[f"cls_l{layer}"] = lc.cls_weight * focal_loss(logits, target, lc.focal_alpha, lc.focal_gamma) / n_gt
            losses[f"box_l{layer}"] = lc.box_weight * box_l / n_gt
            last_match = matches
        # Motion: winner-takes-all on the last layer's matches.
        traj, mode_logits = out["motion"], out["mode_logits"]
        reg = traj.new_zeros(())
        cls = traj.new_zeros(())
        n_mot = 0
        for b, (pi, gi) in enumerate(last_match):
            if not len(pi):
                continue
            valid_g = torch.nonzero(batch["box_mask"][b]).squeeze(1)[torch.as_tensor(gi)]
            fut = batch["agent_future"][b, valid_g].float() - batch["boxes"][b, valid_g, None, :2].float()
            fm = batch["agent_future_mask"][b, valid_g].float()  # (n, S)
            keep = fm.sum(-1) > 0
            if not keep.any():
                continue
            pred = traj[b, torch.as_tensor(pi)][keep]  # (n, K, S, 2)
            fut, fm = fut[keep], fm[keep]
            err = (pred - fut[:, None]).norm(dim=-1)  # (n, K, S)
            ade = (err * fm[:, None]).sum(-1) / fm.sum(-1, keepdim=True)
            best = ade.argmin(dim=1)
            diff = (pred[torch.arange(len(best)), best] - fut).abs().sum(-1)  # (n, S)
            reg = reg + ((diff * fm).sum(-1) / fm.sum(-1)).sum()
            cls = cls + torch.nn.functional.cross_entropy(mode_logits[b, torch.as_tensor(pi)][keep], best,
                                                          reduction="sum")
            n_mot += len(best)
        n_mot = max(1, n_mot)
        losses["motion_reg"] = lc.motion_reg_weight * reg / n_mot
        losses["motion_cls"] = lc.motion_cls_weight * cls / n_mot
        for k, v in out["aux"].items():
            losses[k] = fl.kl_weight * v
        if out.get("dense"):
            heat_l, depth_l = [], []
            image_size = (self.config.model.image_height, self.config.model.image_width)
            for pred in out["dense"].values():
                tgt = dense_targets(batch["boxes"].float(), batch["box_mask"], batch["intrinsics"][:, -1].float(),
                                    batch["extrinsics"][:, -1].float(), feat_hw=tuple(pred.shape[-2:]),
                                    image_size=image_size)
                h_l, d_l = dense_loss(pred, *tgt)
                heat_l.append(h_l)
                depth_l.append(d_l)
            losses["dense_heat"] = lc.dense_weight * torch.stack(heat_l).mean()
            losses["dense_depth"] = lc.dense_weight * lc.dense_depth_weight * torch.stack(depth_l).mean()
        losses["total"] = sum(losses.values())
        return losses


def _geometry_one(poses: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_width: int,
                  fl: Any) -> tuple[np.float32, tuple[np.float32, np.float32]]:
    """`partition_start_column` and `unit_size_scales` for one frame in scalar float32 (numpy), the
    same formulas as the batched tensor versions in perception.geometry (tested equal there).
    poses (3, 3) (x, y, heading) t-2, t-1, t; intrinsics (N, 3, 3); extrinsics (N, 4, 4).
    Returns (start ring column [px], (s_left, s_right))."""
    f32 = np.float32
    P = poses.detach().numpy().astype(np.float32)
    K = intrinsics.detach().numpy().astype(np.float32)
    front = K[0, 0, 2]
    start = front
    if fl.start_point:
        d0, d1 = P[2, 0] - P[1, 0], P[2, 1] - P[1, 1]
        c, s = np.cos(P[2, 2]), np.sin(P[2, 2])
        v0, v1 = c * d0 + s * d1, -s * d0 + c * d1
        n = np.sqrt(v0 * v0 + v1 * v1)
        if n > f32(1e-6):
            n = max(n, f32(1e-9))
            dv = np.array([v0 / n, v1 / n, f32(0.0)], dtype=np.float32)
            R = extrinsics.detach().numpy().astype(np.float32)[:, :3, :3]
            d_cam = (R * dv[None, None, :]).sum(-1)  # (N, 3)
            cam = int(np.argmax(d_cam[:, 2]))
            dc = d_cam[cam]
            u = K[cam, 0, 0] * dc[0] / max(dc[2], f32(1e-6)) + K[cam, 0, 2]
            u = min(max(u, f32(0.0)), f32(image_width - 1e-3))
            start = f32(cam) * f32(image_width) + u
    one = f32(1.0)
    if not fl.size_adjustment:
        return start, (one, one)
    (x2, y2), (x1, y1), (x0, y0) = P[0, :2], P[1, :2], P[2, :2]
    two = f32(2.0)
    a, b = two * (x0 - x1), two * (y0 - y1)
    cc = x0**2 + y0**2 - x1**2 - y1**2
    e, f = two * (x1 - x2), two * (y1 - y2)
    g = x1**2 + y1**2 - x2**2 - y2**2
    det = e * b - a * f
    scale = np.sqrt((a**2 + b**2) * (e**2 + f**2))
    if abs(det) <= f32(1e-6) * max(scale, f32(1e-12)):
        return start, (one, one)  # collinear / stationary: r = inf
    xc = (g * b - cc * f) / det
    yc = (a * g - cc * e) / (-det)
    r = np.sqrt((xc - x0) ** 2 + (yc - y0) ** 2)
    if not np.isfinite(r):
        return start, (one, one)
    h = P[2, 2]
    y_ego = -np.sin(h) * (xc - x0) + np.cos(h) * (yc - y0)
    half = f32(fl.ego_width_m / 2)
    outer = ((r + half) / r) ** fl.size_power
    inner = (max(r - half, f32(0.0)) / r) ** fl.size_power
    return start, ((outer, inner) if y_ego > 0 else (inner, outer))


def _ego_velocity(poses: torch.Tensor, ts: torch.Tensor) -> torch.Tensor:
    """Ego velocity (B, 2) [m/s] in the current ego frame from the last two cached frames' executed
    poses (B, T, 3) and timestamps (B, T); zero where they share a timestamp (episode start)."""
    if poses.shape[1] < 2:
        return poses.new_zeros(poses.shape[0], 2)
    d = poses[:, -1, :2] - poses[:, -2, :2]
    dt = (ts[:, -1] - ts[:, -2]).to(poses.dtype)
    ok = dt > 1e-6
    v = torch.where(ok[:, None], d / torch.where(ok, dt, torch.ones_like(dt))[:, None], torch.zeros_like(d))
    c, s = torch.cos(poses[:, -1, 2]), torch.sin(poses[:, -1, 2])
    return torch.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], -1)


def _pool_rows(ring: torch.Tensor, rows: int) -> torch.Tensor:
    """Average the ring's rows into `rows` groups: (B, C, h, W) -> (B, C, rows, W)."""
    B, C, h, W = ring.shape
    if h % rows == 0:
        return ring.reshape(B, C, rows, h // rows, W).mean(3)
    return F.adaptive_avg_pool2d(ring, (rows, W))


def _ring_flat(ring: torch.Tensor, num_cameras: int) -> torch.Tensor:
    """(B, C, h, N w) ring -> channels-last rows (B N h w, C)."""
    B, C, h, W = ring.shape
    return ring.reshape(B, C, h, num_cameras, W // num_cameras).permute(0, 3, 2, 4, 1).reshape(-1, C)


def _flat(feat: torch.Tensor) -> torch.Tensor:
    """(B, N, C, h, w) -> channels-last rows (B N h w, C) for point sampling."""
    return feat.permute(0, 1, 3, 4, 2).reshape(-1, feat.shape[2])


# ---------------------------------------------------------------------- checkpoints
class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not match the model/config."""


def _diff_dicts(a: dict, b: dict, prefix: str = "") -> list[str]:
    keys = []
    for k in sorted(set(a) | set(b)):
        full = f"{prefix}{k}"
        if k not in a or k not in b:
            keys.append(full)
        elif isinstance(a[k], dict) and isinstance(b[k], dict):
            keys += _diff_dicts(a[k], b[k], full + ".")
        elif _norm(a[k]) != _norm(b[k]):
            keys.append(full)
    return keys


def _norm(v: Any) -> Any:
    return tuple(v) if isinstance(v, (list, tuple)) else v


def save_checkpoint(path: str | Path, model: FlowADModel, *, extra: dict[str, Any] | None = None) -> None:
    """Write {version, config, state_dict, extra} atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"version": CHECKPOINT_VERSION, "config": model.config.to_dict(), "state_dict": model.state_dict(),
                "extra": extra or {}}, tmp)
    tmp.replace(path)


# The camera-rig settings that change what a camera sees (not the renderer's internals such as
# raster sizes): a model fed views of another rig gets images it has never seen, and its boxes
# are wrong without any error.
RIG_VIEW_KEYS = ("width_px", "height_px", "hfov_deg", "mount_height_m", "mount_forward_m", "pitch_deg", "supersample")


def check_camera(trained: dict | None, camera: dict, checkpoint: str | Path, source: str) -> None:
    """Raise CheckpointError naming every view setting where `camera` (the rig of `source`: a
    stack's [camera], a dataset's manifest) differs from `trained`, the rig of the checkpoint's
    training data. Settings missing on either side (except those an old record predates:
    sims.camera.normalised_rig), and
    checkpoints trained before the rig was recorded (trained None), are not checked."""
    if trained is None:
        return
    diffs = []
    trained, camera = normalised_rig(trained), normalised_rig(camera)
    for k in RIG_VIEW_KEYS:
        if k not in trained or k not in camera:
            continue
        try:
            same = math.isclose(float(trained[k]), float(camera[k]))
        except (TypeError, ValueError):
            raise CheckpointError(f"camera rig setting {k} is not a number: {camera[k]!r} in {source}, "
                                  f"{trained[k]!r} in the training data of {checkpoint}") from None
        if not same:
            diffs.append(f"{k} = {camera[k]!r} in {source} but {trained[k]!r} in training")
    if diffs:
        raise CheckpointError(f"checkpoint {checkpoint} was trained on another camera rig: " + "; ".join(diffs)
                              + " (use the rig it was trained with, or retrain on data recorded with this one)")


def load_checkpoint(path: str | Path, config: PerceptionConfig | None = None, *,
                    camera: dict | None = None, camera_source: str = "the input") -> tuple[FlowADModel, dict[str, Any]]:
    """Build the model from the config embedded in the checkpoint and load its weights.

    If `config` is given and differs from the embedded one (model or flow sections), raise
    CheckpointError naming the differing keys. If `camera` (a rig as a dict: the stack's
    [camera], a dataset manifest's "camera") is given, it must show what the training data's
    rig showed (check_camera). Returns (model in eval mode, extra dict).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a corrupt file
        raise CheckpointError(f"checkpoint {path} is unreadable: {exc}") from exc
    if not isinstance(blob, dict) or "config" not in blob or "state_dict" not in blob:
        raise CheckpointError(f"checkpoint {path} has no embedded config/state_dict")
    try:
        embedded = config_from_dict(blob["config"])
    except ConfigError as exc:
        raise CheckpointError(f"checkpoint {path}: embedded config invalid: {exc}") from exc
    if config is not None:
        diff = [k for k in _diff_dicts(config.to_dict(), embedded.to_dict()) if k.split(".")[0] in ("model", "flow")]
        if diff:
            raise CheckpointError(f"checkpoint {path} was trained with a different config: {', '.join(diff)}")
    model = FlowADModel(embedded)
    own = model.state_dict()
    sd = blob["state_dict"]
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    bad = [k for k in sd if k in own and tuple(sd[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or bad:
        raise CheckpointError(f"checkpoint {path} does not match the model: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}, shape mismatch {bad[:5]}")
    extra = blob.get("extra", {})
    if camera is not None:
        if extra.get("camera") is None:
            # Trained before checkpoints recorded their rig: nothing to check against, and its
            # training data may since have been recorded again with another rig, so say so.
            warnings.warn(f"checkpoint {path} records no camera rig (trained before rigs were recorded): "
                          f"the views of {camera_source} are not checked against its training images", stacklevel=2)
        check_camera(extra.get("camera"), camera, path, camera_source)
    model.load_state_dict(sd)
    model.eval()
    return model, extra


# Config keys a warm start may change: the query set only (new queries start fresh).
WARM_START_KEYS = ("model.num_queries", "model.side_anchor_columns")
# Parameters indexed by query (dim 0): a warm start copies the lane-grid rows, the rest start fresh.
_QUERY_PARAMETERS = ("query_embed", "init_boxes")


def warm_start(model: FlowADModel, checkpoint: str | Path, *, camera: dict | None = None,
               camera_source: str = "the training data") -> dict[str, Any]:
    """Load a trained checkpoint's weights into `model`, whose config may differ from the
    checkpoint's in WARM_START_KEYS only (e.g. side anchors added to a shipped model); any other
    model or flow difference, or a parameter the checkpoint lacks (a training-only head such as
    `loss.dense_weight`'s), is a CheckpointError naming it. `camera`: the rig of the data the
    run trains on, checked against the checkpoint's (`check_camera`). Every parameter is copied
    but the query-indexed ones (_QUERY_PARAMETERS), whose rows are copied where both configs lay
    the same anchors out (`_shared_query_rows`) and otherwise keep `model`'s fresh
    initialisation. Returns {checkpoint, sha256, fresh_queries} for the run's record. Why:
    retraining from scratch lands anywhere in a wide range (seed 0 of one recipe: 0.244-0.338
    held-out mAP depending on the recording), so a change to the queries is best measured on
    the shipped weights."""
    import hashlib

    try:
        trained, _ = load_checkpoint(checkpoint, camera=camera, camera_source=camera_source)
    except CheckpointError as exc:
        raise CheckpointError(f"--init-from: {exc}") from None
    diff = [k for k in _diff_dicts(model.config.to_dict(), trained.config.to_dict())
            if k.split(".")[0] in ("model", "flow") and k not in WARM_START_KEYS]
    if diff:
        raise CheckpointError(f"--init-from {checkpoint} was trained with a different model: {', '.join(diff)} "
                              f"(a warm start may change only {', '.join(WARM_START_KEYS)})")
    src = trained.state_dict()
    own = model.state_dict()
    missing = [k for k in own if k not in src]
    if missing:
        raise CheckpointError(f"--init-from {checkpoint} has no weights for {', '.join(missing[:3])}"
                              f"{' and more' if len(missing) > 3 else ''} (a training-only head switched on, e.g. loss.dense_weight?)")
    shared = _shared_query_rows(model.config.model, trained.config.model)
    with torch.no_grad():
        for name, value in own.items():
            if name in _QUERY_PARAMETERS:
                value[:shared] = src[name][:shared]
            else:
                value.copy_(src[name])
    digest = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
    return {"checkpoint": str(checkpoint), "sha256": digest, "fresh_queries": model.config.model.num_queries - shared}


def _shared_query_rows(new: Any, old: Any) -> int:
    """How many leading query rows two model configs (identical but for WARM_START_KEYS) lay out
    the same: all of them for the same query set; else the lane grid, and the side columns after
    it when both have the same number (the random queries that follow depend on their count)."""
    if new.num_queries == old.num_queries and new.side_anchor_columns == old.side_anchor_columns:
        return new.num_queries
    laid_out = new.lane_anchor_count + (new.side_anchor_count if new.side_anchor_columns == old.side_anchor_columns else 0)
    return min(laid_out, new.num_queries, old.num_queries)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def model_summary(model: FlowADModel) -> dict[str, Any]:
    return {"parameters": count_parameters(model), "flow_levels": list(model.flow_levels),
            "flow": dataclasses.asdict(model.config.flow)}

