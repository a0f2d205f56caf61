"""The ``drivemamba bench`` sub-command and its suites."""

from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.suite == "scan":
        from drivemamba.bench import scan

        return scan.run(args.lengths, args.d, args.n, args.batch, args.reference_prefix, args.repeats)
    if args.suite == "modules":
        from drivemamba.bench import modules

        return modules.run(args.variants, args.frames, args.warmup)
    if args.suite == "runtimes":
        from drivemamba.bench import runtimes

        return runtimes.run(args.variants, args.frames, args.warmup, args.compile)
    raise SystemExit(f"unknown suite {args.suite!r}")


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser("bench", help="run a benchmark suite and print its table")
    bench.add_argument("--threads", type=int, default=0, help="torch intra-op threads (default: torch's choice)")
    suites = bench.add_subparsers(dest="suite", metavar="SUITE", required=True)
    scan = suites.add_parser("scan", help="the selective-scan backends side by side")
    scan.add_argument("--lengths", type=int, nargs="+", default=[1024, 4096, 8192])
    scan.add_argument("--d", type=int, default=512, help="channels")
    scan.add_argument("--n", type=int, default=16, help="state size N")
    scan.add_argument("--batch", type=int, default=1)
    scan.add_argument("--reference-prefix", type=int, default=512, help="steps the reference runs")
    scan.add_argument("--repeats", type=int, default=3)
    modules = suites.add_parser("modules", help="per-module forward time of variants (the paper's runtime table)")
    modules.add_argument("--variants", nargs="+", default=["tiny", "nano"])
    modules.add_argument("--frames", type=int, default=3, help="timed frames (after the warm-up)")
    modules.add_argument("--warmup", type=int, default=1)
    rts = suites.add_parser("runtimes", help="torch eager, torch.compile and onnxruntime per frame")
    rts.add_argument("--variants", nargs="+", default=["nano", "tiny"])
    rts.add_argument("--frames", type=int, default=5, help="timed frames (after the warm-up)")
    rts.add_argument("--warmup", type=int, default=2)
    rts.add_argument("--compile", action="store_true", help="also time torch.compile (slow to compile)")
    bench.set_defaults(func=_run)
