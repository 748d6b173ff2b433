"""Result files of `evaluate` / `demo`: episodes.jsonl (atomic, resumable), per-episode traces,
summary.json. See DESIGN.md for the contract."""

from __future__ import annotations

import functools
import json
import math
import os
import platform
import subprocess
import tempfile
from importlib import metadata
from pathlib import Path

import numpy as np

from sims.camera import RIG_DEFAULTS_OF_OLD_RECORDS
from sims.metrics import EPISODE_METRICS, aggregate, command_responses
from sims.runner import EpisodeRecord
from sims.types import CommandKind

LATENCY_STAGES = ("perception", "tracker", "planner", "smoothing", "total")
TRACE_DIR = "traces"


class ResultsError(ValueError):
    pass


# Stack config keys added after result folders were already being written, each with the value
# every run before it had (the behaviour the key's absence meant), by config section. Only such
# keys belong here: a key whose default changed since is not one. The camera section is the rig's
# own table, which datasets and checkpoints use too (before `supersample` every rig cast one ray
# per pixel).
RUN_DEFAULTS_OF_OLD_RECORDS = {"run": {"ground_truth_crossing_modes": False, "settle_lane_changes": False}, "camera": RIG_DEFAULTS_OF_OLD_RECORDS,
                               "tracker": {"yaw_flip_correction": False, "report_first_frame": False},
                               "mpc": {"hold_lane_change": False, "clearance": {"oriented_extents": False}},
                               "perception": {"clear_ego_overlap": False, "near_range_m": 0.0, "near_score_threshold": 0.2,
                                              "near_zone": "ahead", "near_half_width_m": 2.0}}
# The same for the stack config's top-level keys (those outside any section).
RUN_TOP_LEVEL_DEFAULTS_OF_OLD_RECORDS = {"steering": "pursuit"}


# Stack config keys that say how a run is executed, not what it computes, by config section:
# runs that differ only in them are the same run (a folder resumes, seed chunks pool).
# perception.threads: torch's thread count gives bit-identical detections (docs/history.md, stop
# 39; rechecked at stop 40; `egoflow bench`'s threads_switch is the check on another machine).
EXECUTION_ONLY_KEYS = {"perception": ("threads",)}


def normalised_run_config(config: dict | None, stacks: tuple[str | None, ...] = ()) -> dict | None:
    """A saved stack config (a run.json's or summary.json's "config") with the settings it
    predates filled in as the values its run had (`RUN_DEFAULTS_OF_OLD_RECORDS`,
    `RUN_TOP_LEVEL_DEFAULTS_OF_OLD_RECORDS`), so that a folder written before a key existed
    compares equal to a new run of the same settings, and without the keys that do not change
    what it computes (`EXECUTION_ONLY_KEYS`; `steering` when any of `stacks` has its steering
    fixed, `pipeline.stacks.FIXED_STEERING`: give both sides of a comparison the same stacks, so
    a comparison of two stacks names the stack, not a key only one of them has)."""
    from pipeline.stacks import FIXED_STEERING  # here: pipeline.stacks imports the planners

    if not isinstance(config, dict):
        return config
    out = {}
    config = {**RUN_TOP_LEVEL_DEFAULTS_OF_OLD_RECORDS, **config}
    if any(stack in FIXED_STEERING for stack in stacks):
        config.pop("steering", None)
    for section, value in config.items():
        if isinstance(value, dict):
            value = _with_defaults(value, RUN_DEFAULTS_OF_OLD_RECORDS.get(section, {}))
            for key in EXECUTION_ONLY_KEYS.get(section, ()):
                value.pop(key, None)
        out[section] = value
    return out


def _with_defaults(value: dict, defaults: dict) -> dict:
    """value with the keys of defaults it lacks filled in, into nested sections too (a key of
    mpc.clearance added later is a key of a section inside a section)."""
    out = dict(value)
    for key, default in defaults.items():
        if key not in out:
            out[key] = default
        elif isinstance(default, dict) and isinstance(out[key], dict):
            out[key] = _with_defaults(out[key], default)
    return out


def flat_keys(d: dict, prefix: str = "") -> dict:
    """A nested dict as {"section.key": value}."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_keys(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def describe_differences(old: dict, new: dict, limit: int = 3) -> str:
    """The keys in which two nested dicts differ, as "key (old -> new)", the first `limit` shown."""
    a, b = flat_keys(old), flat_keys(new)
    keys = sorted(k for k in a.keys() | b.keys() if a.get(k, "<missing>") != b.get(k, "<missing>"))
    shown = ", ".join(f"{k} ({a.get(k, '<missing>')!r} -> {b.get(k, '<missing>')!r})" for k in keys[:limit])
    return shown + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


def episode_key(scenario: str, seed: int, stack: str) -> str:
    return f"{stack}__{scenario}__{seed}"


def _finite_or_none(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _stage_stats(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p95": None}
    arr = np.asarray(values, dtype=float)
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95))}


def episode_summary(record: EpisodeRecord) -> dict:
    """The episodes.jsonl object for one finished episode."""
    metrics = {name: fn(record) for name, fn in EPISODE_METRICS.items()}
    responses = command_responses(record)
    latency = {}
    for stage in LATENCY_STAGES:
        latency[stage] = _stage_stats([f.latency_ms[stage] for f in record.frames if stage in f.latency_ms])
    statuses: dict[str, int] = {}
    for f in record.frames:
        statuses[f.status] = statuses.get(f.status, 0) + 1
    events: dict[str, int] = {}
    for f in record.frames:
        for e in f.events:
            events[e] = events.get(e, 0) + 1
    return {
        "scenario": record.scenario,
        "seed": record.seed,
        "stack": record.stack,
        "steps": len(record.frames),
        "end_reason": record.end_reason,
        "crashed": bool(metrics["crashed"]),
        "crash_step": record.crash_step,
        "offroad": bool(metrics["offroad"]),
        "route_completion": float(metrics["route_completion"]),
        "progress_m": float(metrics["progress_m"]),
        "route_length_m": float(record.route_length_m),
        "mean_speed": float(metrics["mean_speed"]),
        "comfortable": bool(metrics["comfortable"]),
        "comfort_violations": list(metrics["comfort_violations"]),
        "min_ttc_s": _finite_or_none(float(metrics["min_ttc_s"])),
        "driving_score": float(metrics["driving_score"]),
        "distance_km": float(metrics["distance_km"]),
        "commands": [
            {
                "command": r.command,
                "step": r.step,
                "clip_frames": r.clip_frames,
                "response_frames": r.response_frames,
                "complied": r.complied,
            }
            for r in responses
        ],
        "statuses": statuses,
        "events": events,
        "latency_ms": latency,
    }


def episode_trace(record: EpisodeRecord) -> dict[str, np.ndarray]:
    """Compact arrays for plots, videos and exact latency statistics."""
    frames = record.frames
    n = len(frames)
    k = max((len(f.others) for f in frames), default=0)
    m = max(f.plan.t_s.size for f in frames) if frames else 0
    ego = np.array([[f.ego.x, f.ego.y, f.ego.heading, f.ego.speed] for f in frames]) if frames else np.zeros((0, 4))
    others = np.full((n, k, 6), np.nan)
    plans = np.full((n, m, 2), np.nan)
    for i, f in enumerate(frames):
        for j, o in enumerate(f.others):
            others[i, j] = (o.vehicle_id, o.x, o.y, o.heading, o.length, o.width)
        plans[i, : f.plan.t_s.size, 0] = f.plan.x
        plans[i, : f.plan.t_s.size, 1] = f.plan.y
    kp = max((len(f.perceived) for f in frames), default=0)
    perceived = np.full((n, kp, 5), np.nan)
    for i, f in enumerate(frames):
        if f.perceived:
            perceived[i, : len(f.perceived)] = np.asarray(f.perceived, dtype=float)
    trace = {
        "perceived": perceived,
        "ego": ego,
        "others": others,
        "plans": plans,
        "control": np.array([[f.control.acceleration, f.control.steering] for f in frames]).reshape(n, 2),
        "commands": np.array([f.command.kind.value for f in frames]),
        "crashed": np.array([f.crashed for f in frames], dtype=bool),
    }
    for stage in LATENCY_STAGES + ("sensor", "sim"):
        trace[f"latency_{stage}"] = np.array([f.latency_ms.get(stage, np.nan) for f in frames], dtype=float)
    return trace


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj) -> None:
    _atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


class EpisodeLog:
    """episodes.jsonl: one object per finished episode. Each append rewrites the file through a
    temporary file and an atomic rename, so a crash leaves either the old or the new file, never a
    torn line. A rerun into the same folder skips episodes already there."""

    FILENAME = "episodes.jsonl"

    def __init__(self, out_dir: Path) -> None:
        self.path = Path(out_dir) / self.FILENAME
        self.episodes: list[dict] = []
        if self.path.exists():
            for n, line in enumerate(self.path.read_text().splitlines(), 1):
                if not line.strip():
                    continue
                try:
                    self.episodes.append(json.loads(line))
                except json.JSONDecodeError:
                    raise ResultsError(f"{self.path}: line {n} is not valid JSON; move the file away to start over") from None

    def keys(self) -> set[str]:
        return {episode_key(e["scenario"], e["seed"], e["stack"]) for e in self.episodes}

    def append(self, episode: dict, trace: dict[str, np.ndarray] | None = None) -> None:
        if trace is not None:
            # The trace lands first: an episode listed in the log always has its trace.
            save_trace(self.path.parent, episode, trace)
        self.episodes.append(episode)
        data = "".join(json.dumps(e) + "\n" for e in self.episodes).encode()
        _atomic_write_bytes(self.path, data)


def trace_path(out_dir: Path, episode: dict) -> Path:
    return Path(out_dir) / TRACE_DIR / f"{episode_key(episode['scenario'], episode['seed'], episode['stack'])}.npz"


def save_trace(out_dir: Path, episode: dict, trace: dict[str, np.ndarray]) -> None:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **trace)
    _atomic_write_bytes(trace_path(out_dir, episode), buf.getvalue())


def load_trace(out_dir: Path, episode: dict) -> dict[str, np.ndarray] | None:
    path = trace_path(out_dir, episode)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception as exc:
        raise ResultsError(f"{path}: unreadable trace ({exc})") from None


def package_versions() -> dict[str, str]:
    """Versions of Python, egoflow and the packages behind a result, and `egoflow_code`: the git
    commit of the egoflow code that ran (`code_version`), since the package version alone does
    not change from commit to commit."""
    names = ["egoflow", "highway-env", "gymnasium", "numpy", "scipy", "torch", "casadi", "osqp", "ruckig", "filterpy"]
    out = {"python": platform.python_version()}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["egoflow_code"] = code_version()
    return out


def code_version(root: Path | None = None) -> str:
    """The git commit of the checkout holding the imported egoflow code (the folder above
    `pipeline/`, or `root`), with "+modified" when tracked files differ from it ("+unknown" when
    git cannot tell); "unknown" outside a git checkout or without git. Read where the code was
    imported from, not the working directory, so a run from another worktree names the code
    that ran. For the imported code it is read at the first call and kept for the process:
    `egoflow evaluate` calls it before a run and before each episode builds its stack, so an
    edit or a commit during a run does not relabel it (untracked files, e.g. results, do not
    count)."""
    if root is None:
        return _imported_code_version()
    return _git_version(Path(root))


@functools.lru_cache(maxsize=1)
def _imported_code_version() -> str:
    return _git_version(Path(__file__).resolve().parent.parent)


def _git_version(root: Path) -> str:
    # GIT_DIR and friends (set inside git hooks) would point git at another repository.
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIT_")}
    try:
        run = lambda *args: subprocess.run(["git", "--no-optional-locks", "-C", str(root), *args], capture_output=True,
                                           text=True, timeout=10, env=env)
        head = run("rev-parse", "--show-toplevel", "HEAD")
        if head.returncode != 0:
            return "unknown"
        top, commit = head.stdout.splitlines()
        if Path(top).resolve() != root.resolve():
            return "unknown"  # root is inside some other repository, not an egoflow checkout
        status = run("status", "--porcelain", "--untracked-files=no")
        if status.returncode != 0:
            return commit + "+unknown"
        return commit + ("+modified" if status.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError, ValueError):
        return "unknown"


def trace_latency(located_episodes) -> dict:
    """Latency per stage, {stage: {"median", "p95"}} [ms], over every frame of the traces of
    (result folder, episode) pairs; an episode without a trace adds nothing."""
    samples: dict[str, list[float]] = {s: [] for s in LATENCY_STAGES}
    for folder, e in located_episodes:
        trace = load_trace(folder, e)
        if trace is None:
            continue
        for stage in LATENCY_STAGES:
            arr = trace.get(f"latency_{stage}")
            if arr is not None:
                samples[stage].extend(float(v) for v in arr if np.isfinite(v))
    return {stage: _stage_stats(v) for stage, v in samples.items()}


def code_versions_of(episodes: list[dict]) -> list[str]:
    """The egoflow code versions (`code_version`) that wrote the episodes (episodes.jsonl's
    "egoflow_code", written by `egoflow evaluate` since stop 41), sorted, and "unrecorded" when
    some episodes predate the key: more than one entry means a resumed run mixed the episodes
    of several commits."""
    return sorted({e.get("egoflow_code") or "unrecorded" for e in episodes})


def torch_threads_of(episodes: list[dict]) -> list[int]:
    """The torch thread counts the episodes ran their perception with (episodes.jsonl's
    "torch_threads", written by `egoflow evaluate`; none for stacks without a network and for
    episodes written before stop 39), sorted: the latency's context, since a config's
    `perception.threads` = 0 (auto) depends on the machine and --workers."""
    return sorted({e["torch_threads"] for e in episodes if e.get("torch_threads") is not None})


def summarize(out_dir: Path, episodes: list[dict], stack: str, scenarios: list[str], seed: int, n_episodes: int, dt_s: float, config: dict) -> dict:
    """summary.json: overall and per-scenario metrics, exact latency statistics from the traces."""
    per_scenario = {}
    for name in scenarios:
        subset = [e for e in episodes if e["scenario"] == name]
        per_scenario[name] = {"episodes": len(subset), **aggregate(subset, dt_s)}
    never = []
    for e in episodes:
        missed = [c for c in e["commands"] if not c["complied"]["q1"]]
        trace = load_trace(out_dir, e) if missed else None
        for c in missed:
            never.append({"scenario": e["scenario"], "seed": e["seed"], "command": c["command"], "step": c["step"],
                          "reason": _never_reason(e, c, trace)})
    return {
        "stack": stack,
        "scenarios": scenarios,
        "episodes": len(episodes),
        "episodes_per_scenario": n_episodes,
        "seed": seed,
        "versions": package_versions(),
        "metrics": aggregate(episodes, dt_s),
        "latency_ms": trace_latency((out_dir, e) for e in episodes),
        "torch_threads": torch_threads_of(episodes),
        "code_versions": code_versions_of(episodes),
        "per_scenario": per_scenario,
        "never_complied_commands": never,
        "config": config,
    }


def _never_reason(episode: dict, command: dict, trace: dict | None = None) -> str:
    """Why a command was never complied with, as far as the record tells: a crash or the goal
    cutting the clip short, or, from the trace, what the ego and the traffic did in the clip (a
    car beside the ego on the commanded side, the ego standing still, how far the plan moved)."""
    end = command["step"] + command["clip_frames"]
    if episode["crashed"] and episode["crash_step"] is not None and episode["crash_step"] <= end:
        return "episode ended in a crash before the plan complied"
    if episode["steps"] <= end and episode["end_reason"] == "goal":
        return "goal reached before the plan showed the manoeuvre"
    generic = f"plan did not show the manoeuvre within the {command['clip_frames']}-frame clip"
    if trace is None or "plans" not in trace:
        return generic
    lo, hi = command["step"], min(end, trace["ego"].shape[0])
    if hi <= lo:
        return generic
    ego, plans, others = trace["ego"][lo:hi], trace["plans"][lo:hi], trace["others"][lo:hi]
    side = CommandKind(command["command"]).side
    c, s = np.cos(ego[:, 2]), np.sin(ego[:, 2])
    # The plan's 3 s point in each frame's ego frame (+y = right).
    d = plans[:, -1] - ego[:, :2]
    lateral = -s * d[:, 0] + c * d[:, 1]
    parts = []
    if side:
        toward = np.nanmax(side * lateral) if np.isfinite(lateral).any() else float("nan")
        parts.append(f"the plan moved at most {toward:.1f} m toward the commanded side at 3 s (2.0 m needed)")
        rel = others[..., 1:3] - ego[:, None, :2]
        lon = c[:, None] * rel[..., 0] + s[:, None] * rel[..., 1]
        lat = -s[:, None] * rel[..., 0] + c[:, None] * rel[..., 1]
        beside = np.nan_to_num((np.abs(lon) < 15.0) & (side * lat > 2.0) & (side * lat < 6.0), nan=False).any(axis=1)
        if beside.mean() >= 0.3:
            parts.insert(0, f"a car beside the ego on the commanded side (within 15 m) in {100 * beside.mean():.0f}% of the clip")
    else:
        parts.append(f"the plan's 3 s point stayed up to {np.nanmax(np.abs(lateral)):.1f} m off the lane (< 2.0 m needed)")
    stopped = float(np.mean(ego[:, 3] < 1.0))
    if stopped >= 0.3:
        parts.insert(0, f"the ego stood still (< 1 m/s) in {100 * stopped:.0f}% of the clip (yielding or queueing)")
    return "; ".join(parts) if parts else generic
