"""From one stream's raw outputs to the result JSON's detections, map and plan.

Scores: detections and map elements take the highest sigmoid class score and its class;
those at or above ``score_threshold`` are kept, best first, at most ``top_k`` of each. A
detection also carries every class's score (``class_scores``): a query that is unsure between
"truck" and "car" says so, and a nuScenes submission ranks it under both (``drivemamba.eval``). A
detection's forecast lists its motion modes by softmax probability, each trajectory moved from
box-relative offsets into the ego frame. Numbers are rounded to ``DIGITS`` decimals (a tenth of
a millimetre for positions), which keeps the JSON small.
"""

from __future__ import annotations

import numpy as np

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.vocabulary import COMMANDS, PLAN_STEP_S

Arrays = dict[str, np.ndarray]
DIGITS = 5


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x.astype(np.float64)))


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x.astype(np.float64) - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def _round(x: np.ndarray) -> list:
    return np.round(x.astype(np.float64), DIGITS).tolist()


def _ranked(scores: np.ndarray, score_threshold: float, top_k: int) -> np.ndarray:
    """Indices of the rows whose best score passes, best first, at most top_k."""
    best = scores.max(axis=-1)
    keep = np.flatnonzero(best >= score_threshold)
    return keep[np.argsort(-best[keep], kind="stable")][:top_k]


def detections(outputs: Arrays, cfg: DriveMambaConfig, score_threshold: float, top_k: int) -> list[dict]:
    scores = _sigmoid(outputs["agent_logits"])
    probabilities = _softmax(outputs["motion_logits"])
    boxes = outputs["boxes"]
    result = []
    for q in _ranked(scores, score_threshold, top_k):
        box = boxes[q]
        modes = np.argsort(-probabilities[q], kind="stable")
        trajectories = outputs["motion"][q] + box[None, None, :2]  # [modes, steps, 2] in the ego frame
        label = int(scores[q].argmax())
        result.append(
            {
                "query": int(q),
                "label": cfg.detection_classes[label],
                "score": round(float(scores[q, label]), DIGITS),
                "class_scores": dict(zip(cfg.detection_classes, _round(scores[q]), strict=True)),
                "center": _round(box[0:3]),
                "size": _round(box[3:6]),
                "yaw": round(float(np.arctan2(box[6], box[7])), DIGITS),
                "velocity": _round(box[8:10]),
                "forecast": [
                    {
                        "mode": int(m),
                        "probability": round(float(probabilities[q, m]), DIGITS),
                        "trajectory": _round(trajectories[m]),
                    }
                    for m in modes
                ],
            }
        )
    return result


def map_elements(outputs: Arrays, cfg: DriveMambaConfig, score_threshold: float, top_k: int) -> list[dict]:
    scores = _sigmoid(outputs["map_logits"])
    result = []
    for q in _ranked(scores, score_threshold, top_k):
        label = int(scores[q].argmax())
        result.append(
            {
                "query": int(q),
                "label": cfg.map_classes[label],
                "score": round(float(scores[q, label]), DIGITS),
                "points": _round(outputs["map_points"][q]),
            }
        )
    return result


def plan(outputs: Arrays, command: int) -> dict:
    return {"command": COMMANDS[command], "trajectory": _round(outputs["plan_commanded"]), "step_s": PLAN_STEP_S}


def result_body(
    outputs: Arrays, cfg: DriveMambaConfig, command: int, score_threshold: float, top_k: int
) -> dict[str, list | dict]:
    """The detections, map and plan of one stream's outputs (no batch axis)."""
    return {
        "detections": detections(outputs, cfg, score_threshold, top_k),
        "map": map_elements(outputs, cfg, score_threshold, top_k),
        "plan": plan(outputs, command),
    }
