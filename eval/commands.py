"""The ``drivemamba eval`` command: a model's open-loop evaluation (no job), or a job.

``drivemamba eval --checkpoint RUN --data DIR`` streams the held-out split through the model
in process (``eval/offline.py``) and prints its metrics beside the baselines'; jobs:
``eval baselines`` (constant velocity and AD-MLP only).
"""

from __future__ import annotations

import argparse
import sys


def load_model(args: argparse.Namespace):
    """The runtime of the model source the flags name (the embedded default model when none)."""
    from drivemamba.eval.closed_loop import load_runtime

    return load_runtime(args.checkpoint, args.onnx, args.variant, args.seed, args.threads, args.runtime)


def _evaluate(args: argparse.Namespace) -> int:
    if not args.data:
        print("drivemamba eval: --data DIR is needed (or name a job: drivemamba eval baselines ...)", file=sys.stderr)
        return 2
    from drivemamba.eval.evaluate import write_json
    from drivemamba.eval.offline import BaselineDataError, baseline_train_folder, evaluate_model
    from drivemamba.eval.report import format_report

    try:  # before the model loads: a folder the baselines cannot train on fails at once
        if not args.no_baselines:
            baseline_train_folder(args.data, args.version, args.baseline_train_data)
    except BaselineDataError as error:
        print(f"drivemamba eval: {error}", file=sys.stderr)
        return 2

    try:
        runtime = load_model(args)
    except (FileNotFoundError, ValueError) as error:
        print(f"drivemamba eval: {error}", file=sys.stderr)
        return 2
    report, _ = evaluate_model(
        runtime,
        args.data,
        split=args.split,
        version=args.version,
        baselines=not args.no_baselines,
        baseline_epochs=args.baseline_epochs,
        seed=args.seed,
        progress=not args.no_progress,
        baseline_train_data=args.baseline_train_data,
    )
    print(format_report(report))
    if args.out:
        print(f"wrote {write_json(args.out, report)}")
    return 0


def _baselines(args: argparse.Namespace) -> int:
    from drivemamba.eval.baselines import baseline_table, format_table

    print(format_table(baseline_table(args.root, args.version, args.epochs, args.seed)))
    return 0


def _closed_loop(args: argparse.Namespace) -> int:
    from drivemamba.eval.closed_loop import run_command

    return run_command(args)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a model (or run an evaluation job) on a drive-log folder",
        description="Without a job: evaluate a model on a drive-log folder's split, in process, and print its "
        "metrics (detection mAP/NDS via nuscenes-devkit, map AP, motion minADE/minFDE/MR, planning L2 and "
        "collisions, also around scripted events, latency per frame) beside the baselines'.",
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--checkpoint", default=None, help="a run folder (model.safetensors + config.json)")
    source.add_argument("--onnx", default=None, help="an exported .onnx file (onnxruntime)")
    source.add_argument("--variant", default=None, help="a variant with random weights from --seed (tests)")
    # none of the three: the embedded default model, as serve does
    parser.add_argument("--seed", type=int, default=0, help="seed of --variant's weights and of AD-MLP's training")
    parser.add_argument("--data", default=None, help="a nuScenes-format drive-log folder")
    parser.add_argument("--version", default=None, help="the table version folder (default: the generator's)")
    parser.add_argument(
        "--split",
        default="synth_val",
        help="the split to evaluate: synth_val, the generator's held-out split (default; 'test' is an alias of it)",
    )
    parser.add_argument("--out", default=None, help="write the report as JSON here (metrics.json)")
    parser.add_argument(
        "--runtime", choices=("torch", "onnx"), default=None, help="as serve's: default onnx for --onnx, else torch"
    )
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads of the runtime")
    parser.add_argument("--baseline-epochs", type=int, default=300, help="AD-MLP training epochs")
    parser.add_argument(
        "--baseline-train-data",
        default=None,
        help="a generated folder whose synth_train trains AD-MLP (default: --data's own), e.g. the model's training "
        "data when --data holds only held-out scenes",
    )
    parser.add_argument("--no-baselines", action="store_true", help="the model's row only")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_evaluate)

    jobs = parser.add_subparsers(dest="job", metavar="JOB")
    baselines = jobs.add_parser(
        "baselines", help="train and score constant velocity and AD-MLP on synth_train / synth_val"
    )
    baselines.add_argument("--root", required=True, help="a generated drive-log folder (with synth_train / synth_val)")
    baselines.add_argument("--version", default=None, help="the table version folder (default: the only one)")
    baselines.add_argument("--epochs", type=int, default=300, help="AD-MLP training epochs")
    baselines.add_argument("--seed", type=int, default=0)
    baselines.set_defaults(func=_baselines)
    closed_loop = jobs.add_parser(
        "closed-loop",
        help="drive the expert, the baselines and a model over a fixed set of seeded routes (closed loop)",
        description="Closed-loop evaluation in the synthetic world: each driver drives the ego over the same "
        "seeded routes; route completion, collisions, off-road time, Driving Score and success rate.",
    )
    from drivemamba.eval.closed_loop import add_arguments

    add_arguments(closed_loop)
    closed_loop.set_defaults(func=_closed_loop)
