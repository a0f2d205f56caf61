"""The load tester: what Triton's perf_analyzer prints, for a DriveMamba server.

    drivemamba loadtest --server http://127.0.0.1:8000 --streams 4 --concurrency 1:4:1 --duration 10

It asks the server for its model (``GET /v1/model``: cameras, image size, CAN bus size), builds
valid frames itself (seeded, smooth random images, JPEG-encoded once, so that the client spends
its time sending, not encoding; the nuScenes-like rig of ``data/rig.py``; a pose that drives
forward at a steady speed), registers the streams and then, for each concurrency level, keeps
that many frames in flight for ``--duration`` seconds after an uncounted warm-up.

Ordering: a stream never has two frames in flight. Free streams wait in a FIFO queue; a worker
takes one, sends its next frame (timestamp 0.5 s after its last one) and puts it back, so the
in-flight frames always belong to different streams and every stream's frames are sent in
order. A level's concurrency is therefore at most the number of streams.

Per level: frames per second (answers completed inside the measured window, over its length;
a window is extended until it holds ``--min-requests`` answers, so that a slow server still
gives figures), latency mean, std, p50, p90, p95, p99 and max (client-measured, from the call
to the parsed answer), the server's own split from each answer's ``timing_ms`` (decode, queue, inference,
postprocess, total), the client's share (client latency minus the server's total: HTTP, the
event loop, parsing), the mean batch size, and the errors by status (transport errors by
exception name). Errors are counted, never retried (the client runs with ``retries=0``).

Why asyncio and ``AsyncDriveMambaClient`` rather than threads: one event loop holds any number
of requests in flight at the cost of one thread, so the load tester does not compete with the
server for the GIL or the cores beyond what the sending itself costs (on a 2-core machine that
shares the cores with the server, this matters), and the latency is measured with the real
client's code path.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import httpx
import numpy as np

from drivemamba.clients.client import AsyncDriveMambaClient, ServerError, encode_image
from drivemamba.core.vocabulary import PLAN_STEP_S

SPEED_MPS = 8.0  # the simulated ego drives straight at this speed
PERCENTILES = (50, 90, 95, 99)
SPLIT = ("decode", "queue", "inference", "postprocess", "total")


def parse_range(text: str) -> list[int]:
    """perf_analyzer's range: ``A`` or ``A:B`` or ``A:B:STEP``, both ends included."""
    parts = [int(p) for p in text.split(":")]
    if not 1 <= len(parts) <= 3 or any(p < 1 for p in parts):
        raise ValueError(f"a range is A, A:B or A:B:STEP with positive integers, got {text!r}")
    start, stop, step = parts[0], parts[1] if len(parts) > 1 else parts[0], parts[2] if len(parts) > 2 else 1
    if stop < start:
        raise ValueError(f"the range {text!r} ends before it starts")
    return list(range(start, stop + 1, step))


def synthetic_images(cameras: Sequence[str], width: int, height: int, count: int, seed: int) -> list[dict[str, bytes]]:
    """``count`` frames of JPEG images, one per camera: smooth random colour fields with a little
    grain, which compress (and decode) like camera images rather than like white noise."""
    import cv2

    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(count):
        images = {}
        for name in cameras:
            coarse = rng.integers(0, 256, (max(height // 16, 2), max(width // 16, 2), 3), dtype=np.uint8)
            smooth = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC).astype(np.float32)
            grain = rng.normal(0.0, 4.0, smooth.shape).astype(np.float32)
            images[name] = encode_image(np.clip(smooth + grain, 0, 255).astype(np.uint8))
        frames.append(images)
    return frames


def rig_for(cameras: Sequence[str], width: int, height: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The nuScenes-like rig of ``data/rig.py`` for the model's cameras and image size."""
    from drivemamba.core.rig import camera_rig

    rig = {cam.name: cam for cam in camera_rig(width, height)}
    missing = [name for name in cameras if name not in rig]
    if missing:
        raise ValueError(f"the model's cameras {missing} are not in the rig ({', '.join(rig)})")
    return {name: (rig[name].intrinsics, rig[name].cam_to_ego) for name in cameras}


@dataclass
class StreamDriver:
    """One simulated vehicle: its stream ID and where its next frame is."""

    stream_id: str
    start: np.ndarray  # ego_to_global of frame 0, 4x4
    can_bus_dim: int
    t0: float
    frames: int = 0

    def next_meta(self) -> tuple[float, np.ndarray, np.ndarray]:
        """The next frame's timestamp, pose and CAN bus (speed, vx, then zeros), and advance."""
        pose = self.start.copy()
        pose[:3, 3] += SPEED_MPS * PLAN_STEP_S * self.frames * pose[:3, 0]  # straight ahead
        can_bus = np.zeros(self.can_bus_dim)
        can_bus[: min(2, self.can_bus_dim)] = SPEED_MPS
        timestamp = self.t0 + PLAN_STEP_S * self.frames
        self.frames += 1
        return timestamp, pose, can_bus


def make_drivers(count: int, can_bus_dim: int, seed: int, prefix: str = "load") -> list[StreamDriver]:
    """``count`` vehicles far apart, each with its own heading; timestamps start at wall-clock now."""
    rng = np.random.default_rng(seed)
    drivers = []
    now = time.time()
    for i in range(count):
        yaw = rng.uniform(-np.pi, np.pi)
        pose = np.eye(4)
        pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        pose[:2, 3] = (500.0 * i, rng.uniform(-100, 100))
        drivers.append(StreamDriver(f"{prefix}-{seed}-{i}", pose, can_bus_dim, now))
    return drivers


@dataclass
class Sample:
    """One answered (or refused) request."""

    end: float  # loop clock seconds when the answer was in
    latency_ms: float
    error: str | None = None  # None: a result; else the HTTP status or the transport error's name
    timing_ms: dict[str, float] | None = None
    batch_size: int = 0


@dataclass
class LevelResult:
    """One concurrency level's figures (latencies in milliseconds)."""

    concurrency: int
    streams: int
    duration_s: float
    frames: int
    fps: float
    latency_ms: dict[str, float]  # mean, std, p50, p90, p95, p99, max (NaN without answers)
    server_ms: dict[str, float]  # means of timing_ms: decode, queue, inference, postprocess, total
    client_overhead_ms: float  # mean of client latency - server total
    batch_size: float  # mean frames per model step
    errors: dict[str, int] = field(default_factory=dict)

    @property
    def error_count(self) -> int:
        return sum(self.errors.values())

    def row(self) -> dict[str, float | int | str]:
        """A flat record for CSV."""
        row: dict[str, float | int | str] = {
            "concurrency": self.concurrency,
            "streams": self.streams,
            "duration_s": round(self.duration_s, 3),
            "frames": self.frames,
            "fps": round(self.fps, 3),
        }
        row.update({f"latency_{k}_ms": round(v, 3) for k, v in self.latency_ms.items()})
        row.update({f"server_{k}_ms": round(v, 3) for k, v in self.server_ms.items()})
        row["client_overhead_ms"] = round(self.client_overhead_ms, 3)
        row["batch_size"] = round(self.batch_size, 3)
        row["errors"] = self.error_count
        row["errors_by_status"] = " ".join(f"{k}:{v}" for k, v in sorted(self.errors.items()))
        return row


def summarize(samples: Sequence[Sample], concurrency: int, streams: int, duration_s: float) -> LevelResult:
    ok = [s for s in samples if s.error is None]
    latency = np.array([s.latency_ms for s in ok])
    nan = float("nan")
    if len(ok):
        stats = {"mean": latency.mean(), "std": latency.std()}
        stats.update({f"p{q}": np.percentile(latency, q) for q in PERCENTILES})
        stats["max"] = latency.max()
        server = {k: float(np.mean([s.timing_ms[k] for s in ok])) for k in SPLIT}
        overhead = float(np.mean([s.latency_ms - s.timing_ms["total"] for s in ok]))
        batch = float(np.mean([s.batch_size for s in ok]))
    else:
        stats = dict.fromkeys(["mean", "std", *[f"p{q}" for q in PERCENTILES], "max"], nan)
        server, overhead, batch = dict.fromkeys(SPLIT, nan), nan, nan
    errors = Counter(s.error for s in samples if s.error is not None)
    return LevelResult(
        concurrency=concurrency,
        streams=streams,
        duration_s=duration_s,
        frames=len(ok),
        fps=len(ok) / duration_s,
        latency_ms={k: float(v) for k, v in stats.items()},
        server_ms=server,
        client_overhead_ms=overhead,
        batch_size=batch,
        errors=dict(errors),
    )


async def send_frame(
    client: AsyncDriveMambaClient, driver: StreamDriver, images: dict[str, bytes], options: dict
) -> Sample:
    """One frame of one stream, timed; an error answer or a transport error becomes a Sample too."""
    timestamp, pose, can_bus = driver.next_meta()
    start = time.perf_counter()
    try:
        result = await client.post_frame(driver.stream_id, images, timestamp, pose, can_bus, "straight", **options)
    except ServerError as error:
        return Sample(time.perf_counter(), (time.perf_counter() - start) * 1e3, str(error.status))
    except httpx.TransportError as error:
        return Sample(time.perf_counter(), (time.perf_counter() - start) * 1e3, type(error).__name__)
    end = time.perf_counter()
    return Sample(end, (end - start) * 1e3, None, result.timing_ms.model_dump(), result.batch_size)


async def run_level(
    client: AsyncDriveMambaClient,
    drivers: Sequence[StreamDriver],
    frames: Sequence[dict[str, bytes]],
    concurrency: int,
    duration_s: float,
    warmup_s: float,
    options: dict | None = None,
    min_requests: int = 3,
) -> LevelResult:
    """Keep ``concurrency`` frames of different streams in flight for ``warmup_s + duration_s``;
    the figures count the answers that came in during the last ``duration_s``. A window that
    holds fewer than ``min_requests`` answers (a slow server) stays open until it has them, as
    perf_analyzer's measurement-request-count does, and the rate is over the window's real length."""
    if concurrency > len(drivers):
        raise ValueError(f"concurrency {concurrency} needs at least as many streams (have {len(drivers)})")
    free: asyncio.Queue[StreamDriver] = asyncio.Queue()
    for driver in drivers:
        free.put_nowait(driver)
    samples: list[Sample] = []
    begin = time.perf_counter()
    window_start, deadline = begin + warmup_s, begin + warmup_s + duration_s
    window_end = deadline  # moved later while the window is short of min_requests

    def window_open(now: float) -> bool:
        return now < deadline or len(samples) < min_requests

    async def worker() -> None:
        nonlocal window_end
        while window_open(time.perf_counter()):
            driver = await free.get()
            sample = await send_frame(client, driver, frames[driver.frames % len(frames)], options or {})
            free.put_nowait(driver)
            if sample.end >= window_start and (sample.end <= deadline or len(samples) < min_requests):
                samples.append(sample)
                window_end = max(window_end, sample.end)

    await asyncio.gather(*[worker() for _ in range(concurrency)])
    return summarize(samples, concurrency, len(drivers), window_end - window_start)


async def run_loadtest(
    url: str,
    streams: int,
    levels: Sequence[int],
    duration_s: float,
    warmup_s: float = 2.0,
    token: str | None = None,
    seed: int = 0,
    options: dict | None = None,
    timeout_s: float = 60.0,
    verify: bool | str = True,
    min_requests: int = 3,
    distinct_frames: int = 4,
    progress: bool = True,
) -> tuple[dict, list[LevelResult]]:
    """Register ``streams`` streams, run every level, remove the streams; the model info and the
    levels' figures. A server that cannot tell its model (an error answer) raises ServerError."""
    from tqdm import tqdm

    async with AsyncDriveMambaClient(url, token=token, timeout=timeout_s, retries=0, verify=verify) as client:
        info = await client.model()
        cameras, width, height = info["cameras"], info["image_width"], info["image_height"]
        frames = synthetic_images(cameras, width, height, distinct_frames, seed)
        rig = rig_for(cameras, width, height)
        drivers = make_drivers(streams, info["can_bus_dim"], seed)
        for driver in drivers:
            await client.register(driver.stream_id, rig)
        results = []
        try:
            bar = tqdm(levels, desc="loadtest", unit="level", disable=not progress)
            for concurrency in bar:
                bar.set_postfix(concurrency=concurrency)
                level = await run_level(
                    client, drivers, frames, concurrency, duration_s, warmup_s, options, min_requests
                )
                results.append(level)
                bar.set_postfix(concurrency=concurrency, fps=f"{level.fps:.2f}", errors=level.error_count)
        finally:
            for driver in drivers:  # leave the server's stream table as it was
                try:
                    await client.delete(driver.stream_id)
                except (ServerError, httpx.TransportError):
                    pass
    return info, results


def _ms(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.1f}"


def print_table(results: Sequence[LevelResult], title: str = "loadtest") -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    columns = ["concurrency", "frames/s", "mean", "std", "p50", "p90", "p95", "p99", "max"]
    columns += ["decode", "queue", "infer", "post", "server", "client", "batch", "errors"]
    for column in columns:
        table.add_column(column, justify="right")
    for r in results:
        lat, srv = r.latency_ms, r.server_ms
        errors = " ".join(f"{k}:{v}" for k, v in sorted(r.errors.items())) or "0"
        table.add_row(
            str(r.concurrency),
            f"{r.fps:.2f}",
            *[_ms(lat[k]) for k in ("mean", "std", "p50", "p90", "p95", "p99", "max")],
            *[_ms(srv[k]) for k in SPLIT],
            _ms(r.client_overhead_ms),
            "-" if math.isnan(r.batch_size) else f"{r.batch_size:.2f}",
            errors,
        )
    console = Console()
    if not console.is_terminal:  # a file or a pipe: the whole table, not squeezed into 80 columns
        console = Console(width=200)
    console.print(table)
    print("latencies in ms; server split: mean timing_ms of the answers; client: latency minus server total")


def write_csv(path: str | Path, results: Sequence[LevelResult]) -> None:
    rows = [r.row() for r in results]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["concurrency"])
        writer.writeheader()
        writer.writerows(rows)


def write_json(path: str | Path, info: dict, results: Sequence[LevelResult], settings: dict) -> None:
    body = {"settings": settings, "model": info, "levels": [_nan_to_none(asdict(r)) for r in results]}
    Path(path).write_text(json.dumps(body, indent=2, allow_nan=False) + "\n")


def _nan_to_none(value):
    """NaN (the figures of a level without answers) is not JSON: null instead."""
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, float) and math.isnan(value):
        return None
    return value
