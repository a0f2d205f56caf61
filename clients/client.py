"""The Python client of the DriveMamba server: sync and async, with typed results.

    client = DriveMambaClient("http://127.0.0.1:8000")
    stream = client.stream("veh-1", cameras)           # registers the rig
    result = stream.send(images, timestamp, ego_to_global, can_bus, command="straight")
    result.plan.trajectory, result.detections[0].forecast, result.memory.reset

Results are the server's own pydantic models (``drivemamba.core.schemas.FrameResult``).
Errors raise ``ServerError`` with the server's status, code and message.

Retries are made only where they are safe: a request that never reached the server (connect
errors), and answers that say nothing was done (503 and 429, after their Retry-After). A frame
that may have been processed is never sent twice: a retry could reach a stream whose memory
already holds it. ``Stream`` keeps a stream's frames in order (timestamps must increase,
checked before sending) and records the frames after which the server reset its memory.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import httpx
import numpy as np

from drivemamba.core.schemas import FrameResult

RETRY_STATUSES = (429, 503)


class ServerError(RuntimeError):
    """An error answer of the server: its HTTP status, error code and message."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message


def encode_image(image: np.ndarray | bytes) -> bytes:
    """A camera image as JPEG bytes: [H, W, 3] uint8 RGB arrays are encoded, bytes pass as they are."""
    if isinstance(image, bytes | bytearray):
        return bytes(image)
    import simplejpeg

    array = np.ascontiguousarray(image)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"an image must be [H, W, 3] uint8 RGB, got {array.dtype} {array.shape}")
    return simplejpeg.encode_jpeg(array, quality=95, colorspace="RGB")


def rig_body(cameras: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    """The PUT body of a rig: camera name -> (intrinsics 3x3, cam_to_ego 4x4)."""
    return {
        "cameras": {
            name: {"intrinsics": np.asarray(k, float).tolist(), "cam_to_ego": np.asarray(t, float).tolist()}
            for name, (k, t) in cameras.items()
        }
    }


def frame_parts(
    images: Mapping[str, np.ndarray | bytes],
    timestamp: float,
    ego_to_global: np.ndarray,
    can_bus: np.ndarray | None = None,
    command: int | str = "straight",
) -> tuple[dict, dict]:
    """The multipart body of a frame: (files, form fields)."""
    pose = np.asarray(ego_to_global, float).tolist()
    meta = {"timestamp": float(timestamp), "ego_to_global": pose, "command": command}
    if can_bus is not None:
        meta["can_bus"] = np.asarray(can_bus, float).tolist()
    files = {name: (f"{name}.jpg", encode_image(image), "image/jpeg") for name, image in images.items()}
    return files, {"meta": json.dumps(meta)}


def _raise_for_error(response: httpx.Response) -> None:
    if response.status_code < 400:
        return
    try:
        error = response.json()["error"]
        if isinstance(error, dict):  # the native API's {"error": {"code", "message"}}
            code, message = error.get("code", "error"), error.get("message", "")
        else:  # KServe v2's {"error": "message"}
            code, message = "error", str(error)
    except (ValueError, KeyError, TypeError):
        code, message = "error", response.text[:500]
    raise ServerError(response.status_code, code, message)


def _retry_delay(response: httpx.Response | None, attempt: int, retries: int) -> float | None:
    """Seconds to wait before sending again, or None to stop: only a request that never reached
    the server (``response`` None) or a 503/429 answer is retried, ``retries`` times at most."""
    if response is not None and response.status_code not in RETRY_STATUSES:
        return None
    if attempt >= retries:
        return None
    if response is not None and (after := response.headers.get("retry-after")):
        try:
            return min(float(after), 10.0)
        except ValueError:
            pass
    return min(0.2 * 2**attempt, 5.0)


def _checked(response: httpx.Response) -> httpx.Response:
    _raise_for_error(response)
    return response


def _http_options(token: str | None, timeout: float, verify: bool | str) -> dict:
    """The httpx client options both clients use; a ``verify`` path becomes an SSL context
    trusting that CA bundle."""
    if isinstance(verify, str):
        import ssl

        verify = ssl.create_default_context(cafile=verify)
    return {"headers": _auth(token), "timeout": timeout, "verify": verify}


def _auth(token: str | None) -> dict[str, str]:
    return {"authorization": f"Bearer {token}"} if token else {}


def _frame_params(score_threshold: float | None, top_k: int | None) -> dict:
    params = {}
    if score_threshold is not None:
        params["score_threshold"] = score_threshold
    if top_k is not None:
        params["top_k"] = top_k
    return params


class DriveMambaClient:
    """A synchronous client of one server."""

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        timeout: float = 60.0,
        retries: int = 3,
        verify: bool | str = True,
    ) -> None:
        """``verify``: for https, True (the system's CAs), a CA bundle's path, or False."""
        self.http = httpx.Client(base_url=base_url, **_http_options(token, timeout, verify))
        self.retries = retries

    def __enter__(self) -> DriveMambaClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def _request(self, method: str, url: str, **kwargs) -> httpx.Response:
        attempt = 0
        while True:
            try:
                response = self.http.request(method, url, **kwargs)
            except httpx.ConnectError:  # never reached the server: safe to send again
                if attempt >= self.retries:
                    raise
                response = None
            if (delay := _retry_delay(response, attempt, self.retries)) is None:
                return _checked(response)
            time.sleep(delay)
            attempt += 1

    def ready(self) -> bool:
        try:
            return self.http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def model(self) -> dict:
        return self._request("GET", "/v1/model").json()

    def register(self, stream_id: str, cameras: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> dict:
        """Register (or reset) a stream with its rig."""
        return self._request("PUT", f"/v1/streams/{stream_id}", json=rig_body(cameras)).json()

    def post_frame(
        self,
        stream_id: str,
        images: Mapping[str, np.ndarray | bytes],
        timestamp: float,
        ego_to_global: np.ndarray,
        can_bus: np.ndarray | None = None,
        command: int | str = "straight",
        score_threshold: float | None = None,
        top_k: int | None = None,
    ) -> FrameResult:
        files, data = frame_parts(images, timestamp, ego_to_global, can_bus, command)
        response = self._request(
            "POST",
            f"/v1/streams/{stream_id}/frames",
            files=files,
            data=data,
            params=_frame_params(score_threshold, top_k),
        )
        return FrameResult.model_validate(response.json())

    def delete(self, stream_id: str) -> None:
        self._request("DELETE", f"/v1/streams/{stream_id}")

    def streams(self) -> list[dict]:
        return self._request("GET", "/v1/streams").json()

    def stream(self, stream_id: str, cameras: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> Stream:
        """Register the stream and return a helper that sends its frames in order."""
        self.register(stream_id, cameras)
        return Stream(self, stream_id)


@dataclass
class Stream:
    """One stream's frames, in order: timestamps must increase (checked before sending), and the
    frames after which the server started from empty memory are recorded in ``resets``."""

    client: DriveMambaClient
    stream_id: str
    last_timestamp: float | None = None
    resets: list[int] = field(default_factory=list)
    frames: int = 0

    def send(self, images, timestamp: float, ego_to_global, can_bus=None, command="straight", **options) -> FrameResult:
        if self.last_timestamp is not None and not timestamp > self.last_timestamp:
            raise ValueError(f"timestamps must increase: {timestamp} after {self.last_timestamp}")
        result = self.client.post_frame(self.stream_id, images, timestamp, ego_to_global, can_bus, command, **options)
        self.last_timestamp = timestamp
        if result.memory.reset:
            self.resets.append(self.frames)
        self.frames += 1
        return result


class AsyncDriveMambaClient:
    """The asynchronous client: the same calls as ``DriveMambaClient``, awaited."""

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        timeout: float = 60.0,
        retries: int = 3,
        verify: bool | str = True,
    ) -> None:
        self.http = httpx.AsyncClient(base_url=base_url, **_http_options(token, timeout, verify))
        self.retries = retries

    async def __aenter__(self) -> AsyncDriveMambaClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.http.aclose()

    async def _request(self, method: str, url: str, **kwargs) -> httpx.Response:
        attempt = 0
        while True:
            try:
                response = await self.http.request(method, url, **kwargs)
            except httpx.ConnectError:  # never reached the server: safe to send again
                if attempt >= self.retries:
                    raise
                response = None
            if (delay := _retry_delay(response, attempt, self.retries)) is None:
                return _checked(response)
            await asyncio.sleep(delay)
            attempt += 1

    async def model(self) -> dict:
        return (await self._request("GET", "/v1/model")).json()

    async def delete(self, stream_id: str) -> None:
        await self._request("DELETE", f"/v1/streams/{stream_id}")

    async def register(self, stream_id: str, cameras: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> dict:
        return (await self._request("PUT", f"/v1/streams/{stream_id}", json=rig_body(cameras))).json()

    async def post_frame(
        self,
        stream_id: str,
        images,
        timestamp: float,
        ego_to_global,
        can_bus=None,
        command="straight",
        score_threshold: float | None = None,
        top_k: int | None = None,
    ) -> FrameResult:
        files, data = frame_parts(images, timestamp, ego_to_global, can_bus, command)
        response = await self._request(
            "POST",
            f"/v1/streams/{stream_id}/frames",
            files=files,
            data=data,
            params=_frame_params(score_threshold, top_k),
        )
        return FrameResult.model_validate(response.json())
