"""``drivemamba bench scan``: the selective-scan backends side by side.

For each sequence length, every usable backend runs the same Mamba-shaped call (D, z,
delta_bias and softplus all on) in one process, one after the other; the table gives the best
of a few repeats, the speed-up over ``reference`` and the decays computed per second
(batch * d * L * N exponentials per call). The reference is a Python loop over time, so it runs
on a prefix of each sequence and is extrapolated linearly (its cost per step does not depend
on L).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from drivemamba.model.ssm import available_backends, selective_scan


@dataclass
class ScanTiming:
    length: int
    backend: str
    seconds: float  # per call, for the full length (extrapolated for the reference)
    measured_length: int  # the length actually run

    def exps_per_second(self, batch: int, d: int, n: int) -> float:
        return batch * d * self.length * n / self.seconds


def _best_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up: first-use compilation, allocator, caches
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def make_inputs(batch: int, d: int, length: int, n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Inputs shaped and scaled like a Mamba layer's (A = -(1..N), dt around 1e-3..0.1)."""
    g = torch.Generator().manual_seed(seed)
    return {
        "u": torch.randn(batch, d, length, generator=g),
        "delta": torch.randn(batch, d, length, generator=g) * 0.5,
        "A": -torch.arange(1, n + 1, dtype=torch.float32).repeat(d, 1),
        "B": torch.randn(batch, n, length, generator=g),
        "C": torch.randn(batch, n, length, generator=g),
        "D": torch.ones(d),
        "z": torch.randn(batch, d, length, generator=g),
        "delta_bias": torch.log(torch.expm1(torch.rand(d, generator=g) * 0.099 + 0.001)),
    }


def measure(
    lengths: Sequence[int], d: int, n: int, batch: int, reference_prefix: int, repeats: int
) -> list[ScanTiming]:
    timings = []
    backends = [b for b in available_backends() if b != "cuda"]
    for length in lengths:
        full = make_inputs(batch, d, length, n)
        for backend in backends:
            run_length = min(length, reference_prefix) if backend == "reference" else length
            inputs = {k: (v[..., :run_length] if v.dim() == 3 else v) for k, v in full.items()}
            reps = 1 if backend == "reference" else repeats

            def call(inputs=inputs, backend=backend) -> torch.Tensor:
                with torch.no_grad():
                    return selective_scan(**inputs, delta_softplus=True, backend=backend)

            seconds = _best_time(call, reps) * length / run_length
            timings.append(ScanTiming(length, backend, seconds, run_length))
    return timings


def print_table(timings: list[ScanTiming], d: int, n: int, batch: int, out: Path | None = None) -> None:
    from rich.table import Table

    from drivemamba.bench.report import show

    table = Table(title=f"selective scan, batch {batch}, d {d}, N {n}, {torch.get_num_threads()} threads")
    for column in ("L", "backend", "ms / call", "x reference", "x chunked", "G exp/s"):
        table.add_column(column, justify="right")
    by_key = {(t.length, t.backend): t for t in timings}
    for t in timings:
        ref = by_key.get((t.length, "reference"))
        chunked = by_key.get((t.length, "chunked"))
        note = " (extrapolated)" if t.measured_length < t.length else ""
        table.add_row(
            str(t.length),
            t.backend + note,
            f"{t.seconds * 1e3:.1f}",
            f"{ref.seconds / t.seconds:.1f}" if ref else "-",
            f"{chunked.seconds / t.seconds:.1f}" if chunked else "-",
            f"{t.exps_per_second(batch, d, n) / 1e9:.2f}",
        )
    show(table, out, "scan")


def plot(timings: list[ScanTiming], path: Path, title: str) -> None:
    """Milliseconds per call against L, one line per backend (log-log)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.subplots()
    for backend in dict.fromkeys(t.backend for t in timings):
        ts = [t for t in timings if t.backend == backend]
        label = backend + (" (extrapolated)" if any(t.measured_length < t.length for t in ts) else "")
        ax.plot([t.length for t in ts], [t.seconds * 1e3 for t in ts], marker="o", label=label)
    ax.set(xscale="log", yscale="log", xlabel="sequence length L", ylabel="ms per call", title=title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=110)


def run(
    lengths: Sequence[int], d: int, n: int, batch: int, reference_prefix: int, repeats: int, out: Path | None = None
) -> int:
    from drivemamba.bench.report import png_path

    timings = measure(lengths, d, n, batch, reference_prefix, repeats)
    print_table(timings, d, n, batch, out)
    path = png_path(out, "scan")
    if path is not None:
        plot(timings, path, f"selective scan, batch {batch}, d {d}, N {n}, {torch.get_num_threads()} threads")
    return 0
