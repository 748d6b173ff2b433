"""Geometry the ego-guided partition and the heads need: steering circle, partition start,
dynamic unit sizes, pose transforms and a batched, differentiable camera projection.

Frames: ego frame x forward, y right, z up [m]; world frame is highway-env's (x along the road,
y to the right, heading counter-clockwise in that frame's math sense, i.e. positive turns right),
so the usual 2-D rotation matrix maps ego -> world. Camera frame is OpenCV (x right, y down,
z forward). Poses are (x [m], y [m], heading [rad]) in the world frame.
"""

from __future__ import annotations

import math

import torch

# Relative tolerance below which three positions count as collinear (or coincident).
COLLINEAR_EPS = 1e-6


def steering_circle(p_tm2: torch.Tensor, p_tm1: torch.Tensor, p_t: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Circle through the ego positions at t-2, t-1, t (paper appendix, eq. circle).

    p_*: (..., 2) world positions [m]. Returns (x_c, y_c, r): centre [m] (NaN when collinear)
    and radius [m], r = +inf when the points are collinear or coincide (straight driving,
    standstill), which leaves partition sizes unchanged.
    """
    x2, y2 = p_tm2[..., 0], p_tm2[..., 1]
    x1, y1 = p_tm1[..., 0], p_tm1[..., 1]
    x0, y0 = p_t[..., 0], p_t[..., 1]
    a = 2 * (x0 - x1)
    b = 2 * (y0 - y1)
    c = x0**2 + y0**2 - x1**2 - y1**2
    e = 2 * (x1 - x2)
    f = 2 * (y1 - y2)
    g = x1**2 + y1**2 - x2**2 - y2**2
    det = e * b - a * f
    # Scale-aware collinearity test: det ~ |step1| |step2| sin(angle).
    scale = torch.sqrt((a**2 + b**2) * (e**2 + f**2))
    collinear = det.abs() <= COLLINEAR_EPS * scale.clamp_min(1e-12)
    safe = torch.where(collinear, torch.ones_like(det), det)
    xc = (g * b - c * f) / safe
    yc = (a * g - c * e) / (-safe)  # (a f - b e) = -det
    r = torch.sqrt((xc - x0) ** 2 + (yc - y0) ** 2)
    nan = torch.full_like(xc, float("nan"))
    inf = torch.full_like(r, float("inf"))
    return torch.where(collinear, nan, xc), torch.where(collinear, nan, yc), torch.where(collinear, inf, r)


def unit_size_scales(poses: torch.Tensor, *, ego_width_m: float, power: int, enabled: bool
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Size factors (s_left, s_right) of the ego-left and ego-right halves, (B,) each.

    poses: (B, 3, 3) world (x, y, heading) at t-2, t-1, t. The outer side of the turn gets
    ((r + w/2) / r)^p, the inner side ((r - w/2) / r)^p (p = 2 quadratic by default; 1 linear,
    3 cubic). Collinear or stationary poses (r = inf), or `enabled=False`, give 1 on both sides.
    """
    B = poses.shape[0]
    one = torch.ones(B, dtype=poses.dtype)
    if not enabled:
        return one, one
    xc, yc, r = steering_circle(poses[:, 0, :2], poses[:, 1, :2], poses[:, 2, :2])
    # Which side is the centre on, seen from the ego at t? y_ego > 0 means a right turn.
    heading = poses[:, 2, 2]
    dx, dy = xc - poses[:, 2, 0], yc - poses[:, 2, 1]
    y_ego = -torch.sin(heading) * dx + torch.cos(heading) * dy
    finite = torch.isfinite(r)
    r_safe = torch.where(finite, r, torch.ones_like(r))
    half = ego_width_m / 2
    outer = ((r_safe + half) / r_safe) ** power
    inner = ((r_safe - half).clamp_min(0.0) / r_safe) ** power
    right_turn = y_ego > 0
    s_left = torch.where(finite, torch.where(right_turn, outer, inner), one)
    s_right = torch.where(finite, torch.where(right_turn, inner, outer), one)
    return s_left, s_right


def scaled_unit_sizes(scales: tuple[torch.Tensor, torch.Tensor], base_size: int, max_scale: float
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit sizes in feature columns: round(P s), clamped to [1, max_scale P]. Two (B,) long tensors."""
    hi = max(1.0, math.floor(max_scale * base_size))
    return tuple(torch.round(base_size * s).clamp(1, hi).long() for s in scales)  # type: ignore[return-value]


def dynamic_unit_sizes(poses: torch.Tensor, base_size: int, *, ego_width_m: float, power: int,
                       max_scale: float, enabled: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit sizes (P_left, P_right) [feature columns] of the ego-left and ego-right halves:
    P_out = P (r + w/2)^p / r^p, P_in = P (r - w/2)^p / r^p, rounded and clamped to
    [1, max_scale P]; unchanged (P) for collinear / stationary poses. poses (B, 3, 3)."""
    scales = unit_size_scales(poses, ego_width_m=ego_width_m, power=power, enabled=enabled)
    return scaled_unit_sizes(scales, base_size, max_scale)


def forward_vector_ego(poses: torch.Tensor) -> torch.Tensor:
    """Forward vector from the ego position at t-1 to t, in the ego frame at t. (B, 2) [m].

    poses: (B, >=2, 3) world (x, y, heading), current pose last.
    """
    d = poses[:, -1, :2] - poses[:, -2, :2]
    h = poses[:, -1, 2]
    c, s = torch.cos(h), torch.sin(h)
    return torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], dim=-1)


def partition_start_column(poses: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                           image_width: int, *, enabled: bool) -> torch.Tensor:
    """Where the forward vector (t-1 -> t) meets the camera ring, as a continuous ring column.

    The ring concatenates the cameras' image columns in azimuth order (camera i covers ring
    columns [i W, (i+1) W) in pixels). The camera whose optical axis is closest to the forward
    direction is the plane it meets; the column is its perspective image column. When the ego
    has not moved (zero vector) or `enabled=False`, the start is the front camera's centre
    column. poses (B, >=2, 3); intrinsics (B, N, 3, 3); extrinsics (B, N, 4, 4) ego -> camera.
    Returns (B,) float ring columns [pixels] in [0, N W).
    """
    B, N = intrinsics.shape[:2]
    front_centre = intrinsics[:, 0, 0, 2]
    if not enabled:
        return front_centre
    v = forward_vector_ego(poses)
    moved = v.norm(dim=-1) > 1e-6
    d = torch.cat([v, torch.zeros_like(v[:, :1])], dim=-1)  # (B, 3) ego direction, z = 0
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    d_cam = torch.einsum("bnij,bj->bni", extrinsics[:, :, :3, :3], d)  # (B, N, 3)
    cam = d_cam[..., 2].argmax(dim=1)  # (B,)
    dc = d_cam[torch.arange(B), cam]  # (B, 3)
    K = intrinsics[torch.arange(B), cam]  # (B, 3, 3)
    u = K[:, 0, 0] * dc[:, 0] / dc[:, 2].clamp_min(1e-6) + K[:, 0, 2]
    u = u.clamp(0.0, image_width - 1e-3)
    col = cam.to(u.dtype) * image_width + u
    return torch.where(moved, col, front_centre)


def start_unit_index(start_col: torch.Tensor, image_width: int, units_per_camera: int) -> torch.Tensor:
    """The fixed-grid unit (ring order, 0..N K - 1) that contains a ring column [pixels]."""
    unit_px = image_width / units_per_camera
    return torch.floor(start_col / unit_px).long()


def ego_to_world(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """points (B, ..., 2) in the ego frame of pose (B, 3) -> world (B, ..., 2)."""
    shape = points.shape
    p = points.reshape(shape[0], -1, 2)
    c, s = torch.cos(pose[:, 2])[:, None], torch.sin(pose[:, 2])[:, None]
    x = c * p[..., 0] - s * p[..., 1] + pose[:, None, 0]
    y = s * p[..., 0] + c * p[..., 1] + pose[:, None, 1]
    return torch.stack([x, y], dim=-1).reshape(shape)


def world_to_ego(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """points (B, ..., 2) in the world -> ego frame of pose (B, 3)."""
    shape = points.shape
    p = points.reshape(shape[0], -1, 2)
    dx, dy = p[..., 0] - pose[:, None, 0], p[..., 1] - pose[:, None, 1]
    c, s = torch.cos(pose[:, 2])[:, None], torch.sin(pose[:, 2])[:, None]
    return torch.stack([c * dx + s * dy, -s * dx + c * dy], dim=-1).reshape(shape)


def project_points(points_ego: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                   min_depth_m: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ego-frame points into every camera (differentiable, batched).

    points_ego: (B, P, 3) [m]; intrinsics (B, N, 3, 3); extrinsics (B, N, 4, 4) ego -> camera.
    Returns uv (B, N, P, 2) [pixels] and valid (B, N, P) bool (depth > min_depth_m).
    """
    R = extrinsics[:, :, :3, :3]
    t = extrinsics[:, :, :3, 3]
    cam = torch.einsum("bnij,bpj->bnpi", R, points_ego) + t[:, :, None, :]  # (B, N, P, 3)
    z = cam[..., 2]
    valid = z > min_depth_m
    zs = z.clamp_min(min_depth_m)
    pix = torch.einsum("bnij,bnpj->bnpi", intrinsics, cam / zs[..., None])
    return pix[..., :2], valid


def make_camera_rig(num_cameras: int = 6, height: int = 64, width: int = 128, hfov_deg: float = 60.0,
                    mount_height_m: float = 1.5) -> tuple[torch.Tensor, torch.Tensor]:
    """A level ring rig for tests, synthetic data and noise benchmarks (not the simulator's rig,
    which is pitched and comes from the recorded calibration): (intrinsics (N,3,3), extrinsics (N,4,4)).

    Camera i yaws by 360 i / N degrees (positive to the right), optical centres at the ego origin
    raised by mount_height_m. The real rig comes from the recorded calibration.
    """
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=torch.float32)
    intr = K.expand(num_cameras, 3, 3).clone()
    extr = []
    for i in range(num_cameras):
        yaw = math.radians(360.0 * i / num_cameras)
        # camera axes in ego coordinates: z_cam = (cos yaw, sin yaw, 0), x_cam = right of it, y_cam = down
        z_c = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
        x_c = torch.tensor([-math.sin(yaw), math.cos(yaw), 0.0])
        y_c = torch.tensor([0.0, 0.0, -1.0])
        R = torch.stack([x_c, y_c, z_c])  # ego -> camera rotation (rows are camera axes)
        origin = torch.tensor([0.0, 0.0, mount_height_m])
        T = torch.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ origin
        extr.append(T)
    return intr, torch.stack(extr)
