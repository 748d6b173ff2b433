"""Tight lane-path following for rule-based rollouts: curvature feed-forward plus heading and
Stanley-style lateral feedback. Pure pursuit cuts tight junction turns by metres at low speed
(measured on intersection-right: 2.4 m); this law does not."""

from __future__ import annotations

import numpy as np

from planner.control import steering_for_curvature


def path_tracking_steering(points: np.ndarray, headings: np.ndarray, s_path: np.ndarray, x: float, y: float, heading: float, speed: float,
                           heading_gain: float = 1.0, lateral_gain: float = 0.6, preview_s: float = 0.3) -> float:
    """Steering [rad] that follows a path (points (M, 2), headings (M,), arc lengths (M,)).
    Curvature and steering share a sign: positive turns right (+y)."""
    seg = np.diff(points, axis=0)
    seg_len2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-12)
    rel = np.array([x, y]) - points[:-1]
    u = np.clip(np.einsum("ij,ij->i", rel, seg) / seg_len2, 0.0, 1.0)
    foot = points[:-1] + u[:, None] * seg
    d = foot - np.array([x, y])
    i = int(np.argmin(np.einsum("ij,ij->i", d, d)))
    s = s_path[i] + u[i] * (s_path[i + 1] - s_path[i])
    h_unwrapped = np.unwrap(headings)
    tangent = seg[i] / np.sqrt(seg_len2[i])
    lateral = float(np.dot(np.array([x, y]) - foot[i], np.array([-tangent[1], tangent[0]])))  # + = right of the path
    s_preview = s + max(speed, 0.0) * preview_s
    ds = 2.0
    h_a, h_b = np.interp([s_preview, s_preview + ds], s_path, h_unwrapped)
    delta_ff = steering_for_curvature((h_b - h_a) / ds)
    beta_ff = np.arctan(0.5 * np.tan(delta_ff))
    path_heading = float(np.interp(s, s_path, h_unwrapped))
    heading_error = float((path_heading - (heading + beta_ff) + np.pi) % (2 * np.pi) - np.pi)
    return float(delta_ff + heading_gain * heading_error - np.arctan(lateral_gain * lateral / (max(speed, 0.0) + 1.0)))
