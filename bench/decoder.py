"""``drivemamba bench decoder``: the unified Mamba decoder against attention as the token counts grow.

The paper claims its Mamba decoder is 3.2x faster than a Transformer decoder and needs 68.8% less
GPU memory when the input resolution grows. This suite measures that claim on this machine: one
decoder block of each kind, with the same config (the ``tiny`` variant's width 256, 3407 task
tokens, the same FFN):

- ``mamba``: ``model.drivemamba.DecoderBlock`` (serialisation orders, VCL over task + sensor
  tokens, LTF over task + memory tokens, TRM over task tokens, FFN), the scan on the fastest
  backend (``auto``: the native C kernel on the CPU);
- ``attention``: ``model.transformer_decoder.TransformerDecoderBlock`` (DriveTransformer's task
  self-attention, sensor cross-attention and temporal cross-attention, FFN) through torch's
  ``scaled_dot_product_attention``.

Two sweeps: the image resolution (six cameras at stride 16, from 128x352 = 1056 sensor tokens to
704x1920 = 31680) with the variant's memory, and the memory length (frames x top-K slots, 1k to
16k) at the variant's resolution.

One block, not a stack of the variant's depth: every block of either decoder has the same shapes,
so a stack costs depth times one block for both kinds and the ratios stay the same, while one
block lets the sweep reach ~30k tokens in the suite's time. Both blocks run their ``forward`` in
eval mode without gradients at batch 1; the task heads and position embeddings, the same for both,
are left out. Latency: the median of ``repeats`` calls after ``warmup`` calls.

Peak memory: every (kind, size) runs in a fresh process, forked from a server process that has
imported torch and the model code once (``multiprocessing``'s forkserver, so a size costs no
interpreter start). The process builds the block, runs it once on a handful of tokens (so that
one-time costs such as loading the native kernel and starting the thread pool are not counted),
makes the inputs and runs the timed calls. Then it measures one more call: glibc is told to serve
every allocation of 128 KiB or more by its own mmap (``mallopt(M_MMAP_THRESHOLD)``, which also stops
the threshold from growing) and to return its free heap (``malloc_trim``), so that memory the timed
calls freed but kept resident cannot hide this call's allocations; the resident-set high-water mark
is reset to the current RSS (``/proc/self/clear_refs``); the peak is the high-water mark after the
call (``getrusage(RUSAGE_SELF).ru_maxrss``) minus that RSS: the most memory the forward pass
touched above the block and its inputs, whoever allocated it (torch's CPU allocator keeps no
cache). The timed calls run with the allocator's defaults, as a user's would. Without glibc or
the reset (not Linux), the baseline is the high-water mark before that call, which a fresh
process keeps close to the RSS.
"""

from __future__ import annotations

import ctypes
import gc
import multiprocessing
import resource
import statistics
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from drivemamba.core.config import DriveMambaConfig

KINDS = ("mamba", "attention")
PAPER_SPEEDUP, PAPER_MEMORY_SAVING = 3.2, 0.688  # the paper's Fig. "comparisons" (GPU)


def build_block(kind: str, cfg: DriveMambaConfig) -> nn.Module:
    """A decoder block of ``kind`` ('mamba' or 'attention') for ``cfg``, in eval mode."""
    if kind == "mamba":
        from drivemamba.model.drivemamba import DecoderBlock

        return DecoderBlock(cfg, 0).eval()
    if kind == "attention":
        from drivemamba.model.transformer_decoder import TransformerDecoderBlock

        return TransformerDecoderBlock(cfg).eval()
    raise ValueError(f"unknown decoder kind {kind!r}; choose from {KINDS}")


def decoding_parameters(block: nn.Module) -> int:
    """Parameters of the block's mixing layers and FFN (the Mamba block's task heads and position
    projection, which the attention block would need alike, are not counted)."""
    left_out = [module for name, module in block.named_children() if name in ("heads", "position")]
    skip = {id(p) for module in left_out for p in module.parameters()}
    return sum(p.numel() for p in block.parameters() if id(p) not in skip)


def decoder_inputs(
    cfg: DriveMambaConfig, batch: int, sensor_tokens: int, memory_frames: int, seed: int = 0
) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Tensor], dict[str, Tensor]]:
    """The arguments of a decoder block's forward: random task and sensor tokens with points spread
    over the detection range, and a full memory of ``memory_frames`` x top-K slots (a stream in its
    steady state). Built in place, so that making them leaves no transient peak behind."""
    g = torch.Generator().manual_seed(seed)
    c = cfg.embed_dim
    n_task = cfg.num_agent_queries + cfg.num_map_queries + 1 + cfg.num_waypoints
    slots = memory_frames * cfg.memory_topk
    x_min, x_max, y_min, y_max = cfg.detection_range

    def points(n: int) -> Tensor:
        p = torch.rand(batch, n, 3, generator=g)
        p[..., 0].mul_(x_max - x_min).add_(x_min)
        p[..., 1].mul_(y_max - y_min).add_(y_min)
        return p

    task = torch.randn(batch, n_task, c, generator=g)
    task_pos = torch.randn(batch, n_task, c, generator=g)
    task_xy = points(n_task)[..., :2].contiguous()
    waypoint_xy = torch.cumsum(torch.rand(batch, cfg.num_waypoints, 2, generator=g), dim=1)
    sensor = {
        "tokens": torch.randn(batch, sensor_tokens, c, generator=g),
        "pos": torch.randn(batch, sensor_tokens, c, generator=g),
        "points": points(sensor_tokens),
    }
    memory = {
        "content": torch.randn(batch, slots, c, generator=g),
        "pos": torch.randn(batch, slots, c, generator=g),
        "position": points(slots),
        "valid": torch.ones(batch, slots, dtype=torch.bool),
        "frame": torch.arange(1, memory_frames + 1).repeat_interleave(cfg.memory_topk).expand(batch, -1).contiguous(),
    }
    return task, task_pos, task_xy, waypoint_xy, sensor, memory


# ----------------------------------------------------------------------------- one size, one process


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def release_free_heap() -> None:
    """glibc: serve allocations of 128 KiB and up by mmap from now on (freed ones leave the RSS at
    once) and give the free heap back to the kernel. Elsewhere: nothing."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 128 * 1024)  # M_MMAP_THRESHOLD; setting it also fixes it (no dynamic growth)
        libc.malloc_trim(0)
    except (OSError, AttributeError):
        pass


def reset_peak_rss() -> int:
    """Bytes resident now, after resetting the high-water mark to it; where the kernel does not
    allow that, the high-water mark so far (see the module docstring)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return _status_kib("VmRSS") * 1024
    except (OSError, KeyError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def peak_rss() -> int:
    """The resident-set high-water mark in bytes (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def measure_here(
    kind: str, variant: str, sensor_tokens: int, memory_frames: int, repeats: int, warmup: int, threads: int
) -> dict:
    """Time one block on one size in this process: {"seconds": [...], "peak_bytes", "parameters"}.
    Meant for a fresh process (``measure``), so that the peak is this size's alone."""
    if threads:
        torch.set_num_threads(threads)
    cfg = DriveMambaConfig.variant(variant)
    torch.manual_seed(0)
    block = build_block(kind, cfg)
    with torch.no_grad():
        block(*decoder_inputs(cfg, 1, 64, 1, seed=1))  # one-time costs: kernel loading, thread pool
        inputs = decoder_inputs(cfg, 1, sensor_tokens, memory_frames)
        seconds = []
        for _ in range(warmup + repeats):
            start = time.perf_counter()
            block(*inputs)
            seconds.append(time.perf_counter() - start)
        gc.collect()
        release_free_heap()
        baseline = reset_peak_rss()
        block(*inputs)
        peak = peak_rss()
    return {
        "seconds": seconds[warmup:],
        "peak_bytes": max(0, peak - baseline),
        "parameters": decoding_parameters(block),
    }


@dataclass
class Point:
    """One size of a sweep."""

    sweep: str  # "image" or "memory"
    height: int
    width: int
    memory_frames: int
    sensor_tokens: int
    memory_slots: int


@dataclass
class Result:
    point: Point
    kind: str
    seconds: float  # median per forward
    peak_bytes: int
    parameters: int


def fresh_processes() -> ProcessPoolExecutor:
    """An executor that runs every task in a new process forked from a preloaded server."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["drivemamba.bench.decoder", "drivemamba.model.drivemamba"])
    return ProcessPoolExecutor(max_workers=1, mp_context=context, max_tasks_per_child=1)


def measure(
    pool: ProcessPoolExecutor, point: Point, kind: str, variant: str, repeats: int, warmup: int, threads: int
) -> Result:
    """``measure_here`` for one point in a fresh process of ``pool``."""
    answer = pool.submit(
        measure_here, kind, variant, point.sensor_tokens, point.memory_frames, repeats, warmup, threads
    ).result()
    return Result(point, kind, statistics.median(answer["seconds"]), answer["peak_bytes"], answer["parameters"])


# ----------------------------------------------------------------------------- the sweeps, the table, the plot


def parse_resolution(text: str) -> tuple[int, int]:
    """'256x704' -> (256, 704)."""
    height, _, width = text.lower().partition("x")
    return int(height), int(width)


def sweep_points(variant: str, resolutions: Sequence[str], memory_frames: Sequence[int]) -> list[Point]:
    """The image sweep (at the variant's memory) and the memory sweep (at the variant's resolution)."""
    base = DriveMambaConfig.variant(variant)
    points = []
    for text in resolutions:
        height, width = parse_resolution(text)
        cfg = DriveMambaConfig.variant(variant, image_height=height, image_width=width)
        points.append(Point("image", height, width, base.memory_frames, cfg.num_sensor_tokens, base.memory_slots))
    for frames in memory_frames:
        points.append(
            Point(
                "memory",
                base.image_height,
                base.image_width,
                frames,
                base.num_sensor_tokens,
                frames * base.memory_topk,
            )
        )
    return points


def plot(results: list[Result], path: Path, title: str) -> None:
    from matplotlib.figure import Figure

    sweeps = [s for s in ("image", "memory") if any(r.point.sweep == s for r in results)]
    fig = Figure(figsize=(11, 4 * len(sweeps)), layout="constrained")
    axes = fig.subplots(len(sweeps), 2, squeeze=False)
    for row, sweep in zip(axes, sweeps, strict=True):
        for kind, marker in zip(KINDS, "os", strict=True):
            rs = [r for r in results if r.point.sweep == sweep and r.kind == kind]
            x = [r.point.sensor_tokens if sweep == "image" else r.point.memory_slots for r in rs]
            row[0].plot(x, [r.seconds * 1e3 for r in rs], marker=marker, label=kind)
            mib = [r.peak_bytes / 2**20 if r.peak_bytes else float("nan") for r in rs]  # 0 has no log
            row[1].plot(x, mib, marker=marker, label=kind)
        for ax, ylabel in zip(row, ("latency (ms, median)", "peak memory above inputs (MiB)"), strict=True):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("sensor tokens" if sweep == "image" else "memory slots")
            ax.set_ylabel(ylabel)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend()
    fig.suptitle(title)
    fig.savefig(path, dpi=110)


def run(
    variant: str,
    resolutions: Sequence[str],
    memory_frames: Sequence[int],
    repeats: int,
    warmup: int,
    out: Path | None = None,
) -> int:
    from rich.table import Table
    from tqdm import tqdm

    from drivemamba.bench.report import png_path, show

    threads = torch.get_num_threads()
    points = sweep_points(variant, resolutions, memory_frames)
    results: list[Result] = []
    bar = tqdm(total=len(points) * len(KINDS), desc="bench decoder", unit="run", file=sys.stderr)
    with fresh_processes() as pool, bar:
        for point in points:
            for kind in KINDS:  # side by side: the two kinds of one size run back to back
                bar.set_postfix_str(f"{kind} {point.sweep} {point.sensor_tokens}+{point.memory_slots}")
                results.append(measure(pool, point, kind, variant, repeats, warmup, threads))
                bar.update()

    cfg = DriveMambaConfig.variant(variant)
    n_task = cfg.num_agent_queries + cfg.num_map_queries + 1 + cfg.num_waypoints
    params = {r.kind: r.parameters for r in results}
    title = (
        f"decoder block, {variant} widths (C {cfg.embed_dim}, {n_task} task tokens), batch 1, {threads} threads: "
        f"mamba {params.get('mamba', 0) / 1e6:.2f}M, attention {params.get('attention', 0) / 1e6:.2f}M parameters"
    )
    table = Table(title=title)
    for column in ("sweep", "image", "sensor tokens", "memory slots", "mamba ms", "attention ms", "attn / mamba"):
        table.add_column(column, justify="right")
    for column in ("mamba MiB", "attention MiB", "attn / mamba "):
        table.add_column(column, justify="right")
    by_point: dict[int, dict[str, Result]] = {}
    for r in results:
        by_point.setdefault(id(r.point), {})[r.kind] = r
    for point in points:
        m, a = by_point[id(point)]["mamba"], by_point[id(point)]["attention"]
        table.add_row(
            point.sweep,
            f"{point.height}x{point.width}",
            str(point.sensor_tokens),
            str(point.memory_slots),
            f"{m.seconds * 1e3:.0f}",
            f"{a.seconds * 1e3:.0f}",
            f"{a.seconds / m.seconds:.2f}x",
            f"{m.peak_bytes / 2**20:.0f}",
            f"{a.peak_bytes / 2**20:.0f}",
            f"{a.peak_bytes / max(m.peak_bytes, 1):.2f}x",
        )
    notes = []
    for sweep in ("image", "memory"):
        largest = [p for p in points if p.sweep == sweep]
        if largest:
            m, a = by_point[id(largest[-1])]["mamba"], by_point[id(largest[-1])]["attention"]
            saving = 1 - m.peak_bytes / max(a.peak_bytes, 1)
            notes.append(
                f"largest {sweep} size ({largest[-1].sensor_tokens} sensor tokens, {largest[-1].memory_slots} memory "
                f"slots): attention takes {a.seconds / m.seconds:.2f}x mamba's time (paper: {PAPER_SPEEDUP}x); "
                f"mamba needs {100 * abs(saving):.1f}% {'less' if saving >= 0 else 'more'} peak memory than attention "
                f"(paper: {100 * PAPER_MEMORY_SAVING:.1f}% less, on a GPU)"
            )
    show(table, out, "decoder", notes)
    path = png_path(out, "decoder")
    if path is not None:
        plot(results, path, title.split(":")[0])
    return 0
