"""The REST transport: a FastAPI app over the data plane (DESIGN.md section 6).

``create_app(settings)`` builds the app. Its lifespan starts the gRPC transport
(``kserve_grpc.py``) beside it, loads and warms up the model in a thread (``/healthz`` answers
meanwhile, ``/readyz`` says 503 until it is done), sweeps idle streams while it runs, and on
shutdown lets gRPC calls and the batcher finish the frames in flight.

Endpoints: ``PUT/GET/DELETE /v1/streams/{id}``, ``GET /v1/streams``, ``POST
/v1/streams/{id}/frames`` (multipart: one JPEG or PNG file part per camera, named by camera, and
a JSON ``meta`` part; ``score_threshold`` and ``top_k`` as query parameters), ``GET /v1/model``,
``/healthz``, ``/readyz``, ``/metrics``, OpenAPI at ``/docs``; and the Open Inference Protocol
under ``/v2`` (``kserve.py``).

The live viewer (unless ``--no-viewer``): the page at ``/`` (``viewer/``: its HTML with its
script and style sheet inlined, so that it is one request, under a Content-Security-Policy that
allows those two and nothing else from outside), and its data: ``GET /v1/viewer/streams`` (the
streams table: frames, frames/s, the last reset, latency), ``GET /v1/streams/{id}/last`` (the
last frame's answer, rig and ego path; an ETag, so a poll with ``If-None-Match`` gets 304 until a
new frame comes) and ``GET /v1/streams/{id}/last/{camera}`` (its image as received; ``?key=``
names the frame, 404 once a newer one replaced it). With a token set, the page may also be asked
for as ``/?token=TOKEN`` (a browser cannot send a header when it opens a page), which answers with
an HttpOnly, SameSite=Strict cookie that opens the page again (a reload); the page's script sends
the token as a bearer header, which is what every data route wants.

A stream's state moves between servers as one safetensors file (``engine/state_store.py``):
``GET /v1/streams/{id}/state`` downloads it (``application/octet-stream``), ``PUT
/v1/streams/{id}/state`` uploads it (201 when the stream is new; 409 ``model_mismatch`` for
another model's, 422 ``invalid_state`` for anything else). With ``--state-store`` the servers
that share it hold every stream anyway. On SIGTERM the server drains: readiness goes false at
once (``/readyz``: 503 ``draining``), it still serves for ``--drain-s`` seconds, then uvicorn
stops taking connections and finishes the requests in flight, and the lifespan's shutdown waits
for the frames in flight and flushes every stream's state to the store (if any) before exiting.

Around every request, ``RequestContext`` (plain ASGI, outermost) gives it an ID (the client's
``X-Request-ID`` or a new one, echoed back), refuses a body over the limit with 413 before the
app reads it, checks the bearer token when one is set (all but the health endpoints),
and records the metrics and a JSON log line. Every error is ``{"error": {"code", "message",
"request_id"}}`` (under ``/v2``: the protocol's ``{"error": "message"}``); the codes are one
vocabulary, ``engine/errors.py``'s ``CODES``. A rig must be sent as ``Content-Type:
application/json`` (415 otherwise, saying so). A client that hangs up before its request is read
is no server error: it is logged at info level without a traceback and counted as status 499
(nginx's "client closed request").
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import functools
import hashlib
import logging
import re
import secrets
import signal
import threading
import time
import urllib.parse
import uuid
from collections.abc import AsyncIterator, Callable
from http.cookies import SimpleCookie
from pathlib import Path as FilePath
from typing import Annotated

from fastapi import APIRouter, FastAPI, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from drivemamba import __version__
from drivemamba.core.schemas import (
    ErrorBody,
    FrameMeta,
    FrameResult,
    Health,
    ModelInfo,
    RigRequest,
    StreamInfo,
    StreamList,
)
from drivemamba.engine import errors
from drivemamba.engine.dataplane import DataPlane, Options
from drivemamba.engine.metrics import Metrics
from drivemamba.server.kserve import kserve_router
from drivemamba.server.settings import ServerSettings

log = logging.getLogger("drivemamba.server")

OPEN_PATHS = frozenset({"/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"})  # no bearer token needed
PROBE_PATHS = OPEN_PATHS | {"/metrics"}  # logged at debug level only
REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
DRAIN_FACTOR = 8  # an oversize body up to this many times the limit is read and dropped, so the client sees the 413
StreamId = Annotated[str, Path(pattern=r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,127}$", description="the vehicle stream")]
CameraName = Annotated[str, Path(pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="a camera of the model")]
VIEWER_DIR = FilePath(__file__).parent / "viewer"
VIEWER_PAGE = "/"  # the one path that also takes the token as ?token= (a browser opening a page sends no header)
VIEWER_COOKIE = "drivemamba_viewer"  # ... or as this cookie, which that answer sets (so that the page reloads)
ERROR_RESPONSES = {
    status: {"model": ErrorBody, "description": text}
    for status, text in (
        (400, "bad request"),
        (401, "missing or wrong bearer token"),
        (404, "unknown stream"),
        (409, "frame out of order"),
        (413, "body too large"),
        (415, "not JPEG or PNG"),
        (422, "invalid request"),
        (503, "not ready, or full"),
    )
}
FRAME_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["meta"],
                    "properties": {
                        "meta": {"type": "string", "description": "JSON: timestamp, ego_to_global, can_bus, command"}
                    },
                    "additionalProperties": {
                        "type": "string",
                        "format": "binary",
                        "description": "one JPEG or PNG file per camera, the part named by the camera",
                    },
                }
            }
        },
    }
}


def error_response(
    status: int, code: str, message: str, request_id: str | None, headers=None, path: str = ""
) -> JSONResponse:
    """The error shape: the design's, or the Open Inference Protocol's (a plain message) under /v2."""
    if path == "/v2" or path.startswith("/v2/"):
        body: dict = {"error": message}
    else:
        body = {"error": {"code": code, "message": message, "request_id": request_id}}
    return JSONResponse(body, status_code=status, headers={**(headers or {}), "X-Request-ID": request_id or ""})


class RequestContext:
    """Request ID, body limit, bearer token, metrics and the access log, as plain ASGI."""

    def __init__(self, app: ASGIApp, settings: ServerSettings, metrics: Metrics) -> None:
        self.app = app
        self.max_body = settings.max_body_bytes
        self.token = settings.token
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        given = headers.get("x-request-id", "")
        request_id = given if REQUEST_ID.match(given) else uuid.uuid4().hex
        scope.setdefault("state", {}).update(request_id=request_id, started=started)
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [
                    *[(k, v) for k, v in message.get("headers", []) if k.lower() != b"x-request-id"],
                    (b"x-request-id", request_id.encode()),
                ]
            await send(message)

        self.metrics.in_flight.inc()
        try:
            refusal = self._refusal(scope, headers, request_id)
            if refusal is not None:
                if refusal.status_code == 413:
                    await self._drain(receive, int(headers["content-length"]))
                await refusal(scope, receive, send_with_id)
                status = refusal.status_code
            else:
                await self.app(scope, self._limited(receive), send_with_id)
        finally:
            self.metrics.in_flight.dec()
            route = scope.get("route")
            route_path = getattr(route, "path", "unmatched")
            seconds = time.perf_counter() - started
            transport = "kserve_rest" if scope["path"] == "/v2" or scope["path"].startswith("/v2/") else "rest"
            self.metrics.requests.labels(transport, scope["method"], route_path, str(status)).inc()
            self.metrics.request_seconds.labels(transport, route_path).observe(seconds)
            log.log(
                logging.DEBUG if scope["path"] in PROBE_PATHS else logging.INFO,
                "%s %s %d",
                scope["method"],
                scope["path"],
                status,
                extra={"request_id": request_id, "route": route_path, "status": status, "ms": round(seconds * 1e3, 2)},
            )

    def _refusal(self, scope: Scope, headers: dict[str, str], request_id: str) -> JSONResponse | None:
        if self.token and scope["path"] not in OPEN_PATHS:
            scheme, _, given = headers.get("authorization", "").partition(" ")
            expected = self.token.encode()
            if scheme.lower() != "bearer" or not secrets.compare_digest(given.strip().encode("latin-1"), expected):
                if scope["path"] == VIEWER_PAGE and scope["method"] in ("GET", "HEAD"):
                    query = urllib.parse.parse_qs(scope.get("query_string", b"").decode("latin-1"))
                    cookies = SimpleCookie(headers.get("cookie", ""))
                    given_tokens = query.get("token", [])
                    if VIEWER_COOKIE in cookies:
                        given_tokens.append(cookies[VIEWER_COOKIE].value)
                    if any(secrets.compare_digest(t.encode("latin-1"), expected) for t in given_tokens):
                        return None
                    message = "a bearer token is required: open /?token=TOKEN"
                else:
                    message = "a bearer token is required"
                return error_response(
                    401,
                    "unauthorized",
                    message,
                    request_id,
                    {"WWW-Authenticate": "Bearer"},
                    scope["path"],
                )
        length = headers.get("content-length")
        if length is not None:
            if not length.isdigit():
                return error_response(
                    400, "bad_request", "Content-Length is not a number", request_id, None, scope["path"]
                )
            if int(length) > self.max_body:
                message = f"the body is {length} bytes, the limit {self.max_body}"
                return error_response(413, "body_too_large", message, request_id, None, scope["path"])
        return None

    async def _drain(self, receive: Receive, length: int) -> None:
        """Read and drop a refused body (up to a bound), so that the client gets to read the 413."""
        if length > DRAIN_FACTOR * self.max_body:
            return
        more = True
        while more:
            message = await receive()
            more = message.get("more_body", False) and message["type"] == "http.request"

    def _limited(self, receive: Receive) -> Receive:
        """``receive`` that raises 413 once a body without a (truthful) Content-Length passes the limit."""
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_body:
                    raise errors.too_large(f"the body passed the limit of {self.max_body} bytes")
            return message

        return limited


def create_app(
    settings: ServerSettings | None = None,
    plane: DataPlane | None = None,
    on_fatal: Callable[[], None] | None = None,
) -> FastAPI:
    """The app; ``plane`` may come pre-built (tests), ``on_fatal`` runs if the model fails to load."""
    settings = settings or ServerSettings()
    plane = plane or DataPlane(settings)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        grpc_transport = None
        if settings.grpc_port:
            from drivemamba.server.kserve_grpc import start_grpc

            grpc_transport = await start_grpc(plane, settings)
            log.info("gRPC (KServe v2) on %s:%d", settings.host, settings.grpc_port)
        loading = asyncio.create_task(_load(plane, on_fatal))
        sweeping = asyncio.create_task(_sweep(plane, min(5.0, settings.idle_timeout_s / 4)))
        undo_drain_hook = _drain_on_sigterm(plane, settings.drain_s)
        try:
            yield
        finally:
            undo_drain_hook()
            if grpc_transport is not None:
                await grpc_transport.stop(settings.graceful_shutdown_s)
            await plane.drain(timeout_s=max(settings.graceful_shutdown_s, 1.0))
            sweeping.cancel()
            loading.cancel()
            await asyncio.to_thread(plane.close)

    app = FastAPI(
        title="DriveMamba",
        version=__version__,
        summary="3D detection, motion, map and planning from six cameras, with per-stream temporal memory",
        lifespan=lifespan,
    )
    app.state.plane = plane
    app.add_middleware(RequestContext, settings=settings, metrics=plane.metrics)
    _add_error_handlers(app)
    app.include_router(kserve_router(plane))  # its errors are the protocol's: documented there
    native = APIRouter(responses=ERROR_RESPONSES)

    # --- health and metrics -----------------------------------------------------------------

    @native.get("/healthz", response_model=Health, tags=["health"])
    async def healthz() -> Health:
        return Health(status="ok")

    @native.get("/readyz", response_model=Health, tags=["health"], responses={503: {"model": Health}})
    async def readyz() -> Response:
        if plane.ready:
            return JSONResponse(Health(status="ready").model_dump())
        if plane.draining:
            detail = "the server is shutting down: its streams are being flushed"
            return JSONResponse(Health(status="draining", detail=detail).model_dump(), status_code=503)
        status, detail = ("failed", plane.load_error) if plane.load_error else ("loading", None)
        return JSONResponse(Health(status=status, detail=detail).model_dump(), status_code=503)

    @native.get("/metrics", tags=["health"], response_class=Response)
    async def metrics() -> Response:
        return Response(plane.metrics.render(), media_type=plane.metrics.content_type)

    # --- model and streams ------------------------------------------------------------------

    @native.get("/v1/model", response_model=ModelInfo, tags=["model"])
    async def model_info() -> ModelInfo:
        return plane.model_info()

    @native.get("/v1/streams", response_model=StreamList, tags=["streams"])
    async def list_streams() -> StreamList:
        return plane.list_streams()

    @native.put("/v1/streams/{stream_id}", response_model=StreamInfo, tags=["streams"], status_code=200)
    async def put_stream(stream_id: StreamId, rig: RigRequest) -> JSONResponse:
        """Register a stream's camera rig, or reset an existing stream (201 when new)."""
        info, created = await plane.register_stream(stream_id, rig)
        return JSONResponse(info.model_dump(), status_code=201 if created else 200)

    @native.get("/v1/streams/{stream_id}", response_model=StreamInfo, tags=["streams"])
    async def get_stream(stream_id: StreamId) -> StreamInfo:
        return plane.stream_info(stream_id)

    @native.delete("/v1/streams/{stream_id}", status_code=204, tags=["streams"], response_class=Response)
    async def delete_stream(stream_id: StreamId) -> Response:
        plane.delete_stream(stream_id)
        return Response(status_code=204)

    @native.post(
        "/v1/streams/{stream_id}/frames", response_model=FrameResult, tags=["streams"], openapi_extra=FRAME_BODY
    )
    async def post_frame(
        request: Request,
        stream_id: StreamId,
        score_threshold: Annotated[float | None, Query(ge=0, le=1, description="default: the server's")] = None,
        top_k: Annotated[int | None, Query(ge=0, le=10_000, description="default: the server's")] = None,
    ) -> JSONResponse:
        """Run one multi-camera frame of a stream: detections, forecasts, map and plan."""
        parts, meta = await _read_frame(request)
        options = Options(
            score_threshold=settings.score_threshold if score_threshold is None else score_threshold,
            top_k=settings.top_k if top_k is None else top_k,
        )
        result = await plane.infer(stream_id, parts, meta, options, started=request.state.started, transport="rest")
        return JSONResponse(result)

    @native.get(
        "/v1/streams/{stream_id}/state",
        tags=["streams"],
        response_class=Response,
        responses={200: {"content": {"application/octet-stream": {}}, "description": "the state (safetensors)"}},
    )
    async def get_stream_state(stream_id: StreamId) -> Response:
        """Download a stream's state (rig, memory, last timestamp and pose) as safetensors bytes, between its frames."""
        return Response(await plane.snapshot(stream_id), media_type="application/octet-stream")

    @native.put(
        "/v1/streams/{stream_id}/state",
        response_model=StreamInfo,
        tags=["streams"],
        openapi_extra={
            "requestBody": {"required": True, "content": {"application/octet-stream": {"schema": {"format": "binary"}}}}
        },
    )
    async def put_stream_state(request: Request, stream_id: StreamId) -> JSONResponse:
        """Upload a stream's state (from GET .../state of a server of the same model): 201 when the stream is new."""
        kind = request.headers.get("content-type", "application/octet-stream").split(";", 1)[0].strip().lower()
        if kind != "application/octet-stream":
            raise errors.unsupported_media(f"a stream state is application/octet-stream (safetensors), not {kind!r}")
        info, created = await plane.restore(stream_id, await request.body())
        return JSONResponse(info.model_dump(), status_code=201 if created else 200)

    # --- the live viewer --------------------------------------------------------------------

    if settings.viewer:
        _add_viewer_routes(native, plane, settings.token)

    app.include_router(native)
    return app


def _add_viewer_routes(router: APIRouter, plane: DataPlane, token: str | None) -> None:
    @router.get("/", response_class=HTMLResponse, include_in_schema=False)  # a page, not an API route
    async def viewer_page(request: Request) -> Response:
        """The live viewer: the streams, and the chosen stream's last frame drawn."""
        html, policy = build_viewer_page()
        headers = {"Content-Security-Policy": policy, "Cache-Control": "no-store", "X-Content-Type-Options": "nosniff"}
        response = HTMLResponse(html, headers=headers)
        if token and request.query_params.get("token") == token:  # checked by RequestContext already
            secure = request.url.scheme == "https"
            response.set_cookie(VIEWER_COOKIE, token, path=VIEWER_PAGE, httponly=True, samesite="strict", secure=secure)
        return response

    @router.get("/v1/viewer/streams", tags=["viewer"])
    async def viewer_streams() -> JSONResponse:
        """The viewer's streams table: each stream's info, frames/s, last reset, latency and last frame."""
        return JSONResponse(plane.viewer_streams(), headers={"Cache-Control": "no-store"})

    @router.get("/v1/streams/{stream_id}/last", tags=["viewer"])
    async def viewer_last(request: Request, stream_id: StreamId) -> Response:
        """A stream's last frame: its answer, the rig it ran with and the ego's recent path (ETag: its key)."""
        body, key = plane.viewer_last(stream_id)
        etag = f'"{key}"'
        headers = {"ETag": etag, "Cache-Control": "no-cache"}
        if etag in (t.strip() for t in request.headers.get("if-none-match", "").split(",")):
            return Response(status_code=304, headers=headers)
        return Response(body, media_type="application/json", headers=headers)

    @router.get("/v1/streams/{stream_id}/last/{camera}", tags=["viewer"], response_class=Response)
    async def viewer_image(
        stream_id: StreamId,
        camera: CameraName,
        key: Annotated[int | None, Query(ge=0, description="the frame (its key in .../last): 404 once gone")] = None,
    ) -> Response:
        """A camera's image of a stream's last frame, as it was received (JPEG or PNG)."""
        data, media_type, last_key = plane.viewer_image(stream_id, camera, key)
        cache = "private, max-age=3600, immutable" if key is not None else "no-cache"
        return Response(data, media_type=media_type, headers={"Cache-Control": cache, "ETag": f'"{last_key}"'})


@functools.cache
def build_viewer_page() -> tuple[str, str]:
    """The viewer's page with its script and style sheet inlined, and a Content-Security-Policy
    that allows exactly those two (by their hashes), images made by the page and this server."""
    html = (VIEWER_DIR / "index.html").read_text(encoding="utf-8")
    script = (VIEWER_DIR / "viewer.js").read_text(encoding="utf-8")
    style = (VIEWER_DIR / "viewer.css").read_text(encoding="utf-8")
    if "</script" in script.lower() or "</style" in style.lower():
        raise ValueError("the viewer's script or style sheet would end its inline element early")
    link, tag = '<link rel="stylesheet" href="viewer.css">', '<script src="viewer.js"></script>'
    if link not in html or tag not in html:
        raise ValueError("viewer/index.html must link viewer.css and viewer.js as the server inlines them")
    html = html.replace(link, f"<style>\n{style}</style>").replace(tag, f"<script>\n{script}</script>")

    def digest(text: str) -> str:
        return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode()).digest()).decode() + "'"

    policy = (
        f"default-src 'none'; script-src {digest(chr(10) + script)}; style-src {digest(chr(10) + style)}; "
        "img-src 'self' blob: data:; connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    )
    return html, policy


async def _read_frame(request: Request) -> tuple[dict[str, bytes], FrameMeta]:
    """The image parts (raw bytes by camera name) and the parsed ``meta`` of a multipart frame."""
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise errors.unsupported_media("a frame is multipart/form-data: one file part per camera and a meta part")
    parts: dict[str, bytes] = {}
    meta_raw: str | bytes | None = None
    async with request.form(max_files=64, max_fields=16) as form:
        for name, value in form.multi_items():
            if name == "meta":
                meta_raw = await value.read() if isinstance(value, UploadFile) else value
            elif not isinstance(value, UploadFile):
                raise errors.invalid(f"part {name!r} must be a file (give it a filename)", code="not_a_file")
            elif name in parts:
                raise errors.invalid(f"camera {name} has two image parts", code="camera_set")
            else:
                parts[name] = await value.read()
    if meta_raw is None:
        raise errors.invalid("the frame has no meta part", code="missing_meta")
    try:
        meta = FrameMeta.model_validate_json(meta_raw)
    except ValidationError as error:
        raise errors.invalid(f"meta: {errors.describe(error.errors())}", code="invalid_meta") from None
    return parts, meta


def _add_error_handlers(app: FastAPI) -> None:
    def reply(request: Request, status: int, code: str, message: str, headers=None) -> JSONResponse:
        request_id = getattr(request.state, "request_id", None)
        return error_response(status, code, message, request_id, headers, request.url.path)

    def client_gone(request: Request) -> JSONResponse:
        """A client that hung up before its request was read: no server error, no traceback, status 499."""
        log.info(
            "the client closed the connection before its request was read",
            extra={"request_id": getattr(request.state, "request_id", None)},
        )
        message = "the client closed the connection before its request was read"
        return reply(request, errors.CLIENT_CLOSED_REQUEST, "client_closed_request", message)

    @app.exception_handler(ClientDisconnect)
    async def client_disconnect(request: Request, error: ClientDisconnect) -> JSONResponse:
        return client_gone(request)

    @app.exception_handler(errors.ServerError)
    async def server_error(request: Request, error: errors.ServerError) -> JSONResponse:
        return reply(request, error.status, error.code, error.message, error.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, error: RequestValidationError) -> JSONResponse:
        problems = list(error.errors())
        route = request.scope.get("route")
        content_type = request.headers.get("content-type", "")
        json_body = getattr(route, "body_field", None) is not None
        if json_body and not _is_json(content_type) and any(p.get("loc", ())[:1] == ("body",) for p in problems):
            given = f"Content-Type {content_type!r}" if content_type else "no Content-Type"
            message = f"the body must be JSON: send Content-Type: application/json (the request has {given})"
            return reply(request, 415, "unsupported_media_type", message)
        for p in problems:
            if p.get("type") == "json_invalid":
                p["msg"] = f"not JSON: {p.get('ctx', {}).get('error', 'a decode error')}"
        return reply(request, 422, "invalid_request", errors.describe(problems))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, error: StarletteHTTPException) -> JSONResponse:
        if isinstance(error.__cause__, ClientDisconnect):  # FastAPI's "error parsing the body" of a JSON body
            return client_gone(request)
        codes = {400: "bad_request", 404: "not_found", 405: "method_not_allowed", 413: "body_too_large"}
        code = codes.get(error.status_code, "bad_request" if error.status_code < 500 else "internal_error")
        return reply(request, error.status_code, code, str(error.detail), error.headers)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, error: Exception) -> JSONResponse:
        log.exception("unhandled error", extra={"request_id": getattr(request.state, "request_id", None)})
        return reply(request, 500, "internal_error", f"{type(error).__name__}: {error}")


def _is_json(content_type: str) -> bool:
    kind = content_type.split(";", 1)[0].strip().lower()
    return kind == "application/json" or (kind.startswith("application/") and kind.endswith("+json"))


async def _load(plane: DataPlane, on_fatal: Callable[[], None] | None) -> None:
    try:
        await asyncio.to_thread(plane.load)
    except Exception as error:
        plane.load_error = f"the model failed to load: {type(error).__name__}: {error}"
        log.exception(plane.load_error)
        if on_fatal is not None:
            on_fatal()


def _drain_on_sigterm(plane: DataPlane, drain_s: float) -> Callable[[], None]:
    """Chain a SIGTERM handler before the server's own (uvicorn's): readiness goes false at once,
    and uvicorn's shutdown (stop taking connections, finish the requests in flight, the lifespan's
    drain) starts ``drain_s`` later, or at once on a second SIGTERM. Only in the main thread, with
    a Python handler to chain to; returns what undoes it."""
    previous = signal.getsignal(signal.SIGTERM)
    if threading.current_thread() is not threading.main_thread() or not callable(previous):
        return lambda: None
    loop = asyncio.get_running_loop()

    def on_sigterm(sig: int, frame) -> None:
        first = not plane.draining
        plane.start_drain()
        if first and drain_s > 0:
            loop.call_soon_threadsafe(loop.call_later, drain_s, previous, sig, None)
        else:
            previous(sig, frame)

    signal.signal(signal.SIGTERM, on_sigterm)

    def undo() -> None:
        if signal.getsignal(signal.SIGTERM) is on_sigterm:
            signal.signal(signal.SIGTERM, previous)

    return undo


async def _sweep(plane: DataPlane, every_s: float) -> None:
    while True:
        await asyncio.sleep(every_s)
        try:
            plane.sweep()
        except Exception:
            log.exception("stream sweep failed")
