"""`egoflow collect`: record expert driving with the six-camera rig into a log-replay dataset."""

from __future__ import annotations

import concurrent.futures as cf
import functools
import json
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from pipeline.config import to_dict
from pipeline.evaluate import load_stack_config, validate_run_arguments
from pipeline.results import flat_keys, normalised_run_config, package_versions
from pipeline.stacks import StackConfig, build_stack
from sims.camera import CameraRig
from sims.recorder import DatasetError, DatasetWriter, EpisodeBuffer, camera_sensor_fn, episode_arrays, episode_name
from sims.runner import run_episode
from sims.scenarios import get_scenario


@dataclass(frozen=True)
class CollectRequest:
    scenarios: tuple[str, ...]
    episodes: int
    seed: int
    out: Path
    workers: int = 1
    config_path: Path | None = None
    overrides: tuple[str, ...] = ()
    max_steps: int | None = None
    expert: str | None = None  # who drives (DRIVERS); None: DEFAULT_EXPERT


ROUTE_KEY = "route_ahead"


def route_ahead(run, obs):
    """The reference lane of the active command ahead of the ego, in the ego frame, as the
    learned planner reads it at run time (planner.learned.route_points), sampled as the stack
    samples it (run: the stack's RunConfig): (ROUTE_POINTS, 2)."""
    from pipeline.convert import ego_state, lane_context
    from planner.learned import route_points

    reference = lane_context(obs, run.path_ahead_m, run.path_behind_m)[0]
    return route_points(reference, ego_state(obs, 0.0, 0.0))


EXPERTS = ("idm", "mpc-gt")  # privileged drivers: their motion is a target the learned planner imitates
# `full` drives on its own perception: the states it gets itself into (cars close by while it
# changes lanes, mid-lane poses) are rare under an expert, so its episodes are perception
# training data (DAgger-style; labels are still the simulator's), never imitation targets.
DRIVERS = EXPERTS + ("full",)
DEFAULT_EXPERT = "mpc-gt"


def _record(scenario: str, seed: int, config: StackConfig, max_steps: int | None, expert: str):
    agent = build_stack(expert, config)
    rig = CameraRig(config.camera)
    buffer = EpisodeBuffer({ROUTE_KEY: functools.partial(route_ahead, config.run)})
    record = run_episode(get_scenario(scenario), agent, seed, sensor_fn=camera_sensor_fn(rig), hooks=(buffer,), max_steps=max_steps)
    extra = {"expert": expert, "end_reason": record.end_reason, "crashed": record.crashed}
    return scenario, seed, episode_arrays(buffer), extra


def _set_value(value) -> str:
    """A config value as `--set KEY=VALUE` spells it (TOML: true/false, numbers, bare strings)."""
    return value if isinstance(value, str) else json.dumps(value)


def check_same_settings(manifest: dict, config: dict, expert: str, max_steps: int | None, path: Path) -> None:
    """A resumed collection must drive as the episodes already recorded did: refuse one whose stack
    config differs from the manifest's "config" (the expert's behaviour is the data: e.g. episodes
    steered by pure pursuit and by the plan's own steering would mix under one manifest), or whose
    --max-steps differs from the manifest's. The configs are normalised as `egoflow evaluate`
    normalises a resumed run's (`pipeline.results.normalised_run_config`: a key in its table of
    old records counts as its old value; perception.threads, and `steering` for an expert whose
    steering is fixed, are not compared). Only keys both sides have are compared: a key the
    manifest predates and the table does not list has no known value there, and a key that no
    longer exists cannot be set now (stop 43's review: manifests of the first stops were otherwise
    refused with no --set to resume them). A manifest without "config" (or "max_steps") predates
    its recording and is not compared there. The camera rig and the expert are checked by
    `sims.recorder.DatasetWriter`, with their own messages."""
    if "max_steps" in manifest and manifest["max_steps"] != max_steps:
        raise DatasetError(f"{path}: recorded with --max-steps {manifest['max_steps']}, not {max_steps}; "
                           "resume with the same --max-steps, or write to another --out")
    recorded = manifest.get("config")
    if recorded is None:
        return
    if not isinstance(recorded, dict):
        raise DatasetError(f"{path}: corrupt \"config\" (expected a JSON object, got {type(recorded).__name__})")
    before = flat_keys(normalised_run_config(recorded, (expert,)))
    now = flat_keys(normalised_run_config(json.loads(json.dumps(config)), (expert,)))
    differing = sorted(k for k in before.keys() & now.keys() if before[k] != now[k])
    if differing:
        shown = "; ".join(f"{k} = {now[k]!r} now but {before[k]!r} in the dataset" for k in differing[:3])
        more = f" and {len(differing) - 3} more" if len(differing) > 3 else ""
        sets = " ".join(f"--set {k}={_set_value(before[k])}" for k in differing)
        raise DatasetError(f"{path}: recorded with other stack settings ({shown}{more}); "
                           f"resume with {sets}, or write to another --out")


def run_collect(req: CollectRequest, progress: bool = True) -> dict:
    validate_run_arguments(req.scenarios, req.episodes, req.seed, req.workers, req.max_steps)
    expert = req.expert or DEFAULT_EXPERT
    if expert not in DRIVERS:
        raise ValueError(f"--expert must be one of {', '.join(DRIVERS)}; got '{expert}'")
    config = load_stack_config(req.config_path, req.overrides)
    meta = {"versions": package_versions(), "seed": req.seed, "scenarios": list(req.scenarios), "expert": expert, "privileged_expert": expert in EXPERTS,
            "config": to_dict(config), "max_steps": req.max_steps}
    writer = DatasetWriter(req.out, config.camera, meta)
    check_same_settings(writer.manifest, meta["config"], expert, req.max_steps, writer.manifest_path)
    done = writer.done()
    jobs = [(s, req.seed + e) for s in req.scenarios for e in range(req.episodes) if episode_name(s, req.seed + e) not in done]
    bar = tqdm(total=len(jobs), desc="collect", unit="episode", disable=not progress)
    if req.workers == 1 or len(jobs) <= 1:
        for scenario, seed in jobs:
            _, _, arrays, extra = _record(scenario, seed, config, req.max_steps, expert)
            writer.write(scenario, seed, arrays, extra)
            bar.update(1)
    else:
        with cf.ProcessPoolExecutor(max_workers=req.workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(_record, s, seed, config, req.max_steps, expert) for s, seed in jobs]
            for fut in cf.as_completed(futures):
                scenario, seed, arrays, extra = fut.result()
                writer.write(scenario, seed, arrays, extra)
                bar.update(1)
    bar.close()
    return writer.manifest
