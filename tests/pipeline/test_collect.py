"""`egoflow collect`: dataset contents, determinism, bad chunks named, resume without duplicates."""

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.collect import CollectRequest, run_collect
from sims.recorder import FRAME_ARRAYS, MAX_BOXES, DatasetError, load_chunk, read_manifest


def _collect(out, episodes=1, scenarios=("highway",)):
    return run_collect(CollectRequest(scenarios, episodes, 0, out, max_steps=12), progress=False)


def test_collect_contents_and_determinism(tmp_path):
    a = _collect(tmp_path / "a")
    b = _collect(tmp_path / "b")
    assert [e["name"] for e in a["episodes"]] == ["highway_seed00000"]
    chunk_a = load_chunk(tmp_path / "a", a["episodes"][0]["chunks"][0])
    chunk_b = load_chunk(tmp_path / "b", b["episodes"][0]["chunks"][0])
    for key in FRAME_ARRAYS:
        assert np.array_equal(chunk_a[key], chunk_b[key]), key
    n = a["episodes"][0]["frames"]
    assert chunk_a["images"].shape == (n, 6, 64, 128, 3) and chunk_a["images"].dtype == np.uint8
    assert chunk_a["boxes"].shape == (n, MAX_BOXES, 10)
    assert chunk_a["box_mask"].any()
    # The ego future starts just ahead of the ego (x forward).
    assert np.all(chunk_a["ego_future"][:-1, 0, 0] > 0)
    # Agent futures are masked where the episode ended.
    assert not chunk_a["agent_future_mask"][-1].any()


def test_missing_and_corrupt_chunks_are_named(tmp_path):
    m = _collect(tmp_path / "d")
    rel = m["episodes"][0]["chunks"][0]
    path = tmp_path / "d" / rel
    path.write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="dataset chunk corrupt: .*chunk_0000.npz"):
        load_chunk(tmp_path / "d", rel)
    path.unlink()
    with pytest.raises(DatasetError, match="dataset chunk missing"):
        load_chunk(tmp_path / "d", rel)
    with pytest.raises(DatasetError, match="manifest not found"):
        read_manifest(tmp_path / "nowhere")


def test_interrupted_collect_resumes(tmp_path):
    out = tmp_path / "r"
    _collect(out, episodes=1)
    (out / ".tmp_highway_seed00001").mkdir()  # leftovers of an episode interrupted mid-write
    m = _collect(out, episodes=2)
    names = [e["name"] for e in m["episodes"]]
    assert names == ["highway_seed00000", "highway_seed00001"]
    assert not list(out.glob(".tmp_*"))
    m2 = _collect(out, episodes=2)
    assert [e["name"] for e in m2["episodes"]] == names
    assert json.loads((out / "manifest.json").read_text())["episodes"] == m2["episodes"]
    # Resuming with another rig would mix two kinds of images: refused before anything is recorded.
    with pytest.raises(DatasetError, match=r"another camera rig \(supersample = 3 now but 1 in the dataset\)"):
        run_collect(CollectRequest(("highway",), 3, 0, out, max_steps=12, overrides=("camera.supersample=3",)), progress=False)
    assert [e["name"] for e in read_manifest(out)["episodes"]] == names
    # So is resuming with another driver: one dataset, one expert.
    with pytest.raises(DatasetError, match=r"recorded with expert 'mpc-gt', not 'idm'; resume with --expert mpc-gt"):
        run_collect(CollectRequest(("highway",), 3, 0, out, max_steps=12, expert="idm"), progress=False)
    assert [e["name"] for e in read_manifest(out)["episodes"]] == names
    # And resuming with another stack setting: the expert would drive differently from the
    # episodes already there (here the steering source, stop 42's default change). The message
    # says which side is the dataset's and how to resume.
    with pytest.raises(DatasetError, match=r"recorded with other stack settings \(steering = 'pursuit' now but 'plan' in the "
                                           r"dataset\); resume with --set steering=plan, or write to another --out"):
        run_collect(CollectRequest(("highway",), 3, 0, out, max_steps=12, overrides=("steering=pursuit",)), progress=False)
    # Or with another step cap (episode lengths would mix).
    with pytest.raises(DatasetError, match=r"recorded with --max-steps 12, not 13"):
        run_collect(CollectRequest(("highway",), 3, 0, out, max_steps=13), progress=False)
    assert [e["name"] for e in read_manifest(out)["episodes"]] == names
    # Not over a key that only says how the run is executed.
    assert [e["name"] for e in run_collect(CollectRequest(("highway",), 2, 0, out, max_steps=12, overrides=("perception.threads=1",)),
                                           progress=False)["episodes"]] == names
    manifest = json.loads((out / "manifest.json").read_text())
    # A manifest written before the steering key existed was steered by pure pursuit: it resumes
    # with that setting and is refused with today's default.
    old = json.loads(json.dumps(manifest))
    del old["config"]["steering"]
    # Keys it predates with no known old value, or that no longer exist, are not compared (the
    # first stops' manifests could otherwise never be resumed), nor is a step cap it never recorded.
    del old["config"]["smoothing_start"], old["max_steps"]
    old["config"]["idm"]["lookahead_time_s"] = 1.0
    (out / "manifest.json").write_text(json.dumps(old))
    with pytest.raises(DatasetError, match=r"steering = 'plan' now but 'pursuit' in the dataset\); resume with --set steering=pursuit"):
        _collect(out, episodes=2)
    assert [e["name"] for e in run_collect(CollectRequest(("highway",), 2, 0, out, max_steps=12, overrides=("steering=pursuit",)),
                                           progress=False)["episodes"]] == names
    # A corrupt config is named, not a traceback.
    (out / "manifest.json").write_text(json.dumps({**manifest, "config": "garbled"}))
    with pytest.raises(DatasetError, match=r'corrupt "config" \(expected a JSON object, got str\)'):
        _collect(out, episodes=2)
    (out / "manifest.json").write_text(json.dumps(manifest))
    # An idm dataset's steering is the plan's whatever the key says: not compared.
    idm = tmp_path / "idm"
    run_collect(CollectRequest(("highway",), 1, 0, idm, max_steps=6, expert="idm"), progress=False)
    assert len(run_collect(CollectRequest(("highway",), 1, 0, idm, max_steps=6, expert="idm", overrides=("steering=pursuit",)),
                           progress=False)["episodes"]) == 1
    # A manifest written before supersampling existed resumes as one ray per pixel.
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["camera"]["supersample"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert [e["name"] for e in _collect(out, episodes=2)["episodes"]] == names


def test_resume_refusal_from_the_cli_is_one_line_and_exit_2(tmp_path, capsys):
    from pipeline.cli import main

    args = ["collect", "--scenario", "highway", "--episodes", "1", "--seed", "0", "--max-steps", "4", "--no-progress",
            "--out", str(tmp_path / "c")]
    assert main(args) == 0
    capsys.readouterr()
    # A camera change and a steering change together: the rig's message, checked first.
    assert main([*args, "--set", "steering=pursuit", "--set", "camera.supersample=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another camera rig" in err[0]
    assert main([*args, "--set", "steering=pursuit"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "resume with --set steering=plan" in err[0]


def test_expert_choice_route_ahead_and_bad_expert(tmp_path):
    m = run_collect(CollectRequest(("highway",), 1, 0, tmp_path / "idm", max_steps=6, expert="idm"), progress=False)
    assert m["expert"] == "idm" and m["episodes"][0]["expert"] == "idm"
    chunk = load_chunk(tmp_path / "idm", m["episodes"][0]["chunks"][0])
    route = chunk["route_ahead"]
    assert route.shape == (6, 16, 2)
    # The lane ahead runs forward from about the ego: x grows by about 5 m a point, y stays small.
    assert np.all(np.diff(route[0, :, 0]) > 4.0) and np.abs(route[0, :, 1]).max() < 6.0
    with pytest.raises(ValueError, match="--expert"):
        run_collect(CollectRequest(("highway",), 1, 0, tmp_path / "bad", max_steps=6, expert="bogus"), progress=False)


def test_perception_driven_collect_is_no_imitation_data(tmp_path):
    # `full` may drive a collection (perception training data in the states it gets itself into);
    # the learned planner's feature cache refuses it as imitation targets.
    from pipeline.learned_training import cache_scene_features

    m = run_collect(CollectRequest(("highway",), 1, 0, tmp_path / "full", max_steps=4, expert="full"), progress=False)
    assert m["expert"] == "full" and m["privileged_expert"] is False and m["episodes"][0]["frames"] == 4
    with pytest.raises(ValueError, match="not an expert"):
        cache_scene_features(Path("checkpoints/flowad/model.pt"), tmp_path / "full", "all", progress=False)
