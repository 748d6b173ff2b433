"""compare: two tiny result folders give the tables and images; bad folders are named."""

import math
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.compare import bar_error, run_compare, wilson_interval
from pipeline.results import ResultsError


@pytest.fixture(scope="module")
def two_folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("cmp")
    folders = []
    for name, extra in (("a", []), ("b", ["--set", "idm.cruise_speed_mps=18"])):
        out = root / name
        assert main(["evaluate", "--stack", "idm", "--scenario", "highway", "--episodes", "2", "--seed", "0", "--max-steps", "20", "--no-progress", "--out", str(out), *extra]) == 0
        folders.append(out)
    return folders


def test_compare_writes_tables_and_images(two_folders, tmp_path):
    comp = run_compare(two_folders, tmp_path / "c")
    assert [s["episodes"] for s in comp["stacks"]] == [2, 2]
    md = (tmp_path / "c" / "comparison.md").read_text()
    assert "collision_rate" in md and "±" in md
    for name in ("comparison.html", "metrics_bars.png", "fcp_diamond.png", "latency_stages.png", "overlay_highway.png"):
        assert (tmp_path / "c" / name).stat().st_size > 0
    assert "crashed episodes, all scenarios" in md
    for s in comp["stacks"]:
        c = s["crashes"]
        assert c["episodes"] == 2 and c["crashed"] == round(s["rows"]["all"]["collision_rate"]["mean"] * 2)
        assert f"| {c['crashed']} / 2 |" in md
    # Lower cruise speed shows up as lower mean speed.
    a, b = comp["stacks"]
    assert b["rows"]["all"]["mean_speed"]["mean"] < a["rows"]["all"]["mean_speed"]["mean"]


def test_bad_folders_are_named(two_folders, tmp_path, capsys):
    with pytest.raises(ResultsError, match="nowhere"):
        run_compare([tmp_path / "nowhere"], tmp_path / "o")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "summary.json").write_text("{not json")
    (broken / "episodes.jsonl").write_text("")
    assert main(["compare", str(two_folders[0]), str(broken), "--out", str(tmp_path / "o2")]) != 0
    err = capsys.readouterr().err
    assert "summary.json" in err and "malformed" in err
    assert not (tmp_path / "o2").exists()


def test_wilson_interval_closed_forms():
    # No events: the upper end is z^2 / (n + z^2); all events: the mirror image.
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and math.isclose(hi, 1.96**2 / (10 + 1.96**2), rel_tol=1e-12)
    lo2, hi2 = wilson_interval(10, 10)
    assert math.isclose(lo2, 1 - hi, rel_tol=1e-12) and hi2 == 1.0
    # 5 of 80 (the scale of a closed-loop comparison): a wide interval around the rate,
    # 0.0270-0.1381 (worked by hand from the formula).
    lo, hi = wilson_interval(5, 80)
    assert lo < 5 / 80 < hi and math.isclose(lo, 0.02699, abs_tol=1e-4) and math.isclose(hi, 0.13811, abs_tol=1e-4)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError, match="0 <= k <= n"):
        wilson_interval(3, 2)


def test_rate_bars_use_the_wilson_interval_and_never_run_below_zero():
    # 2 crashes in 80 episodes: mean +- 1.96 sd / sqrt(n) would reach below 0 (0.025 - 0.034).
    row = {"mean": 2 / 80, "std": math.sqrt(2 / 80 * 78 / 80), "ci95": 1.96 * math.sqrt(2 / 80 * 78 / 80) / math.sqrt(80), "n": 80}
    below, above = bar_error(row, "collision_rate")
    lo, hi = wilson_interval(2, 80)
    assert math.isclose(row["mean"] - below, lo) and math.isclose(row["mean"] + above, hi) and lo > 0
    assert row["mean"] - row["ci95"] < 0
    # Other metrics keep the symmetric normal interval; an empty row has none.
    assert bar_error(row, "route_completion") == (row["ci95"], row["ci95"])
    assert bar_error({"mean": None, "std": None, "ci95": None, "n": 0}, "collision_rate") == (0.0, 0.0)
    # No event: nothing below the mean, the Wilson upper end above it; every rate takes this path.
    zero = {"mean": 0.0, "std": 0.0, "ci95": 0.0, "n": 80}
    for metric in ("collision_rate", "offroad_rate", "comfort_rate"):
        assert bar_error(zero, metric) == (0.0, wilson_interval(0, 80)[1])


def test_folders_joined_with_plus_are_pooled_into_one_column(two_folders, tmp_path, monkeypatch):
    """Seed chunks of one stack run apart pool into one column: their episodes together, each
    trace read from its own folder, the latency from every frame; the same episode twice, two
    stacks or two configs are refused."""
    import json
    import shutil

    import pipeline.compare as compare

    more = tmp_path / "a_seed2"
    assert main(["evaluate", "--stack", "idm", "--scenario", "highway", "--episodes", "2", "--seed", "2", "--max-steps", "20",
                 "--no-progress", "--out", str(more)]) == 0
    read = []
    real_load_trace = compare.load_trace
    monkeypatch.setattr(compare, "load_trace", lambda folder, e: read.append((Path(folder), e["seed"])) or real_load_trace(folder, e))
    # The overlay's common seed (0) lies in the pooled column's second folder.
    assert main(["compare", f"{more}+{two_folders[0]}", str(two_folders[1]), "--out", str(tmp_path / "pooled")]) == 0
    comp = json.loads((tmp_path / "pooled" / "comparison.json").read_text())
    pooled, single = comp["stacks"]
    assert pooled["episodes"] == 4 and single["episodes"] == 2
    assert pooled["crashes"]["episodes"] == 4
    assert pooled["folder"] == f"{more}+{two_folders[0]}" and pooled["label"] == "a_seed2 +1"
    assert (Path(two_folders[0]), 0) in read and (Path(more), 0) not in read
    # The pooled latency is that of all frames: between the two folders' own medians.
    meds = [json.loads((f / "summary.json").read_text())["latency_ms"]["total"]["median"] for f in (more, two_folders[0])]
    assert min(meds) <= pooled["latency_ms"]["total"]["median"] <= max(meds)
    assert (tmp_path / "pooled" / "overlay_highway.png").stat().st_size > 0
    twin = tmp_path / "a_again"
    shutil.copytree(two_folders[0], twin)
    with pytest.raises(ResultsError, match="highway seed 0 is in both"):
        run_compare([(two_folders[0], twin)], tmp_path / "dup")
    with pytest.raises(ResultsError, match=r"different configs .*idm\.cruise_speed_mps"):
        run_compare([(more, two_folders[1])], tmp_path / "configs")  # idm.cruise_speed_mps differs
    # A folder written before `camera.supersample` existed pools with a new one (one ray per pixel).
    older = tmp_path / "older"
    shutil.copytree(two_folders[0], older)
    summary = json.loads((older / "summary.json").read_text())
    del summary["config"]["camera"]["supersample"]
    (older / "summary.json").write_text(json.dumps(summary))
    assert main(["compare", f"{more}+{older}", "--out", str(tmp_path / "old_and_new")]) == 0
    other = tmp_path / "other_stack"
    shutil.copytree(more, other)
    summary = json.loads((other / "summary.json").read_text())
    (other / "summary.json").write_text(json.dumps({**summary, "stack": "mpc-gt"}))
    with pytest.raises(ResultsError, match="pools different stacks"):
        run_compare([(two_folders[0], other)], tmp_path / "mixed")
    for out in ("dup", "configs", "mixed"):
        assert not (tmp_path / out).exists()
    # An existing folder whose name holds a '+' is one folder.
    plus = tmp_path / "x+y"
    shutil.copytree(more, plus)
    assert compare.parse_group(str(plus)) == (plus,)
    with pytest.raises(ResultsError, match="names no result folder"):
        compare.parse_group("+")


def test_steering_counts_only_for_the_stacks_it_changes():
    """A summary written before `steering` existed counts as "pursuit" (what every MPC stack
    did then); for idm and learned, which ignore the key, it is no part of the config at all,
    so their old and new seed chunks pool (and resume)."""
    from pipeline.results import normalised_run_config

    old, new = {"smoothing": True}, {"smoothing": True, "steering": "plan"}
    assert normalised_run_config(old, ("mpc-gt",)) == {"smoothing": True, "steering": "pursuit"}
    assert normalised_run_config(old, ("mpc-gt",)) != normalised_run_config(new, ("mpc-gt",))
    for stack in ("idm", "learned"):
        assert normalised_run_config(old, (stack,)) == normalised_run_config(new, (stack,)) == {"smoothing": True}
    # Comparing two stacks, a key either side ignores is dropped from both (the stack is named).
    assert normalised_run_config(new, ("idm", "mpc-gt")) == normalised_run_config(old, ("idm", "mpc-gt"))
