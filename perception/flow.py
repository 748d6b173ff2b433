"""Spatial and temporal flow prediction, their Gaussian latent losses, and flow fusion (paper 3.2).

Units are summarised as row tokens (B, 2, Kh, R, C) (see `partition.unit_row_tokens`).

* Spatial: for unit j of each half, q_hat_j = GRU(hidden = q_j, input = f_{j-1});
  f_hat_j = CrossAttention(q = f_{j-1}, kv = q_hat_j). The first unit of each half uses the first
  unit of the previous frame as its predecessor. Teacher-forced, so all j run in parallel.
* Temporal: Q_hat_t = GRU(hidden = Q_t, input = F_{t-1}); F_hat_t = CrossAttention(q = F_{t-1},
  kv = Q_hat_t) over all units of the frame; the last step's F_hat_T is the temporal feature.
* The transition state (GRU output) stays separate from the observation feature (decoupled).
* Losses: predicted and observed tokens go through MLP latent heads to Gaussians
  (mu, sigma = 2 sigmoid(x / 2) + 0.1); loss = Dreamer-balanced KL with q = observed (posterior)
  and p = predicted (prior): alpha KL(sg(q) || p) + (1 - alpha) KL(q || sg(p)).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from perception.partition import MultiHeadAttention, attention, cached_on_parameters


def gaussian_kl(mu_q: torch.Tensor, sigma_q: torch.Tensor, mu_p: torch.Tensor, sigma_p: torch.Tensor) -> torch.Tensor:
    """KL(N(mu_q, sigma_q^2) || N(mu_p, sigma_p^2)) per element (diagonal Gaussians) [nats]."""
    return (torch.log(sigma_p / sigma_q) + (sigma_q**2 + (mu_q - mu_p) ** 2) / (2 * sigma_p**2) - 0.5)


def balanced_kl(mu_q: torch.Tensor, sigma_q: torch.Tensor, mu_p: torch.Tensor, sigma_p: torch.Tensor,
                alpha: float) -> torch.Tensor:
    """Dreamer KL balancing: alpha KL(sg(q) || p) + (1 - alpha) KL(q || sg(p)), summed over the
    last (latent) dimension and averaged over the rest. No free nats. The value equals KL(q || p);
    only the gradients are split between the two sides."""
    lhs = gaussian_kl(mu_q.detach(), sigma_q.detach(), mu_p, sigma_p).sum(-1).mean()
    rhs = gaussian_kl(mu_q, sigma_q, mu_p.detach(), sigma_p.detach()).sum(-1).mean()
    return alpha * lhs + (1 - alpha) * rhs


def gru_constant_hidden(owner: nn.Module, gru: nn.GRUCell, x: torch.Tensor, key: object, hidden_fn,
                        params: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """`gru(x, hidden_fn())` at inference where the hidden state depends on parameters only (the
    flow queries): its half of the GRU (W_hh h + b_hh) is computed once and cached on `owner`
    until any of `params` or the GRU's weights change. Same formula as nn.GRUCell:
    r, z = sigmoid(W_i{r,z} x + b_i{r,z} + W_h{r,z} h + b_h{r,z}), n = tanh(W_in x + b_in + r (W_hn h + b_hn)),
    h' = n + z (h - n). x (S, C) -> (S, C)."""
    C = gru.hidden_size

    def build():
        h = hidden_fn().reshape(x.shape[0], C).contiguous()
        gh = F.linear(h, gru.weight_hh, gru.bias_hh)
        rows = gru.bias_ih + torch.cat([gh[:, : 2 * C], torch.zeros_like(h)], dim=1)  # input bias + hidden r, z
        return rows, gh[:, 2 * C:].contiguous(), h, gru.weight_ih.t().contiguous()

    rows, h_n, h, w_t = cached_on_parameters(
        owner, ("gru", key, x.shape[0]), lambda: tuple(params) + (gru.weight_ih, gru.bias_ih, gru.weight_hh, gru.bias_hh),
        build)
    return _gru_gates(torch.addmm(rows, x, w_t), h_n, h)


def _gru_gates(gi: torch.Tensor, h_n: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """nn.GRUCell's output from gi = W_i x + b_i + [W_h{r,z} h + b_h{r,z}, 0] (..., 3C), the
    hidden state's n half h_n = W_hn h + b_hn (..., C) and h (..., C)."""
    C = h.shape[-1]
    r, z = torch.sigmoid(gi[..., : 2 * C]).chunk(2, dim=-1)
    return torch.lerp(torch.tanh(torch.addcmul(gi[..., 2 * C:], r, h_n)), h, z)


class LatentHead(nn.Module):
    """MLP from tokens (..., C) to a diagonal Gaussian (mu, sigma), sigma = 2 sigmoid(x/2) + 0.1."""

    def __init__(self, dim: int, latent_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, dim), nn.ELU(), nn.Linear(dim, 2 * latent_dim))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, s = self.net(x).chunk(2, dim=-1)
        return mu, 2 * torch.sigmoid(s / 2) + 0.1


class _CrossAttention(nn.Module):
    """Pre-norm multi-head cross-attention with a residual on the query."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, num_heads)

    def forward(self, q: torch.Tensor, kv: torch.Tensor, q_pos: torch.Tensor | None = None,
                k_pos: torch.Tensor | None = None) -> torch.Tensor:
        qn, kvn = self.norm_q(q), self.norm_kv(kv)
        qq = qn if q_pos is None else qn + q_pos
        kk = kvn if k_pos is None else kvn + k_pos
        return q + self.attn(qq, kk, kvn)


class SpatialFlow(nn.Module):
    """Spatial flow prediction for all flow levels at once (levels are batched: queries and a level
    embedding are per level, the GRU / attention weights are shared, which keeps the CPU cost of
    four levels close to one). Queries Q_spat: (L, 2, Kh, C) plus a row embedding (R, C)."""

    def __init__(self, *, dim: int, num_levels: int, units_per_half: int, rows: int, num_heads: int,
                 latent_dim: int) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_levels, 2, units_per_half, 1, dim) * 0.02)
        self.row_embed = nn.Parameter(torch.randn(rows, dim) * 0.02)
        self.gru = nn.GRUCell(dim, dim)
        self.cross = _CrossAttention(dim, num_heads)
        self.latent_pred = LatentHead(dim, latent_dim)
        self.latent_obs = LatentHead(dim, latent_dim)

    def forward(self, tokens: torch.Tensor, prev_first: torch.Tensor) -> torch.Tensor:
        """tokens (B, L, 2, Kh, R, C) observed units of this frame; prev_first (B, L, 2, R, C) the
        first unit of each half in the previous frame. Returns predicted units (B, L, 2, Kh, R, C)."""
        B, L, two, Kh, R, C = tokens.shape
        prev = torch.cat([prev_first[:, :, :, None], tokens[:, :, :, :-1]], dim=3)  # f_{j-1}
        hidden = lambda: (self.queries + self.row_embed).expand(B, L, two, Kh, R, C)
        if torch.is_grad_enabled():
            q_hat = self.gru(prev.reshape(-1, C), hidden().reshape(-1, C))
        else:
            q_hat = gru_constant_hidden(self, self.gru, prev.reshape(-1, C), B, hidden, (self.queries, self.row_embed))
        q_hat = q_hat.reshape(-1, R, C)  # transition state
        f_hat = self.cross(prev.reshape(-1, R, C), q_hat)
        return f_hat.reshape(B, L, two, Kh, R, C)

    def loss(self, predicted: torch.Tensor, observed: torch.Tensor, alpha: float) -> torch.Tensor:
        mu_p, s_p = self.latent_pred(predicted)
        mu_q, s_q = self.latent_obs(observed)
        return balanced_kl(mu_q, s_q, mu_p, s_p, alpha)


class TemporalFlow(nn.Module):
    """Temporal flow prediction for all flow levels at once (batched as in `SpatialFlow`).
    Queries Q_tem^t: (L, T, U, C) plus a row embedding and unit position embeddings."""

    def __init__(self, *, dim: int, num_levels: int, num_units: int, rows: int, num_frames: int, num_heads: int,
                 latent_dim: int) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_levels, max(num_frames, 2), num_units, 1, dim) * 0.02)
        self.row_embed = nn.Parameter(torch.randn(rows, dim) * 0.02)
        self.unit_pos = nn.Parameter(torch.randn(num_levels, 1, num_units * rows, dim) * 0.02)
        self.gru = nn.GRUCell(dim, dim)
        self.cross = _CrossAttention(dim, num_heads)
        self.latent_pred = LatentHead(dim, latent_dim)
        self.latent_obs = LatentHead(dim, latent_dim)

    def step(self, prev_tokens: torch.Tensor, t: int) -> torch.Tensor:
        """Predict frame t's units from frame t-1's: prev_tokens (B, L, U, R, C) -> (B, L, U, R, C)."""
        B, L, U, R, C = prev_tokens.shape
        t = min(t, self.queries.shape[1] - 1)
        hidden = lambda: (self.queries[:, t] + self.row_embed).expand(B, L, U, R, C)
        if torch.is_grad_enabled():
            q_hat = self.gru(prev_tokens.reshape(-1, C), hidden().reshape(-1, C))
        else:
            q_hat = gru_constant_hidden(self, self.gru, prev_tokens.reshape(-1, C), (t, B), hidden,
                                        (self.queries, self.row_embed))
        q_hat = q_hat.reshape(B * L, U * R, C)
        pos = self.unit_pos.transpose(0, 1).expand(B, L, U * R, C).reshape(B * L, U * R, C)
        out = self.cross(prev_tokens.reshape(B * L, U * R, C), q_hat, pos, pos)
        return out.reshape(B, L, U, R, C)

    def loss(self, predicted: torch.Tensor, observed: torch.Tensor, alpha: float) -> torch.Tensor:
        mu_p, s_p = self.latent_pred(predicted)
        mu_q, s_q = self.latent_obs(observed)
        return balanced_kl(mu_q, s_q, mu_p, s_p, alpha)


class TokenFusion(nn.Module):
    """Fuse the spatial and temporal predictions of each unit into one correction of its
    observed features: delta = Linear(concat(f_spat, f_tem)) per row token, broadcast over the
    unit's columns and added to the observed map (F_fuse = F_obs + delta).

    The public code concatenates the broadcast maps with the observed map and applies a 3x3
    convolution; since the predictions are constant across a unit's columns, a per-token linear
    map is the same 1x1 operation at a fraction of the cost (a dense 3x3 over 3C channels at
    stride 4 alone would exceed this model's whole latency budget). Zero-initialised, so the
    fused feature starts as the observed one.
    """

    def __init__(self, dim: int, num_inputs: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim * num_inputs)
        self.proj = nn.Linear(dim * num_inputs, dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, tokens: list[torch.Tensor]) -> torch.Tensor:
        return self.proj(self.norm(torch.cat(tokens, dim=-1)))


def paired_flow_inference(spatial: SpatialFlow, temporal: TemporalFlow, tokens: torch.Tensor, prev_first: torch.Tensor,
                          prev_tokens: torch.Tensor, t: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Inference only: `spatial(tokens, prev_first)` and `temporal.step(prev_tokens, t)` at once.

    tokens (B, L, 2, Kh, R, C), prev_first (B, L, 2, R, C), prev_tokens (B, L, U, R, C) with
    U = 2 Kh. Returns (spatial (B, L, 2, Kh, R, C), temporal (B, L, U, R, C)), the same formulas.

    Why: both modules run a GRU cell and a pre-norm cross-attention on as many tokens (U R per
    level) of the same width, so their matrix products and element-wise steps can share one
    batched call each (the two weight sets stacked, cached until a parameter changes), and the
    temporal flow's position embeddings fold into per-token projection biases
    (W (x + pos) + b = W x + (W pos + b)). Only the attention itself (spatial: within each
    unit's R rows; temporal: across all units) runs per module. At this model's size every
    step is a few microseconds of arithmetic behind a fixed per-call overhead, so the flow's
    cost is the number of calls (`egoflow bench` measures the model).
    """
    B, L, two, Kh, R, C = tokens.shape
    S = B * L * two * Kh * R
    if prev_tokens.shape != (B, L, two * Kh, R, C) or temporal.unit_pos.shape[2] != two * Kh * R:
        raise ValueError(f"temporal tokens {tuple(prev_tokens.shape)} do not match the spatial ones {tuple(tokens.shape)}")
    t = min(t, temporal.queries.shape[1] - 1)
    s_in = torch.cat([prev_first[:, :, :, None], tokens[:, :, :, :-1]], dim=3)  # f_{j-1}
    x = torch.stack([s_in.reshape(S, C), prev_tokens.reshape(S, C)])  # (2, S, C)
    grus = (spatial.gru, temporal.gru)
    crosses = (spatial.cross, temporal.cross)

    def build():
        hid = torch.stack([(spatial.queries + spatial.row_embed).expand(B, L, two, Kh, R, C).reshape(S, C),
                           (temporal.queries[:, t] + temporal.row_embed).expand(B, L, two * Kh, R, C).reshape(S, C)])
        gh = torch.stack([F.linear(h, g.weight_hh, g.bias_hh) for h, g in zip(hid, grus)])  # (2, S, 3C)
        rows = torch.stack([g.bias_ih for g in grus])[:, None] + torch.cat([gh[..., : 2 * C], torch.zeros_like(hid)], -1)
        w_ih = torch.stack([g.weight_ih.t() for g in grus]).contiguous()  # (2, C, 3C)
        pos = temporal.unit_pos.transpose(0, 1).expand(B, L, two * Kh * R, C).reshape(S, C)
        norms = [(c.norm_q, c.norm_kv) for c in crosses]
        gamma_q = torch.stack([nq.weight for nq, _ in norms])[:, None]
        beta_q = torch.stack([nq.bias for nq, _ in norms])[:, None]
        gamma_kv = torch.stack([nkv.weight for _, nkv in norms])[:, None]
        beta_kv = torch.stack([nkv.bias for _, nkv in norms])[:, None]
        att = [c.attn for c in crosses]
        w_q = torch.stack([a.q.weight.t() for a in att]).contiguous()  # (2, C, C)
        b_q = torch.stack([att[0].q.bias.expand(S, C), att[1].q.bias + F.linear(pos, att[1].q.weight)])
        w_kv = torch.stack([torch.cat([a.k.weight, a.v.weight]).t() for a in att]).contiguous()  # (2, C, 2C)
        b_kv = torch.stack([torch.cat([att[0].k.bias, att[0].v.bias]).expand(S, 2 * C),
                            torch.cat([att[1].k.bias + F.linear(pos, att[1].k.weight), att[1].v.bias.expand(S, C)], -1)])
        w_out = torch.stack([a.out.weight.t() for a in att]).contiguous()
        b_out = torch.stack([a.out.bias for a in att])[:, None]
        return (rows.contiguous(), gh[..., 2 * C:].contiguous(), hid, w_ih, gamma_q, beta_q, gamma_kv, beta_kv,
                w_q, b_q, w_kv, b_kv, w_out, b_out)

    params = lambda: tuple(p for mod in (spatial, temporal) for p in (mod.queries, mod.row_embed)) + (temporal.unit_pos,) + tuple(
        p for mod in (*grus, *crosses) for p in mod.parameters())
    (rows, h_n, hid, w_ih, gamma_q, beta_q, gamma_kv, beta_kv, w_q, b_q, w_kv, b_kv, w_out, b_out) = cached_on_parameters(
        spatial, ("paired", id(temporal), t, B, L, Kh, R), params, build)
    # GRU cells (nn.GRUCell's formula, the hidden half precomputed: see gru_constant_hidden).
    q_hat = _gru_gates(torch.baddbmm(rows, x, w_ih), h_n, hid)  # transition states (2, S, C)
    # Pre-norm cross-attention, q = the GRU input, kv = the transition state.
    eps = spatial.cross.norm_q.eps
    qn = torch.addcmul(beta_q, F.layer_norm(x, (C,), eps=eps), gamma_q)
    kvn = torch.addcmul(beta_kv, F.layer_norm(q_hat, (C,), eps=eps), gamma_kv)
    q = torch.baddbmm(b_q, qn, w_q)
    k, v = torch.baddbmm(b_kv, kvn, w_kv).chunk(2, dim=-1)
    a_s = attention(q[0].reshape(-1, R, C), k[0].reshape(-1, R, C), v[0].reshape(-1, R, C), spatial.cross.attn.heads)
    a_t = attention(q[1].reshape(B * L, -1, C), k[1].reshape(B * L, -1, C), v[1].reshape(B * L, -1, C),
                    temporal.cross.attn.heads)
    out = torch.baddbmm(torch.add(x, b_out), torch.stack([a_s.reshape(S, C), a_t.reshape(S, C)]), w_out)
    return out[0].reshape(tokens.shape), out[1].reshape(B, L, two * Kh, R, C)
