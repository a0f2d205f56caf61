"""The server's parts in-process: stream table, schemas, decoding, postprocessing, batcher, settings."""

from __future__ import annotations

import argparse
import asyncio

import cv2
import numpy as np
import pytest
import simplejpeg
from pydantic import ValidationError

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.schemas import CameraCalibration, FrameMeta
from drivemamba.engine import errors
from drivemamba.engine.batching import Batcher
from drivemamba.engine.decode import decode_cameras
from drivemamba.engine.metrics import Metrics
from drivemamba.engine.postprocess import result_body
from drivemamba.engine.streams import StreamTable
from drivemamba.export.runtime import Runtime, RuntimeInfo
from drivemamba.server.commands import add_arguments
from drivemamba.server.settings import ServerSettings

CFG = DriveMambaConfig.variant("test")


def pose(x: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    m[0, 3] = x
    return m


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def table(clock: Clock, **limits) -> StreamTable:
    options = dict(max_streams=2, idle_timeout_s=10, forget_after_s=100, max_time_gap_s=2, max_pose_jump_m=20)
    return StreamTable(**(options | limits), memory_frames=2, clock=clock)


RIG = (np.zeros((6, 3, 3), np.float32), np.zeros((6, 4, 4), np.float32))
STATE = {"memory_valid": np.ones((1, 4), bool)}


def run_frame(t: StreamTable, stream_id: str, timestamp: float, ego: np.ndarray):
    stream = t.get(stream_id)
    admission = t.admit(stream, timestamp, ego)
    t.commit(stream, admission, timestamp, ego, STATE)
    return admission


# --- stream table -------------------------------------------------------------------------------


def test_a_stream_resets_when_new_after_a_gap_or_a_jump_and_otherwise_carries_its_memory():
    clock = Clock()
    t = table(clock)
    asyncio.run(t.put("a", *RIG))
    assert run_frame(t, "a", 1.0, pose(0)).reset_reason == "new"
    carried = run_frame(t, "a", 1.5, pose(2))
    assert carried.reset_reason is None and carried.state is STATE and carried.memory_frames == 1
    assert isinstance(carried.time_delta, float) and carried.time_delta == 0.5
    assert run_frame(t, "a", 4.0, pose(4)).reset_reason == "time_gap"
    assert run_frame(t, "a", 4.5, pose(40)).reset_reason == "pose_jump"
    assert run_frame(t, "a", 5.0, pose(42)).memory_frames == 1


def test_time_delta_is_taken_in_float64():
    t = table(Clock())
    asyncio.run(t.put("a", *RIG))
    run_frame(t, "a", 1_700_000_000.25, pose())
    assert run_frame(t, "a", 1_700_000_000.75, pose()).time_delta == 0.5  # float32 timestamps would give 0 or 128


def test_an_out_of_order_frame_is_refused_and_changes_nothing():
    t = table(Clock())
    asyncio.run(t.put("a", *RIG))
    run_frame(t, "a", 1.0, pose())
    stream = t.get("a")
    before = (stream.state, stream.last_timestamp, stream.frames, stream.memory_frames)
    for timestamp in (1.0, 0.5):
        with pytest.raises(errors.ServerError) as refused:
            t.admit(stream, timestamp, pose())
        assert refused.value.status == 409
    assert (stream.state, stream.last_timestamp, stream.frames, stream.memory_frames) == before


def test_an_idle_stream_expires_keeps_its_rig_and_is_forgotten_later():
    clock = Clock()
    t = table(clock)
    asyncio.run(t.put("a", *RIG))
    run_frame(t, "a", 5.0, pose())
    clock.now += 11
    t.sweep()
    assert t.get("a").state is None and t.expired_total == 1
    admission = run_frame(t, "a", 1.0, pose())  # the expired stream forgot its last timestamp too
    assert admission.reset_reason == "expired"
    clock.now += 101
    t.sweep()
    assert "a" not in t


def test_the_table_is_bounded_and_a_new_stream_displaces_only_an_idle_one():
    clock = Clock()
    t = table(clock)
    asyncio.run(t.put("a", *RIG))
    asyncio.run(t.put("b", *RIG))
    with pytest.raises(errors.ServerError) as full:
        asyncio.run(t.put("c", *RIG))
    assert full.value.status == 503 and full.value.code == "too_many_streams"
    clock.now += 5
    t.get("b").last_seen = clock.now
    clock.now += 6  # "a" is idle past the timeout, "b" is not
    asyncio.run(t.put("c", *RIG))
    assert "a" not in t and "b" in t and "c" in t


def test_registering_again_resets_the_stream():
    t = table(Clock())
    asyncio.run(t.put("a", *RIG))
    run_frame(t, "a", 1.0, pose())
    _, created = asyncio.run(t.put("a", *RIG))
    assert not created and t.get("a").state is None
    assert run_frame(t, "a", 0.5, pose()).reset_reason == "new"


# --- schemas ------------------------------------------------------------------------------------


def test_calibration_needs_finite_values_and_a_proper_rotation():
    k = [[100.0, 0, 80], [0, 100.0, 32], [0, 0, 1]]
    CameraCalibration(intrinsics=k, cam_to_ego=pose(1.0, 0.3).tolist())
    reflection = pose().tolist()
    reflection[0][0] = -1.0
    skew = pose().tolist()
    skew[0][1] = 0.2
    nan = pose().tolist()
    nan[1][3] = float("nan")
    for bad in (reflection, skew, nan, [[1, 0, 0], [0, 1, 0], [0, 0, 1]]):
        with pytest.raises(ValidationError):
            CameraCalibration(intrinsics=k, cam_to_ego=bad)
    with pytest.raises(ValidationError):
        CameraCalibration(intrinsics=[[-100.0, 0, 80], [0, 100.0, 32], [0, 0, 1]], cam_to_ego=pose().tolist())


def test_frame_meta_refuses_nan_and_infinity():
    identity = pose().tolist()
    with pytest.raises(ValidationError):
        FrameMeta.model_validate_json(f'{{"timestamp": NaN, "ego_to_global": {identity}}}')
    with pytest.raises(ValidationError):
        FrameMeta.model_validate_json(f'{{"timestamp": 1.0, "ego_to_global": {identity}, "can_bus": [Infinity]}}')
    meta = FrameMeta.model_validate({"timestamp": 1.0, "ego_to_global": identity, "command": "left"})
    assert meta.command_index() == 1


# --- decoding -----------------------------------------------------------------------------------


def images(h: int = CFG.image_height, w: int = CFG.image_width) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (len(CFG.cameras), h, w, 3), dtype=np.uint8)


def png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))[1].tobytes()


def test_png_decodes_exactly_and_jpeg_closely_in_camera_order():
    rgb = images()
    h, w = CFG.image_height, CFG.image_width
    parts = {cam: png(rgb[i]) for i, cam in enumerate(CFG.cameras)}
    np.testing.assert_array_equal(decode_cameras(parts, CFG.cameras, h, w), rgb.transpose(0, 3, 1, 2))
    smooth = np.broadcast_to(np.linspace(0, 255, w, dtype=np.uint8)[None, :, None], (h, w, 3)).copy()
    parts = {cam: simplejpeg.encode_jpeg(smooth, quality=95) for cam in CFG.cameras}
    decoded = decode_cameras(parts, CFG.cameras, h, w)
    assert np.abs(decoded.astype(int) - smooth.transpose(2, 0, 1)[None]).mean() < 2


@pytest.mark.parametrize(
    ("data", "status", "code"),
    [
        (b"GIF89a" + bytes(100), 415, "unsupported_media_type"),
        (png(images()[0])[:60], 422, "corrupt_image"),
        (simplejpeg.encode_jpeg(images()[0])[:300], 422, "corrupt_image"),
        (png(images(32, 32)[0]), 422, "image_size"),
    ],
)
def test_bad_images_are_refused(data, status, code):
    parts = {cam: png(images()[0]) for cam in CFG.cameras} | {"CAM_BACK": data}
    with pytest.raises(errors.ServerError) as refused:
        decode_cameras(parts, CFG.cameras, CFG.image_height, CFG.image_width)
    assert (refused.value.status, refused.value.code) == (status, code)
    assert "CAM_BACK" in refused.value.message


# --- postprocessing -----------------------------------------------------------------------------


def test_postprocessing_ranks_thresholds_and_moves_forecasts_into_the_ego_frame():
    rng = np.random.default_rng(1)
    na, nm = CFG.num_agent_queries, CFG.num_map_instances
    outputs = {
        "boxes": rng.normal(size=(na, 10)).astype(np.float32),
        "agent_logits": rng.normal(size=(na, 10)).astype(np.float32),
        "motion": rng.normal(size=(na, 6, 12, 2)).astype(np.float32),
        "motion_logits": rng.normal(size=(na, 6)).astype(np.float32),
        "map_points": rng.normal(size=(nm, 5, 2)).astype(np.float32),
        "map_logits": rng.normal(size=(nm, 3)).astype(np.float32),
        "plan_commanded": rng.normal(size=(6, 2)).astype(np.float32),
    }
    body = result_body(outputs, CFG, command=1, score_threshold=0.6, top_k=5)
    scores = [d["score"] for d in body["detections"]]
    assert len(scores) <= 5 and scores == sorted(scores, reverse=True) and min(scores) >= 0.6
    best = (1 / (1 + np.exp(-outputs["agent_logits"].astype(np.float64)))).max(1)
    assert scores[0] == pytest.approx(best.max(), abs=1e-5)
    d = body["detections"][0]
    q, box = d["query"], outputs["boxes"][d["query"]]
    assert d["yaw"] == pytest.approx(np.arctan2(box[6], box[7]), abs=1e-5)
    first = d["forecast"][0]
    assert [f["probability"] for f in d["forecast"]] == sorted([f["probability"] for f in d["forecast"]], reverse=True)
    expected = outputs["motion"][q, first["mode"]] + box[:2]
    np.testing.assert_allclose(first["trajectory"], expected, atol=1e-4)
    assert body["plan"]["command"] == "left" and len(body["plan"]["trajectory"]) == 6
    assert result_body(outputs, CFG, 2, score_threshold=1.0, top_k=5)["detections"] == []


# --- batching -----------------------------------------------------------------------------------


class AddOne(Runtime):
    """A runtime that adds one to the state and records its batch sizes."""

    def __init__(self, batch_size: int | None) -> None:
        self.info = RuntimeInfo("fake", "0", "fake", CFG, batch_size)
        self.batches: list[int] = []

    def step(self, frame, state):
        self.batches.append(len(frame["x"]))
        return {"y": frame["x"] * 2}, {"s": state["s"] + 1}


async def submit_all(batcher: Batcher, keys: list[str]) -> list:
    jobs = [batcher.submit(k, {"x": np.array([[i]])}, {"s": np.array([[10 * i]])}) for i, k in enumerate(keys)]
    return await asyncio.gather(*jobs)


@pytest.mark.parametrize(
    ("graph_batch", "keys", "batches"),
    [(None, "abc", [3]), (None, "aab", [2, 1]), (1, "abc", [1, 1, 1]), (4, "abc", [4])],  # 4: padded
)
def test_the_batcher_batches_streams_at_most_one_frame_each(graph_batch, keys, batches):
    runtime = AddOne(graph_batch)
    batcher = Batcher(runtime, max_batch=4, max_queue_delay_s=0.2, max_queue=8, metrics=Metrics(), incoming=lambda: 3)
    batcher.start()
    try:
        results = asyncio.run(submit_all(batcher, list(keys)))
    finally:
        batcher.stop()
    assert runtime.batches == batches
    for i, result in enumerate(results):
        assert result.outputs["y"].tolist() == [2 * i] and result.state["s"].tolist() == [[10 * i + 1]]


# --- settings and flags -------------------------------------------------------------------------


def test_settings_come_from_variables_and_flags_win(monkeypatch):
    monkeypatch.setenv("DRIVEMAMBA_MAX_STREAMS", "7")
    monkeypatch.setenv("DRIVEMAMBA_PORT", "9001")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = vars(parser.parse_args(["--port", "9100", "--variant", "test", "--max-queue-delay-ms", "5"]))
    settings = ServerSettings(**args)
    assert (settings.max_streams, settings.port, settings.variant, settings.max_queue_delay_ms) == (7, 9100, "test", 5)
    with pytest.raises(ValidationError):
        ServerSettings(variant="test", onnx="x.onnx")
