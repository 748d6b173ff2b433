"""Geometry and rendering tests for the six-camera rig (sims.camera)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

from sims.camera import (
    CAMERA_NAMES,
    MARKING,
    OFFROAD,
    ROAD,
    CameraRig,
    CameraRigConfig,
    SensorFrame,
    box_corners,
    boxes_in_ego_frame,
    ego_to_world,
    pixel_to_ray,
    project_points,
    ray_to_pixel,
    save_views_png,
    world_to_ego,
)
from sims.types import VehicleState

CAM = {name: i for i, name in enumerate(CAMERA_NAMES)}


def vehicle(vid: int, x: float, y: float, heading: float = 0.0, length: float = 5.0, width: float = 2.0) -> VehicleState:
    return VehicleState(vid, x, y, heading, 20.0, 20.0 * math.cos(heading), 20.0 * math.sin(heading), length, width, None, True, False)


def place(ego: VehicleState, vid: int, x_ego: float, y_ego: float, yaw_ego: float = 0.0) -> VehicleState:
    """A vehicle at ego-frame position (x_ego forward, y_ego right) and relative yaw."""
    wx, wy = ego_to_world(ego, np.array([x_ego, y_ego]))
    return vehicle(vid, float(wx), float(wy), ego.heading + yaw_ego)


@pytest.fixture(scope="module")
def network() -> RoadNetwork:
    return RoadNetwork.straight_road_network(lanes=3, length=600.0)


@pytest.fixture(scope="module")
def rig(network: RoadNetwork) -> CameraRig:
    # A level rig: the hand-computed cases below put the horizon through the image centre.
    r = CameraRig(CameraRigConfig(pitch_deg=0.0))
    r.prepare(network)
    return r


EGO = vehicle(0, 100.0, 4.0)


def pixel_counts(frame: SensorFrame, vid: int) -> dict[str, int]:
    assert frame.instance_ids is not None
    return {name: int((frame.instance_ids[i] == vid).sum()) for name, i in CAM.items()}


def test_shapes_dtypes_and_names(rig: CameraRig) -> None:
    frame = rig.render(EGO, (vehicle(1, 115.0, 4.0),), time_s=1.5, with_instance_ids=True)
    cfg = rig.config
    assert frame.images.shape == (6, cfg.height_px, cfg.width_px, 3) == (6, 64, 128, 3)
    assert frame.images.dtype == np.uint8
    assert frame.intrinsics.shape == (6, 3, 3) and frame.extrinsics.shape == (6, 4, 4)
    assert frame.instance_ids is not None and frame.instance_ids.dtype == np.int32
    assert frame.camera_names == ("F", "FR", "BR", "B", "BL", "FL")
    assert frame.timestamp_s == 1.5
    assert rig.render(EGO, ()).instance_ids is None


def test_extrinsics_axes_follow_the_ring(rig: CameraRig) -> None:
    ext = rig.extrinsics
    centre = np.array([rig.config.mount_forward_m, 0.0, rig.config.mount_height_m, 1.0])
    for i, yaw_deg in enumerate((0, 60, 120, 180, 240, 300)):
        np.testing.assert_allclose(ext[i] @ centre, [0, 0, 0, 1], atol=1e-12)
        yaw = math.radians(yaw_deg)
        ahead = centre + np.array([10 * math.cos(yaw), 10 * math.sin(yaw), 0, 0])
        np.testing.assert_allclose(ext[i] @ ahead, [0, 0, 10, 1], atol=1e-9)  # on the optical axis
        right = ahead + np.array([-math.sin(yaw), math.cos(yaw), 0, 0])
        assert (ext[i] @ right)[0] > 0  # toward the camera's right is +u
        below = ahead - np.array([0, 0, 1, 0])
        assert (ext[i] @ below)[1] > 0  # down is +v
    # FR looks toward the ego's right (+y), FL toward the left.
    assert rig.extrinsics[CAM["FR"], 2, 1] > 0 and rig.extrinsics[CAM["FL"], 2, 1] < 0


def test_pixel_ray_pixel_round_trip(rig: CameraRig) -> None:
    rng = np.random.default_rng(0)
    pix = rng.uniform([0, 0], [128, 64], size=(200, 2))
    for i in range(6):
        origins, dirs = pixel_to_ray(pix, rig.intrinsics[i], rig.extrinsics[i])
        np.testing.assert_allclose(ray_to_pixel(dirs, rig.intrinsics[i], rig.extrinsics[i]), pix, atol=1e-9)
        pts = origins + dirs * rng.uniform(1, 50, size=(200, 1))
        uv, valid = project_points(pts, rig.intrinsics, rig.extrinsics, image_wh=(128, 64))
        assert valid[i].all()
        np.testing.assert_allclose(uv[i], pix, atol=1e-8)


def test_world_ego_transforms() -> None:
    pose = vehicle(0, 10.0, -3.0, heading=math.pi / 2)  # facing +y (the right of the world frame)
    np.testing.assert_allclose(world_to_ego(pose, np.array([10.0, 2.0])), [5.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(world_to_ego(pose, np.array([9.0, -3.0])), [0.0, 1.0], atol=1e-12)
    pts = np.random.default_rng(1).normal(size=(20, 3)) * 30
    np.testing.assert_allclose(ego_to_world(pose, world_to_ego(pose, pts)), pts, atol=1e-9)


@pytest.mark.parametrize(
    ("ego_heading", "x_ego", "y_ego", "yaw"),
    [(0.0, 12.0, 0.0, 0.0), (0.0, 8.0, 5.0, 0.4), (0.5, -9.0, -4.0, 2.0), (-0.3, 2.0, 7.0, 1.2), (2.0, -15.0, 3.0, -0.5)],
)
def test_projected_box_corners_fall_on_that_vehicle(
    rig: CameraRig, ego_heading: float, x_ego: float, y_ego: float, yaw: float
) -> None:
    ego = vehicle(0, 100.0, 4.0, heading=ego_heading)
    other = place(ego, 7, x_ego, y_ego, yaw)
    frame = rig.render(ego, (other,), with_instance_ids=True)
    ids = frame.instance_ids
    assert ids is not None
    box = boxes_in_ego_frame(ego, (other,), rig.config.vehicle_height_m)
    corners = box_corners(box)[0]  # (8, 3)
    centre = box[0, :3]
    checked = 0
    # Points just inside each corner: their projection lies inside the box's silhouette.
    inner = centre + 0.85 * (corners - centre)
    uv, valid = frame.project(inner)
    for cam in range(6):
        for k in np.flatnonzero(valid[cam]):
            col, row = np.floor(uv[cam, k]).astype(int)
            assert ids[cam, row, col] == 7, (CAMERA_NAMES[cam], k)
            checked += 1
    # The exact corners land on (or within a pixel of) the vehicle's pixels. At the image border
    # the silhouette beside a corner can be thinner than a pixel, so those corners are skipped.
    uv, valid = frame.project(corners)
    w, h = frame.image_wh
    for cam in range(6):
        for k in np.flatnonzero(valid[cam]):
            if not (1 <= uv[cam, k, 0] < w - 1 and 1 <= uv[cam, k, 1] < h - 1):
                continue
            col, row = np.floor(uv[cam, k]).astype(int)
            window = ids[cam, max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2]
            assert (window == 7).any(), (CAMERA_NAMES[cam], k)
    assert checked > 0


@pytest.mark.parametrize("ego_heading", [0.0, 0.4, -2.5])
def test_vehicle_on_the_right_appears_in_right_cameras(rig: CameraRig, ego_heading: float) -> None:
    ego = vehicle(0, 100.0, 4.0, heading=ego_heading)
    right = rig.render(ego, (place(ego, 3, 1.0, 6.0),), with_instance_ids=True)
    counts = pixel_counts(right, 3)
    assert counts["FR"] > 0 and counts["BR"] > 0
    assert counts["FL"] == 0 and counts["BL"] == 0
    left = rig.render(ego, (place(ego, 4, 1.0, -6.0),), with_instance_ids=True)
    counts = pixel_counts(left, 4)
    assert counts["FL"] > 0 and counts["BL"] > 0
    assert counts["FR"] == 0 and counts["BR"] == 0


def test_vehicle_behind_another_is_hidden(rig: CameraRig) -> None:
    near, far = vehicle(1, 110.0, 4.0), vehicle(2, 125.0, 4.0)
    alone = rig.render(EGO, (far,), with_instance_ids=True)
    assert pixel_counts(alone, 2)["F"] > 20
    both = rig.render(EGO, (far, near), with_instance_ids=True)
    assert sum(pixel_counts(both, 2).values()) == 0
    assert pixel_counts(both, 1)["F"] > pixel_counts(alone, 2)["F"]
    # Order of the input does not matter.
    swapped = rig.render(EGO, (near, far), with_instance_ids=True)
    np.testing.assert_array_equal(both.images, swapped.images)


def test_front_face_looks_different_from_rear(rig: CameraRig) -> None:
    def mean_colour(heading: float) -> np.ndarray:
        frame = rig.render(EGO, (vehicle(5, 112.0, 4.0, heading),), with_instance_ids=True)
        mask = frame.instance_ids[CAM["F"]] == 5  # type: ignore[index]
        return frame.images[CAM["F"]][mask].astype(float).mean(axis=0)

    rear_view, front_view = mean_colour(0.0), mean_colour(math.pi)
    assert front_view.sum() > rear_view.sum() + 60


def test_ground_sky_and_markings(rig: CameraRig, network: RoadNetwork) -> None:
    raster = rig.raster
    lane = network.get_lane(("0", "1", 1))
    on = lambda s, r: raster.lookup(*(np.array([v]) for v in lane.position(s, r)))[0]  # noqa: E731
    assert on(50.0, 0.0) == ROAD
    assert on(50.0, 30.0) == OFFROAD
    # Lane 0's left edge is a continuous line; the lane 0 / lane 1 boundary is striped.
    assert all(on(s, -6.0) == MARKING for s in np.arange(1.0, 300.0, 0.7))
    stripes = [on(s, -2.0) for s in np.arange(0.1, 300.0, 0.5)]
    assert stripes.count(MARKING) > 0.4 * len(stripes) and stripes.count(ROAD) > 0.15 * len(stripes)

    frame = rig.render(EGO, ())
    img = frame.images.astype(int)
    top = img[:, 0]  # top rows are sky: blue dominates
    assert (top[..., 2] > top[..., 0] + 40).all()
    f_low = img[CAM["F"], 48:]  # lower part of the front view: road grey and white paint
    grey = (np.abs(f_low[..., 0] - f_low[..., 2]) < 12) & (f_low[..., 0] < 130)
    white = f_low.min(axis=-1) > 200
    assert grey.mean() > 0.3 and white.any()


def test_far_and_own_vehicles_are_not_drawn(rig: CameraRig) -> None:
    far = vehicle(9, 100.0 + rig.config.max_range_m + 10.0, 4.0)
    me = vehicle(0, 100.0, 4.0)  # same id as the ego
    frame = rig.render(EGO, (far, me), with_instance_ids=True)
    assert (frame.instance_ids == -1).all()  # type: ignore[union-attr]


def test_static_objects_are_drawn(rig: CameraRig) -> None:
    frame = rig.render(EGO, (), static_objects=(vehicle(50, 112.0, 4.0, length=2.0, width=2.0),), with_instance_ids=True)
    assert pixel_counts(frame, 50)["F"] > 0


def test_rendering_is_deterministic(network: RoadNetwork) -> None:
    others = tuple(place(EGO, i, 30 * math.cos(i), 12 * math.sin(i), 0.3 * i) for i in range(1, 12))
    a = CameraRig().prepare(network)
    rig1, rig2 = CameraRig(), CameraRig()
    rig1.prepare(network)
    rig2.prepare(network)
    f1 = rig1.render(EGO, others, with_instance_ids=True)
    f2 = rig2.render(EGO, others, with_instance_ids=True)
    f3 = rig1.render(EGO, others, with_instance_ids=True)
    np.testing.assert_array_equal(f1.images, f2.images)
    np.testing.assert_array_equal(f1.images, f3.images)
    np.testing.assert_array_equal(f1.instance_ids, f2.instance_ids)
    np.testing.assert_array_equal(a.codes, rig1.raster.codes)


def test_prepare_caches_by_network_identity(network: RoadNetwork) -> None:
    rig = CameraRig()
    with pytest.raises(RuntimeError, match="prepare"):
        rig.render(EGO, ())
    first = rig.prepare(network)
    assert rig.prepare(network) is first
    assert rig.prepare(RoadNetwork.straight_road_network(lanes=2, length=100.0)) is not first


def test_curved_lanes_are_rasterised() -> None:
    net = RoadNetwork()
    net.add_lane("a", "b", CircularLane([0.0, 0.0], 30.0, 0.0, math.pi, line_types=(LineType.CONTINUOUS, LineType.STRIPED)))
    net.add_lane("b", "c", StraightLane([-30.0, 0.0], [-30.0, -50.0], line_types=(LineType.NONE, LineType.CONTINUOUS)))
    raster = CameraRig().prepare(net)
    for phi in np.linspace(0.1, math.pi - 0.1, 12):
        assert raster.lookup(np.array([30 * math.cos(phi)]), np.array([30 * math.sin(phi)]))[0] == ROAD
    assert raster.lookup(np.array([0.0]), np.array([-30.0]))[0] == OFFROAD  # the other half circle
    assert raster.lookup(np.array([-30.0]), np.array([-25.0]))[0] == ROAD


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="hfov_deg"):
        CameraRigConfig(hfov_deg=0.0)
    with pytest.raises(ValueError, match="width_px"):
        CameraRigConfig(width_px=1)
    small = CameraRig(CameraRigConfig(width_px=64, height_px=32, hfov_deg=70.0))
    small.prepare(RoadNetwork.straight_road_network(lanes=2, length=100.0))
    assert small.render(vehicle(0, 50.0, 0.0), ()).images.shape == (6, 32, 64, 3)


def test_save_views_png(rig: CameraRig, tmp_path) -> None:
    others = (vehicle(1, 112.0, 4.0), vehicle(2, 95.0, 8.0, 0.2), vehicle(3, 101.0, 0.0))
    frame = rig.render(EGO, others)
    out = save_views_png(
        frame, tmp_path / "views.png", boxes_in_ego_frame(EGO, others, 1.5), rig.render_bev(EGO), box_ids=[1, 2, 3]
    )
    assert out.exists() and out.stat().st_size > 10_000


def test_default_rig_is_pitched_so_a_car_alongside_shows_its_wheels(network: RoadNetwork) -> None:
    """The default rig tilts down by pitch_deg: the optical axis meets the ground where the pitch
    says, and a car in the next lane beside the ego is drawn down to its contact with the road in
    the side-front camera (on a level rig its lower part is below the image)."""
    pitched = CameraRig()
    pitched.prepare(network)
    level = CameraRig(CameraRigConfig(pitch_deg=0.0))
    level.prepare(network)
    cfg = pitched.config
    assert cfg.pitch_deg == 12.0
    # The optical axis of the front camera, 10 m along it: forward cos(p) 10, down sin(p) 10.
    p = math.radians(cfg.pitch_deg)
    along = np.array([cfg.mount_forward_m + 10 * math.cos(p), 0.0, cfg.mount_height_m - 10 * math.sin(p), 1.0])
    np.testing.assert_allclose(pitched.extrinsics[CAM["F"]] @ along, [0, 0, 10, 1], atol=1e-9)
    # The nearest ground point on the front camera's centre column, from the calibration: the ray
    # through the image's bottom edge meets the ground 2.7 m out pitched, 4.8 m level.
    for r, want in ((pitched, 2.67), (level, 4.81)):
        origins, dirs = pixel_to_ray(np.array([[cfg.width_px / 2, cfg.height_px]]), r.intrinsics[CAM["F"]], r.extrinsics[CAM["F"]])
        t = -origins[0, 2] / dirs[0, 2]
        assert math.hypot(*(origins[0, :2] + t * dirs[0, :2])) == pytest.approx(want, abs=0.01)
    # A car in the next lane, its centre 3 m ahead and 4 m to the right (its near side 3 m out):
    # where do its pixels end at the bottom?
    car = place(EGO, 1, 3.0, 4.0)
    lowest = {}
    for name, r in (("pitched", pitched), ("level", level)):
        ids = r.render(EGO, (car,), with_instance_ids=True).instance_ids[CAM["FR"]]
        rows = np.nonzero((ids == 1).any(axis=1))[0]
        assert len(rows), f"{name}: the car is not in FR"
        lowest[name] = int(rows.max())
    assert lowest["level"] == cfg.height_px - 1  # cut off by the image's bottom edge
    assert lowest["pitched"] < cfg.height_px - 1  # its contact with the road is inside the image


def test_supersampling_averages_a_finer_render_of_the_same_rays(network):
    """supersample = s renders the same views s times finer and averages each s x s block, so the
    calibration is the one-ray rig's and an edge that covers part of a pixel gives it a mixed colour."""
    ego = vehicle(0, 100.0, 4.0)
    others = (place(ego, 1, 14.3, 3.6, 0.1), place(ego, 2, -9.0, -3.2))
    plain = CameraRig(CameraRigConfig())
    smooth = CameraRig(CameraRigConfig(supersample=3))
    fine = CameraRig(CameraRigConfig(width_px=384, height_px=192))
    for r in (plain, smooth, fine):
        r.prepare(network)
    np.testing.assert_allclose(smooth.intrinsics, plain.intrinsics)
    np.testing.assert_allclose(smooth.extrinsics, plain.extrinsics)
    frame = smooth.render(ego, others, with_instance_ids=True)
    ref = fine.render(ego, others, with_instance_ids=True)
    expected = np.rint(ref.images.reshape(6, 64, 3, 128, 3, 3).astype(float).mean(axis=(2, 4)) + 1e-9)
    assert frame.images.shape == (6, 64, 128, 3) and frame.images.dtype == np.uint8
    assert np.abs(frame.images.astype(int) - expected).max() <= 1  # integer rounding of the mean
    # The centre sample of an odd s is the one-ray rig's ray: the same instance ids.
    np.testing.assert_array_equal(frame.instance_ids, plain.render(ego, others, with_instance_ids=True).instance_ids)
    # Edge pixels of the car take colours between the car's and the road's that one ray never gives.
    single = plain.render(ego, others).images
    colours = lambda img: {tuple(c) for c in img.reshape(-1, 3)}  # noqa: E731
    assert len(colours(frame.images)) > 2 * len(colours(single))
    with pytest.raises(ValueError, match=r"supersample out of range: 0 \(allowed: an integer 1 to 8\)"):
        CameraRigConfig(supersample=0)


@pytest.mark.parametrize("supersample", [2, 3])
def test_supersampling_keeps_every_other_view_setting(network, supersample):
    """The finer rig is this rig with more pixels, not the default rig: pitch, field of view,
    mount and fog carry over; for even s the instance ids are the fine sample at (s // 2, s // 2)."""
    ego = vehicle(0, 100.0, 4.0)
    others = (place(ego, 1, 9.0, 3.4, -0.2), place(ego, 2, 20.0, -3.0))
    view = dict(pitch_deg=0.0, hfov_deg=70.0, mount_forward_m=1.0, mount_height_m=1.7, fog=False)
    s = supersample
    smooth = CameraRig(CameraRigConfig(width_px=64, height_px=32, supersample=s, **view))
    fine = CameraRig(CameraRigConfig(width_px=64 * s, height_px=32 * s, **view))
    for r in (smooth, fine):
        r.prepare(network)
    frame = smooth.render(ego, others, with_instance_ids=True)
    ref = fine.render(ego, others, with_instance_ids=True)
    expected = ref.images.reshape(6, 32, s, 64, s, 3).astype(float).mean(axis=(2, 4))
    assert np.abs(frame.images.astype(float) - expected).max() <= 0.5 + 1e-9
    np.testing.assert_array_equal(frame.instance_ids, ref.instance_ids.reshape(6, 32, s, 64, s)[:, :, s // 2, :, s // 2])
    assert (frame.instance_ids == 1).any() and (frame.instance_ids == 2).any()
