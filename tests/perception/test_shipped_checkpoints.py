"""The shipped checkpoints (checkpoints/flowad, checkpoints/baseline) load, match their manifests,
and reproduce their manifest metrics on the small held-out set, which this test records again
itself (data/ is not committed): the first 40 steps of a held-out highway episode's
traffic (seed 203)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from perception.config import load_config, normalised_config_dict
from perception.model import load_checkpoint
from perception.ship import SMALL_SET, make_small_heldout, small_set_metrics

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ("flowad", "baseline")


def _manifest(name: str) -> dict:
    path = ROOT / "checkpoints" / name / "manifest.json"
    assert path.is_file(), f"missing {path}"
    return json.loads(path.read_text())


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> Path:
    return make_small_heldout(tmp_path_factory.mktemp("small_heldout"))


@pytest.mark.parametrize("name", SHIPPED)
def test_manifest_and_checkpoint_load(name):
    man = _manifest(name)
    path = ROOT / "checkpoints" / name / man["model_file"]
    assert path.stat().st_size <= 20 * 1024 * 1024
    for key in ("dataset", "train", "evaluate"):
        assert man["commands"][key]
    assert man["seeds"]["train"] is not None
    cfg = load_config(ROOT / man["config_file"])
    model, _ = load_checkpoint(path, cfg)  # raises if the embedded config differs from the TOML
    # Keys added to the config since the manifest was written take their defaults.
    assert json.loads(json.dumps(model.config.to_dict())) == json.loads(json.dumps(normalised_config_dict(man["config"])))
    assert man["small_set"] == SMALL_SET
    # Trained on the rig the stacks render by default (they refuse another one).
    from pipeline.evaluate import load_stack_config
    from perception.model import RIG_VIEW_KEYS
    from sims.camera import normalised_rig

    _, extra = load_checkpoint(path)
    camera = load_stack_config(None, ()).camera
    assert extra["camera"] == man["camera"]
    trained = normalised_rig(extra["camera"])  # recorded before supersampling existed: one ray per pixel
    assert {k: trained[k] for k in RIG_VIEW_KEYS} == {k: getattr(camera, k) for k in RIG_VIEW_KEYS}


@pytest.mark.parametrize("name", SHIPPED)
def test_reproduces_small_set_metrics(name, small_set):
    man = _manifest(name)
    model, _ = load_checkpoint(ROOT / "checkpoints" / name / man["model_file"])
    got = small_set_metrics(model, small_set)
    want = man["metrics"]["small_set"]
    assert got["frames"] == want["frames"]
    tol = man["tolerance"]
    for sec, key in (("detection", "mAP"), ("detection", "NDS"), ("detection", "mATE"), ("detection", "mAVE"),
                     ("motion", "minADE"), ("motion", "minFDE")):
        assert got[sec][key] == pytest.approx(want[sec][key], abs=tol[key]), f"{name} {key}"


def test_default_beats_nothing():
    """The shipped default detects something on the held-out episodes (guards an untrained ship)."""
    assert _manifest("flowad")["metrics"]["held_out"]["detection"]["mAP"] > 0.05
