"""`run_ablation` writes ablation.md/json with one row per config and reuses finished runs."""

from __future__ import annotations

import json

import pytest

from perception.ablation import format_markdown, module_ablation_configs, resolve_config, run_ablation
from perception.config import baseline_config


def test_run_ablation_tiny(small_config, synthetic_dir, tmp_path):
    rows = [("full", small_config), ("base", baseline_config(small_config))]
    res = run_ablation(synthetic_dir, tmp_path, rows, seeds=(0,), steps=1, threads=1, bench_frames=3, progress=False)
    assert set(res["rows"]) == {"full", "base"} and res["baseline_row"] == "base"
    assert res["rows"]["base"]["latency_ratio"] == 1.0
    md = (tmp_path / "ablation.md").read_text()
    assert "| full |" in md and "ratio against `base`" in md
    # Module rows alone (no baseline config among them): the table says there is no ratio.
    alone = format_markdown({**res, "baseline_row": None,
                             "rows": {k: {**e, "latency_ratio": None} for k, e in res["rows"].items()}})
    assert "no baseline row, so no ratio" in alone and "None" not in alone
    # The synthetic set's one scenario as the focus: its own table, equal to the whole here.
    res_focus = run_ablation(synthetic_dir, tmp_path, rows, seeds=(0,), steps=1, threads=1, bench_frames=3,
                             progress=False, focus_scenario="synthetic")
    assert res_focus["rows"]["full"]["synthetic"]["mAP"]["mean"] == res_focus["rows"]["full"]["mAP"]["mean"]
    assert "Held-out `synthetic` episodes only" in (tmp_path / "ablation.md").read_text()
    saved = json.loads((tmp_path / "ablation.json").read_text())
    assert saved["rows"]["full"]["mAP"]["values"][0] == res["rows"]["full"]["mAP"]["values"][0]
    again = run_ablation(synthetic_dir, tmp_path, rows, seeds=(0,), steps=1, threads=1, bench_frames=3, progress=False)
    assert again["rows"]["full"]["mAP"]["values"] == res["rows"]["full"]["mAP"]["values"]


def test_module_rows():
    names = [n for n, _ in module_ablation_configs()]
    assert "-spatial" in names and "+multi_level" in names and len(names) == 8
    assert resolve_config("-temporal")[1].flow.temporal is False
    assert resolve_config("baseline")[0] == "baseline"


def test_rows_with_their_own_seeds(small_config, synthetic_dir, tmp_path):
    """Per-module rows may run on fewer seeds than the main rows: each row trains, reports and
    benchmarks only its own seeds, and a one-seed row shows no spread it does not have."""
    rows = [("full", small_config), ("base", baseline_config(small_config))]
    res = run_ablation(synthetic_dir, tmp_path, rows, seeds=(0, 1), steps=1, threads=1, bench_frames=3,
                       progress=False, row_seeds={"base": (1,)})
    assert res["rows"]["full"]["seeds"] == [0, 1] and res["rows"]["base"]["seeds"] == [1]
    assert set(res["rows"]["base"]["per_seed"]) == {"1"} and len(res["rows"]["base"]["mAP"]["values"]) == 1
    assert res["seeds"] == [0, 1]
    assert not (tmp_path / "runs" / "base_s0").exists() and (tmp_path / "runs" / "base_s1" / "model.pt").is_file()
    lines: dict[str, str] = {}  # the first table's row per config (later tables repeat the names)
    for ln in (tmp_path / "ablation.md").read_text().splitlines():
        if ln.startswith("| "):
            lines.setdefault(ln.split(" | ")[0], ln)
    assert "±" in lines["| full"] and "±" not in lines["| base"] and lines["| base"].startswith("| base | 1 | ")
    with pytest.raises(ValueError, match="seed given twice"):
        run_ablation(synthetic_dir, tmp_path, rows, seeds=(0, 0), steps=1, threads=1, progress=False)
    with pytest.raises(TypeError, match="sequence of int seeds"):
        run_ablation(synthetic_dir, tmp_path, rows, seeds=(0,), steps=1, threads=1, progress=False, row_seeds={"base": "10"})
    with pytest.raises(ValueError, match="not in the ablation"):
        run_ablation(synthetic_dir, tmp_path, rows, seeds=(0,), steps=1, threads=1, progress=False,
                     row_seeds={"typo": (0,)})


def test_cli_module_seeds_parsed(synthetic_dir, tmp_path, capsys):
    from pipeline.cli import main

    base = ["ablation", "--data", str(synthetic_dir), "--out", str(tmp_path)]
    for extra, message in ((["--configs=-spatial", "--module-seeds", "0,x"], "--module-seeds: expected comma-separated integers"),
                           (["--seeds", "0,0"], "--seeds: seed given twice"),
                           (["--configs", "flowad,baseline", "--module-seeds", "0"], "--configs has no module rows")):
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "runs").exists()


def test_cli_gives_module_rows_their_seeds_and_records_the_command(synthetic_dir, tmp_path, monkeypatch):
    """'modules' and '-module' rows get --module-seeds, the others --seeds; the recorded command is
    the one typed, also through `python -m perception.ablation`."""
    import perception.ablation as ablation

    seen = {}
    monkeypatch.setattr(ablation, "run_ablation", lambda data, out, **kw: seen.update(kw) or (tmp_path / "ablation.md").write_text("x"))
    for configs, module_rows in (("flowad,-spatial,+multi_level", 2), ("baseline,modules", 8)):
        args = ["--data", str(synthetic_dir), "--out", str(tmp_path), f"--configs={configs}", "--seeds", "0,1",
                "--module-seeds", "0"]
        assert ablation.main(args) == 0
        names = [n if isinstance(n, str) else n[0] for n in seen["configs"]]
        assert len(names) == 1 + module_rows
        assert seen["seeds"] == (0, 1)
        assert set(seen["row_seeds"]) == set(names[1:]) and set(seen["row_seeds"].values()) == {(0,)}
        assert seen["command"] == "egoflow ablation " + " ".join(args)


def test_ship_from_ablation_writes_a_loadable_checkpoint_with_the_ablation_numbers(small_config, synthetic_dir, tmp_path):
    from perception.model import load_checkpoint
    from perception.ship import ShipError, ship_from_ablation
    from pipeline.cli import main

    rows = [("full", small_config), ("base", baseline_config(small_config))]
    res = run_ablation(synthetic_dir, tmp_path / "abl", rows, seeds=(0,), steps=1, threads=1, bench_frames=3, progress=False,
                       command="egoflow ablation ...")
    def toml(cfg, path):
        val = lambda v: str(v).lower() if isinstance(v, bool) else (f"[{', '.join(map(repr, v))}]" if isinstance(v, tuple) else repr(v))
        path.write_text("".join(f"[{sec}]\n" + "".join(f"{k} = {val(v)}\n" for k, v in vars(getattr(cfg, sec)).items())
                                for sec in ("model", "flow", "loss", "train")))
        return str(path)

    full_toml = toml(small_config, tmp_path / "full.toml")
    with pytest.raises(ShipError, match="not the config"):
        ship_from_ablation(tmp_path / "abl", "full", tmp_path / "x", small_dir=synthetic_dir,
                           config_file=toml(baseline_config(small_config), tmp_path / "base.toml"))
    man = ship_from_ablation(tmp_path / "abl", "full", tmp_path / "ckpt", small_dir=synthetic_dir, config_file=full_toml)
    saved = json.loads((tmp_path / "ckpt" / "manifest.json").read_text())
    assert saved == json.loads(json.dumps(man))
    assert saved["metrics"]["held_out"]["detection"]["mAP"] == res["rows"]["full"]["mAP"]["values"][0]
    assert saved["metrics"]["latency"]["ratio"] == round(res["rows"]["full"]["latency_ratio"], 3)
    assert saved["commands"]["ablation"] == "egoflow ablation ..." and saved["seeds"]["train"] == 0
    assert f"--config {full_toml}" in saved["commands"]["train"] and "--epochs 1000" in saved["commands"]["train"]
    assert saved["commands"]["dataset"].endswith(f"--out {synthetic_dir}")
    # A run trained beforehand on another thread count: the train command names the run's own.
    summary_path = tmp_path / "abl" / "runs" / "full_s0" / "train_summary.json"
    summary_path.write_text(json.dumps({**json.loads(summary_path.read_text()), "threads": 2}))
    man = ship_from_ablation(tmp_path / "abl", "full", tmp_path / "ckpt", small_dir=synthetic_dir, config_file=full_toml)
    assert man["commands"]["train"].endswith("--threads 2") and saved["commands"]["train"].endswith("--threads 1")
    assert "2 torch thread(s) in this run's training" in man["notes"]
    model, _ = load_checkpoint(tmp_path / "ckpt" / "model.pt")
    assert model.config == small_config
    with pytest.raises(ShipError, match="no row 'typo'"):
        ship_from_ablation(tmp_path / "abl", "typo", tmp_path / "x", small_dir=synthetic_dir)
    with pytest.raises(ShipError, match="no seed 3"):
        ship_from_ablation(tmp_path / "abl", "full", tmp_path / "x", seed=3, small_dir=synthetic_dir)
    assert main(["ship", "--ablation", str(tmp_path / "nothing"), "--row", "full", "--dest", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_latencies_refuse_rows_with_different_camera_rigs():
    import dataclasses

    from perception.ablation import _latencies
    from perception.config import PerceptionConfig
    from perception.model import FlowADModel

    cfg = PerceptionConfig()
    small = cfg.replace(model=dataclasses.replace(cfg.model, image_height=32, image_width=64))
    with pytest.raises(ValueError, match="one camera rig"):
        _latencies({"a": FlowADModel(cfg), "b": FlowADModel(small)}, frames=1, threads=1)
