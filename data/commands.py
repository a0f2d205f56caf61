"""The data sub-commands: ``drivemamba data generate`` (also ``drivemamba generate``) and
``drivemamba data show``.

``generate`` simulates, renders and writes a drive-log folder in nuScenes format (see
``drivemamba.data.generate``); it shows a progress bar, is deterministic under ``--seed`` and
resumes an interrupted run in the same folder. ``show`` writes a PNG of one sample: the six
cameras with the projected ground-truth boxes and a bird's-eye view of boxes, map and ego
future.
"""

from __future__ import annotations

import argparse
import json


def _add_generate_arguments(parser: argparse.ArgumentParser) -> None:
    from drivemamba.core.rig import DEFAULT_HEIGHT, DEFAULT_WIDTH
    from drivemamba.data.world import SCENARIOS

    parser.add_argument("--out", required=True, help="folder to write (resumed if it holds a partial run)")
    parser.add_argument("--scenes", type=int, default=4, help="number of scenes (default 4)")
    parser.add_argument("--frames", type=int, default=20, help="keyframes per scene at 2 Hz (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of everything random (default 0)")
    parser.add_argument(
        "--scenarios",
        default=",".join(SCENARIOS),
        help=f"comma-separated scenario mix, cycled in a seeded order (default: {','.join(SCENARIOS)})",
    )
    parser.add_argument("--width", type=int, default=DEFAULT_WIDTH, help=f"image width (default {DEFAULT_WIDTH})")
    parser.add_argument("--height", type=int, default=DEFAULT_HEIGHT, help=f"image height (default {DEFAULT_HEIGHT})")
    parser.add_argument("--val-every", type=int, default=5, help="every n-th scene goes to synth_val (default 5)")
    parser.add_argument("--workers", type=int, default=1, help="scenes built in parallel processes (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_generate)


def _cmd_generate(args: argparse.Namespace) -> int:
    import time

    from tqdm import tqdm

    from drivemamba.data.generate import GenerateOptions, format_summary, generate, parse_scenarios

    options = GenerateOptions(
        seed=args.seed,
        num_keyframes=args.frames,
        scenarios=parse_scenarios(args.scenarios),
        width=args.width,
        height=args.height,
        val_every=args.val_every,
    )
    start = time.perf_counter()
    with tqdm(total=args.scenes * args.frames, unit="keyframe", disable=args.no_progress) as bar:
        summary = generate(args.out, args.scenes, options, progress=bar.update, workers=args.workers)
    elapsed = time.perf_counter() - start
    print(
        f"wrote {summary['scenes']} scenes, {summary['samples']} samples, "
        f"{summary['annotations']} annotations to {args.out} ({options.version}) in {elapsed:.1f} s"
    )
    print(format_summary(summary))
    print(json.dumps({"scenarios": summary["scenarios"]}))
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from drivemamba.data.show import show

    path = show(args.root, args.out, index=args.sample, version=args.version, width=args.width, height=args.height)
    print(f"wrote {path}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``data`` (with ``generate``) and the shortcut ``generate``."""
    data = subparsers.add_parser("data", help="the synthetic world and drive logs in nuScenes format")
    data_commands = data.add_subparsers(dest="data_command", metavar="COMMAND")
    data.set_defaults(func=lambda args: data.print_help() or 0)
    _add_generate_arguments(data_commands.add_parser("generate", help="generate a drive-log folder"))
    _add_generate_arguments(subparsers.add_parser("generate", help="generate a drive-log folder (= data generate)"))

    from drivemamba.core.rig import DEFAULT_HEIGHT, DEFAULT_WIDTH

    show = data_commands.add_parser("show", help="write a PNG of one sample: cameras with boxes, bird's-eye view")
    show.add_argument("--root", required=True, help="a nuScenes-format folder")
    show.add_argument("--out", required=True, help="the PNG to write")
    show.add_argument("--sample", type=int, default=0, help="index of the sample in scene order (default 0)")
    show.add_argument("--version", default=None, help="table version (default: the generator's)")
    show.add_argument("--width", type=int, default=DEFAULT_WIDTH, help="camera panel width")
    show.add_argument("--height", type=int, default=DEFAULT_HEIGHT, help="camera panel height")
    show.set_defaults(func=_cmd_show)
