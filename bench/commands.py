"""The ``drivemamba bench`` sub-command and its suites; ``bench all`` runs every suite at its defaults.

Each suite prints its table; with ``--out DIR`` it also writes the table as ``DIR/<suite>.md`` and
its plot as ``DIR/<suite>.png`` (``bench.report``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import os
import platform
import sys
import time
from pathlib import Path

# Suite name -> its parser (the suites' sub-parsers, filled by ``register``); ``bench all`` runs each
# registered suite with the defaults its parser gives. A suite sets ``run`` with ``set_defaults``.
_SUITES: dict[str, argparse.ArgumentParser] = {}

# The decoder suite's sweeps: six cameras at stride 16, from 1056 to 31680 sensor tokens; memory
# frames of the variant's top-K slots (tiny: 256), from 1024 to 16384.
DECODER_RESOLUTIONS = ["128x352", "256x704", "384x1056", "512x1408", "704x1920"]
DECODER_MEMORY_FRAMES = [4, 16, 64]


def _set_threads(args: argparse.Namespace) -> None:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)


def _scan(args: argparse.Namespace) -> int:
    from drivemamba.bench import scan

    return scan.run(args.lengths, args.d, args.n, args.batch, args.reference_prefix, args.repeats, args.out)


def _modules(args: argparse.Namespace) -> int:
    from drivemamba.bench import modules

    return modules.run(args.variants, args.frames, args.warmup, args.out)


def _runtimes(args: argparse.Namespace) -> int:
    from drivemamba.bench import runtimes

    return runtimes.run(args.variants, args.frames, args.warmup, args.compile, out=args.out)


def _decoder(args: argparse.Namespace) -> int:
    from drivemamba.bench import decoder

    return decoder.run(args.variant, args.resolutions, args.memory_frames, args.repeats, args.warmup, args.out)


def _server(args: argparse.Namespace) -> int:
    from drivemamba.bench import server

    return server.run(
        args.variant, args.seed, args.streams, args.duration, args.warmup, args.max_batch, args.max_queue_delay_ms,
        args.threads or None, args.out,
    )  # fmt: skip


class _Tee(io.TextIOBase):
    """Writes to the console and to a file (a suite that writes no files of its own)."""

    def __init__(self, *streams) -> None:
        self.streams = streams

    def write(self, text: str) -> int:
        for stream in self.streams:
            stream.write(text)
        return len(text)

    def flush(self) -> None:
        for stream in self.streams:
            stream.flush()


def _all(args: argparse.Namespace) -> int:
    """Every registered suite at its default sizes, one after the other, and the wall time of each."""
    import torch

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    started = time.perf_counter()
    for name, parser in _SUITES.items():
        if name == "all":
            continue
        suite_args = parser.parse_args([])
        suite_args.threads, suite_args.suite = args.threads, name
        if not hasattr(suite_args, "run"):
            raise SystemExit(f"bench {name} sets no run function (parser.set_defaults(run=...))")
        print(f"\n== bench {name} ==", flush=True)
        start = time.perf_counter()
        if hasattr(suite_args, "out"):
            suite_args.out = out
            suite_args.run(suite_args)
        else:  # a suite without --out: keep what it prints
            with (out / f"{name}.txt").open("w") as f, contextlib.redirect_stdout(_Tee(sys.stdout, f)):
                suite_args.run(suite_args)
        seconds[name] = time.perf_counter() - start
    total = time.perf_counter() - started

    from rich.table import Table

    from drivemamba.bench.report import show

    table = Table(title=f"drivemamba bench all: wall time per suite ({out})")
    table.add_column("suite")
    table.add_column("seconds", justify="right")
    for name, s in seconds.items():
        table.add_row(name, f"{s:.0f}")
    table.add_row("total", f"{total:.0f}")
    machine = (
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, load average before: {args.load_before}"
    )
    show(table, out, "summary", [machine])
    return 0


def _run(args: argparse.Namespace) -> int:
    _set_threads(args)
    if args.suite == "all":
        args.load_before = " ".join(f"{v:.2f}" for v in os.getloadavg())
    return args.run(args)


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser("bench", help="run a benchmark suite and print its table")
    bench.add_argument("--threads", type=int, default=0, help="torch intra-op threads (default: torch's choice)")
    suites = bench.add_subparsers(dest="suite", metavar="SUITE", required=True)

    def suite(name: str, run, help: str) -> argparse.ArgumentParser:
        parser = suites.add_parser(name, help=help)
        parser.set_defaults(run=run)
        if name != "all":
            parser.add_argument("--out", type=Path, default=None, help="also write DIR/<suite>.md and DIR/<suite>.png")
        return parser

    scan = suite("scan", _scan, "the selective-scan backends side by side")
    scan.add_argument("--lengths", type=int, nargs="+", default=[1024, 4096, 8192])
    scan.add_argument("--d", type=int, default=512, help="channels")
    scan.add_argument("--n", type=int, default=16, help="state size N")
    scan.add_argument("--batch", type=int, default=1)
    scan.add_argument("--reference-prefix", type=int, default=512, help="steps the reference runs")
    scan.add_argument("--repeats", type=int, default=3)
    modules = suite("modules", _modules, "per-module forward time of variants (the paper's runtime table)")
    modules.add_argument("--variants", nargs="+", default=["tiny", "nano"])
    modules.add_argument("--frames", type=int, default=3, help="timed frames (after the warm-up)")
    modules.add_argument("--warmup", type=int, default=1)
    rts = suite("runtimes", _runtimes, "torch eager, torch.compile and onnxruntime per frame")
    rts.add_argument("--variants", nargs="+", default=["nano", "tiny"])
    # 1 + 3 frames: tiny's onnxruntime frames take 10-20 s each here, and 'bench all' must stay under 10 min
    rts.add_argument("--frames", type=int, default=3, help="timed frames (after the warm-up)")
    rts.add_argument("--warmup", type=int, default=1)
    rts.add_argument("--compile", action="store_true", help="also time torch.compile (slow to compile)")

    dec = suite("decoder", _decoder, "the Mamba decoder block against attention as resolution and memory grow")
    dec.add_argument("--variant", default="tiny", help="widths and token counts of this variant")
    dec.add_argument("--resolutions", nargs="+", default=DECODER_RESOLUTIONS, help="image sweep, HxW")
    dec.add_argument("--memory-frames", type=int, nargs="+", default=DECODER_MEMORY_FRAMES, help="memory sweep, frames")
    dec.add_argument("--repeats", type=int, default=3, help="timed calls per size (the median is reported)")
    dec.add_argument("--warmup", type=int, default=1)

    if importlib.util.find_spec("drivemamba.bench.server") is not None:  # the server suite, where it exists
        from drivemamba.bench import server as server_suite  # light: its heavy imports wait for run()

        server_suite.add_arguments(suite("server", _server, "the server's frames/s over HTTP against in process"))

    everything = suite("all", _all, "every suite at its default sizes; tables, plots and wall times into --out")
    everything.add_argument("--out", type=Path, default=Path("bench-results"), help="output folder")
    bench.set_defaults(func=_run)
    _SUITES.clear()
    _SUITES.update(suites.choices)  # every suite registered here, in order, whoever added it
