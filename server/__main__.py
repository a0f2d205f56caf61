"""``python -m drivemamba.server [flags]``: the same as ``drivemamba serve [flags]``."""

from __future__ import annotations

import argparse
import sys

from drivemamba.server.commands import add_arguments, serve

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m drivemamba.server", description="Serve DriveMamba.")
    add_arguments(parser)
    sys.exit(serve(parser.parse_args()))
