"""Sparse query detection head (SparseBEV / Sparse4D style) with object-level flow enhancement,
the K-mode motion head, and their losses (Hungarian matching, focal + L1, winner-takes-all).

Box code (10): x, y, z [m], log l, log w, log h [log m], sin yaw, cos yaw, vx, vy [m/s], all in
the ego frame of the current frame (x forward, y right, z up; yaw from +x toward +y).
Decoded boxes (10): x, y, z, l, w, h, yaw, vx, vy, score.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import nn

from perception.partition import MultiHeadAttention


# Fixed keypoints in box units (x along length, y along width, z along height, each in [-0.5, 0.5]).
_FIXED_POINTS = ((0, 0, 0), (0.5, 0, 0), (-0.5, 0, 0), (0, 0.5, 0), (0, -0.5, 0))
NUM_LEVELS = 4


def encode_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """(..., >=9) [x, y, z, l, w, h, yaw, vx, vy, ...] -> (..., 10) box code."""
    size = boxes[..., 3:6].clamp_min(1e-3).log()
    yaw = boxes[..., 6:7]
    return torch.cat([boxes[..., :3], size, yaw.sin(), yaw.cos(), boxes[..., 7:9]], dim=-1)


def decode_boxes(code: torch.Tensor) -> torch.Tensor:
    """(..., 10) box code -> (..., 9) [x, y, z, l, w, h, yaw, vx, vy]."""
    yaw = torch.atan2(code[..., 6], code[..., 7])[..., None]
    return torch.cat([code[..., :3], code[..., 3:6].exp(), yaw, code[..., 8:10]], dim=-1)


class ObjectFlowEnhancement(nn.Module):
    """Object queries cross-attend to the flow units covering their projected sampling points.

    Units: tokens (B, L U, C); covered (B, M, L U) from `covered_units`.
    A query with no covered unit is left unchanged.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.h = num_heads
        self.norm = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, query: torch.Tensor, tokens: torch.Tensor | None, covered: torch.Tensor,
                kv: torch.Tensor | None = None) -> torch.Tensor:
        """kv: this layer's precomputed self.kv(tokens) (B, S, 2C) (inference), else from tokens."""
        B, M, C = query.shape
        kv = self.kv(tokens) if kv is None else kv
        S = kv.shape[1]
        d = C // self.h
        q = self.q(self.norm(query)).reshape(B, M, self.h, d).transpose(1, 2)  # (B, h, M, d)
        k, v = kv.reshape(B, S, 2, self.h, d).permute(2, 0, 3, 1, 4)  # (B, h, S, d) each
        # Units a query's points do not fall on get a -1e9 logit: exactly zero weight after the
        # softmax, as -inf would give, without NaN rows for queries that cover no unit at all
        # (their output is zeroed below). Fewer tensor ops than masking: this runs per layer.
        bias = torch.where(covered, 0.0, -1e9).to(q.dtype)[:, None]  # (B, 1, M, S)
        if torch.is_grad_enabled():
            attn = torch.softmax(torch.add(bias, q @ k.transpose(-1, -2), alpha=1.0 / math.sqrt(d)), dim=-1)
            out = attn @ v
        else:
            # Inference: the fused kernel, one op instead of four (no whole-frame gain measurable
            # in the interleaved bench, but fewer ops; unlike the unmasked tiny sequences of
            # `partition.attention`, it is not slower here); the same formula, so the training
            # path above stays bit-identical to the one the checkpoints were trained with.
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        any_cov = covered.any(-1, keepdim=True).to(q.dtype)  # (B, M, 1)
        return query + self.out(out.transpose(1, 2).reshape(B, M, C) * any_cov)


def covered_units(uv: torch.Tensor, cam: torch.Tensor, valid: torch.Tensor, unit_lookup: dict[int, torch.Tensor], *,
                  image_width: int, num_cameras: int, num_queries: int, num_units: int) -> torch.Tensor:
    """Which flow units cover a query's projected points: (B, M, L U) bool over the flow levels.

    uv (B, M P, 2) [pixels] in camera cam (B, M P), valid (B, M P); unit_lookup[level] (B, N w_l + 1)
    long unit per ring column, num_units (U) for none and in its last column
    (PartitionGeometry.col_unit_lookup).
    """
    B, MP = cam.shape
    masks = []
    for _, table in sorted(unit_lookup.items()):
        W = table.shape[1] - 1
        w = W // num_cameras
        # Truncation is the floor here: valid points have uv >= 0; the others go to the last column.
        col = (uv[..., 0] * (w / image_width)).long().clamp_(0, w - 1).add_(cam, alpha=w)  # ring column
        col = torch.where(valid, col, W)
        unit = torch.gather(table, 1, col).view(B, num_queries, -1)  # (B, M, P), U: none
        # One scatter into U + 1 slots (the last collects "none") instead of gathering one-hot rows.
        hits = torch.zeros(B, num_queries, num_units + 1, dtype=torch.bool, device=unit.device).scatter_(2, unit, True)
        masks.append(hits[..., :num_units])
    return masks[0] if len(masks) == 1 else torch.cat(masks, dim=-1)


class DecoderLayer(nn.Module):
    """One refinement layer: self-attention, keypoint sampling over frames/levels/cameras,
    optional object flow enhancement, FFN, and box/score regression."""

    def __init__(self, *, dim: int, num_heads: int, num_frames: int, num_learned_points: int,
                 enhancement: bool, frame_fusion: str = "sum") -> None:
        super().__init__()
        self.T, self.Pl = num_frames, num_learned_points
        # "concat" (ModelConfig.frame_fusion): per-frame features (B, M, T C) -> C; absent with
        # "sum", so checkpoints from before it keep their parameter set.
        self.frame_mix = nn.Linear(num_frames * dim, dim) if frame_fusion == "concat" else None
        self.P = len(_FIXED_POINTS) + num_learned_points
        self.norm1 = nn.LayerNorm(dim)
        self.self_attn = MultiHeadAttention(dim, num_heads)
        self.offsets = nn.Linear(dim, 3 * num_learned_points)
        nn.init.zeros_(self.offsets.weight)
        nn.init.uniform_(self.offsets.bias, -0.5, 0.5)
        self.weights = nn.Linear(dim, num_frames * self.P * NUM_LEVELS)
        self.sample_proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.enhance = ObjectFlowEnhancement(dim, num_heads) if enhancement else None
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))
        self.cls = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 1))
        nn.init.constant_(self.cls[1].bias, -math.log((1 - 0.01) / 0.01))
        self.reg = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 10))
        nn.init.zeros_(self.reg[2].weight)
        nn.init.zeros_(self.reg[2].bias)

    def keypoints(self, query: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
        """Keypoints (B, M, P, 3) in the current ego frame [m] from box codes (B, M, 10)."""
        B, M, _ = query.shape
        fixed = torch.tensor(_FIXED_POINTS, dtype=query.dtype).expand(B, M, -1, -1)
        learned = torch.tanh(self.offsets(query)).reshape(B, M, self.Pl, 3) * 0.6
        unit = torch.cat([fixed, learned], dim=2)  # (B, M, P, 3) in box units
        size = box[..., 3:6].exp()[:, :, None, :]
        local = unit * size
        s, c = box[..., 6:7], box[..., 7:8]
        norm = torch.sqrt(s**2 + c**2).clamp_min(1e-6)
        s, c = s / norm, c / norm
        x = c * local[..., 0] - s * local[..., 1] + box[..., 0:1]
        y = s * local[..., 0] + c * local[..., 1] + box[..., 1:2]
        z = local[..., 2] + box[..., 2:3]
        return torch.stack([x, y, z], dim=-1)

    def forward(self, query: torch.Tensor, pos: torch.Tensor, box: torch.Tensor, ctx: dict,
                flow_kv: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """flow_kv: this layer's object-enhancement keys/values, precomputed at inference
        (FlowADModel._enhancement_kv); else they come from ctx["flow_tokens"]."""
        B, M, C = query.shape
        T, P = self.T, self.P
        qn = self.norm1(query) + pos
        query = query + self.self_attn(qn, qn, self.norm1(query))

        pts = self.keypoints(query, box)  # (B, M, P, 3)
        H_img, W_img = ctx["image_size"]
        vel = box[..., 8:10]
        # Keypoints at each frame: objects moved back by v * dt, then into that frame's ego frame.
        xy = pts[:, None, ..., :2] - vel[:, None, :, None, :] * ctx["dt"][:, :, None, None, None]  # (B, T, M, P, 2)
        xy = torch.einsum("btij,btmpj->btmpi", ctx["rel_A"], xy) + ctx["rel_b"][:, :, None, None, :]
        z = pts[:, None, ..., 2:].expand(B, T, M, P, 1)
        ph = torch.cat([xy, z, torch.ones_like(z)], dim=-1).reshape(B, T, 1, M * P, 4)
        proj = ph @ ctx["proj"].transpose(-1, -2)  # (B, T, N, M P, 3) with proj (B, T, N, 3, 4)
        depth = proj[..., 2]
        uv = proj[..., :2] / depth.clamp_min(0.1)[..., None]
        valid = (depth > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] < W_img) & (uv[..., 1] >= 0) & (uv[..., 1] < H_img)
        N = uv.shape[2]
        # One camera per point: the valid view where the point is most central (overlaps are a
        # few columns wide); sampling all six views would cost 6x and most of them are empty.
        centrality = 1.0 - (uv[..., 0] / W_img * 2 - 1).abs()
        score = torch.where(valid, centrality, torch.full_like(centrality, -1.0))
        best, cam = score.max(dim=2)  # (B, T, M P)
        any_valid = best >= 0
        uv_sel = torch.gather(uv, 2, cam[:, :, None, :, None].expand(B, T, 1, M * P, 2)).squeeze(2)
        per_frame = self.frame_mix is not None
        # Softmax over frames, points and levels ("sum"), or over points and levels in each frame.
        logits = self.weights(query).reshape(B, M, T if per_frame else 1, -1)
        w = torch.softmax(logits, -1).reshape(B, M, T, P, NUM_LEVELS)
        w = w.transpose(1, 2) * any_valid.reshape(B, T, M, P, 1).to(w.dtype)  # (B, T, M, P, L)
        agg = sample_features(ctx["flat_all"], ctx["offsets"], ctx["level_hw_t"], uv_sel.reshape(B, T, M, P, 2),
                              cam.reshape(B, T, M, P), w, num_cameras=N, image_size=(H_img, W_img),
                              per_frame=per_frame)  # (B, M, C), or (B, M, T, C) per frame
        if per_frame:
            agg = self.frame_mix(agg.reshape(B, M, T * C))
        query = query + self.sample_proj(self.norm2(agg))

        if self.enhance is not None and (ctx.get("flow_tokens") is not None or flow_kv is not None):
            covered = covered_units(uv_sel[:, -1], cam[:, -1], any_valid[:, -1], ctx["unit_lookup"], image_width=W_img,
                                    num_cameras=N, num_queries=M, num_units=ctx["num_units"])
            query = self.enhance(query, ctx.get("flow_tokens"), covered, kv=flow_kv)

        query = query + self.ffn(query)
        logit = self.cls(query).squeeze(-1)
        new_box = box.detach() + self.reg(query)
        return query, logit, new_box


def sample_features(flat_all: torch.Tensor, offsets: torch.Tensor, level_hw: torch.Tensor, uv: torch.Tensor,
                    cam: torch.Tensor, weights: torch.Tensor, *, num_cameras: int, image_size: tuple[int, int],
                    per_frame: bool = False) -> torch.Tensor:
    """Weighted bilinear sampling of every frame and level at one camera per point, as one gather
    and one batched matrix product (align_corners=False, border padding).

    flat_all: (R, C) channels-last rows of all frames and levels, frame t / level l starting at
    row offsets[t, l] and laid out (B, N, h, w); level_hw (L, 2) long; uv (B, T, M, P, 2)
    [pixels]; cam (B, T, M, P); weights (B, T, M, P, L). Returns sum over frames, points, levels
    of weight * feature: (B, M, C); per_frame: the sum over points and levels for each frame,
    (B, M, T, C).
    """
    B, T, M, P, _ = uv.shape
    L = level_hw.shape[0]
    H_img, W_img = image_size
    hl = level_hw[:, 0].view(1, 1, 1, 1, L)
    wl = level_hw[:, 1].view(1, 1, 1, 1, L)
    x = uv[..., 0:1] * (wl / W_img) - 0.5  # (B, T, M, P, L)
    y = uv[..., 1:2] * (hl / H_img) - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()
    bidx = torch.arange(B).view(B, 1, 1, 1, 1)
    base = offsets.view(1, T, 1, 1, L) + (bidx * num_cameras + cam[..., None]) * (hl * wl)
    # Border padding: the corner indices clamped into the level (integer arithmetic on the
    # (B, T, M, P, L) grids, then stacked: broadcasting over a trailing 4 is several times slower).
    xa, xb = torch.minimum(x0.clamp_min(0), wl - 1), torch.minimum((x0 + 1).clamp_min(0), wl - 1)
    row_a = base + torch.minimum(y0.clamp_min(0), hl - 1) * wl
    row_b = base + torch.minimum((y0 + 1).clamp_min(0), hl - 1) * wl
    wts = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], dim=-1) * weights[..., None]
    idx = torch.stack([row_a + xa, row_a + xb, row_b + xa, row_b + xb], dim=-1)  # (B, T, M, P, L, 4)
    idx = idx.permute(0, 2, 1, 3, 4, 5).reshape(-1)  # (B, M, T, P, L, 4) order
    groups = B * M * (T if per_frame else 1)  # one weighted sum per query (and frame)
    wts = wts.permute(0, 2, 1, 3, 4, 5).reshape(groups, -1)
    if torch.is_grad_enabled():
        vals = flat_all.index_select(0, idx).reshape(groups, -1, flat_all.shape[1])
        summed = torch.bmm(wts[:, None], vals)
    else:
        # Inference: embedding_bag gathers and sums in one pass, without the (groups, samples, C)
        # copy the bmm reads (3.3 -> 0.5 ms per decoder layer on one thread here; the same sum
        # up to float rounding, ~1e-5). Training keeps the gather + bmm it was trained with.
        summed = F.embedding_bag(idx.view(groups, -1), flat_all, mode="sum", per_sample_weights=wts)
    return summed.reshape(B, M, T, -1) if per_frame else summed.reshape(B, M, -1)


def relative_transforms(poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Maps from the current ego frame (last pose) to each frame's ego frame: p_t = A_t p + b_t.

    poses (B, T, 3) world (x, y, heading). Returns A (B, T, 2, 2), b (B, T, 2).
    """
    cur = poses[:, -1:]
    dth = cur[..., 2] - poses[..., 2]  # rotation current -> frame t
    c, s = torch.cos(dth), torch.sin(dth)
    A = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    d = cur[..., :2] - poses[..., :2]
    ct, st = torch.cos(poses[..., 2]), torch.sin(poses[..., 2])
    b = torch.stack([ct * d[..., 0] + st * d[..., 1], -st * d[..., 0] + ct * d[..., 1]], -1)
    return A, b


class MotionHead(nn.Module):
    """K modes x S steps of future positions per query, as a constant-velocity prior plus learned
    residuals [m], and mode logits. Returns trajectories relative to the box centre (B, M, K, S, 2)."""

    def __init__(self, *, dim: int, modes: int, steps: int, dt_s: float = 0.1) -> None:
        super().__init__()
        self.K, self.S = modes, steps
        self.net = nn.Sequential(nn.LayerNorm(dim + 2), nn.Linear(dim + 2, 2 * dim), nn.ReLU(),
                                 nn.Linear(2 * dim, modes * steps * 2 + modes))
        self.register_buffer("t", torch.arange(1, steps + 1, dtype=torch.float32) * dt_s, persistent=False)

    def forward(self, query: torch.Tensor, box: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, M, _ = query.shape
        vel = box[..., 8:10].detach()
        out = self.net(torch.cat([query, vel / 10.0], dim=-1))
        res = out[..., : self.K * self.S * 2].reshape(B, M, self.K, self.S, 2)
        logits = out[..., self.K * self.S * 2:]
        prior = vel[:, :, None, None, :] * self.t[None, None, None, :, None]
        traj = prior + torch.cumsum(res, dim=3)
        return traj, logits


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Sigmoid focal loss summed over elements."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    pt = p * target + (1 - p) * (1 - target)
    a = alpha * target + (1 - alpha) * (1 - target)
    return (a * (1 - pt) ** gamma * ce).sum()


def hungarian_match(logits: torch.Tensor, boxes: torch.Tensor, gt_codes: torch.Tensor, *, cls_weight: float,
                    box_weight: float, code_weights: torch.Tensor, alpha: float, gamma: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Match one sample's M predictions to G targets. logits (M,), boxes (M, 10), gt (G, 10).

    Cost = cls_weight * focal cost (DETR) + box_weight * weighted L1 over the box code.
    Returns (pred_idx, gt_idx) arrays.
    """
    if gt_codes.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    with torch.no_grad():
        p = torch.sigmoid(logits)[:, None]
        pos = alpha * (1 - p) ** gamma * (-(p + 1e-8).log())
        neg = (1 - alpha) * p**gamma * (-(1 - p + 1e-8).log())
        cost = cls_weight * (pos - neg) + box_weight * torch.cdist(boxes * code_weights, gt_codes * code_weights, p=1)
    r, c = linear_sum_assignment(cost.numpy())
    return r.astype(np.int64), c.astype(np.int64)


class DenseAuxHead(nn.Module):
    """Training-only dense head on an FPN level: per pixel a car-centre heatmap logit and a log
    depth [log m]. Shared across levels and cameras. (B N, C, h, w) -> (B N, 2, h, w)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        # Depthwise-separable 3x3: a dense 64 -> 32 one has about 7x the multiply-adds per pixel.
        self.net = nn.Sequential(nn.Conv2d(dim, dim, 3, 1, 1, groups=dim), nn.Conv2d(dim, dim // 2, 1), nn.ReLU(inplace=True),
                                 nn.Conv2d(dim // 2, 2, 1))
        nn.init.constant_(self.net[3].bias, 0.0)
        with torch.no_grad():
            self.net[3].bias[0] = -math.log((1 - 0.1) / 0.1)  # CenterNet's heatmap prior
            self.net[3].bias[1] = math.log(20.0)  # depths are tens of metres

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(feat)


def dense_targets(boxes: torch.Tensor, mask: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, *,
                  feat_hw: tuple[int, int], image_size: tuple[int, int]
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """CenterNet targets of one FPN level from ground-truth boxes.

    boxes (B, G, >=6) [x, y, z, l, w, h, ...] in the ego frame [m]; mask (B, G); intrinsics
    (B, N, 3, 3); extrinsics (B, N, 4, 4) ego -> camera. Each box centre in front of a camera and
    inside its image is a peak (exactly 1) at its cell, with a Gaussian of sigma = projected
    size / 6 cells (>= 0.5) around it; heat is the maximum over boxes.
    Returns heat (B, N, h, w), peak (B, N, h, w) bool, depth (B, N, h, w) [m] at the peaks (the
    nearest box's where two share a cell), 0 elsewhere.
    """
    B, N = intrinsics.shape[:2]
    h, w = feat_hw
    H, W = image_size
    sy, sx = H / h, W / w
    centre = torch.cat([boxes[..., :3], torch.ones_like(boxes[..., :1])], dim=-1).to(extrinsics.dtype)  # (B, G, 4)
    cam = torch.einsum("bnij,bgj->bngi", extrinsics[..., :3, :], centre)  # (B, N, G, 3)
    depth = cam[..., 2]
    uvw = torch.einsum("bnij,bngj->bngi", intrinsics, cam)
    u = uvw[..., 0] / depth.clamp_min(1e-3)
    v = uvw[..., 1] / depth.clamp_min(1e-3)
    ok = mask[:, None, :] & (depth > 0.5) & (u >= 0) & (u < W) & (v >= 0) & (v < H)  # (B, N, G)
    size_px = intrinsics[..., 0, 0][..., None] * 0.5 * (boxes[:, None, :, 3] + boxes[:, None, :, 4]) / depth.clamp_min(0.5)
    sigma = (size_px / sx / 6.0).clamp_min(0.5)  # (B, N, G) [cells]
    cu = (u / sx).floor().clamp(0, w - 1)
    cv = (v / sy).floor().clamp(0, h - 1)
    xs = torch.arange(w, dtype=u.dtype).view(1, 1, 1, 1, w)
    ys = torch.arange(h, dtype=u.dtype).view(1, 1, 1, h, 1)
    d2 = (xs - cu[..., None, None]) ** 2 + (ys - cv[..., None, None]) ** 2  # (B, N, G, h, w)
    g = torch.exp(-d2 / (2 * sigma[..., None, None] ** 2)) * ok[..., None, None].to(u.dtype)
    heat = g.amax(dim=2) if g.shape[2] else torch.zeros(B, N, h, w, dtype=u.dtype)
    at_peak = (d2 == 0) & ok[..., None, None]  # (B, N, G, h, w)
    peak = at_peak.any(dim=2)
    far = torch.where(at_peak, depth[..., None, None], torch.full_like(d2, float("inf")))
    peak_depth = far.amin(dim=2) if far.shape[2] else torch.zeros(B, N, h, w, dtype=u.dtype)
    peak_depth = torch.where(peak, peak_depth, torch.zeros_like(peak_depth))
    heat = torch.where(peak, torch.ones_like(heat), heat)
    return heat, peak, peak_depth


def dense_loss(pred: torch.Tensor, heat: torch.Tensor, peak: torch.Tensor, depth: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """CenterNet's penalty-reduced focal loss on the heatmap and an L1 on log depth at the peaks,
    each normalised by the number of peaks. pred (B, N, 2, h, w); heat, peak, depth (B, N, h, w)."""
    logit, log_depth = pred[:, :, 0], pred[:, :, 1]
    n = peak.sum().clamp_min(1).to(logit.dtype)
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = -(torch.log(p) * (1 - p) ** 2)
    neg = -(torch.log(1 - p) * p**2 * (1 - heat) ** 4)
    heat_l = torch.where(peak, pos, neg).sum() / n
    depth_l = ((log_depth - depth.clamp_min(1e-3).log()).abs() * peak.to(logit.dtype)).sum() / n
    return heat_l, depth_l
