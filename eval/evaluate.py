"""The one evaluation of a model's answers: server results in, the paper's metrics out.

``evaluate_results(results, dataset)`` scores a mapping sample token -> ``FrameResult`` (what
``server/postprocess.py`` answers: detections with centres in the ego frame and their
forecasts, map elements, the plan), whether the answers came from a server
(``drivemamba replay``) or from a runtime in process (``drivemamba eval``):

- detection: mAP, NDS, the true-positive errors and per-class AP through nuscenes-devkit's
  DetectionEval (``metrics.detection_metrics``), on a nuScenes detection submission built
  from the answers (``detection_submission``: boxes moved to the global frame with the
  sample's ego pose, at most the devkit's 500 per sample);
- map: AP at 0.5 / 1.0 / 1.5 m Chamfer distance per class and their mean;
- motion: minADE, minFDE and miss rate of the vehicle detections scoring at least
  ``motion_score_threshold`` (the server's default answer threshold, so it scores what a
  user of the server sees), matched to vehicle ground truth within 1 m;
- planning: L2 and collision rate at 1, 2, 3 s on all samples and around scripted events,
  exactly as ``eval/baselines.py`` scores the baselines (``score_plans``), so the rows of the
  table are comparable.

The answers must cover whole scenes (the event windows count from a scene's start); the
devkit is given a custom split of exactly those scenes (``metrics.scene_split``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drivemamba.eval.baselines import load_samples, score_plans
from drivemamba.eval.metrics import MapElement, MotionSample, detection_metrics, map_ap, motion_metrics, scene_split

if TYPE_CHECKING:
    from drivemamba.core.schemas import Detection, FrameResult
    from drivemamba.data.dataset import DriveLogDataset

MAX_BOXES_PER_SAMPLE = 500  # nuscenes-devkit's detection_cvpr_2019 limit
MOTION_SCORE_THRESHOLD = 0.3  # the server's default score_threshold
MOVING_SPEED = 0.3  # m/s; the synthetic world's rule for its moving / stopped attributes
SUBMISSION_META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")


def attribute_name(label: str, speed: float) -> str:
    """The devkit attribute of a predicted box: moving or stopped by its speed (the synthetic
    world's rule), riders on cycles, none for static classes."""
    if label in VEHICLES:
        return "vehicle.moving" if speed > MOVING_SPEED else "vehicle.stopped"
    if label == "pedestrian":
        return "pedestrian.moving" if speed > MOVING_SPEED else "pedestrian.standing"
    if label in ("bicycle", "motorcycle"):
        return "cycle.with_rider"
    return ""


def submission_box(detection: Detection, sample_token: str, ego_to_global: np.ndarray) -> dict:
    """One answer's detection (ego frame) as a devkit result box (global frame)."""
    from pyquaternion import Quaternion

    rotation = np.asarray(ego_to_global, np.float64)[:3, :3]
    center = rotation @ np.asarray(detection.center, np.float64) + ego_to_global[:3, 3]
    c, s = math.cos(detection.yaw), math.sin(detection.yaw)
    box_rotation = rotation @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    velocity = (rotation @ np.array([*detection.velocity[:2], 0.0]))[:2]
    return {
        "sample_token": sample_token,
        "translation": center.tolist(),
        "size": [float(v) for v in detection.size],  # w, l, h: the devkit's order too
        "rotation": list(Quaternion(matrix=box_rotation, atol=1e-6).elements),  # w, x, y, z
        "velocity": velocity.tolist(),
        "detection_name": detection.label,
        "detection_score": float(detection.score),
        "attribute_name": attribute_name(detection.label, float(np.hypot(*detection.velocity[:2]))),
    }


def detection_submission(results: Mapping[str, FrameResult], dataset: DriveLogDataset) -> dict:
    """A nuScenes detection submission, ``{"meta": ..., "results": {token: [box, ...]}}``, of the
    answers, decoded as the paper's codebase decodes its queries (VAD's and DETR3D's NMS-free
    coder: the top-k over the flattened query x class scores). Every detection stands for a box
    of each class at that class's score (``class_scores``; an answer without them gives its
    label only), and a sample's best 500 (detection, class) pairs are submitted, the devkit's
    limit. Taking only each query's best class instead would leave a query that ranks "truck"
    second out of the truck ranking altogether."""
    boxes = {}
    for token, result in results.items():
        pose = dataset.ego_to_global(token)
        pairs = [
            (score, i, label)
            for i, d in enumerate(result.detections)
            for label, score in (d.class_scores or {d.label: d.score}).items()
        ]
        pairs.sort(key=lambda pair: (-pair[0], pair[1]))
        placed: dict[int, dict] = {}  # one pose transform per detection, shared by its classes
        boxes[token] = []
        for score, i, label in pairs[:MAX_BOXES_PER_SAMPLE]:
            if i not in placed:
                placed[i] = submission_box(result.detections[i], token, pose)
            speed = float(np.hypot(*result.detections[i].velocity[:2]))
            attribute = attribute_name(label, speed)
            boxes[token].append(
                placed[i] | {"detection_name": label, "detection_score": float(score), "attribute_name": attribute}
            )
    return {"meta": dict(SUBMISSION_META), "results": boxes}


def write_json(path: str | Path, value: dict, compact: bool = False) -> Path:
    """``value`` as JSON at ``path``: indented for a person, or ``compact`` for the large files
    (answers, submissions: a nano answer with every query holds ~40k numbers)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, separators=(",", ":")) if compact else json.dumps(value, indent=1))
    return path


def _evaluated_indices(results: Mapping[str, FrameResult], dataset: DriveLogDataset) -> tuple[list[int], list[str]]:
    """The dataset items of the answered scenes (each answered in full), and those scenes' names."""
    answered = set(results)
    unknown = answered - set(dataset.samples)
    if unknown:
        raise ValueError(f"{len(unknown)} answers are for samples outside the dataset, e.g. {sorted(unknown)[:3]}")
    indices, scenes = [], []
    for start, end in dataset.scene_ranges:
        tokens = dataset.samples[start:end]
        have = sum(t in answered for t in tokens)
        if have == 0:
            continue
        name = dataset.nusc.get("scene", dataset.nusc.get("sample", tokens[0])["scene_token"])["name"]
        if have < len(tokens):
            raise ValueError(f"scene {name}: answers for {have} of its {len(tokens)} samples; scenes are scored whole")
        indices.extend(range(start, end))
        scenes.append(name)
    return indices, scenes


def evaluate_results(
    results: Mapping[str, FrameResult],
    dataset: DriveLogDataset,
    motion_score_threshold: float = MOTION_SCORE_THRESHOLD,
) -> dict:
    """The metrics of the answers (see the module's docstring) over the scenes they cover."""
    from drivemamba.core.vocabulary import MAP_CLASSES

    indices, scenes = _evaluated_indices(results, dataset)
    if not indices:
        raise ValueError("no answers to evaluate")
    samples = load_samples(dataset, indices)
    tokens = [dataset.samples[i] for i in indices]
    answers = [results[t] for t in tokens]

    plans = np.stack([np.asarray(a.plan.trajectory, np.float64) for a in answers])
    planning, planning_events = score_plans({"model": plans}, samples)

    predicted_map = [[MapElement(e.label, np.asarray(e.points), e.score) for e in a.map] for a in answers]
    true_map = []
    for index in indices:
        targets = dataset.item_without_images(index)["targets"]
        labels = targets["map_labels"].tolist()
        true_map.append(
            [MapElement(MAP_CLASSES[c], p) for p, c in zip(targets["map_points"], labels, strict=True)]
        )

    motion = motion_metrics(
        [_motion_sample(a, s.motion, motion_score_threshold) for a, s in zip(answers, samples, strict=True)]
    )

    submission = detection_submission({t: results[t] for t in tokens}, dataset)
    with scene_split(dataset.nusc, scenes) as view:
        detection = detection_metrics(view, submission["results"], "evaluated")

    return {
        "scenes": scenes,
        "samples": len(indices),
        "event_samples": sum(s.in_event for s in samples),
        "detection": detection,
        "map": map_ap(predicted_map, true_map),
        "motion": motion | {"score_threshold": motion_score_threshold},
        "planning": planning["model"],
        "planning_events": planning_events.get("model", {}),
    }


def _motion_sample(answer: FrameResult, truth: MotionSample, score_threshold: float) -> MotionSample:
    """The answer's confident detections and their forecasts beside a sample's ground-truth futures."""
    kept = [d for d in answer.detections if d.score >= score_threshold]
    modes = [[f.trajectory for f in sorted(d.forecast, key=lambda f: f.mode)] for d in kept]
    return MotionSample(
        pred_centers=np.array([d.center[:2] for d in kept], np.float64).reshape(-1, 2),
        pred_labels=[d.label for d in kept],
        pred_modes=np.asarray(modes, np.float64) if kept else np.zeros((0, 1, truth.gt_futures.shape[1], 2)),
        gt_centers=truth.gt_centers,
        gt_labels=truth.gt_labels,
        gt_futures=truth.gt_futures,
        gt_valid=truth.gt_valid,
    )
