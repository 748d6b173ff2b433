"""Closed-loop driving metrics, as defined in notes/metrics.md.

Every metric is a pure function of an `EpisodeRecord` (or of plain arrays, for the parts worth
testing by hand) registered by name in `EPISODE_METRICS`; unknown names raise. Aggregation over
episodes (rates, means) lives in `aggregate`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.signal import savgol_filter

from sims.runner import EpisodeRecord
from sims.types import CommandKind

FCP_LATERAL_THRESHOLD_M = 2.0  # UniAD's threshold for "the plan turns/changes lane"
FCP_HORIZON_S = 3.0
FCP_CLIP_MAX_FRAMES = 50  # a command clip ends at the next command, the episode end, or 5 s

# nuPlan comfort limits (notes/planning.md)
COMFORT_LIMITS = {
    "lon_accel_min_mps2": -4.05,
    "lon_accel_max_mps2": 2.40,
    "lat_accel_abs_mps2": 4.89,
    "yaw_rate_abs_rps": 0.95,
    "yaw_accel_abs_rps2": 1.93,
    "lon_jerk_abs_mps3": 4.13,
    "jerk_abs_mps3": 8.37,
}
COLLISION_PENALTY = 0.6
OFFROAD_PENALTY = 0.65


# ---- FCP-diamond --------------------------------------------------------------------------------


def lateral_displacement_at(plan_xy_3s: np.ndarray, ego_xy: np.ndarray, ego_heading: float) -> float:
    """Lateral displacement [m] of the planned 3 s position in the ego frame at planning time,
    positive to the ego's right (+y in highway-env's frame for heading 0)."""
    d = np.asarray(plan_xy_3s, dtype=float) - np.asarray(ego_xy, dtype=float)
    return float(-np.sin(ego_heading) * d[0] + np.cos(ego_heading) * d[1])


def complies(kind: CommandKind, lateral_m: float, threshold_m: float = FCP_LATERAL_THRESHOLD_M) -> bool:
    """Does a plan with this 3 s lateral displacement agree with the command?"""
    side = kind.side
    if side == 0:
        return abs(lateral_m) < threshold_m
    return side * lateral_m > threshold_m


def frames_before_compliance(compliant: list[bool] | np.ndarray, q: int) -> tuple[int, bool]:
    """FCP-diamond_q of one command clip: the number of frames from the command until the first
    run of q consecutive complying frames begins; (clip length, False) when there is none."""
    flags = np.asarray(compliant, dtype=bool)
    run = 0
    for i, ok in enumerate(flags):
        run = run + 1 if ok else 0
        if run >= q:
            return i - q + 1, True
    return int(flags.size), False


@dataclass(frozen=True)
class CommandResponse:
    command: str
    step: int
    clip_frames: int
    response_frames: dict[str, int]  # q1, q2, q3
    complied: dict[str, bool]


def command_responses(record: EpisodeRecord, qs: tuple[int, ...] = (1, 2, 3)) -> list[CommandResponse]:
    """FCP-diamond for every command issued in an episode."""
    frames = record.frames
    issue_idx = [i for i, f in enumerate(frames) if f.command_issued]
    out = []
    for n, i0 in enumerate(issue_idx):
        i1 = issue_idx[n + 1] if n + 1 < len(issue_idx) else len(frames)
        i1 = min(i1, i0 + FCP_CLIP_MAX_FRAMES)
        kind = frames[i0].command.kind
        flags = []
        for f in frames[i0:i1]:
            p3 = f.plan.position_at(FCP_HORIZON_S)
            flags.append(complies(kind, lateral_displacement_at(p3, f.ego.position, f.ego.heading)))
        resp, ok = {}, {}
        for q in qs:
            value, complied = frames_before_compliance(flags, q)
            resp[f"q{q}"] = value
            ok[f"q{q}"] = complied
        out.append(CommandResponse(kind.value, frames[i0].step, i1 - i0, resp, ok))
    return out


# ---- comfort ------------------------------------------------------------------------------------


def _savgol_derivative(x: np.ndarray, dt: float, window: int, deriv: int) -> np.ndarray:
    n = x.size
    w = min(window, n if n % 2 == 1 else n - 1)
    if w < 3:
        return np.zeros_like(x)
    return savgol_filter(x, window_length=w, polyorder=min(2, w - 1), deriv=deriv, delta=dt, mode="interp")


def comfort_signals(speed: np.ndarray, heading: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """nuPlan-style smoothed signals: Savitzky-Golay (order 2) over 9 frames for accelerations
    (nuPlan's 8, made odd) and 15 for jerks, at 10 Hz."""
    speed = np.asarray(speed, dtype=float)
    heading = np.unwrap(np.asarray(heading, dtype=float))
    lon_acc = _savgol_derivative(speed, dt, 9, 1)
    yaw_rate = _savgol_derivative(heading, dt, 9, 1)
    yaw_acc = _savgol_derivative(heading, dt, 15, 2)
    lat_acc = speed * yaw_rate
    lon_jerk = _savgol_derivative(speed, dt, 15, 2)
    lat_jerk = _savgol_derivative(lat_acc, dt, 15, 1)
    return {
        "lon_accel": lon_acc,
        "lat_accel": lat_acc,
        "yaw_rate": yaw_rate,
        "yaw_accel": yaw_acc,
        "lon_jerk": lon_jerk,
        "jerk": np.hypot(lon_jerk, lat_jerk),
    }


def comfort_violations(speed: np.ndarray, heading: np.ndarray, dt: float) -> list[str]:
    """Names of the nuPlan comfort limits a motion breaks (empty list: comfortable)."""
    if len(speed) < 3:
        return []
    s = comfort_signals(speed, heading, dt)
    L = COMFORT_LIMITS
    checks = {
        "lon_accel": bool(np.all((s["lon_accel"] >= L["lon_accel_min_mps2"]) & (s["lon_accel"] <= L["lon_accel_max_mps2"]))),
        "lat_accel": bool(np.all(np.abs(s["lat_accel"]) <= L["lat_accel_abs_mps2"])),
        "yaw_rate": bool(np.all(np.abs(s["yaw_rate"]) <= L["yaw_rate_abs_rps"])),
        "yaw_accel": bool(np.all(np.abs(s["yaw_accel"]) <= L["yaw_accel_abs_rps2"])),
        "lon_jerk": bool(np.all(np.abs(s["lon_jerk"]) <= L["lon_jerk_abs_mps3"])),
        "jerk": bool(np.all(np.abs(s["jerk"]) <= L["jerk_abs_mps3"])),
    }
    return [name for name, ok in checks.items() if not ok]


# ---- time to collision --------------------------------------------------------------------------


def lead_ttc_s(ego_xy, ego_heading, ego_speed, ego_length, others_xy, others_v, others_length, lane_half_width_m: float = 1.8) -> float:
    """Time-to-collision [s] with the nearest vehicle ahead in the ego's lane (|lateral| < half
    a lane in the ego frame); inf when none is ahead or it is not closing in."""
    if len(others_xy) == 0:
        return float("inf")
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    d = np.asarray(others_xy, dtype=float) - np.asarray(ego_xy, dtype=float)
    lon = c * d[:, 0] + s * d[:, 1]
    lat = -s * d[:, 0] + c * d[:, 1]
    ahead = (lon > 0) & (np.abs(lat) < lane_half_width_m)
    if not np.any(ahead):
        return float("inf")
    k = np.flatnonzero(ahead)[np.argmin(lon[ahead])]
    gap = lon[k] - 0.5 * (ego_length + others_length[k])
    v_lead = c * others_v[k, 0] + s * others_v[k, 1]
    closing = ego_speed - v_lead
    if closing <= 1e-6:
        return float("inf")
    return float(max(gap, 0.0) / closing)


# ---- episode metrics (registered) ---------------------------------------------------------------


def _ego_arrays(record: EpisodeRecord) -> tuple[np.ndarray, np.ndarray]:
    speed = np.array([f.ego.speed for f in record.frames])
    heading = np.array([f.ego.heading for f in record.frames])
    return speed, heading


def metric_crashed(record: EpisodeRecord) -> bool:
    """Whether the ego collided (with a vehicle or a static object) in the episode."""
    return record.crashed


def metric_offroad(record: EpisodeRecord) -> bool:
    """Whether any frame ended with the ego's centre off every lane."""
    return any(f.offroad for f in record.frames)


def metric_route_completion(record: EpisodeRecord) -> float:
    """Largest fraction of the scenario's route reached [0, 1]."""
    return max((f.route_completion for f in record.frames), default=0.0)


def metric_progress_m(record: EpisodeRecord) -> float:
    """Largest distance along the route reached [m]."""
    return max((f.progress_m for f in record.frames), default=0.0)


def metric_mean_speed(record: EpisodeRecord) -> float:
    """Mean ego speed over the episode's frames [m/s]."""
    speed, _ = _ego_arrays(record)
    return float(speed.mean()) if speed.size else 0.0


def metric_comfortable(record: EpisodeRecord) -> bool:
    """Whether the executed motion stays within every nuPlan comfort limit."""
    speed, heading = _ego_arrays(record)
    return not comfort_violations(speed, heading, record.dt_s)


def metric_comfort_violations(record: EpisodeRecord) -> list[str]:
    speed, heading = _ego_arrays(record)
    return comfort_violations(speed, heading, record.dt_s)


def metric_min_ttc_s(record: EpisodeRecord) -> float:
    """Smallest time-to-collision with the lead vehicle in lane over the episode [s] (inf: none)."""
    best = float("inf")
    for f in record.frames:
        if not f.others:
            continue
        xy = np.array([[o.x, o.y] for o in f.others])
        v = np.array([[o.vx, o.vy] for o in f.others])
        lengths = np.array([o.length for o in f.others])
        best = min(best, lead_ttc_s(f.ego.position, f.ego.heading, f.ego.speed, f.ego.length, xy, v, lengths))
    return best


def metric_driving_score(record: EpisodeRecord) -> float:
    """Bench2Drive-style: route completion x 0.6 if it collided x 0.65 if it went off-road."""
    score = metric_route_completion(record)
    if metric_crashed(record):
        score *= COLLISION_PENALTY
    if metric_offroad(record):
        score *= OFFROAD_PENALTY
    return float(score)


def metric_distance_km(record: EpisodeRecord) -> float:
    """Distance the ego drove [km] (integrated speed)."""
    speed, _ = _ego_arrays(record)
    return float(speed.sum() * record.dt_s / 1000.0)


EPISODE_METRICS: dict[str, Callable[[EpisodeRecord], object]] = {
    "crashed": metric_crashed,
    "offroad": metric_offroad,
    "route_completion": metric_route_completion,
    "progress_m": metric_progress_m,
    "mean_speed": metric_mean_speed,
    "comfortable": metric_comfortable,
    "comfort_violations": metric_comfort_violations,
    "min_ttc_s": metric_min_ttc_s,
    "driving_score": metric_driving_score,
    "distance_km": metric_distance_km,
}


def episode_metric(name: str, record: EpisodeRecord):
    if name not in EPISODE_METRICS:
        raise KeyError(f"unknown metric '{name}' (known: {', '.join(EPISODE_METRICS)})")
    return EPISODE_METRICS[name](record)


# ---- aggregation over episode summaries -----------------------------------------------------------


def fcp_summary(responses: list[dict], dt_s: float) -> dict:
    """FCP-diamond over all commands of a set of episodes: mean frames per q, their average,
    the same in seconds, and the never-complied count per q."""
    out: dict = {}
    for q in ("q1", "q2", "q3"):
        vals = [r["response_frames"][q] for r in responses]
        out[q] = float(np.mean(vals)) if vals else None
    qs = [out[q] for q in ("q1", "q2", "q3") if out[q] is not None]
    out["avg"] = float(np.mean(qs)) if qs else None
    seconds = {k: (None if v is None else v * dt_s) for k, v in out.items()}
    never = {q: sum(1 for r in responses if not r["complied"][q]) for q in ("q1", "q2", "q3")}
    return {"frames": out, "seconds": seconds, "never_complied": never, "commands": len(responses)}


def aggregate(episodes: list[dict], dt_s: float) -> dict:
    """Summary metrics over episode dicts (as written to episodes.jsonl)."""
    n = len(episodes)
    if n == 0:
        return {}
    km = sum(e["distance_km"] for e in episodes)
    crashes = sum(1 for e in episodes if e["crashed"])
    responses = [c for e in episodes for c in e["commands"]]
    fcp = fcp_summary(responses, dt_s)
    ttcs = [e["min_ttc_s"] for e in episodes if e["min_ttc_s"] is not None]
    return {
        "collision_rate": crashes / n,
        "collisions_per_km": crashes / km if km > 0 else None,
        "fcp_diamond": fcp["frames"],
        "fcp_diamond_s": fcp["seconds"],
        "fcp_never_complied": fcp["never_complied"],
        "commands": fcp["commands"],
        "route_completion": float(np.mean([e["route_completion"] for e in episodes])),
        "progress_m": float(np.mean([e["progress_m"] for e in episodes])),
        "mean_speed": float(np.mean([e["mean_speed"] for e in episodes])),
        "comfort_rate": float(np.mean([e["comfortable"] for e in episodes])),
        "min_ttc_s": float(np.min(ttcs)) if ttcs else None,
        "median_min_ttc_s": float(np.median(ttcs)) if ttcs else None,
        "offroad_rate": float(np.mean([e["offroad"] for e in episodes])),
        "driving_score": float(np.mean([e["driving_score"] for e in episodes])),
        "distance_km": km,
    }
