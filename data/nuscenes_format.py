"""Drive logs in nuScenes format: the thirteen tables, the images, and our extra files.

This module owns the on-disk layout of a generated drive, so that ``nuscenes-devkit`` loads it
(``NuScenes(version=VERSION, dataroot=DIR)``) and its ``DetectionEval`` scores predictions on
it. The layout under DIR:

- ``<version>/*.json``: attribute, calibrated_sensor, category, ego_pose, instance, log, map,
  sample, sample_annotation, sample_data, scene, sensor, visibility (the devkit's tables).
- ``<version>/splits.json``: the custom splits by scene name (``synth_train``, ``synth_val``;
  named apart from the devkit's predefined split names, which it takes for nuScenes' own).
- ``samples/CAM_*/<name>.jpg``: the images; ``depth/CAM_*/<name>.png``: camera depth as
  16-bit PNG in 1/256 m (0 = no depth), listed in ``<version>/depth.json``.
- ``samples/LIDAR_TOP/<name>.pcd.bin``: empty files. The devkit wants a key-frame LIDAR_TOP
  sample_data row per sample (the evaluation takes the ego pose from it); there is no lidar.
- What nuScenes keeps elsewhere, keyed by sample token (annotation token for agents), all in
  the sample's ego frame (x forward, y left, metres):
  ``can_bus.json`` (CAN_BUS_FIELDS order), ``command.json`` (0 right, 1 left, 2 straight,
  VAD's rule), ``ego_future.json`` (6 x 0.5 s positions and validity),
  ``agent_future.json`` (12 x 0.5 s positions and validity per annotation),
  ``map_vectors.json`` (divider / boundary / ped_crossing polylines clipped to the map range),
  ``events.json`` (per scene: scenario, event, whether it happened).

``num_lidar_pts`` holds the number of camera pixels (all six cameras) where the object is seen
(there is no lidar), so the devkit's zero-point filter drops fully hidden objects as it drops
lidar-less ones in nuScenes; ``visibility_token`` bins the seen fraction of the pixels the
object would cover without occlusion.

Conventions: rotations are quaternions (w, x, y, z) of a yaw about z; sizes are (width,
length, height); timestamps are integer microseconds; the LIDAR_TOP sensor sits 1.84 m
above the ego origin with the ego's axes (nuScenes' lidar is turned by 90 degrees; ours is
not, and nothing reads it). The ego's reference point is the centre of its footprint.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from drivemamba.core.vocabulary import MAP_RANGE
from drivemamba.data.world import EGO_FUTURE_STEPS, FUTURE_KEYFRAMES, OBJECT_CLASSES

VERSION = "v1.0-drivemamba"
SPLIT_NAMES = ("synth_train", "synth_val")
LIDAR_NAME = "LIDAR_TOP"
LIDAR_HEIGHT_M = 1.84
DEPTH_SCALE = 256.0  # depth PNG value = metres * DEPTH_SCALE
ANNOTATION_RADIUS_M = 70.0  # objects farther from the ego than this are not annotated
COMMAND_THRESHOLD_M = 2.0

VISIBILITY_LEVELS = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
TABLE_NAMES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)


def token(*parts: object) -> str:
    """A deterministic 32-hex-digit token (the nuScenes token form) from its parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def yaw_quaternion(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``yaw`` about +z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def rotation_quaternion(matrix: np.ndarray) -> list[float]:
    """(w, x, y, z) of a 3x3 rotation matrix."""
    from pyquaternion import Quaternion

    q = Quaternion(matrix=matrix, atol=1e-6, rtol=1e-6)
    return [float(q.w), float(q.x), float(q.y), float(q.z)]


def driving_command(future_xy: np.ndarray, valid: np.ndarray) -> int:
    """VAD's rule on the ego's future in its own frame: the last valid waypoint's lateral offset
    y <= -2 m is a right turn (0), >= 2 m a left turn (1), anything else straight (2)."""
    if not np.any(valid):
        return 2
    y = float(future_xy[np.flatnonzero(valid)[-1], 1])
    if y <= -COMMAND_THRESHOLD_M:
        return 0
    if y >= COMMAND_THRESHOLD_M:
        return 1
    return 2


def world_to_ego_xy(points: np.ndarray, position: np.ndarray, yaw: float) -> np.ndarray:
    """World (X, Y) points [N, 2] into an ego frame at ``position`` with heading ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(points, dtype=np.float64) - position
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def static_tables(log_tokens: list[str], cameras: list[str], map_filename: str) -> dict[str, list[dict]]:
    """The tables that do not depend on the scenes' content."""
    attributes = sorted({a for c in OBJECT_CLASSES.values() for a in (c.attribute_moving, c.attribute_stopped) if a})
    return {
        "attribute": [{"token": token("attribute", a), "name": a, "description": a} for a in attributes],
        "category": [
            {"token": token("category", c.category), "name": c.category, "description": c.name}
            for c in OBJECT_CLASSES.values()
        ],
        "visibility": [
            {"token": t, "level": level, "description": f"visibility of whole object is {level}"}
            for t, level in VISIBILITY_LEVELS
        ],
        "sensor": [{"token": token("sensor", name), "channel": name, "modality": "camera"} for name in cameras]
        + [{"token": token("sensor", LIDAR_NAME), "channel": LIDAR_NAME, "modality": "lidar"}],
        "map": [
            {
                "token": token("map", "drivemamba"),
                "log_tokens": log_tokens,
                "category": "semantic_prior",
                "filename": map_filename,
            }
        ],
    }


def visibility_token(fraction: float) -> str:
    """The nuScenes visibility bin of a visible fraction in [0, 1]."""
    for (level_token, _), upper in zip(VISIBILITY_LEVELS, (0.4, 0.6, 0.8, 1.01), strict=True):
        if fraction < upper:
            return level_token
    return VISIBILITY_LEVELS[-1][0]


def clip_map_lines(lines: list[tuple[str, np.ndarray]]) -> list[dict]:
    """Ego-frame polylines (label, [N, 2]) clipped to MAP_RANGE, as JSON-ready dicts."""
    from shapely.geometry import LineString, MultiLineString, box

    area = box(MAP_RANGE[0], MAP_RANGE[2], MAP_RANGE[1], MAP_RANGE[3])
    out = []
    for label, points in lines:
        if len(points) < 2:
            continue
        clipped = LineString(points).intersection(area)
        pieces = clipped.geoms if isinstance(clipped, MultiLineString) else [clipped]
        for piece in pieces:
            if isinstance(piece, LineString) and not piece.is_empty and piece.length > 0.5:
                out.append({"label": label, "points": np.round(np.asarray(piece.coords), 3).tolist()})
    return out


def split_sample_tokens(nusc, split: str) -> list[str]:
    """The sample tokens of a split: a custom one from ``splits.json`` or a predefined one."""
    from nuscenes.eval.common.loaders import get_samples_of_custom_split
    from nuscenes.utils.splits import create_splits_scenes, is_predefined_split

    if not is_predefined_split(split_name=split):
        return get_samples_of_custom_split(split_name=split, nusc=nusc)
    scenes = set(create_splits_scenes()[split])
    return [s["token"] for s in nusc.sample if nusc.get("scene", s["scene_token"])["name"] in scenes]


def split_scene_counts(dataroot, version: str = VERSION) -> dict[str, int]:
    """The folder's custom splits (``<version>/splits.json``) and how many scenes each holds;
    empty where the folder has none (a nuScenes download: its splits are the devkit's)."""
    import json
    from pathlib import Path

    path = Path(dataroot) / version / "splits.json"
    if not path.is_file():
        return {}
    return {name: len(scenes) for name, scenes in json.loads(path.read_text()).items()}


__all__ = [
    "ANNOTATION_RADIUS_M",
    "DEPTH_SCALE",
    "EGO_FUTURE_STEPS",
    "FUTURE_KEYFRAMES",
    "LIDAR_HEIGHT_M",
    "LIDAR_NAME",
    "SPLIT_NAMES",
    "TABLE_NAMES",
    "VERSION",
    "clip_map_lines",
    "driving_command",
    "rotation_quaternion",
    "split_sample_tokens",
    "split_scene_counts",
    "static_tables",
    "token",
    "visibility_token",
    "world_to_ego_xy",
    "yaw_quaternion",
]
