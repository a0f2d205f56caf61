"""The ``drivemamba`` command line: one sub-command per job.

Each package that owns a job has a ``commands.py`` with ``register(subparsers)``, which adds its
sub-commands; a sub-command imports its heavy modules only when it runs, so ``drivemamba --help``
stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import platform
import sys
from collections.abc import Sequence

from drivemamba import __version__

# The packages whose commands.py adds sub-commands, in the order --help lists them, with the
# libraries their jobs need: a role's install (README "Install") leaves out the other roles'
# libraries, and then their sub-commands are not offered.
COMMAND_MODULES = {
    "drivemamba.data.commands": ("highway_env",),
    "drivemamba.train.commands": ("torch",),
    "drivemamba.eval.commands": ("torch",),
    "drivemamba.export.commands": ("torch", "onnx"),
    "drivemamba.server.commands": ("torch", "fastapi", "pydantic_settings"),
    "drivemamba.clients.commands": ("httpx",),
    "drivemamba.bench.commands": ("torch",),
}


def _cmd_version(args: argparse.Namespace) -> int:
    import torch

    from drivemamba.model.ssm import available_backends

    print(f"drivemamba {__version__}")
    print(f"python {platform.python_version()}, torch {torch.__version__}")
    print(f"selective-scan backends: {', '.join(available_backends())}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drivemamba",
        description="DriveMamba: train, evaluate, export and serve an end-to-end driving model.",
    )
    parser.add_argument("--version", action="version", version=f"drivemamba {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    version = commands.add_parser("version", help="print the versions and the usable scan backends")
    version.set_defaults(func=_cmd_version)
    for module_name, libraries in COMMAND_MODULES.items():
        if all(importlib.util.find_spec(name) is not None for name in libraries):
            importlib.import_module(module_name).register(commands)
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
