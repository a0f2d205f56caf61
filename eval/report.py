"""The evaluation's report, without a model: split names, latency summaries and the table.

``drivemamba eval`` (``eval/offline.py``, which runs a model in process) and ``drivemamba
replay`` (``clients/replay.py``, which asks a server) both write and print reports made here, so
the replay tool needs no torch.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

TIMING_STAGES = ("decode", "queue", "inference", "postprocess", "total")


def latency_summary(samples_ms: Sequence[float]) -> dict[str, float]:
    """Mean, p50, p90, p99 and max of per-frame latencies (ms)."""
    values = np.asarray(samples_ms, np.float64)
    if not len(values):
        return {"frames": 0}
    percentiles = np.percentile(values, [50, 90, 99])
    return {
        "frames": len(values),
        "mean": float(values.mean()),
        "p50": float(percentiles[0]),
        "p90": float(percentiles[1]),
        "p99": float(percentiles[2]),
        "max": float(values.max()),
    }


SPLIT_ALIASES = {"test": "synth_val"}  # nuScenes' own test split has no annotations to score


def resolve_split(split: str | None) -> str | None:
    """The folder's split for a name: ``test`` means the generator's held-out ``synth_val``;
    other names (``synth_train``, nuScenes' ``val``, ``mini_val``, ...) pass unchanged."""
    return SPLIT_ALIASES.get(split, split) if split is not None else None


PLANNING_COLUMNS = ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "col_1s", "col_2s", "col_3s", "col_avg")
MODEL_COLUMNS = ("det_mAP", "NDS", "map_mAP", "minADE", "minFDE", "MR", "ms/frame")


def _cells(values: dict[str, float | None], columns: Sequence[str]) -> str:
    out = []
    for column in columns:
        value = values.get(column)
        if value is None:
            out.append(f"{'-':>9}")
        elif column.startswith("col") or column == "MR":
            out.append(f"{100 * value:8.2f}%")
        elif column == "ms/frame":
            out.append(f"{value:9.1f}")
        else:  # a diverged baseline's metres stay in their column
            out.append(f"{value:9.3f}" if abs(value) < 1e4 else f"{value:9.2e}")
    return "".join(out)


def format_report(report: dict) -> str:
    """One table: planning on all samples (with the model's detection, map, motion and latency
    per frame) and around events, the model's row beside the baselines'."""
    metrics, name = report["metrics"], report["model"]["name"]
    baselines = report.get("baselines") or {}
    model = {
        "det_mAP": metrics["detection"]["mAP"],
        "NDS": metrics["detection"]["NDS"],
        "map_mAP": metrics["map"]["mAP"],
        "minADE": metrics["motion"]["minADE"],
        "minFDE": metrics["motion"]["minFDE"],
        "MR": metrics["motion"]["MR"],
        "ms/frame": report["latency_ms"]["total"].get("mean"),
    }
    width = max([20, len(name) + 2, *(len(n) + 2 for n in baselines.get("planning", {}))])
    lines = [f"{'method':<{width}}" + "".join(f"{c:>9}" for c in PLANNING_COLUMNS + MODEL_COLUMNS)]
    lines.append(f"-- all evaluation samples ({metrics['samples']})")
    for method, scores in baselines.get("planning", {}).items():
        extra = {}
        if method == "constant velocity" and baselines.get("motion_constant_velocity"):
            cv = baselines["motion_constant_velocity"]
            extra = {"minADE": cv["minADE"], "minFDE": cv["minFDE"], "MR": cv["MR"]}
        lines.append(f"{method:<{width}}" + _cells(scores | extra, PLANNING_COLUMNS + MODEL_COLUMNS))
    lines.append(f"{name:<{width}}" + _cells(metrics["planning"] | model, PLANNING_COLUMNS + MODEL_COLUMNS))
    if metrics["planning_events"]:
        lines.append(f"-- samples around scripted events ({metrics['event_samples']})")
        for method, scores in baselines.get("planning_events", {}).items():
            lines.append(f"{method:<{width}}" + _cells(scores, PLANNING_COLUMNS))
        lines.append(f"{name:<{width}}" + _cells(metrics["planning_events"], PLANNING_COLUMNS))
    d = metrics["detection"]
    lines.append(
        f"detection: nuscenes-devkit over the classes in the ground truth ({', '.join(d['classes'])}); motion: "
        f"detections scoring >= {metrics['motion']['score_threshold']} matched to vehicles within 1 m "
        f"({metrics['motion']['num_matched']} matched)"
        + ("; constant velocity's motion is on ground-truth boxes" if baselines else "")
    )
    total = report["latency_ms"]["total"]
    if total.get("frames"):
        where = report.get("latency_note", f"{report['model']['runtime']}, batch 1, in process")
        lines.append(
            f"latency per frame ({where}): p50 {total['p50']:.1f} ms, "
            f"p90 {total['p90']:.1f}, max {total['max']:.1f}, inference mean "
            f"{report['latency_ms']['inference']['mean']:.1f} over {total['frames']} frames"
        )
    if baselines:
        where = f" of {baselines['train_data']}" if baselines.get("train_data") else ""
        lines.append(f"(baselines trained on {baselines['train_samples']} synth_train samples{where})")
    return "\n".join(lines)
