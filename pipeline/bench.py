"""`egoflow bench`: the performance suite. Each case is measured side by side in one run and
reported as medians and p95 in ms; a case whose component does not exist yet is absent."""

from __future__ import annotations

import json
import platform
from pathlib import Path

import numpy as np

from pipeline.results import package_versions, write_json


def _stats(values_ms: list[float]) -> tuple[float, float]:
    arr = np.asarray(values_ms, dtype=float)
    return float(np.median(arr)), float(np.percentile(arr, 95))


def machine_description() -> dict:
    """What the timings depend on beside the code: the CPU's model (platform.processor() is
    empty on Linux, so /proc/cpuinfo's), its core count, and the instruction set torch's kernels
    use (AVX2 or AVX512): stop 36's and 37's machine, an AMD EPYC with AVX2, ran the same
    perception forward 3-4x slower than stops 24-30 had measured (egoflow bench)."""
    import os

    import torch

    model = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    return {"platform": platform.platform(), "processor": model, "cpu_count": os.cpu_count(),
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}


def bench_closed_loop(stack: str, scenario: str = "highway", seed: int = 0, steps: int = 150) -> dict:
    """Per-frame stack latency and simulator step time from one real closed-loop episode."""
    from pipeline.evaluate import load_stack_config
    from pipeline.stacks import build_stack
    from sims.runner import run_episode
    from sims.scenarios import get_scenario

    agent = build_stack(stack, load_stack_config(None, ()))
    record = run_episode(get_scenario(scenario), agent, seed, sensor_fn=getattr(agent, "sensor_fn", None), max_steps=steps)
    total = [f.latency_ms["total"] for f in record.frames]
    sim = [f.latency_ms["sim"] for f in record.frames]
    step_med, step_p95 = _stats(total)
    sim_med, sim_p95 = _stats(sim)
    return {
        "stack": {"name": stack, "scenario": scenario, "frames": len(total), "step_median_ms": step_med, "step_p95_ms": step_p95},
        "sim": {"scenario": scenario, "step_median_ms": sim_med, "step_p95_ms": sim_p95},
    }


def bench_switch(off: tuple[str, ...], on: tuple[str, ...], scenario: str, seed: int = 0, steps: int = 150,
                 repeats: int = 2, stages: tuple[str, ...] = ("total", "tracker"), events: tuple[str, ...] = ()) -> dict:
    """What a config switch costs the `full` step: the same episode with the `off` and the `on`
    overrides (--set KEY=VALUE strings), taking turns (off, on, off, on, ...), so both see the
    machine of the same minutes. The runs' plans differ (a switch changes what the MPC sees), so
    the step ratio is the whole stack's; each stage in `stages` is reported too (medians and
    p95 in ms, frames of each setting: an episode may end early under one of them), and for each
    text in `events` the frames of each setting with an event containing it (whether the switch
    acted on this episode). same_driving: whether every repeat's two runs issued the same
    controls frame by frame (a switch that changes only how fast the stack runs keeps it)."""
    from pipeline.evaluate import load_stack_config
    from pipeline.stacks import build_stack
    from sims.runner import run_episode
    from sims.scenarios import get_scenario

    frames: dict[str, dict[str, list[float]]] = {key: {stage: [] for stage in stages} for key in ("off", "on")}
    event_frames = {key: {text: 0 for text in events} for key in ("off", "on")}
    same_driving = True
    for _ in range(repeats):
        controls = {}
        for key, overrides in (("off", off), ("on", on)):
            agent = build_stack("full", load_stack_config(None, overrides))
            record = run_episode(get_scenario(scenario), agent, seed, sensor_fn=agent.sensor_fn, max_steps=steps)
            controls[key] = [f.control for f in record.frames]
            for stage in stages:
                frames[key][stage].extend(f.latency_ms[stage] for f in record.frames if stage in f.latency_ms)
            for text in events:
                event_frames[key][text] += sum(any(text in e for e in f.events) for f in record.frames)
        same_driving = same_driving and controls["off"] == controls["on"]
    out: dict = {"scenario": scenario, "seed": seed, "frames_each": len(frames["on"]["total"]),
                 "frames_off": len(frames["off"]["total"]), "same_driving": same_driving}
    for key in ("off", "on"):
        for stage in stages:
            med, p95 = _stats(frames[key][stage])
            out[f"{key}_{stage}_median_ms"], out[f"{key}_{stage}_p95_ms"] = med, p95
    out["step_ratio_median"] = out["on_total_median_ms"] / out["off_total_median_ms"]
    for key in ("off", "on"):
        for text in events:
            out[f"{key}_frames_with:{text}"] = event_frames[key][text]
    return out


def bench_threads_switch(scenario: str = "highway", seed: int = 0, steps: int = 150, repeats: int = 2) -> dict:
    """What the perception's auto thread count (`perception.threads` = 0, the default: every core,
    one episode at a time) saves the `full` step against one thread (`bench_switch`), and whether
    the driving is the same (it should be: the detections do not depend on the thread count)."""
    from pipeline.stacks import perception_threads

    out = bench_switch(("perception.threads=1",), ("perception.threads=0",), scenario, seed, steps, repeats,
                       stages=("total", "perception"))
    return {"auto_threads": perception_threads(0)} | out


def bench_crossing_switch(scenario: str = "intersection-left", seed: int = 0, steps: int = 150, repeats: int = 2) -> dict:
    """What `perception.crossing_worst_case` costs the `full` step (`bench_switch`; the tracker
    stage is where the switch runs)."""
    return bench_switch(("perception.crossing_worst_case=false",), ("perception.crossing_worst_case=true",),
                        scenario, seed, steps, repeats)


def bench_lane_change_switches(scenario: str = "exit", seed: int = 0, steps: int = 150, repeats: int = 2) -> dict:
    """What stop 35's two switches cost the `full` step together (`bench_switch`):
    `run.settle_lane_changes` runs in the tracker stage, `mpc.hold_lane_change` in the planner's.
    `exit`: lane changes on a multi-lane road, where both act (on `highway-dense` seed 0 the run
    with them off crashes at frame 78, too few frames to compare)."""
    keys = ("run.settle_lane_changes", "mpc.hold_lane_change")
    return bench_switch(tuple(f"{k}=false" for k in keys), tuple(f"{k}=true" for k in keys), scenario, seed, steps, repeats,
                        stages=("total", "tracker", "planner"))


def bench_ego_overlap_switch(scenario: str = "highway", seed: int = 361, steps: int = 150, repeats: int = 2) -> dict:
    """What `perception.clear_ego_overlap` (stop 36) costs the `full` step (`bench_switch`; it
    runs in the tracker stage). `highway` seed 361: with the switch off, stop 36's run of it gave
    the MPC a box overlapping the ego on frames 87-94; the frames where that happened here, and
    where a box was moved, are counted."""
    return bench_switch(("perception.clear_ego_overlap=false",), ("perception.clear_ego_overlap=true",), scenario, seed, steps,
                        repeats, events=("overlaps the ego", "obstacle_moved_off_ego"))


def bench_near_field_switch(scenario: str = "highway-dense", seed: int = 369, steps: int = 150, repeats: int = 2) -> dict:
    """What the near-field threshold (`perception.near_range_m` = 15 m, stop 37) costs the
    `full` step (`bench_switch`; the filter runs in the tracker stage, and the tracker gets the
    near field's fainter detections too). `highway-dense` seed 369: stop 36's run of it crashed
    after a car 9 m ahead the detector scored under the far-field threshold; the frames with a
    detection offered to the tracker only for being near are counted."""
    return bench_switch(("perception.near_range_m=0",), ("perception.near_range_m=15",), scenario, seed, steps,
                        repeats, events=("near_field_detection",))


def bench_steering_switch(scenario: str = "highway", seed: int = 0, steps: int = 150, repeats: int = 2) -> dict:
    """What `steering = "plan"` (stop 42's default: the plan's own first steering is commanded)
    costs the `full` step against `"pursuit"` (pure pursuit on the plan), `bench_switch`. Per
    frame the switch only picks the commanded steering (pure pursuit is computed only under
    `"pursuit"`), but the plans differ from the first frame the car steers differently, so the
    planner stage is reported too; same_driving is expected to be false."""
    return bench_switch(("steering=pursuit",), ("steering=plan",), scenario, seed, steps, repeats,
                        stages=("total", "planner"))


MPC_PROBLEMS = Path(__file__).resolve().parent.parent / "results" / "mpc_bench" / "problems.pkl"
MPC_RECORD_SCENARIOS = ("highway-dense", "merge", "roundabout", "intersection-left")
MPC_KEYS = ("sqp_osqp_median_ms", "sqp_osqp_p95_ms", "ipopt_median_ms", "ipopt_p95_ms", "speedup_median", "speedup_p95",
            "objective_gap_rel", "max_violation", "problems")


def bench_mpc(quick: bool = False, problems_path: Path | None = None) -> dict:
    """SQP+OSQP against IPOPT on the same NLPs, replayed from closed-loop `mpc-gt` runs
    (benchmarks.mpc_bench.run_mpc_bench). Problems: `problems_path` (default
    results/mpc_bench/problems.pkl) when it exists, else recorded fresh (seed 0, 40 frames of
    each of MPC_RECORD_SCENARIOS; 20 in quick mode) and saved there for the next run. quick
    replays only the first 2 s of each recorded episode (order kept, so warm starts are as in
    closed loop). Returns the DESIGN keys first, then the bench's other fields."""
    from benchmarks.mpc_bench import load_problems, record_closed_loop_problems, run_mpc_bench, save_problems
    from pipeline.evaluate import load_stack_config

    stack_cfg = load_stack_config(None, ())
    path = Path(problems_path) if problems_path is not None else MPC_PROBLEMS
    if path.is_file():
        problems, source = load_problems(path), str(path)
    else:
        steps = 20 if quick else 40
        problems = record_closed_loop_problems(MPC_RECORD_SCENARIOS, [0], steps, stack_cfg)
        source = f"recorded now: {','.join(MPC_RECORD_SCENARIOS)} seed 0, {steps} frames each"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            save_problems(path, problems)
        except OSError:
            pass
    if quick:
        problems = [p for p in problems if p.time_s < 2.0 - 1e-9]
    res = run_mpc_bench(problems, stack_cfg.mpc)
    return {k: res[k] for k in MPC_KEYS} | {k: v for k, v in res.items() if k not in MPC_KEYS} | {"source": source}


def run_bench(out: Path, quick: bool = False) -> dict:

    out.mkdir(parents=True, exist_ok=True)
    result: dict = {"machine": machine_description(), "versions": package_versions()}
    from benchmarks.camera_bench import run_camera_bench
    from sims.camera import CameraRigConfig

    cam = run_camera_bench(n_frames=50 if quick else 200)
    result["camera"] = {"render_median_ms": cam["render_median_ms"], "render_p95_ms": cam["render_p95_ms"]}
    # Anti-aliasing (camera.supersample = 3: 9 rays per pixel) is the simulator's cost, not the stack's.
    cam3 = run_camera_bench(n_frames=50 if quick else 200, config=CameraRigConfig(supersample=3))
    result["camera"] |= {"supersample3_render_median_ms": cam3["render_median_ms"],
                         "supersample3_render_p95_ms": cam3["render_p95_ms"]}
    from benchmarks.tracker_bench import run_smoothing_bench, run_tracker_bench

    result["tracker"] = run_tracker_bench(frames=100 if quick else 300)
    result["smoothing"] = run_smoothing_bench(50 if quick else 300)
    from benchmarks.perception_bench import run_perception_bench

    perc = run_perception_bench(20 if quick else 200)
    kept = ("flow_median_ms", "baseline_median_ms", "ratio", "paired_ratio_median", "paired_ratio_ci95", "frames", "weights",
            "images")
    result["perception"] = {k: perc[k] for k in kept if k in perc} | {k: v for k, v in perc.items() if k.endswith("p95_ms")}
    result["mpc"] = bench_mpc(quick=quick)
    from pipeline.evaluate import best_available_stack

    best = best_available_stack()
    result.update(bench_closed_loop(best, steps=40 if quick else 150))
    if best == "full":
        result["threads_switch"] = bench_threads_switch(steps=40 if quick else 150, repeats=1 if quick else 2)
        result["crossing_switch"] = bench_crossing_switch(steps=40 if quick else 150, repeats=1 if quick else 2)
        result["lane_change_switches"] = bench_lane_change_switches(steps=40 if quick else 150, repeats=1 if quick else 2)
        result["ego_overlap_switch"] = bench_ego_overlap_switch(steps=40 if quick else 150, repeats=1 if quick else 2)
        result["near_field_switch"] = bench_near_field_switch(steps=40 if quick else 150, repeats=1 if quick else 2)
        result["steering_switch"] = bench_steering_switch(steps=40 if quick else 150, repeats=1 if quick else 2)
    write_json(out / "bench.json", result)
    (out / "bench.md").write_text(markdown(result))
    return result


def markdown(result: dict) -> str:
    lines = ["| case | metric | value |", "|---|---|---|"]
    for case, values in result.items():
        if case in ("machine", "versions") or not isinstance(values, dict):
            continue
        for k, v in values.items():
            cell = f"{v:.3f}" if isinstance(v, float) else json.dumps(v) if isinstance(v, (dict, list)) else str(v)
            lines.append(f"| {case} | {k} | {cell} |")
    return "\n".join(lines) + "\n"
