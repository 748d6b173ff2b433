"""Open-loop planning metrics (../shared/notes/metrics.md, "Open-loop planning" and "FCP").

Every function is pure and works on arrays in the ego frame of each frame (x forward, y right,
metres), with plans and the expert's executed future sampled at dt_s .. S dt_s.

Averaging, stated once: `L2_{t}s` is the mean over frames of the distance at exactly t seconds;
`col_{t}s` is the share of frames whose planned ego box overlaps a ground-truth agent's box at
any step up to t seconds (the UniAD convention); the `_avg` columns are the means of the three
horizons. FCP is per command clip (a clip starts where the logged command changes, and at an
episode's first scored frame) and averaged over clips.
"""

from __future__ import annotations

import math

import numpy as np

from planner.types import oriented_boxes_overlap, path_headings

EGO_LENGTH_M = 5.0
EGO_WIDTH_M = 2.0
HORIZONS_S = (1.0, 2.0, 3.0)
FCP_THRESHOLDS_M = (0.25, 0.5, 0.75)


def l2_at(plans: np.ndarray, expert: np.ndarray, step: int) -> float:
    """Mean Euclidean distance [m] between plans (F, S, 2) and expert (F, S, 2) at 0-based `step`."""
    if plans.shape[0] == 0:
        return float("nan")
    return float(np.linalg.norm(plans[:, step] - expert[:, step], axis=-1).mean())


def first_collision_step(plan: np.ndarray, boxes: np.ndarray, box_mask: np.ndarray, agent_future: np.ndarray,
                         agent_future_mask: np.ndarray) -> int | None:
    """The first 0-based step at which the planned ego box (plan (S, 2), heading from its own
    motion, starting along +x) overlaps a ground-truth agent's box at that agent's logged future
    position (heading from its own motion, else its logged yaw), or None: the earliest over all
    agents. An agent counts up to its first unlogged step.

    boxes (G, >=7) [x, y, z, l, w, h, yaw, ...] now; agent_future (G, S, 2), masks (G,), (G, S)."""
    S = plan.shape[0]
    ego_h = path_headings(plan, np.zeros(2), 0.0)
    reach = np.hypot(plan[:, 0], plan[:, 1]).max() + 15.0
    first: int | None = None
    for g in np.nonzero(box_mask)[0]:
        if math.hypot(boxes[g, 0], boxes[g, 1]) > reach + 30.0:
            continue
        fut = agent_future[g]
        m = agent_future_mask[g]
        logged = S if m[:S].all() else int(np.argmin(m[:S]))  # steps before the first unlogged one
        if logged == 0:
            continue
        h_ag = path_headings(np.where(m[:, None], fut, boxes[g, None, :2]), boxes[g, :2], float(boxes[g, 6]))
        hits = np.flatnonzero(oriented_boxes_overlap(plan[:logged] - fut[:logged], ego_h[:logged], (0.5 * EGO_LENGTH_M, 0.5 * EGO_WIDTH_M),
                                                     h_ag[:logged], (0.5 * float(boxes[g, 3]), 0.5 * float(boxes[g, 4]))))
        if hits.size and (first is None or hits[0] < first):
            first = int(hits[0])
    return first


def command_clips(episode: np.ndarray, frame: np.ndarray, command: np.ndarray) -> list[np.ndarray]:
    """Indices (into the arrays) of each command clip: consecutive frames of one episode with the
    same command; a clip starts at a command change, at an episode's first row, or after a gap."""
    clips: list[list[int]] = []
    for i in range(len(frame)):
        new = (i == 0 or episode[i] != episode[i - 1] or command[i] != command[i - 1] or frame[i] != frame[i - 1] + 1)
        if new:
            clips.append([])
        clips[-1].append(i)
    return [np.array(c) for c in clips]


def fcp(plans_3s: np.ndarray, expert_3s: np.ndarray, clips: list[np.ndarray], tau_m: float) -> float:
    """Frames before Correct Planning (paper eq. FCP): per clip, the number of leading frames whose
    planned 3 s position is >= tau_m from the expert's, averaged over clips [frames]."""
    if not clips:
        return float("nan")
    wrong = np.linalg.norm(plans_3s - expert_3s, axis=-1) >= tau_m
    counts = []
    for c in clips:
        w = wrong[c]
        counts.append(int(np.argmin(w)) if not w.all() else len(w))
    return float(np.mean(counts))


def planning_metrics(plans: np.ndarray, expert: np.ndarray, boxes: np.ndarray, box_mask: np.ndarray,
                     agent_future: np.ndarray, agent_future_mask: np.ndarray, *, episode: np.ndarray, frame: np.ndarray,
                     command: np.ndarray, dt_s: float = 0.1) -> dict:
    """The `planning` table of metrics.json: L2_1s/2s/3s/avg [m], col_1s/2s/3s/avg [share of
    frames], FCP_0.25/0.5/0.75/avg [frames], plus frames and command_clips counted."""
    steps = [int(round(t / dt_s)) - 1 for t in HORIZONS_S]
    if plans.shape[1] <= steps[-1]:
        raise ValueError(f"plans cover {plans.shape[1]} steps; 3 s needs {steps[-1] + 1}")
    out: dict = {}
    for t, k in zip(HORIZONS_S, steps):
        out[f"L2_{t:.0f}s"] = l2_at(plans, expert, k)
    out["L2_avg"] = float(np.mean([out[f"L2_{t:.0f}s"] for t in HORIZONS_S]))
    first = [first_collision_step(plans[i], boxes[i], box_mask[i], agent_future[i], agent_future_mask[i]) for i in range(len(plans))]
    for t, k in zip(HORIZONS_S, steps):
        out[f"col_{t:.0f}s"] = float(np.mean([f is not None and f <= k for f in first])) if first else float("nan")
    out["col_avg"] = float(np.mean([out[f"col_{t:.0f}s"] for t in HORIZONS_S]))
    clips = command_clips(episode, frame, command)
    for tau in FCP_THRESHOLDS_M:
        out[f"FCP_{tau}"] = fcp(plans[:, steps[-1]], expert[:, steps[-1]], clips, tau)
    out["FCP_avg"] = float(np.mean([out[f"FCP_{tau}"] for tau in FCP_THRESHOLDS_M]))
    out["frames"] = int(len(plans))
    out["command_clips"] = len(clips)
    out["averaging"] = "L2 at exactly t; collision: any overlap up to t; FCP per command clip, mean over clips"
    return out
