"""Six-camera pinhole rig rendered from the simulator's ground truth.

highway-env only draws a top-down picture; FlowAD needs a ring of cameras whose images it cuts
into flow units along width. This module renders that ring in numpy: the ground plane (road,
lane markings from the lanes' line types, off-road), vehicles as shaded 3-D boxes with
occlusion, and sky, plus the calibration a detection head needs to project 3-D points.

Frames (see notes/highway-env.md):
- world: highway-env's frame, x along the road, y to the *right*, z up (ground at z = 0).
- ego: origin at the ego centre on the ground, x forward, y right, z up. Because y points right
  and z up, this frame is left-handed, so the rotation part of every ego -> camera transform has
  determinant -1. Use the matrices as given; do not re-orthonormalise them into SO(3).
- camera: OpenCV, x right, y down, z forward (optical axis).
- pixels: (u, v) = (column, row) in continuous coordinates; pixel (col, row) covers
  [col, col + 1) x [row, row + 1) and its centre is (col + 0.5, row + 0.5).

Speed comes from two facts: pixel rays are fixed in the ego frame, so each ground pixel's
ground point is precomputed once and a frame only moves those points into the world and reads a
per-episode raster of the road; vehicles are ray-cast only inside the pixel rectangle their
projected box covers (slab test against the oriented box, nearest hit per pixel).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from sims.types import VehicleState

CAMERA_NAMES: tuple[str, ...] = ("F", "FR", "BR", "B", "BL", "FL")
"""Ring order (azimuth, clockwise seen from above = toward +y): FlowAD pads each view with its
ring neighbours, so the concatenated views [F|FR|BR|B|BL|FL] form one continuous panorama."""

CAMERA_YAWS_DEG: tuple[float, ...] = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)
"""Yaw of each camera's optical axis from ego +x [deg]; positive turns toward +y (right)."""

NUM_CAMERAS = len(CAMERA_NAMES)

# Ground raster classes (uint8). Their order matters: when lanes overlap, the larger class wins.
OFFROAD, ROAD, MARKING = 0, 1, 2

_STRIPE_SPACING_M = 4.33  # highway-env's LaneGraphics.STRIPE_SPACING
_STRIPE_LENGTH_M = 3.0  # LaneGraphics.STRIPE_LENGTH
_MARKING_WIDTH_M = 0.3  # LaneGraphics.STRIPE_WIDTH
_NEAR_M = 0.05  # near clipping distance [m]
_NUM_SHADES = 4
_FOG_LEVELS = 24
_SKY_LEVELS = 32

# Colours [RGB uint8]. Per class 4 shades, indexed by a hash of the ground cell (a static texture
# that moves with the world, so image motion carries ego motion even on plain asphalt).
_PALETTE = np.array(
    [
        [[74, 112, 58], [66, 104, 52], [82, 120, 62], [70, 100, 55]],  # off-road grass
        [[96, 96, 102], [92, 92, 98], [100, 100, 105], [90, 90, 95]],  # asphalt
        [[236, 236, 228], [230, 230, 222], [240, 240, 232], [226, 226, 220]],  # white paint
    ],
    dtype=np.float32,
)
_SKY_HORIZON = np.array([196, 214, 236], dtype=np.float32)
_SKY_ZENITH = np.array([96, 146, 220], dtype=np.float32)
_HAZE = np.array([186, 200, 216], dtype=np.float32)
_GLASS = np.array([40, 52, 66], dtype=np.float32)
_TAIL_LIGHT = np.array([200, 20, 20], dtype=np.float32)
_HEAD_LIGHT = np.array([250, 246, 200], dtype=np.float32)


# --------------------------------------------------------------------------------------------
# Configuration and frame types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraRigConfig:
    """Camera rig settings.

    width_px, height_px: image size per camera (128 x 64 gives 32/16/8/4 feature columns at
    strides 4/8/16/32); hfov_deg: horizontal field of view, a bit over 360/6 so neighbours
    overlap; mount_height_m: optical centre above the ground; mount_forward_m: optical centre
    ahead of the ego centre (all six cameras share one centre); pitch_deg: downward tilt of every
    camera (0 = horizon through the image centre; the default 12 puts the horizon near the top,
    because nothing above it is of use -- vehicle roofs are at mount height -- and lets the image
    show the ground from 2.7 m out instead of 4.8 m, so a car alongside is seen with its wheels on
    the road, the cue for its distance); max_range_m: vehicles farther than this (centre
    distance) are not drawn and haze reaches its maximum there; vehicle_height_m /
    static_object_height_m: box heights (highway-env has none); raster_resolution_m: ground raster
    cell size; raster_margin_m: off-road border kept around the lanes; max_raster_cells: a raster
    bigger than this is built at a coarser resolution; fog: blend distant pixels toward haze;
    supersample: rays per pixel along each axis (s x s, averaged). A real sensor integrates the
    light over each pixel's area, so an edge that covers part of a pixel gives it a mixed colour
    and its position is readable to a fraction of a pixel; one ray through the pixel centre
    (supersample = 1) snaps every edge to whole pixels -- at 64 x 128 px one row at a car's
    ground contact spans 2.6 m of range at 20 m.
    """

    width_px: int = 128
    height_px: int = 64
    hfov_deg: float = 64.0
    mount_height_m: float = 1.5
    mount_forward_m: float = 0.0
    pitch_deg: float = 12.0
    max_range_m: float = 80.0
    vehicle_height_m: float = 1.5
    static_object_height_m: float = 1.0
    raster_resolution_m: float = 0.2
    raster_margin_m: float = 20.0
    max_raster_cells: int = 60_000_000
    fog: bool = True
    supersample: int = 1

    def __post_init__(self) -> None:
        # Each key's test and the range it states when it fails.
        checks = {
            "width_px": (isinstance(self.width_px, int) and self.width_px >= 2, "an integer >= 2"),
            "height_px": (isinstance(self.height_px, int) and self.height_px >= 2, "an integer >= 2"),
            "hfov_deg": (1.0 <= self.hfov_deg <= 170.0, "1 to 170"),
            "mount_height_m": (self.mount_height_m > 0.0, "> 0"),
            "pitch_deg": (-45.0 <= self.pitch_deg <= 45.0, "-45 to 45"),
            "max_range_m": (self.max_range_m > 0.0, "> 0"),
            "vehicle_height_m": (self.vehicle_height_m > 0.0, "> 0"),
            "static_object_height_m": (self.static_object_height_m > 0.0, "> 0"),
            "raster_resolution_m": (self.raster_resolution_m > 0.0, "> 0"),
            "raster_margin_m": (self.raster_margin_m >= 0.0, ">= 0"),
            "max_raster_cells": (isinstance(self.max_raster_cells, int) and self.max_raster_cells > 0, "an integer > 0"),
            "supersample": (isinstance(self.supersample, int) and 1 <= self.supersample <= 8, "an integer 1 to 8"),
        }
        for key, (ok, allowed) in checks.items():
            if not ok:
                raise ValueError(f"CameraRigConfig.{key} out of range: {getattr(self, key)!r} (allowed: {allowed})")

    @property
    def focal_px(self) -> float:
        """Focal length [px], the same along u and v (square pixels)."""
        return (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)


# Rig settings added after datasets and checkpoints had been recorded without them: a record that
# lacks one was made with its value from before it existed (one ray per pixel), not an unknown one.
RIG_DEFAULTS_OF_OLD_RECORDS = {"supersample": 1}


def normalised_rig(camera: dict) -> dict:
    """A recorded rig (CameraRigConfig as a dict: a dataset manifest's or a checkpoint's
    "camera") with the settings it predates filled in, so that old and new records of the same
    rig compare equal."""
    return {**RIG_DEFAULTS_OF_OLD_RECORDS, **camera}


@dataclass(frozen=True)
class SensorFrame:
    """One frame of the six-camera ring.

    images: (6, H, W, 3) uint8 RGB, cameras in `camera_names` order (F, FR, BR, B, BL, FL);
    intrinsics: (6, 3, 3) pinhole K [px]; extrinsics: (6, 4, 4) ego -> camera transforms
    (p_cam = E @ [p_ego, 1]); timestamp_s [s]; camera_names: (6,) names;
    instance_ids: optional (6, H, W) int32, the vehicle_id that drew each pixel, -1 for ground
    and sky (ground truth for tests and debugging, never for the learned stack).
    """

    images: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    timestamp_s: float
    camera_names: tuple[str, ...] = CAMERA_NAMES
    instance_ids: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.camera_names)
        if self.images.ndim != 4 or self.images.shape[0] != n or self.images.shape[3] != 3:
            raise ValueError(f"SensorFrame.images must be ({n}, H, W, 3); got {self.images.shape}")
        if self.images.dtype != np.uint8:
            raise ValueError(f"SensorFrame.images must be uint8; got {self.images.dtype}")
        if self.intrinsics.shape != (n, 3, 3):
            raise ValueError(f"SensorFrame.intrinsics must be ({n}, 3, 3); got {self.intrinsics.shape}")
        if self.extrinsics.shape != (n, 4, 4):
            raise ValueError(f"SensorFrame.extrinsics must be ({n}, 4, 4); got {self.extrinsics.shape}")
        if self.instance_ids is not None and self.instance_ids.shape != self.images.shape[:3]:
            raise ValueError(
                f"SensorFrame.instance_ids must be {self.images.shape[:3]}; got {self.instance_ids.shape}"
            )

    @property
    def image_wh(self) -> tuple[int, int]:
        """(width, height) of every image [px]."""
        return int(self.images.shape[2]), int(self.images.shape[1])

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`project_points` with this frame's calibration and image size."""
        return project_points(points_ego, self.intrinsics, self.extrinsics, image_wh=self.image_wh)


@dataclass(frozen=True)
class RoadRaster:
    """Top-down raster of a road network with a static ground texture.

    codes: (ny, nx) uint8, class * 4 + shade, class in {OFFROAD, ROAD, MARKING} and shade in 0..3
    a fixed per-cell texture variant; cell (iy, ix) covers world
    x in origin_x + [ix, ix + 1) * resolution_m, y in origin_y + [iy, iy + 1) * resolution_m.
    The outermost ring of cells is always off-road, so points outside the raster read off-road.
    """

    codes: np.ndarray
    origin_x: float
    origin_y: float
    resolution_m: float

    @property
    def classes(self) -> np.ndarray:
        """(ny, nx) uint8 classes."""
        return self.codes >> 2

    def flat_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat cell index of world points x, y [m], clipped to the raster border."""
        inv = 1.0 / self.resolution_m
        ny, nx = self.codes.shape
        ix = np.clip(((x - self.origin_x) * inv).astype(np.int64), 0, nx - 1)
        iy = np.clip(((y - self.origin_y) * inv).astype(np.int64), 0, ny - 1)
        return iy * nx + ix

    def codes_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Codes (class * 4 + shade) at world points x, y [m]."""
        return np.take(self.codes.reshape(-1), self.flat_index(x, y))

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Classes at world points x, y [m] (same shape); OFFROAD outside the raster."""
        return self.codes_at(x, y) >> 2


@dataclass(frozen=True)
class BevImage:
    """Bird's-eye raster of the road in the ego frame.

    image: (Hb, Wb, 3) uint8; row 0 is the far front (x = x_range_m[1]), column 0 is the far left
    (y = y_range_m[0]), so ego +x points up and ego +y (right) points right on screen.
    """

    image: np.ndarray
    x_range_m: tuple[float, float]
    y_range_m: tuple[float, float]


class PoseLike(Protocol):
    """Anything with a planar pose: VehicleState, EgoPose."""

    x: float
    y: float
    heading: float


# --------------------------------------------------------------------------------------------
# Calibration and geometry helpers
# --------------------------------------------------------------------------------------------


def rig_calibration(config: CameraRigConfig) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics (6, 3, 3) and ego -> camera extrinsics (6, 4, 4) of the rig."""
    f = config.focal_px
    k = np.array([[f, 0.0, config.width_px / 2.0], [0.0, f, config.height_px / 2.0], [0.0, 0.0, 1.0]])
    intrinsics = np.repeat(k[None], NUM_CAMERAS, axis=0)
    centre = np.array([config.mount_forward_m, 0.0, config.mount_height_m])
    pitch = math.radians(config.pitch_deg)
    extrinsics = np.zeros((NUM_CAMERAS, 4, 4))
    for i, yaw_deg in enumerate(CAMERA_YAWS_DEG):
        yaw = math.radians(yaw_deg)
        horizontal = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        forward = math.cos(pitch) * horizontal - math.sin(pitch) * up
        right = np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # +90 deg of yaw: toward +y
        down = -math.sin(pitch) * horizontal - math.cos(pitch) * up
        rot = np.stack([right, down, forward])  # rows: camera axes in ego coordinates
        extrinsics[i, :3, :3] = rot
        extrinsics[i, :3, 3] = -rot @ centre
        extrinsics[i, 3, 3] = 1.0
    return intrinsics, extrinsics


def project_points(
    points_ego: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    *,
    image_wh: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Project ego-frame points into every camera.

    points_ego: (P, 3) [m]; intrinsics (N, 3, 3); extrinsics (N, 4, 4) ego -> camera;
    image_wh: (width, height) [px]. Returns pixels (N, P, 2) as (u, v) and valid (N, P) bool:
    in front of the camera (z > 5 cm) and inside the image. Pixels behind a camera are NaN.
    """
    pts = np.asarray(points_ego, dtype=float).reshape(-1, 3)
    cam = np.einsum("nij,pj->npi", extrinsics[:, :3, :3], pts) + extrinsics[:, None, :3, 3]  # (N, P, 3)
    z = cam[..., 2]
    in_front = z > _NEAR_M
    safe_z = np.where(in_front, z, np.nan)
    img = np.einsum("nij,npj->npi", intrinsics, cam)  # (N, P, 3)
    uv = img[..., :2] / safe_z[..., None]
    w, h = image_wh
    with np.errstate(invalid="ignore"):
        inside = (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    return uv, in_front & inside


def pixel_to_ray(
    pixels: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rays through pixels of one camera, in the ego frame.

    pixels: (..., 2) (u, v) [px]; intrinsics (3, 3); extrinsics (4, 4) ego -> camera.
    Returns origins (..., 3) [m] (the optical centre) and unit directions (..., 3).
    """
    pix = np.asarray(pixels, dtype=float)
    homog = np.concatenate([pix, np.ones(pix.shape[:-1] + (1,))], axis=-1)
    d_cam = homog @ np.linalg.inv(intrinsics).T
    rot = extrinsics[:3, :3]
    rot_inv = np.linalg.inv(rot)  # not rot.T: calibration error may leave it non-orthogonal
    d_ego = d_cam @ rot_inv.T
    d_ego /= np.linalg.norm(d_ego, axis=-1, keepdims=True)
    origin = -rot_inv @ extrinsics[:3, 3]
    return np.broadcast_to(origin, d_ego.shape).copy(), d_ego


def ray_to_pixel(directions_ego: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Pixel (..., 2) where rays leaving one camera's optical centre along directions_ego
    (..., 3) land; NaN for directions pointing behind the camera. Inverse of `pixel_to_ray`."""
    d_cam = np.asarray(directions_ego, dtype=float) @ extrinsics[:3, :3].T
    z = d_cam[..., 2:3]
    with np.errstate(invalid="ignore", divide="ignore"):
        uvw = d_cam @ intrinsics.T
        uv = uvw[..., :2] / np.where(z > 0, uvw[..., 2:3], np.nan)
    return uv


def world_to_ego(pose: PoseLike, points: np.ndarray) -> np.ndarray:
    """World points (..., 2) or (..., 3) [m] into the frame of pose (x forward, y right); z kept."""
    pts = np.asarray(points, dtype=float)
    c, s = math.cos(pose.heading), math.sin(pose.heading)
    dx, dy = pts[..., 0] - pose.x, pts[..., 1] - pose.y
    out = pts.copy()
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    return out


def ego_to_world(pose: PoseLike, points: np.ndarray) -> np.ndarray:
    """Inverse of `world_to_ego`."""
    pts = np.asarray(points, dtype=float)
    c, s = math.cos(pose.heading), math.sin(pose.heading)
    out = pts.copy()
    out[..., 0] = c * pts[..., 0] - s * pts[..., 1] + pose.x
    out[..., 1] = s * pts[..., 0] + c * pts[..., 1] + pose.y
    return out


def boxes_in_ego_frame(ego: PoseLike, vehicles: Sequence[VehicleState], height_m: float) -> np.ndarray:
    """Ground-truth boxes (M, 7) = (x, y, z, length, width, height, yaw) in the ego frame.

    x, y [m] box centre, z [m] centre height (height_m / 2); yaw [rad] relative to the ego
    heading, positive toward +y (right).
    """
    if not vehicles:
        return np.zeros((0, 7))
    xy = np.array([[v.x, v.y] for v in vehicles])
    local = world_to_ego(ego, xy)
    yaw = np.array([v.heading for v in vehicles]) - ego.heading
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    dims = np.array([[v.length, v.width] for v in vehicles])
    z = np.full(len(vehicles), height_m / 2.0)
    return np.column_stack([local, z, dims, np.full(len(vehicles), height_m), yaw])


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (M, 8, 3) of boxes (M, 7) (see `boxes_in_ego_frame`).

    Bottom face first, then top, each front-left, front-right, rear-right, rear-left
    (front = +x of the box, right = +y).
    """
    b = np.asarray(boxes, dtype=float).reshape(-1, 7)
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=float)
    sy = np.array([-1, 1, 1, -1, -1, 1, 1, -1], dtype=float)
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1], dtype=float)
    lx = sx * b[:, 3:4] / 2
    ly = sy * b[:, 4:5] / 2
    c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
    x = b[:, 0:1] + c * lx - s * ly
    y = b[:, 1:2] + s * lx + c * ly
    z = b[:, 2:3] + sz * b[:, 5:6] / 2
    return np.stack([x, y, z], axis=-1)


BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)
"""Corner index pairs of the 12 box edges (corner order of `box_corners`)."""


@functools.lru_cache(maxsize=4096)
def _vehicle_color_cached(vehicle_id: int) -> tuple[float, float, float]:
    hue = (vehicle_id * 0.6180339887) % 1.0
    sat = 0.55 + 0.3 * ((vehicle_id * 0.37) % 1.0)
    val = 0.75 + 0.2 * ((vehicle_id * 0.53) % 1.0)
    i = int(hue * 6) % 6
    f = hue * 6 - int(hue * 6)
    p, q, t = val * (1 - sat), val * (1 - f * sat), val * (1 - (1 - f) * sat)
    r, g, b = [(val, t, p), (q, val, p), (p, val, t), (p, q, val), (t, p, val), (val, p, q)][i]
    return r * 255.0, g * 255.0, b * 255.0


def vehicle_color(vehicle_id: int) -> np.ndarray:
    """A stable, saturated RGB colour (3,) float32 in [0, 255] for a vehicle id."""
    return np.array(_vehicle_color_cached(int(vehicle_id)), dtype=np.float32)


# --------------------------------------------------------------------------------------------
# Road raster
# --------------------------------------------------------------------------------------------


def _cell_hash(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    """Well-mixed uint32 hash of integer cell indices (a texture with no visible structure)."""
    h = ix.astype(np.uint32) * np.uint32(0x9E3779B1) + iy.astype(np.uint32) * np.uint32(0x85EBCA77)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(13)
    return (h >> np.uint32(7)).astype(np.int64)


def _lane_local_coordinates(lane: object, px: np.ndarray, py: np.ndarray, s_samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised (s, r) of world points for a highway-env lane (r > 0 toward the lane's right)."""
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    if isinstance(lane, StraightLane):  # SineLane is a StraightLane subclass
        dx, dy = px - lane.start[0], py - lane.start[1]
        s = dx * lane.direction[0] + dy * lane.direction[1]
        r = dx * lane.direction_lateral[0] + dy * lane.direction_lateral[1]
        if isinstance(lane, SineLane):
            r = r - lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
        return s, r
    if isinstance(lane, CircularLane):
        dx, dy = px - lane.center[0], py - lane.center[1]
        phi = np.arctan2(dy, dx)
        dphi = np.mod(lane.direction * (phi - lane.start_phase), 2 * np.pi)
        return dphi * lane.radius, lane.direction * (lane.radius - np.hypot(dx, dy))
    # Any other lane type: project onto a densely sampled centre polyline.
    centre = np.array([lane.position(float(s), 0.0) for s in s_samples])  # (K, 2)
    a, b = centre[:-1], centre[1:]
    seg = b - a
    seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    tang = seg / seg_len[:, None]
    rel_x = px[:, None] - a[None, :, 0]
    rel_y = py[:, None] - a[None, :, 1]
    along = np.clip(rel_x * tang[None, :, 0] + rel_y * tang[None, :, 1], 0.0, seg_len[None])
    lat = -rel_x * tang[None, :, 1] + rel_y * tang[None, :, 0]
    dist2 = (rel_x - along * tang[None, :, 0]) ** 2 + (rel_y - along * tang[None, :, 1]) ** 2
    k = np.argmin(dist2, axis=1)
    rows = np.arange(px.size)
    return s_samples[k] + along[rows, k], lat[rows, k]


def _iter_lanes(network: object):
    for tos in network.graph.values():  # type: ignore[attr-defined]
        for lanes in tos.values():
            yield from lanes


def build_road_raster(
    network: object, resolution_m: float = 0.2, margin_m: float = 10.0, max_cells: int = 60_000_000
) -> RoadRaster:
    """Rasterise a highway-env RoadNetwork (road surface and lane markings) once per episode.

    Lanes are processed in chunks of at most 40 m along their length so that each chunk only
    touches the cells in its bounding box. If the raster would exceed max_cells, the resolution
    is coarsened to fit.
    """
    from highway_env.road.lane import CircularLane, LineType

    lanes = list(_iter_lanes(network))
    if not lanes:
        raise ValueError("road network has no lanes")
    # Bounds from sampled lane edges.
    edge_pts = []
    for lane in lanes:
        n = max(2, min(400, int(lane.length / 5.0) + 2))
        for s in np.linspace(0.0, lane.length, n):
            w = lane.width_at(float(s)) / 2 + _MARKING_WIDTH_M
            edge_pts.append(lane.position(float(s), -w))
            edge_pts.append(lane.position(float(s), w))
    pts = np.asarray(edge_pts)
    lo = pts.min(axis=0) - margin_m
    hi = pts.max(axis=0) + margin_m
    res = resolution_m
    cells = np.prod(np.ceil((hi - lo) / res))
    if cells > max_cells:
        res = resolution_m * math.sqrt(cells / max_cells) * 1.001
    nx, ny = (np.ceil((hi - lo) / res)).astype(int) + 1
    classes = np.zeros((ny, nx), dtype=np.uint8)
    half_mark = max(_MARKING_WIDTH_M / 2, 0.5 * res)

    for lane in lanes:
        length = float(lane.length)
        chunk = 40.0
        if isinstance(lane, CircularLane):
            chunk = min(chunk, 0.5 * lane.radius)
        n_chunks = max(1, int(math.ceil(length / chunk)))
        bounds = np.linspace(0.0, length, n_chunks + 1)
        for c in range(n_chunks):
            s0, s1 = bounds[c], bounds[c + 1]
            s_samples = np.linspace(s0, s1, max(9, int((s1 - s0) / 0.5) + 2))
            w_half = max(lane.width_at(float(s)) for s in s_samples[::4]) / 2
            reach = w_half + half_mark + 1.0
            s_edge = np.append(s_samples[:: max(1, len(s_samples) // 8)], s1)
            box = np.array([lane.position(float(s), r) for s in s_edge for r in (-reach, reach)])
            ix0, iy0 = np.floor((box.min(axis=0) - lo) / res).astype(int)
            ix1, iy1 = np.ceil((box.max(axis=0) - lo) / res).astype(int)
            ix0, iy0 = max(ix0, 1), max(iy0, 1)  # the border ring stays off-road
            ix1, iy1 = min(ix1, nx - 1), min(iy1, ny - 1)
            if ix1 <= ix0 or iy1 <= iy0:
                continue
            gx, gy = np.meshgrid(np.arange(ix0, ix1), np.arange(iy0, iy1))
            px = lo[0] + (gx.ravel() + 0.5) * res
            py = lo[1] + (gy.ravel() + 0.5) * res
            s, r = _lane_local_coordinates(lane, px, py, s_samples)
            last = c == n_chunks - 1
            in_s = (s >= s0) & ((s <= s1) if last else (s < s1))
            cls = np.where(in_s & (np.abs(r) <= w_half + 0.5 * res), ROAD, OFFROAD).astype(np.uint8)
            for side, sign in ((0, -1.0), (1, 1.0)):
                kind = lane.line_types[side]
                if kind == LineType.NONE:
                    continue
                mark = in_s & (np.abs(r - sign * w_half) <= half_mark)
                if kind == LineType.STRIPED:
                    mark &= np.mod(s, _STRIPE_SPACING_M) < _STRIPE_LENGTH_M
                cls[mark] = MARKING
            view = classes[iy0:iy1, ix0:ix1]
            np.maximum(view, cls.reshape(view.shape), out=view)
    # Static texture: a hashed shade per 2 x 2 block of cells (0.4 m at the default resolution).
    gy, gx = np.ogrid[0:ny, 0:nx]
    shade = (_cell_hash(gx >> 1, gy >> 1) & (_NUM_SHADES - 1)).astype(np.uint8)
    codes = classes * np.uint8(_NUM_SHADES) + shade
    return RoadRaster(codes=codes, origin_x=float(lo[0]), origin_y=float(lo[1]), resolution_m=float(res))


# --------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Obstacles:
    """Boxes to ray-cast, in the ego frame: ids (V,), centre (V, 3), yaw (V,), half (V, 3), colour (V, 3)."""

    ids: np.ndarray
    centre: np.ndarray
    yaw: np.ndarray
    half: np.ndarray
    colour: np.ndarray


class CameraRig:
    """Six-camera renderer. Call `prepare(road_network)` once per episode, then `render(...)`.

    The only state is derived, read-only data: per-pixel rays (from the config) and the road
    raster (from the last road network), so renders are pure functions of their arguments.
    """

    def __init__(self, config: CameraRigConfig | None = None) -> None:
        self.config = config or CameraRigConfig()
        cfg = self.config
        self.intrinsics, self.extrinsics = rig_calibration(cfg)
        self.intrinsics.flags.writeable = False
        self.extrinsics.flags.writeable = False
        self.centre_ego = np.array([cfg.mount_forward_m, 0.0, cfg.mount_height_m])
        n, h, w = NUM_CAMERAS, cfg.height_px, cfg.width_px
        self._shape = (n, h, w)
        self._raster: RoadRaster | None = None
        self._network_ref: object | None = None
        # Supersampling renders the same views s times finer and averages each s x s block: the
        # fine rig's pixel (u', v') is this rig's (u' / s, v' / s), so its calibration and this
        # one's describe the same rays.
        self._fine: CameraRig | None = None
        if cfg.supersample > 1:
            s = cfg.supersample
            self._fine = CameraRig(dataclasses.replace(cfg, width_px=w * s, height_px=h * s, supersample=1))
            return

        cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        pix = np.stack([cols, rows], axis=-1)  # (H, W, 2)
        rays = np.stack([pixel_to_ray(pix, self.intrinsics[i], self.extrinsics[i])[1] for i in range(n)])
        self._rays = rays.reshape(-1, 3)  # (6*H*W, 3) unit directions in the ego frame
        self._rays_x, self._rays_y, self._rays_z = (np.ascontiguousarray(self._rays[:, k]) for k in range(3))

        dz = self._rays[:, 2]
        ground = dz < -1e-6
        self._ground_idx = np.flatnonzero(ground)  # flat pixel indices that see the ground
        t_ground = cfg.mount_height_m / -dz[ground]
        self._ground_t = np.full(self._rays.shape[0], np.inf)
        self._ground_t[ground] = t_ground
        g_xy = self.centre_ego[None, :2] + t_ground[:, None] * self._rays[ground, :2]
        self._ground_xy = g_xy  # (Ng, 2) ground points in the ego frame [m]
        horiz = np.hypot(self._rays[:, 0], self._rays[:, 1])
        fog = self._fog(t_ground * horiz[ground]) if cfg.fog else np.zeros(t_ground.shape)

        # Every pixel's colour is one row of a lookup table: ground rows are (fog level, raster
        # code), sky rows one per elevation level. A frame only adds the raster code to the
        # ground pixels' static offset and gathers; vehicles are painted over afterwards.
        n_codes = _PALETTE.shape[0] * _NUM_SHADES
        fog_levels = np.linspace(0.0, 0.85, _FOG_LEVELS, dtype=np.float32)[:, None, None]
        ground_lut = _PALETTE.reshape(1, n_codes, 3) + fog_levels * (_HAZE - _PALETTE.reshape(1, n_codes, 3))
        sky_w = np.linspace(0.0, 1.0, _SKY_LEVELS, dtype=np.float32)[:, None]
        sky_lut = _SKY_HORIZON + sky_w * (_SKY_ZENITH - _SKY_HORIZON)
        self._lut = np.round(np.concatenate([ground_lut.reshape(-1, 3), sky_lut])).astype(np.uint8)
        elevation = np.arcsin(np.clip(dz, -1, 1))
        sky_level = np.round(np.clip(elevation / 0.35, 0, 1) * (_SKY_LEVELS - 1)).astype(np.int64)
        self._lut_base = _FOG_LEVELS * n_codes + sky_level  # (6*H*W,) sky rows
        fog_level = np.round(fog / 0.85 * (_FOG_LEVELS - 1)).astype(np.int64)
        self._lut_base[ground] = fog_level * n_codes
        self._ground_lut_base = self._lut_base[ground].copy()

    # ---- per-episode -------------------------------------------------------------------------

    def prepare(self, road_network: object) -> RoadRaster:
        """Build (or reuse, for the same network object) the road raster. Returns it."""
        if self._fine is not None:
            self._raster = self._fine.prepare(road_network)
            return self._raster
        if self._raster is None or self._network_ref is not road_network:
            cfg = self.config
            self._raster = build_road_raster(
                road_network, cfg.raster_resolution_m, cfg.raster_margin_m, cfg.max_raster_cells
            )
            self._network_ref = road_network
        return self._raster

    @property
    def raster(self) -> RoadRaster:
        if self._raster is None:
            raise RuntimeError("CameraRig.prepare(road_network) must be called before rendering")
        return self._raster

    # ---- per-frame ---------------------------------------------------------------------------

    def render(
        self,
        ego: VehicleState,
        others: Sequence[VehicleState],
        static_objects: Sequence[VehicleState] = (),
        time_s: float = 0.0,
        *,
        with_instance_ids: bool = False,
    ) -> SensorFrame:
        """Render the six views from the ego pose.

        ego: the camera carrier (not drawn); others: vehicles drawn as vehicle_height_m boxes
        (any with the ego's vehicle_id is skipped); static_objects: boxes of
        static_object_height_m; time_s [s] becomes the frame timestamp.
        """
        if self._fine is not None:
            return self._downsample(self._fine.render(ego, others, static_objects, time_s,
                                                      with_instance_ids=with_instance_ids))
        raster = self.raster
        n, h, w = self._shape
        # Ground: precomputed ego-frame ground points -> world -> raster code -> colour row.
        c, sn = math.cos(ego.heading), math.sin(ego.heading)
        gx, gy = self._ground_xy[:, 0], self._ground_xy[:, 1]
        codes = raster.codes_at(c * gx - sn * gy + ego.x, sn * gx + c * gy + ego.y)
        rows = self._lut_base.copy()
        rows[self._ground_idx] = self._ground_lut_base + codes
        flat = np.take(self._lut, rows, axis=0)  # (6*H*W, 3)

        ids = np.full(n * h * w, -1, dtype=np.int32)
        obstacles = self._obstacles(ego, others, static_objects)
        if obstacles.ids.size:
            self._draw_boxes(obstacles, flat, ids)

        images = flat.reshape(n, h, w, 3)
        return SensorFrame(
            images=images,
            intrinsics=self.intrinsics,
            extrinsics=self.extrinsics,
            timestamp_s=float(time_s),
            camera_names=CAMERA_NAMES,
            instance_ids=ids.reshape(n, h, w) if with_instance_ids else None,
        )

    def render_bev(
        self,
        ego: PoseLike,
        x_range_m: tuple[float, float] = (-40.0, 60.0),
        y_range_m: tuple[float, float] = (-30.0, 30.0),
        resolution_m: float = 0.1,
    ) -> BevImage:
        """Top-down picture of the road around the ego, in the ego frame (see BevImage)."""
        xs = np.arange(x_range_m[1], x_range_m[0], -resolution_m) - resolution_m / 2
        ys = np.arange(y_range_m[0], y_range_m[1], resolution_m) + resolution_m / 2
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        pts = ego_to_world(ego, np.stack([gx, gy], axis=-1))
        cls = self.raster.lookup(pts[..., 0], pts[..., 1])
        return BevImage(image=_PALETTE[cls, 0].astype(np.uint8), x_range_m=x_range_m, y_range_m=y_range_m)

    # ---- internals ---------------------------------------------------------------------------

    def _downsample(self, fine: SensorFrame) -> SensorFrame:
        """This rig's frame from the fine rig's: each pixel the mean of its s x s samples; its
        instance id the one of the sample at (s // 2, s // 2) (the centre for odd s)."""
        n, h, w = self._shape
        s = self.config.supersample
        blocks = fine.images.reshape(n, h, s, w, s, 3)
        total = np.zeros((n, h, w, 3), dtype=np.uint16)  # 8 x 8 x 255 fits; no float copy of the fine image
        for i in range(s):
            for j in range(s):
                total += blocks[:, :, i, :, j]
        images = ((total + (s * s) // 2) // (s * s)).astype(np.uint8)
        ids = None
        if fine.instance_ids is not None:
            ids = np.ascontiguousarray(fine.instance_ids.reshape(n, h, s, w, s)[:, :, s // 2, :, s // 2])
        return SensorFrame(images=images, intrinsics=self.intrinsics, extrinsics=self.extrinsics,
                           timestamp_s=fine.timestamp_s, camera_names=fine.camera_names, instance_ids=ids)

    def _fog(self, dist_m: np.ndarray) -> np.ndarray:
        """Haze weight in [0, 0.85] rising linearly from half the max range to the max range."""
        rng = self.config.max_range_m
        return 0.85 * np.clip((dist_m - 0.5 * rng) / (0.5 * rng), 0.0, 1.0)

    def _obstacles(
        self, ego: VehicleState, others: Sequence[VehicleState], static_objects: Sequence[VehicleState]
    ) -> _Obstacles:
        cfg = self.config
        items = [(v, cfg.vehicle_height_m) for v in others if v.vehicle_id != ego.vehicle_id]
        items += [(v, cfg.static_object_height_m) for v in static_objects]
        if not items:
            return _Obstacles(*(np.zeros((0,) + s) for s in ((), (3,), (), (3,), (3,))))
        arr = np.array([[v.x, v.y, v.heading, v.length, v.width, hgt, v.vehicle_id] for v, hgt in items])
        local = world_to_ego(ego, arr[:, :2])
        half_diag = 0.5 * np.hypot(arr[:, 3], arr[:, 4])
        keep = np.hypot(local[:, 0] - cfg.mount_forward_m, local[:, 1]) - half_diag <= cfg.max_range_m
        arr, local = arr[keep], local[keep]
        ids = arr[:, 6].astype(np.int64)
        centre = np.column_stack([local, arr[:, 5] / 2])
        half = arr[:, 3:6] / 2
        colour = np.array([_vehicle_color_cached(int(i)) for i in ids], dtype=np.float32).reshape(-1, 3)
        return _Obstacles(ids=ids, centre=centre, yaw=arr[:, 2] - ego.heading, half=half, colour=colour)

    def _draw_boxes(self, ob: _Obstacles, flat: np.ndarray, ids_out: np.ndarray) -> None:
        cfg = self.config
        n, h, w = self._shape
        num = ob.ids.size
        boxes = np.column_stack([ob.centre, 2 * ob.half[:, [0, 1, 2]], ob.yaw])
        corners = box_corners(boxes)  # (V, 8, 3)

        # Pixel rectangle of each (camera, box): project corners in front of the near plane and
        # the points where box edges cross it.
        rot, trans = self.extrinsics[:, :3, :3], self.extrinsics[:, :3, 3]
        cam = np.einsum("nij,vkj->nvki", rot, corners) + trans[:, None, None, :]  # (6, V, 8, 3)
        a, b = cam[:, :, BOX_EDGES[:, 0]], cam[:, :, BOX_EDGES[:, 1]]  # (6, V, 12, 3)
        za, zb = a[..., 2], b[..., 2]
        crossing = (za > _NEAR_M) != (zb > _NEAR_M)
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(crossing, (_NEAR_M - za) / (zb - za), 0.0)
        cross_pts = a + frac[..., None] * (b - a)
        cross_pts[..., 2] = _NEAR_M
        cand = np.concatenate([cam, cross_pts], axis=2)  # (6, V, 20, 3)
        ok = np.concatenate([cam[..., 2] > _NEAR_M, crossing], axis=2)
        zc = np.where(ok, cand[..., 2], 1.0)
        f, cx, cy = cfg.focal_px, w / 2.0, h / 2.0
        u = f * cand[..., 0] / zc + cx
        v = f * cand[..., 1] / zc + cy
        umin = np.where(ok, u, np.inf).min(axis=2)
        umax = np.where(ok, u, -np.inf).max(axis=2)
        vmin = np.where(ok, v, np.inf).min(axis=2)
        vmax = np.where(ok, v, -np.inf).max(axis=2)
        any_ok = ok.any(axis=2)
        with np.errstate(invalid="ignore"):
            u0 = np.clip(np.floor(np.where(any_ok, umin, 0)), 0, w).astype(np.int64)
            u1 = np.clip(np.ceil(np.where(any_ok, umax, 0)), 0, w).astype(np.int64)
            v0 = np.clip(np.floor(np.where(any_ok, vmin, 0)), 0, h).astype(np.int64)
            v1 = np.clip(np.ceil(np.where(any_ok, vmax, 0)), 0, h).astype(np.int64)
        rw, rh = u1 - u0, v1 - v0
        sizes = np.where(any_ok & (rw > 0) & (rh > 0), rw * rh, 0).ravel()  # (6*V,)
        rect = np.flatnonzero(sizes)
        if rect.size == 0:
            return
        sizes = sizes[rect]
        cam_idx, veh_idx = np.divmod(rect, num)
        rw, u0, v0 = rw.ravel()[rect], u0.ravel()[rect], v0.ravel()[rect]
        which = np.repeat(np.arange(rect.size), sizes)  # rectangle of each (pixel, box) pair
        local = np.arange(which.size) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        row = v0[which] + local // rw[which]
        col = u0[which] + local % rw[which]
        pix = (cam_idx[which] * h + row) * w + col  # flat pixel index (Np,)
        veh = veh_idx[which]

        # Slab test in each box's own frame (x along its heading, y to its right, z up), one
        # 1-D array per axis: reductions over a length-3 axis are slow in numpy.
        dx, dy, dz = self._rays_x[pix], self._rays_y[pix], self._rays_z[pix]
        cyaw, syaw = np.cos(ob.yaw), np.sin(ob.yaw)
        rel = self.centre_ego[None] - ob.centre  # (V, 3)
        o_all = (cyaw * rel[:, 0] + syaw * rel[:, 1], -syaw * rel[:, 0] + cyaw * rel[:, 1], rel[:, 2])
        cv, sv = cyaw[veh], syaw[veh]
        d_loc = (cv * dx + sv * dy, cv * dy - sv * dx, dz)
        o_loc = tuple(o[veh] for o in o_all)
        half = tuple(ob.half[:, k][veh] for k in range(3))
        near, far = [], []
        for k in range(3):
            dk = d_loc[k]
            inv = 1.0 / np.where(np.abs(dk) < 1e-12, 1e-12, dk)
            t1 = (-half[k] - o_loc[k]) * inv
            t2 = (half[k] - o_loc[k]) * inv
            near.append(np.minimum(t1, t2))
            far.append(np.maximum(t1, t2))
        t_in = np.maximum(np.maximum(near[0], near[1]), near[2])
        t_out = np.minimum(np.minimum(far[0], far[1]), far[2])
        hit = (t_out >= t_in) & (t_in > 1e-6) & (t_in < self._ground_t[pix])
        if not hit.any():
            return
        # Nearest surface wins.
        sel = np.flatnonzero(hit)
        depth = np.full(n * h * w, np.inf)
        np.minimum.at(depth, pix[sel], t_in[sel])
        sel = sel[t_in[sel] == depth[pix[sel]]]
        pix, veh, t_in = pix[sel], veh[sel], t_in[sel]
        near = [a[sel] for a in near]
        d_loc = tuple(a[sel] for a in d_loc)
        o_loc = tuple(a[sel] for a in o_loc)
        half = tuple(a[sel] for a in half)

        # Shading: the face hit (slab axis and side) sets brightness; details show orientation.
        axis = np.where(t_in == near[0], 0, np.where(t_in == near[1], 1, 2))
        d_axis = np.choose(axis, d_loc)
        sign = -np.sign(d_axis)  # outward normal of the entered face along `axis`
        px_, py_, pz_ = (o_loc[k] + t_in * d_loc[k] for k in range(3))  # hit point, box frame
        zr = (pz_ + half[2]) / (2 * half[2])  # 0 at the bottom, 1 at the roof
        base = ob.colour[veh]
        front = (axis == 0) & (sign > 0)
        rear = (axis == 0) & (sign < 0)
        side = axis == 1
        roof = axis == 2
        factor = np.select([front, rear, side, roof], [1.0, 0.5, 0.75, 0.95], 0.3).astype(np.float32)
        col = base * factor[:, None]
        col[front] += 0.35 * (255.0 - col[front])  # front faces lighter: heading is visible
        y_rel = np.abs(py_) / half[1]
        x_rel = np.abs(px_) / half[0]
        glass = (zr > 0.6) & (zr < 0.92) & (((axis == 0) & (y_rel < 0.8)) | (side & (x_rel < 0.55)))
        lights = (axis == 0) & (zr > 0.3) & (zr < 0.45) & (y_rel > 0.55)
        col[glass] = _GLASS
        col[lights & rear] = _TAIL_LIGHT
        col[lights & front] = _HEAD_LIGHT
        if cfg.fog:
            horiz = np.hypot(d_loc[0], d_loc[1])
            col += self._fog(t_in * horiz)[:, None].astype(np.float32) * (_HAZE - col)
        flat[pix] = np.clip(col, 0, 255).astype(np.uint8)
        ids_out[pix] = ob.ids[veh].astype(np.int32)


# --------------------------------------------------------------------------------------------
# Pictures
# --------------------------------------------------------------------------------------------

_VIEW_LAYOUT = (("FL", "F", "FR"), ("BL", "B", "BR"))


def _clip_edges_to_camera(corners_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box edges (M*12, 2, 3) in camera coordinates, clipped to z >= near; and a keep mask."""
    a = corners_cam[:, BOX_EDGES[:, 0]].reshape(-1, 3)
    b = corners_cam[:, BOX_EDGES[:, 1]].reshape(-1, 3)
    keep = (a[:, 2] > _NEAR_M) | (b[:, 2] > _NEAR_M)
    dz = b[:, 2] - a[:, 2]
    t = np.where(np.abs(dz) > 1e-12, (_NEAR_M - a[:, 2]) / np.where(np.abs(dz) > 1e-12, dz, 1.0), 0.0)
    clipped = a + t[:, None] * (b - a)
    a_new = np.where((a[:, 2] <= _NEAR_M)[:, None], clipped, a)
    b_new = np.where((b[:, 2] <= _NEAR_M)[:, None], clipped, b)
    edges = np.stack([a_new, b_new], axis=1)
    edges[~keep] = (0.0, 0.0, 1.0)  # both ends behind: never drawn; keep the arithmetic finite
    return edges, keep


def save_views_png(
    frame: SensorFrame,
    path: str | Path,
    boxes_ego: np.ndarray | None = None,
    bev: BevImage | None = None,
    *,
    box_ids: Sequence[int] | None = None,
    title: str | None = None,
) -> Path:
    """Write a PNG of the six views (front row FL F FR, back row BL B BR) with ground-truth boxes
    (M, 7) in the ego frame drawn as wireframes, beside a bird's-eye view when `bev` is given.

    box_ids (M,) pick each wireframe's colour (the renderer's vehicle colours); default index.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    path = Path(path)
    boxes = np.zeros((0, 7)) if boxes_ego is None else np.asarray(boxes_ego, dtype=float).reshape(-1, 7)
    ids = list(range(len(boxes))) if box_ids is None else [int(i) for i in box_ids]
    colours = [vehicle_color(i) / 255.0 for i in ids]
    corners = box_corners(boxes)
    w_px, h_px = frame.image_wh
    name_to_idx = {name: i for i, name in enumerate(frame.camera_names)}

    ncols = 4 if bev is not None else 3
    fig = plt.figure(figsize=(4.0 * ncols, 5.2), dpi=120)
    grid = fig.add_gridspec(2, ncols, width_ratios=[1.0] * 3 + ([1.1] if bev is not None else []))
    for r, row_names in enumerate(_VIEW_LAYOUT):
        for c, name in enumerate(row_names):
            i = name_to_idx[name]
            ax = fig.add_subplot(grid[r, c])
            ax.imshow(frame.images[i], interpolation="nearest", extent=(0, w_px, h_px, 0))
            if len(boxes):
                ext = frame.extrinsics[i]
                cam = corners @ ext[:3, :3].T + ext[:3, 3]  # (M, 8, 3)
                edges, keep = _clip_edges_to_camera(cam)
                uvw = edges @ frame.intrinsics[i].T
                uv = uvw[..., :2] / uvw[..., 2:3]
                edge_box = np.repeat(np.arange(len(boxes)), len(BOX_EDGES))
                for e in np.flatnonzero(keep):
                    ax.plot(uv[e, :, 0], uv[e, :, 1], color=colours[edge_box[e]], lw=0.8)
            ax.set_xlim(0, w_px)
            ax.set_ylim(h_px, 0)
            ax.set_title(name, fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
    if bev is not None:
        ax = fig.add_subplot(grid[:, 3])
        (x0, x1), (y0, y1) = bev.x_range_m, bev.y_range_m
        ax.imshow(bev.image, extent=(y0, y1, x0, x1), interpolation="antialiased")
        for k, box in enumerate(boxes):
            xy = box_corners(box[None])[0, :4, :2]
            ax.add_patch(Polygon(xy[:, ::-1], closed=True, fc=colours[k], ec="k", lw=0.5))
            nose = xy[:2].mean(axis=0)
            ax.plot([box[1], nose[1]], [box[0], nose[0]], color="k", lw=0.6)
        ax.add_patch(Polygon([[-1, -2.5], [1, -2.5], [1, 2.5], [-1, 2.5]], closed=True, fc="w", ec="k", lw=0.8))
        for name, yaw in zip(frame.camera_names, CAMERA_YAWS_DEG):
            ang = math.radians(yaw)
            ax.text(6 * math.sin(ang), 6 * math.cos(ang), name, fontsize=6, ha="center", va="center")
        ax.set_xlim(y0, y1)
        ax.set_ylim(x0, x1)
        ax.set_xlabel("ego y [m] (right +)", fontsize=8)
        ax.set_ylabel("ego x [m] (forward +)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_title("bird's-eye view", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
