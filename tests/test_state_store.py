"""The stream state store in-process: the format, and stream tables sharing a real Redis.

A real ``redis-server`` (Debian's; installed with apt-get when missing and the tests run as
root, else the tests skip) runs on a free port of 127.0.0.1 in a temporary folder, with no
persistence. Two ``StreamTable``s, each with its own ``RedisStateStore``, stand for two servers:
they run frames of one stream in turns, race on it, delete it, lose it (Redis flushed or
restarted) and see Redis down. ``RedisServer`` and the ``redis_server`` fixture are shared with
``test_state_store_servers.py``.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.contract import state_spec
from drivemamba.engine import errors
from drivemamba.engine.state_store import (
    KEY_PREFIX,
    ModelIdentity,
    RedisStateStore,
    StateCodec,
    StreamRecord,
)
from drivemamba.engine.streams import StreamTable

CFG = DriveMambaConfig.variant("test")
IDENTITY = ModelIdentity.of("test-random-0", "1.0", CFG)
CODEC = StateCodec(IDENTITY, CFG)
RIG = (np.tile(np.eye(3, dtype=np.float32), (CFG.num_cameras, 1, 1)), np.tile(np.eye(4, dtype=np.float32), (6, 1, 1)))


# --- the format ---------------------------------------------------------------------------------


def random_state(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    state = {}
    for spec in state_spec(CFG):
        shape = spec.concrete_shape(1)
        state[spec.name] = rng.random(shape) > 0.5 if spec.dtype == "bool" else rng.standard_normal(shape, np.float32)
    return state


def record(state=None, **changes) -> StreamRecord:
    values = dict(
        stream_id="s",
        intrinsics=RIG[0],
        cam_to_ego=RIG[1],
        state=state,
        pending_reset=None if state is not None else "new",
        last_timestamp=1_700_000_000.123456789 if state is not None else None,
        last_pose=np.eye(4) * 1.5 if state is not None else None,
        frames=3 if state is not None else 0,
        memory_frames=2 if state is not None else 0,
        saved_at=time.time(),
        version=7,
    )
    return StreamRecord(**(values | changes))


def test_a_state_round_trips_bit_for_bit_with_the_model_identity():
    original = record(random_state(0))
    data = CODEC.encode(original)
    back = CODEC.decode(data)
    assert back.last_timestamp == original.last_timestamp  # float64, exactly
    assert back.last_pose.dtype == np.float64 and np.array_equal(back.last_pose, original.last_pose)
    for name, array in original.state.items():
        assert back.state[name].dtype == array.dtype and np.array_equal(back.state[name], array), name
    assert (back.frames, back.memory_frames, back.version, back.pending_reset) == (3, 2, 7, None)
    state_bytes = sum(a.nbytes for a in original.state.values())
    assert len(data) < state_bytes + 2048  # raw buffers and a small header
    empty = CODEC.decode(CODEC.encode(record()))
    assert empty.state is None and empty.pending_reset == "new" and empty.last_pose is None


def test_a_state_of_another_model_is_409_and_anything_else_invalid_is_422():
    data = CODEC.encode(record(random_state(0)))
    for other in (
        ModelIdentity.of("test-random-1", "1.0", CFG),
        ModelIdentity.of("test-random-0", "1.1", CFG),
        ModelIdentity.of("test-random-0", "1.0", DriveMambaConfig.variant("test", memory_topk=CFG.memory_topk + 1)),
    ):
        with pytest.raises(errors.ServerError) as refused:
            StateCodec(other, CFG).decode(data)
        assert (refused.value.status, refused.value.code) == (409, "model_mismatch")
        assert str(IDENTITY) in refused.value.message
    good = random_state(1)
    position = good["memory_position"]
    broken = {
        "garbage": b"not a safetensors file at all",
        "truncated": data[: len(data) // 2],
        "format": resave(data, meta={"format_version": "0"}),
        "nan": CODEC.encode(record(good | {"memory_age": np.full_like(good["memory_age"], np.nan)})),
        "shape": resave(data, {"state.memory_position": np.ascontiguousarray(position.transpose(0, 2, 1))}),
        "dtype": resave(data, {"state.memory_valid": good["memory_valid"].astype(np.uint8)}),
        "partial": resave(data, drop="state.memory_age"),
        "unknown": resave(data, {"extra": position}),
        "counts": CODEC.encode(record(good, memory_frames=CFG.memory_frames + 1, frames=10)),
        "no timestamp": resave(data, meta={"last_timestamp": ""}),
    }
    for what, blob in broken.items():
        with pytest.raises(errors.ServerError) as refused:
            CODEC.decode(blob)
        assert (refused.value.status, refused.value.code) == (422, "invalid_state"), (what, refused.value.message)


def resave(data: bytes, tensors: dict | None = None, drop: str | None = None, meta: dict | None = None) -> bytes:
    """A valid state's bytes with tensors replaced, added or dropped, or metadata changed."""
    import json

    from safetensors.numpy import load, save

    header = json.loads(data[8 : 8 + int.from_bytes(data[:8], "little")])
    held = {k: v for k, v in load(data).items() if k != drop}
    return save(held | (tensors or {}), metadata=header["__metadata__"] | (meta or {}))


# --- stream tables sharing Redis ----------------------------------------------------------------


class Wall:
    def __init__(self) -> None:
        self.now = time.time()

    def __call__(self) -> float:
        return self.now


def server_table(url: str, wall=time.time, **limits) -> StreamTable:
    """One "server": a stream table with its own store (connections) on the shared Redis."""
    options = dict(max_streams=8, idle_timeout_s=60, forget_after_s=600, max_time_gap_s=2, max_pose_jump_m=50)
    store = RedisStateStore(url, ttl_s=(options | limits)["forget_after_s"], timeout_s=1)
    return StreamTable(**(options | limits), memory_frames=CFG.memory_frames, store=store, codec=CODEC, wall=wall)


def pose(x: float) -> np.ndarray:
    m = np.eye(4)
    m[0, 3] = x
    return m


async def frame(table: StreamTable, stream_id: str, k: int, seed: int | None = None):
    """Frame ``k`` (timestamp 100 + k/2) as the data plane runs it; the "model" derives the new memory
    from the one it got, so that a mixed history shows."""
    stream = await table.resolve(stream_id)
    async with stream.lock:
        await table.refresh(stream)
        admission = table.admit(stream, 100.0 + 0.5 * k, pose(k))
        base = admission.state if admission.state is not None else random_state(12345 if seed is None else seed)
        new = {n: (a + np.float32(1.0 + k) if a.dtype == np.float32 else ~a) for n, a in base.items()}
        index = await table.save(stream, admission, 100.0 + 0.5 * k, pose(k), new)
    return admission, index, new


def same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_two_servers_take_turns_on_one_stream_like_one_server(redis_server):
    async def main() -> None:
        a, b, solo = server_table(redis_server.url), server_table(redis_server.url), server_table(redis_server.url)
        await a.put("turns", *RIG)
        await solo.put("solo", *RIG)
        for k in range(5):
            admission, index, state = await frame((a, b)[k % 2], "turns", k)
            expected_admission, expected_index, expected = await frame(solo, "solo", k)
            assert index == expected_index == k
            assert admission.reset_reason == expected_admission.reset_reason == ("new" if k == 0 else None)
            assert admission.memory_frames == expected_admission.memory_frames
            assert admission.time_delta == expected_admission.time_delta
            assert same_state(state, expected)
        held = redis_server.client().hmget(KEY_PREFIX + "turns", "v", "d")
        assert held == [b"6", b"0"]  # the registration and five frames
        ttl_ms = redis_server.client().pttl(KEY_PREFIX + "turns")
        assert 590_000 < ttl_ms <= 600_000  # forget_after_s
        for t in (a, b, solo):
            await t.store.close()

    asyncio.run(main())


def test_two_servers_racing_on_one_stream_one_commits_the_other_is_409_and_nothing_mixes(redis_server):
    async def main() -> None:
        a, b = server_table(redis_server.url), server_table(redis_server.url)
        await a.put("race", *RIG)
        await frame(a, "race", 0)
        sa, sb = await a.resolve("race"), await b.resolve("race")
        async with sa.lock, sb.lock:
            await a.refresh(sa)
            await b.refresh(sb)
            adm_a, adm_b = a.admit(sa, 101.0, pose(2)), b.admit(sb, 101.5, pose(3))
            state_a = {k: v + 1 if v.dtype == np.float32 else v for k, v in adm_a.state.items()}
            await a.save(sa, adm_a, 101.0, pose(2), state_a)
            before = (sb.frames, sb.version, sb.write_id)
            held = sb.state
            with pytest.raises(errors.ServerError) as refused:
                await b.save(sb, adm_b, 101.5, pose(3), {k: v * 0 for k, v in adm_b.state.items()})
            assert (refused.value.status, refused.value.code) == (409, "stream_conflict")
            assert (sb.frames, sb.version, sb.write_id) == before and sb.state is held  # nothing committed on b
        # b's next frame starts from a's commit, not from what b held
        admission, index, _ = await frame(b, "race", 4)
        assert index == 2 and admission.reset_reason is None and same_state(admission.state, state_a)
        await a.store.close()
        await b.store.close()

    asyncio.run(main())


def test_a_stream_deleted_on_one_server_is_gone_on_the_other(redis_server):
    async def main() -> None:
        a, b = server_table(redis_server.url), server_table(redis_server.url)
        await a.put("gone", *RIG)
        await frame(a, "gone", 0)
        await frame(b, "gone", 1)
        a.delete("gone")
        with pytest.raises(errors.ServerError) as refused:
            await frame(b, "gone", 2)  # b still held it
        assert refused.value.status == 404 and "gone" not in b
        fresh = server_table(redis_server.url)
        with pytest.raises(errors.ServerError) as unknown:
            await fresh.resolve("gone")
        assert unknown.value.status == 404
        with pytest.raises(errors.ServerError):
            b.delete("gone")  # deleted already: 404
        _, created = await b.put("gone", *RIG)  # a new registration after the deletion
        assert created
        for t in (a, b, fresh):
            await t.store.close()

    asyncio.run(main())


def test_a_stream_idle_past_the_timeout_expires_on_any_server_by_its_stored_write_time(redis_server):
    async def main() -> None:
        wall = Wall()
        a = server_table(redis_server.url, wall, idle_timeout_s=10)
        b = server_table(redis_server.url, wall, idle_timeout_s=10)
        await a.put("idle", *RIG)
        await frame(a, "idle", 0)
        wall.now += 11  # b has never seen it: its last write is 11 s old
        admission, index, _ = await frame(b, "idle", 1)
        assert admission.reset_reason == "expired" and index == 1
        await a.store.close()
        await b.store.close()

    asyncio.run(main())


def test_redis_flushed_or_restarted_empty_is_a_state_lost_reset_and_redis_down_is_503(redis_server):
    async def main() -> None:
        a, b = server_table(redis_server.url), server_table(redis_server.url)
        await a.put("lost", *RIG)
        await frame(a, "lost", 0)
        await frame(b, "lost", 1)
        redis_server.client().flushall()
        admission, _, _ = await frame(a, "lost", 2)  # a held frame 0's state: stale, and it must not use it
        assert admission.reset_reason == "state_lost" and admission.state is None
        admission, index, _ = await frame(b, "lost", 3)  # b takes a's new lineage
        assert admission.reset_reason is None and admission.memory_frames == 1 and index == 2

        redis_server.stop()
        try:
            started = time.monotonic()
            for call in (lambda: frame(a, "lost", 4), lambda: a.put("new", *RIG)):
                with pytest.raises(errors.ServerError) as down:
                    await call()
                assert (down.value.status, down.value.code) == (503, "state_store_unavailable")
                assert down.value.headers.get("Retry-After") == "1"
            with pytest.raises(errors.ServerError) as down:
                a.delete("lost")
            assert down.value.code == "state_store_unavailable" and "lost" in a
            assert time.monotonic() - started < 5  # fails fast
            assert a.get("lost").frames == 2 and "new" not in a  # nothing changed
        finally:
            redis_server.start()  # empty
        admission, index, _ = await frame(b, "lost", 5)
        assert admission.reset_reason == "state_lost" and index == 3
        admission, index, _ = await frame(a, "lost", 6)  # a is stale (its frame 2): it takes b's frame 5
        assert admission.reset_reason is None and index == 4 and admission.memory_frames == 1
        await a.store.close()
        await b.store.close()

    asyncio.run(main())


def test_a_flush_writes_back_what_the_store_lost(redis_server):
    async def main() -> None:
        a = server_table(redis_server.url)
        await a.put("kept", *RIG)
        _, _, state = await frame(a, "kept", 0)
        await a.put("other", *RIG)
        redis_server.client().delete(KEY_PREFIX + "kept")
        assert await a.flush() == {"stored": 1, "written": 1, "superseded": 0}
        b = server_table(redis_server.url)
        admission, index, _ = await frame(b, "kept", 1)
        assert admission.reset_reason is None and index == 1 and same_state(admission.state, state)
        await a.store.close()
        await b.store.close()

    asyncio.run(main())


def test_without_a_store_a_snapshot_restores_the_stream_elsewhere():
    async def main() -> None:
        options = dict(max_streams=8, idle_timeout_s=60, forget_after_s=600, max_time_gap_s=2, max_pose_jump_m=50)
        a = StreamTable(**options, memory_frames=CFG.memory_frames, codec=CODEC)
        b = StreamTable(**options, memory_frames=CFG.memory_frames, codec=CODEC)
        await a.put("moved", *RIG)
        for k in range(3):
            await frame(a, "moved", k)
        snapshot = CODEC.encode(a.record(a.get("moved")))
        stream, created = await b.install("moved", CODEC.decode(snapshot))
        assert created and stream.frames == 3
        expected = await frame(a, "moved", 3)
        got = await frame(b, "moved", 3)
        assert got[1] == expected[1] == 3 and same_state(got[2], expected[2])
        assert got[0].time_delta == expected[0].time_delta and got[0].memory_frames == expected[0].memory_frames

    asyncio.run(main())


def test_the_state_store_is_a_redis_url_flag_and_off_by_default():
    import argparse

    from pydantic import ValidationError

    from drivemamba.server.commands import add_arguments
    from drivemamba.server.settings import ServerSettings

    assert ServerSettings().state_store is None and ServerSettings().drain_s == 0
    with pytest.raises(ValidationError, match="redis://"):
        ServerSettings(state_store="http://127.0.0.1:6379")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    given = vars(parser.parse_args(["--state-store", "redis://127.0.0.1:6390/2", "--drain-s", "3"]))
    assert ServerSettings(**given).state_store == "redis://127.0.0.1:6390/2" and given["drain_s"] == 3.0


def test_damaged_snapshot_bytes_are_always_a_clear_refusal():
    data = bytearray(CODEC.encode(record(random_state(2))))
    rng = np.random.default_rng(0)
    for _ in range(300):
        damaged = bytearray(data)
        for i in rng.integers(0, len(data), int(rng.integers(1, 8))):
            damaged[i] = int(rng.integers(0, 256))
        cut = bytes(damaged[: int(rng.integers(0, len(data) + 1))]) if rng.random() < 0.2 else bytes(damaged)
        try:
            CODEC.decode(cut)
        except errors.ServerError as error:
            assert error.status in (409, 422), error.message
