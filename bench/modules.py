"""``drivemamba bench modules``: per-module forward time of a variant (the paper's runtime table).

The model runs a few frames of one stream (memory filling up), in eval mode, with a
``SectionTimer`` installed; the table gives each section's mean milliseconds per frame over the
timed frames and its share of the total. Sections: backbone, depth (branch and 3D points),
embeddings, memory (MLN, re-projection, push), serialisation (orders, gather, scatter), VCL,
LTF, TRM, FFN and heads.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import torch

from drivemamba.core.config import DriveMambaConfig
from drivemamba.model.drivemamba import DriveMamba, example_frame
from drivemamba.model.profiling import SectionTimer

ORDER = ("backbone", "depth", "embeddings", "memory", "serialisation", "vcl", "ltf", "trm", "ffn", "heads")


def measure(variant: str, frames: int, warmup: int, **overrides) -> tuple[dict[str, float], float, int]:
    """(mean ms per section, mean total ms per frame, parameter count) for one variant."""
    cfg = DriveMambaConfig.variant(variant, **overrides)
    torch.manual_seed(0)
    model = DriveMamba(cfg).eval()
    state = model.initial_state(1)
    sections: dict[str, float] = defaultdict(float)
    total = 0.0
    with torch.no_grad():
        for k in range(warmup + frames):
            frame = example_frame(cfg, 1, seed=k)
            with SectionTimer() as timer:
                start = time.perf_counter()
                _, state = model(frame, state)
                elapsed = time.perf_counter() - start
            if k >= warmup:
                total += elapsed
                for name, seconds in timer.seconds.items():
                    sections[name] += seconds
    params = sum(p.numel() for p in model.parameters())
    return {n: s * 1e3 / frames for n, s in sections.items()}, total * 1e3 / frames, params


def plot(results: dict[str, tuple[dict[str, float], float, int]], path: Path, title: str) -> None:
    """One horizontal bar per variant, split into its sections (ms per frame)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 2.2 + 0.8 * len(results)), layout="constrained")
    ax = fig.subplots()
    variants = list(results)
    left = [0.0] * len(variants)
    for name in ORDER:
        widths = [results[v][0].get(name, 0.0) for v in variants]
        ax.barh(variants, widths, left=left, label=name)
        left = [a + b for a, b in zip(left, widths, strict=True)]
    ax.set(xlabel="ms per frame", title=title)
    fig.legend(loc="outside lower center", ncols=5, fontsize="small")
    fig.savefig(path, dpi=110)


def run(variants: Sequence[str], frames: int, warmup: int, out: Path | None = None) -> int:
    from rich.table import Table

    from drivemamba.bench.report import png_path, show

    results = {v: measure(v, frames, warmup) for v in variants}
    table = Table(title=f"forward time per module, batch 1, eager, {torch.get_num_threads()} threads (ms / frame)")
    table.add_column("module")
    for v in variants:
        cfg = DriveMambaConfig.variant(v)
        table.add_column(f"{v} {cfg.image_height}x{cfg.image_width}", justify="right")
    for name in ORDER:
        cells = []
        for v in variants:
            sections, total, _ = results[v]
            ms = sections.get(name, 0.0)
            cells.append(f"{ms:.1f} ({100 * ms / total:.0f}%)")
        table.add_row(name, *cells)
    table.add_row("total", *[f"{results[v][1]:.1f}" for v in variants])
    table.add_row("frames / s", *[f"{1e3 / results[v][1]:.2f}" for v in variants])
    table.add_row("parameters", *[f"{results[v][2] / 1e6:.1f}M" for v in variants])
    show(table, out, "modules")
    path = png_path(out, "modules")
    if path is not None:
        plot(results, path, f"forward time per module, batch 1, eager, {torch.get_num_threads()} threads")
    return 0
