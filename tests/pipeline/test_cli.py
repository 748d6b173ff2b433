"""The evaluate CLI: argument errors (one line, non-zero, nothing written), result contract,
determinism and resume."""

import json
import subprocess
import sys

import pytest

from pipeline.cli import main

CONTRACT_EPISODE_KEYS = {"scenario", "seed", "stack", "steps", "crashed", "crash_step", "offroad", "route_completion", "progress_m", "commands", "latency_ms"}
CONTRACT_METRICS = {"collision_rate", "fcp_diamond", "fcp_diamond_s", "route_completion", "progress_m", "mean_speed", "comfort_rate", "min_ttc_s", "offroad_rate", "driving_score"}


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--stack", "nope", "--scenario", "highway", "--episodes", "1", "--seed", "0"], "unknown stack 'nope'"),
        (["--stack", "idm", "--scenario", "moon", "--episodes", "1", "--seed", "0"], "unknown scenario 'moon'"),
        (["--stack", "idm", "--scenario", "highway", "--episodes", "-2", "--seed", "0"], "--episodes must be >= 1"),
        (["--stack", "idm", "--scenario", "highway", "--episodes", "1", "--seed", "0", "--set", "idm.nope=1"], "unknown config key 'idm.nope'"),
        (["--stack", "idm", "--scenario", "highway", "--episodes", "1", "--seed", "0", "--set", "idm"], "malformed --set"),
        (["--stack", "idm", "--scenario", "highway", "--episodes", "x", "--seed", "0"], "--episodes"),
        (["--stack", "idm", "--scenario", "highway", "--episodes", "1", "--seed", "0", "--config", "missing.toml"], "missing.toml"),
    ],
)
def test_bad_arguments_fail_cleanly(tmp_path, capsys, args, needle):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) if "x" in args else _no_raise():
        rc = main(["evaluate", *args, "--out", str(out)])
        assert rc != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists(), "nothing may be written on a bad argument"


class _no_raise:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _evaluate(out, *extra):
    return main(["evaluate", "--stack", "idm", "--scenario", "highway,merge", "--episodes", "2", "--seed", "0", "--max-steps", "25", "--no-progress", "--out", str(out), *extra])


def test_contract_determinism_and_resume(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert _evaluate(a) == 0
    assert _evaluate(b, "--workers", "2") == 0
    episodes = [json.loads(l) for l in (a / "episodes.jsonl").read_text().splitlines()]
    assert len(episodes) == 4
    for e in episodes:
        assert CONTRACT_EPISODE_KEYS <= set(e)
        for c in e["commands"]:
            assert {"command", "step", "response_frames"} <= set(c) and set(c["response_frames"]) == {"q1", "q2", "q3"}
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert {"stack", "scenarios", "episodes", "seed", "versions", "metrics", "latency_ms", "per_scenario"} <= set(sa)
    assert CONTRACT_METRICS <= set(sa["metrics"])
    assert set(sa["metrics"]["fcp_diamond"]) == {"q1", "q2", "q3", "avg"}
    for stage in ("perception", "tracker", "planner", "smoothing", "total"):
        assert set(sa["latency_ms"][stage]) == {"median", "p95"}
    assert sa["metrics"] == sb["metrics"], "same seeds must give identical metrics (also in parallel)"
    # Every episode names the code that ran it (also in worker processes); the summary lists them.
    codes = {e["egoflow_code"] for e in episodes}
    assert len(codes) == 1 and sa["code_versions"] == sb["code_versions"] == sorted(codes)
    assert sa["versions"]["egoflow_code"] == next(iter(codes))
    assert (a / "report.html").exists() and list(a.glob("*.gif"))
    # Resume: a rerun into the same folder adds nothing and keeps the same summary.
    before = (a / "episodes.jsonl").read_text()
    assert _evaluate(a) == 0
    assert (a / "episodes.jsonl").read_text() == before
    # An interrupted run (one episode missing) is completed without duplicates.
    lines = before.splitlines()
    (a / "episodes.jsonl").write_text("\n".join(lines[:-1]) + "\n")
    assert _evaluate(a) == 0
    after = [json.loads(l) for l in (a / "episodes.jsonl").read_text().splitlines()]
    assert sorted((e["scenario"], e["seed"]) for e in after) == sorted((e["scenario"], e["seed"]) for e in episodes)
    assert json.loads((a / "summary.json").read_text())["metrics"] == sa["metrics"]
    # Resuming with other settings would mix two runs' episodes: refused, nothing written.
    kept = (a / "episodes.jsonl").read_text()
    assert _evaluate(a, "--set", "idm.cruise_speed_mps=20") == 2
    assert _evaluate(a, "--max-steps", "30") == 2
    assert (a / "episodes.jsonl").read_text() == kept


def test_resume_into_another_runs_folder_names_the_difference(tmp_path, capsys):
    out = tmp_path / "a"
    assert main(["evaluate", "--stack", "idm", "--scenario", "highway", "--episodes", "1", "--seed", "0", "--max-steps", "5",
                 "--no-progress", "--out", str(out)]) == 0
    assert json.loads((out / "run.json").read_text())["stack"] == "idm"
    capsys.readouterr()
    rc = main(["evaluate", "--stack", "mpc-gt", "--scenario", "highway", "--episodes", "1", "--seed", "0", "--max-steps", "5",
               "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "holds episodes of another run: stack ('idm' -> 'mpc-gt')" in err[0], err


def _old_folder(out, *keys: str, stack: str = "idm") -> tuple[list[str], dict]:
    """A short run of `stack` into `out` whose run.json then loses the config keys
    ("section.key", or a top-level "key"), as a folder written before they existed; its
    arguments and that run.json."""
    args = ["evaluate", "--stack", stack, "--scenario", "highway", "--episodes", "1", "--seed", "0", "--max-steps", "5",
            "--no-progress", "--out", str(out)]
    assert main(args) == 0
    run = json.loads((out / "run.json").read_text())
    for key in keys:
        if "." in key:
            section, name = key.split(".")
            del run["config"][section][name]
        else:
            del run["config"][key]
    (out / "run.json").write_text(json.dumps(run))
    return args, run


def test_folder_written_before_a_config_key_existed_resumes(tmp_path, capsys):
    """A run.json from before `camera.supersample` and `run.ground_truth_crossing_modes` existed
    counts as one ray per pixel and no ground-truth modes: the same command resumes into it, and
    another value is refused naming the key."""
    out = tmp_path / "a"
    args, run = _old_folder(out, "camera.supersample", "run.ground_truth_crossing_modes")
    kept = (out / "episodes.jsonl").read_text()
    assert main(args) == 0
    assert (out / "episodes.jsonl").read_text() == kept
    (out / "run.json").write_text(json.dumps(run))
    capsys.readouterr()
    assert main(args + ["--set", "camera.supersample=2"]) == 2
    err = capsys.readouterr().err
    assert "camera.supersample (1 -> 2)" in err, err


@pytest.mark.parametrize("key", ["tracker.yaw_flip_correction", "tracker.report_first_frame", "mpc.hold_lane_change",
                                 "run.settle_lane_changes", "perception.clear_ego_overlap"])
def test_folder_written_before_a_switch_ran_without_it(tmp_path, capsys, key):
    """`tracker.yaw_flip_correction` (stop 33), `tracker.report_first_frame` (stop 34),
    `mpc.hold_lane_change` and `run.settle_lane_changes` (stop 35), `perception.clear_ego_overlap`
    (stop 36) are on by default since they
    exist; a folder written before ran without them, so today's default is another run (refused,
    naming the key) and the switch set off resumes."""
    out = tmp_path / "a"
    args, run = _old_folder(out, key)
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{key} (False -> True)" in err, err
    (out / "run.json").write_text(json.dumps(run))
    kept = (out / "episodes.jsonl").read_text()
    assert main(args + ["--set", f"{key}=false"]) == 0
    assert (out / "episodes.jsonl").read_text() == kept


def test_folder_written_before_the_steering_switch_steered_by_pure_pursuit(tmp_path, capsys):
    """`steering` (stop 42) defaults to "plan"; an MPC stack's folder written before it existed
    steered by pure pursuit: today's default is refused naming the key, `--set steering=pursuit`
    resumes."""
    out = tmp_path / "a"
    args, run = _old_folder(out, "steering", stack="mpc-gt")
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "steering ('pursuit' -> 'plan')" in err, err
    (out / "run.json").write_text(json.dumps(run))
    kept = (out / "episodes.jsonl").read_text()
    assert main(args + ["--set", "steering=pursuit"]) == 0
    assert (out / "episodes.jsonl").read_text() == kept


def test_an_idm_folder_from_before_the_steering_switch_resumes_under_any_setting(tmp_path):
    """idm steers by its plan whatever `steering` says, so the key is not part of its runs'
    identity: an old idm folder resumes under today's default and under "pursuit"."""
    out = tmp_path / "a"
    args, _ = _old_folder(out, "steering")
    kept = (out / "episodes.jsonl").read_text()
    assert main(args) == 0
    assert main(args + ["--set", "steering=pursuit"]) == 0
    assert (out / "episodes.jsonl").read_text() == kept


def test_a_folder_resumes_with_another_perception_thread_count(tmp_path):
    """perception.threads changes how fast a run goes, not what it computes
    (`pipeline.results.EXECUTION_ONLY_KEYS`): a folder written with one thread (stop 38's
    default) resumes under today's auto, and with any other count."""
    out = tmp_path / "a"
    args, run = _old_folder(out)
    run["config"]["perception"]["threads"] = 1
    (out / "run.json").write_text(json.dumps(run))
    kept = (out / "episodes.jsonl").read_text()
    assert main(args) == 0
    assert main(args + ["--set", "perception.threads=2"]) == 0
    assert (out / "episodes.jsonl").read_text() == kept


def test_the_perceptions_thread_count_is_recorded_per_episode_and_in_the_summary(tmp_path):
    """perception.threads = 0 (auto) resolves per machine and --workers, so the count each
    episode ran with is written beside its latency; a stack without a network records none."""
    from pipeline.stacks import perception_threads

    args = ["evaluate", "--scenario", "highway", "--episodes", "1", "--seed", "0", "--max-steps", "3", "--no-progress"]
    for stack, extra, want in (("full", [], perception_threads(0)), ("full", ["--set", "perception.threads=1"], 1),
                               ("idm", [], None)):
        out = tmp_path / f"{stack}{len(extra)}"
        assert main(args + ["--stack", stack, "--out", str(out), *extra]) == 0
        (episode,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
        assert episode["torch_threads"] == want
        assert json.loads((out / "summary.json").read_text())["torch_threads"] == ([] if want is None else [want])


def test_console_script_exit_code(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "evaluate", "--stack", "idm", "--scenario", "highway", "--episodes", "0", "--seed", "0", "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode != 0
    assert proc.stderr.strip().count("\n") == 0 and "--episodes" in proc.stderr
