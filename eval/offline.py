"""Offline prediction: drives streamed through a ``Runtime`` in process, exactly as the server runs them.

``predict(runtime, drives)`` runs the server's own data plane (``server.dataplane.DataPlane``
around the given runtime, batch 1, no HTTP): each scene registers as a stream (its memory
starts empty), each frame's encoded images go through the server's decoder, its time step and
any reset come from the server's stream table, and its answer is the server's result JSON
(``server.postprocess``), parsed as a ``FrameResult``. So an offline evaluation scores what a
server would have answered for the same bytes, and ``drivemamba replay`` against a server with
the same weights gives the same metrics.

Answers keep everything the metrics can rank: score threshold 0 and, per frame, up to the
devkit's 500 boxes (``ANSWER_TOP_K``; a model with fewer queries returns all of them).
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from drivemamba.core.schemas import FrameResult
from drivemamba.data.drives import Drive
from drivemamba.eval.report import TIMING_STAGES, latency_summary, resolve_split

if TYPE_CHECKING:
    from drivemamba.core.schemas import RigRequest
    from drivemamba.export.runtime import Runtime

ANSWER_TOP_K = 500  # nuscenes-devkit's max_boxes_per_sample


@dataclass
class Predictions:
    """Answers by sample token, and per-frame latencies (ms) by stage."""

    results: dict[str, FrameResult] = field(default_factory=dict)
    timing_ms: dict[str, list[float]] = field(default_factory=lambda: {stage: [] for stage in TIMING_STAGES})

    def add(self, sample_token: str, result: FrameResult) -> None:
        self.results[sample_token] = result
        for stage in TIMING_STAGES:
            self.timing_ms[stage].append(getattr(result.timing_ms, stage))


def rig_request(drive: Drive) -> RigRequest:
    """A drive's rig as the server's registration body."""
    from drivemamba.core.schemas import RigRequest

    cameras = {name: {"intrinsics": k.tolist(), "cam_to_ego": t.tolist()} for name, (k, t) in drive.rig.items()}
    return RigRequest.model_validate({"cameras": cameras})


def predict(
    runtime: Runtime, drives: Sequence[Drive], top_k: int = ANSWER_TOP_K, progress: bool = True, warmup_frames: int = 1
) -> Predictions:
    """Every frame of ``drives`` through ``runtime`` in the server's data plane, scene after scene."""
    from tqdm import tqdm

    from drivemamba.core.schemas import FrameMeta
    from drivemamba.engine.dataplane import DataPlane, Options
    from drivemamba.engine.settings import EngineSettings

    # One frame at a time: latency per frame is the model's, not a batch's; the stream limits
    # (time gap, pose jump) are the server's defaults, so resets happen where a server's would.
    settings = EngineSettings(max_batch=1, max_queue_delay_ms=0, warmup_frames=warmup_frames, max_streams=1)
    plane = DataPlane(settings, runtime=runtime)
    plane.load()
    options = Options(score_threshold=0.0, top_k=top_k)
    predictions = Predictions()
    bar = tqdm(total=sum(len(d) for d in drives), unit="frame", desc="eval", disable=not progress)

    async def run() -> None:
        for drive in drives:
            stream_id = f"eval-{drive.scene_name}"
            await plane.register_stream(stream_id, rig_request(drive))
            for frame in drive.frames():
                meta = FrameMeta(
                    timestamp=frame.timestamp,
                    ego_to_global=frame.ego_to_global.tolist(),
                    can_bus=frame.can_bus.tolist(),
                    command=frame.command,
                )
                body = await plane.infer(stream_id, frame.images, meta, options, time.perf_counter())
                predictions.add(frame.sample_token, FrameResult.model_validate(body))
                bar.update()
            plane.delete_stream(stream_id)

    try:
        asyncio.run(run())
    finally:
        bar.close()
        plane.close()
    return predictions


# --- a model's evaluation: ``drivemamba eval`` --------------------------------------------------

class BaselineDataError(ValueError):
    """The baselines have nothing to train on (a generated folder without synth_train scenes and
    no ``baseline_train_data``)."""


def baseline_train_folder(data: str | Path, version: str | None, baseline_train_data: str | Path | None) -> Path | None:
    """The folder whose synth_train trains the baselines: ``baseline_train_data`` if given (it
    must have synth_train scenes), else ``data`` itself; None where ``data`` has no custom
    synth_train split at all (a nuScenes download: no baselines). BaselineDataError where a generated
    folder has no synth_train scenes (one made only of held-out scenes) and none was given."""
    from drivemamba.data.nuscenes_format import VERSION

    def train_scenes(folder: Path) -> list | None:
        path = folder / (version or VERSION) / "splits.json"
        return json.loads(path.read_text()).get("synth_train") if path.exists() else None

    if baseline_train_data is not None:
        folder = Path(baseline_train_data)
        if not train_scenes(folder):
            raise BaselineDataError(f"--baseline-train-data {folder}: no synth_train scenes there to train AD-MLP on")
        return folder
    scenes = train_scenes(Path(data))
    if scenes is None:
        return None
    if not scenes:
        raise BaselineDataError(
            f"{data} has no synth_train scenes to train the baselines on (a folder of held-out scenes): pass "
            "--baseline-train-data DIR (a generated folder, e.g. the model's training data) or --no-baselines"
        )
    return Path(data)


def evaluate_model(
    runtime: Runtime,
    data: str | Path,
    split: str = "synth_val",
    version: str | None = None,
    baselines: bool = True,
    baseline_epochs: int = 300,
    seed: int = 0,
    progress: bool = True,
    baseline_train_data: str | Path | None = None,
) -> tuple[dict, Predictions]:
    """Stream ``split`` of the folder ``data`` through ``runtime`` and score the answers, beside
    the baselines (AD-MLP trained on the synth_train of ``baseline_train_data``, default ``data``
    itself, all scored on the same split; left out where the folder has no custom splits, as a
    nuScenes download): the report and the answers. BaselineDataError, before any frame is
    streamed, where the baselines have nothing to train on."""
    from drivemamba.data.dataset import DriveLogDataset
    from drivemamba.data.drives import drives
    from drivemamba.data.nuscenes_format import VERSION
    from drivemamba.eval.baselines import baseline_table
    from drivemamba.eval.evaluate import evaluate_results

    split = resolve_split(split)
    train_folder = baseline_train_folder(data, version, baseline_train_data) if baselines else None
    cfg = runtime.config
    dataset = DriveLogDataset(
        data, version=version or VERSION, split=split, width=cfg.image_width, height=cfg.image_height,
        cameras=cfg.cameras,
    )  # fmt: skip
    predictions = predict(runtime, drives(dataset), progress=progress)
    info = runtime.info
    report = {
        "model": {"name": info.name, "version": info.version, "runtime": info.runtime, "variant": cfg.name},
        "data": str(data),
        "split": split,
        "metrics": evaluate_results(predictions.results, dataset),
        "latency_ms": {stage: latency_summary(values) for stage, values in predictions.timing_ms.items()},
    }
    if train_folder is not None:
        report["baselines"] = baseline_table(
            str(data), version, epochs=baseline_epochs, seed=seed, split=split, train_root=str(train_folder)
        )
    return report, predictions
