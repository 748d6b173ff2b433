"""`egoflow evaluate`: run a stack over scenarios x seeded episodes, resumably, in parallel.

Everything is validated before the output folder is touched; each finished episode lands in
episodes.jsonl (atomically) with its trace; summary.json and report.html are written at the end.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import multiprocessing as mp
import sys
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from pipeline.config import ConfigError, apply_overrides, from_dict, located_error, read_toml, to_dict
from pipeline.results import (
    EpisodeLog,
    code_version,
    describe_differences,
    episode_key,
    episode_summary,
    episode_trace,
    normalised_run_config,
    summarize,
    write_json,
)
from pipeline.stacks import StackConfig, build_stack, perception_threads, validate_stack_name
from sims.runner import run_episode
from sims.scenarios import FREQUENCY_HZ, get_scenario

DEFAULT_STACK_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "stack" / "default.toml"


@dataclass(frozen=True)
class EvaluateRequest:
    stack: str
    scenarios: tuple[str, ...]
    episodes: int
    seed: int
    out: Path
    workers: int = 1
    config_path: Path | None = None
    overrides: tuple[str, ...] = ()
    ray_address: str | None = None
    max_steps: int | None = None


PLANNER_COSTS_DIR = DEFAULT_STACK_CONFIG.parent.parent / "planner"


def load_stack_config(path: Path | None, overrides: tuple[str, ...]) -> StackConfig:
    """The stack file (default configs/stack/default.toml), --set overrides, and the cost set it
    names (configs/planner/<planner_costs>.toml) under the file's own [mpc] refinements."""
    if path is None and DEFAULT_STACK_CONFIG.is_file():
        path = DEFAULT_STACK_CONFIG
    data = read_toml(path) if path is not None else {}
    data = apply_overrides(data, list(overrides))
    costs = data.get("planner_costs", "comfortable")
    if not isinstance(costs, str):
        raise ConfigError(f"planner_costs: expected the name of a file in {PLANNER_COSTS_DIR}")
    costs_file = PLANNER_COSTS_DIR / f"{costs}.toml"
    if not costs_file.is_file():
        known = ", ".join(sorted(p.stem for p in PLANNER_COSTS_DIR.glob("*.toml")))
        raise ConfigError(f"planner_costs: no cost set '{costs}' (known: {known})")
    mpc = read_toml(costs_file)
    if "mpc" in data:
        if not isinstance(data["mpc"], dict):
            raise ConfigError("mpc: expected a table")
        mpc = _merge(mpc, data["mpc"])
    data["mpc"] = mpc
    try:
        return from_dict(StackConfig, data)
    except ConfigError as exc:
        raise located_error(exc, path, overrides, lambda: load_stack_config(path, ())) from None


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


BEST_FIRST = ("full", "mpc-gt", "idm")


def best_available_stack(config: StackConfig | None = None) -> str:
    """The most complete stack that can run here: `full` needs its perception checkpoint."""
    from pipeline.stacks import STACK_NAMES, full_stack_available

    config = config or load_stack_config(None, ())
    for name in BEST_FIRST:
        if name in STACK_NAMES and (name != "full" or full_stack_available(config)):
            return name
    return "idm"


def validate_run_arguments(scenarios: tuple[str, ...], episodes: int, seed: int, workers: int, max_steps: int | None) -> None:
    """The arguments evaluate and collect share; raises ValueError naming the bad one."""
    if not scenarios:
        raise ValueError("--scenario: give at least one scenario")
    for name in scenarios:
        get_scenario(name)
    if len(set(scenarios)) != len(scenarios):
        raise ValueError("--scenario: a scenario is listed twice")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1; got {episodes}")
    if seed < 0:
        raise ValueError(f"--seed must be >= 0; got {seed}")
    if workers < 1:
        raise ValueError(f"--workers must be >= 1; got {workers}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"--max-steps must be >= 1; got {max_steps}")


def validate(req: EvaluateRequest) -> StackConfig:
    """Every argument checked before anything is written; raises ValueError naming the problem."""
    validate_stack_name(req.stack)
    validate_run_arguments(req.scenarios, req.episodes, req.seed, req.workers, req.max_steps)
    if req.out.exists() and not req.out.is_dir():
        raise ValueError(f"--out {req.out} exists and is not a folder")
    config = load_stack_config(req.config_path, req.overrides)
    build_stack(req.stack, config)  # fails early on a stack that cannot be built (e.g. missing checkpoint)
    check_resumable(req.out, run_identity(req, config))
    return config


RUN_FILE = "run.json"


def run_identity(req: EvaluateRequest, config: StackConfig) -> dict:
    """What makes the episodes of one --out folder comparable: the stack, its whole config and
    the step cap (scenarios, seeds and episode counts may grow between resumed runs)."""
    return {"stack": req.stack, "max_steps": req.max_steps, "config": json.loads(json.dumps(to_dict(config)))}


def check_resumable(out: Path, identity: dict) -> None:
    """A rerun into a folder skips the episodes already there, so they must come from the same
    run: refuse a folder whose run.json names another stack, config or step cap. A run.json
    written before a config key existed counts as that key's old value, and keys that do not
    change what a run computes (perception.threads; `steering` for idm and learned) are not
    compared (`pipeline.results.normalised_run_config`)."""
    path = out / RUN_FILE
    if not path.exists():
        return
    try:
        before = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: unreadable ({exc}); move the folder away to start over") from None
    if not isinstance(before, dict):
        raise ValueError(f"{path}: not a run record (expected a JSON object); move the folder away to start over")
    stacks = (before.get("stack"), identity.get("stack"))
    before = {**before, "config": normalised_run_config(before.get("config"), stacks)}
    identity = {**identity, "config": normalised_run_config(identity.get("config"), stacks)}
    if before != identity:
        shown = describe_differences(before, identity)
        raise ValueError(f"--out {out} holds episodes of another run: {shown}; use another --out, or the same settings to resume")


def _job(stack: str, scenario: str, seed: int, config: StackConfig, max_steps: int | None):
    """One episode (runs in a worker process)."""
    code = code_version()  # before the stack loads anything (its first call fixes it for the process)
    agent = build_stack(stack, config)
    record = run_episode(get_scenario(scenario), agent, seed, sensor_fn=getattr(agent, "sensor_fn", None), max_steps=max_steps, stack_name=stack)
    summary = episode_summary(record)
    # The thread count the perception really ran with (`perception.threads` = 0 resolves per
    # machine and --workers); None for a stack without a network.
    summary["torch_threads"] = sys.modules["torch"].get_num_threads() if getattr(agent, "perception", None) is not None else None
    summary["egoflow_code"] = code  # the commit that ran this episode (a resumed run may mix several)
    return summary, episode_trace(record)


def _with_perception_threads(config: StackConfig, threads: int) -> StackConfig:
    return dataclasses.replace(config, perception=dataclasses.replace(config.perception, threads=threads))


def run_evaluate(req: EvaluateRequest, progress: bool = True) -> dict:
    code_version()  # fixes this process's label (summary.json's versions) at the start of the run
    config = validate(req)
    req.out.mkdir(parents=True, exist_ok=True)
    write_json(req.out / RUN_FILE, run_identity(req, config))
    log = EpisodeLog(req.out)
    done = log.keys()
    jobs = [
        (req.stack, scenario, req.seed + e)
        for scenario in req.scenarios
        for e in range(req.episodes)
        if episode_key(scenario, req.seed + e, req.stack) not in done
    ]
    bar = tqdm(total=len(jobs), desc=f"evaluate {req.stack}", unit="episode", disable=not progress)
    if req.ray_address is not None:
        _run_ray(req, config, jobs, log, bar)
    elif req.workers == 1 or len(jobs) <= 1:
        for stack, scenario, seed in jobs:
            summary, trace = _job(stack, scenario, seed, config, req.max_steps)
            log.append(summary, trace)
            bar.update(1)
            bar.set_postfix_str(f"{scenario} s{seed}: {summary['end_reason']}")
    else:
        ctx = mp.get_context("spawn")  # torch and forked threads do not mix
        # Auto perception threads share the cores among the workers (`perception_threads`).
        shared = _with_perception_threads(config, perception_threads(config.perception.threads, req.workers))
        with cf.ProcessPoolExecutor(max_workers=req.workers, mp_context=ctx) as pool:
            futures = {pool.submit(_job, *job, shared, req.max_steps): job for job in jobs}
            for fut in cf.as_completed(futures):
                summary, trace = fut.result()
                log.append(summary, trace)
                bar.update(1)
                bar.set_postfix_str(f"{summary['scenario']} s{summary['seed']}: {summary['end_reason']}")
    bar.close()
    wanted = {episode_key(s, req.seed + e, req.stack) for s in req.scenarios for e in range(req.episodes)}
    episodes = sorted(
        (e for e in log.episodes if episode_key(e["scenario"], e["seed"], e["stack"]) in wanted),
        key=lambda e: (req.scenarios.index(e["scenario"]), e["seed"]),
    )
    summary = summarize(req.out, episodes, req.stack, list(req.scenarios), req.seed, req.episodes, 1.0 / FREQUENCY_HZ, to_dict(config))
    write_json(req.out / "summary.json", summary)
    from pipeline.report import markdown_table, write_report

    (req.out / "summary.md").write_text(markdown_table(summary) + "\n")
    write_report(req.out, summary, episodes)
    return summary


def _run_ray(req: EvaluateRequest, config: StackConfig, jobs, log: EpisodeLog, bar) -> None:
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray-address needs ray: pip install 'egoflow[dist]'") from None
    ray.init(address=req.ray_address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(_job)
    # Ray runs one task per core (num_cpus=1 each): auto perception threads become one.
    config = _with_perception_threads(config, config.perception.threads or 1)
    pending = [remote.remote(*job, config, req.max_steps) for job in jobs]
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        summary, trace = ray.get(ready[0])
        log.append(summary, trace)
        bar.update(1)
