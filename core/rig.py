"""The reference six-camera rig: nuScenes-like poses, fields of view and intrinsics.

The synthetic world renders with it, and example frames and the load tester use it. This module
owns the cameras' geometry and nothing else: where each camera sits on the ego
(camera-to-ego extrinsics, 4x4), what it sees (intrinsics K, 3x3, in pixels of the image
actually written), and the projections between ego-frame points and pixels that the renderer,
the writer and the tests share.

Frames (DESIGN.md section 3): the ego frame is x forward, y left, z up, metres, with the
origin on the ground under the centre of the ego's footprint. A camera frame is OpenCV's: x
right, y down, z forward (the nuScenes convention for camera calibrated_sensor rows).

The poses are close to nuScenes' (positions and yaws of its calibrated_sensor rows,
rounded; nuScenes' cameras also pitch and roll by a degree or so, ours do not), moved 1.3 m
back because nuScenes measures from the rear axle and we measure from the footprint's centre.
The intrinsics are nuScenes' at 1600 x 900 (focal 1266 px, a 65-degree horizontal field of
view, for five cameras; 809 px, 90 degrees, for the back one), resized to the requested width
and cropped at the top to the requested height, which is what the usual nuScenes pipelines do
(1600 x 900 -> 704 x 396 -> bottom 704 x 256).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivemamba.core.vocabulary import CAMERAS

# name: (x, y, z in the rear-axle frame, yaw in degrees counter-clockwise, focal length at 1600 px)
_NUSCENES_RIG: dict[str, tuple[float, float, float, float, float]] = {
    "CAM_FRONT": (1.70, 0.02, 1.51, 0.0, 1266.0),
    "CAM_FRONT_RIGHT": (1.55, -0.49, 1.50, -55.0, 1266.0),
    "CAM_FRONT_LEFT": (1.52, 0.49, 1.51, 55.0, 1266.0),
    "CAM_BACK": (0.03, 0.00, 1.57, 180.0, 809.0),
    "CAM_BACK_LEFT": (1.04, 0.81, 1.49, 110.0, 1266.0),
    "CAM_BACK_RIGHT": (1.05, -0.81, 1.49, -110.0, 1266.0),
}
REAR_AXLE_TO_CENTRE_M = 1.3
FULL_WIDTH, FULL_HEIGHT = 1600, 900

DEFAULT_WIDTH, DEFAULT_HEIGHT = 352, 128

# Axes of the OpenCV camera frame (x right, y down, z forward) expressed in the ego frame for a
# camera looking along the ego's +x: the columns are the camera's x, y, z axes.
_CAMERA_AXES_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def yaw_rotation(yaw: float) -> np.ndarray:
    """The 3x3 rotation by ``yaw`` radians about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Camera:
    """One camera: its name, image size, intrinsics and camera-to-ego transform."""

    name: str
    width: int
    height: int
    intrinsics: np.ndarray  # 3x3
    cam_to_ego: np.ndarray  # 4x4

    @property
    def ego_to_cam(self) -> np.ndarray:
        return np.linalg.inv(self.cam_to_ego)

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project ego-frame points [N, 3] to pixels [N, 2] (u right, v down, pixel centres at
        +0.5) and their camera depths [N] (z in the camera frame; <= 0 behind the camera)."""
        points_cam = transform_points(self.ego_to_cam, points_ego)
        depth = points_cam[:, 2]
        safe = np.where(np.abs(depth) < 1e-9, 1e-9, depth)
        uv = (self.intrinsics @ points_cam.T).T[:, :2] / safe[:, None]
        return uv, depth

    def pixel_rays(self) -> np.ndarray:
        """For every pixel centre, the ray direction in the camera frame scaled to z = 1,
        as [H, W, 3]: a point at camera depth d along the ray is ``d * ray``."""
        u = np.arange(self.width, dtype=np.float64) + 0.5
        v = np.arange(self.height, dtype=np.float64) + 0.5
        uu, vv = np.meshgrid(u, v)
        pixels = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
        return pixels @ np.linalg.inv(self.intrinsics).T


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to points [N, 3]."""
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def camera_rig(width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT) -> list[Camera]:
    """The six cameras in CAMERAS order, for images of ``width`` x ``height`` pixels.

    The 1600 x 900 nuScenes images are scaled by width / 1600 and the top rows are cropped
    so that ``height`` rows remain (the principal point moves up accordingly); a height
    larger than the scaled image pads at the top instead.
    """
    scale = width / FULL_WIDTH
    crop_top = FULL_HEIGHT * scale - height
    cameras = []
    for name in CAMERAS:
        x, y, z, yaw_deg, focal = _NUSCENES_RIG[name]
        intrinsics = np.array(
            [
                [focal * scale, 0.0, FULL_WIDTH / 2 * scale],
                [0.0, focal * scale, FULL_HEIGHT / 2 * scale - crop_top],
                [0.0, 0.0, 1.0],
            ]
        )
        cam_to_ego = np.eye(4)
        cam_to_ego[:3, :3] = yaw_rotation(np.deg2rad(yaw_deg)) @ _CAMERA_AXES_FORWARD
        cam_to_ego[:3, 3] = (x - REAR_AXLE_TO_CENTRE_M, y, z)
        cameras.append(Camera(name, width, height, intrinsics, cam_to_ego))
    return cameras


def box_corners(center: np.ndarray, size_wlh: np.ndarray, yaw: float) -> np.ndarray:
    """The 8 corners [8, 3] of a box with centre (x, y, z), size (width, length, height) and
    yaw about +z; its length runs along its own x axis (the nuScenes box convention)."""
    w, length, h = size_wlh
    signs = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)
    local = signs * np.array([length / 2, w / 2, h / 2])
    return local @ yaw_rotation(yaw).T + np.asarray(center, dtype=np.float64)
