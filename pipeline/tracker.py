"""Multi-object tracking: filterpy Kalman filters (constant velocity) with Hungarian association.

The tracker is a pure step function over an explicit `TrackerState`:
`state, report = tracker.step(state, detections, dt_s)`. Detections are in the world frame (the
pipeline converts them from the ego frame with the ego's own odometry). Faults are handled, not
raised: non-finite detections are dropped, duplicates suppressed, empty frames coast the tracks;
the report says what happened.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from scipy.optimize import linear_sum_assignment

FORECAST_STEPS = 30
UNKNOWN_VELOCITY_STD_MPS = 30.0  # [m/s] prior of a track born without a measured velocity


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Detection:
    """One detected object in the world frame: centre x, y [m], yaw [rad], length, width [m],
    velocity vx, vy [m/s], score in [0, 1]; forecasts (K, T, 2) world positions at +0.1..+T*0.1 s
    with mode probabilities (K,), or None; velocity_known: False when vx, vy are no measurement
    (perception's first frame of an episode, `perception.inference.Detections`): vx, vy and yaw
    are then the caller's prior (the full stack's: the ego's motion), not a reading."""

    x: float
    y: float
    yaw: float
    length: float
    width: float
    vx: float
    vy: float
    score: float
    forecasts: np.ndarray | None = None
    forecast_probs: np.ndarray | None = None
    velocity_known: bool = True

    def is_finite(self) -> bool:
        vals = [self.x, self.y, self.yaw, self.length, self.width, self.vx, self.vy, self.score]
        if not np.all(np.isfinite(vals)):
            return False
        if self.forecasts is not None and not np.all(np.isfinite(self.forecasts)):
            return False
        return True


@dataclass(frozen=True)
class Track:
    """A tracked object. state (4,) = [x, y, vx, vy] world [m, m/s]; covariance (4, 4); yaw [rad];
    length, width [m]; hits: frames matched; misses: consecutive frames unmatched; forecasts from
    the last matched detection (None: the planner gets a constant-velocity forecast) and
    forecast_origin (4,): that detection's [x, y, vx, vy] world [m, m/s], where its forecasts
    start and the velocity their constant-velocity part was built on (None with no forecasts);
    velocity_known: False while the track was only matched to detections without a measured
    velocity (its velocity is then the birth detection's prior: the track is not confirmed, and at its first
    match with a measured velocity its state and yaw restart from that detection, as at a birth);
    yaw_disagreements: consecutive matched detections whose yaw was turned by pi against the
    track's own yaw (TrackerConfig.yaw_flip_correction; a track whose yaw was the flipped one
    gives way after YAW_FLIP_PERSISTENCE of them); provisional: reported although not confirmed,
    for its birth frame only -- born from a detection without a measured velocity
    (TrackerConfig.report_first_frame), so its velocity and yaw are that detection's prior (the
    full stack's: the ego's motion, `pipeline.full_stack.detections_to_world`), no estimate."""

    track_id: int
    state: np.ndarray
    covariance: np.ndarray
    yaw: float
    length: float
    width: float
    score: float
    hits: int
    misses: int
    age: int
    confirmed: bool
    forecasts: np.ndarray | None = None
    forecast_probs: np.ndarray | None = None
    forecast_origin: np.ndarray | None = None
    velocity_known: bool = True
    yaw_disagreements: int = 0
    provisional: bool = False

    @property
    def position(self) -> np.ndarray:
        return self.state[:2]

    @property
    def velocity(self) -> np.ndarray:
        return self.state[2:]


@dataclass(frozen=True)
class TrackerConfig:
    """gate_m: largest centre distance for a match [m] (or, with use_mahalanobis, the chi-square
    gate on the 2-D position innovation); min_hits: matches before a track is reported;
    max_age: frames a track coasts unmatched before it dies (coast_by_hits: at most as many as it
    was matched); score_threshold: detections below are ignored (unless step() is given one
    threshold per detection: the full stack's near field); duplicate_radius_m: detections closer
    than this to a higher-scored one are duplicates; measure_velocity: the detections' velocities are measurements too (False: after
    a track's birth, which starts from the detection's velocity with a wide prior -- or, for a
    detection without a measured velocity, restarts at the first one that has it -- the filter
    updates velocity from the positions alone); noises are standard deviations."""

    gate_m: float = 3.0
    use_mahalanobis: bool = False
    mahalanobis_gate: float = 9.21  # chi2(2 dof) at 99%
    min_hits: int = 2
    max_age: int = 8
    score_threshold: float = 0.35
    duplicate_radius_m: float = 1.0
    accel_noise_mps2: float = 2.0
    position_noise_m: float = 0.5
    velocity_noise_mps: float = 1.5
    size_smoothing: float = 0.3
    yaw_smoothing: float = 0.5
    # The defaults (velocity from positions, coasting up to 8 frames but no longer than a track
    # was seen) were measured in closed loop, `full` on the 80 seeded episodes of the suite:
    # 8 collisions against 11 with the detector's velocities and max_age 3 (results/full_v5 vs
    # results/full_snap2_infl1; within two standard errors). The detector's velocities (mAVE
    # ~3 m/s) left crossing cars at the roundabout with a near-zero velocity; with them and the
    # longer coasting: 15 collisions. coast_by_hits off (every track coasts 8 frames): 9, one
    # episode from the defaults -- kept for the mechanism (stale short tracks braking the ego).
    measure_velocity: bool = False
    # A track coasts at most as many frames as it was matched (and at most max_age): a car seen
    # for 1 s survives a detection gap at a camera seam, a two-frame false positive does not
    # linger in front of the planner for max_age frames.
    coast_by_hits: bool = True
    # Second association stage [m] (0: off): detections left unmatched are matched to confirmed
    # tracks left unmatched within this larger centre distance, before any of them starts a new
    # track. Why: a slow car ahead that the detector reads at the traffic's usual speed is born
    # with that velocity; its prediction runs ahead of the car faster than the 3 m gate allows,
    # and the car was reborn twice within a second, each time with the detector's velocity again
    # (measured, highway-dense seed 4), so the velocity the positions had taught the track was lost.
    recover_gate_m: float = 0.0
    # With velocity_heading on, a matched track at least heading_from_velocity_mps [m/s] fast, and faster than
    # heading_velocity_sigmas standard deviations of its velocity estimate, reports its Kalman
    # velocity's direction as its heading instead of the detections' smoothed yaw. Why: the
    # detector's yaw is poor off the highway, and the planner reads the heading (which side of a
    # car its headway goes on, whether a car crosses the ego's lane). `full`'s tracks within 50 m
    # of the ego against the truth, eleven replayed episodes, median error / share off by more
    # than 0.5 rad: roundabout yaw 1.83 rad / 93 %, velocity 0.25 / 31 % (0.16 / 16 % with the
    # 2-sigma condition); highway-dense yaw 0.07 / 9 %, velocity 0.00 / 1 %; below 1 m/s both are
    # poor (yaw 1.10 / 84 %, velocity 0.58 / 63 %). A car 5 m ahead in the target lane, its yaw
    # read 2.3 rad off, made the MPC yield to it as crossing traffic, and the ego swerved across
    # the lanes into a car from behind (highway-dense seed 19). The yaw so taken is also what the
    # smoothing goes on from: a car slowing below the tests drifts back to the detector's yaw
    # within a few frames (left so: a stopped car's heading is the open case).
    # Off by default since stop 23: on seeds 30-39, run after the choice, it made `full` crash in
    # 12 of 80 episodes against 5 without it -- the 5 among the 12, so every extra crash was its
    # doing -- and on seeds 40-49 in 5 against 4 (see the README, "Measured results").
    velocity_heading: bool = False
    heading_from_velocity_mps: float = 1.0
    heading_velocity_sigmas: float = 2.0
    # A car's box looks much the same from in front and from behind, and the detector's yaw
    # flips by about pi: in `full`'s closed-loop runs (seeds 250-252, every scenario, matched
    # within 2 m and 50 m of the ego) 4 % of highway-dense detections are more than 2.5 rad off,
    # 7-19 % at the junctions and the roundabout, and smoothing such a yaw in left 7 % of the
    # highway-dense tracks more than 90 degrees off. A track with yaw 2.6 rad on a car driving
    # along the lane at 17 m/s was read as crossing traffic, and the ego, braking and steering
    # into the next lane, left the road (exit seed 258). With yaw_flip_correction on, a
    # detection's yaw more than 90 degrees from the track's reference heading is turned by pi
    # before it is smoothed in (AB3DMOT's orientation correction). The reference is the
    # direction of the track's velocity where the heading tests above pass (whatever
    # velocity_heading says), and the track's own yaw is put on the velocity's side too (a track
    # born slow and flipped would otherwise swing through 90 degrees once its velocity is
    # known); else the track's yaw, which gives way to YAW_FLIP_PERSISTENCE detections in a row
    # that disagree with it (a standing car born flipped would keep that yaw for good; found in
    # review). A birth, or the first measured detection, is checked against its own measured
    # velocity by the same tests. On fresh seeds 270-289
    # (all eight scenarios, 160 episodes, docs/history.md, stop 33) `full` with it and
    # stop 33's path change crashed in 18 against 21 before both (2 only now, 5 only before):
    # fewer, not significantly so (sign test p = 0.45).
    yaw_flip_correction: bool = True
    # At an episode's first frame the perception has a one-frame history: no velocity is
    # measured (and the yaw is poor, see the restart in step()), so no track can be confirmed
    # and the planner drove its first 0.1 s as on an empty road, while mpc-gt already reacted.
    # With report_first_frame on, such births are reported at their birth frame as provisional
    # tracks, with their detections' prior velocity and yaw (the full stack's: the ego's, zero
    # relative motion); at the next frame they restart from their first measured detection as
    # before, and are confirmed then or left out of the report. (SORT, likewise, reports its
    # matched tracks unconfirmed during a sequence's first min_hits frames.) The highway-dense
    # crashes in the first second at stop 33 (seeds 278, 283, 286, 287: a car 10 m ahead, closing
    # and changing lanes with the ego, whose own lane change began a frame after mpc-gt's) all
    # went. On the suite it is no better than chance: `full` crashed 11 against 18 on seeds
    # 270-289 (where it was designed) and 16 against 10 on the fresh seeds 290-309, 27 against 28
    # in all (README "Measured results", stop 34). On because the planner should not drive a
    # frame blind; the rule (keep it unless the pooled count is higher) was set before the last run.
    report_first_frame: bool = True

    def __post_init__(self) -> None:
        for name in ("gate_m", "mahalanobis_gate", "duplicate_radius_m", "accel_noise_mps2", "position_noise_m", "velocity_noise_mps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"tracker.{name} must be > 0")
        # Finite, so that every result file stays plain JSON (no Infinity); velocity_heading
        # is the off switch.
        if not (np.isfinite(self.heading_from_velocity_mps) and self.heading_from_velocity_mps >= 0):
            raise ValueError("tracker.heading_from_velocity_mps must be finite and >= 0 (tracker.velocity_heading=false turns the velocity heading off)")
        if not (np.isfinite(self.heading_velocity_sigmas) and self.heading_velocity_sigmas >= 0):
            raise ValueError("tracker.heading_velocity_sigmas must be finite and >= 0")
        if not (np.isfinite(self.recover_gate_m) and self.recover_gate_m >= 0):
            raise ValueError("tracker.recover_gate_m must be finite and >= 0")
        if self.min_hits < 1 or self.max_age < 0:
            raise ValueError("tracker.min_hits must be >= 1 and tracker.max_age >= 0")
        if not 0 <= self.score_threshold <= 1:
            raise ValueError("tracker.score_threshold must be in [0, 1]")
        for name in ("size_smoothing", "yaw_smoothing"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"tracker.{name} must be in (0, 1]")


@dataclass(frozen=True)
class TrackerState:
    tracks: tuple[Track, ...] = ()
    next_id: int = 1
    frame: int = 0


@dataclass(frozen=True)
class TrackerReport:
    """What one step did: matches (track_id, detection index), births, deaths, and fault events."""

    matches: tuple[tuple[int, int], ...] = ()
    born: tuple[int, ...] = ()
    died: tuple[int, ...] = ()
    events: tuple[str, ...] = field(default_factory=tuple)


class Tracker:
    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()

    def _velocity_gives_heading(self, vx: float, vy: float, speed_std: float) -> bool:
        """Whether a velocity (vx, vy) [m/s] known to speed_std [m/s] gives the car's heading:
        fast enough by both of the config's tests (and moving at all: atan2(0, 0) is no heading)."""
        cfg = self.config
        speed = math.hypot(vx, vy)
        return speed > 0.0 and speed >= cfg.heading_from_velocity_mps and speed >= cfg.heading_velocity_sigmas * speed_std

    def _state_heading(self, x: np.ndarray, P: np.ndarray) -> float | None:
        """The direction [rad] of the velocity of state x (4,) with covariance P (4, 4) where it
        gives the car's heading (`_velocity_gives_heading`), else None."""
        return math.atan2(x[3], x[2]) if self._velocity_gives_heading(x[2], x[3], math.sqrt(max(P[2, 2], P[3, 3]))) else None

    def _flipped(self, yaw: float, reference: float | None) -> bool:
        """Whether yaw [rad] is more than 90 degrees from reference [rad], with
        yaw_flip_correction on (never with no reference)."""
        return reference is not None and self.config.yaw_flip_correction and abs(wrap_angle(yaw - reference)) > math.pi / 2

    def _unflipped_yaw(self, yaw: float, reference: float | None) -> float:
        """yaw [rad], turned by pi where it is `_flipped` against reference, wrapped to [-pi, pi)."""
        return float(wrap_angle(yaw + math.pi if self._flipped(yaw, reference) else yaw))

    # Detections in a row that disagree with a track's own yaw (turned by pi) before the track's
    # yaw is taken to be the flipped one: the detector's flips seldom last that long.
    YAW_FLIP_PERSISTENCE = 3

    def _smoothed_yaw(self, tr: Track, d: Detection, velocity_heading: float | None) -> tuple[float, int]:
        """The track's yaw after matching d, and its yaw_disagreements. velocity_heading [rad]:
        the direction of the track's velocity where that gives its heading, else None."""
        yaw, disagreements = tr.yaw, 0
        if velocity_heading is not None:
            yaw = self._unflipped_yaw(yaw, velocity_heading)
            d_yaw = self._unflipped_yaw(d.yaw, velocity_heading)
        elif self._flipped(d.yaw, yaw):
            disagreements = tr.yaw_disagreements + 1
            if disagreements < self.YAW_FLIP_PERSISTENCE:
                d_yaw = self._unflipped_yaw(d.yaw, yaw)
            else:  # the track's yaw was the flipped one
                yaw, d_yaw, disagreements = self._unflipped_yaw(yaw, d.yaw), float(wrap_angle(d.yaw)), 0
        else:
            d_yaw = d.yaw
        return float(wrap_angle(yaw + self.config.yaw_smoothing * wrap_angle(d_yaw - yaw))), disagreements

    def _detection_yaw(self, d: Detection) -> float:
        """A birth's (or a first measured detection's) yaw, checked against its own measured
        velocity (known to velocity_noise_mps) where that gives a heading."""
        moving = d.velocity_known and self._velocity_gives_heading(d.vx, d.vy, self.config.velocity_noise_mps)
        return self._unflipped_yaw(d.yaw, math.atan2(d.vy, d.vx) if moving else None)

    # ---- Kalman model -------------------------------------------------------------------------
    def _F(self, dt: float) -> np.ndarray:
        return np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)

    def _Q(self, dt: float) -> np.ndarray:
        # Piecewise white-acceleration noise for x and y.
        q = self.config.accel_noise_mps2**2
        a = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]) * q
        Q = np.zeros((4, 4))
        Q[np.ix_([0, 2], [0, 2])] = a
        Q[np.ix_([1, 3], [1, 3])] = a
        return Q

    def _R(self) -> np.ndarray:
        c = self.config
        return np.diag([c.position_noise_m**2, c.position_noise_m**2, c.velocity_noise_mps**2, c.velocity_noise_mps**2])

    # ---- step ---------------------------------------------------------------------------------
    def clean(self, detections: list[Detection], score_thresholds: Sequence[float] | None = None) -> tuple[list[Detection], list[str]]:
        """Drop non-finite and low-score detections and suppress duplicates (keep the best-scored).
        score_thresholds: one per detection, in place of config.score_threshold (the full
        stack's near field); None: config.score_threshold for all."""
        events = []
        if score_thresholds is None:
            score_thresholds = [self.config.score_threshold] * len(detections)
        elif len(score_thresholds) != len(detections):
            raise ValueError(f"score_thresholds: {len(score_thresholds)} thresholds for {len(detections)} detections")
        finite = [(d, t) for d, t in zip(detections, score_thresholds) if d.is_finite()]
        if len(finite) < len(detections):
            events.append(f"dropped_non_finite_detections:{len(detections) - len(finite)}")
        kept: list[Detection] = []
        for d in sorted((d for d, t in finite if d.score >= t), key=lambda d: -d.score):
            if any(np.hypot(d.x - k.x, d.y - k.y) < self.config.duplicate_radius_m for k in kept):
                events.append("suppressed_duplicate_detection")
                continue
            kept.append(d)
        return kept, events

    def step(self, state: TrackerState, detections: list[Detection], dt_s: float,
             score_thresholds: Sequence[float] | None = None) -> tuple[TrackerState, TrackerReport]:
        """One frame: detections (world frame) in, the new state and what happened out;
        score_thresholds as in clean()."""
        cfg = self.config
        dets, events = self.clean(list(detections), score_thresholds)
        if not detections:
            events.append("no_detections")
        F, Q, R = self._F(dt_s), self._Q(dt_s), self._R()
        H = np.eye(4) if cfg.measure_velocity else np.eye(4)[:2]
        if not cfg.measure_velocity:
            R = R[:2, :2]
        predicted = []
        for tr in state.tracks:
            x, P = kf_predict(tr.state, tr.covariance, F, Q)
            predicted.append(replace(tr, state=x, covariance=P, age=tr.age + 1, provisional=False))
        # Association: Hungarian on centre distance (or Mahalanobis), gated.
        matches: list[tuple[int, int]] = []
        if predicted and dets:
            track_xy = np.array([tr.state[:2] for tr in predicted])  # (T, 2)
            det_xy = np.array([[d.x, d.y] for d in dets])  # (D, 2)
            delta = det_xy[None, :, :] - track_xy[:, None, :]  # (T, D, 2)
            if cfg.use_mahalanobis:
                S_inv = np.linalg.inv(np.array([tr.covariance[:2, :2] + R[:2, :2] for tr in predicted]))  # (T, 2, 2)
                score = np.einsum("tdi,tij,tdj->td", delta, S_inv, delta)
                gate = cfg.mahalanobis_gate
            else:
                score = np.linalg.norm(delta, axis=-1)
                gate = cfg.gate_m
            cost = np.where(score <= gate, score, 1e6)
            rows, cols = linear_sum_assignment(cost)
            matches = [(int(r), int(c)) for r, c in zip(rows, cols) if cost[r, c] < 1e6]
            if cfg.recover_gate_m > 0:
                matches += self._recover(predicted, dets, matches, np.linalg.norm(delta, axis=-1))
        matched_tracks = {i for i, _ in matches}
        matched_dets = {j for _, j in matches}
        new_tracks: list[Track] = []
        report_matches = []
        P0 = np.diag([cfg.position_noise_m**2, cfg.position_noise_m**2, 4.0 * cfg.velocity_noise_mps**2, 4.0 * cfg.velocity_noise_mps**2])
        for i, j in matches:
            tr, d = predicted[i], dets[j]
            # The first measured velocity: the state and the yaw restart from this detection, as
            # at a birth. (Filtering the position instead left it lagging the car by its first
            # frame's motion -- 1 m at 25 m/s -- and the velocity then overshot by 11 %. A
            # one-frame history leaves the yaw unmeasured like the velocity: on highway-dense
            # seeds 227, 228 and 233 every car of the first frame came out 1.5-2.5 rad off, the
            # next frame's within 0.05; smoothed from the first frame's, the car 10 m ahead in
            # the ego's lane kept 0.8 rad for its whole short life, the MPC read it as leaving
            # the lane and the ego ran into it.)
            restart = d.velocity_known and not tr.velocity_known
            if restart:
                x, P = np.array([d.x, d.y, d.vx, d.vy], dtype=float), P0.copy()
            elif cfg.measure_velocity and d.velocity_known:
                x, P = kf_update(tr.state, tr.covariance, np.array([d.x, d.y, d.vx, d.vy]), R, H)
            else:
                x, P = kf_update(tr.state, tr.covariance, np.array([d.x, d.y]), R[:2, :2], H[:2])
            velocity_known = tr.velocity_known or d.velocity_known
            disagreements = 0
            heading = self._state_heading(x, P) if velocity_known else None
            if restart:
                yaw = self._detection_yaw(d)
            else:
                yaw, disagreements = self._smoothed_yaw(tr, d, heading)
            if heading is not None and cfg.velocity_heading:
                yaw = heading
            a = cfg.size_smoothing
            hits = tr.hits + 1
            new_tracks.append(
                replace(
                    tr,
                    state=x,
                    covariance=P,
                    yaw=yaw,
                    length=(1 - a) * tr.length + a * d.length,
                    width=(1 - a) * tr.width + a * d.width,
                    score=d.score,
                    hits=hits,
                    misses=0,
                    confirmed=tr.confirmed or (hits >= cfg.min_hits and velocity_known),
                    forecasts=d.forecasts,
                    forecast_probs=d.forecast_probs,
                    forecast_origin=_origin(d),
                    velocity_known=velocity_known,
                    yaw_disagreements=disagreements,
                )
            )
            report_matches.append((tr.track_id, j))
        died = []
        for i, tr in enumerate(predicted):
            if i in matched_tracks:
                continue
            if tr.misses + 1 > (min(cfg.max_age, tr.hits) if cfg.coast_by_hits else cfg.max_age):
                died.append(tr.track_id)
                continue
            # Coasting: the detection's forecast is stale, so the planner falls back to constant velocity.
            new_tracks.append(replace(tr, misses=tr.misses + 1, forecasts=None, forecast_probs=None, forecast_origin=None))
        born = []
        next_id = state.next_id
        # A birth without a measured velocity: the detection's prior velocity (the full stack's:
        # the ego's) with an uninformative variance, so the prediction's uncertainty (a
        # Mahalanobis gate) covers any car's first step. With a 0 prior, 7 of the 34 cars near
        # the ego at frame 2 of 24 replayed episodes (seeds 250-252) had moved out of the 3 m
        # gate and were born again, unseen for a frame.
        P0_unknown = P0.copy()
        P0_unknown[2, 2] = P0_unknown[3, 3] = UNKNOWN_VELOCITY_STD_MPS**2
        for j, d in enumerate(dets):
            if j in matched_dets:
                continue
            new_tracks.append(
                Track(
                    track_id=next_id,
                    state=np.array([d.x, d.y, d.vx, d.vy], dtype=float),
                    covariance=P0.copy() if d.velocity_known else P0_unknown,
                    yaw=self._detection_yaw(d),
                    length=d.length,
                    width=d.width,
                    score=d.score,
                    hits=1,
                    misses=0,
                    age=0,
                    confirmed=cfg.min_hits <= 1 and d.velocity_known,
                    provisional=cfg.report_first_frame and not d.velocity_known,
                    forecasts=d.forecasts,
                    forecast_probs=d.forecast_probs,
                    forecast_origin=_origin(d),
                    velocity_known=d.velocity_known,
                )
            )
            born.append(next_id)
            next_id += 1
        new_state = TrackerState(tuple(sorted(new_tracks, key=lambda t: t.track_id)), next_id, state.frame + 1)
        return new_state, TrackerReport(tuple(report_matches), tuple(born), tuple(died), tuple(events))

    def _recover(self, predicted: list[Track], dets: list[Detection], matches: list[tuple[int, int]],
                 distance: np.ndarray) -> list[tuple[int, int]]:
        """Second stage: (track, detection) pairs among the confirmed tracks and the detections
        the first stage left unmatched, Hungarian on centre distance (distance (T, D) [m]) within
        recover_gate_m."""
        used_t = {i for i, _ in matches}
        used_d = {j for _, j in matches}
        ti = [i for i, tr in enumerate(predicted) if i not in used_t and tr.confirmed]
        di = [j for j in range(len(dets)) if j not in used_d]
        if not ti or not di:
            return []
        sub = distance[np.ix_(ti, di)]
        cost = np.where(sub <= self.config.recover_gate_m, sub, 1e6)
        rows, cols = linear_sum_assignment(cost)
        return [(ti[r], di[c]) for r, c in zip(rows, cols) if cost[r, c] < 1e6]

    @staticmethod
    def reported(state: TrackerState) -> tuple[Track, ...]:
        """Confirmed and provisional tracks (what the planner sees; a provisional track's
        velocity and yaw are its birth detection's prior, `Track.velocity_known` is False)."""
        return tuple(t for t in state.tracks if t.confirmed or t.provisional)


def _origin(d: Detection) -> np.ndarray | None:
    return None if d.forecasts is None else np.array([d.x, d.y, d.vx, d.vy], dtype=float)


def constant_velocity_forecast(track: Track, steps: int = FORECAST_STEPS, dt_s: float = 0.1) -> np.ndarray:
    t = dt_s * np.arange(1, steps + 1)
    return track.position[None, :] + t[:, None] * track.velocity[None, :]
