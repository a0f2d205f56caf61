"""The ``drivemamba serve`` sub-command (also ``python -m drivemamba.server``).

Its flags are made from ``ServerSettings``' fields, one each (``max_streams`` ->
``--max-streams``; a boolean, ``viewer``, -> ``--viewer`` and ``--no-viewer``), with no defaults
of their own: a flag that is not given leaves the field to its ``DRIVEMAMBA_*`` variable or its
default. uvicorn runs the app in this process; the exit status is 1 when the model failed to
load.
"""

from __future__ import annotations

import argparse
import types
import typing


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from drivemamba.server.settings import ServerSettings

    for name, field in ServerSettings.model_fields.items():
        kind = field.annotation
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if typing.get_origin(kind) in (typing.Union, types.UnionType) and len(args) == 1:
            kind = args[0]
        options: dict = {"dest": name, "default": argparse.SUPPRESS}
        if typing.get_origin(kind) is typing.Literal:
            options["choices"] = typing.get_args(kind)
        elif kind is bool:
            options["action"] = argparse.BooleanOptionalAction  # --viewer / --no-viewer
        elif kind in (int, float):
            options["type"] = kind
        default = "" if field.default is None else f" (default {field.default})"
        options["help"] = f"{field.description}{default} [DRIVEMAMBA_{name.upper()}]"
        parser.add_argument("--" + name.replace("_", "-"), **options)


def serve(args: argparse.Namespace) -> int:
    import uvicorn

    from drivemamba.server.app import create_app
    from drivemamba.server.logs import configure_logging
    from drivemamba.server.settings import ServerSettings

    given = {k: v for k, v in vars(args).items() if k in ServerSettings.model_fields}
    settings = ServerSettings(**given)
    configure_logging(settings.log_level)
    server: uvicorn.Server | None = None

    def stop() -> None:
        if server is not None:
            server.should_exit = True

    app = create_app(settings, on_fatal=stop)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,  # RequestContext writes one JSON line per request
        timeout_graceful_shutdown=settings.graceful_shutdown_s,
        lifespan="on",
        ssl_certfile=settings.tls_certfile,
        ssl_keyfile=settings.tls_keyfile,
    )
    server = uvicorn.Server(config)
    server.run()
    return 1 if app.state.plane.load_error else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="serve the model (REST and KServe v2 over HTTP, and gRPC) with per-stream temporal memory",
        description="Serve DriveMamba. Model source: --onnx FILE, --checkpoint RUN or --variant NAME "
        "(random weights); none: the embedded default model.",
    )
    add_arguments(parser)
    parser.set_defaults(func=serve)
