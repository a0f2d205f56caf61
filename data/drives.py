"""A drive-log folder as a vehicle would send it: per scene, the camera rig and the frames in order.

This module owns turning a ``DriveLogDataset``'s scenes into what a server receives: the rig
(intrinsics for the model's image size, cam_to_ego) and, per keyframe, the encoded camera
images at the model's size with the frame's meta (timestamp, ego_to_global, CAN bus, command).
The fleet replay (``drivemamba replay``) posts exactly these bytes, and the offline evaluation
(``drivemamba eval``) runs the same bytes through the server's own decoder in process, so both
see the same pixels and their metrics agree:

- a camera file already at the model's size passes as it is (the recorded JPEG: nothing is
  re-encoded, as a vehicle would send it);
- a file of another size is decoded, fitted (``fit_image``: resized to the width, its top
  cropped) and encoded as PNG, which is lossless, so the fitted pixels arrive unchanged.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from drivemamba.data.dataset import DriveLogDataset, fit_image


@dataclass(frozen=True)
class DriveFrame:
    """One keyframe as a vehicle sends it."""

    sample_token: str
    timestamp: float  # seconds (float64)
    ego_to_global: np.ndarray  # [4, 4] float64
    can_bus: np.ndarray  # [7], CAN_BUS_FIELDS order
    command: int  # 0 right, 1 left, 2 straight
    images: dict[str, bytes]  # camera name -> JPEG or PNG bytes at the model's size


@dataclass(frozen=True)
class Drive:
    """One scene: its rig and its keyframes (read lazily, in order)."""

    scene_name: str
    rig: dict[str, tuple[np.ndarray, np.ndarray]]  # camera -> (intrinsics [3, 3], cam_to_ego [4, 4])
    dataset: DriveLogDataset
    indices: range  # the scene's items in the dataset

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def sample_tokens(self) -> list[str]:
        return [self.dataset.samples[i] for i in self.indices]

    @property
    def first_timestamp(self) -> float:
        return self.dataset.nusc.get("sample", self.dataset.samples[self.indices[0]])["timestamp"] / 1e6

    def frames(self) -> Iterator[DriveFrame]:
        for index in self.indices:
            yield read_frame(self.dataset, index)


def read_frame(dataset: DriveLogDataset, index: int) -> DriveFrame:
    """Item ``index`` of ``dataset`` as a vehicle sends it (images at the dataset's size)."""
    token = dataset.samples[index]
    frame = dataset.item_without_images(index)["frame"]
    sample = dataset.nusc.get("sample", token)
    return DriveFrame(
        sample_token=token,
        timestamp=sample["timestamp"] / 1e6,
        ego_to_global=dataset.ego_to_global(token),
        can_bus=frame["can_bus"].astype(np.float64),
        command=int(frame["command"]),
        images={camera: camera_bytes(dataset, sample, camera) for camera in dataset.cameras},
    )


def camera_bytes(dataset: DriveLogDataset, sample: dict, camera: str) -> bytes:
    """One camera's image of a sample, encoded at the dataset's size (see the module's docstring)."""
    import cv2

    sd = dataset.nusc.get("sample_data", sample["data"][camera])
    path = dataset.dataroot / sd["filename"]
    if (sd["width"], sd["height"]) == (dataset.width, dataset.height):
        return path.read_bytes()
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(path)
    fitted, _ = fit_image(bgr, np.eye(3), dataset.width, dataset.height)  # fit_image is colour-order blind
    ok, png = cv2.imencode(".png", fitted)
    if not ok:
        raise ValueError(f"could not encode {path} as PNG")
    return png.tobytes()


def select_scenes(dataset: DriveLogDataset, scenes: Sequence[str] | None) -> list[int]:
    """Indices into ``dataset.scene_ranges``: all (None), the first N (one number) or by name."""
    names = [dataset.nusc.get("sample", dataset.samples[start])["scene_token"] for start, _ in dataset.scene_ranges]
    names = [dataset.nusc.get("scene", token)["name"] for token in names]
    if not scenes:
        return list(range(len(names)))
    if len(scenes) == 1 and str(scenes[0]).isdigit():
        return list(range(min(int(scenes[0]), len(names))))
    unknown = [s for s in scenes if s not in names]
    if unknown:
        raise ValueError(f"no scenes {unknown} here; the scenes are {names}")
    return [names.index(s) for s in scenes]


def drives(dataset: DriveLogDataset, scenes: Sequence[str] | None = None) -> list[Drive]:
    """The dataset's scenes (all, the first N, or by name; see ``select_scenes``) as drives."""
    result = []
    for scene_index in select_scenes(dataset, scenes):
        start, end = dataset.scene_ranges[scene_index]
        first = dataset.item_without_images(start)
        frame = first["frame"]
        rig = {
            camera: (
                frame["intrinsics"][c].astype(np.float64),
                frame["cam_to_ego"][c].astype(np.float64),
            )
            for c, camera in enumerate(dataset.cameras)
        }
        result.append(Drive(first["meta"]["scene_name"], rig, dataset, range(start, end)))
    return result
