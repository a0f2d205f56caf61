"""The drive-log reader: a nuScenes-format folder as frames in scene order, with their targets.

This module owns reading a drive-log folder (the generator's, or a real nuScenes download as
far as its tables go) into the model's frame dictionaries (``drivemamba.core.contract``:
images, intrinsics, cam_to_ego, ego_to_global, time_delta, can_bus, command) and the training
targets, one keyframe per item, ordered by scene and time so that a stream of items is a
drive. Items are numpy arrays (torch tensors are made at the training boundary,
``drivemamba.train.trainer``), so the client and the replay tool read logs without torch.
``StreamBatchSampler`` cuts the scenes into B parallel streams for streaming training
(StreamPETR-style: row b of every batch continues stream b; ``first_in_scene`` says where
the memory must be reset).

What each item holds (ego frame of the sample: x forward, y left, metres):

- ``frame``: the model inputs. Images are resized to the requested width and cropped at the
  top to the requested height (intrinsics adjusted), the nuScenes pipelines' convention.
- ``targets``: ``boxes`` [N, 10] (x, y, z, w, l, h, sin, cos, vx, vy) and ``labels`` [N]
  (indices into DETECTION_CLASSES) of the annotations with at least one point within the
  detection range; ``motion`` [N, 12, 2] future positions relative to the box centre with
  ``motion_valid``; ``ego_future`` [6, 2] positions with ``ego_future_valid``; ``map_points``
  [M, 20, 2] and ``map_labels`` [M] (indices into MAP_CLASSES); ``depth`` [6, H, W] if asked.
- ``meta``: sample and scene tokens, scene name, absolute timestamp (float64 seconds),
  ``first_in_scene``.

On a real nuScenes folder (v1.0-mini, trainval) the extra files do not exist, so:
CAN bus velocity, acceleration and yaw rate come from finite differences of the keyframe ego
poses (steering is 0: the CAN bus expansion is not read); the ego future, the command and the
agents' futures come from the ego_pose and annotation chains (invalid past the scene's end);
there is no map (the map expansion's vector layers are not read yet) and no depth (lidar
points are not projected yet). All camera poses use the LIDAR_TOP keyframe's ego pose (real
cameras fire up to ~40 ms apart).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drivemamba.core.frame import build_frame
from drivemamba.core.geometry import resample_polyline
from drivemamba.core.rig import DEFAULT_HEIGHT, DEFAULT_WIDTH
from drivemamba.core.vocabulary import (
    CAMERAS,
    CAN_BUS_FIELDS,
    DETECTION_CLASSES,
    DETECTION_RANGE,
    MAP_CLASSES,
    MAP_POINTS,
    MOTION_STEPS,
)
from drivemamba.data import nuscenes_format as nf

if TYPE_CHECKING:
    from nuscenes.nuscenes import NuScenes



def pose_matrix(rotation_wxyz: Sequence[float], translation: Sequence[float]) -> np.ndarray:
    """A 4x4 transform from a (w, x, y, z) quaternion and a translation."""
    from pyquaternion import Quaternion

    matrix = np.eye(4)
    matrix[:3, :3] = Quaternion(rotation_wxyz).rotation_matrix
    matrix[:3, 3] = translation
    return matrix


def fit_image(image: np.ndarray, intrinsics: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Resize an image to ``width`` (keeping its aspect) and crop (or pad) its top to ``height``;
    returns the image and the matching intrinsics."""
    import cv2

    h, w = image.shape[:2]
    if (w, h) != (width, height):
        scale = width / w
        new_h = round(h * scale)
        image = cv2.resize(image, (width, new_h), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        top = new_h - height
        image = image[top:] if top >= 0 else np.pad(image, ((-top, 0), (0, 0), (0, 0)))
    return image, fit_intrinsics(intrinsics, w, h, width, height)


def fit_intrinsics(intrinsics: np.ndarray, width_in: int, height_in: int, width: int, height: int) -> np.ndarray:
    """The intrinsics that ``fit_image`` gives for an image of ``width_in`` x ``height_in``."""
    k = intrinsics.astype(np.float64).copy()
    if (width_in, height_in) != (width, height):
        scale = width / width_in
        k[:2] *= scale
        k[1, 2] -= round(height_in * scale) - height
    return k


class DriveLogDataset:
    """Keyframes of a nuScenes-format folder in scene order (map-style: ``len`` and ``[i]``, so a
    torch DataLoader takes it as it is).

    ``split``: a name in the folder's ``splits.json`` or a predefined nuScenes split (None:
    every scene). ``width``/``height``: the image size the model takes.
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str = nf.VERSION,
        split: str | None = None,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        cameras: Sequence[str] = CAMERAS,
        load_depth: bool = False,
        nusc: NuScenes | None = None,
    ):
        from nuscenes.nuscenes import NuScenes

        self.dataroot = Path(dataroot)
        self.version = version
        self.width, self.height = width, height
        self.cameras = tuple(cameras)
        self.load_depth = load_depth
        self.nusc = nusc or NuScenes(version=version, dataroot=str(dataroot), verbose=False)
        self.extras = self._load_extras()
        scenes = sorted(self.nusc.scene, key=lambda s: s["name"])
        if split is not None:
            keep = {self.nusc.get("sample", t)["scene_token"] for t in nf.split_sample_tokens(self.nusc, split)}
            scenes = [s for s in scenes if s["token"] in keep]
        self.samples: list[str] = []
        self.scene_ranges: list[tuple[int, int]] = []
        for scene in scenes:
            start = len(self.samples)
            token = scene["first_sample_token"]
            while token:
                self.samples.append(token)
                token = self.nusc.get("sample", token)["next"]
            self.scene_ranges.append((start, len(self.samples)))

    def _load_extras(self) -> dict[str, dict]:
        extras = {}
        for name in ("can_bus", "command", "ego_future", "agent_future", "map_vectors", "depth"):
            path = self.dataroot / self.version / f"{name}.json"
            if path.exists():
                extras[name] = json.loads(path.read_text())
        return extras

    def __len__(self) -> int:
        return len(self.samples)

    # --- poses -----------------------------------------------------------------------------

    def ego_to_global(self, sample_token: str) -> np.ndarray:
        sample = self.nusc.get("sample", sample_token)
        sd = self.nusc.get("sample_data", sample["data"][nf.LIDAR_NAME])
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        return pose_matrix(pose["rotation"], pose["translation"])

    def _neighbour(self, sample_token: str, steps: int) -> str | None:
        """The sample ``steps`` keyframes later (negative: earlier) in the same scene."""
        token: str | None = sample_token
        key = "next" if steps > 0 else "prev"
        for _ in range(abs(steps)):
            token = self.nusc.get("sample", token)[key] or None
            if token is None:
                return None
        return token

    # --- one item ----------------------------------------------------------------------------

    def __getitem__(self, index: int) -> dict:
        return self._item(index, with_images=True)

    def item_without_images(self, index: int) -> dict:
        """The item without reading the image files (no ``images`` in the frame): for what
        learns from the ego's status and the targets only."""
        return self._item(index, with_images=False)

    def _item(self, index: int, with_images: bool) -> dict:
        token = self.samples[index]
        sample = self.nusc.get("sample", token)
        ego_to_global = self.ego_to_global(token)
        global_to_ego = np.linalg.inv(ego_to_global)
        previous = self._neighbour(token, -1)
        timestamp = sample["timestamp"] / 1e6
        time_delta = timestamp - self.nusc.get("sample", previous)["timestamp"] / 1e6 if previous else 0.0

        images, intrinsics, cam_to_ego, depths = [], [], [], []
        for camera in self.cameras:
            sd = self.nusc.get("sample_data", sample["data"][camera])
            calib = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            if with_images:
                image = _read_rgb(self.dataroot / sd["filename"])
                image, k = fit_image(image, np.array(calib["camera_intrinsic"]), self.width, self.height)
                images.append(image.transpose(2, 0, 1))
            else:
                k = fit_intrinsics(
                    np.array(calib["camera_intrinsic"]), sd["width"], sd["height"], self.width, self.height
                )
            intrinsics.append(k)
            cam_to_ego.append(pose_matrix(calib["rotation"], calib["translation"]))
            if self.load_depth:
                depths.append(self._depth(sd, calib))

        ego_future, ego_valid = self._ego_future(token, global_to_ego)
        frame = build_frame(
            images=np.stack(images) if with_images else None,
            intrinsics=np.stack(intrinsics),
            cam_to_ego=np.stack(cam_to_ego),
            ego_to_global=ego_to_global,
            time_delta=time_delta,
            can_bus=self._can_bus(token),
            command=self._command(token, ego_future, ego_valid),
        )
        boxes, labels, motion, motion_valid = self._agents(sample, global_to_ego)
        map_points, map_labels = self._map(token)
        targets = {
            "boxes": np.array(boxes, np.float32).reshape(-1, 10),
            "labels": np.array(labels, np.int64),
            "motion": np.array(motion, np.float32).reshape(-1, MOTION_STEPS, 2),
            "motion_valid": np.array(motion_valid, bool).reshape(-1, MOTION_STEPS),
            "ego_future": np.asarray(ego_future, np.float32),
            "ego_future_valid": np.asarray(ego_valid, bool),
            "map_points": np.asarray(map_points, np.float32).reshape(-1, MAP_POINTS, 2),
            "map_labels": np.array(map_labels, np.int64),
        }
        if self.load_depth:
            targets["depth"] = np.stack(depths).astype(np.float32)
        meta = {
            "sample_token": token,
            "scene_token": sample["scene_token"],
            "scene_name": self.nusc.get("scene", sample["scene_token"])["name"],
            "timestamp": timestamp,
            "first_in_scene": previous is None,
        }
        return {"frame": frame, "targets": targets, "meta": meta}

    def _depth(self, sd: dict, calib: dict) -> np.ndarray:
        import cv2

        files = self.extras.get("depth", {}).get("files", {})
        if sd["token"] not in files:
            return np.zeros((self.height, self.width), np.float32)
        raw = cv2.imread(str(self.dataroot / files[sd["token"]]), cv2.IMREAD_UNCHANGED).astype(np.float32)
        depth = raw * float(self.extras["depth"]["scale"])
        # Nearest-neighbour resize keeps depths exact (no mixing across edges).
        h, w = depth.shape
        scale = self.width / w
        if (w, h) != (self.width, self.height):
            new_h = round(h * scale)
            depth = cv2.resize(depth, (self.width, new_h), interpolation=cv2.INTER_NEAREST)
            top = new_h - self.height
            depth = depth[top:] if top >= 0 else np.pad(depth, ((-top, 0), (0, 0)))
        return depth

    def can_bus(self, index: int) -> np.ndarray:
        """The CAN bus of item ``index`` (CAN_BUS_FIELDS order), without reading anything else."""
        return self._can_bus(self.samples[index])

    def _can_bus(self, token: str) -> np.ndarray:
        stored = self.extras.get("can_bus", {}).get("samples", {})
        if token in stored:
            return np.asarray(stored[token], np.float64)

        # From the keyframe poses: velocity by central difference, acceleration and yaw rate.
        def state(t: str | None):
            if t is None:
                return None
            m = self.ego_to_global(t)
            return m, self.nusc.get("sample", t)["timestamp"] / 1e6

        now, before, after = state(token), state(self._neighbour(token, -1)), state(self._neighbour(token, 1))
        a, b = before or now, after or now
        dt = b[1] - a[1]
        if dt <= 0:
            return np.zeros(len(CAN_BUS_FIELDS))
        rotation = now[0][:3, :3].T
        velocity = rotation @ (b[0][:3, 3] - a[0][:3, 3]) / dt
        yaw = lambda m: math.atan2(m[1, 0], m[0, 0])  # noqa: E731
        yaw_rate = math.remainder(yaw(b[0]) - yaw(a[0]), 2 * math.pi) / dt
        accel = np.zeros(3)
        if before and after:
            v_before = rotation @ (now[0][:3, 3] - before[0][:3, 3]) / (now[1] - before[1])
            v_after = rotation @ (after[0][:3, 3] - now[0][:3, 3]) / (after[1] - now[1])
            accel = (v_after - v_before) / ((after[1] - before[1]) / 2)
        speed = float(np.hypot(velocity[0], velocity[1]))
        return np.array([speed, velocity[0], velocity[1], accel[0], accel[1], yaw_rate, 0.0])

    def _ego_future(self, token: str, global_to_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        stored = self.extras.get("ego_future", {}).get("samples", {})
        if token in stored:
            return np.asarray(stored[token]["trajectory"], np.float64), np.asarray(stored[token]["valid"], bool)
        future = np.zeros((nf.EGO_FUTURE_STEPS, 2))
        valid = np.zeros(nf.EGO_FUTURE_STEPS, bool)
        for k in range(nf.EGO_FUTURE_STEPS):
            later = self._neighbour(token, k + 1)
            if later is None:
                break
            future[k] = (global_to_ego @ self.ego_to_global(later)[:, 3])[:2]
            valid[k] = True
        return future, valid

    def _command(self, token: str, future: np.ndarray, valid: np.ndarray) -> int:
        stored = self.extras.get("command", {}).get("samples", {})
        return int(stored[token]) if token in stored else nf.driving_command(future, valid)

    def _agents(self, sample: dict, global_to_ego: np.ndarray):
        from nuscenes.eval.detection.utils import category_to_detection_name

        stored = self.extras.get("agent_future", {}).get("annotations", {})
        boxes, labels, motion, motion_valid = [], [], [], []
        rotation = global_to_ego[:3, :3]
        for ann_token in sample["anns"]:
            ann = self.nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue
            center = global_to_ego[:3, :3] @ np.asarray(ann["translation"]) + global_to_ego[:3, 3]
            x_min, x_max, y_min, y_max = DETECTION_RANGE
            if not (x_min <= center[0] <= x_max and y_min <= center[1] <= y_max):
                continue
            box_rotation = rotation @ pose_matrix(ann["rotation"], [0, 0, 0])[:3, :3]
            yaw = math.atan2(box_rotation[1, 0], box_rotation[0, 0])
            velocity = self.nusc.box_velocity(ann_token)
            velocity = (
                np.nan_to_num(rotation[:2, :2] @ velocity[:2]) if np.all(np.isfinite(velocity[:2])) else np.zeros(2)
            )
            w, length, h = ann["size"]
            boxes.append([*center, w, length, h, math.sin(yaw), math.cos(yaw), *velocity])
            labels.append(DETECTION_CLASSES.index(name))
            if ann_token in stored:
                future = np.asarray(stored[ann_token]["trajectory"], np.float64)
                valid = np.asarray(stored[ann_token]["valid"], bool)
            else:
                future, valid = self._annotation_future(ann, global_to_ego)
            motion.append(np.where(valid[:, None], future - center[:2], 0.0))
            motion_valid.append(valid)
        return boxes, labels, motion, motion_valid

    def _annotation_future(self, ann: dict, global_to_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        future = np.zeros((MOTION_STEPS, 2))
        valid = np.zeros(MOTION_STEPS, bool)
        current = ann
        for k in range(MOTION_STEPS):
            if not current["next"]:
                break
            current = self.nusc.get("sample_annotation", current["next"])
            # Only consecutive keyframes: an annotation chain can skip samples.
            steps = 0
            token: str | None = ann["sample_token"]
            while token and token != current["sample_token"]:
                token = self.nusc.get("sample", token)["next"] or None
                steps += 1
            if token is None or steps != k + 1:
                break
            future[k] = (global_to_ego[:3, :3] @ np.asarray(current["translation"]) + global_to_ego[:3, 3])[:2]
            valid[k] = True
        return future, valid

    def _map(self, token: str) -> tuple[np.ndarray, list[int]]:
        elements = self.extras.get("map_vectors", {}).get("samples", {}).get(token, [])
        points = [resample_polyline(np.asarray(e["points"]), MAP_POINTS) for e in elements]
        labels = [MAP_CLASSES.index(e["label"]) for e in elements]
        return (np.stack(points) if points else np.zeros((0, MAP_POINTS, 2))), labels


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(path)
    return image[..., ::-1].copy()


class StreamBatchSampler:
    """Batches of dataset indices for streaming training: the scenes are dealt out to
    ``batch_size`` streams (longest first, each to the stream with the fewest frames so far,
    after a seeded shuffle), and batch t holds frame t of every stream. Streams are cut to
    the shortest one's length so that every batch has one frame per stream."""

    def __init__(self, dataset: DriveLogDataset, batch_size: int, seed: int = 0, shuffle: bool = True):
        self.batch_size = batch_size
        ranges = list(dataset.scene_ranges)
        if shuffle:
            order = np.random.default_rng(seed).permutation(len(ranges))
            ranges = [ranges[i] for i in order]
        ranges.sort(key=lambda r: r[0] - r[1])  # stable: longest first
        streams: list[list[int]] = [[] for _ in range(batch_size)]
        for start, end in ranges:
            min(streams, key=len).extend(range(start, end))
        self.length = min(len(s) for s in streams)
        self.streams = [s[: self.length] for s in streams]

    def __len__(self) -> int:
        return self.length

    def __iter__(self) -> Iterator[list[int]]:
        for t in range(self.length):
            yield [stream[t] for stream in self.streams]
