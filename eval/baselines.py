"""Two planning baselines that see no camera: constant velocity and an ego-status MLP.

This module owns the baselines of issue 8, trained and evaluated on a drive-log folder's
splits with the same dataset code and metrics as the model:

- ``constant velocity``: the ego keeps its current velocity (CAN bus velocity_x, velocity_y)
  for the 3 s horizon; the agents keep theirs for the motion metrics.
- ``AD-MLP`` (Zhai et al., "Rethinking the open-loop evaluation of end-to-end autonomous
  driving in nuScenes"): an MLP from the ego's status only (the past 2 s of its trajectory
  in the current frame, the CAN bus, the command) to the 6 future waypoints, trained with an
  L1 loss on ``synth_train`` and scored on ``synth_val``.

Both are blind to other road users, which is the point: on nuScenes AD-MLP wins open-loop L2,
while on a benchmark with events (a lead vehicle braking, a stopped car, a cut-in, a
pedestrian) they collide. ``python -m drivemamba.eval.baselines --root DIR`` prints the table.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from drivemamba.core.vocabulary import CAN_BUS_FIELDS, MOTION_STEPS, PLAN_STEP_S, PLAN_STEPS
from drivemamba.eval.metrics import (
    MotionSample,
    Obstacles,
    collision_rate,
    motion_metrics,
    planning_l2,
    trajectory_yaws,
)

if TYPE_CHECKING:
    from drivemamba.data.dataset import DriveLogDataset

PAST_STEPS = 4  # 2 s of history at 0.5 s
EVENT_WINDOW_S = (-0.5, 4.0)  # the keyframes from just before a scripted event to 4 s after it
VX, VY = CAN_BUS_FIELDS.index("velocity_x"), CAN_BUS_FIELDS.index("velocity_y")


@dataclass
class PlanningSample:
    """What the planning baselines and metrics need of one keyframe (ego frame)."""

    status: np.ndarray  # CAN bus [7]
    command: int
    past: np.ndarray  # [PAST_STEPS, 2] past ego positions, oldest first (zeros where missing)
    future: np.ndarray  # [6, 2]
    future_valid: np.ndarray  # [6]
    obstacles: Obstacles
    motion: MotionSample  # ground-truth boxes as predictions' centres, for the motion baseline
    in_event: bool = False  # within EVENT_WINDOW_S of a scripted event of its scene


def _obstacles(targets: dict) -> Obstacles:
    boxes = targets["boxes"]
    motion = targets["motion"][:, :PLAN_STEPS]
    valid = targets["motion_valid"][:, :PLAN_STEPS]
    centers = boxes[:, None, :2] + motion
    yaws = np.zeros(valid.shape)
    for m in range(len(boxes)):
        yaw0 = math.atan2(boxes[m, 6], boxes[m, 7])
        yaws[m] = trajectory_yaws(motion[m], initial_yaw=yaw0, min_step_m=0.5) if valid[m].all() else yaw0
    sizes = boxes[:, [3, 4]] if len(boxes) else np.zeros((0, 2))
    return Obstacles(centers=centers.reshape(-1, PLAN_STEPS, 2), yaws=yaws, sizes=sizes, valid=valid)


def load_samples(dataset: DriveLogDataset, indices: Sequence[int] | None = None) -> list[PlanningSample]:
    """One PlanningSample per keyframe of a DriveLogDataset (its images are not used), or per
    item of ``indices`` (whole scenes, in order: the event window counts from a scene's first)."""
    from drivemamba.core.vocabulary import DETECTION_CLASSES

    events_path = dataset.dataroot / dataset.version / "events.json"
    events = json.loads(events_path.read_text()) if events_path.exists() else {}
    scene_start: dict[str, float] = {}
    samples = []
    for index in range(len(dataset)) if indices is None else indices:
        item = dataset.item_without_images(index)
        frame, targets = item["frame"], item["targets"]
        meta = item["meta"]
        scene_start.setdefault(meta["scene_name"], meta["timestamp"])
        event = events.get(meta["scene_name"], {})
        in_event = bool(event.get("happened") and event.get("event_time_s") is not None) and (
            EVENT_WINDOW_S[0]
            <= meta["timestamp"] - scene_start[meta["scene_name"]] - event["event_time_s"]
            <= EVENT_WINDOW_S[1]
        )
        world_from_ego = frame["ego_to_global"].astype(np.float64)
        past = np.zeros((PAST_STEPS, 2))
        token = item["meta"]["sample_token"]
        for k in range(PAST_STEPS):
            earlier = dataset._neighbour(token, -(PAST_STEPS - k))
            if earlier is not None:
                past[k] = (np.linalg.inv(world_from_ego) @ dataset.ego_to_global(earlier)[:, 3])[:2]
        boxes = targets["boxes"]
        labels = [DETECTION_CLASSES[i] for i in targets["labels"].tolist()]
        futures = boxes[:, None, :2] + targets["motion"]
        t = np.arange(1, MOTION_STEPS + 1)[None, :, None] * PLAN_STEP_S
        constant_velocity = boxes[:, None, :2] + boxes[:, None, 8:10] * t
        samples.append(
            PlanningSample(
                status=frame["can_bus"].astype(np.float64),
                command=int(frame["command"]),
                past=past,
                future=targets["ego_future"].astype(np.float64),
                future_valid=targets["ego_future_valid"],
                obstacles=_obstacles(targets),
                motion=MotionSample(
                    pred_centers=boxes[:, :2],
                    pred_labels=labels,
                    pred_modes=constant_velocity[:, None],
                    gt_centers=boxes[:, :2],
                    gt_labels=labels,
                    gt_futures=futures,
                    gt_valid=targets["motion_valid"],
                ),
                in_event=in_event,
            )
        )
    return samples


def constant_velocity_plan(samples: Sequence[PlanningSample]) -> np.ndarray:
    """[N, 6, 2]: the current ego-frame velocity held for 3 s."""
    t = np.arange(1, PLAN_STEPS + 1)[:, None] * PLAN_STEP_S
    return np.stack([s.status[[VX, VY]][None] * t for s in samples])


def _features(samples: Sequence[PlanningSample]) -> np.ndarray:
    rows = []
    for s in samples:
        command = np.eye(3)[s.command]
        rows.append(np.concatenate([s.past.ravel(), s.status, command]))
    return np.asarray(rows, np.float32)


def train_ad_mlp(
    samples: Sequence[PlanningSample], epochs: int = 300, seed: int = 0, hidden: int = 256, batch_size: int = 64
) -> Callable[[Sequence[PlanningSample]], np.ndarray]:
    """Fit AD-MLP (ego status -> 6 waypoints, L1 on the valid ones); returns a predict function.

    Trains on one thread: a net this small runs several times faster there than on torch's
    intra-op pool, which only adds synchronisation (and thrashes when the machine is busy)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _fit_ad_mlp(samples, epochs, seed, hidden, batch_size)
    finally:
        torch.set_num_threads(threads)


def _fit_ad_mlp(samples: Sequence[PlanningSample], epochs: int, seed: int, hidden: int, batch_size: int):
    import torch
    from torch import nn

    torch.manual_seed(seed)
    x = torch.tensor(_features(samples))
    y = torch.tensor(np.stack([s.future for s in samples]), dtype=torch.float32).reshape(len(samples), -1)
    mask = torch.tensor(np.stack([np.repeat(s.future_valid, 2) for s in samples]), dtype=torch.float32)
    mean, std = x.mean(0), x.std(0).clamp_min(1e-3)
    # The one-hot command (_features' last 3 columns) goes in as it is: standardised, a command
    # absent from a small training set (std 0, clamped to 1e-3) would reach the net at z = 1000.
    mean[-3:], std[-3:] = 0.0, 1.0
    model = nn.Sequential(nn.Linear(x.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                          nn.Linear(hidden, PLAN_STEPS * 2))  # fmt: skip
    optimiser = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, epochs)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        for batch in torch.randperm(len(x), generator=generator).split(batch_size):
            loss = ((model((x[batch] - mean) / std) - y[batch]).abs() * mask[batch]).sum() / mask[batch].sum()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        schedule.step()
    model.eval()

    def predict(test: Sequence[PlanningSample]) -> np.ndarray:
        with torch.no_grad():
            out = model((torch.tensor(_features(test)) - mean) / std)
        return out.numpy().reshape(len(test), PLAN_STEPS, 2).astype(np.float64)

    return predict


def score_plan(plan: np.ndarray, samples: Sequence[PlanningSample]) -> dict[str, float]:
    gt = np.stack([s.future for s in samples])
    mask = np.stack([s.future_valid for s in samples])
    return planning_l2(plan, gt, mask) | collision_rate(plan, gt, [s.obstacles for s in samples], mask)


def score_plans(plans: dict[str, np.ndarray], samples: Sequence[PlanningSample]) -> tuple[dict, dict]:
    """Each method's plans [N, 6, 2] scored on all samples, and on those around events (empty
    when there are none): the two halves of the planning table."""
    table = {name: score_plan(plan, samples) for name, plan in plans.items()}
    event_rows = [i for i, s in enumerate(samples) if s.in_event]
    events = {
        name: score_plan(plan[event_rows], [samples[i] for i in event_rows]) for name, plan in plans.items()
    } if event_rows else {}  # fmt: skip
    return table, events


def baseline_table(
    root: str,
    version: str | None = None,
    epochs: int = 300,
    seed: int = 0,
    split: str = "synth_val",
    train_root: str | None = None,
) -> dict[str, dict]:
    """Train on synth_train of ``train_root`` (default: ``root`` itself), score on ``root``'s
    ``split`` (synth_val): the expert (the ground truth itself), constant velocity and AD-MLP;
    plus the constant-velocity motion baseline. ValueError if there is nothing to train on."""
    from pathlib import Path

    from drivemamba.data.dataset import DriveLogDataset
    from drivemamba.data.nuscenes_format import VERSION

    train_root = train_root or root
    train_set = DriveLogDataset(train_root, version=version or VERSION, split="synth_train")
    # One folder: its tables are loaded once. Another: the evaluated folder's own tables.
    shared = train_set.nusc if Path(train_root).resolve() == Path(root).resolve() else None
    val_set = DriveLogDataset(root, version=version or VERSION, split=split, nusc=shared)
    train, val = load_samples(train_set), load_samples(val_set)
    if not train:
        raise ValueError(f"{train_root} has no synth_train samples to train AD-MLP on")
    gt = np.stack([s.future for s in val])
    predict = train_ad_mlp(train, epochs=epochs, seed=seed)
    plans = {"expert (GT)": gt, "constant velocity": constant_velocity_plan(val), "AD-MLP": predict(val)}
    table, events = score_plans(plans, val)
    motion = motion_metrics([s.motion for s in val])
    return {
        "planning": table,
        "planning_events": events,
        "motion_constant_velocity": motion,
        "train_data": str(train_root),
        "train_samples": len(train),
        "val_samples": len(val),
        "event_samples": sum(s.in_event for s in val),
    }


def format_table(result: dict) -> str:
    columns = ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "col_1s", "col_2s", "col_3s", "col_avg")
    lines = [f"{'method':<20}" + "".join(f"{c:>9}" for c in columns)]
    for title, key in (("all evaluation samples", "planning"), ("samples around scripted events", "planning_events")):
        if not result.get(key):
            continue
        lines.append(f"-- {title}")
        for name, scores in result[key].items():
            cells = [f"{scores[c]:9.3f}" if c.startswith("L2") else f"{100 * scores[c]:8.2f}%" for c in columns]
            lines.append(f"{name:<20}" + "".join(cells))
    m = result["motion_constant_velocity"]
    lines.append(f"motion, constant velocity on GT boxes: minADE {m['minADE']:.3f} m, minFDE {m['minFDE']:.3f} m, "
                 f"MR {100 * m['MR']:.1f}% over {m['num_matched']} vehicles")  # fmt: skip
    lines.append(
        f"({result['train_samples']} training samples, {result['val_samples']} evaluation samples, "
        f"{result['event_samples']} of them around events)"
    )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivemamba.eval.baselines", description=__doc__.split("\n")[0])
    parser.add_argument("--root", required=True, help="a generated drive-log folder (with synth_train / synth_val)")
    parser.add_argument("--version", default=None)
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(format_table(baseline_table(args.root, args.version, args.epochs, args.seed)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
