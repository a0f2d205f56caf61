"""The stream table: each vehicle stream's rig, temporal memory and ordering.

A ``Stream`` holds what its next frame needs: the rig (intrinsics and cam_to_ego), the memory
state that the runtime returned last (``None``: empty), the last timestamp (float64) and pose.
``StreamTable`` owns the streams and their limits:

- ordering: each stream has an ``asyncio.Lock``; a frame holds it from admission to commit, so
  one stream's frames run one at a time in arrival order (the lock is fair). ``admit`` refuses
  a timestamp that is not after the last one (409) and changes nothing; only ``commit``, after
  a successful step, writes the new memory, so a refused or failed frame leaves no trace.
- resets: a new (or re-registered) stream, an expired one, a time gap over ``max_time_gap_s``
  or an ego jump over ``max_pose_jump_m`` starts from empty memory, and the admission says why.
- expiry: a stream idle for ``idle_timeout_s`` loses its memory and its last timestamp (the
  next frame starts afresh, ``reason: expired``) but keeps its rig; after ``forget_after_s`` it
  is removed. Expiry is checked on every access and by a periodic ``sweep``.
- bounds: at most ``max_streams`` streams; a new one first displaces the longest-idle stream
  idle past ``idle_timeout_s``, else it is refused with 503. Every stream's memory has the model's fixed size, so the
  memory held is bounded by ``max_streams`` times that.

All of it runs on the event loop's thread; the runtime never sees a ``Stream``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivemamba.engine import errors

Arrays = dict[str, np.ndarray]


@dataclass
class Stream:
    stream_id: str
    intrinsics: np.ndarray  # [cameras, 3, 3] float32
    cam_to_ego: np.ndarray  # [cameras, 4, 4] float32
    last_seen: float  # clock seconds of the last access
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    state: Arrays | None = None  # the runtime's memory for one stream (batch 1); None: empty
    pending_reset: str | None = "new"  # why the next frame starts from empty memory, if it does
    last_timestamp: float | None = None
    last_pose: np.ndarray | None = None  # ego_to_global of the last frame, float64
    frames: int = 0  # frames answered since registration
    memory_frames: int = 0  # frames the memory holds now

    @property
    def memory_bytes(self) -> int:
        return sum(a.nbytes for a in self.state.values()) if self.state else 0

    def forget_memory(self, reason: str) -> None:
        self.state, self.pending_reset = None, reason
        self.last_timestamp, self.last_pose, self.memory_frames = None, None, 0


@dataclass(frozen=True)
class Admission:
    """What a frame starts from: the memory (None: empty), the time step and why it reset."""

    state: Arrays | None
    time_delta: float  # seconds since the stream's previous frame, 0 at a reset
    reset_reason: str | None
    memory_frames: int  # earlier frames the answer draws on


class StreamTable:
    def __init__(
        self,
        max_streams: int,
        idle_timeout_s: float,
        forget_after_s: float,
        max_time_gap_s: float,
        max_pose_jump_m: float,
        memory_frames: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_streams = max_streams
        self.idle_timeout_s = idle_timeout_s
        self.forget_after_s = forget_after_s
        self.max_time_gap_s = max_time_gap_s
        self.max_pose_jump_m = max_pose_jump_m
        self.memory_capacity = memory_frames
        self.clock = clock
        self._streams: dict[str, Stream] = {}
        self.expired_total = 0
        self.on_expire: Callable[[Stream], None] = lambda stream: None

    def __len__(self) -> int:
        return len(self._streams)

    def __contains__(self, stream_id: str) -> bool:
        return stream_id in self._streams

    # --- registration -----------------------------------------------------------------------

    async def put(self, stream_id: str, intrinsics: np.ndarray, cam_to_ego: np.ndarray) -> tuple[Stream, bool]:
        """Register a stream, or reset an existing one with a new rig; returns it and whether it is new."""
        stream = self._streams.get(stream_id)
        if stream is not None:
            async with stream.lock:  # wait for its frame in flight, so that its commit cannot undo the reset
                stream.intrinsics, stream.cam_to_ego = intrinsics, cam_to_ego
                stream.forget_memory("new")
                stream.frames, stream.last_seen = 0, self.clock()
            return stream, False
        self.sweep()
        if len(self._streams) >= self.max_streams and not self._displace_one():
            raise errors.unavailable(
                f"the server holds {self.max_streams} streams already (delete one or wait for one to expire)",
                code="too_many_streams",
                retry_after_s=self.idle_timeout_s,
            )
        stream = Stream(stream_id, intrinsics, cam_to_ego, last_seen=self.clock())
        self._streams[stream_id] = stream
        return stream, True

    def _displace_one(self) -> bool:
        """Remove the longest-idle stream that has been idle past the timeout, if there is one."""
        now = self.clock()
        idle = [s for s in self._streams.values() if not s.lock.locked() and now - s.last_seen > self.idle_timeout_s]
        if not idle:
            return False
        del self._streams[min(idle, key=lambda s: s.last_seen).stream_id]
        return True

    def get(self, stream_id: str) -> Stream:
        stream = self._streams.get(stream_id)
        if stream is None:
            raise errors.not_found(f"no stream {stream_id!r}: register it with PUT /v1/streams/{stream_id}")
        self._expire_if_idle(stream, self.clock())
        return stream

    def delete(self, stream_id: str) -> None:
        stream = self.get(stream_id)
        del self._streams[stream_id]
        stream.forget_memory("deleted")

    def streams(self) -> list[Stream]:
        self.sweep()
        return list(self._streams.values())

    # --- expiry -----------------------------------------------------------------------------

    def idle_s(self, stream: Stream) -> float:
        return self.clock() - stream.last_seen

    def _expire_if_idle(self, stream: Stream, now: float, lock_held: bool = False) -> None:
        busy = stream.lock.locked() and not lock_held  # a frame in flight keeps its stream alive
        if stream.state is not None and not busy and now - stream.last_seen > self.idle_timeout_s:
            stream.forget_memory("expired")
            self.expired_total += 1
            self.on_expire(stream)

    def sweep(self) -> None:
        """Expire idle streams and remove the long-forgotten ones."""
        now = self.clock()
        for stream in list(self._streams.values()):
            self._expire_if_idle(stream, now)
            if not stream.lock.locked() and now - stream.last_seen > self.forget_after_s:
                del self._streams[stream.stream_id]

    # --- frames -----------------------------------------------------------------------------

    def check_order(self, stream: Stream, timestamp: float) -> None:
        """409 unless ``timestamp`` is after the stream's last frame."""
        last = stream.last_timestamp
        if last is not None and not timestamp > last:
            raise errors.conflict(
                f"timestamp {timestamp!r} is not after the stream's last frame ({last!r}); frames must come in order",
                code="out_of_order",
            )

    def admit(self, stream: Stream, timestamp: float, ego_to_global: np.ndarray) -> Admission:
        """Check a frame against the stream (the caller holds ``stream.lock``); changes nothing."""
        now = self.clock()
        self._expire_if_idle(stream, now, lock_held=True)
        stream.last_seen = now
        self.check_order(stream, timestamp)
        last = stream.last_timestamp
        reason = (stream.pending_reset or "new") if stream.state is None else None
        if reason is None and last is not None and timestamp - last > self.max_time_gap_s:
            reason = "time_gap"
        if reason is None and stream.last_pose is not None:
            jump = float(np.linalg.norm(ego_to_global[:3, 3] - stream.last_pose[:3, 3]))
            if jump > self.max_pose_jump_m:
                reason = "pose_jump"
        if reason is not None:
            return Admission(state=None, time_delta=0.0, reset_reason=reason, memory_frames=0)
        return Admission(
            state=stream.state,
            time_delta=float(np.float64(timestamp) - np.float64(last)),
            reset_reason=None,
            memory_frames=stream.memory_frames,
        )

    def commit(
        self, stream: Stream, admission: Admission, timestamp: float, ego_to_global: np.ndarray, state: Arrays
    ) -> int:
        """Store a frame's new memory (the caller holds ``stream.lock``); returns the frame's index."""
        stream.state = state
        stream.pending_reset = None
        stream.last_timestamp = timestamp
        stream.last_pose = np.array(ego_to_global, dtype=np.float64)
        stream.memory_frames = min(admission.memory_frames + 1, self.memory_capacity)
        stream.last_seen = self.clock()
        stream.frames += 1
        return stream.frames - 1
