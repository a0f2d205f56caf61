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

With a state store (``--state-store``, ``engine/state_store.py``) the table is a cache of the
store, which is the authority, and the streams outlive the process and move between servers:

- a frame's stream comes from the store when this server does not hold it (``resolve``), and
  under its lock ``refresh`` compares versions: the local copy is used only when it is the
  stored write (same version and write ID), else the stored one is read;
- ``save`` writes the frame's new state with a compare-and-set on the write the frame started
  from, then commits it here; when another server got there first the frame is refused (409
  ``stream_conflict``) and nothing changes on either side: no stream ever mixes two histories;
- registration and ``restore`` (a snapshot) write unconditionally; ``delete`` leaves a tombstone;
- expiry works as without a store, on the wall clock of the stream's last write (the stored
  ``saved_at``), and the key's TTL is ``forget_after_s``;
- a stored state that vanished (Redis restarted empty, or flushed) while this server held the
  stream starts the next frame from empty memory with the reset reason ``state_lost``; a
  stream neither held here nor stored is 404; the store not answering is 503
  ``state_store_unavailable``, with nothing run or committed;
- ``flush`` (the drain) writes back any held stream whose stored copy is gone.

Reset reasons: ``new``, ``expired``, ``time_gap``, ``pose_jump`` and, with a store, ``state_lost``.

All of it runs on the event loop's thread; the runtime never sees a ``Stream``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivemamba.engine import errors
from drivemamba.engine.state_store import StateCodec, StateStore, StreamRecord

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
    version: int = 0  # writes of the stream (in the state store, if any)
    write_id: str | None = None  # the stored write this copy is (None: none, or not known)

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
        store: StateStore | None = None,
        codec: StateCodec | None = None,
        wall: Callable[[], float] = time.time,
    ) -> None:
        """``store``: keep the streams there too (``codec`` then required); ``codec`` alone: snapshots."""
        if store is not None and codec is None:
            raise ValueError("a state store needs the codec of the model's states")
        self.max_streams = max_streams
        self.idle_timeout_s = idle_timeout_s
        self.forget_after_s = forget_after_s
        self.max_time_gap_s = max_time_gap_s
        self.max_pose_jump_m = max_pose_jump_m
        self.memory_capacity = memory_frames
        self.clock = clock
        self.wall = wall
        self.store = store
        self.codec = codec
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
        if self.store is not None:
            fresh = StreamRecord(
                stream_id, intrinsics, cam_to_ego, None, "new", None, None, 0, 0, self.wall(), version=0
            )
            return await self.install(stream_id, fresh)
        stream = self._streams.get(stream_id)
        if stream is not None:
            async with stream.lock:  # wait for its frame in flight, so that its commit cannot undo the reset
                stream.intrinsics, stream.cam_to_ego = intrinsics, cam_to_ego
                stream.forget_memory("new")
                stream.frames, stream.last_seen = 0, self.clock()
            return stream, False
        self._make_room()
        stream = Stream(stream_id, intrinsics, cam_to_ego, last_seen=self.clock())
        self._streams[stream_id] = stream
        return stream, True

    def _make_room(self) -> None:
        """503 unless the table has room for one more stream (after a sweep, or displacing an idle one)."""
        self.sweep()
        if len(self._streams) >= self.max_streams and not self._displace_one():
            raise errors.unavailable(
                f"the server holds {self.max_streams} streams already (delete one or wait for one to expire)",
                code="too_many_streams",
                retry_after_s=self.idle_timeout_s,
            )

    async def install(self, stream_id: str, record: StreamRecord) -> tuple[Stream, bool]:
        """Register a stream with ``record``'s content (a restored snapshot; with a store, also a
        registration), replacing what the stream held; returns it and whether it is new. With a
        store it is written there first (unconditionally): a store error changes nothing here."""
        stream = self._streams.get(stream_id)
        added = stream is None
        if stream is None:
            self._make_room()
            stream = Stream(stream_id, record.intrinsics, record.cam_to_ego, last_seen=self.clock())
            self._streams[stream_id] = stream
        async with stream.lock:  # wait for its frame in flight, so that its commit cannot undo this
            try:
                if self.store is not None:
                    assert self.codec is not None
                    written = await self.store.register(stream_id, self.codec.encode(record), stream.version)
                    write_id, version, existed = written.write_id, written.version, written.existed
                else:
                    write_id, version, existed = None, stream.version + 1, not added
            except BaseException:
                if added and self._streams.get(stream_id) is stream:
                    del self._streams[stream_id]
                raise
            if self._streams.get(stream_id) is not stream:  # deleted while the store was written
                self._make_room()
                self._streams[stream_id] = stream
            self._apply(stream, record, write_id, version)
        return stream, not existed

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
        if self.store is not None:  # a tombstone first (a blocking round trip), so that every server learns of it
            stream = self._streams.get(stream_id)
            live = self.store.delete(stream_id, stream.version if stream is not None else 0)
            if stream is None and not live:
                self.get(stream_id)  # the 404
            if stream is not None and self._streams.get(stream_id) is stream:
                del self._streams[stream_id]
                stream.forget_memory("deleted")
            return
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

    # --- the state store and snapshots ------------------------------------------------------

    def record(self, stream: Stream) -> StreamRecord:
        """The stream as it stands (its snapshot)."""
        return StreamRecord(
            stream_id=stream.stream_id,
            intrinsics=stream.intrinsics,
            cam_to_ego=stream.cam_to_ego,
            state=stream.state,
            pending_reset=None if stream.state is not None else (stream.pending_reset or "new"),
            last_timestamp=stream.last_timestamp,
            last_pose=stream.last_pose,
            frames=stream.frames,
            memory_frames=stream.memory_frames if stream.state is not None else 0,
            saved_at=self.wall() - (self.clock() - stream.last_seen),
            version=stream.version,
        )

    def _apply(self, stream: Stream, record: StreamRecord, write_id: str | None, version: int) -> None:
        """Make ``stream`` the record; its idle time is the record's age (a record idle past the
        timeout has its memory expired now and starts a fresh idle time, so that a restored old
        snapshot is not forgotten at once)."""
        stream.intrinsics, stream.cam_to_ego = record.intrinsics, record.cam_to_ego
        stream.state, stream.pending_reset = record.state, record.pending_reset
        stream.last_timestamp, stream.last_pose = record.last_timestamp, record.last_pose
        stream.frames, stream.memory_frames = record.frames, record.memory_frames
        stream.version, stream.write_id = version, write_id
        now, age = self.clock(), max(0.0, self.wall() - record.saved_at)
        stream.last_seen = now - age
        if age > self.idle_timeout_s:
            if stream.state is not None:
                stream.forget_memory("expired")
                self.expired_total += 1
                self.on_expire(stream)
            stream.last_seen = now

    async def resolve(self, stream_id: str) -> Stream:
        """The stream for a frame: the one held here, else (with a store) the stored one, else 404."""
        if self.store is None or stream_id in self._streams:
            return self.get(stream_id)
        found = await self.store.load(stream_id, None)
        if stream_id in self._streams:  # another frame of it brought it in meanwhile
            return self.get(stream_id)
        if found.kind != "record" or found.data is None:
            return self.get(stream_id)  # the 404
        assert self.codec is not None
        record = self.codec.decode(found.data, what=f"the stored state of stream {stream_id!r}")
        self._make_room()
        stream = Stream(stream_id, record.intrinsics, record.cam_to_ego, last_seen=self.clock())
        self._apply(stream, record, found.write_id, found.version)
        self._streams[stream_id] = stream
        return stream

    async def refresh(self, stream: Stream) -> None:
        """Bring the stream up to the stored version (the caller holds ``stream.lock``): 404 when it
        was deleted, a ``state_lost`` reset when its stored state vanished; no store: nothing."""
        if self.store is None:
            return
        found = await self.store.load(stream.stream_id, stream.write_id)
        if found.kind == "same":
            return
        if found.kind == "record" and found.data is not None:
            assert self.codec is not None
            record = self.codec.decode(found.data, what=f"the stored state of stream {stream.stream_id!r}")
            self._apply(stream, record, found.write_id, found.version)
        elif found.kind == "deleted":
            if self._streams.get(stream.stream_id) is stream:
                del self._streams[stream.stream_id]
            stream.forget_memory("deleted")
            raise errors.not_found(f"stream {stream.stream_id!r} was deleted")
        elif stream.write_id is not None:  # missing, though this server saw it stored: the store lost it
            stream.forget_memory("state_lost")
            stream.write_id = None  # the next write expects no record

    async def save(
        self, stream: Stream, admission: Admission, timestamp: float, ego_to_global: np.ndarray, state: Arrays
    ) -> int:
        """``commit``, with a store written first (compare-and-set on the write the frame started
        from: 409 ``stream_conflict`` when another write came first, and then nothing changes)."""
        if self.store is not None:
            assert self.codec is not None
            record = StreamRecord(
                stream_id=stream.stream_id,
                intrinsics=stream.intrinsics,
                cam_to_ego=stream.cam_to_ego,
                state=state,
                pending_reset=None,
                last_timestamp=timestamp,
                last_pose=np.asarray(ego_to_global, dtype=np.float64),
                frames=stream.frames + 1,
                memory_frames=min(admission.memory_frames + 1, self.memory_capacity),
                saved_at=self.wall(),
                version=stream.version + 1,
            )
            write_id = await self.store.commit(
                stream.stream_id, stream.write_id, record.version, self.codec.encode(record)
            )
            stream.version, stream.write_id = record.version, write_id
        return self.commit(stream, admission, timestamp, ego_to_global, state)

    async def flush(self) -> dict[str, int]:
        """Make sure the store holds every stream held here (the drain): those whose stored copy is
        gone are written back; returns how many were stored already, written and superseded
        (changed or deleted elsewhere, left alone)."""
        counts = {"stored": 0, "written": 0, "superseded": 0}
        if self.store is None:
            return counts
        assert self.codec is not None
        for stream in list(self._streams.values()):
            async with stream.lock:
                found = await self.store.load(stream.stream_id, stream.write_id)
                if found.kind == "same":
                    counts["stored"] += 1
                elif found.kind == "missing":
                    record = self.record(stream)
                    record.version = stream.version + 1
                    try:
                        write_id = await self.store.commit(
                            stream.stream_id, None, record.version, self.codec.encode(record)
                        )
                    except errors.ServerError as error:
                        if error.status == 503:
                            raise
                        counts["superseded"] += 1  # written or deleted elsewhere since the load
                        continue
                    stream.version, stream.write_id = record.version, write_id
                    counts["written"] += 1
                else:
                    counts["superseded"] += 1
        return counts
