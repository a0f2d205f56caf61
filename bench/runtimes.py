"""``drivemamba bench runtimes``: torch eager, torch.compile and onnxruntime per frame, side by side.

For each variant, one randomly initialised model (seeded) runs the same stream of example
frames through every runtime, one runtime after the other in one process; the table gives
the median milliseconds per frame after a warm-up, and each runtime's speed-up over torch
eager. onnxruntime runs two exports: the plain-operations scan (stock onnxruntime) and the fused scan
node (``export.fused_scan``). The ONNX files are exported once per variant, seed and scan and cached under
``~/.cache/drivemamba/onnx`` (``$DRIVEMAMBA_CACHE_DIR``; ``export.onnx_export.cached_export``), since export
takes minutes.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence

import torch

from drivemamba.export.onnx_export import cached_export
from drivemamba.export.runtime import OnnxRuntime, Runtime, TorchRuntime
from drivemamba.model.config import DriveMambaConfig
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


def run(variants: Sequence[str], frames: int, warmup: int, compile: bool, seed: int = 0) -> int:
    from rich.console import Console
    from rich.table import Table

    threads = torch.get_num_threads()
    rows = []
    for variant in variants:
        torch.manual_seed(seed)
        model = DriveMamba(DriveMambaConfig.variant(variant)).eval()
        runtimes: dict[str, Runtime] = {"torch eager": TorchRuntime(model)}
        if compile:
            runtimes["torch.compile"] = TorchRuntime(model, compile=True)
        for scan in ("plain", "fused"):
            onnx_file = cached_export(model, f"{variant}-random-{seed}", scan)
            runtimes[f"onnxruntime ({scan} scan)"] = OnnxRuntime(onnx_file, threads)
        seconds = {name: time_runtime(rt, frames, warmup) for name, rt in runtimes.items()}
        rows.append((variant, seconds))
    table = Table(title=f"runtimes, batch 1, {threads} threads: median ms per frame (x torch eager)")
    table.add_column("variant")
    names = list(rows[0][1])
    for name in names:
        table.add_column(name, justify="right")
    for variant, seconds in rows:
        eager = seconds["torch eager"]
        table.add_row(variant, *[f"{seconds[n] * 1e3:.0f} ({eager / seconds[n]:.2f}x)" for n in names])
    Console().print(table)
    return 0
