"""compare: two tiny result folders give the tables and images; bad folders are named."""

import pytest

from pipeline.cli import main
from pipeline.compare import run_compare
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
