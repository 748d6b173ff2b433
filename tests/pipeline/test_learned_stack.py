"""The learned planner end to end: training on a small dataset with a shipped perception
checkpoint, open-loop planning metrics, the checkpoint pairing check, and a closed-loop run of
the `learned` stack with the shipped planner."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

import pytest

from pipeline.stacks import REPO_ROOT

FLOWAD = REPO_ROOT / "checkpoints" / "flowad" / "model.pt"
BASELINE = REPO_ROOT / "checkpoints" / "baseline" / "model.pt"
LEARNED = REPO_ROOT / "checkpoints" / "learned" / "flowad" / "planner.pt"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from perception.dataset import write_synthetic_dataset
    from pipeline.learned_training import train_planner
    from planner.learned import LearnedConfigFile, LearnedTrainConfig

    root = tmp_path_factory.mktemp("learned")
    data = write_synthetic_dataset(root / "data", episodes=2, frames=40, chunk_frames=20)
    config = LearnedConfigFile(train=LearnedTrainConfig(steps=30, batch_size=8))
    manifest = train_planner(FLOWAD, data, root / "run", config, seed=0, threads=1, progress=False)
    return root, data, manifest


def test_train_planner_writes_checkpoint_manifest_and_metrics(trained):
    root, _, manifest = trained
    run = root / "run"
    for name in ("planner.pt", "manifest.json", "metrics.json", "losses.csv", "losses.png"):
        assert (run / name).is_file(), name
    planning = json.loads((run / "metrics.json").read_text())["planning"]
    for k in ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "col_1s", "col_2s", "col_3s", "col_avg", "FCP_0.25", "FCP_0.5", "FCP_0.75", "FCP_avg"):
        assert k in planning
    assert planning["frames"] > 0
    assert manifest["has_flow"] is True
    assert manifest["train_episodes"] != manifest["val_episodes"]


def test_open_loop_planning_reproduces_training_metrics(trained):
    from pipeline.learned_training import open_loop_planning

    root, data, manifest = trained
    again = open_loop_planning(FLOWAD, root / "run" / "planner.pt", data, threads=1, progress=False)
    assert again["L2_3s"] == pytest.approx(manifest["metrics"]["planning"]["L2_3s"], rel=1e-4)


def test_planner_on_other_perception_features_is_refused(trained):
    from pipeline.learned_training import open_loop_planning

    root, data, _ = trained
    with pytest.raises(ValueError, match="another perception model"):
        open_loop_planning(BASELINE, root / "run" / "planner.pt", data, threads=1, progress=False)


def test_cli_train_planner_bad_arguments(tmp_path, capsys):
    from pipeline.cli import main

    assert main(["train-planner", "--perception", str(tmp_path / "none.pt"), "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "manifest.json" in capsys.readouterr().err
    (tmp_path / "manifest.json").write_text("{}")
    (tmp_path / "afile").write_text("")
    base = ["train-planner", "--perception", str(FLOWAD), "--data", str(tmp_path)]
    assert main(base + ["--out", str(tmp_path / "o"), "--cache", str(tmp_path / "afile")]) == 2
    assert "--cache" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "o"), "--steps", "0"]) == 2
    assert "--steps" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "o"), "--config", str(tmp_path / "none.toml")]) == 2
    assert "none.toml" in capsys.readouterr().err


@pytest.mark.skipif(not LEARNED.is_file(), reason="no shipped learned planner")
def test_learned_stack_drives_a_short_episode(tmp_path):
    from pipeline.evaluate import EvaluateRequest, run_evaluate

    summary = run_evaluate(EvaluateRequest("learned", ("highway",), 1, 0, tmp_path, max_steps=12), progress=False)
    assert summary["stack"] == "learned"
    rows = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert rows[0]["steps"] == 12
    assert summary["latency_ms"]["perception"]["median"] > 0
    assert summary["latency_ms"]["planner"]["median"] > 0


@pytest.mark.skipif(not LEARNED.is_file(), reason="no shipped learned planner")
def test_learned_stack_refuses_a_mismatched_perception():
    from pipeline.stacks import PerceptionStackConfig, StackConfig, build_stack

    config = StackConfig(perception=PerceptionStackConfig(checkpoint=str(BASELINE)))
    with pytest.raises(ValueError, match="another perception model"):
        build_stack("learned", config)
    assert dataclasses.is_dataclass(config.learned)


def test_cli_open_loop_names_a_bad_planner_checkpoint(tmp_path, capsys):
    from pipeline.cli import main

    bad = tmp_path / "planner.pt"
    bad.write_bytes(b"garbage")
    assert main(["open-loop", "--checkpoint", str(FLOWAD), "--planner", str(bad), "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "planner.pt" in capsys.readouterr().err
    assert main(["open-loop", "--checkpoint", str(FLOWAD), "--planner", str(tmp_path / "none.pt"), "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


def test_cli_open_loop_writes_every_part_of_metrics_json(trained, capsys):
    from pipeline.cli import main

    root, data, manifest = trained
    out = root / "open_loop"
    assert main(["open-loop", "--checkpoint", str(FLOWAD), "--planner", str(root / "run" / "planner.pt"), "--data", str(data),
                 "--out", str(out), "--threads", "1"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"detection", "motion", "tracking", "planning"} <= set(metrics)
    assert {"AMOTA", "MOTA", "IDS"} <= set(metrics["tracking"])
    vel = metrics["tracking"]["velocity_errors"]
    assert vel["all"]["n"] >= vel["crossing"]["n"] and vel["all"]["n"] > 0
    assert sum(b["n"] for b in vel["crossing_by_track_hits"].values()) == vel["crossing"]["n"]
    assert vel["all"]["along_track_median_m"] is not None
    assert metrics["planning"]["L2_3s"] == pytest.approx(manifest["metrics"]["planning"]["L2_3s"], rel=1e-4)


def test_cli_open_loop_tracker_overrides_change_the_tracking_only(trained, capsys):
    """--set tracker.*: the same detections through another tracker (min_hits 1 reports a track
    at its first match, so at least as many tracks are scored); other sections are refused."""
    from pipeline.cli import main

    root, data, _ = trained
    out = root / "open_loop_hits1"
    assert main(["open-loop", "--checkpoint", str(FLOWAD), "--data", str(data), "--out", str(out), "--threads", "1",
                 "--set", "tracker.min_hits=1"]) == 0
    hits1 = json.loads((out / "metrics.json").read_text())
    default = json.loads((root / "open_loop" / "metrics.json").read_text())
    assert hits1["detection"] == default["detection"]
    assert hits1["tracking"]["velocity_errors"]["all"]["n"] >= default["tracking"]["velocity_errors"]["all"]["n"]
    assert main(["open-loop", "--checkpoint", str(FLOWAD), "--data", str(data), "--out", str(out), "--set", "mpc.horizon=3"]) == 2
    assert "tracker.* keys" in capsys.readouterr().err


@pytest.mark.skipif(not LEARNED.is_file(), reason="no shipped learned planner")
def test_learned_stack_falls_back_on_dropped_camera_frames():
    """Frames the perception cannot run on leave no stale features behind: the planner shifts its
    previous plan (and says so) instead of planning from the last frame's features."""
    from pipeline.evaluate import load_stack_config
    from pipeline.stacks import build_stack
    from sims.runner import run_episode
    from sims.scenarios import get_scenario
    from tests.pipeline.test_full_stack import _FrameMissingCamera

    agent = build_stack("learned", load_stack_config(None, ()))
    render = agent.sensor_fn

    def dropping_sensor(world, road):
        frame = render(world, road)
        if world.step == 6:
            return None  # no frame at all this step, right after a good one
        return _FrameMissingCamera(frame) if world.step == 7 else frame

    record = run_episode(get_scenario("highway"), agent, seed=0, sensor_fn=dropping_sensor, max_steps=10)
    statuses = [f.status for f in record.frames]
    assert statuses[6] == statuses[7] == "fallback_shifted", statuses
    # Every other frame plans from the perception's scene features (the learned stacks ask for them).
    assert agent.perception.scene_features
    assert [s for i, s in enumerate(statuses) if i not in (6, 7)] == ["ok"] * (len(statuses) - 2), statuses
    events = [e for f in record.frames for e in f.events]
    assert sum(e.startswith("perception_skipped") for e in events) == 2
    assert all(np.isfinite([f.control.acceleration, f.control.steering]).all() for f in record.frames)
