"""The load tester: what Triton's perf_analyzer prints, for a DriveMamba server.

    drivemamba loadtest --server http://127.0.0.1:8000 --streams 4 --concurrency 1:4:1 --duration 10
    drivemamba loadtest --request-rate-range 2:8:2 --csv pa.csv --csv-format perf_analyzer

It asks the server for its model (``GET /v1/model``: cameras, image size, CAN bus size), builds
valid frames itself (seeded, smooth random images, JPEG-encoded once, so that the client spends
its time sending, not encoding; the nuScenes-like rig of ``data/rig.py``; a pose that drives
forward at a steady speed), registers the streams and then measures each load level after an
uncounted warm-up.

Ordering: a stream never has two frames in flight. Free streams wait in a FIFO queue; a sender
takes one, sends its next frame (timestamp 0.5 s after its last one) and puts it back, so the
in-flight frames always belong to different streams and every stream's frames are sent in
order.

Two kinds of level, as perf_analyzer has them:

- concurrency (``--concurrency A:B:STEP``, closed loop): that many frames in flight all the time,
  the next frame of a free stream as soon as an answer is in. A level's concurrency is at most
  the number of streams.
- request rate (``--request-rate-range A:B:STEP``, frames/s, open loop): frames sent on a fixed
  schedule (one every 1/rate s from the level's start) whatever the answers. A frame still needs
  a free stream: when none is free at its due time (every stream has a frame in flight), the
  send waits for one and counts as *delayed*; the schedule does not move (later frames stay due
  at their own times). Reported: the achieved rate (frames sent per second of the window), the
  delayed count, and, as for a concurrency level, the answers per second. ``--streams`` defaults
  to 4 here (perf_analyzer's ``--num-of-sequences``); a rate of R frames/s at a latency of L s
  needs at least R * L streams, or its frames are delayed.

Stability windows (perf_analyzer's rule, ``is_stable``): a level is measured in consecutive
windows of ``--duration`` seconds (a window is extended until it holds ``--min-requests``
answers, as perf_analyzer's measurement-request-count does, so that a slow server still gives
figures) until the last 3 windows agree: none without answers, and max/min of their throughput
and of their mean latency both at most 1 + ``--stability-percentage``/100 (default 10 %), or
until ``--max-trials`` windows (default 10). The level's figures are those of its last 3
windows merged (all its windows when fewer were allowed); ``stable`` says whether they agreed
(JSON field, CSV column, table column; an unstable level is warned about on stderr; with
``--max-trials`` under 3 stability is not judged and ``stable`` is empty/null). The load runs on
without a pause from one window to the next.

Per level: frames per second (answers completed inside the measured windows, over their length),
latency mean, std, p50, p90, p95, p99 and max (client-measured, from the call to the parsed
answer), the server's own split from each answer's ``timing_ms`` (decode, queue, inference,
postprocess, total), the client's share (client latency minus the server's total: HTTP, the
event loop, parsing), the mean batch size, the errors by status (transport errors by exception
name), the frames sent, the achieved send rate and the delayed sends. Errors are counted, never
retried (the client runs with ``retries=0``).

CSV (``--csv FILE``): ``--csv-format native`` (default) writes one row of all the figures above
per level, in the order measured; ``--csv-format perf_analyzer`` writes what ``perf_analyzer -f``
writes, so that the two tools' files can be compared (or plotted) side by side::

    Concurrency,Inferences/Second,Client Send,Network+Server Send/Recv,Server Queue,Server Compute Input,
    Server Compute Infer,Server Compute Output,Client Recv,p50 latency,p90 latency,p95 latency,p99 latency

(one line; ``Request Rate`` instead of ``Concurrency`` in request-rate mode), times in integer
microseconds (truncated, as perf_analyzer's ``ns / 1000``), rows sorted by increasing
Inferences/Second as perf_analyzer sorts them. The mapping of our measurements:

- Inferences/Second: the level's frames/s, exactly the native CSV's ``fps`` (answers per second).
- Client Send, Client Recv: 0. perf_analyzer times its client library's marshalling and
  unmarshalling apart from the wait; we do not measure them separately (the client's time is
  inside the one measured call, so it lands in Network+Server Send/Recv).
- Server Queue: the mean of the answers' ``timing_ms.queue`` (waiting for a batch slot).
- Server Compute Input: the mean ``timing_ms.decode`` (JPEG decoding and tensor building).
- Server Compute Infer: the mean ``timing_ms.inference`` (the model step of the batch).
- Server Compute Output: the mean ``timing_ms.postprocess`` (building the answer).
- Network+Server Send/Recv: what the rest leaves of the mean client latency, computed as
  perf_analyzer computes it (mean latency - Client Send - Client Recv - the four server columns,
  at least 0): the network, HTTP on both sides, the server's own handling outside those four
  stages (``timing_ms.total`` minus them: reading the multipart body, routing) and the client
  library's time. It is therefore the native CSV's ``client_overhead_ms`` (latency minus the
  server's total) plus that server overhead: the columns add up to the mean latency, as
  perf_analyzer's do. We cannot split it further.
- p50..p99 latency: the client latency percentiles (the native ``latency_p50_ms``... in us).

A level without answers (every frame refused) has empty fields where perf_analyzer would have
stopped with an error. perf_analyzer's own CSV of this server has no server columns at all (it
writes them only for a server that advertises the ``statistics`` extension, which ``GET /v2``
does not), so our file holds more than theirs, never less.

Running the real perf_analyzer against the same server (it cannot be installed here, so this
recipe has not been run against this server; it follows perf_analyzer's documentation and
``server/kserve.py``): the server speaks the Open Inference Protocol (KServe v2) on the HTTP
port (``/v2``, default 8000) and on gRPC (default 8001). There is no ``GET /v2/models`` list: the
model answers as ``drivemamba`` (``kserve.MODEL_ALIAS``) and under its own name
(``GET /v1/model``'s ``name``), version ``1``. Its inputs (``GET /v2/models/drivemamba``, and
``/config`` for the optional ones): ``images`` UINT8 [1, cameras, 3, H, W] (raw pixels, not
JPEG), ``ego_to_global`` FP64 [1, 4, 4] (a rigid pose), ``timestamp`` FP64 [1] (seconds,
increasing along a stream: 409 otherwise), optional ``can_bus`` FP32 [1, can_bus_dim] and
``command`` INT64 [1], and the rig ``intrinsics`` FP32 [1, cameras, 3, 3] and ``cam_to_ego`` FP32
[1, cameras, 4, 4], needed at a sequence's start (repeating the same rig later is allowed). The
shapes are static (``max_batch_size`` 0), so no ``--shape`` is needed, but perf_analyzer's default
random (or ``zero``) data cannot work: a random pose is no rotation (422) and a repeated
timestamp is out of order (409). Give it real data: ``drivemamba loadtest --perf-analyzer-data
FILE`` writes an ``--input-data`` JSON for the server's model (``perf_analyzer_input_data``):
``--streams`` data streams (default 4) of ``--perf-analyzer-steps`` steps (default 20), every
step with all seven inputs, the images base64 (``{"b64": ...}``), the timestamps 0.5 s apart, the
poses driving forward. The model is stateful and ``GET /v2/models/drivemamba/config`` has
``sequence_batching``, so perf_analyzer sends every request with ``sequence_id``,
``sequence_start`` (first step: the server registers the stream ``kserve/<id>`` from empty
memory) and ``sequence_end`` (last step: the server removes it), and plays each data stream to
one sequence ID in order. Then::

    drivemamba loadtest --server http://127.0.0.1:8000 --perf-analyzer-data pa_data.json --streams 4
    perf_analyzer -m drivemamba -u 127.0.0.1:8000 --input-data pa_data.json \\
        --concurrency-range 1:4:1 --measurement-interval 10000 --stability-percentage 10 -f pa.csv
    perf_analyzer -m drivemamba -i grpc -u 127.0.0.1:8001 --input-data pa_data.json \\
        --request-rate-range 2:8:2 --num-of-sequences 4 --serial-sequences -f pa_rate.csv

(with a token: ``-H 'Authorization: Bearer TOKEN'`` over HTTP; gRPC needs the same as metadata,
which perf_analyzer's gRPC client does not send: use HTTP against a server with a token).
``--serial-sequences`` keeps one request per sequence in flight in request-rate mode, as the
server needs (a stream's frames in order) and as our rate levels do. Leave ``--sequence-length``
out: each sequence is then as long as its data stream. With it,
perf_analyzer loops through the stream's steps round-robin up to that length (varied by
``--sequence-length-variation``, 20 % by default), and a step after the loop comes back to an
earlier timestamp on the same sequence: 409. If you set it, keep it at most the steps in the
file and add ``--sequence-length-variation 0``. Concurrency N keeps N sequences in flight, one
request each, as our concurrency levels keep N streams; the server must hold that many streams
(``--max-streams``). Compare with ``drivemamba loadtest ... --csv-format perf_analyzer --csv
ours.csv`` at the same levels and window length.

Why asyncio and ``AsyncDriveMambaClient`` rather than threads: one event loop holds any number
of requests in flight at the cost of one thread, so the load tester does not compete with the
server for the GIL or the cores beyond what the sending itself costs (on a 2-core machine that
shares the cores with the server, this matters), and the latency is measured with the real
client's code path.
"""

from __future__ import annotations

import asyncio
import base64
import csv
import json
import math
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import httpx
import numpy as np

from drivemamba.clients.client import AsyncDriveMambaClient, ServerError, encode_image
from drivemamba.core.vocabulary import PLAN_STEP_S

SPEED_MPS = 8.0  # the simulated ego drives straight at this speed
PERCENTILES = (50, 90, 95, 99)
SPLIT = ("decode", "queue", "inference", "postprocess", "total")
STABILITY_WINDOWS = 3  # perf_analyzer's stability window: the last 3 measurements must agree
RATE_STREAMS = 4  # the default streams of a request-rate run (perf_analyzer's --num-of-sequences)
CSV_FORMATS = ("native", "perf_analyzer")
PERF_ANALYZER_COLUMNS = (
    "Inferences/Second",
    "Client Send",
    "Network+Server Send/Recv",
    "Server Queue",
    "Server Compute Input",
    "Server Compute Infer",
    "Server Compute Output",
    "Client Recv",
    *[f"p{q} latency" for q in PERCENTILES],
)
PERF_ANALYZER_STAGES = {  # perf_analyzer's server columns <- our timing_ms stages
    "Server Queue": "queue",
    "Server Compute Input": "decode",
    "Server Compute Infer": "inference",
    "Server Compute Output": "postprocess",
}


def parse_range(text: str) -> list[int]:
    """perf_analyzer's range: ``A`` or ``A:B`` or ``A:B:STEP``, both ends included."""
    parts = [int(p) for p in text.split(":")]
    if not 1 <= len(parts) <= 3 or any(p < 1 for p in parts):
        raise ValueError(f"a range is A, A:B or A:B:STEP with positive integers, got {text!r}")
    start, stop, step = parts[0], parts[1] if len(parts) > 1 else parts[0], parts[2] if len(parts) > 2 else 1
    if stop < start:
        raise ValueError(f"the range {text!r} ends before it starts")
    return list(range(start, stop + 1, step))


def parse_rate_range(text: str) -> list[float]:
    """perf_analyzer's ``--request-rate-range``: ``A``, ``A:B`` or ``A:B:STEP`` of positive numbers
    (frames per second, fractions allowed), both ends included."""
    try:
        parts = [float(p) for p in text.split(":")]
    except ValueError:
        parts = []
    if not 1 <= len(parts) <= 3 or not all(math.isfinite(p) and p > 0 for p in parts):
        raise ValueError(f"a rate range is A, A:B or A:B:STEP with positive numbers, got {text!r}")
    start, stop, step = parts[0], parts[1] if len(parts) > 1 else parts[0], parts[2] if len(parts) > 2 else 1.0
    if stop < start:
        raise ValueError(f"the range {text!r} ends before it starts")
    count = math.floor((stop - start) / step + 1e-9) + 1
    return [round(start + i * step, 9) for i in range(count)]


def synthetic_arrays(cameras: Sequence[str], width: int, height: int, count: int, seed: int) -> list[np.ndarray]:
    """``count`` frames of raw images, uint8 [cameras, H, W, 3] RGB: smooth random colour fields
    with a little grain, which compress (and decode) like camera images rather than like white noise."""
    import cv2

    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(count):
        images = []
        for _ in cameras:
            coarse = rng.integers(0, 256, (max(height // 16, 2), max(width // 16, 2), 3), dtype=np.uint8)
            smooth = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC).astype(np.float32)
            grain = rng.normal(0.0, 4.0, smooth.shape).astype(np.float32)
            images.append(np.clip(smooth + grain, 0, 255).astype(np.uint8))
        frames.append(np.stack(images))
    return frames


def synthetic_images(cameras: Sequence[str], width: int, height: int, count: int, seed: int) -> list[dict[str, bytes]]:
    """``count`` frames of JPEG images, one per camera (``synthetic_arrays``, encoded)."""
    return [
        {name: encode_image(image) for name, image in zip(cameras, frame, strict=True)}
        for frame in synthetic_arrays(cameras, width, height, count, seed)
    ]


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
class Send:
    """One frame sent: when (loop clock seconds) and whether it waited for a free stream."""

    at: float
    delayed: bool = False


@dataclass
class Window:
    """One measurement window of a level: its span (loop clock seconds) and the two figures the
    stability rule compares."""

    start: float
    end: float
    fps: float  # answers per second
    latency_ms: float  # mean client latency of the answers (NaN without answers)


def is_stable(windows: Sequence[Window], percentage: float, count: int = STABILITY_WINDOWS) -> bool:
    """perf_analyzer's stability rule: there are ``count`` windows, none of the last ``count`` is
    without answers, and max/min of their throughput and of their mean latency are both at most
    ``1 + percentage / 100``."""
    if len(windows) < count:
        return False
    last = windows[-count:]
    fps, latency = [w.fps for w in last], [w.latency_ms for w in last]
    if not all(f > 0 for f in fps) or not all(lat > 0 for lat in latency):  # NaN > 0 is False
        return False
    limit = 1 + percentage / 100
    return max(fps) / min(fps) <= limit and max(latency) / min(latency) <= limit


def measurement_done(windows: Sequence[Window], percentage: float, max_trials: int) -> bool:
    """Whether a level stops after ``windows``: stable, or ``max_trials`` windows measured."""
    return len(windows) >= max_trials or is_stable(windows, percentage)


def stability_verdict(windows: Sequence[Window], percentage: float, max_trials: int) -> bool | None:
    """A finished level's ``stable``: whether its last windows agree; None when ``max_trials`` is
    under the stability window, so that stability could not be judged."""
    return None if max_trials < STABILITY_WINDOWS else is_stable(windows, percentage)


def settle(windows: Iterable[Window], percentage: float, max_trials: int) -> tuple[list[Window], bool | None]:
    """Take windows until the level is done (``measurement_done``, the rule ``run_level`` applies
    after each window): the windows taken and the verdict. Runs through a sequence of window
    results as a level runs through its measurements."""
    taken: list[Window] = []
    for window in windows:
        taken.append(window)
        if measurement_done(taken, percentage, max_trials):
            break
    return taken, stability_verdict(taken, percentage, max_trials)


@dataclass
class LevelResult:
    """One level's figures (latencies in milliseconds), over its last measured windows merged."""

    concurrency: int | None  # frames in flight; None for a request-rate level
    streams: int
    duration_s: float
    frames: int
    fps: float
    latency_ms: dict[str, float]  # mean, std, p50, p90, p95, p99, max (NaN without answers)
    server_ms: dict[str, float]  # means of timing_ms: decode, queue, inference, postprocess, total
    client_overhead_ms: float  # mean of client latency - server total
    batch_size: float  # mean frames per model step
    errors: dict[str, int] = field(default_factory=dict)
    request_rate: float | None = None  # the target frames/s of a request-rate level; None: concurrency
    sent: int = 0  # frames sent inside the windows
    achieved_rate: float = float("nan")  # sent / duration_s
    delayed: int = 0  # of those, the sends that waited for a free stream (request-rate levels)
    windows: int = 1  # windows measured (the figures are the last min(3, windows) merged)
    stable: bool | None = None  # the last 3 windows agreed; None: not judged (max_trials < 3)
    window_fps: list[float] = field(default_factory=list)  # every measured window's frames/s
    window_latency_ms: list[float] = field(default_factory=list)  # and its mean latency

    @property
    def error_count(self) -> int:
        return sum(self.errors.values())

    @property
    def label(self) -> str:
        """The level as perf_analyzer names it: its concurrency, or its request rate."""
        return str(self.concurrency) if self.request_rate is None else f"{self.request_rate:g}"

    def row(self) -> dict[str, float | int | str]:
        """A flat record for CSV."""
        row: dict[str, float | int | str] = {
            "concurrency": "" if self.concurrency is None else self.concurrency,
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
        row["request_rate"] = "" if self.request_rate is None else self.request_rate
        row["sent"] = self.sent
        row["achieved_rate"] = round(self.achieved_rate, 3)
        row["delayed"] = self.delayed
        row["windows"] = self.windows
        row["stable"] = "" if self.stable is None else str(self.stable).lower()
        return row

    def perf_analyzer_row(self) -> dict[str, float | int | str]:
        """The level as a row of ``perf_analyzer -f`` (see the module docstring for the mapping):
        microseconds, truncated to integers; empty fields for a level without answers."""
        first = "Concurrency" if self.request_rate is None else "Request Rate"
        row: dict[str, float | int | str] = {first: self.label, "Inferences/Second": round(self.fps, 3)}
        if not self.frames:
            return row | dict.fromkeys(PERF_ANALYZER_COLUMNS[1:], "")
        stages = {column: _us(self.server_ms[stage]) for column, stage in PERF_ANALYZER_STAGES.items()}
        accounted = sum(self.server_ms[stage] for stage in PERF_ANALYZER_STAGES.values())
        row["Client Send"] = 0  # not measured apart from the call (module docstring)
        row["Network+Server Send/Recv"] = _us(max(self.latency_ms["mean"] - accounted, 0.0))
        row.update(stages)
        row["Client Recv"] = 0
        row.update({f"p{q} latency": _us(self.latency_ms[f"p{q}"]) for q in PERCENTILES})
        return row


def _us(ms: float) -> int:
    """Milliseconds as perf_analyzer's integer microseconds (truncated, as its ``ns / 1000``)."""
    return int(ms * 1000)


def summarize(
    samples: Sequence[Sample],
    concurrency: int | None,
    streams: int,
    duration_s: float,
    sends: Sequence[Send] = (),
    request_rate: float | None = None,
) -> LevelResult:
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
        request_rate=request_rate,
        sent=len(sends),
        achieved_rate=len(sends) / duration_s,
        delayed=sum(s.delayed for s in sends),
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


def _inside(items: Sequence, start: float, end: float, key) -> list:
    """The items whose time ``key(item)`` lies in (start, end]."""
    return [item for item in items if start < key(item) <= end]


async def run_level(
    client: AsyncDriveMambaClient,
    drivers: Sequence[StreamDriver],
    frames: Sequence[dict[str, bytes]],
    concurrency: int | None,
    duration_s: float,
    warmup_s: float,
    options: dict | None = None,
    min_requests: int = 3,
    *,
    request_rate: float | None = None,
    stability_percentage: float = 10.0,
    max_trials: int = 1,
) -> LevelResult:
    """One level: keep ``concurrency`` frames of different streams in flight (closed loop), or,
    with ``request_rate``, send a frame every ``1 / request_rate`` seconds (open loop, the
    module docstring), without a pause for ``warmup_s`` and then for windows of ``duration_s``
    until ``measurement_done``: stable, or ``max_trials`` windows (1, the default, measures one
    window). The figures count the answers that came in during the last 3 windows (or all of
    them when fewer). A window that holds fewer than ``min_requests`` answers (a slow server)
    stays open until it has them, as perf_analyzer's measurement-request-count does, and the
    rate is over the window's real length. The frames still in flight when the level ends are
    waited for (and not counted), so that the next level starts with every stream free."""
    if request_rate is None:
        if concurrency is None or concurrency < 1:
            raise ValueError(f"a concurrency level needs a positive concurrency, got {concurrency!r}")
        if concurrency > len(drivers):
            raise ValueError(f"concurrency {concurrency} needs at least as many streams (have {len(drivers)})")
    elif not request_rate > 0:
        raise ValueError(f"a request rate must be positive, got {request_rate!r}")
    if max_trials < 1:
        raise ValueError(f"max_trials must be at least 1, got {max_trials}")
    if not duration_s > 0:
        raise ValueError(f"a window lasts a positive number of seconds, got {duration_s!r}")
    free: asyncio.Queue[StreamDriver] = asyncio.Queue()
    for driver in drivers:
        free.put_nowait(driver)
    samples: list[Sample] = []  # in the order of their end (appended as each answer comes in)
    sends: list[Send] = []
    arrived = asyncio.Event()
    stopping = False

    async def one(driver: StreamDriver, delayed: bool) -> None:
        sends.append(Send(time.perf_counter(), delayed))
        sample = await send_frame(client, driver, frames[driver.frames % len(frames)], options or {})
        free.put_nowait(driver)
        samples.append(sample)
        arrived.set()

    async def worker() -> None:  # closed loop: the next frame as soon as the last is answered
        while not stopping:
            driver = await free.get()
            if stopping:
                free.put_nowait(driver)
                break
            await one(driver, False)

    async def schedule(rate: float) -> None:  # open loop: frame k due at t0 + k / rate
        t0, k, in_flight = time.perf_counter(), 0, set()
        while not stopping:
            wait = t0 + k / rate - time.perf_counter()
            if wait > 0:
                await asyncio.sleep(wait)
                if stopping:
                    break
            delayed = free.empty()  # every stream has a frame in flight: this send waits for one
            driver = await free.get()
            if stopping:
                free.put_nowait(driver)
                break
            task = asyncio.create_task(one(driver, delayed))
            in_flight.add(task)
            task.add_done_callback(in_flight.discard)
            k += 1
        await asyncio.gather(*in_flight)

    if request_rate is None:
        load: asyncio.Future = asyncio.gather(*[worker() for _ in range(concurrency)])
    else:
        load = asyncio.create_task(schedule(request_rate))

    async def pause(seconds: float | None) -> None:
        """Sleep ``seconds`` (None: until the next answer); a load that failed raises here."""
        waiter = asyncio.ensure_future(asyncio.sleep(seconds) if seconds is not None else arrived.wait())
        try:
            await asyncio.wait({waiter, load}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
        if load.done():
            load.result()  # a sender's unexpected exception
            raise RuntimeError("the load stopped before the level was measured")

    async def close_window(start: float) -> float:
        """The end of the window that starts at ``start``."""
        deadline = start + duration_s
        await pause(max(deadline - time.perf_counter(), 0.0))
        while True:
            after = [s for s in samples if s.end > start]
            if sum(s.end <= deadline for s in after) >= min_requests:
                return deadline
            if len(after) >= min_requests:
                return after[min_requests - 1].end
            arrived.clear()
            await pause(None)

    windows: list[Window] = []
    try:
        start = time.perf_counter() + warmup_s
        await pause(warmup_s)
        while True:
            end = await close_window(start)
            inside = [s for s in _inside(samples, start, end, lambda s: s.end) if s.error is None]
            mean = float(np.mean([s.latency_ms for s in inside])) if inside else float("nan")
            windows.append(Window(start, end, len(inside) / (end - start), mean))
            if measurement_done(windows, stability_percentage, max_trials):
                break
            start = end
    except asyncio.CancelledError:  # interrupted: drop the frames in flight rather than wait for them
        load.cancel()
        raise
    finally:
        stopping = True
        if not load.done():
            await load

    merged = windows[-STABILITY_WINDOWS:]
    first, last = merged[0].start, merged[-1].end
    result = summarize(
        _inside(samples, first, last, lambda s: s.end),
        None if request_rate is not None else concurrency,
        len(drivers),
        last - first,
        _inside(sends, first, last, lambda s: s.at),
        request_rate,
    )
    result.windows = len(windows)
    result.stable = stability_verdict(windows, stability_percentage, max_trials)
    result.window_fps = [w.fps for w in windows]
    result.window_latency_ms = [w.latency_ms for w in windows]
    return result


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
    *,
    request_rates: Sequence[float] | None = None,
    stability_percentage: float = 10.0,
    max_trials: int = 1,
) -> tuple[dict, list[LevelResult]]:
    """Register ``streams`` streams, run every level (the concurrency ``levels``, or with
    ``request_rates`` those rates instead), remove the streams; the model info and the levels'
    figures. ``max_trials`` windows at most per level (1 by default here, one window; the
    command's default is 10). A server that cannot tell its model (an error answer) raises
    ServerError."""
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
        name = "concurrency" if request_rates is None else "request_rate"
        try:
            values = levels if request_rates is None else request_rates
            bar = tqdm(values, desc="loadtest", unit="level", disable=not progress)
            for value in bar:
                bar.set_postfix({name: value})
                concurrency, rate = (value, None) if request_rates is None else (None, value)
                level = await run_level(
                    client,
                    drivers,
                    frames,
                    concurrency,
                    duration_s,
                    warmup_s,
                    options,
                    min_requests,
                    request_rate=rate,
                    stability_percentage=stability_percentage,
                    max_trials=max_trials,
                )
                results.append(level)
                bar.set_postfix({name: value, "fps": f"{level.fps:.2f}", "errors": level.error_count})
        finally:
            for driver in drivers:  # leave the server's stream table as it was
                try:
                    await client.delete(driver.stream_id)
                except (ServerError, httpx.TransportError):
                    pass
    return info, results


def stability_warnings(results: Sequence[LevelResult], percentage: float) -> list[str]:
    """One line for each level whose last windows did not agree (``stable`` False)."""
    lines = []
    for r in results:
        if r.stable is not False:
            continue
        kind = "concurrency" if r.request_rate is None else "request rate"
        last = slice(-STABILITY_WINDOWS, None)
        fps = ", ".join(f"{v:.2f}" for v in r.window_fps[last])
        latency = ", ".join(_ms(v) for v in r.window_latency_ms[last])
        lines.append(
            f"warning: {kind} {r.label} is not stable: after {r.windows} windows the last {STABILITY_WINDOWS} "
            f"differ by more than {percentage:g}% (frames/s {fps}; mean latency ms {latency}); its figures "
            "are those windows merged (a longer --duration, or more --max-trials, may settle it)"
        )
    return lines


def _ms(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.1f}"


def print_table(results: Sequence[LevelResult], title: str = "loadtest") -> None:
    from rich.console import Console
    from rich.table import Table

    rate_mode = any(r.request_rate is not None for r in results)
    table = Table(title=title)
    columns = ["rate" if rate_mode else "concurrency", "frames/s"]
    columns += ["sent/s", "delayed"] if rate_mode else []
    columns += ["mean", "std", "p50", "p90", "p95", "p99", "max"]
    columns += ["decode", "queue", "infer", "post", "server", "client", "batch", "errors", "windows", "stable"]
    for column in columns:
        table.add_column(column, justify="right")
    for r in results:
        lat, srv = r.latency_ms, r.server_ms
        errors = " ".join(f"{k}:{v}" for k, v in sorted(r.errors.items())) or "0"
        sending = [f"{r.achieved_rate:.2f}", str(r.delayed)] if rate_mode else []
        table.add_row(
            r.label,
            f"{r.fps:.2f}",
            *sending,
            *[_ms(lat[k]) for k in ("mean", "std", "p50", "p90", "p95", "p99", "max")],
            *[_ms(srv[k]) for k in SPLIT],
            _ms(r.client_overhead_ms),
            "-" if math.isnan(r.batch_size) else f"{r.batch_size:.2f}",
            errors,
            str(r.windows),
            "-" if r.stable is None else "yes" if r.stable else "NO",
        )
    console = Console()
    if not console.is_terminal:  # a file or a pipe: the whole table, not squeezed into 80 columns
        console = Console(width=220)
    console.print(table)
    print("latencies in ms; server split: mean timing_ms of the answers; client: latency minus server total")
    if rate_mode:
        print("rate: target frames/s; sent/s: achieved; delayed: sends that waited for a free stream")


def write_csv(path: str | Path, results: Sequence[LevelResult], csv_format: str = "native") -> None:
    """One row per level: ``native`` (every figure, in the order measured) or ``perf_analyzer``
    (``perf_analyzer -f``'s columns, sorted by increasing Inferences/Second)."""
    if csv_format == "native":
        rows = [r.row() for r in results]
        fieldnames = list(rows[0]) if rows else ["concurrency"]
    elif csv_format == "perf_analyzer":
        rate_mode = any(r.request_rate is not None for r in results)
        ordered = sorted(results, key=lambda r: r.fps)  # stable: ties keep the order measured
        rows = [r.perf_analyzer_row() for r in ordered]
        fieldnames = ["Request Rate" if rate_mode else "Concurrency", *PERF_ANALYZER_COLUMNS]
    else:
        raise ValueError(f"unknown CSV format {csv_format!r}; the formats are {', '.join(CSV_FORMATS)}")
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames)
        writer.writeheader()
        writer.writerows(rows)


def write_json(path: str | Path, info: dict, results: Sequence[LevelResult], settings: dict) -> None:
    body = {"settings": settings, "model": info, "levels": [_nan_to_none(asdict(r)) for r in results]}
    Path(path).write_text(json.dumps(body, indent=2, allow_nan=False) + "\n")


def _nan_to_none(value):
    """NaN (the figures of a level without answers) is not JSON: null instead."""
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nan_to_none(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


# --- perf_analyzer's input data -------------------------------------------------------------------


def perf_analyzer_input_data(info: dict, streams: int = 4, steps: int = 20, seed: int = 0) -> dict:
    """An ``--input-data`` JSON for ``perf_analyzer -m drivemamba`` (the module docstring's recipe):
    ``streams`` data streams (one per sequence perf_analyzer plays at once) of ``steps`` requests,
    each with all the model's KServe v2 inputs (``server/kserve.py``): the images raw uint8
    [1, cameras, 3, H, W] in base64, the pose and timestamp of a vehicle driving forward (0.5 s
    apart, increasing along the stream), the CAN bus, the command ``straight`` (2) and the rig.
    ``info`` is the server's ``GET /v1/model``."""
    if streams < 1 or steps < 1:
        raise ValueError(f"streams and steps must be at least 1, got {streams} and {steps}")
    cameras, width, height = info["cameras"], info["image_width"], info["image_height"]
    rig = rig_for(cameras, width, height)
    intrinsics = np.stack([rig[c][0] for c in cameras]).astype(np.float32)[None]
    cam_to_ego = np.stack([rig[c][1] for c in cameras]).astype(np.float32)[None]
    pictures = synthetic_arrays(cameras, width, height, min(steps, 4), seed)  # a few, reused along the streams
    images = [
        base64.b64encode(np.ascontiguousarray(p.transpose(0, 3, 1, 2)[None]).tobytes()).decode() for p in pictures
    ]
    data = []
    for driver in make_drivers(streams, info["can_bus_dim"], seed, prefix="pa"):
        stream = []
        for k in range(steps):
            timestamp, pose, can_bus = driver.next_meta()
            stream.append(
                {
                    "images": {"b64": images[k % len(images)]},
                    "ego_to_global": np.asarray(pose, np.float64).ravel().tolist(),
                    "timestamp": [float(timestamp)],
                    "can_bus": np.asarray(can_bus, np.float32).ravel().tolist(),
                    "command": [2],
                    "intrinsics": intrinsics.ravel().tolist(),
                    "cam_to_ego": cam_to_ego.ravel().tolist(),
                }
            )
        data.append(stream)
    return {"data": data}


async def write_perf_analyzer_input_data(
    url: str,
    path: str | Path,
    streams: int = 4,
    steps: int = 20,
    seed: int = 0,
    token: str | None = None,
    verify: bool | str = True,
    timeout_s: float = 60.0,
) -> dict:
    """Ask the server for its model and write ``perf_analyzer_input_data`` for it to ``path``; the model info."""
    async with AsyncDriveMambaClient(url, token=token, timeout=timeout_s, retries=0, verify=verify) as client:
        info = await client.model()
    Path(path).write_text(json.dumps(perf_analyzer_input_data(info, streams, steps, seed)) + "\n")
    return info
