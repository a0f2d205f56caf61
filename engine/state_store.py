"""Stream state beyond one process: its bytes (a safetensors file) and the shared store (Redis).

The format (``StateCodec``). One stream's state is one safetensors file: the tensors
``rig.intrinsics`` [cameras, 3, 3] and ``rig.cam_to_ego`` [cameras, 4, 4] (float32),
``last_pose`` [4, 4] (float64, absent before the first frame) and ``state.<name>`` for each
memory tensor of the contract (``core.contract.state_spec``, batch 1, raw float32 and bool;
absent when the memory is empty); the metadata (strings) hold the format and its version, the
model's identity (name, version and a hash of its config), the stream's ID, version, frame and
memory-frame counts, its last timestamp (``repr`` of the float64, exact), why its next frame
resets, if it does, and when it was last written (wall clock). The snapshot API
(``GET/PUT /v1/streams/{id}/state``) sends the same bytes. ``decode`` refuses a file of another
model (409 ``model_mismatch``) and anything that is not such a file, or holds tensors off the
contract, non-finite numbers or inconsistent counts (422 ``invalid_state``).

The store (``RedisStateStore``, ``--state-store redis://HOST:PORT/DB``). One Redis hash per
stream, ``drivemamba:stream:<id>``: ``v`` its version (counts the writes), ``w`` the write's
random ID, ``b`` the state's bytes and ``d`` "1" for a deleted stream (a tombstone, so that a
server still holding the stream learns of the deletion). Every write sets the key's TTL to
``forget_after_s``. Four Lua scripts do each step in one round trip, atomically:

- ``load(id, known)``: "same" when the stored write is ``known`` (the caller's copy is current:
  no bytes are sent), else the record, "deleted" or "missing";
- ``commit(id, expected, ...)``: a compare-and-set on the write ID (optimistic concurrency):
  it writes only if the stored write is still the one the frame started from (none: the key
  must be absent), else it answers 409 ``stream_conflict`` (another server changed the stream
  meanwhile) or 404 (deleted);
- ``register(id, ...)``: an unconditional write (registration, restore), the version one past
  the stored one;
- ``delete(id)``: the tombstone (a blocking call: deletion is synchronous in the data plane).

A write ID (not the version number alone) decides whether a copy is current, so that after
Redis lost its data two lineages that reach the same version number never pass for each other.
Any Redis error (down, restarting, loading, out of memory) is a 503 ``state_store_unavailable``:
a frame never runs on, or silently drops, a state it could not read or write. redis-py is
imported only when a store is configured.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import secrets
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from drivemamba.core.contract import state_spec
from drivemamba.engine import errors

if TYPE_CHECKING:
    from drivemamba.core.config import DriveMambaConfig

Arrays = dict[str, np.ndarray]
FORMAT = "drivemamba-stream-state"
FORMAT_VERSION = "1"
KEY_PREFIX = "drivemamba:stream:"
REASON = re.compile(r"^[a-z_]{1,32}$")


@dataclass(frozen=True)
class ModelIdentity:
    """What a state belongs to: a state of another model (or weights) is never run."""

    name: str
    version: str
    config_hash: str

    @classmethod
    def of(cls, name: str, version: str, cfg: DriveMambaConfig) -> ModelIdentity:
        canonical = json.dumps(cfg.to_dict(), sort_keys=True, separators=(",", ":"))
        return cls(name, version, hashlib.sha256(canonical.encode()).hexdigest()[:16])

    def __str__(self) -> str:
        return f"{self.name} {self.version} (config {self.config_hash})"


@dataclass
class StreamRecord:
    """One stream's state, as stored and sent: everything its next frame needs."""

    stream_id: str
    intrinsics: np.ndarray  # [cameras, 3, 3] float32
    cam_to_ego: np.ndarray  # [cameras, 4, 4] float32
    state: Arrays | None  # the memory (batch 1); None: empty
    pending_reset: str | None  # why the next frame starts from empty memory, if it does
    last_timestamp: float | None
    last_pose: np.ndarray | None  # [4, 4] float64
    frames: int  # frames answered since registration
    memory_frames: int  # frames the memory holds
    saved_at: float  # wall-clock seconds of the stream's last access
    version: int  # informational in the bytes; the store's own counter is authoritative


class StateCodec:
    """A model's stream states <-> safetensors bytes."""

    def __init__(self, identity: ModelIdentity, cfg: DriveMambaConfig) -> None:
        self.identity = identity
        self.cfg = cfg
        self._specs = state_spec(cfg)

    def encode(self, record: StreamRecord) -> bytes:
        from safetensors.numpy import save

        tensors: Arrays = {
            "rig.intrinsics": np.ascontiguousarray(record.intrinsics, dtype=np.float32),
            "rig.cam_to_ego": np.ascontiguousarray(record.cam_to_ego, dtype=np.float32),
        }
        if record.last_pose is not None:
            tensors["last_pose"] = np.ascontiguousarray(record.last_pose, dtype=np.float64)
        if record.state is not None:
            for spec in self._specs:
                tensors[f"state.{spec.name}"] = np.ascontiguousarray(record.state[spec.name], dtype=spec.dtype)
        metadata = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "model.name": self.identity.name,
            "model.version": self.identity.version,
            "model.config_hash": self.identity.config_hash,
            "stream_id": record.stream_id,
            "version": str(record.version),
            "frames": str(record.frames),
            "memory_frames": str(record.memory_frames),
            "last_timestamp": "" if record.last_timestamp is None else repr(float(record.last_timestamp)),
            "pending_reset": record.pending_reset or "",
            "saved_at": repr(float(record.saved_at)),
        }
        return save(tensors, metadata=metadata)

    def decode(self, data: bytes, what: str = "the snapshot") -> StreamRecord:
        """The record in ``data``: 409 ``model_mismatch`` for another model's, 422 ``invalid_state``
        for anything else that is not a valid state of this model."""
        tensors, meta = self._read(data, what)

        def bad(message: str) -> errors.ServerError:
            return errors.invalid(f"{what} is not a valid stream state: {message}", code="invalid_state")

        if meta.get("format") != FORMAT:
            raise bad(f"its format is {meta.get('format')!r}, not {FORMAT!r}")
        if meta.get("format_version") != FORMAT_VERSION:
            raise bad(f"format version {meta.get('format_version')!r}; this server reads version {FORMAT_VERSION}")
        given = ModelIdentity(*(meta.get(f"model.{k}", "?") for k in ("name", "version", "config_hash")))
        if given != self.identity:
            raise errors.conflict(
                f"{what} belongs to the model {given}; this server runs {self.identity}", code="model_mismatch"
            )
        n = self.cfg.num_cameras
        expected: dict[str, tuple[tuple[int, ...], str]] = {
            "rig.intrinsics": ((n, 3, 3), "float32"),
            "rig.cam_to_ego": ((n, 4, 4), "float32"),
            "last_pose": ((4, 4), "float64"),
            **{f"state.{s.name}": (s.concrete_shape(1), s.dtype) for s in self._specs},
        }
        unknown = sorted(set(tensors) - set(expected))
        if unknown:
            raise bad(f"unknown tensors {unknown}")
        for name, (shape, dtype) in expected.items():
            if name not in tensors:
                continue
            array = tensors[name]
            if array.shape != shape or str(array.dtype) != dtype:
                raise bad(f"{name} must be {dtype} {shape}, got {array.dtype} {array.shape}")
            if array.dtype.kind == "f" and not np.isfinite(array).all():
                raise bad(f"{name} holds non-finite numbers")
        for name in ("rig.intrinsics", "rig.cam_to_ego"):
            if name not in tensors:
                raise bad(f"{name} is missing")
        held = [s.name for s in self._specs if f"state.{s.name}" in tensors]
        if held and len(held) != len(self._specs):
            raise bad(f"the memory is partial: it has {held} of {[s.name for s in self._specs]}")
        try:
            version, frames, memory_frames = int(meta["version"]), int(meta["frames"]), int(meta["memory_frames"])
            last = float(meta["last_timestamp"]) if meta.get("last_timestamp") else None
            saved_at = float(meta["saved_at"])
        except (KeyError, ValueError) as error:
            raise bad(f"its metadata is incomplete or not numbers ({error})") from None
        if version < 0 or frames < 0 or not 0 <= memory_frames <= min(frames, self.cfg.memory_frames):
            raise bad(f"inconsistent counts: version {version}, frames {frames}, memory frames {memory_frames}")
        if (last is not None and not math.isfinite(last)) or not math.isfinite(saved_at):
            raise bad("its last timestamp or write time is not finite")
        reason = meta.get("pending_reset") or None
        if reason is not None and not REASON.match(reason):
            raise bad(f"reset reason {reason!r} is not a reason")
        state = {s.name: tensors[f"state.{s.name}"] for s in self._specs} if held else None
        if state is not None and (last is None or "last_pose" not in tensors or reason is not None):
            raise bad("a memory needs the last timestamp and pose, and no pending reset")
        if state is None and reason is None:
            raise bad("an empty memory needs the reason its next frame resets")
        return StreamRecord(
            stream_id=meta.get("stream_id", ""),
            intrinsics=tensors["rig.intrinsics"],
            cam_to_ego=tensors["rig.cam_to_ego"],
            state=state,
            pending_reset=reason,
            last_timestamp=last,
            last_pose=tensors.get("last_pose"),
            frames=frames,
            memory_frames=memory_frames if state is not None else 0,
            saved_at=saved_at,
            version=version,
        )

    @staticmethod
    def _read(data: bytes, what: str) -> tuple[Arrays, dict[str, str]]:
        from safetensors import SafetensorError
        from safetensors.numpy import load

        try:
            tensors = load(bytes(data))
            header_size = int.from_bytes(data[:8], "little")
            header = json.loads(bytes(data[8 : 8 + header_size]))
        except (SafetensorError, ValueError, TypeError, OverflowError) as error:
            message = f"{what} is not a safetensors file ({type(error).__name__}: {error})"
            raise errors.invalid(message, code="invalid_state") from None
        meta = header.get("__metadata__") or {}
        return tensors, {str(k): str(v) for k, v in meta.items()}


# --- the store ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Found:
    """What ``load`` found: ``same`` (the caller's copy is the stored one), ``record`` (another
    write: its bytes), ``deleted`` (a tombstone) or ``missing`` (never stored, expired or lost)."""

    kind: Literal["same", "record", "deleted", "missing"]
    write_id: str | None = None
    version: int = 0
    data: bytes | None = None


@dataclass(frozen=True)
class Written:
    write_id: str
    version: int
    existed: bool  # a live (not deleted) record was there before


class StateStore(Protocol):
    async def load(self, stream_id: str, known_write_id: str | None) -> Found: ...

    async def commit(self, stream_id: str, expected_write_id: str | None, version: int, data: bytes) -> str: ...

    async def register(self, stream_id: str, data: bytes, version_hint: int) -> Written: ...

    def delete(self, stream_id: str, version_hint: int) -> bool: ...

    async def close(self) -> None: ...


_LOAD = """
local f = redis.call('HMGET', KEYS[1], 'w', 'd', 'v')
if not f[1] then return {'missing'} end
if f[2] == '1' then return {'deleted', f[1], f[3]} end
if f[1] == ARGV[1] then return {'same', f[1], f[3]} end
return {'record', f[1], f[3], redis.call('HGET', KEYS[1], 'b')}
"""
_COMMIT = """
local f = redis.call('HMGET', KEYS[1], 'w', 'd')
if f[1] and f[2] == '1' then return 'deleted' end
if (f[1] or '') ~= ARGV[1] then return 'conflict' end
redis.call('HSET', KEYS[1], 'w', ARGV[2], 'v', ARGV[3], 'b', ARGV[4], 'd', '0')
redis.call('PEXPIRE', KEYS[1], ARGV[5])
return 'ok'
"""
_REGISTER = """
local f = redis.call('HMGET', KEYS[1], 'w', 'd', 'v')
local live = 0
if f[1] and f[2] ~= '1' then live = 1 end
local v = math.max(tonumber(f[3] or '0'), tonumber(ARGV[2])) + 1
redis.call('HSET', KEYS[1], 'w', ARGV[1], 'v', tostring(v), 'b', ARGV[3], 'd', '0')
redis.call('PEXPIRE', KEYS[1], ARGV[4])
return {v, live}
"""
_DELETE = """
local f = redis.call('HMGET', KEYS[1], 'w', 'd', 'v')
local live = 0
if f[1] and f[2] ~= '1' then live = 1 end
local v = math.max(tonumber(f[3] or '0'), tonumber(ARGV[2])) + 1
redis.call('DEL', KEYS[1])
redis.call('HSET', KEYS[1], 'w', ARGV[1], 'v', tostring(v), 'd', '1')
redis.call('PEXPIRE', KEYS[1], ARGV[3])
return live
"""


def check_url(url: str) -> str:
    if not url.startswith(("redis://", "rediss://", "unix://")):
        raise ValueError(f"the state store must be a redis://HOST:PORT/DB URL (or rediss://, unix://), not {url!r}")
    return url


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


class RedisStateStore:
    """Stream states in Redis (see the module's docstring); ``ttl_s``: the streams' ``forget_after_s``."""

    def __init__(self, url: str, ttl_s: float, timeout_s: float = 2.0) -> None:
        import redis
        import redis.asyncio
        import redis.asyncio.retry
        import redis.retry
        from redis.backoff import NoBackoff

        self.url = check_url(url)
        self.ttl_ms = max(1, round(ttl_s * 1000))
        self._redis_error = redis.RedisError
        # one retry, at once: a pooled connection that Redis dropped (a restart) reconnects; a Redis
        # that is down fails fast
        options: dict[str, Any] = {
            "socket_timeout": timeout_s,
            "socket_connect_timeout": timeout_s,
            "retry_on_error": [redis.ConnectionError, redis.TimeoutError],
        }
        self._client = redis.asyncio.Redis.from_url(url, retry=redis.asyncio.retry.Retry(NoBackoff(), 1), **options)
        self._sync = redis.Redis.from_url(url, retry=redis.retry.Retry(NoBackoff(), 1), **options)
        self._load = self._client.register_script(_LOAD)
        self._commit = self._client.register_script(_COMMIT)
        self._register = self._client.register_script(_REGISTER)
        self._delete = self._sync.register_script(_DELETE)

    @property
    def where(self) -> str:
        """The URL without a password."""
        return re.sub(r"//[^@/]*@", "//***@", self.url)

    def _unavailable(self, error: Exception) -> errors.ServerError:
        return errors.unavailable(
            f"the state store ({self.where}) is unavailable: {type(error).__name__}: {error}",
            code="state_store_unavailable",
            retry_after_s=1,
        )

    def ping(self) -> None:
        """Raise the 503 unless Redis answers (blocking)."""
        try:
            self._sync.ping()
        except self._redis_error as error:
            raise self._unavailable(error) from None

    async def load(self, stream_id: str, known_write_id: str | None) -> Found:
        try:
            reply = await self._load(keys=[KEY_PREFIX + stream_id], args=[known_write_id or ""])
        except self._redis_error as error:
            raise self._unavailable(error) from None
        kind = _text(reply[0])
        if kind == "missing":
            return Found("missing")
        write_id, version = _text(reply[1]), int(_text(reply[2] or b"0"))
        if kind == "record":
            return Found("record", write_id, version, bytes(reply[3]))
        return Found("same" if kind == "same" else "deleted", write_id, version)

    async def commit(self, stream_id: str, expected_write_id: str | None, version: int, data: bytes) -> str:
        """Write ``data`` as ``version`` if the stored write is still ``expected_write_id``; its new write ID."""
        write_id = secrets.token_hex(8)
        args = [expected_write_id or "", write_id, str(version), data, str(self.ttl_ms)]
        try:
            outcome = _text(await self._commit(keys=[KEY_PREFIX + stream_id], args=args))
        except self._redis_error as error:
            raise self._unavailable(error) from None
        if outcome == "deleted":
            raise errors.not_found(f"stream {stream_id!r} was deleted")
        if outcome == "conflict":
            raise errors.conflict(
                f"stream {stream_id!r} was changed elsewhere (another server ran one of its frames, or it was "
                "registered again) while this frame ran; the frame was not committed",
                code="stream_conflict",
            )
        return write_id

    async def register(self, stream_id: str, data: bytes, version_hint: int) -> Written:
        write_id = secrets.token_hex(8)
        try:
            reply = await self._register(
                keys=[KEY_PREFIX + stream_id], args=[write_id, str(version_hint), data, str(self.ttl_ms)]
            )
        except self._redis_error as error:
            raise self._unavailable(error) from None
        return Written(write_id, int(reply[0]), bool(int(reply[1])))

    def delete(self, stream_id: str, version_hint: int) -> bool:
        """Leave a tombstone (blocking); whether a live record was there."""
        try:
            live = self._delete(
                keys=[KEY_PREFIX + stream_id], args=[secrets.token_hex(8), str(version_hint), str(self.ttl_ms)]
            )
        except self._redis_error as error:
            raise self._unavailable(error) from None
        return bool(int(live))

    async def close(self) -> None:
        await self._client.aclose()
        self._sync.close()


def open_store(url: str, ttl_s: float, timeout_s: float) -> StateStore:
    """The store for ``--state-store`` (Redis is the one kind)."""
    return RedisStateStore(url, ttl_s, timeout_s)
