"""A picture of a replayed scene, for a person to look at: a PNG strip over time.

One column per shown frame (at most ``MAX_COLUMNS``, evenly spread over the scene): the front
camera with the predicted boxes projected into it, the bird's-eye view of the answer (its
boxes, map elements and planned trajectory) and the bird's-eye view of the ground truth (boxes,
map, the ego's future). The drawing is ``data/show.py``'s: the predictions are drawn as if
they were targets, so both views use one style.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from drivemamba.core.schemas import FrameResult
from drivemamba.core.vocabulary import DETECTION_CLASSES, MAP_CLASSES
from drivemamba.data.drives import Drive, camera_bytes

MAX_COLUMNS = 6
SHOW_SCORE = 0.3  # the server's default answer threshold: what a user of the server sees
BEV_HEIGHT = 200


def answer_as_targets(result: FrameResult, score_threshold: float = SHOW_SCORE) -> dict:
    """An answer in the shape of ``DriveLogDataset`` targets (what ``show.draw_bev`` draws)."""
    kept = [d for d in result.detections if d.score >= score_threshold and d.label in DETECTION_CLASSES]
    boxes = [[*d.center, *d.size, np.sin(d.yaw), np.cos(d.yaw), *d.velocity] for d in kept]
    elements = [e for e in result.map if e.score >= score_threshold and e.label in MAP_CLASSES]
    plan = np.asarray(result.plan.trajectory, np.float32).reshape(-1, 2)
    map_points = [np.asarray(e.points, np.float32) for e in elements]
    return {
        "boxes": np.asarray(boxes, np.float32).reshape(-1, 10),
        "labels": np.array([DETECTION_CLASSES.index(d.label) for d in kept], np.int64),
        "map_points": np.stack(map_points) if map_points else np.zeros((0, 2, 2), np.float32),
        "map_labels": np.array([MAP_CLASSES.index(e.label) for e in elements], np.int64),
        "ego_future": plan,
        "ego_future_valid": np.ones(len(plan), bool),
    }


def _caption(panel: np.ndarray, text: str) -> np.ndarray:
    import cv2

    cv2.putText(panel, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return panel


def render_scene(drive: Drive, results: Mapping[str, FrameResult], out: str | Path, camera: str = "CAM_FRONT") -> Path:
    """Write the strip of a replayed scene (frames without an answer are left out) to ``out``."""
    import cv2

    from drivemamba.data.show import draw_bev, draw_camera

    dataset = drive.dataset
    answered = [i for i in drive.indices if dataset.samples[i] in results]
    if not answered:
        raise ValueError(f"scene {drive.scene_name} has no answers to render")
    shown: Sequence[int] = [
        answered[round(k)] for k in np.linspace(0, len(answered) - 1, min(MAX_COLUMNS, len(answered)))
    ]
    c = dataset.cameras.index(camera)
    intrinsics, cam_to_ego = drive.rig[camera]
    columns = []
    for index in dict.fromkeys(shown):  # unique, in order
        token = dataset.samples[index]
        result, item = results[token], dataset.item_without_images(index)
        sample = dataset.nusc.get("sample", token)
        encoded = np.frombuffer(camera_bytes(dataset, sample, dataset.cameras[c]), np.uint8)
        rgb = cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1]
        predicted = answer_as_targets(result)
        image = draw_camera(rgb, intrinsics, cam_to_ego, predicted["boxes"], predicted["labels"].tolist())
        width = image.shape[1]
        t = item["meta"]["timestamp"] - drive.first_timestamp
        memory = "reset" if result.memory.reset else f"memory {result.memory.frames}"
        column = [
            _caption(image, f"t={t:.1f}s {memory}"),
            _caption(draw_bev(predicted, (BEV_HEIGHT, width)), f"answer ({len(predicted['labels'])} boxes)"),
            _caption(draw_bev(item["targets"], (BEV_HEIGHT, width)), "ground truth"),
        ]
        columns.append(np.concatenate(column, axis=0))
    strip = np.concatenate([np.pad(col, ((0, 0), (0, 2), (0, 0))) for col in columns], axis=1)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), strip)
    return out
