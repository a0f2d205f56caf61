"""The server's errors: one exception type that carries an HTTP status and a short code.

The data plane raises ``ServerError``; the transports turn it into their own error shape
(``app.py``: ``{"error": {"code", "message"}}`` with the status). Codes are stable strings
that clients may branch on.
"""

from __future__ import annotations

CLIENT_CLOSED_REQUEST = 499  # nginx's status for a client that hung up before its request was read: never a 5xx


class ServerError(Exception):
    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = headers or {}


def bad_request(message: str, code: str = "bad_request") -> ServerError:
    return ServerError(400, code, message)


def not_found(message: str, code: str = "not_found") -> ServerError:
    return ServerError(404, code, message)


def conflict(message: str, code: str = "conflict") -> ServerError:
    return ServerError(409, code, message)


def too_large(message: str) -> ServerError:
    return ServerError(413, "body_too_large", message)


def unsupported_media(message: str) -> ServerError:
    return ServerError(415, "unsupported_media_type", message)


def invalid(message: str, code: str = "invalid") -> ServerError:
    return ServerError(422, code, message)


def unavailable(message: str, code: str = "unavailable", retry_after_s: float | None = None) -> ServerError:
    headers = {"Retry-After": str(max(1, round(retry_after_s)))} if retry_after_s is not None else None
    return ServerError(503, code, message, headers)


def describe(problems: list[dict]) -> str:
    """Pydantic's validation errors as one line: ``where: what; ...``."""
    return "; ".join(
        f"{'.'.join(str(p) for p in e.get('loc', ())) or 'body'}: {str(e.get('msg', '')).removeprefix('Value error, ')}"
        for e in problems
    )
