"""``drivemamba bench server``: the server's frames per second against the runtime's, side by side.

One run measures, for one variant with random weights (default nano):

1. in process: the ``Runtime`` itself (``server.models.load_runtime``, the server's own loader)
   stepping one stream's frames back to back, no HTTP, no JPEG;
2. over HTTP: real servers (``python -m drivemamba.server`` subprocesses on 127.0.0.1, gRPC off),
   loaded by ``clients.loadtest`` with 1, 2, 4 and 8 streams, each stream one frame in flight
   (a fleet of N vehicles), once with batching off (``--max-batch 1``) and once with it on (the
   server's batching settings unless ``--max-batch`` / ``--max-queue-delay-ms`` say otherwise).

The table gives total frames per second, p50 latency and the mean batch size per stream count,
with the ratios batching on/off and HTTP/in-process; the plot (``--out DIR``: ``DIR/server.png``)
shows frames/s and p50 latency against streams. Both servers start together (their start-up is
most of the suite's fixed cost) and one idles while the other is measured; the runtime is timed
on its own once both are gone. ``bench --threads N`` sets the intra-op threads of both sides;
on a machine whose cores are busy with other work, pass ``--threads 1``: there, two threads
contending with another process made nano's step 13x slower (9.7 s against 0.75 s).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from drivemamba.engine.settings import EngineSettings

if TYPE_CHECKING:  # the client pulls in torch (its schemas): imported when the suite runs, not for --help
    from drivemamba.clients.loadtest import LevelResult

DEFAULT_STREAMS = (1, 2, 4, 8)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The suite's flags (``bench/commands.py`` adds ``--out`` and ``--threads``)."""
    defaults = EngineSettings()
    parser.add_argument("--variant", default="nano", help="model variant with random weights (default nano)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    parser.add_argument("--streams", type=int, nargs="+", default=list(DEFAULT_STREAMS), help="stream counts")
    parser.add_argument("--duration", type=float, default=10.0, help="measured seconds per level")
    parser.add_argument("--warmup", type=float, default=2.0, help="uncounted seconds before each level")
    parser.add_argument(
        "--max-batch", type=int, default=defaults.max_batch, help="the batching server's --max-batch (server default)"
    )
    parser.add_argument(
        "--max-queue-delay-ms",
        type=float,
        default=defaults.max_queue_delay_ms,
        help="the batching server's --max-queue-delay-ms (server default)",
    )


@dataclass
class ServerRun:
    """One server's levels: stream count -> the loadtest's figures."""

    label: str
    flags: dict[str, str]
    levels: dict[int, LevelResult]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve(flags: dict[str, str], log_path: Path) -> Iterator[tuple[str, subprocess.Popen]]:
    """A ``python -m drivemamba.server`` process on a free port (gRPC off): its URL, once started
    (``wait_ready`` waits for /readyz); terminated on exit."""
    port = _free_port()
    command = [sys.executable, "-m", "drivemamba.server", "--port", str(port), "--grpc-port", "0"]
    command += [x for kv in flags.items() for x in kv]
    env = {k: v for k, v in os.environ.items() if not k.startswith("DRIVEMAMBA_")}  # the flags say it all
    with open(log_path, "w") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        yield f"http://127.0.0.1:{port}", process
    finally:
        process.terminate()
        try:
            process.wait(30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def wait_ready(url: str, process: subprocess.Popen, log_path: Path, timeout_s: float = 300.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"the server exited:\n{log_path.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the server was not ready after {timeout_s:.0f} s:\n{log_path.read_text()[-3000:]}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.5)


def in_process_fps(variant: str, seed: int, threads: int | None, duration_s: float, warmup_frames: int = 2) -> float:
    """Frames per second of the runtime stepping one stream back to back for ``duration_s``."""
    from drivemamba.engine.models import load_runtime
    from drivemamba.model.drivemamba import example_frame

    runtime = load_runtime(EngineSettings(variant=variant, seed=seed, threads=threads))
    frames = [{n: t.numpy() for n, t in example_frame(runtime.config, 1, seed=k).items()} for k in range(4)]
    state = runtime.initial_state(1)
    for k in range(warmup_frames):
        _, state = runtime.step(frames[k % len(frames)], state)
    count, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < duration_s:
        _, state = runtime.step(frames[count % len(frames)], state)
        count += 1
    return count / elapsed


def measure_server(url: str, streams: Sequence[int], duration_s: float, warmup_s: float) -> dict[int, LevelResult]:
    """Total frames/s at each stream count: N streams, N frames in flight (one per stream)."""
    from drivemamba.clients.loadtest import run_loadtest

    levels = {}
    for n in streams:
        _, results = asyncio.run(run_loadtest(url, n, [n], duration_s, warmup_s, progress=False))
        levels[n] = results[0]
    return levels


def _number(value: float, form: str) -> str:
    return "-" if math.isnan(value) else form.format(value)


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}x" if a and b else "-"


def print_table(in_process: float, runs: Sequence[ServerRun], streams: Sequence[int], title: str, out: Path | None):
    from rich.table import Table

    from drivemamba.bench.report import show

    off, on = runs
    table = Table(title=title)
    columns = ["streams", "off: frames/s", "off: p50 ms", "on: frames/s", "on: p50 ms", "on: mean batch"]
    columns += ["on / off", "off / in-process", "on / in-process"]
    for column in columns:
        table.add_column(column, justify="right")
    table.add_row("in process (1)", f"{in_process:.2f}", *["-"] * (len(columns) - 2))
    for n in streams:
        a, b = off.levels[n], on.levels[n]
        table.add_row(
            str(n),
            f"{a.fps:.2f}",
            _number(a.latency_ms["p50"], "{:.0f}"),
            f"{b.fps:.2f}",
            _number(b.latency_ms["p50"], "{:.0f}"),
            _number(b.batch_size, "{:.2f}"),
            _ratio(b.fps, a.fps),
            _ratio(a.fps, in_process),
            _ratio(b.fps, in_process),
        )
    errors = {run.label: sum(level.error_count for level in run.levels.values()) for run in runs}
    notes = [
        "; ".join(f"{run.label}: {' '.join(f'{k} {v}' for k, v in run.flags.items())}" for run in runs),
        "HTTP at concurrency 1 against in process: "
        f"{_ratio(off.levels[min(streams)].fps, in_process)} (streams {min(streams)}, batching off)",
        f"errors: {errors}",
    ]
    show(table, out, "server", notes)


def plot(in_process: float, runs: Sequence[ServerRun], streams: Sequence[int], path: Path, title: str) -> None:
    """Frames/s and p50 latency against streams, batching off and on; the runtime's frames/s as a line."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.5), layout="constrained")
    fps_ax, lat_ax = fig.subplots(1, 2)
    for run in runs:
        fps_ax.plot(streams, [run.levels[n].fps for n in streams], marker="o", label=run.label)
        lat_ax.plot(streams, [run.levels[n].latency_ms["p50"] for n in streams], marker="o", label=run.label)
    fps_ax.axhline(in_process, color="grey", linestyle="--", label="in process (runtime, 1 stream)")
    fps_ax.set(xlabel="streams (one frame in flight each)", ylabel="total frames / s", title=title, ylim=(0, None))
    lat_ax.set(xlabel="streams", ylabel="p50 latency, ms", title="latency", ylim=(0, None))
    for ax in (fps_ax, lat_ax):
        ax.set_xscale("log", base=2)
        ax.set_xticks(list(streams), [str(n) for n in streams])
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.savefig(path, dpi=110)


def measure(
    variant: str = "nano",
    seed: int = 0,
    streams: Sequence[int] = DEFAULT_STREAMS,
    duration_s: float = 10.0,
    warmup_s: float = 2.0,
    max_batch: int = 4,
    max_queue_delay_ms: float = 2.0,
    threads: int | None = None,
) -> tuple[float, list[ServerRun]]:
    """The runtime's frames/s in process, and the two servers' levels (batching off, on)."""
    from tqdm import tqdm

    model = {"--variant": variant, "--seed": str(seed), "--warmup-frames": "2"}
    if threads:
        model["--threads"] = str(threads)
    limits = {"--max-streams": str(max(max(streams), 8)), "--max-queue": str(4 * max(streams))}
    batching = {"--max-batch": str(max_batch), "--max-queue-delay-ms": str(max_queue_delay_ms)}
    runs = [ServerRun("batching off", {"--max-batch": "1"}, {}), ServerRun("batching on", batching, {})]
    with tempfile.TemporaryDirectory(prefix="drivemamba-bench-server-") as tmp, contextlib.ExitStack() as stack:
        servers = []
        for k, server_run in enumerate(runs):  # both start at once: loading is most of their start-up
            log_path = Path(tmp) / f"server-{k}.log"
            servers.append((*stack.enter_context(serve({**model, **limits, **server_run.flags}, log_path)), log_path))
        steps = tqdm(total=1 + len(runs) * len(streams), desc="bench server", unit="level")
        for server_run, (url, process, log_path) in zip(runs, servers, strict=True):
            wait_ready(url, process, log_path)
            for n in streams:
                server_run.levels.update(measure_server(url, [n], duration_s, warmup_s))
                steps.update()
                steps.set_postfix(run=server_run.label, streams=n, fps=f"{server_run.levels[n].fps:.2f}")
        stack.close()  # the servers go before the runtime is timed on its own
        in_process = in_process_fps(variant, seed, threads, duration_s)
        steps.update()
        steps.close()
    return in_process, runs


def run(
    variant: str = "nano",
    seed: int = 0,
    streams: Sequence[int] = DEFAULT_STREAMS,
    duration_s: float = 10.0,
    warmup_s: float = 2.0,
    max_batch: int = 4,
    max_queue_delay_ms: float = 2.0,
    threads: int | None = None,
    out: Path | None = None,
) -> int:
    from drivemamba.bench.report import png_path

    streams = sorted(streams)
    in_process, runs = measure(variant, seed, streams, duration_s, warmup_s, max_batch, max_queue_delay_ms, threads)
    title = f"bench server: {variant} (random weights), {duration_s:g} s per level, total frames/s"
    print_table(in_process, runs, streams, title, out)
    path = png_path(out, "server")
    if path is not None:
        plot(in_process, runs, streams, path, f"{variant}: frames/s over HTTP")
    return 0
