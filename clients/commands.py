"""The clients' sub-commands: ``drivemamba loadtest`` (``clients/loadtest.py``) and ``drivemamba replay``
(``clients/replay.py``).

Exit status of ``loadtest``: 0 when every frame was answered, 1 when some were refused or failed
(they are counted in the table, by status), 2 when the run could not start (the server did not
tell its model or refused the streams). A level that did not settle within ``--max-trials``
windows is warned about on stderr (and marked ``stable`` false), not an error: perf_analyzer
stops there, we keep the figures of its last windows.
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

    if args.max_trials < 1:
        raise SystemExit("drivemamba loadtest: --max-trials must be at least 1")
    if not args.stability_percentage > 0:
        raise SystemExit("drivemamba loadtest: --stability-percentage must be positive")
    if not args.duration > 0:
        raise SystemExit("drivemamba loadtest: --duration must be positive")
    if args.perf_analyzer_data:
        return _perf_analyzer_data(args)
    rates = None
    if args.request_rate_range is not None:
        try:
            rates = loadtest.parse_rate_range(args.request_rate_range)
        except ValueError as error:
            raise SystemExit(f"drivemamba loadtest: --request-rate-range: {error}") from None
        levels: list[int] = []
        streams = args.streams or loadtest.RATE_STREAMS
    else:
        args.concurrency = args.concurrency or "1:4:1"  # the default, where --request-rate-range is not given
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
                request_rates=rates,
                stability_percentage=args.stability_percentage,
                max_trials=args.max_trials,
            )
        )
    except (ServerError, httpx.TransportError) as error:
        print(f"drivemamba loadtest: could not start against {args.server}: {error}", file=sys.stderr)
        return 2
    title = (
        f"{info['name']} ({info['runtime']}) at {args.server}: {streams} streams, windows of {args.duration:g} s, "
        f"stable within {args.stability_percentage:g}% over 3 windows (at most {args.max_trials})"
    )
    loadtest.print_table(results, title)
    for line in loadtest.stability_warnings(results, args.stability_percentage):
        print(f"drivemamba loadtest: {line}", file=sys.stderr)
    settings = {k: v for k, v in vars(args).items() if k not in ("func", "token")} | {"streams": streams}
    if args.json:
        loadtest.write_json(args.json, info, results, settings)
    if args.csv:
        loadtest.write_csv(args.csv, results, args.csv_format)
    return 1 if any(r.error_count for r in results) else 0


def _perf_analyzer_data(args: argparse.Namespace) -> int:
    """``--perf-analyzer-data FILE``: write perf_analyzer's --input-data for the server's model, run no load."""
    import asyncio

    import httpx

    from drivemamba.clients import loadtest
    from drivemamba.clients.client import ServerError

    if args.perf_analyzer_steps < 1:
        raise SystemExit("drivemamba loadtest: --perf-analyzer-steps must be at least 1")
    streams = args.streams or loadtest.RATE_STREAMS
    try:
        info = asyncio.run(
            loadtest.write_perf_analyzer_input_data(
                args.server,
                args.perf_analyzer_data,
                streams,
                args.perf_analyzer_steps,
                args.seed,
                token=args.token,
                verify=args.cacert or True,
                timeout_s=args.timeout,
            )
        )
    except (ServerError, httpx.TransportError) as error:
        print(f"drivemamba loadtest: could not ask {args.server} for its model: {error}", file=sys.stderr)
        return 2
    print(
        f"wrote {args.perf_analyzer_data}: {streams} data streams of {args.perf_analyzer_steps} steps for "
        f"{info['name']}; run: perf_analyzer -m drivemamba -u HOST:PORT --input-data {args.perf_analyzer_data}"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "loadtest",
        help="load-test a server: frames/s, latency percentiles and the client/server split per load level",
        description="For each level (a concurrency: that many frames of different streams in flight; or a request "
        "rate: frames sent on a fixed schedule), measure windows of --duration seconds (after --warmup) until the "
        "last 3 agree within --stability-percentage (at most --max-trials windows), and print frames/s, latency "
        "mean/std/p50/p90/p95/p99/max, the server's timing split and the errors by status. --csv-format "
        "perf_analyzer writes Triton perf_analyzer's -f CSV. Exit 0: all answered; 1: errors; 2: could not start.",
    )
    parser.add_argument("--server", default="http://127.0.0.1:8000", help="the server's base URL")
    parser.add_argument(
        "--streams", type=int, default=0,
        help="streams to register (default: the top concurrency; 4 with --request-rate-range)",
    )  # fmt: skip
    load = parser.add_mutually_exclusive_group()
    load.add_argument(
        "--concurrency", default=None, help="frames in flight (closed loop): A, A:B or A:B:STEP (default 1:4:1)"
    )
    load.add_argument(
        "--request-rate-range", default=None, metavar="A:B:STEP",
        help="frames/s sent on a fixed schedule (open loop), A, A:B or A:B:STEP; not with --concurrency",
    )  # fmt: skip
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of each measurement window")
    parser.add_argument("--warmup", type=float, default=2.0, help="uncounted seconds before each level's windows")
    parser.add_argument(
        "--min-requests", type=int, default=3, help="a window stays open until this many answers are in"
    )
    parser.add_argument(
        "--stability-percentage", type=float, default=10.0,
        help="a level is stable when max/min of the last 3 windows' frames/s and mean latency are within this %% "
        "(default 10)",
    )  # fmt: skip
    parser.add_argument(
        "--max-trials", type=int, default=10,
        help="windows per level at most (default 10; under 3: stability is not judged)",
    )  # fmt: skip
    parser.add_argument("--token", default=os.environ.get("DRIVEMAMBA_TOKEN"), help="bearer token [DRIVEMAMBA_TOKEN]")
    parser.add_argument("--cacert", default=None, metavar="FILE", help="CA bundle of an https:// server's certificate")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic images and poses")
    parser.add_argument("--top-k", type=int, default=None, help="top_k of each request (default: the server's)")
    parser.add_argument("--score-threshold", type=float, default=None, help="score_threshold of each request")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds before a request counts as failed")
    parser.add_argument("--json", default=None, metavar="FILE", help="write the levels' figures as JSON")
    parser.add_argument("--csv", default=None, metavar="FILE", help="write one CSV row per level")
    parser.add_argument(
        "--csv-format", choices=("native", "perf_analyzer"), default="native",
        help="native: every figure (default); perf_analyzer: perf_analyzer -f's columns, in us, sorted by throughput",
    )  # fmt: skip
    parser.add_argument(
        "--perf-analyzer-data", default=None, metavar="FILE",
        help="instead of a load test, write an --input-data JSON for perf_analyzer -m drivemamba (--streams data "
        "streams, default 4) for the server's model",
    )  # fmt: skip
    parser.add_argument(
        "--perf-analyzer-steps", type=int, default=20, help="steps (requests) of each --perf-analyzer-data stream"
    )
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
