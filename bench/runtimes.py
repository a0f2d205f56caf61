"""``drivemamba bench runtimes``: torch eager, torch.compile and onnxruntime per frame, side by side.

For each variant, one randomly initialised model (seeded) runs the same stream of example
frames through every runtime, one runtime after the other in one process; the table gives
the median milliseconds per frame after a warm-up, and each runtime's speed-up over torch
eager. onnxruntime runs two exports: the plain-operations scan (stock onnxruntime) and the fused scan
node (``export.fused_scan``). The ONNX files are exported once per variant, seed and scan and cached under
``~/.cache/drivemamba/onnx`` (``$DRIVEMAMBA_CACHE_DIR``; ``export.onnx_export.cached_export``), since export
takes minutes; the note under the table says how long getting the files took (a cold cache: the
exports; a warm one: about nothing), so that a suite's time can be told apart from a first export's.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from drivemamba.core.config import DriveMambaConfig
from drivemamba.export.onnx_export import cached_export
from drivemamba.export.runtime import OnnxRuntime, Runtime, TorchRuntime
from drivemamba.model.drivemamba import DriveMamba, example_frame


def time_runtime(runtime: Runtime, frames: int, warmup: int) -> float:
    """Median seconds per frame over ``frames`` streamed frames, after ``warmup`` frames."""
    cfg = runtime.config
    state = runtime.initial_state(1)
    times = []
    for k in range(warmup + frames):
        frame = {n: t.numpy() for n, t in example_frame(cfg, 1, seed=k).items()}
        start = time.perf_counter()
        _, state = runtime.step(frame, state)
        if k >= warmup:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def plot(rows: list[tuple[str, dict[str, float]]], path: Path, title: str) -> None:
    """Milliseconds per frame, one group of bars per variant, one bar per runtime."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    names = list(rows[0][1])
    width = 0.8 / len(names)
    for k, name in enumerate(names):
        xs = [i + (k - (len(names) - 1) / 2) * width for i in range(len(rows))]
        ax.bar(xs, [seconds[name] * 1e3 for _, seconds in rows], width, label=name)
    ax.set_xticks(range(len(rows)), [variant for variant, _ in rows])
    ax.set(ylabel="ms per frame (median)", title=title)
    ax.legend(fontsize="small")
    fig.savefig(path, dpi=110)


def run(
    variants: Sequence[str], frames: int, warmup: int, compile: bool, seed: int = 0, out: Path | None = None
) -> int:
    from rich.table import Table

    from drivemamba.bench.report import png_path, show

    threads = torch.get_num_threads()
    rows = []
    export_seconds = 0.0
    for variant in variants:
        torch.manual_seed(seed)
        model = DriveMamba(DriveMambaConfig.variant(variant)).eval()
        runtimes: dict[str, Runtime] = {"torch eager": TorchRuntime(model)}
        if compile:
            runtimes["torch.compile"] = TorchRuntime(model, compile=True)
        for scan in ("plain", "fused"):
            start = time.perf_counter()
            onnx_file = cached_export(model, f"{variant}-random-{seed}", scan)
            export_seconds += time.perf_counter() - start
            runtimes[f"onnxruntime ({scan} scan)"] = OnnxRuntime(onnx_file, threads)
        seconds = {name: time_runtime(rt, frames, warmup) for name, rt in runtimes.items()}
        rows.append((variant, seconds))
    title = f"runtimes, batch 1, {threads} threads: median ms per frame (x torch eager)"
    table = Table(title=title)
    table.add_column("variant")
    names = list(rows[0][1])
    for name in names:
        table.add_column(name, justify="right")
    for variant, seconds in rows:
        eager = seconds["torch eager"]
        table.add_row(variant, *[f"{seconds[n] * 1e3:.0f} ({eager / seconds[n]:.2f}x)" for n in names])
    show(table, out, "runtimes", [f"ONNX files from the cache or exported: {export_seconds:.0f} s"])
    path = png_path(out, "runtimes")
    if path is not None:
        plot(rows, path, f"runtimes, batch 1, {threads} threads")
    return 0
