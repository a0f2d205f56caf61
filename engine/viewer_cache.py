"""The live viewer's memory: each stream's last frame, its answer and a few recent figures.

This module owns what the viewer page (``server/viewer/``) shows and nothing else; the data
plane feeds it and the stream table stays as it is. Per stream it keeps:

- the last frame only: its index, timestamp and pose, the rig it ran with (references to the
  stream's arrays, which are replaced, never changed, when a rig is registered again), the
  camera images as they arrived (the JPEG or PNG bytes of a REST frame; none for a frame that
  came as tensors) and the answer sent back (the same dict, not a copy);
- bounded figures: the arrival times of the last ``ARRIVALS`` frames (frames/s), the last
  ``LATENCIES`` latencies, the last reset and its reason, and the ego's last ``PATH_POINTS``
  positions since the last reset (its recent path).

So the memory held is one frame per stream, and the data plane drops the entry of a stream that
the table no longer holds. A frame's record has two steps: ``record_step`` when the model step is
done (every transport), ``record_answer`` when the answer is made (REST and in-process frames);
both run on the event loop's thread, with no ``await`` between them, so a reader never sees a
frame's answer beside another frame's images. Each record gets a new ``key``: the ETag of
``last_body`` and what an image request names to get that frame's image.
"""

from __future__ import annotations

import itertools
import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

ARRIVALS = 64  # frame arrival times kept per stream (frames/s)
RATE_WINDOW_S = 5.0  # frames/s is counted over this window
LATENCIES = 32  # latencies kept per stream (the mean)
PATH_POINTS = 40  # ego positions kept per stream: 20 s at nuScenes' 2 Hz keyframes


@dataclass
class LastFrame:
    """One stream's last frame, as the viewer shows it."""

    key: int
    frame_index: int
    timestamp: float
    ego_to_global: np.ndarray  # [4, 4] float64
    intrinsics: np.ndarray  # [cameras, 3, 3]
    cam_to_ego: np.ndarray  # [cameras, 4, 4]
    reset_reason: str | None
    images: dict[str, bytes] | None = None  # camera -> the bytes as received
    answer: dict | None = None  # the answer sent back
    body: bytes | None = None  # ``last_body``'s JSON, made once on the first request


@dataclass
class Trace:
    """One stream's recent figures and its last frame."""

    first_seen: float
    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=ARRIVALS))
    latencies_ms: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCIES))
    path: deque[np.ndarray] = field(default_factory=lambda: deque(maxlen=PATH_POINTS))  # global x, y, z
    last_reset: dict | None = None  # {"frame_index", "reason", "at"}
    last: LastFrame | None = None


def image_media_type(data: bytes) -> str:
    """The media type of an image the decoder accepted: PNG or JPEG."""
    return "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"


class ViewerCache:
    def __init__(self, cameras: tuple[str, ...] | list[str], clock: Callable[[], float] = time.monotonic) -> None:
        self.cameras = tuple(cameras)
        self.clock = clock
        self._traces: dict[str, Trace] = {}
        self._keys = itertools.count(1)

    def __len__(self) -> int:
        return len(self._traces)

    def __contains__(self, stream_id: str) -> bool:
        return stream_id in self._traces

    # --- recording --------------------------------------------------------------------------

    def record_step(
        self,
        stream_id: str,
        frame_index: int,
        timestamp: float,
        ego_to_global: np.ndarray,
        intrinsics: np.ndarray,
        cam_to_ego: np.ndarray,
        reset_reason: str | None,
        latency_ms: float,
    ) -> None:
        """A frame's model step is done: it becomes the stream's last frame (with no answer yet)."""
        now = self.clock()
        trace = self._traces.get(stream_id)
        if trace is None:
            trace = self._traces[stream_id] = Trace(first_seen=now)
        trace.arrivals.append(now)
        trace.latencies_ms.append(latency_ms)
        if reset_reason is not None:
            trace.last_reset = {"frame_index": frame_index, "reason": reset_reason, "at": now}
            trace.path.clear()
        pose = np.asarray(ego_to_global, dtype=np.float64)
        trace.path.append(pose[:3, 3].copy())
        trace.last = LastFrame(
            key=next(self._keys),
            frame_index=frame_index,
            timestamp=timestamp,
            ego_to_global=pose,
            intrinsics=intrinsics,
            cam_to_ego=cam_to_ego,
            reset_reason=reset_reason,
        )

    def record_answer(
        self, stream_id: str, frame_index: int, answer: dict, images: dict[str, bytes] | None, latency_ms: float
    ) -> None:
        """The answer of the frame ``record_step`` recorded last (and its images as received)."""
        trace = self._traces.get(stream_id)
        if trace is None or trace.last is None or trace.last.frame_index != frame_index or trace.last.answer:
            return  # the stream was dropped meanwhile, or a newer frame is recorded
        trace.last.answer, trace.last.images = answer, images
        trace.last.key, trace.last.body = next(self._keys), None
        if trace.latencies_ms:
            trace.latencies_ms[-1] = latency_ms  # the full latency replaces the step's queue + inference

    def forget(self, stream_id: str) -> None:
        self._traces.pop(stream_id, None)

    def keep_only(self, alive: Callable[[str], bool]) -> None:
        """Drop the entries of the streams that ``alive`` says are gone."""
        for stream_id in [s for s in self._traces if not alive(s)]:
            del self._traces[stream_id]

    # --- reading ----------------------------------------------------------------------------

    def summary(self, stream_id: str) -> dict:
        """The figures of the streams table: frames/s, the last reset, latency, the last frame."""
        trace = self._traces.get(stream_id)
        if trace is None:
            return {"frames_per_s": 0.0, "last_reset": None, "latency_ms": None, "last_frame": None}
        now = self.clock()
        recent = sum(1 for t in trace.arrivals if now - t <= RATE_WINDOW_S)
        span = min(RATE_WINDOW_S, max(now - trace.first_seen, 1.0))
        reset = trace.last_reset
        last = trace.last
        latencies = trace.latencies_ms
        return {
            "frames_per_s": round(recent / span, 3),
            "last_reset": None
            if reset is None
            else {"frame_index": reset["frame_index"], "reason": reset["reason"], "age_s": round(now - reset["at"], 3)},
            "latency_ms": None
            if not latencies
            else {"last": round(latencies[-1], 3), "mean": round(sum(latencies) / len(latencies), 3)},
            "last_frame": None
            if last is None
            else {
                "key": last.key,
                "frame_index": last.frame_index,
                "timestamp": last.timestamp,
                "age_s": round(now - trace.arrivals[-1], 3),
                "answer": last.answer is not None,
                "images": last.images is not None,
                "detections": len(last.answer["detections"]) if last.answer else None,
            },
        }

    def last(self, stream_id: str) -> LastFrame | None:
        trace = self._traces.get(stream_id)
        return None if trace is None else trace.last

    def last_body(self, stream_id: str) -> tuple[bytes, int] | None:
        """The JSON of the stream's last frame (made once per frame) and its key; None: no frame."""
        trace = self._traces.get(stream_id)
        if trace is None or trace.last is None:
            return None
        last = trace.last
        if last.body is None:
            last.body = json.dumps(self._last_json(stream_id, trace, last), separators=(",", ":")).encode()
        return last.body, last.key

    def image(self, stream_id: str, camera: str) -> tuple[bytes, int] | None:
        """A camera's image of the stream's last frame and the frame's key; None: none kept."""
        last = self.last(stream_id)
        if last is None or last.images is None or camera not in last.images:
            return None
        return last.images[camera], last.key

    def _last_json(self, stream_id: str, trace: Trace, last: LastFrame) -> dict:
        to_ego = np.linalg.inv(last.ego_to_global)
        path = np.array(trace.path, dtype=np.float64).reshape(-1, 3) @ to_ego[:3, :3].T + to_ego[:3, 3]
        return {
            "stream_id": stream_id,
            "key": last.key,
            "frame_index": last.frame_index,
            "timestamp": last.timestamp,
            "reset_reason": last.reset_reason,
            "rig": {
                camera: {
                    "intrinsics": np.asarray(last.intrinsics[i], np.float64).round(6).tolist(),
                    "cam_to_ego": np.asarray(last.cam_to_ego[i], np.float64).round(6).tolist(),
                }
                for i, camera in enumerate(self.cameras)
            },
            "images": sorted(last.images) if last.images else [],
            "ego_path": np.round(path[:, :2], 3).tolist(),  # oldest first, in this frame's ego frame
            "answer": last.answer,
        }
