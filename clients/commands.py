"""The clients' sub-commands: ``drivemamba loadtest`` (``clients/loadtest.py``) and ``drivemamba replay``
(``clients/replay.py``).

Exit status of ``loadtest``: 0 when every frame was answered, 1 when some were refused or failed
(they are counted in the table, by status), 2 when the run could not start (the server did not
tell its model or refused the streams).
"""

from __future__ import annotations

import argparse
import os
import sys


def _loadtest(args: argparse.Namespace) -> int:
    import asyncio

    import httpx

    from drivemamba.clients import loadtest
    from drivemamba.clients.client import ServerError

    try:
        levels = loadtest.parse_range(args.concurrency)
    except ValueError as error:
        raise SystemExit(f"drivemamba loadtest: --concurrency: {error}") from None
    streams = args.streams or max(levels)
    if max(levels) > streams:
        raise SystemExit(f"drivemamba loadtest: concurrency {max(levels)} needs at least as many --streams")
    options = {k: v for k, v in (("top_k", args.top_k), ("score_threshold", args.score_threshold)) if v is not None}
    try:
        info, results = asyncio.run(
            loadtest.run_loadtest(
                args.server,
                streams,
                levels,
                args.duration,
                args.warmup,
                token=args.token,
                seed=args.seed,
                options=options,
                timeout_s=args.timeout,
                verify=args.cacert or True,
                min_requests=args.min_requests,
                progress=not args.no_progress,
            )
        )
    except (ServerError, httpx.TransportError) as error:
        print(f"drivemamba loadtest: could not start against {args.server}: {error}", file=sys.stderr)
        return 2
    title = f"{info['name']} ({info['runtime']}) at {args.server}: {streams} streams, {args.duration:g} s per level"
    loadtest.print_table(results, title)
    settings = {k: v for k, v in vars(args).items() if k not in ("func", "token")} | {"streams": streams}
    if args.json:
        loadtest.write_json(args.json, info, results, settings)
    if args.csv:
        loadtest.write_csv(args.csv, results)
    return 1 if any(r.error_count for r in results) else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "loadtest",
        help="load-test a server: frames/s, latency percentiles and the client/server split per concurrency",
        description="For each concurrency level, keep that many frames of different streams in flight for "
        "--duration seconds (after --warmup) and print frames/s, latency mean/std/p50/p90/p95/p99/max, the "
        "server's timing split and the errors by status. Exit 0: all answered; 1: errors; 2: could not start.",
    )
    parser.add_argument("--server", default="http://127.0.0.1:8000", help="the server's base URL")
    parser.add_argument("--streams", type=int, default=0, help="streams to register (default: the top concurrency)")
    parser.add_argument("--concurrency", default="1:4:1", help="frames in flight: A, A:B or A:B:STEP (default 1:4:1)")
    parser.add_argument("--duration", type=float, default=10.0, help="measured seconds per level")
    parser.add_argument("--warmup", type=float, default=2.0, help="uncounted seconds before each level's window")
    parser.add_argument(
        "--min-requests", type=int, default=3, help="a level's window stays open until this many answers are in"
    )
    parser.add_argument("--token", default=os.environ.get("DRIVEMAMBA_TOKEN"), help="bearer token [DRIVEMAMBA_TOKEN]")
    parser.add_argument("--cacert", default=None, metavar="FILE", help="CA bundle of an https:// server's certificate")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic images and poses")
    parser.add_argument("--top-k", type=int, default=None, help="top_k of each request (default: the server's)")
    parser.add_argument("--score-threshold", type=float, default=None, help="score_threshold of each request")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds before a request counts as failed")
    parser.add_argument("--json", default=None, metavar="FILE", help="write the levels' figures as JSON")
    parser.add_argument("--csv", default=None, metavar="FILE", help="write one CSV row per level")
    parser.add_argument(
        "--no-progress", "--quiet", dest="no_progress", action="store_true", help="no progress bar (as the others')"
    )
    parser.set_defaults(func=_loadtest)
    register_replay(subparsers)


def _replay(args: argparse.Namespace) -> int:
    from drivemamba.clients.replay import run_replay_command

    return run_replay_command(args)


def register_replay(subparsers: argparse._SubParsersAction) -> None:
    """``drivemamba replay`` (``clients/replay.py``); exit 0: all answered, 1: errors, 2: could not start."""
    replay = subparsers.add_parser(
        "replay",
        help="stream recorded drives (nuScenes-format folders) through a server, N at once, and score the answers",
        description="Stream recorded drives through a DriveMamba server (one stream per scene, N at once), write "
        "the answers (results.json, a nuScenes detection submission.json), score them with the same evaluation "
        "as 'drivemamba eval' (metrics.json) and render one replayed scene (replay_<scene>.png). Exit 0: every "
        "frame answered; 1: some errors (listed; their scenes are left out of the metrics); 2: could not start.",
    )
    replay.add_argument("--server", required=True, help="the server's base URL, e.g. http://127.0.0.1:8000")
    replay.add_argument("--data", required=True, help="a nuScenes-format drive-log folder")
    replay.add_argument("--version", default=None, help="the table version folder (default: the generator's)")
    replay.add_argument(
        "--split", default=None, help="a split of the folder (synth_val; 'test' is an alias of it); default: all scenes"
    )
    replay.add_argument(
        "--scenes", nargs="+", default=None, help="the first N scenes of the split (one number), or scene names"
    )
    replay.add_argument("--streams", type=int, default=4, help="scenes streamed at once (default 4)")
    replay.add_argument(
        "--rate", choices=("real", "max"), default="max",
        help="real: frames paced by their timestamps; max: the next frame as soon as the answer comes (default)",
    )  # fmt: skip
    replay.add_argument("--out", required=True, help="the output folder")
    replay.add_argument("--token", default=os.environ.get("DRIVEMAMBA_TOKEN"), help="bearer token [DRIVEMAMBA_TOKEN]")
    replay.add_argument("--render-scene", default=None, help="the scene to render (default: the first replayed)")
    replay.add_argument("--no-progress", action="store_true", help="no progress bar")
    replay.set_defaults(func=_replay)
