"""The fleet replay: recorded drives streamed through a server, N at once, and their answers scored.

``replay(server, data, ...)`` asks the server for its model (cameras, image size), reads the
folder's scenes as drives (``data/drives.py``: the recorded camera files, passed as they are
when they have the model's size, else fitted and sent as lossless PNG), and streams them: one
server stream per scene, ``streams`` scenes at once (one thread and one ``DriveMambaClient``
each; the work is waiting on the server), every frame in order, paced by its timestamps
(``rate="real"``) or sent as soon as the previous answer came (``"max"``). Answers keep
everything the metrics can rank (score threshold 0, up to the devkit's 500 boxes).

What it writes under ``out``: ``results.json`` (the server's answers by sample token, and each
scene's tokens in order), ``submission.json`` (a nuScenes detection submission),
``metrics.json`` (``eval/evaluate.py``'s metrics of the scenes answered in full, the same
evaluation as ``drivemamba eval``, with latencies, resets and errors) and
``replay_<scene>.png`` (``clients/render.py``).

Resets: a scene's first frame starts from empty memory; any later frame that the server says
started afresh (an expired stream, a time gap, a pose jump) is counted with its reason. Errors:
an error answer is recorded with its scene and frame and the scene goes on with its next frame
(a refused frame changes nothing on the server); a transport error ends that scene; the
other streams keep going. A scene with any error is left out of the metrics, and the command
exits with status 1.
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from drivemamba.clients.client import DriveMambaClient, ServerError
from drivemamba.core.schemas import FrameResult
from drivemamba.data.drives import Drive

ANSWER_TOP_K = 500  # nuscenes-devkit's max_boxes_per_sample (the offline evaluation's too)


@dataclass
class SceneRun:
    """What streaming one scene gave."""

    scene_name: str
    stream_id: str
    sample_tokens: list[str]
    results: dict[str, FrameResult] = field(default_factory=dict)
    client_ms: list[float] = field(default_factory=list)
    resets: list[dict] = field(default_factory=list)  # after the first frame: {"frame", "reason"}
    errors: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return not self.errors and len(self.results) == len(self.sample_tokens)


@dataclass
class ReplayRun:
    model: dict
    scenes: list[SceneRun]
    wall_s: float

    @property
    def results(self) -> dict[str, FrameResult]:
        return {token: result for scene in self.scenes for token, result in scene.results.items()}

    @property
    def errors(self) -> list[str]:
        return [error for scene in self.scenes for error in scene.errors]


def replay_scene(
    client: DriveMambaClient, drive: Drive, rate: str, on_frame=lambda: None, stream_prefix: str = "replay"
) -> SceneRun:
    """Stream one drive's frames in order through the server (see the module's docstring)."""
    run = SceneRun(drive.scene_name, f"{stream_prefix}-{drive.scene_name}", drive.sample_tokens)
    try:
        stream = client.stream(run.stream_id, drive.rig)
    except (ServerError, httpx.HTTPError) as error:
        run.errors.append(f"{drive.scene_name}: registering stream {run.stream_id} failed: {error}")
        for _ in range(len(drive)):
            on_frame()
        return run
    started, first_timestamp = time.monotonic(), None
    frames = drive.frames()
    for index in range(len(drive)):
        frame = next(frames)
        first_timestamp = frame.timestamp if first_timestamp is None else first_timestamp
        if rate == "real":  # each frame when its recording time comes, counted from the scene's start
            time.sleep(max(0.0, started + (frame.timestamp - first_timestamp) - time.monotonic()))
        sent = time.perf_counter()
        try:
            result = stream.send(
                frame.images, frame.timestamp, frame.ego_to_global, frame.can_bus, frame.command,
                score_threshold=0.0, top_k=ANSWER_TOP_K,
            )  # fmt: skip
        except ServerError as error:
            run.errors.append(f"{drive.scene_name} frame {index} (sample {frame.sample_token}): {error}")
            on_frame()
            continue
        except httpx.HTTPError as error:
            run.errors.append(f"{drive.scene_name} frame {index}: {type(error).__name__}: {error}; scene abandoned")
            for _ in range(len(drive) - index):
                on_frame()
            return run
        run.client_ms.append((time.perf_counter() - sent) * 1000)
        run.results[frame.sample_token] = result
        if result.memory.reset and index > 0:
            run.resets.append({"frame": index, "reason": result.memory.reason})
        on_frame()
    try:
        client.delete(run.stream_id)
    except (ServerError, httpx.HTTPError):
        pass  # the server forgets idle streams by itself
    return run


def replay(
    server: str,
    drives: list[Drive],
    streams: int = 4,
    rate: str = "max",
    token: str | None = None,
    progress: bool = True,
    model: dict | None = None,
) -> ReplayRun:
    """Stream ``drives`` through ``server``, ``streams`` scenes at once."""
    from tqdm import tqdm

    if model is None:
        with DriveMambaClient(server, token=token) as client:
            model = client.model()
    pending: queue.Queue[Drive] = queue.Queue()
    for drive in drives:
        pending.put(drive)
    runs: dict[str, SceneRun] = {}
    lock = threading.Lock()
    bar = tqdm(total=sum(len(d) for d in drives), unit="frame", desc="replay", disable=not progress)

    def on_frame() -> None:
        with lock:
            bar.update()

    def worker() -> None:
        with DriveMambaClient(server, token=token) as client:
            while True:
                try:
                    drive = pending.get_nowait()
                except queue.Empty:
                    return
                run = replay_scene(client, drive, rate, on_frame)
                with lock:
                    runs[drive.scene_name] = run
                    bar.set_postfix(errors=sum(len(r.errors) for r in runs.values()), refresh=False)

    started = time.monotonic()
    threads = [threading.Thread(target=worker, name=f"replay-{k}") for k in range(max(1, min(streams, len(drives))))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    bar.close()
    return ReplayRun(model=model, scenes=[runs[d.scene_name] for d in drives], wall_s=time.monotonic() - started)


def write_outputs(run: ReplayRun, drives: list[Drive], out: str | Path, render_scene: str | None = None) -> dict:
    """results.json, submission.json, metrics.json and the rendering; returns the metrics report."""
    from drivemamba.clients.render import render_scene as render
    from drivemamba.eval.evaluate import detection_submission, evaluate_results, write_json
    from drivemamba.eval.report import TIMING_STAGES, latency_summary

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dataset = drives[0].dataset
    results = run.results
    write_json(
        out / "results.json",
        {
            "model": run.model,
            "scenes": {scene.scene_name: scene.sample_tokens for scene in run.scenes},
            "results": {token: result.model_dump(mode="json") for token, result in results.items()},
        },
        compact=True,
    )
    write_json(out / "submission.json", detection_submission(results, dataset), compact=True)
    complete = [scene for scene in run.scenes if scene.complete]
    scored = {token: result for scene in complete for token, result in scene.results.items()}
    answers = list(results.values())
    reasons = Counter(reset["reason"] for scene in run.scenes for reset in scene.resets)
    report = {
        "model": run.model,
        "metrics": evaluate_results(scored, dataset) if scored else None,
        "left_out_scenes": [scene.scene_name for scene in run.scenes if not scene.complete],
        "frames": {"sent": sum(len(s.sample_tokens) for s in run.scenes), "answered": len(results)},
        "wall_s": run.wall_s,
        "frames_per_s": len(results) / run.wall_s if run.wall_s > 0 else None,
        "latency_ms": {
            "client": latency_summary([ms for scene in run.scenes for ms in scene.client_ms]),
            **{
                f"server_{stage}": latency_summary([getattr(a.timing_ms, stage) for a in answers])
                for stage in TIMING_STAGES
            },
        },
        "resets": {
            "count": sum(reasons.values()),
            "by_reason": dict(reasons),
            "frames": {s.scene_name: s.resets for s in run.scenes if s.resets},
        },
        "errors": run.errors,
    }
    # The named scene, else the first answered in full, else the first with any answer.
    complete_names = {scene.scene_name for scene in complete}
    shown = next((d for d in drives if d.scene_name == render_scene), None) if render_scene else None
    shown = shown or next((d for d in drives if d.scene_name in complete_names), None)
    shown = shown or next((d for d in drives if any(t in results for t in d.sample_tokens)), None)
    if shown is not None:
        report["rendering"] = str(render(shown, results, out / f"replay_{shown.scene_name}.png"))
    write_json(out / "metrics.json", report)
    return report


def run_replay_command(args: argparse.Namespace) -> int:
    """``drivemamba replay``: see ``clients/commands.py`` for the flags."""
    from drivemamba.data.dataset import DriveLogDataset
    from drivemamba.data.drives import drives as read_drives
    from drivemamba.data.nuscenes_format import VERSION
    from drivemamba.eval.report import format_report, resolve_split

    try:
        with DriveMambaClient(args.server, token=args.token) as client:
            model = client.model()
    except (ServerError, httpx.HTTPError) as error:
        print(f"drivemamba replay: cannot ask {args.server} for its model: {error}", file=sys.stderr)
        return 2
    dataset = DriveLogDataset(
        args.data, version=args.version or VERSION, split=resolve_split(args.split),
        width=model["image_width"], height=model["image_height"], cameras=model["cameras"],
    )  # fmt: skip
    try:
        drives = read_drives(dataset, args.scenes)
    except ValueError as error:
        print(f"drivemamba replay: {error}", file=sys.stderr)
        return 2
    if not drives:
        from drivemamba.data.nuscenes_format import split_scene_counts

        counts = split_scene_counts(args.data, args.version or VERSION)
        known = ", ".join(f"{name} ({count} scenes)" for name, count in counts.items()) or "none of its own"
        where = f"split {args.split!r} of {args.data}" if args.split else str(args.data)
        print(f"drivemamba replay: no scenes to replay in {where}; its splits: {known}", file=sys.stderr)
        return 2
    run = replay(args.server, drives, args.streams, args.rate, args.token, not args.no_progress, model)
    report = write_outputs(run, drives, args.out, args.render_scene)
    answered, sent = report["frames"]["answered"], report["frames"]["sent"]
    print(
        f"replayed {len(drives)} scenes ({answered} of {sent} frames answered) through {args.server} in "
        f"{run.wall_s:.1f} s, {args.streams} streams at once, rate {args.rate}: "
        f"{report['frames_per_s'] or 0:.2f} frames/s; {report['resets']['count']} resets after a scene's first frame"
    )
    if report["metrics"] is not None:
        client = report["latency_ms"]["client"]
        shown = {
            "model": {"name": model["name"], "runtime": model["runtime"]},
            "metrics": report["metrics"],
            "latency_ms": {"total": client, "inference": report["latency_ms"]["server_inference"]},
            "latency_note": f"round trip through the server, {args.streams} streams",
        }
        print(format_report(shown))
    print(f"wrote {args.out}: results.json, submission.json, metrics.json" + (
        f", {Path(report['rendering']).name}" if report.get("rendering") else ""))  # fmt: skip
    if run.errors:
        left_out = report["left_out_scenes"]
        print(f"errors: {len(run.errors)} (scenes left out of the metrics: {left_out})", file=sys.stderr)
        for error in run.errors:
            print(f"  {error}", file=sys.stderr)
        return 1
    return 0
