"""A picture of one sample: the six cameras with the projected ground-truth boxes, and a
bird's-eye view of the boxes, the map and the ego's future (``drivemamba data show``).

This module owns only drawing (OpenCV): it reads through ``DriveLogDataset``, so it shows a
real nuScenes sample the same way as far as that dataset reads one.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from drivemamba.core.rig import box_corners
from drivemamba.core.vocabulary import CAMERAS, DETECTION_CLASSES, MAP_CLASSES
from drivemamba.data.dataset import DriveLogDataset

# BGR colours per class.
CLASS_COLOURS = {
    "car": (255, 160, 0), "truck": (0, 140, 255), "bus": (0, 215, 255), "pedestrian": (60, 20, 220),
    "traffic_cone": (0, 100, 255), "barrier": (200, 200, 200), "trailer": (140, 0, 140),
    "construction_vehicle": (0, 80, 160), "motorcycle": (255, 0, 200), "bicycle": (120, 255, 120),
}  # fmt: skip
MAP_COLOURS = {"divider": (0, 200, 255), "ped_crossing": (255, 80, 255), "boundary": (60, 60, 255)}
EGO_FUTURE_COLOUR = (60, 220, 60)
CAMERA_LAYOUT = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
# Box edges as corner index pairs (corners ordered as rig.box_corners gives them).
_EDGES = ((0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7))


def _box_corners(box: np.ndarray) -> np.ndarray:
    yaw = float(np.arctan2(box[6], box[7]))
    return box_corners(box[:3], box[3:6], yaw)


def draw_camera(
    image_rgb: np.ndarray, intrinsics: np.ndarray, cam_to_ego: np.ndarray, boxes: np.ndarray, labels: Sequence[int]
) -> np.ndarray:
    """The camera image (BGR) with the boxes' edges drawn where they are in front of it."""
    import cv2

    canvas = np.ascontiguousarray(image_rgb[..., ::-1])
    ego_to_cam = np.linalg.inv(cam_to_ego)
    for box, label in zip(boxes, labels, strict=True):
        corners = _box_corners(box) @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
        if np.any(corners[:, 2] < 0.5):
            continue
        uv = (intrinsics @ corners.T).T
        uv = uv[:, :2] / uv[:, 2:3]
        colour = CLASS_COLOURS.get(DETECTION_CLASSES[label], (255, 255, 255))
        for a, b in _EDGES:
            cv2.line(canvas, tuple(np.round(uv[a]).astype(int)), tuple(np.round(uv[b]).astype(int)), colour, 1,
                     cv2.LINE_AA)  # fmt: skip
    return canvas


def draw_bev(targets: dict, size: tuple[int, int], x_range: float = 32.0, y_range: float = 20.0) -> np.ndarray:
    """Bird's-eye view, x forward up the image, y left to the left: map, boxes, ego future."""
    import cv2

    height, width = size
    canvas = np.full((height, width, 3), 30, np.uint8)
    scale = min(height / (2 * x_range), width / (2 * y_range))

    def to_px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return np.stack([width / 2 - xy[:, 1] * scale, height / 2 - xy[:, 0] * scale], axis=-1).round().astype(np.int32)

    for points, label in zip(targets["map_points"], targets["map_labels"].tolist(), strict=True):
        cv2.polylines(canvas, [to_px(points)], False, MAP_COLOURS[MAP_CLASSES[label]], 1, cv2.LINE_AA)
    for box, label in zip(targets["boxes"], targets["labels"].tolist(), strict=True):
        footprint = _box_corners(box)[[0, 2, 6, 4], :2]
        cv2.polylines(canvas, [to_px(footprint)], True, CLASS_COLOURS.get(DETECTION_CLASSES[label], (255, 255, 255)),
                      1, cv2.LINE_AA)  # fmt: skip
    ego = np.array([[2.4, 0.95], [2.4, -0.95], [-2.4, -0.95], [-2.4, 0.95]])
    cv2.fillPoly(canvas, [to_px(ego)], (230, 230, 230))
    future = targets["ego_future"][targets["ego_future_valid"]]
    if len(future):
        path = to_px(np.concatenate([np.zeros((1, 2)), future]))
        cv2.polylines(canvas, [path], False, EGO_FUTURE_COLOUR, 2, cv2.LINE_AA)
        for point in path[1:]:
            cv2.circle(canvas, tuple(point), 3, EGO_FUTURE_COLOUR, -1)
    return canvas


def render_sample(dataset: DriveLogDataset, index: int) -> np.ndarray:
    """The picture (BGR) of item ``index``: two rows of three cameras, the BEV on the right."""
    import cv2

    item = dataset[index]
    frame, targets = item["frame"], item["targets"]
    boxes, labels = targets["boxes"], targets["labels"].tolist()
    panels = {}
    for c, name in enumerate(dataset.cameras):
        image = frame["images"][c].transpose(1, 2, 0)
        panel = draw_camera(image, frame["intrinsics"][c], frame["cam_to_ego"][c], boxes, labels)
        cv2.putText(panel, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        panels[name] = panel
    blank = np.zeros((dataset.height, dataset.width, 3), np.uint8)
    rows = [np.concatenate([panels.get(name, blank) for name in row], axis=1) for row in CAMERA_LAYOUT]
    cameras = np.concatenate(rows, axis=0)
    bev = draw_bev(targets, (cameras.shape[0], max(cameras.shape[0] * 5 // 8, 160)))
    picture = np.concatenate([cameras, bev], axis=1)
    meta = item["meta"]
    caption = f"{meta['scene_name']}  t={meta['timestamp']:.1f}s  command={int(frame['command'])}"
    cv2.putText(picture, caption, (cameras.shape[1] + 4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    return picture


def show(root: str | Path, out: str | Path, index: int = 0, version: str | None = None, **dataset_options) -> Path:
    """Write the picture of sample ``index`` of a folder to ``out`` (PNG)."""
    import cv2

    from drivemamba.data.nuscenes_format import VERSION

    dataset = DriveLogDataset(root, version=version or VERSION, cameras=CAMERAS, **dataset_options)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), render_sample(dataset, index))
    return out
