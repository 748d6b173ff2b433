"""The feedback ablation in open loop: a fixed partition (straight-ahead history) changes what the
perception computes on a curving ego, and the fixed history is the one the full stack uses."""

from __future__ import annotations

import numpy as np

from perception.inference import fixed_partition_history
from pipeline.stacks import REPO_ROOT


def test_fixed_partition_history_is_straight_behind_the_pose():
    hist = fixed_partition_history((10.0, 5.0, np.pi / 2), 2.0, 3)
    assert hist[-1] == (10.0, 5.0, np.pi / 2)
    assert np.allclose([h[0] for h in hist], 10.0)
    assert np.allclose([h[1] for h in hist], [1.0, 3.0, 5.0])


def test_fixed_partition_changes_the_output_of_a_turning_ego(tmp_path):
    """The same images with a sharply turning executed history vs the fixed one: the partition
    start and sizes differ, so the detections do."""
    from perception.dataset import ClipDataset, read_manifest, write_synthetic_dataset
    from perception.inference import FlowADPerception
    from perception.model import load_checkpoint

    data = write_synthetic_dataset(tmp_path / "d", episodes=1, frames=3, seed=3)
    model, _ = load_checkpoint(REPO_ROOT / "checkpoints" / "flowad" / "model.pt")
    _, episodes = read_manifest(data)
    a = ClipDataset(episodes, 1).frame_arrays(0, 2)
    # A hard turn whose t-1 -> t motion points well off the current heading: the start unit moves.
    # (A gentle one does not: the motion direction stays within the front unit's columns.)
    turning = [(0.0, 0.0, 0.0), (1.0, -1.5, -0.8), (1.5, -3.0, -1.5)]
    fixed = fixed_partition_history(turning[-1], 1.6, 3)
    outs = []
    for hist in (turning, fixed):
        perc = FlowADPerception(model, score_threshold=0.0)
        outs.append(perc.step(a["images"], a["intrinsics"], a["extrinsics"], hist, 1.0))
    assert np.abs(outs[0].boxes[:, 9] - outs[1].boxes[:, 9]).max() > 1e-4


def test_open_loop_evaluation_records_the_feedback_switch(tmp_path):
    from perception.dataset import write_synthetic_dataset
    from perception.evaluate import evaluate
    from perception.model import load_checkpoint

    data = write_synthetic_dataset(tmp_path / "d", episodes=1, frames=6, seed=3)
    model, _ = load_checkpoint(REPO_ROOT / "checkpoints" / "flowad" / "model.pt")
    result = evaluate(model, data, split="all", feedback=False, progress=False)
    assert result["eval"]["feedback"] is False
    assert np.isfinite(result["detection"]["mAP"])
