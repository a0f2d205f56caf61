"""The one builder of a frame: a stream's inputs as the contract's arrays.

Every producer of frames (the data plane, the drive-log reader, the closed loop, the example
frames) builds them here, so the names, dtypes and batch axis are decided once
(``drivemamba.core.contract.frame_spec``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def build_frame(
    images: np.ndarray | None,
    intrinsics: np.ndarray,
    cam_to_ego: np.ndarray,
    ego_to_global: np.ndarray,
    time_delta: float,
    can_bus: np.ndarray,
    command: int,
) -> dict[str, np.ndarray]:
    """One stream's frame, without the batch axis: images [Ncam, 3, H, W] uint8 (None: a frame
    without images, for what reads only the ego's status), intrinsics [Ncam, 3, 3], cam_to_ego
    [Ncam, 4, 4], ego_to_global [4, 4], the seconds since the stream's previous frame, the CAN bus
    (``vocabulary.CAN_BUS_FIELDS``) and the command index (``vocabulary.COMMANDS``)."""
    frame = {
        "intrinsics": np.asarray(intrinsics, np.float32),
        "cam_to_ego": np.asarray(cam_to_ego, np.float32),
        "ego_to_global": np.asarray(ego_to_global, np.float32),
        "time_delta": np.asarray(time_delta, np.float32),
        "can_bus": np.asarray(can_bus, np.float32),
        "command": np.asarray(command, np.int64),
    }
    if images is not None:
        frame = {"images": np.ascontiguousarray(images, np.uint8), **frame}
    return frame


def stack_frames(frames: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Frames of several streams (or one) -> a batch: each array gains a leading axis B."""
    return {name: np.stack([frame[name] for frame in frames]) for name in frames[0]}
