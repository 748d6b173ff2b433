"""Shapes of every module, partition round trips, KL against its closed form, ablation flags."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from perception.backbone import Backbone
from perception.config import PerceptionConfig, baseline_config
from perception.flow import LatentHead, SpatialFlow, TemporalFlow, TokenFusion, balanced_kl, gaussian_kl
from perception.heads import MotionHead, ObjectFlowEnhancement, decode_boxes, encode_boxes
from perception.model import FlowADModel
from perception.partition import (LocalAggregation, extract_units, partition_geometry, scatter_tokens,
                                  scatter_units, unit_row_tokens, units_from_ring_order, units_to_ring_order)


def test_backbone_levels():
    feats = Backbone(channels=(16, 24, 48, 64, 96), embed_dim=32)(torch.rand(2, 3, 64, 128))
    assert [tuple(f.shape) for f in feats] == [(2, 32, 16, 32), (2, 32, 8, 16), (2, 32, 4, 8), (2, 32, 2, 4)]


def test_backbone_inference_folds_batch_norm_and_keeps_any_input_layout():
    # With grad off in eval mode the conv + batch-norm pairs run as folded convs (cached until a
    # weight or running statistic changes); the normalisation runs in contiguous NCHW whatever
    # the caller's layout. Same features as the plain eval path, for both layouts.
    torch.manual_seed(0)
    net = Backbone(channels=(16, 24, 48, 64, 96), embed_dim=32).eval()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0.0, 0.3)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0.0, 0.1)
        net.stem[1].running_var[::4] = 1e-4  # near eps (1e-5): a fold without eps would show
        net.stem[1].weight[::4] = 0.01
    hwc = (torch.rand(2, 64, 128, 3) * 255).round() / 255
    channels_last = hwc.permute(0, 3, 1, 2)  # what inference passes (a permuted HWC image)
    assert channels_last.is_contiguous(memory_format=torch.channels_last) and not channels_last.is_contiguous()

    def plain():  # grad on: the unfolded modules
        return [f.detach() for f in net(channels_last.contiguous())]

    def assert_folded_equals(reference):
        for images in (channels_last, channels_last.contiguous()):
            with torch.no_grad():
                folded = net(images)
            for a, b in zip(folded, reference):
                assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)
        return folded

    folded = assert_folded_equals(plain())
    assert "folded_conv_bn" in net.stem.__dict__["_parameter_cache"]  # the fast path ran
    assert all("folded_conv_bn" in stage.__dict__["_parameter_cache"] for stage in net.stages)
    with torch.no_grad():
        net.stem[1].running_var.mul_(4.0)  # in place, as load_state_dict does
    changed = assert_folded_equals(plain())
    assert not torch.allclose(changed[0], folded[0], atol=1e-3)
    # A train-mode forward moves the running statistics without bumping their versions.
    net.train()
    with torch.no_grad():
        net(channels_last)
    net.eval()
    assert_folded_equals(plain())
    net.stages[0].bn.running_mean = torch.full_like(net.stages[0].bn.running_mean, 0.5)  # reassigned
    assert_folded_equals(plain())
    # A batch norm back in train mode inside an eval-mode model uses batch statistics: no fold.
    net.stem[1].train()
    with torch.no_grad():
        batch_stats = net(channels_last)
    assert torch.allclose(batch_stats[0], net(channels_last)[0].detach(), atol=1e-5)
    assert not torch.allclose(batch_stats[0], changed[0], atol=1e-3)


@pytest.mark.parametrize("boundary", [0, 16, 100, 191])
def test_partition_identity_sizes_round_trip(boundary):
    ring = torch.randn(2, 5, 4, 192)
    geom = partition_geometry(torch.tensor([boundary, 7]), torch.tensor([8, 8]), torch.tensor([8, 8]),
                              ring_width=192, units_per_half=12, base_size=8)
    units = extract_units(ring, geom)
    assert units.shape == (2, 5, 4, 2, 12, 8)
    assert (geom.col_unit >= 0).all()
    assert torch.allclose(scatter_units(units, geom, torch.zeros_like(ring)), ring)
    # the first right unit starts at the boundary; the first left unit ends there
    assert torch.allclose(units[0, :, :, 1, 0, 0], ring[0, :, :, boundary])
    assert torch.allclose(units[0, :, :, 0, 0, -1], ring[0, :, :, (boundary - 1) % 192])


def test_partition_dynamic_sizes_cover_and_order():
    geom = partition_geometry(torch.tensor([16]), torch.tensor([10]), torch.tensor([6]),
                              ring_width=192, units_per_half=12, base_size=8)
    # quadratic sizes cover more than the ring: every column belongs to some unit
    assert (geom.col_unit >= 0).all()
    # right half: columns 16..21 are unit 12 (first right unit), 22..27 unit 13
    assert geom.col_unit[0, 16:22].tolist() == [12] * 6 and geom.col_unit[0, 22:28].tolist() == [13] * 6
    # left half: columns 6..15 are unit 0 (first left unit)
    assert geom.col_unit[0, 6:16].tolist() == [0] * 10
    # linear sizes that undershoot the ring leave the far columns uncovered
    g2 = partition_geometry(torch.tensor([0]), torch.tensor([5]), torch.tensor([5]),
                            ring_width=192, units_per_half=12, base_size=8)
    assert (g2.col_unit < 0).sum() == 192 - 120


def test_ring_order_round_trip_and_aggregation_identity_init():
    units = torch.randn(2, 8, 4, 2, 12, 2)
    seq = units_to_ring_order(units)
    assert seq.shape == (2, 8, 4, 24, 2)
    assert torch.equal(units_from_ring_order(seq), units)
    for attn in (False, True):
        agg = LocalAggregation(dim=8, unit_size=2, agg_range=3, attention=attn, num_heads=2)
        out = agg(units)
        assert out.shape == units.shape
        if not attn:  # the 3P -> P map starts as "take the centre unit"
            assert torch.allclose(out, units, atol=1e-6)
    for rng in (1, 5, 7):
        assert LocalAggregation(dim=8, unit_size=2, agg_range=rng, attention=True, num_heads=2)(units).shape == units.shape


def test_row_tokens_and_scatter_tokens_shapes():
    ring = torch.randn(1, 8, 16, 192)
    geom = partition_geometry(torch.tensor([16]), torch.tensor([8]), torch.tensor([8]),
                              ring_width=192, units_per_half=12, base_size=8)
    tok = unit_row_tokens(extract_units(ring, geom), 2)
    assert tok.shape == (1, 2, 12, 2, 8)
    # token = mean of its unit's top 8 rows and 8 columns
    assert torch.allclose(tok[0, 1, 0, 0], ring[0, :, :8, 16:24].mean(dim=(1, 2)), atol=1e-5)
    back = scatter_tokens(tok, geom, 16)
    assert back.shape == (1, 8, 16, 192)
    assert torch.allclose(back[0, :, 3, 20], tok[0, 1, 0, 0])


def test_flow_module_shapes():
    B, L, Kh, R, C = 2, 4, 12, 2, 16
    tok = torch.randn(B, L, 2, Kh, R, C)
    sp = SpatialFlow(dim=C, num_levels=L, units_per_half=Kh, rows=R, num_heads=4, latent_dim=8)
    out = sp(tok, tok[:, :, :, 0])
    assert out.shape == tok.shape
    assert sp.loss(out, tok, 0.75).ndim == 0
    tf = TemporalFlow(dim=C, num_levels=L, num_units=2 * Kh, rows=R, num_frames=3, num_heads=4, latent_dim=8)
    prev = tok.reshape(B, L, 2 * Kh, R, C)
    assert tf.step(prev, 2).shape == prev.shape
    assert TokenFusion(C, 2)([out, out]).shape == tok.shape
    mu, sigma = LatentHead(C, 8)(tok)
    assert mu.shape == (B, L, 2, Kh, R, 8) and (sigma > 0.1).all() and (sigma < 2.1).all()


def test_gaussian_kl_closed_form():
    mq, sq, mp, sp = torch.tensor([0.3]), torch.tensor([0.5]), torch.tensor([-0.2]), torch.tensor([1.5])
    expect = torch.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5
    assert torch.allclose(gaussian_kl(mq, sq, mp, sp), expect)
    # hand value: ln 3 + (0.25 + 0.25) / 4.5 - 0.5
    assert float(gaussian_kl(mq, sq, mp, sp)) == pytest.approx(1.0986123 + 0.5 / 4.5 - 0.5, rel=1e-6)
    assert float(gaussian_kl(mq, sq, mq, sq)) == pytest.approx(0.0, abs=1e-7)


def test_balanced_kl_value_and_gradient_split():
    torch.manual_seed(0)
    mq = torch.randn(5, 4, requires_grad=True)
    mp = torch.randn(5, 4, requires_grad=True)
    sq = torch.full((5, 4), 0.7)
    sp = torch.full((5, 4), 1.3)
    loss = balanced_kl(mq, sq, mp, sp, alpha=0.75)
    closed = (torch.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5).sum(-1).mean()
    assert torch.allclose(loss, closed)  # value = KL(q || p), summed over latent dims
    loss.backward()
    g_full = (mq - mp).detach() / sp**2 / 5
    assert torch.allclose(mp.grad, -0.75 * g_full, atol=1e-6)  # prior gets alpha of the gradient
    assert torch.allclose(mq.grad, 0.25 * g_full, atol=1e-6)  # posterior gets 1 - alpha


def test_box_code_round_trip():
    boxes = torch.tensor([[1.0, -2.0, 0.75, 5.0, 2.0, 1.5, 0.3, 20.0, -1.0]])
    assert torch.allclose(decode_boxes(encode_boxes(boxes)), boxes, atol=1e-5)


def test_object_enhancement_masks_uncovered_queries():
    enh = ObjectFlowEnhancement(16, 4)
    torch.nn.init.normal_(enh.out.weight)
    q = torch.randn(1, 3, 16)
    tokens = torch.randn(1, 10, 16)
    covered = torch.zeros(1, 3, 10, dtype=torch.bool)
    covered[0, 0, 2] = True
    out = enh(q, tokens, covered)
    assert torch.allclose(out[0, 1:], q[0, 1:]) and not torch.allclose(out[0, 0], q[0, 0])


def test_object_enhancement_equals_masked_softmax_attention():
    # The -1e9 logit bias is exactly the -inf mask of plain masked attention for covered queries.
    torch.manual_seed(0)
    enh = ObjectFlowEnhancement(16, 4)
    torch.nn.init.normal_(enh.out.weight)
    q, tokens = torch.randn(2, 5, 16), torch.randn(2, 7, 16)
    covered = torch.rand(2, 5, 7) > 0.6
    covered[0, 1] = False  # a query that covers nothing
    out = enh(q, tokens, covered)
    qh = enh.q(enh.norm(q)).reshape(2, 5, 4, 4).transpose(1, 2)
    k, v = enh.kv(tokens).reshape(2, 7, 2, 4, 4).permute(2, 0, 3, 1, 4)
    logits = (qh @ k.transpose(-1, -2) / 2.0).masked_fill(~covered[:, None], float("-inf"))
    attn = torch.nan_to_num(torch.softmax(logits, -1))
    ref = (attn @ v).transpose(1, 2).reshape(2, 5, 16) * covered.any(-1, keepdim=True)
    assert torch.allclose(out, q + enh.out(ref), atol=1e-6)
    assert torch.allclose(out[0, 1], q[0, 1] + enh.out.bias)
    # Inference (no grad) takes the fused kernel: the same values, the empty query unchanged too.
    with torch.no_grad():
        fast = enh(q, tokens, covered)
    assert torch.allclose(fast, out, atol=1e-6)
    assert torch.allclose(fast[0, 1], q[0, 1] + enh.out.bias)


def test_gru_with_constant_hidden_equals_grucell_and_follows_parameter_changes():
    from perception.flow import gru_constant_hidden

    torch.manual_seed(0)
    gru, owner = torch.nn.GRUCell(8, 8), torch.nn.Module()
    h = torch.nn.Parameter(torch.randn(1, 8))
    x = torch.randn(5, 8)
    with torch.no_grad():
        got = gru_constant_hidden(owner, gru, x, "k", lambda: h.expand(5, 8), (h,))
        assert torch.allclose(got, gru(x, h.expand(5, 8)), atol=1e-6)
        h.add_(1.0)  # the cached hidden half must not go stale
        got = gru_constant_hidden(owner, gru, x, "k", lambda: h.expand(5, 8), (h,))
        assert torch.allclose(got, gru(x, h.expand(5, 8)), atol=1e-6)


@pytest.mark.parametrize("batch", [1, 2])
def test_paired_flow_inference_equals_the_two_modules_and_follows_parameter_changes(batch):
    from perception.flow import paired_flow_inference

    torch.manual_seed(0)
    L, Kh, R, C, T = 2, 3, 2, 16, 3
    spatial = SpatialFlow(dim=C, num_levels=L, units_per_half=Kh, rows=R, num_heads=4, latent_dim=4)
    temporal = TemporalFlow(dim=C, num_levels=L, num_units=2 * Kh, rows=R, num_frames=T, num_heads=4, latent_dim=4)
    with torch.no_grad():
        for p in [*spatial.parameters(), *temporal.parameters()]:
            p.normal_(0.0, 0.3)  # non-trivial embeddings, norms and biases everywhere
    tokens, prev_tokens = torch.randn(batch, L, 2, Kh, R, C), torch.randn(batch, L, 2 * Kh, R, C)
    prev_first = torch.randn(batch, L, 2, R, C)
    with torch.no_grad():
        for t in (1, 2, 5):  # 5: past the last query set, as TemporalFlow.step clamps it
            s_new, t_new = paired_flow_inference(spatial, temporal, tokens, prev_first, prev_tokens, t)
            with torch.enable_grad():
                s_ref, t_ref = spatial(tokens, prev_first), temporal.step(prev_tokens, t)
            assert torch.allclose(s_new, s_ref, atol=1e-5) and torch.allclose(t_new, t_ref, atol=1e-5), t
        temporal.unit_pos.add_(0.5)  # the cached stacked weights and folded biases must not go stale
        spatial.cross.attn.q.weight.mul_(-1.0)
        s_new, t_new = paired_flow_inference(spatial, temporal, tokens, prev_first, prev_tokens, 2)
    s_ref, t_ref = spatial(tokens, prev_first), temporal.step(prev_tokens, 2)
    assert torch.allclose(s_new, s_ref, atol=1e-5) and torch.allclose(t_new, t_ref, atol=1e-5)


@pytest.mark.parametrize("attention, unit_size, units_per_half, agg_range",
                         [(True, 1, 12, 3), (False, 8, 12, 3), (True, 2, 6, 5), (False, 4, 6, 1), (True, 4, 2, 3)])
def test_aggregation_inference_path_equals_the_training_path(attention, unit_size, units_per_half, agg_range):
    torch.manual_seed(0)
    agg = LocalAggregation(dim=16, unit_size=unit_size, agg_range=agg_range, attention=attention, num_heads=4)
    with torch.no_grad():
        for p in agg.parameters():
            p.add_(torch.randn_like(p) * 0.3)  # off the identity initialisation
    units = torch.randn(2, 16, 3, 2, units_per_half, unit_size)
    plain = agg(units)
    with torch.no_grad():
        fast = agg(units)
    assert fast.shape == plain.shape
    assert torch.allclose(fast, plain.detach(), atol=1e-5)
    # The folded constants (position-embedding biases, the reduced output bias) are cached:
    # in-place parameter updates must reach the next inference call.
    with torch.no_grad():
        for p in agg.parameters():
            p.mul_(-0.7)
        fast = agg(units)
    assert torch.allclose(fast, agg(units).detach(), atol=1e-5)


def test_aggregation_inference_path_keeps_the_parameters_dtype():
    # The folded logit scale must not drag a float64 model down to float32 (2 heads of 8
    # channels: 1/sqrt(8) is inexact in float32) nor turn a bfloat16 one into a dtype clash.
    torch.manual_seed(0)
    agg = LocalAggregation(dim=16, unit_size=1, agg_range=3, attention=True, num_heads=2).double()
    with torch.no_grad():
        for p in agg.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    units = torch.randn(1, 16, 2, 2, 4, 1, dtype=torch.float64)
    plain = agg(units)
    with torch.no_grad():
        fast = agg(units)
    assert fast.dtype == torch.float64 and torch.allclose(fast, plain.detach(), atol=1e-12, rtol=0)
    with torch.no_grad():
        low = agg.bfloat16()(units.bfloat16())
    assert low.dtype == torch.bfloat16 and torch.isfinite(low).all()


def test_anchor_x_power_packs_the_rows_near_the_ego():
    cfg = PerceptionConfig()
    even = FlowADModel(cfg).init_boxes.detach()[:49, 0].reshape(7, 7)[:, 0]
    assert torch.allclose(even, torch.tensor([-45.0, -30, -15, 0, 15, 30, 45]), atol=1e-4)
    packed = FlowADModel(cfg.replace(model=dataclasses.replace(cfg.model, anchor_x_power=1.5)))
    x = packed.init_boxes.detach()[:49, 0].reshape(7, 7)[:, 0]
    # u = k / 3: 45 * (1/3)^1.5 = 8.66 m, 45 * (2/3)^1.5 = 24.49 m; the outer rows stay at +-45 m.
    assert torch.allclose(x, torch.tensor([-45.0, -24.495, -8.660, 0, 8.660, 24.495, 45]), atol=1e-3)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="model.anchor_x_power"):
            cfg.replace(model=dataclasses.replace(cfg.model, anchor_x_power=bad)).validate()


def test_staggered_anchor_rows_sit_between_the_lanes():
    cfg = PerceptionConfig()
    plain = FlowADModel(cfg).init_boxes.detach()[:49, :2].reshape(7, 7, 2)
    assert torch.allclose(plain[:, :, 1], torch.linspace(-12, 12, 7).expand(7, 7), atol=1e-5)  # lane centres
    spacing, origin = FlowADModel(cfg).anchor_columns()  # what the open-loop diagnostic assumes
    assert torch.allclose(plain[0, :, 1], origin + spacing * torch.arange(7.0), atol=1e-5)
    stag = FlowADModel(cfg.replace(model=dataclasses.replace(cfg.model, anchor_stagger=True)))
    y = stag.init_boxes.detach()[:49, 1].reshape(7, 7)
    assert torch.allclose(y[0::2], plain[0::2, :, 1])
    # Odd rows: half a column (2 m) to the left; every lateral offset within +-12 m is now within
    # 1 m of some anchor column.
    assert torch.allclose(y[1], torch.tensor([-14.0, -10, -6, -2, 2, 6, 10]), atol=1e-5)
    cols = torch.cat([y[0], y[1]])
    grid = torch.linspace(-12, 12, 97)
    assert float((grid[:, None] - cols[None]).abs().min(1).values.max()) <= 1.0 + 1e-5


def test_broadcast_attention_equals_the_matrix_product_path(monkeypatch):
    import perception.partition as part

    torch.manual_seed(0)
    q, k, v = torch.randn(5, 3, 16), torch.randn(5, 4, 16), torch.randn(5, 4, 16)
    fast = part.attention(q, k, v, 4)  # 4 keys: the broadcast path
    monkeypatch.setattr(part, "BROADCAST_MAX_KEYS", 0)
    assert torch.allclose(fast, part.attention(q, k, v, 4), atol=1e-6)


@pytest.mark.parametrize("keys", [3, 12])  # the broadcast and the matrix-product path
def test_attention_with_middle_dims_equals_attention_per_slice(keys):
    import perception.partition as part

    torch.manual_seed(0)
    q, k, v = torch.randn(2, keys, 5, 16), torch.randn(2, keys, 5, 16), torch.randn(2, keys, 5, 16)
    both = part.attention(q, k, v, 4)  # (S, L, M, D): over dim 1 for every middle index
    for j in range(5):
        assert torch.allclose(both[:, :, j], part.attention(q[:, :, j], k[:, :, j], v[:, :, j], 4), atol=1e-6)
    assert torch.allclose(part.attention(q * 0.5, k, v, 4, q_scaled=True), both, atol=1e-6)  # 1/sqrt(4)


def test_inference_fast_paths_equal_the_training_paths(small_config, batch_factory):
    # With grad off the model takes its inference paths (cached GRU hidden half, folded
    # enhancement keys/values, memoised single-frame geometry, the spatial and temporal flow in
    # shared batched calls, the gathered aggregation windows); they must give the outputs of
    # the plain paths it takes with grad on. Random weights everywhere (the zero-initialised
    # output layers would hide the enhancement and fusion).
    torch.manual_seed(0)
    model = FlowADModel(small_config).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name != "init_boxes":
                p.normal_(0.0, 0.05)
    batch = {k: v[:1] for k, v in batch_factory().items()}
    plain = model(batch)
    with torch.no_grad():
        fast = model(batch)
    for key in ("logits", "boxes", "motion", "mode_logits"):
        assert torch.allclose(fast[key], plain[key].detach(), atol=1e-4, rtol=1e-4), key
    assert not torch.allclose(plain["logits"][0], plain["logits"][-1])  # the layers did something


def test_motion_head_shapes():
    traj, logits = MotionHead(dim=16, modes=6, steps=30)(torch.randn(2, 5, 16), torch.zeros(2, 5, 10))
    assert traj.shape == (2, 5, 6, 30, 2) and logits.shape == (2, 5, 6)


def _ablations():
    base = baseline_config()
    flags = ["start_point", "multi_level", "aggregation", "size_adjustment", "spatial", "temporal",
             "prediction_losses", "object_enhancement"]
    yield "full", PerceptionConfig()
    yield "baseline", base
    for f in flags:  # each module on its own over the baseline (those that need flow units get spatial)
        kw = {f: True}
        if f in ("start_point", "size_adjustment", "prediction_losses", "object_enhancement", "multi_level"):
            kw["spatial"] = True
        yield f, base.replace(flow=dataclasses.replace(base.flow, **kw))


@pytest.mark.parametrize("name,cfg", list(_ablations()), ids=lambda x: x if isinstance(x, str) else "")
def test_model_shapes_for_every_ablation(name, cfg, batch):
    m = dataclasses.replace(cfg.model, num_queries=8, anchor_grid=(4, 2), num_decoder_layers=1)
    model = FlowADModel(cfg.replace(model=m)).train()
    out = model(batch)
    L, B, M = 1, 2, 8
    assert out["logits"].shape == (L, B, M) and out["boxes"].shape == (L, B, M, 10)
    assert out["motion"].shape == (B, M, 6, 30, 2) and out["mode_logits"].shape == (B, M, 6)
    losses = model.loss(out, batch)
    assert torch.isfinite(losses["total"])
    has_kl = any(k.endswith("_kl") for k in losses)
    assert has_kl == (cfg.flow.prediction_losses and cfg.flow.any_prediction)
    losses["total"].backward()
    if name == "baseline":
        assert model.flow_levels == ()


def test_anchor_jitter_moves_the_anchors_in_training_only_and_follows_the_seed(small_config, batch):
    jittered = small_config.replace(train=dataclasses.replace(small_config.train, anchor_jitter_m=(3.0, 2.0)))
    torch.manual_seed(0)
    plain_model = FlowADModel(small_config)
    model = FlowADModel(jittered)
    model.load_state_dict(plain_model.state_dict())

    def first_layer_boxes(m, seed):
        torch.manual_seed(seed)
        return m(batch)["boxes"][0].detach()

    model.train(), plain_model.train()
    a, b, c = first_layer_boxes(model, 1), first_layer_boxes(model, 1), first_layer_boxes(model, 2)
    assert torch.equal(a, b) and not torch.allclose(a, c)  # seeded, and it does move them
    # The zero-initialised regression leaves the first layer's boxes at the (jittered) anchors.
    moved = a[..., :2] - first_layer_boxes(plain_model, 1)[..., :2]
    assert moved.abs().amax() > 0.5
    assert (moved[..., 0].abs() <= 3.0 + 1e-5).all() and (moved[..., 1].abs() <= 2.0 + 1e-5).all()
    model.eval(), plain_model.eval()
    with torch.no_grad():
        assert torch.equal(first_layer_boxes(model, 1), first_layer_boxes(plain_model, 2))  # none at inference


@pytest.mark.parametrize("bad", [(-1.0, 0.0), (float("nan"), 1.0), (1.0,)])
def test_anchor_jitter_rejects_bad_values(bad):
    from perception.config import ConfigError

    cfg = PerceptionConfig()
    with pytest.raises(ConfigError, match="train.anchor_jitter_m"):
        dataclasses.replace(cfg.train, anchor_jitter_m=bad).validate()


def test_covered_units_match_a_per_point_lookup():
    from perception.heads import covered_units
    from perception.partition import column_unit_lookup

    torch.manual_seed(0)
    B, M, P, N, w, U, width = 2, 5, 4, 6, 4, 6, 128
    col_unit = torch.randint(-1, U, (B, N * w))
    uv = torch.rand(B, M * P, 2) * torch.tensor([width, 64.0])
    cam = torch.randint(0, N, (B, M * P))
    valid = torch.rand(B, M * P) > 0.3
    got = covered_units(uv, cam, valid, {3: column_unit_lookup(col_unit, U)}, image_width=width, num_cameras=N,
                        num_queries=M, num_units=U)
    want = torch.zeros(B, M, U, dtype=torch.bool)
    for b in range(B):
        for i in range(M * P):
            unit = int(col_unit[b, int(cam[b, i]) * w + int(uv[b, i, 0] * w // width)])
            if valid[b, i] and unit >= 0:
                want[b, i // P, unit] = True
    assert torch.equal(got, want) and want.any() and not want.all()


def test_fused_projection_cache_follows_in_place_updates_and_replaced_parameters():
    from perception.partition import MultiHeadAttention, attention

    torch.manual_seed(0)
    attn = MultiHeadAttention(16, 4)
    x = torch.randn(3, 5, 16)

    def reference():
        return attn.out(attention(attn.q(x), attn.k(x), attn.v(x), 4))

    with torch.no_grad():
        assert torch.allclose(attn(x, x, x), reference(), atol=1e-6)  # fused q/k path, now cached
        attn.k.weight.mul_(2.0)  # in place (an optimiser step, load_state_dict)
        assert torch.allclose(attn(x, x, x), reference(), atol=1e-6)
        attn.q.weight = torch.nn.Parameter(torch.randn(16, 16))  # a new parameter object
        assert torch.allclose(attn(x, x, x), reference(), atol=1e-6)
        attn.k = torch.nn.Linear(16, 16)  # a new module
        assert torch.allclose(attn(x, x, x), reference(), atol=1e-6)


def test_per_frame_sampling_sums_to_the_summed_sampling():
    # "concat" frame fusion reads the same samples as "sum", split by frame: their sum over the
    # frames is the summed sampling, and each frame's part reads only that frame's rows.
    from perception.heads import sample_features

    torch.manual_seed(0)
    B, T, M, P, L, N, C = 2, 3, 4, 5, 2, 6, 8
    level_hw = torch.tensor([[8, 16], [4, 8]])
    sizes = [B * N * int(h) * int(w) for h, w in level_hw]
    per_frame_rows = sum(sizes)
    offsets = torch.tensor([[t * per_frame_rows, t * per_frame_rows + sizes[0]] for t in range(T)])
    flat = torch.randn(T * per_frame_rows, C)
    uv = torch.rand(B, T, M, P, 2) * torch.tensor([128.0, 64.0])
    cam = torch.randint(0, N, (B, T, M, P))
    w = torch.rand(B, T, M, P, L)
    kw = dict(num_cameras=N, image_size=(64, 128))
    summed = sample_features(flat, offsets, level_hw, uv, cam, w, **kw)
    split = sample_features(flat, offsets, level_hw, uv, cam, w, per_frame=True, **kw)
    assert summed.shape == (B, M, C) and split.shape == (B, M, T, C)
    assert torch.allclose(split.sum(2), summed, atol=1e-5)
    only_last = w.clone()
    only_last[:, :-1] = 0
    part = sample_features(flat, offsets, level_hw, uv, cam, only_last, per_frame=True, **kw)
    assert torch.count_nonzero(part[:, :, :-1]) == 0 and torch.allclose(part[:, :, -1], split[:, :, -1], atol=1e-5)


@pytest.mark.parametrize("per_frame", [False, True])
def test_sampling_inference_path_equals_the_training_path(per_frame):
    # Grad off: one embedding_bag (gather and weighted sum in one pass); grad on: the gather and
    # batched matrix product the model trains with. Points beyond the image edges included
    # (border padding clamps their corners into the level).
    from perception.heads import sample_features

    torch.manual_seed(1)
    B, T, M, P, L, N, C = 2, 3, 5, 4, 3, 6, 8
    level_hw = torch.tensor([[8, 16], [4, 8], [2, 4]])
    sizes = [B * N * int(h) * int(w) for h, w in level_hw]
    per_frame_rows = sum(sizes)
    offsets = torch.tensor([[t * per_frame_rows + sum(sizes[:lvl]) for lvl in range(L)] for t in range(T)])
    flat = torch.randn(T * per_frame_rows, C, requires_grad=True)
    uv = (torch.rand(B, T, M, P, 2) * 1.4 - 0.2) * torch.tensor([128.0, 64.0])
    cam = torch.randint(0, N, (B, T, M, P))
    w = torch.rand(B, T, M, P, L)
    kw = dict(num_cameras=N, image_size=(64, 128), per_frame=per_frame)
    trained = sample_features(flat, offsets, level_hw, uv, cam, w, **kw)
    assert trained.requires_grad
    with torch.no_grad():
        inferred = sample_features(flat, offsets, level_hw, uv, cam, w, **kw)
    assert inferred.shape == trained.shape
    assert torch.allclose(inferred, trained.detach(), atol=1e-5, rtol=1e-5)


def test_sampling_equals_bilinear_grid_sample_with_border_padding():
    # sample_features against torch's own bilinear sampling (align_corners=False, border
    # padding) of each frame's and level's map at each point's camera, weighted and summed.
    import torch.nn.functional as F

    from perception.heads import sample_features

    torch.manual_seed(2)
    B, T, M, P, N, C = 2, 2, 3, 4, 6, 5
    level_hw = torch.tensor([[8, 16], [4, 8], [2, 4]])
    L = level_hw.shape[0]
    sizes = [B * N * int(h) * int(w) for h, w in level_hw]
    per_frame_rows = sum(sizes)
    offsets = torch.tensor([[t * per_frame_rows + sum(sizes[:lvl]) for lvl in range(L)] for t in range(T)])
    flat = torch.randn(T * per_frame_rows, C)
    H, W = 64, 128
    uv = (torch.rand(B, T, M, P, 2) * 1.4 - 0.2) * torch.tensor([float(W), float(H)])
    cam = torch.randint(0, N, (B, T, M, P))
    w = torch.rand(B, T, M, P, L)
    expected = torch.zeros(B, M, C)
    for t in range(T):
        for lvl, (h, wl) in enumerate(level_hw.tolist()):
            start = int(offsets[t, lvl])
            maps = flat[start:start + B * N * h * wl].reshape(B * N, h, wl, C).permute(0, 3, 1, 2)
            which = (torch.arange(B).view(B, 1, 1) * N + cam[:, t]).reshape(-1)  # (B M P,)
            grid = (uv[:, t] / torch.tensor([float(W), float(H)]) * 2 - 1).reshape(-1, 1, 1, 2)
            sampled = F.grid_sample(maps[which], grid, mode="bilinear", padding_mode="border", align_corners=False)
            sampled = sampled.reshape(B, M, P, C)
            expected += (sampled * w[:, t, :, :, lvl, None]).sum(2)
    kw = dict(num_cameras=N, image_size=(H, W))
    with torch.no_grad():
        inferred = sample_features(flat, offsets, level_hw, uv, cam, w, **kw)
    trained = sample_features(flat.requires_grad_(), offsets, level_hw, uv, cam, w, **kw)
    assert torch.allclose(inferred, expected, atol=1e-5)
    assert torch.allclose(trained.detach(), expected, atol=1e-5)


def test_concat_frame_fusion_trains_and_keeps_the_sum_models_parameters(small_config, batch):
    cfg = small_config.replace(model=dataclasses.replace(small_config.model, frame_fusion="concat"))
    model = FlowADModel(cfg).train()
    out = model(batch)
    assert out["boxes"].shape == (cfg.model.num_decoder_layers, 2, cfg.model.num_queries, 10)
    model.loss(out, batch)["total"].backward()
    mix = model.layers[0].frame_mix
    assert mix.in_features == cfg.model.num_frames * cfg.model.embed_dim and mix.weight.grad is not None
    # "sum" (the default) has no frame_mix: checkpoints from before the switch load unchanged.
    summed = {k for k in FlowADModel(small_config).state_dict()}
    assert {k for k in model.state_dict() if "frame_mix" not in k} == summed


def test_side_anchor_columns_cover_the_crossing_traffic_ahead():
    cfg = PerceptionConfig()
    plain = FlowADModel(cfg).init_boxes.detach()
    side_cfg = cfg.replace(model=dataclasses.replace(cfg.model, side_anchor_columns=2, num_queries=70))
    side = FlowADModel(side_cfg).init_boxes.detach()
    assert side.shape == (70, 10)
    assert torch.equal(side[:49], plain[:49])  # the lane grid is unchanged, moving at anchor_speed_mps
    extra = side[49:65]
    # Rows x = 0, 15, 30, 45 (the forward half of the 7 rows) x columns 12 + k * (45 - 12) / 2
    # for k = 1, 2 on either side: +-28.5 and +-45 m; standing, since a crossing car may drive
    # any way.
    pairs = {(round(float(x), 3) + 0.0, round(float(y), 3)) for x, y in extra[:, :2]}
    assert pairs == {(x, y) for x in (0.0, 15.0, 30.0, 45.0) for y in (-45.0, -28.5, 28.5, 45.0)}
    assert torch.all(extra[:, 8:10] == 0)
    # The 5 random queries after them keep the anchors' forward speed.
    assert torch.all(side[65:, 8] == cfg.model.anchor_speed_mps)
    # 49 lane anchors + 16 side anchors need 65 queries: one fewer is a ConfigError with the numbers.
    with pytest.raises(ValueError, match="model.anchor_grid.*side_anchor_columns.*need 65 queries, model.num_queries is 64"):
        cfg.replace(model=dataclasses.replace(cfg.model, side_anchor_columns=2, num_queries=64))
    with pytest.raises(ValueError, match="model.side_anchor_columns"):
        cfg.replace(model=dataclasses.replace(cfg.model, side_anchor_columns=-1))
    with pytest.raises(ValueError, match="model.side_anchor_columns.*anchor_y_range_m"):
        cfg.replace(model=dataclasses.replace(cfg.model, side_anchor_columns=1, num_queries=60, anchor_y_range_m=45.0))
