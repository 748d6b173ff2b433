"""Losses fall when overfitting one small batch; train/resume/evaluate run end to end on a tiny
synthetic dataset in the recorder's format; checkpoints carry their config."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
import torch

from perception.config import PerceptionConfig, baseline_config
from perception.dataset import ClipDataset, DatasetError, open_dataset, read_manifest, split_episodes, write_synthetic_dataset
from perception.evaluate import evaluate, evaluate_checkpoint
from perception.model import CheckpointError, FlowADModel, load_checkpoint, save_checkpoint
from perception.train import train
from perception.train import train as train_model  # the test below names its split `train`


@pytest.mark.parametrize("which", ["full", "baseline"])
def test_losses_fall_when_overfitting_one_batch(which, small_config, batch_factory):
    cfg = small_config if which == "full" else baseline_config(small_config)
    torch.manual_seed(0)
    model = FlowADModel(cfg).train()
    batch = batch_factory(B=2, G=3)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for step in range(25):
        losses = model.loss(model(batch), batch)
        if first is None:
            first = {k: float(v.detach()) for k, v in losses.items()}
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
    last = {k: float(v.detach()) for k, v in model.loss(model(batch), batch).items()}
    assert last["total"] < 0.6 * first["total"]
    assert last["box_l1"] < first["box_l1"] and last["motion_reg"] < first["motion_reg"]
    if which == "full":
        assert "spatial_kl" in last and "temporal_kl" in last


def test_dataset_clips_and_split(synthetic_dir):
    _, eps = read_manifest(synthetic_dir)
    train, val = split_episodes(eps, 0.5, seed=0)
    assert len(train) == 1 and len(val) == 1 and {e.name for e in train} != {e.name for e in val}
    assert split_episodes(eps, 0.5, seed=0) == (train, val)  # deterministic
    ds = ClipDataset(eps, 3)
    assert len(ds) == 16
    item = ds[4]  # frame 4 spans chunks 0 and 1 (3 frames per chunk)
    assert item["images"].shape == (3, 6, 3, 64, 128) and item["images"].dtype == torch.float32
    assert item["ego_poses"].shape == (5, 3) and torch.allclose(item["ego_poses"][-1, :2], torch.zeros(2))
    assert torch.allclose(item["timestamp"], torch.tensor([-0.2, -0.1, 0.0])) and float(item["timestamp"][-1]) == 0.0
    assert item["boxes"].shape == (32, 10) and item["agent_future"].shape == (32, 30, 2)
    first = ds[0]  # episode start: history repeats frame 0, poses are stationary
    assert torch.allclose(first["ego_poses"], torch.zeros(5, 3), atol=1e-6)
    assert torch.equal(first["images"][0], first["images"][2])


def test_extra_data_is_training_only(synthetic_dir, tmp_path):
    extra = write_synthetic_dataset(tmp_path / "extra", episodes=2, frames=6, chunk_frames=3, seed=1)
    base_train, base_val, _ = open_dataset(synthetic_dir, 3, val_fraction=0.5, seed=0)
    train, val, _ = open_dataset(synthetic_dir, 3, val_fraction=0.5, seed=0, extra_dirs=(extra,))
    assert [e.name for e in val.episodes] == [e.name for e in base_val.episodes]  # held-out split unchanged
    assert len(train) == len(base_train) + 12 and all(extra in c.parents for e in train.episodes[-2:] for c in e.chunks)
    with pytest.raises(DatasetError, match="main dataset or listed twice"):
        open_dataset(synthetic_dir, 3, val_fraction=0.5, seed=0, extra_dirs=(synthetic_dir,))
    with pytest.raises(DatasetError, match="listed twice"):
        open_dataset(synthetic_dir, 3, val_fraction=0.5, seed=0, extra_dirs=(extra, extra))
    # An extra dataset replaying a held-out episode's traffic (same scenario and seed) is refused.
    replay = write_synthetic_dataset(tmp_path / "replay", episodes=2, frames=4, chunk_frames=2)
    with pytest.raises(DatasetError, match="replays held-out traffic"):
        open_dataset(synthetic_dir, 3, val_fraction=0.5, seed=0, extra_dirs=(replay,))
    with pytest.raises(DatasetError, match="main dataset"):  # refused before anything is written
        train_model(synthetic_dir, PerceptionConfig(), tmp_path / "never", epochs=1, threads=1, max_steps=1,
                    progress=False, extra_data=(synthetic_dir,))
    assert not (tmp_path / "never").exists()
    other_rig = write_synthetic_dataset(tmp_path / "rig", episodes=1, frames=4, chunk_frames=2, height=32, width=64)
    with pytest.raises(DatasetError, match="camera rig"):
        open_dataset(synthetic_dir, 3, val_fraction=0.5, seed=0, extra_dirs=(other_rig,))
    # A manifest written before supersampling existed is the same rig as one that records s = 1,
    # and another rig than one that records s = 3.
    manifest_path = extra / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    for supersample, same in ((1, True), (3, False)):
        manifest_path.write_text(json.dumps(dict(manifest, camera=dict(manifest["camera"], supersample=supersample))))
        if same:
            open_dataset(synthetic_dir, 3, val_fraction=0.5, seed=0, extra_dirs=(extra,))
        else:
            with pytest.raises(DatasetError, match="camera rig"):
                open_dataset(synthetic_dir, 3, val_fraction=0.5, seed=0, extra_dirs=(extra,))


def test_dataset_errors_name_the_file(synthetic_dir, tmp_path):
    with pytest.raises(DatasetError, match="manifest not found"):
        read_manifest(tmp_path)
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(synthetic_dir, broken)
    _, eps = read_manifest(broken)
    victim = eps[0].chunks[1]
    victim.write_bytes(b"not a zip file")
    ds = ClipDataset(eps, 1)
    with pytest.raises(DatasetError, match=f"corrupt: .*{victim.name}"):
        ds[3]
    victim.unlink()
    with pytest.raises(DatasetError, match=f"missing: .*{victim.name}"):
        ClipDataset(eps, 1)[4]


def test_train_resume_and_evaluate(synthetic_dir, small_config, tmp_path):
    out = tmp_path / "run"
    s1 = train(synthetic_dir, small_config, out, epochs=1, seed=0, threads=1, max_steps=2, progress=False)
    assert s1["steps"] == 2
    # The training data's rig travels with the model: stacks check their cameras against it.
    assert s1["camera"] == json.loads((synthetic_dir / "manifest.json").read_text())["camera"]
    for name in ("losses.csv", "losses.png", "last.pt", "model.pt", "train_summary.json"):
        assert (out / name).is_file(), name
    # As if the run had been killed after logging steps 3 and 4 but before checkpointing them:
    # resuming trains them again and must not log them twice.
    logged = (out / "losses.csv").read_text().strip().splitlines()
    with open(out / "losses.csv", "a") as f:
        for k in (3, 4):
            f.write(",".join([str(k)] + logged[-1].split(",")[1:]) + "\n")
        f.write("2,0.5")  # and a line cut off mid-write (its step is not beyond the checkpoint)
    s2 = train(synthetic_dir, small_config, out, epochs=2, seed=0, threads=1, max_steps=5, progress=False)
    assert s2["steps"] == 5  # resumed from step 2
    rows = (out / "losses.csv").read_text().strip().splitlines()
    assert rows[0] == logged[0]
    assert [int(r.split(",")[0]) for r in rows[1:]] == [1, 2, 3, 4, 5]
    assert {len(r.split(",")) for r in rows} == {len(rows[0].split(","))}
    other = small_config.replace(flow=dataclasses.replace(small_config.flow, temporal=False))
    with pytest.raises(CheckpointError, match="different config"):
        train(synthetic_dir, other, out, epochs=2, seed=0, threads=1, max_steps=6, progress=False)
    extra = write_synthetic_dataset(tmp_path / "extra", episodes=1, frames=4, chunk_frames=2, seed=7)
    with pytest.raises(CheckpointError, match="other data"):  # resuming on other data would mix two runs
        train(synthetic_dir, small_config, out, epochs=2, seed=0, threads=1, max_steps=6, progress=False,
              extra_data=(extra,))
    res = evaluate_checkpoint(out / "model.pt", synthetic_dir, tmp_path / "eval", threads=1, progress=False)
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    for key in ("mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE"):
        assert key in metrics["detection"] and np.isfinite(metrics["detection"][key])
    assert set(("minADE", "minFDE", "MR")) <= set(metrics["motion"])
    assert {"recall_by_range", "range_bias_by_range", "recall_by_lateral_offset"} <= set(metrics["diagnostics"])
    assert res["eval"]["episodes"] == [e.name for e in open_dataset(synthetic_dir, 3, val_fraction=0.5, seed=0)[1].episodes]


def test_a_dataset_of_another_rig_is_refused(synthetic_dir, small_config, tmp_path):
    """Evaluating (or training a planner on) images of another camera rig than the model's
    training data's is a clear error naming the setting, not silently wrong boxes."""
    import shutil

    from perception.evaluate import evaluate_checkpoint
    from perception.model import FlowADModel, save_checkpoint

    data = tmp_path / "data"
    shutil.copytree(synthetic_dir, data)
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["camera"] = dict(manifest["camera"], pitch_deg=0.0, hfov_deg=64.0)
    (data / "manifest.json").write_text(json.dumps(manifest))
    ckpt = tmp_path / "model.pt"
    save_checkpoint(ckpt, FlowADModel(small_config), extra={"camera": dict(manifest["camera"], pitch_deg=12.0)})
    with pytest.raises(CheckpointError, match=r"another camera rig: pitch_deg = 0.0 in .*manifest.json but 12.0 in training"):
        evaluate_checkpoint(ckpt, data, threads=1, progress=False)
    save_checkpoint(ckpt, FlowADModel(small_config), extra={"camera": dict(manifest["camera"], pitch_deg=None)})
    with pytest.raises(CheckpointError, match="pitch_deg is not a number"):
        evaluate_checkpoint(ckpt, data, threads=1, progress=False)
    save_checkpoint(ckpt, FlowADModel(small_config), extra={})  # trained before rigs were recorded
    with pytest.warns(UserWarning, match="records no camera rig"):
        evaluate_checkpoint(ckpt, data, threads=1, progress=False, max_frames_per_episode=2)
    save_checkpoint(ckpt, FlowADModel(small_config), extra={"camera": manifest["camera"]})
    assert evaluate_checkpoint(ckpt, data, threads=1, progress=False, max_frames_per_episode=2)["eval"]["frames"] > 0
    (data / "manifest.json").write_text(json.dumps({k: v for k, v in manifest.items() if k != "camera"}))
    with pytest.warns(UserWarning, match="manifest.json records no camera rig"):  # a dataset without a rig
        evaluate_checkpoint(ckpt, data, threads=1, progress=False, max_frames_per_episode=2)


def test_checkpoint_config_mismatch_is_a_clear_error(small_config, tmp_path):
    model = FlowADModel(small_config)
    path = tmp_path / "m.pt"
    save_checkpoint(path, model)
    loaded, _ = load_checkpoint(path, small_config)
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), k
    other = small_config.replace(flow=dataclasses.replace(small_config.flow, spatial=False))
    with pytest.raises(CheckpointError, match="flow.spatial"):
        load_checkpoint(path, other)
    # weights that do not fit the embedded config
    blob = torch.load(path, weights_only=False)
    blob["config"]["model"]["embed_dim"] = 32
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="does not match the model"):
        load_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(tmp_path / "junk.pt")


def test_evaluate_runs_on_untrained_model(synthetic_dir, small_config):
    res = evaluate(FlowADModel(small_config), synthetic_dir, split="all", max_frames_per_episode=3, progress=False)
    assert res["eval"]["frames"] == 6
    # One scenario in the synthetic set: its breakdown is the whole result.
    sc = res["per_scenario"]["synthetic"]
    assert sc["frames"] == 6 and sc["episodes"] == res["eval"]["episodes"]
    assert json.dumps(sc["detection"]) == json.dumps(res["detection"])  # NaN-safe equality
    assert json.dumps(sc["motion"]) == json.dumps(res["motion"])


def test_per_scenario_metrics_split_frames_by_episode():
    from perception.dataset import EpisodeInfo
    from perception.evaluate import per_scenario_metrics
    from perception.metrics import FrameDetections

    def frame(dx: float) -> FrameDetections:
        gt = np.array([[10.0, 0, 0.75, 4.5, 2.0, 1.5, 0, 20, 0]])
        pred = gt.copy()
        pred[0, 0] += dx
        return FrameDetections(pred_boxes=pred, pred_scores=np.array([0.9]), gt_boxes=gt,
                               pred_traj=np.zeros((1, 6, 30, 2)), gt_future=np.zeros((1, 30, 2)),
                               gt_future_mask=np.ones((1, 30), bool))

    eps = [EpisodeInfo("a0", "a", 0, (), 2), EpisodeInfo("b0", "b", 0, (), 1), EpisodeInfo("a1", "a", 1, (), 1)]
    # Scenario a: exact boxes; scenario b: 3 m off (a miss at every threshold below 4 m).
    res = per_scenario_metrics([frame(0.0), frame(0.0), frame(3.0), frame(0.0)], eps, 50.0)
    assert res["a"]["frames"] == 3 and res["a"]["episodes"] == ["a0", "a1"] and res["b"]["frames"] == 1
    assert res["a"]["detection"]["mAP"] > 0.99 and res["b"]["detection"]["mAP"] < 0.3
    with pytest.raises(ValueError, match="frames"):
        per_scenario_metrics([frame(0.0)], eps, 50.0)


def test_interrupted_training_resumes_to_the_same_weights(synthetic_dir, small_config, tmp_path, monkeypatch):
    """A run killed mid-epoch between checkpoints and resumed ends with the weights of a run never
    interrupted: the same batches in the same order, every step logged once."""
    kw = dict(epochs=3, seed=0, threads=1, max_steps=7, progress=False)
    whole = train(synthetic_dir, small_config, tmp_path / "whole", **kw)
    real_step = torch.optim.AdamW.step
    calls = {"n": 0}

    def dying_step(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 6:  # after the checkpoint at step 4 and the logged step 5
            raise KeyboardInterrupt
        return real_step(self, *a, **k)

    monkeypatch.setattr(torch.optim.AdamW, "step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        train(synthetic_dir, small_config, tmp_path / "cut", **kw)
    monkeypatch.setattr(torch.optim.AdamW, "step", real_step)
    resumed = train(synthetic_dir, small_config, tmp_path / "cut", **kw)
    assert resumed["steps"] == whole["steps"] == 7
    a = torch.load(tmp_path / "whole" / "model.pt", weights_only=False)["state_dict"]
    b = torch.load(tmp_path / "cut" / "model.pt", weights_only=False)["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    steps = [int(r.split(",")[0]) for r in (tmp_path / "cut" / "losses.csv").read_text().strip().splitlines()[1:]]
    assert steps == list(range(1, 8))


def test_warm_start_adds_side_anchors_to_a_trained_model(synthetic_dir, small_config, tmp_path):
    from perception.model import warm_start

    base = tmp_path / "base"
    train(synthetic_dir, small_config, base, epochs=1, seed=0, threads=1, max_steps=2, progress=False)
    trained, _ = load_checkpoint(base / "model.pt")
    # anchor_grid (4, 3): 12 lane anchors; one side column each side on the 2 forward rows: 4 more.
    wide = small_config.replace(model=dataclasses.replace(small_config.model, side_anchor_columns=1, num_queries=16))
    out = tmp_path / "wide"
    # A vanishing lr (1e-30; 0 is not a valid config): the run's weights stay the warm start's
    # (to 1e-20), so the run itself shows what was copied.
    frozen = wide.replace(train=dataclasses.replace(wide.train, lr=1e-30))
    same = lambda a, b: torch.allclose(a, b, rtol=0.0, atol=1e-20)
    s = train(synthetic_dir, frozen, out, epochs=1, seed=0, threads=1, max_steps=2, progress=False, init_from=base / "model.pt")
    assert s["init_from"]["fresh_queries"] == 4 and len(s["init_from"]["sha256"]) == 64
    run, _ = load_checkpoint(out / "model.pt")
    anchors = FlowADModel(frozen).init_boxes.detach()  # the anchor layout is deterministic
    src = trained.state_dict()
    for name, value in run.named_parameters():  # (batch-norm statistics move without the lr)
        value = value.detach()
        if name in ("query_embed", "init_boxes"):
            assert value.shape[0] == 16 and same(value[:12], src[name]), name
        else:
            assert same(value, src[name]), name
    assert same(run.init_boxes.detach()[12:], anchors[12:])  # the side anchors start where the config puts them
    # Resuming with the same starting point goes on; from none (or another) would mix two runs.
    assert train(synthetic_dir, frozen, out, epochs=2, seed=0, threads=1, max_steps=3, progress=False,
                 init_from=base / "model.pt")["steps"] == 3
    with pytest.raises(CheckpointError, match="another init_from"):
        train(synthetic_dir, frozen, out, epochs=2, seed=0, threads=1, max_steps=4, progress=False)
    # A warm start into the same query set keeps every query, the side anchors included.
    again = FlowADModel(frozen)
    assert warm_start(again, out / "model.pt")["fresh_queries"] == 0
    resumed, _ = load_checkpoint(out / "model.pt")
    assert all(torch.equal(v, resumed.state_dict()[k]) for k, v in again.state_dict().items())
    # Any other model change is refused, naming the key.
    other = wide.replace(model=dataclasses.replace(wide.model, embed_dim=32))
    with pytest.raises(CheckpointError, match="model.embed_dim"):
        train(synthetic_dir, other, tmp_path / "other", epochs=1, seed=0, threads=1, max_steps=1, progress=False,
              init_from=base / "model.pt")
    # A training-only head the checkpoint lacks is named, not a KeyError.
    assert small_config.loss.dense_weight == 0  # base has no dense head
    dense = small_config.replace(loss=dataclasses.replace(small_config.loss, dense_weight=1.0))
    with pytest.raises(CheckpointError, match="no weights for dense_head"):
        warm_start(FlowADModel(dense), base / "model.pt")
    assert not (tmp_path / "other").exists()


def test_train_cli_names_a_bad_init_from(synthetic_dir, small_config, tmp_path, capsys):
    from pipeline.cli import main

    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    small = tmp_path / "small"  # a model of other sizes than configs/perception/flowad.toml's
    train(synthetic_dir, small_config, small, epochs=1, seed=0, threads=1, max_steps=1, progress=False)
    for path, needle in ((tmp_path / "missing.pt", "--init-from .*missing.pt: no such file"),
                         (corrupt, "--init-from: .*corrupt.pt is unreadable"),
                         (small / "model.pt", "--init-from .*model.pt was trained with a different model: model.anchor_grid")):
        out = tmp_path / "out"
        rc = main(["train", "--data", str(synthetic_dir), "--config", "configs/perception/flowad.toml", "--out", str(out),
                   "--max-steps", "1", "--no-progress", "--init-from", str(path)])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc != 0 and len(err) == 1 and re.search(needle, err[0]), err
        assert not out.exists(), "nothing may be written on a bad --init-from"
