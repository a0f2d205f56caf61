"""The ``drivemamba`` command line: one sub-command per job.

Each sub-command imports its module only when it runs, so ``drivemamba --help`` stays fast and
a job's heavy dependencies load only for that job.
"""

from __future__ import annotations

import argparse
import platform
import sys
from collections.abc import Sequence

from drivemamba import __version__


def _cmd_version(args: argparse.Namespace) -> int:
    import torch

    from drivemamba.model.ssm import available_backends

    print(f"drivemamba {__version__}")
    print(f"python {platform.python_version()}, torch {torch.__version__}")
    print(f"selective-scan backends: {', '.join(available_backends())}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from drivemamba.bench import run_suite

    return run_suite(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drivemamba",
        description="DriveMamba: train, evaluate, export and serve an end-to-end driving model.",
    )
    parser.add_argument("--version", action="version", version=f"drivemamba {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    version = commands.add_parser("version", help="print the versions and the usable scan backends")
    version.set_defaults(func=_cmd_version)

    bench = commands.add_parser("bench", help="run a benchmark suite and print its table")
    from drivemamba.bench import add_arguments as add_bench_arguments

    add_bench_arguments(bench)
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
