"""The camera rig and the renderer: geometry of the cameras, GT boxes on their pixels, exact depth."""

from __future__ import annotations

import numpy as np
import pytest

from drivemamba.core.rig import box_corners, camera_rig, transform_points, yaw_rotation
from drivemamba.core.vocabulary import CAMERAS
from drivemamba.data.render import ego_to_world_matrix, render_keyframe, scene_lighting
from drivemamba.data.world import Agent, EgoState, Keyframe, MapLine, SceneLog


def _scene(agents: list[Agent], ego_yaw: float = 0.3) -> tuple[SceneLog, Keyframe]:
    """A hand-made scene: a wide road along the ego's heading and the given objects."""
    ego = EgoState(position=np.array([10.0, -5.0]), yaw=ego_yaw, can_bus=np.zeros(7))
    frame = Keyframe(time=0.0, ego=ego, agents=agents)
    along = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
    left = np.array([-along[1], along[0]])
    road = np.array([ego.position + a * 300 * along + b * 8 * left for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    line = MapLine("divider", "dashed", np.array([ego.position - 300 * along, ego.position + 300 * along]))
    log = SceneLog("hand", "highway", 1, "none", False, None, [frame], 1, [road], [line])
    return log, frame


def _agent(track_id: int, cls: str, ego_xy: tuple[float, float], size, yaw: float, frame_ego: EgoState) -> Agent:
    """An object placed at ego-frame (x, y), on the ground."""
    world_xy = frame_ego.position + yaw_rotation(frame_ego.yaw)[:2, :2] @ np.asarray(ego_xy, float)
    size = np.asarray(size, float)
    return Agent(track_id, cls, np.array([*world_xy, size[2] / 2]), size, frame_ego.yaw + yaw, np.zeros(2), False)


def test_rig_has_the_nuscenes_cameras_looking_where_their_names_say():
    cameras = camera_rig(704, 256)
    assert [c.name for c in cameras] == list(CAMERAS)
    expected_yaw = {
        "CAM_FRONT": 0,
        "CAM_FRONT_RIGHT": -55,
        "CAM_FRONT_LEFT": 55,
        "CAM_BACK": 180,
        "CAM_BACK_LEFT": 110,
        "CAM_BACK_RIGHT": -110,
    }
    for camera in cameras:
        optical_axis = camera.cam_to_ego[:3, 2]  # camera z in the ego frame
        assert np.isclose(optical_axis[2], 0.0)
        assert np.isclose(np.degrees(np.arctan2(optical_axis[1], optical_axis[0])), expected_yaw[camera.name])
        assert np.isclose(camera.cam_to_ego[:3, 1] @ [0, 0, 1], -1.0)  # image rows go down
        assert np.allclose(camera.cam_to_ego[:3, :3] @ camera.cam_to_ego[:3, :3].T, np.eye(3))
        assert 1.4 < camera.cam_to_ego[2, 3] < 1.7
        # A point 30 m away along the optical axis lands on the principal point.
        point = camera.cam_to_ego[:3, 3] + 30 * optical_axis
        uv, depth = camera.project(point[None])
        assert np.allclose(uv[0], camera.intrinsics[:2, 2]) and np.isclose(depth[0], 30.0)
    front, back = cameras[0], cameras[3]
    hfov = lambda c: np.degrees(2 * np.arctan(c.width / 2 / c.intrinsics[0, 0]))  # noqa: E731
    assert 60 < hfov(front) < 70 and 85 < hfov(back) < 95
    # A point ahead is in front of CAM_FRONT and behind CAM_BACK.
    assert front.project(np.array([[20.0, 0.0, 1.0]]))[1][0] > 0 > back.project(np.array([[20.0, 0.0, 1.0]]))[1][0]


def test_projected_boxes_fall_on_the_rendered_object_pixels():
    ego = EgoState(np.array([10.0, -5.0]), 0.3, np.zeros(7))
    agents = [
        _agent(1, "car", (12.0, 0.5), (1.9, 4.6, 1.6), 0.2, ego),
        _agent(2, "truck", (-14.0, -4.0), (2.5, 9.0, 3.2), 0.0, ego),
        _agent(3, "bus", (2.0, 9.0), (2.6, 11.5, 3.3), 1.2, ego),
        _agent(4, "traffic_cone", (7.0, -3.5), (0.42, 0.42, 0.8), 0.0, ego),
    ]
    log, frame = _scene(agents)
    cameras = camera_rig(352, 128)
    images, visible, covered = render_keyframe(
        log, frame, cameras, scene_lighting(np.random.default_rng(0)), np.random.default_rng(0)
    )
    assert np.all(visible > 0)
    assert np.array_equal(visible, covered)  # nothing occludes anything here
    ego_to_world = ego_to_world_matrix(frame)
    world_to_ego = np.linalg.inv(ego_to_world)
    for camera, image in zip(cameras, images, strict=True):
        for k, agent in enumerate(agents):
            mask = image.object_index == k
            corners = transform_points(world_to_ego, box_corners(agent.center, agent.size, agent.yaw))
            uv, depth = camera.project(corners)
            if not mask.any():
                # Not seen: then the box is behind this camera or outside its image.
                inside = (
                    (depth > 0)
                    & (uv[:, 0] >= 0)
                    & (uv[:, 0] < camera.width)
                    & (uv[:, 1] >= 0)
                    & (uv[:, 1] < camera.height)
                )
                assert not inside.any(), (camera.name, k)
                continue
            if np.all(depth > 0.1):
                rows, cols = np.nonzero(mask)
                # The object's pixels span the projected corners' rectangle (to a pixel).
                lo = np.clip(uv.min(axis=0), 0, [camera.width, camera.height])
                hi = np.clip(uv.max(axis=0), 0, [camera.width, camera.height])
                assert cols.min() >= np.floor(lo[0]) - 1 and cols.max() + 1 <= np.ceil(hi[0]) + 1
                assert rows.min() >= np.floor(lo[1]) - 1 and rows.max() + 1 <= np.ceil(hi[1]) + 1
                assert cols.min() <= lo[0] + 1.5 and cols.max() + 1 >= hi[0] - 1.5
                assert rows.min() <= lo[1] + 1.5 and rows.max() + 1 >= hi[1] - 1.5
                # The box centre's pixel shows the box (convex, unoccluded).
                center_uv, center_depth = camera.project(transform_points(world_to_ego, agent.center[None]))
                u, v = np.floor(center_uv[0]).astype(int)
                if 0 <= u < camera.width and 0 <= v < camera.height:
                    assert image.object_index[v, u] == k
                    assert 0 < image.depth[v, u] <= center_depth[0]


def test_depth_agrees_with_the_ground_and_the_boxes():
    ego = EgoState(np.array([10.0, -5.0]), 0.3, np.zeros(7))
    agents = [
        _agent(1, "car", (9.0, 0.0), (1.9, 4.6, 1.6), 0.4, ego),
        _agent(2, "bus", (-12.0, 2.0), (2.6, 11.5, 3.3), 0.0, ego),
    ]
    log, frame = _scene(agents)
    cameras = camera_rig(352, 128)
    images, _, _ = render_keyframe(
        log, frame, cameras, scene_lighting(np.random.default_rng(1)), np.random.default_rng(1)
    )
    ego_to_world = ego_to_world_matrix(frame)
    checked_ground = checked_boxes = 0
    for camera, image in zip(cameras, images, strict=True):
        rays = camera.pixel_rays()
        points_cam = rays * image.depth[..., None]  # z = depth
        points_world = transform_points(ego_to_world @ camera.cam_to_ego, points_cam.reshape(-1, 3))
        index = image.object_index.ravel()
        has_depth = image.depth.ravel() > 0
        ground = has_depth & (index < 0)
        assert np.allclose(points_world[ground, 2], 0.0, atol=1e-6)  # on the ground plane
        checked_ground += ground.sum()
        for k, agent in enumerate(agents):
            on = index == k
            local = (points_world[on] - agent.center) @ yaw_rotation(agent.yaw)
            half = agent.size[[1, 0, 2]] / 2
            # Each back-projected pixel lies on the box's surface.
            assert np.allclose(np.max(np.abs(local) / half, axis=1), 1.0, atol=1e-6)
            checked_boxes += on.sum()
        # Sky has no depth: the rays that point up.
        up = (
            transform_points(ego_to_world @ camera.cam_to_ego, rays.reshape(-1, 3))[:, 2]
            - (ego_to_world @ camera.cam_to_ego)[2, 3]
        ) > 0
        assert np.all(image.depth.ravel()[up & (index < 0)] == 0)
    assert checked_ground > 10_000 and checked_boxes > 200


def test_rendering_is_deterministic_and_varies_with_the_light():
    ego = EgoState(np.array([10.0, -5.0]), 0.3, np.zeros(7))
    log, frame = _scene([_agent(1, "car", (9.0, 0.0), (1.9, 4.6, 1.6), 0.4, ego)])
    cameras = camera_rig(176, 64)[:2]
    render = lambda light_seed: render_keyframe(  # noqa: E731
        log, frame, cameras, scene_lighting(np.random.default_rng(light_seed)), np.random.default_rng(5)
    )[0]
    a, b, c = render(3), render(3), render(4)
    assert all(np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth, y.depth) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0].rgb, c[0].rgb)
    assert np.array_equal(a[0].depth, c[0].depth)  # light changes colours, never geometry


@pytest.mark.parametrize("width,height", [(352, 128), (704, 256)])
def test_intrinsics_follow_the_resize_and_crop(width, height):
    camera = camera_rig(width, height)[0]
    scale = width / 1600
    assert np.isclose(camera.intrinsics[0, 0], 1266 * scale)
    assert np.isclose(camera.intrinsics[0, 2], width / 2)
    assert np.isclose(camera.intrinsics[1, 2], 450 * scale - (900 * scale - height))
