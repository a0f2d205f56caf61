"""The paper's open-loop metrics, as building blocks of ``drivemamba eval``.

This module owns the maths of the scores, on plain arrays (no model, no data loading):

- Planning: L2 at 1, 2, 3 s and their average, and the collision rate at 1, 2, 3 s, in the
  VAD / ST-P3 convention: the value "at t" is the mean over the waypoints up to t (6 waypoints
  at 0.5 s, so steps 1-2, 1-4, 1-6). Collisions are box overlaps between the ego's box at
  each planned waypoint, its heading estimated from the trajectory (the paper's appendix),
  and the obstacles' boxes at the same time; a step where the ground-truth ego box itself
  overlaps an obstacle does not count (ST-P3 drops those).
- Map: AP per class at Chamfer-distance thresholds 0.5, 1.0, 1.5 m and their mean, in the
  MapTR / VAD convention (polylines resampled to the same number of points, symmetric mean
  Chamfer distance, predictions matched by score to the nearest ground truth, area AP).
- Motion: minADE, minFDE and miss rate (minFDE > 2 m) over the vehicle-class detections
  matched to vehicle ground truth within 1 m (Hungarian matching, scipy).
- Detection: mAP and NDS from nuscenes-devkit's ``DetectionEval`` (not re-implemented), with
  the evaluated classes limited to those that the split's ground truth holds.

Coordinates are the ego frame of the sample (x forward, y left, metres); trajectories are
absolute positions in that frame, not per-step offsets.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drivemamba.core.geometry import resample_polyline
from drivemamba.core.vocabulary import EGO_SIZE_WLH, MAP_CLASSES, PLAN_STEP_S, VEHICLE_CLASSES
from drivemamba.data.nuscenes_format import split_sample_tokens

if TYPE_CHECKING:
    from nuscenes.eval.detection.data_classes import DetectionConfig
    from nuscenes.nuscenes import NuScenes

PLAN_HORIZONS_S = (1.0, 2.0, 3.0)
MAP_THRESHOLDS_M = (0.5, 1.0, 1.5)
MOTION_MATCH_M = 1.0
MOTION_MISS_M = 2.0


# --- planning ---------------------------------------------------------------------------------------


def _horizon_steps(horizon_s: float) -> int:
    return round(horizon_s / PLAN_STEP_S)


def planning_l2(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """L2 error of planned trajectories [N, T, 2] against the ground truth [N, T, 2].

    ``mask`` [N, T] marks the valid ground-truth steps (all by default); invalid steps are left
    out of the means. Returns ``L2_1s``, ``L2_2s``, ``L2_3s`` (mean over the steps up to that
    time) and ``L2_avg`` (their mean).
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    mask = np.ones(gt.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    error = np.linalg.norm(pred[..., :2] - gt[..., :2], axis=-1)
    out = {}
    for horizon in PLAN_HORIZONS_S:
        steps = _horizon_steps(horizon)
        valid = mask[:, :steps]
        out[f"L2_{horizon:.0f}s"] = float(error[:, :steps][valid].mean()) if valid.any() else math.nan
    out["L2_avg"] = float(np.mean([out[f"L2_{h:.0f}s"] for h in PLAN_HORIZONS_S]))
    return out


def trajectory_yaws(trajectory: np.ndarray, initial_yaw: float = 0.0, min_step_m: float = 0.05) -> np.ndarray:
    """Heading at each waypoint of a trajectory [T, 2] starting at the origin: the direction
    of the step into it; a step shorter than ``min_step_m`` keeps the previous heading."""
    points = np.concatenate([np.zeros((1, 2)), np.asarray(trajectory, np.float64)[:, :2]])
    yaws = np.empty(len(points) - 1)
    yaw = initial_yaw
    for t in range(len(yaws)):
        step = points[t + 1] - points[t]
        if np.hypot(*step) >= min_step_m:
            yaw = math.atan2(step[1], step[0])
        yaws[t] = yaw
    return yaws


@dataclass
class Obstacles:
    """The other road users of one sample over the planning horizon, in its ego frame:
    centres [M, T, 2], yaws [M, T], sizes [M, 2] as (width, length), validity [M, T]."""

    centers: np.ndarray
    yaws: np.ndarray
    sizes: np.ndarray
    valid: np.ndarray

    @classmethod
    def empty(cls, steps: int) -> Obstacles:
        return cls(np.zeros((0, steps, 2)), np.zeros((0, steps)), np.zeros((0, 2)), np.zeros((0, steps), bool))


def _box_polygon(center: np.ndarray, yaw: float, width: float, length: float):
    from shapely.geometry import Polygon

    c, s = math.cos(yaw), math.sin(yaw)
    half = np.array([[length, width], [length, -width], [-length, -width], [-length, width]]) / 2
    corners = half @ np.array([[c, s], [-s, c]]) + center
    return Polygon(corners)


def _collisions(trajectory: np.ndarray, obstacles: Obstacles, ego_size_wl: tuple[float, float]) -> np.ndarray:
    """Per step [T], whether the ego box at the waypoint overlaps an obstacle's box."""
    yaws = trajectory_yaws(trajectory)
    hits = np.zeros(len(trajectory), bool)
    for t in range(len(trajectory)):
        ego = _box_polygon(trajectory[t], yaws[t], *ego_size_wl)
        for m in np.flatnonzero(obstacles.valid[:, t]):
            w, length = obstacles.sizes[m]
            if ego.intersects(_box_polygon(obstacles.centers[m, t], obstacles.yaws[m, t], w, length)):
                hits[t] = True
                break
    return hits


def collision_rate(
    pred: np.ndarray,
    gt: np.ndarray,
    obstacles: Sequence[Obstacles],
    mask: np.ndarray | None = None,
    ego_size_wl: tuple[float, float] = EGO_SIZE_WLH[:2],
) -> dict[str, float]:
    """Collision rate of planned trajectories [N, T, 2] against each sample's obstacles.

    A step collides when the planned ego box overlaps an obstacle box at that step and the
    ground-truth ego box does not; ``col_1s`` ... ``col_3s`` are the fractions of colliding
    steps among the valid steps up to that time, ``col_avg`` their mean (fractions, not %).
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    mask = np.ones(gt.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    colliding = np.zeros(gt.shape[:2], bool)
    for n in range(len(pred)):
        planned = _collisions(pred[n], obstacles[n], ego_size_wl)
        expert = _collisions(gt[n], obstacles[n], ego_size_wl)
        colliding[n] = planned & ~expert
    out = {}
    for horizon in PLAN_HORIZONS_S:
        steps = _horizon_steps(horizon)
        valid = mask[:, :steps]
        out[f"col_{horizon:.0f}s"] = float(colliding[:, :steps][valid].mean()) if valid.any() else math.nan
    out["col_avg"] = float(np.mean([out[f"col_{h:.0f}s"] for h in PLAN_HORIZONS_S]))
    return out


# --- map --------------------------------------------------------------------------------------------


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance of two point sets: the mean of the two directions' mean
    nearest-point distances (MapTR's)."""
    from scipy.spatial.distance import cdist

    d = cdist(np.asarray(a, np.float64), np.asarray(b, np.float64))
    return float((d.min(axis=1).mean() + d.min(axis=0).mean()) / 2)


def average_precision(scores: np.ndarray, true_positive: np.ndarray, num_gt: int) -> float:
    """Area under the precision-recall curve with the monotone precision envelope (VOC
    "area" mode, as MapTR's ``average_precision(mode='area')``)."""
    if num_gt == 0:
        return math.nan
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    tp = np.asarray(true_positive, bool)[order]
    tp_cum, fp_cum = np.cumsum(tp), np.cumsum(~tp)
    recall = tp_cum / num_gt
    precision = tp_cum / np.maximum(tp_cum + fp_cum, np.finfo(np.float64).eps)
    recall = np.concatenate([[0.0], recall, [1.0]])
    precision = np.concatenate([[0.0], precision, [0.0]])
    for i in range(len(precision) - 2, -1, -1):
        precision[i] = max(precision[i], precision[i + 1])
    changes = np.flatnonzero(recall[1:] != recall[:-1])
    return float(np.sum((recall[changes + 1] - recall[changes]) * precision[changes + 1]))


@dataclass
class MapElement:
    """A map polyline: class label, points [N, 2], and a score (1 for ground truth)."""

    label: str
    points: np.ndarray
    score: float = 1.0


def _match_map(preds: list[MapElement], gts: list[MapElement], threshold: float) -> np.ndarray:
    """MapTR's matching within one sample and class: by descending score, a prediction is a
    true positive when its nearest ground truth is within ``threshold`` and not yet taken."""
    tp = np.zeros(len(preds), bool)
    if not preds or not gts:
        return tp
    gt_points = [resample_polyline(g.points) for g in gts]
    distances = np.array([[chamfer_distance(resample_polyline(p.points), g) for g in gt_points] for p in preds])
    taken = np.zeros(len(gts), bool)
    for i in np.argsort([-p.score for p in preds], kind="stable"):
        j = int(np.argmin(distances[i]))
        if distances[i, j] < threshold and not taken[j]:
            taken[j] = tp[i] = True
    return tp


def map_ap(
    predictions: Sequence[Sequence[MapElement]],
    ground_truth: Sequence[Sequence[MapElement]],
    classes: Sequence[str] = MAP_CLASSES,
    thresholds: Sequence[float] = MAP_THRESHOLDS_M,
) -> dict[str, float]:
    """Map AP per class (mean over the thresholds), per class and threshold, and ``mAP`` (the
    mean over the classes that have ground truth), over a list of samples."""
    out: dict[str, float] = {}
    class_aps = []
    for label in classes:
        per_threshold = []
        for threshold in thresholds:
            scores, tps, num_gt = [], [], 0
            for preds, gts in zip(predictions, ground_truth, strict=True):
                p = [e for e in preds if e.label == label]
                g = [e for e in gts if e.label == label]
                num_gt += len(g)
                scores.extend(e.score for e in p)
                tps.extend(_match_map(p, g, threshold))
            ap = average_precision(np.array(scores), np.array(tps, bool), num_gt)
            out[f"AP_{label}@{threshold}"] = ap
            per_threshold.append(ap)
        out[f"AP_{label}"] = float(np.mean(per_threshold))
        if not math.isnan(out[f"AP_{label}"]):
            class_aps.append(out[f"AP_{label}"])
    out["mAP"] = float(np.mean(class_aps)) if class_aps else math.nan
    return out


# --- motion -----------------------------------------------------------------------------------------


@dataclass
class MotionSample:
    """One sample's agents for the motion metrics.

    Predictions: centres [P, 2], labels [P], modes [P, K, T, 2] (absolute positions).
    Ground truth: centres [G, 2], labels [G], futures [G, T, 2], validity [G, T].
    """

    pred_centers: np.ndarray
    pred_labels: Sequence[str]
    pred_modes: np.ndarray
    gt_centers: np.ndarray
    gt_labels: Sequence[str]
    gt_futures: np.ndarray
    gt_valid: np.ndarray


def match_by_distance(pred: np.ndarray, gt: np.ndarray, threshold: float) -> list[tuple[int, int]]:
    """One-to-one matches (pred index, gt index) minimising the summed centre distance, each
    closer than ``threshold`` (scipy's linear_sum_assignment)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    if len(pred) == 0 or len(gt) == 0:
        return []
    d = cdist(np.asarray(pred, np.float64), np.asarray(gt, np.float64))
    rows, cols = linear_sum_assignment(np.where(d < threshold, d, 1e6))
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if d[r, c] < threshold]


def motion_metrics(
    samples: Sequence[MotionSample],
    match_threshold: float = MOTION_MATCH_M,
    miss_threshold: float = MOTION_MISS_M,
    classes: Sequence[str] = VEHICLE_CLASSES,
) -> dict[str, float]:
    """minADE, minFDE and miss rate over the matched vehicle-class true positives.

    ADE is the mean displacement over the ground truth's valid steps, FDE the displacement
    at its last valid step; both are minimised over the modes; a miss is minFDE above
    ``miss_threshold``. Returns the three and ``num_matched``.
    """
    ades, fdes = [], []
    for sample in samples:
        pred_idx = [i for i, label in enumerate(sample.pred_labels) if label in classes]
        gt_idx = [j for j, label in enumerate(sample.gt_labels) if label in classes and sample.gt_valid[j].any()]
        pred_centers = np.asarray(sample.pred_centers, np.float64).reshape(-1, 2)[pred_idx]
        gt_centers = np.asarray(sample.gt_centers, np.float64).reshape(-1, 2)[gt_idx]
        for p, g in match_by_distance(pred_centers, gt_centers, match_threshold):
            i, j = pred_idx[p], gt_idx[g]
            valid = np.asarray(sample.gt_valid[j], bool)
            last = int(np.flatnonzero(valid)[-1])
            error = np.linalg.norm(np.asarray(sample.pred_modes[i])[:, : len(valid)] - sample.gt_futures[j], axis=-1)
            ades.append(float(error[:, valid].mean(axis=1).min()))
            fdes.append(float(error[:, last].min()))
    if not ades:
        return {"minADE": math.nan, "minFDE": math.nan, "MR": math.nan, "num_matched": 0}
    fdes_array = np.array(fdes)
    return {
        "minADE": float(np.mean(ades)),
        "minFDE": float(fdes_array.mean()),
        "MR": float((fdes_array > miss_threshold).mean()),
        "num_matched": len(ades),
    }


# --- detection (nuscenes-devkit) -------------------------------------------------------------------


def detection_config(classes: Sequence[str] | None = None) -> DetectionConfig:
    """The devkit's ``detection_cvpr_2019`` config; with ``classes``, one whose summary
    (mAP, NDS, mean errors) covers only those classes. (DetectionConfig insists on all ten
    at construction; its summaries then loop over ``class_names``, which is what is
    narrowed here.)"""
    from nuscenes.eval.detection.config import config_factory

    config = config_factory("detection_cvpr_2019")
    if classes is not None:
        unknown = set(classes) - set(config.class_names)
        if unknown:
            raise ValueError(f"not nuScenes detection classes: {sorted(unknown)}")
        config.class_names = [c for c in config.class_names if c in classes]
    return config


@contextlib.contextmanager
def scene_split(nusc: NuScenes, scene_names: Sequence[str], name: str = "evaluated") -> Iterator[NuScenes]:
    """A view of ``nusc`` with one custom split more, ``name``, of ``scene_names`` (say, the
    scenes a replay streamed). The devkit reads custom splits from
    ``<dataroot>/<version>/splits.json``; the view shares the loaded tables and points its
    dataroot at a temporary folder holding just that file, so the data folder stays untouched."""
    view = copy.copy(nusc)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / nusc.version).mkdir()
        (Path(tmp) / nusc.version / "splits.json").write_text(json.dumps({name: list(scene_names)}))
        view.dataroot = tmp
        yield view


def ground_truth_results(nusc: NuScenes, split: str) -> dict[str, list[dict]]:
    """The split's ground-truth boxes that the evaluation keeps (within the class ranges,
    with at least one lidar/radar point), as devkit detection results with score 1."""
    from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes, load_gt_of_sample_tokens
    from nuscenes.eval.detection.data_classes import DetectionBox

    tokens = split_sample_tokens(nusc, split)
    gt = add_center_dist(nusc, load_gt_of_sample_tokens(nusc, tokens, DetectionBox))
    gt = filter_eval_boxes(nusc, gt, detection_config().class_range)
    return {
        token: [
            {
                "sample_token": token,
                "translation": [float(v) for v in box.translation],
                "size": [float(v) for v in box.size],
                "rotation": [float(v) for v in box.rotation],
                "velocity": [float(v) for v in box.velocity],
                "detection_name": box.detection_name,
                "detection_score": 1.0,
                "attribute_name": box.attribute_name,
            }
            for box in gt[token]
        ]
        for token in tokens
    }


def detection_metrics(
    nusc: NuScenes,
    results: dict[str, list[dict]],
    split: str,
    classes: Sequence[str] | None = None,
    output_dir: str | Path | None = None,
) -> dict:
    """mAP, NDS and the true-positive errors of devkit-format ``results`` (sample token ->
    boxes) on ``split``, through nuscenes-devkit's DetectionEval.

    The devkit scores a class without ground truth as AP 0, and the synthetic world has no
    trailers, motorcycles, ...: the summary covers ``classes``, by default the classes that
    the split's evaluated ground truth holds (its per-class APs are all returned). The
    summary itself is the devkit's DetectionMetrics (mean_ap, nd_score) over those classes.
    """
    from nuscenes.eval.detection.constants import TP_METRICS
    from nuscenes.eval.detection.data_classes import DetectionMetrics
    from nuscenes.eval.detection.evaluate import DetectionEval

    with tempfile.TemporaryDirectory() as tmp:
        result_path = Path(tmp) / "results.json"
        meta = {
            "use_camera": True,
            "use_lidar": False,
            "use_radar": False,
            "use_map": False,
            "use_external": False,
        }
        result_path.write_text(json.dumps({"meta": meta, "results": results}))
        evaluator = DetectionEval(
            nusc, detection_config(), str(result_path), split, str(output_dir or tmp), verbose=False
        )
        full, _ = evaluator.evaluate()
    if classes is None:
        present = {box.detection_name for box in evaluator.gt_boxes.all}
        classes = [c for c in full.cfg.class_names if c in present]
    summary = DetectionMetrics(detection_config(classes))
    for name in classes:
        for distance in full.cfg.dist_ths:
            summary.add_label_ap(name, distance, full.get_label_ap(name, distance))
        for metric in TP_METRICS:
            summary.add_label_tp(name, metric, full.get_label_tp(name, metric))
    return {
        "mAP": summary.mean_ap,
        "NDS": summary.nd_score,
        "per_class_AP": {k: float(v) for k, v in full.mean_dist_aps.items()},
        "tp_errors": summary.tp_errors,
        "classes": list(classes),
    }
