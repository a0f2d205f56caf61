"""The ``drivemamba eval`` sub-commands: ``eval baselines`` (more come with the training issue)."""

from __future__ import annotations

import argparse


def _baselines(args: argparse.Namespace) -> int:
    from drivemamba.eval.baselines import baseline_table, format_table

    print(format_table(baseline_table(args.root, args.version, args.epochs, args.seed)))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("eval", help="evaluate on a drive-log folder")
    jobs = parser.add_subparsers(dest="job", metavar="JOB", required=True)
    baselines = jobs.add_parser(
        "baselines", help="train and score constant velocity and AD-MLP on synth_train / synth_val"
    )
    baselines.add_argument("--root", required=True, help="a generated drive-log folder (with synth_train / synth_val)")
    baselines.add_argument("--version", default=None, help="the table version folder (default: the only one)")
    baselines.add_argument("--epochs", type=int, default=300, help="AD-MLP training epochs")
    baselines.add_argument("--seed", type=int, default=0)
    baselines.set_defaults(func=_baselines)
