"""Ego-guided scene partition (paper 3.1): camera ring, start point, dynamic sizes, units,
local aggregation, and the inverse map from units back to feature columns.

The six cameras' level-l feature maps are concatenated along width in ring order
(F, FR, BR, B, BL, FL) into one ring of N*w columns, so padding a camera with its neighbours'
columns is just the ring's wrap-around. From the start boundary b (integer ring column) the
ring is cut into K*N/2 units going right (the ego-right half) and K*N/2 going left (the
ego-left half), of P_right and P_left columns. Each unit is resampled (linear interpolation
along width) to the level's base size P, so all units have the same shape; with
P_left = P_right = P and an integer b the units are exactly the feature columns.

Layout: units are (B, C, h, 2, Kh, P), width last; `[:, :, :, 0]` is the left half,
`[:, :, :, 1]` the right half, index k grows outward from the start; inside a unit columns keep
image order (left to right). Unit ids (for `col_unit`, tokens) are half * Kh + k.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


def to_ring(feat: torch.Tensor) -> torch.Tensor:
    """(B, N, C, h, w) per-camera maps -> (B, C, h, N w) ring."""
    B, N, C, h, w = feat.shape
    return feat.permute(0, 2, 3, 1, 4).reshape(B, C, h, N * w)


def from_ring(ring: torch.Tensor, num_cameras: int) -> torch.Tensor:
    """(B, C, h, N w) ring -> (B, N, C, h, w)."""
    B, C, h, W = ring.shape
    return ring.reshape(B, C, h, num_cameras, W // num_cameras).permute(0, 3, 1, 2, 4)


@dataclass(frozen=True)
class PartitionGeometry:
    """Where the units of one level lie on the ring, for a batch.

    boundary: (B,) long start boundary b [ring columns]; size_left/size_right: (B,) long unit
    widths [columns]; sample_pos: (B, 2, Kh, P) float column centres sampled by each unit;
    col_index: (B, W) long index of each ring column into the flattened (2, Kh, P) unit columns;
    col_unit: (B, W) long unit id (half * Kh + k) covering each column, -1 where none does.
    Derived once here for `extract_units` / the scatters (they run every frame on a memoised
    geometry): sample_i0 / sample_i1 (B, 2 Kh P) long ring columns either side of each sample,
    sample_frac (B, 2 Kh P) float weight of i1, whole_columns (all fractions 0: a plain gather),
    col_covered (B, W) bool where a unit covers the column, col_weight the same as float,
    col_unit_lookup (B, W + 1) long: col_unit with 2 Kh ("no unit") where none covers the column,
    and an extra column W holding 2 Kh too (for points that fall on no view): the object
    enhancement's covered-unit lookup.
    """

    boundary: torch.Tensor
    size_left: torch.Tensor
    size_right: torch.Tensor
    sample_pos: torch.Tensor
    col_index: torch.Tensor
    col_unit: torch.Tensor
    sample_i0: torch.Tensor
    sample_i1: torch.Tensor
    sample_frac: torch.Tensor
    whole_columns: bool
    col_covered: torch.Tensor
    col_weight: torch.Tensor
    col_unit_lookup: torch.Tensor


def partition_geometry(boundary: torch.Tensor, size_left: torch.Tensor, size_right: torch.Tensor, *,
                       ring_width: int, units_per_half: int, base_size: int) -> PartitionGeometry:
    """Sampling positions of every unit and the inverse column -> unit map (see module doc)."""
    Kh, P, W = units_per_half, base_size, ring_width
    b = boundary.to(torch.float32)[:, None, None]
    pl = size_left.to(torch.float32)[:, None, None]
    pr = size_right.to(torch.float32)[:, None, None]
    k = torch.arange(Kh, dtype=torch.float32)[None, :, None]
    p = torch.arange(P, dtype=torch.float32)[None, None, :]
    right = b + k * pr + (p + 0.5) * pr / P  # (B, Kh, P) continuous positions (column centres at c + 0.5)
    left = b - (k + 1) * pl + (p + 0.5) * pl / P
    sample_pos = torch.stack([left, right], dim=1)

    c = torch.arange(W, dtype=torch.float32)[None, :] + 0.5  # (1, W)
    bb = boundary.to(torch.float32)[:, None]
    pl1, pr1 = size_left.to(torch.float32)[:, None], size_right.to(torch.float32)[:, None]
    d_r = torch.remainder(c - bb, W)
    d_l = torch.remainder(bb - c, W)
    cov_r = d_r < Kh * pr1
    cov_l = d_l < Kh * pl1
    use_r = cov_r & (~cov_l | (d_r <= d_l))
    k_r = torch.floor(d_r / pr1).clamp(max=Kh - 1)
    p_r = torch.floor((d_r - k_r * pr1) / pr1 * P).clamp(0, P - 1)
    k_l = torch.floor(d_l / pl1).clamp(max=Kh - 1)
    p_l = torch.floor((pl1 - (d_l - k_l * pl1)) / pl1 * P).clamp(0, P - 1)
    idx_r = Kh * P + k_r * P + p_r
    idx_l = k_l * P + p_l
    col_index = torch.where(use_r, idx_r, idx_l).long()
    covered = cov_r | cov_l
    unit = torch.where(use_r, Kh + k_r, k_l).long()
    col_unit = torch.where(covered, unit, torch.full_like(unit, -1))
    col_index = torch.where(covered, col_index, torch.zeros_like(col_index))
    x = sample_pos.reshape(sample_pos.shape[0], -1) - 0.5  # (B, S) in column-index space
    x0 = torch.floor(x)
    frac = x - x0
    i0 = torch.remainder(x0.long(), W)
    return PartitionGeometry(boundary.long(), size_left.long(), size_right.long(), sample_pos, col_index, col_unit,
                             i0, torch.remainder(i0 + 1, W), frac, bool((frac == 0).all()), covered,
                             covered.to(torch.float32), column_unit_lookup(col_unit, 2 * Kh))


def column_unit_lookup(col_unit: torch.Tensor, num_units: int) -> torch.Tensor:
    """col_unit (B, W) long (-1: no unit) -> (B, W + 1) long, num_units where no unit covers the
    column and in the extra last column W."""
    none = torch.full_like(col_unit[:, :1], num_units)
    return torch.cat([torch.where(col_unit < 0, none, col_unit), none], dim=1)


def extract_units(ring: torch.Tensor, geom: PartitionGeometry) -> torch.Tensor:
    """Resample the ring (B, C, h, W) into units (B, C, h, 2, Kh, P) (linear along width, wrapping).

    Units are kept width-last so the aggregation's linear map over columns needs no transpose.
    """
    B, C, h, W = ring.shape
    _, _, Kh, P = geom.sample_pos.shape
    S = geom.sample_i0.shape[1]
    g0 = torch.gather(ring, 3, geom.sample_i0[:, None, None, :].expand(B, C, h, S))
    if geom.whole_columns:  # unit columns are whole ring columns: a plain gather
        out = g0
    else:
        g1 = torch.gather(ring, 3, geom.sample_i1[:, None, None, :].expand(B, C, h, S))
        out = torch.lerp(g0, g1, geom.sample_frac.to(ring.dtype)[:, None, None, :])
    return out.reshape(B, C, h, 2, Kh, P)


def scatter_units(units: torch.Tensor, geom: PartitionGeometry, fallback: torch.Tensor) -> torch.Tensor:
    """Inverse of `extract_units`: units (B, C, h, 2, Kh, P) -> ring (B, C, h, W).

    Each ring column takes the unit column covering it (the half nearer the start wins where
    the halves overlap); columns no unit covers keep `fallback` (B, C, h, W).
    """
    B, C, h = units.shape[:3]
    W = geom.col_index.shape[1]
    flat = units.reshape(B, C, h, -1)
    out = torch.gather(flat, 3, geom.col_index[:, None, None, :].expand(B, C, h, W))
    return torch.where(geom.col_covered[:, None, None, :], out, fallback)


def scatter_tokens(tokens: torch.Tensor, geom: PartitionGeometry, h: int) -> torch.Tensor:
    """Broadcast row tokens (B, 2, Kh, R, C) over their units' columns and rows: ring (B, C, h, W),
    zero where no unit covers a column."""
    B, two, Kh, R, C = tokens.shape
    W = geom.col_unit.shape[1]
    t = tokens.permute(0, 4, 3, 1, 2).reshape(B, C, R, two * Kh)  # (B, C, R, U)
    unit = geom.col_unit.clamp_min(0)
    out = torch.gather(t, 3, unit[:, None, None, :].expand(B, C, R, W))  # (B, C, R, W)
    if h != R:
        out = out.index_select(2, torch.div(torch.arange(h) * R, h, rounding_mode="floor"))
    return out * geom.col_weight.to(out.dtype)[:, None, None, :]


def units_to_ring_order(units: torch.Tensor) -> torch.Tensor:
    """(B, C, h, 2, Kh, P) halves -> (B, C, h, 2 Kh, P) in ring order [L_{Kh-1} .. L_0, R_0 .. R_{Kh-1}]."""
    return torch.cat([units[:, :, :, 0].flip(3), units[:, :, :, 1]], dim=3)


def units_from_ring_order(seq: torch.Tensor) -> torch.Tensor:
    """Inverse of `units_to_ring_order`."""
    Kh = seq.shape[3] // 2
    return torch.stack([seq[:, :, :, :Kh].flip(3), seq[:, :, :, Kh:]], dim=3)


# Up to this many keys, `attention` is computed by broadcasting instead of batched matrix
# products: for the aggregation windows (3 columns) and the spatial flow's row pairs the many
# tiny batched products cost more than the arithmetic, while for longer sequences (the
# decoder's 49 queries, the temporal flow's 48 units) the matrix products win (`egoflow bench`
# measures the model).
BROADCAST_MAX_KEYS = 8


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int, *, q_scaled: bool = False) -> torch.Tensor:
    """Plain multi-head scaled dot-product attention over dim 1: (S, Lq, *M, D), (S, Lk, *M, D) ->
    (S, Lq, *M, D), separately for every index of the middle dims M (none for the usual
    (S, L, D); `LocalAggregation`'s window-position-major layout has one). q_scaled: q already
    carries the 1/sqrt(d) logit scale (folded into a cached projection).

    Hand-written because the fused CPU kernels carry a fixed overhead that dominates for the
    many tiny sequences here (3-24 tokens). Up to BROADCAST_MAX_KEYS keys by broadcasting (q,
    k, v may be strided views, e.g. splits of one projection: no copy), else by matrix products."""
    S, Lq, *mid, D = q.shape
    d = D // heads
    Lk = k.shape[1]
    if Lk <= BROADCAST_MAX_KEYS:
        logits = (q.reshape(S, Lq, 1, *mid, heads, d) * k.reshape(S, 1, Lk, *mid, heads, d)).sum(-1)  # (S, Lq, Lk, *M, h)
        w = torch.softmax(logits if q_scaled else logits * (d ** -0.5), dim=2)
        return (w.unsqueeze(-1) * v.reshape(S, 1, Lk, *mid, heads, d)).sum(2).reshape(S, Lq, *mid, D)
    m = len(mid)
    to_heads = (0, *range(2, 3 + m), 1, 3 + m)  # (S, L, *M, h, d) -> (S, *M, h, L, d)
    qh, kh, vh = (x.reshape(S, x.shape[1], *mid, heads, d).permute(to_heads) for x in (q, k, v))
    logits = qh @ kh.transpose(-1, -2)
    w = torch.softmax(logits if q_scaled else logits * (d ** -0.5), dim=-1)
    return (w @ vh).permute(tuple(to_heads.index(i) for i in range(m + 4))).reshape(S, Lq, *mid, D)


# Bumped whenever any module registers a parameter (also when one replaces another, e.g.
# `module.weight = nn.Parameter(...)`), so a cache entry never outlives the parameters it names.
_parameter_registrations = [0]


def _count_parameter_registration(module, name, param):
    _parameter_registrations[0] += 1


nn.modules.module.register_module_parameter_registration_hook(_count_parameter_registration)


def cached_on_parameters(owner: nn.Module, key: object, params, build):
    """`build()` (run without grad) cached on `owner` under `key` until any of the parameters it
    is derived from changes (in-place update, new storage, or a parameter registered anywhere):
    inference-time products of parameters, e.g. fused projection weights, computed once instead
    of every frame. params: those parameters, or a function returning them (called on a miss
    only, so a hit costs no module attribute lookups: this runs several times per frame)."""
    cache = owner.__dict__.setdefault("_parameter_cache", {})
    hit = cache.get(key)
    # Given as a tuple, the tensors must also be the ones cached from (a buffer reassigned to a
    # new tensor registers no parameter). Writes through `.data` are not seen.
    if (hit is not None and hit[0] == _parameter_registrations[0]
            and all(p._version == v and p.data_ptr() == d for p, v, d in hit[1])
            and (callable(params) or all(p is q for (p, _, _), q in zip(hit[1], params)))):
        return hit[2]
    ps = tuple(params() if callable(params) else params)
    with torch.no_grad():
        value = build()
    cache[key] = (_parameter_registrations[0], tuple((p, p._version, p.data_ptr()) for p in ps), value)
    return value


class MultiHeadAttention(nn.Module):
    """Pre-projected multi-head attention (q, k, v, out linears) over (S, L, D) tensors."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() or (q is not k and k is not v):
            return self.out(attention(self.q(q), self.k(k), self.v(v), self.heads))
        # Inference with shared inputs: one matrix product for the projections that share an
        # input (same weights, concatenated once and cached until the parameters change).
        if q is k:
            w, b = self._fused("qk")
            qq, kk = F.linear(q, w, b).chunk(2, dim=-1)
            vv = self.v(v)
        else:
            w, b = self._fused("kv")
            qq = self.q(q)
            kk, vv = F.linear(k, w, b).chunk(2, dim=-1)
        return self.out(attention(qq, kk, vv, self.heads))

    def _fused(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """The concatenated weight and bias of the projections named by `name` ("qk" or "kv")."""
        layers = lambda: [getattr(self, c) for c in name]
        return cached_on_parameters(self, name, lambda: [p for lin in layers() for p in (lin.weight, lin.bias)],
                                    lambda: (torch.cat([lin.weight for lin in layers()]), torch.cat([lin.bias for lin in layers()])))


class LocalAggregation(nn.Module):
    """Concatenate each unit with its (range-1)/2 neighbours on each side along width (range*P
    columns), optionally self-attend over those columns per row, then map range*P -> P columns
    with a linear layer (initialised to pick the centre unit, so it starts as the identity).

    Input/output units (B, C, h, 2, Kh, P).
    """

    # The window is taken over the ring-ordered unit columns; with dynamic sizes those are the
    # resampled units, so neighbours are always the adjacent units of the partition.

    def __init__(self, *, dim: int, unit_size: int, agg_range: int, attention: bool, num_heads: int) -> None:
        super().__init__()
        self.P, self.n = unit_size, agg_range
        self.attention = attention
        if attention:
            self.norm = nn.LayerNorm(dim)
            self.attn = MultiHeadAttention(dim, num_heads)
            self.pos = nn.Parameter(torch.zeros(agg_range * unit_size, dim))
        self.reduce = nn.Linear(agg_range * unit_size, unit_size)
        with torch.no_grad():
            self.reduce.weight.zero_()
            self.reduce.bias.zero_()
            centre = (agg_range // 2) * unit_size
            for i in range(unit_size):
                self.reduce.weight[i, centre + i] = 1.0

    def forward(self, units: torch.Tensor) -> torch.Tensor:
        if not torch.is_grad_enabled():
            return self._forward_inference(units)
        B, C, h, _, Kh, P = units.shape
        seq = units_to_ring_order(units).reshape(B, C, h, 2 * Kh * P)  # ring-ordered columns
        pad = (self.n // 2) * P
        padded = torch.cat([seq[..., -pad:], seq, seq[..., :pad]], dim=-1) if pad else seq  # ring wrap
        local = padded.unfold(-1, self.n * P, P)  # (B, C, h, U, nP) window view, neighbours left..right
        if self.attention:
            x = local.permute(0, 2, 3, 4, 1).reshape(-1, self.n * P, C)  # (B h U, nP, C)
            xn = self.norm(x)
            q = xn + self.pos
            x = x + self.attn(q, q, xn)
            local = x.reshape(B, h, 2 * Kh, self.n * P, C).permute(0, 4, 1, 2, 3)
        out = self.reduce(local)  # (B, C, h, U, P)
        return units_from_ring_order(out)

    def _forward_inference(self, units: torch.Tensor) -> torch.Tensor:
        """`forward` without grad: the same formula up to float rounding, in fewer and smaller
        calls (at the shipped model's size, 3-column windows, each call's fixed cost more than
        its arithmetic is the price).

        * Every unit's window is gathered channels-last in one index_select, window position
          major: (B h, n P, U, C), so that the reduction over the window is one batched matrix
          product over B h on a contiguous view (a (P, n P) matrix broadcast over (U, n P, C)
          windows makes torch transpose them into a copy first), and the windows come out in
          halves order.
        * With attention, each of the U P distinct columns sits in n windows, so its norm and
          q/k/v projections run once per column instead of once per window:
          W (x_n + pos_j) + b = W x_n + (W pos_j + b), the per-position half cached with the
          1/sqrt(d) logit scale folded into the q rows.
        * The reduction goes before the output projection, which is linear:
          R (x + W_o a + b_o) + b_r = R x + W_o (R a) + (R 1) b_o + b_r.

        Returns (B, C, h, 2, Kh, P) as a permuted view."""
        B, C, h, two, Kh, P = units.shape
        U, nP = two * Kh, self.n * P
        G = B * h
        window = self._window_index(Kh, P)
        cols = units.permute(0, 2, 3, 4, 5, 1).reshape(G, U * P, C)  # distinct columns, halves order
        x = cols.index_select(1, window).view(G, nP, U * C)
        R = self.reduce.weight.expand(G, P, nP)  # bmm, not a broadcast matmul (which transposes x into a copy)
        y = torch.bmm(R, x)  # (B h, P, U C): R x
        if self.attention:
            w_qkv, b_window, w_out_t, b_reduced = self._fused_attention()
            z = F.linear(self.norm(cols), w_qkv).index_select(1, window).view(G, nP, U, 3 * C).add_(b_window)
            a = attention(*z.split(C, dim=-1), self.attn.heads, q_scaled=True)  # (B h, n P, U, C)
            ra = torch.bmm(R, a.view(G, nP, U * C)).view(-1, C)  # R a
            y = torch.addmm(y.view(G, P, U, C).add_(b_reduced).view(-1, C), ra, w_out_t)
        else:
            y = y.view(G, P, U, C).add_(self.reduce.bias[:, None, None])
        return y.view(B, h, P, two, Kh, C).permute(0, 5, 1, 3, 4, 2)

    def _fused_attention(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Inference constants of the window attention, cached until a parameter changes:
        w_qkv (3C, C) the stacked q, k, v weights (q scaled by 1/sqrt(d)); b_window (n P, 1, 3C)
        per window position the q/k biases with the position embedding folded in (q scaled
        alike) and the v bias; w_out_t (C, C) the output weight transposed; b_reduced (P, 1, C)
        = (R 1) b_o + b_r."""
        a = self.attn
        params = lambda: (self.pos, self.reduce.weight, self.reduce.bias) + tuple(
            p for lin in (a.q, a.k, a.v, a.out) for p in (lin.weight, lin.bias))

        def build():
            C = self.pos.shape[1]
            scale = (C // a.heads) ** -0.5  # a Python float: the parameters' dtype is kept
            w_qkv = torch.cat([a.q.weight * scale, a.k.weight, a.v.weight])
            b_window = torch.cat([(a.q.bias + F.linear(self.pos, a.q.weight)) * scale,
                                  a.k.bias + F.linear(self.pos, a.k.weight), a.v.bias.expand(self.pos.shape[0], -1)], dim=-1)
            b_reduced = self.reduce.weight.sum(1, keepdim=True) * a.out.bias + self.reduce.bias[:, None]
            return w_qkv, b_window[:, None], a.out.weight.t().contiguous(), b_reduced[:, None]

        # The head count is in the key: the folded scale depends on it and it is no parameter.
        return cached_on_parameters(self, ("window_attention", a.heads), params, build)

    def _window_index(self, Kh: int, P: int) -> torch.Tensor:
        """(n P U,) long, window position major: entry (j, u) is the halves-order column
        (half Kh P + k P + p) that `forward`'s ring order, wrap padding and unfold put at column
        j of the window of unit u (u in halves order)."""
        cache = self.__dict__.setdefault("_index_cache", {})
        key = (Kh, P)
        if key not in cache:
            U = 2 * Kh
            ring_unit = torch.arange(U)
            halves_of_ring = torch.where(ring_unit < Kh, Kh - 1 - ring_unit, ring_unit)  # [L_{Kh-1}..L_0, R_0..]
            col = (ring_unit[:, None] * P - (self.n // 2) * P + torch.arange(self.n * P)[None]) % (U * P)
            window = halves_of_ring[col // P] * P + col % P  # (U in ring order, n P)
            # Reversing the left half is its own inverse: the same permutation lists the windows
            # in halves order.
            cache[key] = window[halves_of_ring].t().reshape(-1)
        return cache[key]


def unit_row_tokens(units: torch.Tensor, rows: int) -> torch.Tensor:
    """Summarise units (B, C, h, 2, Kh, P) as `rows` tokens each: (B, 2, Kh, rows, C)."""
    B, C, h, two, Kh, P = units.shape
    x = units.mean(dim=5)  # (B, C, h, 2, Kh)
    if h != rows and h % rows == 0:
        x = x.reshape(B, C, rows, h // rows, two, Kh).mean(3).permute(0, 1, 3, 4, 2)
    elif h != rows:
        x = F.adaptive_avg_pool1d(x.permute(0, 1, 3, 4, 2).reshape(B, C * two * Kh, h), rows)
        x = x.reshape(B, C, two, Kh, rows)
    else:
        x = x.permute(0, 1, 3, 4, 2)
    return x.permute(0, 2, 3, 4, 1)  # (B, 2, Kh, rows, C)
