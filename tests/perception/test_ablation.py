"""`run_ablation` writes ablation.md/json with one row per config and reuses finished runs."""

from __future__ import annotations

import json

from perception.ablation import module_ablation_configs, resolve_config, run_ablation
from perception.config import baseline_config


def test_run_ablation_tiny(small_config, synthetic_dir, tmp_path):
    rows = [("full", small_config), ("base", baseline_config(small_config))]
    res = run_ablation(synthetic_dir, tmp_path, rows, seeds=(0,), steps=1, threads=1, bench_frames=3, progress=False)
    assert set(res["rows"]) == {"full", "base"} and res["baseline_row"] == "base"
    assert res["rows"]["base"]["latency_ratio"] == 1.0
    md = (tmp_path / "ablation.md").read_text()
    assert "| full |" in md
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
