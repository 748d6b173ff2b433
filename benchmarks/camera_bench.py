"""Camera rig benchmark: time to render all six cameras at the default resolution.

The scene is a real highway-env road (highway-v0, reset(seed)); the traffic is moved forward by
constant-velocity extrapolation between frames so each frame differs without paying for
highway-env's own step. Run as a script to print the numbers and, with --png, to write the
example picture of the six views.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from sims.camera import CameraRig, CameraRigConfig, boxes_in_ego_frame, save_views_png
from sims.types import VehicleState


def _vehicle_state(vehicle: object, vehicle_id: int) -> VehicleState:
    pos, vel = vehicle.position, vehicle.velocity  # type: ignore[attr-defined]
    return VehicleState(
        vehicle_id=vehicle_id,
        x=float(pos[0]),
        y=float(pos[1]),
        heading=float(vehicle.heading),  # type: ignore[attr-defined]
        speed=float(vehicle.speed),  # type: ignore[attr-defined]
        vx=float(vel[0]),
        vy=float(vel[1]),
        length=float(vehicle.LENGTH),  # type: ignore[attr-defined]
        width=float(vehicle.WIDTH),  # type: ignore[attr-defined]
        lane_index=vehicle.lane_index,  # type: ignore[attr-defined]
        on_road=bool(vehicle.on_road),  # type: ignore[attr-defined]
        crashed=bool(vehicle.crashed),  # type: ignore[attr-defined]
    )


def highway_scene(
    env_id: str = "highway-v0", seed: int = 0, config: dict | None = None, steps: int = 0
) -> tuple[object, VehicleState, tuple[VehicleState, ...]]:
    """(road network, ego, others) of a highway-env environment after reset(seed) and `steps`
    policy steps of the default (discrete) action IDLE."""
    import gymnasium
    import highway_env  # noqa: F401  (registers the environments)

    env = gymnasium.make(env_id, config=config) if config else gymnasium.make(env_id)
    env.reset(seed=seed)
    for _ in range(steps):
        env.step(1)  # IDLE in DiscreteMetaAction
    road, ego_vehicle = env.unwrapped.road, env.unwrapped.vehicle
    states = [_vehicle_state(v, i) for i, v in enumerate(road.vehicles)]
    ego = next(s for s, v in zip(states, road.vehicles) if v is ego_vehicle)
    others = tuple(s for s in states if s.vehicle_id != ego.vehicle_id)
    network = road.network
    env.close()
    return network, ego, others


def _advance(state: VehicleState, dt_s: float) -> VehicleState:
    return VehicleState(
        **{**state.__dict__, "x": state.x + state.vx * dt_s, "y": state.y + state.vy * dt_s}
    )


def run_camera_bench(n_frames: int = 200, seed: int = 0, config: CameraRigConfig | None = None) -> dict[str, float]:
    """Render n_frames frames of six cameras; returns render_median_ms, render_p95_ms [ms] and
    prepare_ms (road raster, once per episode) and visible_vehicles (mean count drawn)."""
    network, ego, others = highway_scene(seed=seed)
    rig = CameraRig(config or CameraRigConfig())
    t0 = time.perf_counter()
    rig.prepare(network)
    prepare_ms = (time.perf_counter() - t0) * 1e3
    rig.render(ego, others)  # warm-up
    times, drawn = [], []
    for k in range(n_frames):
        dt = 0.1 * k
        ego_k = _advance(ego, dt)
        others_k = tuple(_advance(o, dt) for o in others)
        t0 = time.perf_counter()
        frame = rig.render(ego_k, others_k, time_s=dt, with_instance_ids=True)
        times.append((time.perf_counter() - t0) * 1e3)
        drawn.append(len(np.unique(frame.instance_ids)) - 1)
    arr = np.asarray(times)
    return {
        "render_median_ms": float(np.median(arr)),
        "render_p95_ms": float(np.percentile(arr, 95)),
        "prepare_ms": float(prepare_ms),
        "visible_vehicles": float(np.mean(drawn)),
        "frames": float(n_frames),
    }


def write_example_png(path: str | Path, seed: int = 6, steps: int = 4) -> Path:
    """The six views of a highway-env scene with projected ground-truth boxes, beside a BEV."""
    network, ego, others = highway_scene(
        "highway-v0", seed=seed, config={"lanes_count": 4, "vehicles_count": 50, "vehicles_density": 1.5}, steps=steps
    )
    rig = CameraRig()
    rig.prepare(network)
    frame = rig.render(ego, others)
    near = tuple(o for o in others if np.hypot(o.x - ego.x, o.y - ego.y) <= rig.config.max_range_m)
    boxes = boxes_in_ego_frame(ego, near, rig.config.vehicle_height_m)
    return save_views_png(
        frame,
        path,
        boxes_ego=boxes,
        bev=rig.render_bev(ego),
        box_ids=[o.vehicle_id for o in near],
        title=f"highway-v0 seed {seed}, step {steps}: six cameras (ring F FR BR B BL FL), ground-truth boxes as wireframes",
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--png", type=Path, default=None, help="also write the example picture here")
    parser.add_argument("--png-seed", type=int, default=6)
    parser.add_argument("--png-steps", type=int, default=4)
    args = parser.parse_args()
    print(json.dumps(run_camera_bench(n_frames=args.frames), indent=2))
    if args.png is not None:
        print(write_example_png(args.png, seed=args.png_seed, steps=args.png_steps))


if __name__ == "__main__":
    main()
