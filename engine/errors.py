"""The server's errors: one exception type that carries an HTTP status and a short code.

The data plane raises ``ServerError``; the transports turn it into their own error shape
(``app.py``: ``{"error": {"code", "message"}}`` with the status; the Open Inference Protocol:
``{"error": "message"}``, over gRPC a status code). Codes are stable strings that clients may
branch on, one vocabulary for the whole server, all of them in ``CODES``:

| status | code | when |
|---|---|---|
| 400 | ``bad_request`` | malformed: a Content-Length not a number, no inference request, a sequence not started |
| 400 | ``unsupported_datatype`` | a protocol datatype this model cannot take (BYTES, BF16) or an unknown one |
| 401 | ``unauthorized`` | a missing or wrong bearer token |
| 404 | ``not_found`` | no such stream, model, version or route |
| 405 | ``method_not_allowed`` | a route that does not take this method |
| 409 | ``out_of_order`` | a frame whose timestamp is not after its stream's last one |
| 409 | ``stream_conflict`` | another server changed the stream (the state store) while this frame ran: not committed |
| 409 | ``model_mismatch`` | a stream state (snapshot or stored) of another model, version or config |
| 413 | ``body_too_large`` | a body over the limit |
| 415 | ``unsupported_media_type`` | a frame not multipart, an image neither JPEG nor PNG, a rig not JSON |
| 422 | ``invalid_request`` | a query or path parameter, or a rig, that is not valid |
| 422 | ``invalid_meta`` | a frame's meta (timestamp, pose, CAN bus, command) that is not valid |
| 422 | ``missing_meta`` | a frame without a meta part |
| 422 | ``not_a_file`` | a frame's part other than meta that is not a file |
| 422 | ``camera_set`` | a rig or a frame whose cameras are not the model's |
| 422 | ``image_size`` | an image that is not the model's size |
| 422 | ``corrupt_image`` | an image that does not decode |
| 422 | ``invalid_state`` | a stream state snapshot that is not one (not safetensors, off the contract, inconsistent) |
| 499 | ``client_closed_request`` | the client hung up before its request was read (nginx's 499) |
| 500 | ``runtime_error`` | the model failed on a batch |
| 500 | ``internal_error`` | anything else (a bug) |
| 503 | ``not_ready`` | the model is loading, or failed to load |
| 503 | ``too_many_streams`` | the stream table is full |
| 503 | ``queue_full`` | too many frames are waiting for the model |
| 503 | ``state_store_unavailable`` | the state store (Redis) does not answer: nothing was run or committed |
"""

from __future__ import annotations

CLIENT_CLOSED_REQUEST = 499  # nginx's status for a client that hung up before its request was read: never a 5xx

CODES: dict[str, int] = {
    "bad_request": 400,
    "unsupported_datatype": 400,
    "unauthorized": 401,
    "not_found": 404,
    "method_not_allowed": 405,
    "out_of_order": 409,
    "stream_conflict": 409,
    "model_mismatch": 409,
    "body_too_large": 413,
    "unsupported_media_type": 415,
    "invalid_request": 422,
    "invalid_meta": 422,
    "missing_meta": 422,
    "not_a_file": 422,
    "camera_set": 422,
    "image_size": 422,
    "corrupt_image": 422,
    "invalid_state": 422,
    "client_closed_request": CLIENT_CLOSED_REQUEST,
    "runtime_error": 500,
    "internal_error": 500,
    "not_ready": 503,
    "too_many_streams": 503,
    "queue_full": 503,
    "state_store_unavailable": 503,
}


class ServerError(Exception):
    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        if CODES.get(code) != status:
            raise ValueError(f"error code {code!r} with status {status} is not in the vocabulary (errors.CODES)")
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = headers or {}


def bad_request(message: str, code: str = "bad_request") -> ServerError:
    return ServerError(400, code, message)


def not_found(message: str) -> ServerError:
    return ServerError(404, "not_found", message)


def conflict(message: str, code: str) -> ServerError:
    return ServerError(409, code, message)


def too_large(message: str) -> ServerError:
    return ServerError(413, "body_too_large", message)


def unsupported_media(message: str) -> ServerError:
    return ServerError(415, "unsupported_media_type", message)


def invalid(message: str, code: str) -> ServerError:
    """422 with one of the 422 codes of ``CODES``."""
    return ServerError(422, code, message)


def unavailable(message: str, code: str, retry_after_s: float | None = None) -> ServerError:
    headers = {"Retry-After": str(max(1, round(retry_after_s)))} if retry_after_s is not None else None
    return ServerError(503, code, message, headers)


def describe(problems: list[dict]) -> str:
    """Pydantic's validation errors as one line: ``where: what; ...``."""
    return "; ".join(
        f"{'.'.join(str(p) for p in e.get('loc', ())) or 'body'}: {str(e.get('msg', '')).removeprefix('Value error, ')}"
        for e in problems
    )
