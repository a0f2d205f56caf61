"""The REST server as a real uvicorn process on 127.0.0.1, against the runtime run in-process.

One server for the module (``python -m drivemamba.server --variant test``, random weights from
seed 0, a bearer token, a 1 MiB body limit, short idle and gap limits); the reference is the
same model built in this process by the same loader, stepped one stream at a time, batch 1.
Images travel as PNG, so the pixels the server decodes are the ones the reference sees.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import numpy as np
import pytest

from drivemamba.core.rig import camera_rig
from drivemamba.engine.models import load_runtime
from drivemamba.server.settings import ServerSettings

TOKEN = "test-token"
IDLE_TIMEOUT_S = 4.0
MAX_GAP_S = 2.0
MAX_JUMP_M = 20.0
ATOL = 1e-4
ALL = {"score_threshold": 0.0, "top_k": 1000}  # every query, so that each can be compared


# --- the server and the reference ---------------------------------------------------------------


@pytest.fixture(scope="module")
def grpc_port(free_port) -> int:
    return free_port()


@pytest.fixture(scope="module")
def server(tmp_path_factory, grpc_port, running_server):
    flags = {
        "--variant": "test",
        "--seed": "0",
        "--threads": "1",
        "--token": TOKEN,
        "--max-body-mb": "1",
        "--idle-timeout-s": str(IDLE_TIMEOUT_S),
        "--max-time-gap-s": str(MAX_GAP_S),
        "--max-pose-jump-m": str(MAX_JUMP_M),
        "--max-batch": "4",
        "--max-queue-delay-ms": "50",
        "--warmup-frames": "1",
    }
    with running_server(tmp_path_factory.mktemp("server"), flags, grpc_port=grpc_port) as (base, _):
        yield base


@pytest.fixture(scope="module")
def runtime():
    return load_runtime(ServerSettings(variant="test", seed=0))


def client(base: str) -> httpx.Client:
    return httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60)


# --- frames -------------------------------------------------------------------------------------


def rig(width: int, height: int) -> dict:
    cameras = camera_rig(width, height)
    return {
        "cameras": {c.name: {"intrinsics": c.intrinsics.tolist(), "cam_to_ego": c.cam_to_ego.tolist()} for c in cameras}
    }


def png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))[1].tobytes()


def drive(cfg, seed: int, n: int, start: float = 100.0, jumps: dict[int, float] | None = None) -> list[dict]:
    """``n`` frames of a stream: random images (HWC RGB), a pose moving 3 m per 0.5 s, CAN bus, command."""
    rng = np.random.default_rng(seed)
    yaw, origin = rng.uniform(0, 2 * np.pi), rng.uniform(-100, 100, 2)
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    frames, offset = [], 0.0
    for k in range(n):
        offset += (jumps or {}).get(k, 0.0)
        pose = np.eye(4)
        pose[:2, :2] = [[heading[0], -heading[1]], [heading[1], heading[0]]]
        pose[:2, 3] = origin + (3.0 * k + offset) * heading
        meta = {
            "timestamp": start + 0.5 * k,
            "ego_to_global": pose.tolist(),
            "can_bus": [6.0, 6.0, 0.0, 0.1, 0.0, 0.01, 0.0],
            "command": int(k % 3),
        }
        images = rng.integers(0, 256, (len(cfg.cameras), cfg.image_height, cfg.image_width, 3), dtype=np.uint8)
        frames.append({"images": images, "meta": meta})
    return frames


def parts(cfg, frame: dict, meta: dict | None = None) -> dict:
    files = {cam: (f"{cam}.png", png(frame["images"][i]), "image/png") for i, cam in enumerate(cfg.cameras)}
    return files | {"meta": (None, json.dumps(meta or frame["meta"]))}


def reference(runtime, frames: list[dict], resets: set[int] = frozenset()) -> list[dict]:
    """The outputs of the runtime alone on one stream (its memory emptied at frame 0 and at ``resets``)."""
    cfg = runtime.config
    cameras = {c.name: c for c in camera_rig(cfg.image_width, cfg.image_height)}
    intrinsics = np.stack([cameras[c].intrinsics for c in cfg.cameras]).astype(np.float32)[None]
    cam_to_ego = np.stack([cameras[c].cam_to_ego for c in cfg.cameras]).astype(np.float32)[None]
    outputs, state, last = [], None, None
    for k, frame in enumerate(frames):
        meta = frame["meta"]
        fresh = k == 0 or k in resets
        state = runtime.initial_state(1) if fresh else state
        model_frame = {
            "images": frame["images"].transpose(0, 3, 1, 2)[None],
            "intrinsics": intrinsics,
            "cam_to_ego": cam_to_ego,
            "ego_to_global": np.asarray(meta["ego_to_global"], np.float32)[None],
            "time_delta": np.array([0.0 if fresh else meta["timestamp"] - last], np.float32),
            "can_bus": np.asarray(meta["can_bus"], np.float32)[None],
            "command": np.array([meta["command"]], np.int64),
        }
        out, state = runtime.step(model_frame, state)
        outputs.append({k: v[0] for k, v in out.items()})
        last = meta["timestamp"]
    return outputs


_drives: dict[tuple[int, int], list[dict]] = {}


def shared_drive(cfg, seed: int, n: int = 3) -> list[dict]:
    """A drive that several tests send (under stream IDs of their own); never changed."""
    if (seed, n) not in _drives:
        _drives[seed, n] = drive(cfg, seed=seed, n=n, start=1_700_000_000.0 + 7 * seed)
    return _drives[seed, n]


_references: dict[tuple[int, int], list[dict]] = {}


def shared_reference(runtime, frames: list[dict]) -> list[dict]:
    """``reference`` of a shared drive, computed once per runtime."""
    key = (id(runtime), id(frames))
    if key not in _references:
        _references[key] = reference(runtime, frames)
    return _references[key]


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1 / (1 + np.exp(-x.astype(np.float64)))


def assert_answer_matches(answer: dict, out: dict, cfg) -> None:
    """Every detection, forecast, map element and the plan of an answer against raw outputs."""
    close = lambda got, want: np.testing.assert_allclose(np.asarray(got), want, atol=ATOL, rtol=0)  # noqa: E731
    assert sorted(d["query"] for d in answer["detections"]) == list(range(cfg.num_agent_queries))
    probabilities = np.exp(out["motion_logits"] - out["motion_logits"].max(-1, keepdims=True))
    probabilities /= probabilities.sum(-1, keepdims=True)
    for d in answer["detections"]:
        q, box = d["query"], out["boxes"][d["query"]]
        close(d["center"], box[:3])
        close(d["size"], box[3:6])
        close(d["velocity"], box[8:10])
        close([np.sin(d["yaw"]), np.cos(d["yaw"])], box[6:8] / np.hypot(*box[6:8]))
        close(d["score"], sigmoid(out["agent_logits"][q]).max())
        assert d["label"] == cfg.detection_classes[int(out["agent_logits"][q].argmax())]
        assert list(d["class_scores"]) == list(cfg.detection_classes)
        close(list(d["class_scores"].values()), sigmoid(out["agent_logits"][q]))
        for f in d["forecast"]:
            close(f["probability"], probabilities[q, f["mode"]])
            close(f["trajectory"], out["motion"][q, f["mode"]] + box[:2])
    assert sorted(m["query"] for m in answer["map"]) == list(range(cfg.num_map_instances))
    for m in answer["map"]:
        close(m["points"], out["map_points"][m["query"]])
        close(m["score"], sigmoid(out["map_logits"][m["query"]]).max())
    close(answer["plan"]["trajectory"], out["plan_commanded"])


def post(http: httpx.Client, stream_id: str, files: dict, params: dict = ALL) -> httpx.Response:
    return http.post(f"/v1/streams/{stream_id}/frames", files=files, params=params)


def assert_error(response: httpx.Response, status: int, code: str | None = None) -> dict:
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert set(error) >= {"code", "message"} and error["message"]
    if code is not None:
        assert error["code"] == code, error
    return error


# --- the tests ----------------------------------------------------------------------------------


def interleave(base: str, runtime, streams: int, frames: int) -> dict[str, list[dict]]:
    """Run ``streams`` streams at once over HTTP (one thread each), check every answer against the
    runtime run alone on each stream, and return the answers."""
    cfg = runtime.config
    drives = {f"veh-{i}": shared_drive(cfg, seed=i, n=frames) for i in range(streams)}

    def run(stream_id: str) -> list[dict]:
        with client(base) as http:
            assert http.put(f"/v1/streams/{stream_id}", json=rig(cfg.image_width, cfg.image_height)).status_code == 201
            answers = []
            for frame in drives[stream_id]:
                response = post(http, stream_id, parts(cfg, frame))
                assert response.status_code == 200, response.text
                answers.append(response.json())
            return answers

    with ThreadPoolExecutor(streams) as pool:
        answers = dict(zip(drives, pool.map(run, drives), strict=True))
    for stream_id, frames_of_stream in drives.items():
        expected = shared_reference(runtime, frames_of_stream)
        for k, (answer, out) in enumerate(zip(answers[stream_id], expected, strict=True)):
            assert (answer["stream_id"], answer["frame_index"]) == (stream_id, k)
            memory = {"frames": min(k, cfg.memory_frames), "reset": k == 0, "reason": "new" if k == 0 else None}
            assert answer["memory"] == memory
            assert_answer_matches(answer, out, cfg)
    return answers


def test_three_interleaved_streams_get_what_the_runtime_gives_each_alone(server, runtime):
    answers = interleave(server, runtime, streams=3, frames=3)
    timing = answers["veh-0"][-1]["timing_ms"]
    assert set(timing) == {"decode", "queue", "inference", "postprocess", "total"}
    assert timing["total"] >= timing["inference"] > 0
    assert max(a["batch_size"] for frames in answers.values() for a in frames) > 1  # the streams shared steps


@pytest.mark.slow
def test_an_exported_batch_1_graph_serves_streams_one_at_a_time(tmp_path, running_server):
    from drivemamba.export.onnx_export import export_onnx
    from drivemamba.export.runtime import OnnxRuntime

    model = load_runtime(ServerSettings(variant="test", seed=0)).model
    path = export_onnx(model, tmp_path / "test.onnx", batch_size=1, model_name="test-onnx")
    runtime = OnnxRuntime(path, threads=1)
    flags = {"--onnx": str(path), "--threads": "1", "--token": TOKEN, "--max-batch": "4", "--warmup-frames": "1"}
    with running_server(tmp_path, flags) as (base, _):
        answers = interleave(base, runtime, streams=2, frames=3)
    assert {a["batch_size"] for frames in answers.values() for a in frames} == {1}
    model_info = answers["veh-0"][0]["model"]
    assert (model_info["name"], model_info["runtime"]) == ("test-onnx", "onnxruntime")


def test_bad_frames_are_refused_and_leave_the_memory_as_it_was(server, runtime):
    cfg = runtime.config
    frames = shared_drive(cfg, seed=1)
    good = frames[1]
    with client(server) as http:
        assert http.put("/v1/streams/veh-bad", json=rig(cfg.image_width, cfg.image_height)).status_code == 201
        answers = [post(http, "veh-bad", parts(cfg, frames[0])).json(), post(http, "veh-bad", parts(cfg, good)).json()]

        later = good["meta"] | {"timestamp": good["meta"]["timestamp"] + 0.25}
        nan_pose = json.dumps(later | {"ego_to_global": [[float("nan")] * 4, *later["ego_to_global"][1:]]})
        reflected = later | {"ego_to_global": [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}
        files = parts(cfg, frames[2], later)
        small = np.zeros((16, 16, 3), np.uint8)
        refused = [
            (parts(cfg, frames[2]) | {"meta": (None, json.dumps(good["meta"]))}, 409, "out_of_order"),
            (parts(cfg, frames[2], frames[0]["meta"]), 409, "out_of_order"),
            (files | {"CAM_BACK": ("b.png", png(frames[2]["images"][3])[:200], "image/png")}, 422, "corrupt_image"),
            (files | {"CAM_BACK": ("b.gif", b"GIF89a" + bytes(64), "image/gif")}, 415, "unsupported_media_type"),
            (files | {"CAM_BACK": ("b.png", png(small), "image/png")}, 422, "image_size"),
            ({k: v for k, v in files.items() if k != "CAM_FRONT"}, 422, "camera_set"),
            (files | {"CAM_ROOF": ("r.png", png(small), "image/png")}, 422, "camera_set"),
            (files | {"meta": (None, nan_pose)}, 422, "invalid_meta"),
            (files | {"meta": (None, json.dumps(reflected))}, 422, "invalid_meta"),
            (files | {"meta": (None, json.dumps(later | {"timestamp": float("inf")}))}, 422, "invalid_meta"),
            ({k: v for k, v in files.items() if k != "meta"}, 422, "missing_meta"),
        ]
        for request_files, status, code in refused:
            assert_error(post(http, "veh-bad", request_files), status, code)
        assert_error(http.post("/v1/streams/veh-bad/frames", json=later), 415, "unsupported_media_type")
        assert_error(post(http, "veh-nobody", files), 404, "not_found")
        assert_error(post(http, "veh-bad", files, params={"top_k": -1}), 422, "invalid_request")

        stream = http.get("/v1/streams/veh-bad").json()
        assert (stream["frames"], stream["last_timestamp"]) == (2, good["meta"]["timestamp"])
        answers.append(post(http, "veh-bad", parts(cfg, frames[2])).json())
    for answer, out in zip(answers, shared_reference(runtime, frames), strict=True):
        assert_answer_matches(answer, out, cfg)


def test_a_time_gap_or_a_pose_jump_starts_from_empty_memory(server, runtime):
    cfg = runtime.config
    frames = drive(cfg, seed=20, n=4, jumps={3: 2 * MAX_JUMP_M})
    frames[2]["meta"]["timestamp"] += 2 * MAX_GAP_S  # a gap before frame 2 (and frame 3 follows 0.5 s later)
    frames[3]["meta"]["timestamp"] += 2 * MAX_GAP_S
    with client(server) as http:
        http.put("/v1/streams/veh-gap", json=rig(cfg.image_width, cfg.image_height))
        answers = [post(http, "veh-gap", parts(cfg, frame)).json() for frame in frames]
    assert [a["memory"]["reason"] for a in answers] == ["new", None, "time_gap", "pose_jump"]
    assert [a["memory"]["frames"] for a in answers] == [0, 1, 0, 0]
    for answer, out in zip(answers, reference(runtime, frames, resets={2, 3}), strict=True):
        assert_answer_matches(answer, out, cfg)


def test_an_idle_stream_expires_and_answers_with_reset(server, runtime):
    cfg = runtime.config
    frames = drive(cfg, seed=30, n=2)
    with client(server) as http:
        http.put("/v1/streams/veh-idle", json=rig(cfg.image_width, cfg.image_height))
        assert post(http, "veh-idle", parts(cfg, frames[0])).json()["memory"]["reset"]
        time.sleep(IDLE_TIMEOUT_S + 1)
        stream = http.get("/v1/streams/veh-idle").json()
        assert stream["expired"] and stream["memory_bytes"] == 0
        answer = post(http, "veh-idle", parts(cfg, frames[1]), params={"top_k": 3}).json()
    assert answer["memory"] == {"frames": 0, "reset": True, "reason": "expired"}
    assert len(answer["detections"]) <= 3


def test_limits_token_request_ids_streams_and_metrics(server):
    with client(server) as http:
        oversize = b"x" * (1024 * 1024 + 4096)
        error = assert_error(http.post("/v1/streams/veh-0/frames", content=oversize), 413, "body_too_large")
        head = b'--x\r\nContent-Disposition: form-data; name="CAM_FRONT"; filename="f.png"\r\n\r\n'
        chunks = (head if i == 0 else b"x" * 65536 for i in range(20))  # no Content-Length: cut off while it streams
        response = http.post(
            "/v1/streams/veh-0/frames", content=chunks, headers={"Content-Type": "multipart/form-data; boundary=x"}
        )
        assert_error(response, 413, "body_too_large")

        response = http.get("/v1/streams/nobody", headers={"X-Request-ID": "req-42"})
        assert response.headers["X-Request-ID"] == "req-42"
        assert assert_error(response, 404, "not_found")["request_id"] == "req-42"
        assert error["request_id"]

        for stream_id in ("veh-a", "veh-b"):
            assert http.put(f"/v1/streams/{stream_id}", json=rig(160, 64)).status_code == 201
        assert http.put("/v1/streams/veh-b", json=rig(160, 64)).status_code == 200  # registered again: a reset
        listed = http.get("/v1/streams").json()
        assert {"veh-a", "veh-b"} <= {s["stream_id"] for s in listed["streams"]}
        assert http.delete("/v1/streams/veh-b").status_code == 204
        assert_error(http.get("/v1/streams/veh-b"), 404)
        assert_error(http.put("/v1/streams/bad id!", json={"cameras": {}}), 422)
        assert_error(http.put("/v1/streams/veh-x", json={"cameras": {}}), 422, "camera_set")
        assert http.get("/openapi.json").status_code == 200

        metrics = http.get("/metrics").text
        for line in (
            "# TYPE drivemamba_stage_seconds histogram",
            "# TYPE drivemamba_batch_size histogram",
            "# TYPE drivemamba_stream_resets_total counter",
            "drivemamba_streams ",
            'drivemamba_requests_total{method="GET",route="/v1/streams/{stream_id}",status="404",transport="rest"}',
        ):
            assert line in metrics

    assert_error(httpx.get(f"{server}/v1/streams"), 401, "unauthorized")
    assert_error(httpx.get(f"{server}/metrics", headers={"Authorization": "Bearer wrong"}), 401)
    assert_error(
        httpx.get(f"{server}/metrics", headers={"Authorization": "Bearer \u00e9t\u00e9".encode("latin-1")}), 401
    )
    assert httpx.get(f"{server}/v2/health/live").status_code == 200
    assert httpx.get(f"{server}/healthz").json()["status"] == "ok"
    assert httpx.get(f"{server}/readyz").json()["status"] == "ready"


def test_tritonclient_runs_a_sequence_over_the_open_inference_protocol(server, runtime):
    import tritonclient.http as triton
    from tritonclient.utils import InferenceServerException

    cfg = runtime.config
    frames = shared_drive(cfg, seed=0)
    cameras = {c.name: c for c in camera_rig(cfg.image_width, cfg.image_height)}
    rig_arrays = {
        "intrinsics": np.stack([cameras[c].intrinsics for c in cfg.cameras]).astype(np.float32)[None],
        "cam_to_ego": np.stack([cameras[c].cam_to_ego for c in cfg.cameras]).astype(np.float32)[None],
    }
    auth = {"Authorization": f"Bearer {TOKEN}"}  # copied per call: tritonclient writes into the headers it gets
    triton_client = triton.InferenceServerClient(server.removeprefix("http://"), network_timeout=60)

    def inputs(frame: dict, with_rig: bool, binary: bool = True) -> list:
        meta = frame["meta"]
        arrays = {
            "images": np.ascontiguousarray(frame["images"].transpose(0, 3, 1, 2)[None]),
            "ego_to_global": np.asarray(meta["ego_to_global"], np.float64)[None],
            "timestamp": np.array([meta["timestamp"]], np.float64),
            "can_bus": np.asarray(meta["can_bus"], np.float32)[None],
            "command": np.array([meta["command"]], np.int64),
        } | (rig_arrays if with_rig else {})
        result = []
        for name, array in arrays.items():
            tensor = triton.InferInput(name, list(array.shape), triton.np_to_triton_dtype(array.dtype))
            tensor.set_data_from_numpy(array, binary_data=binary)
            result.append(tensor)
        return result

    assert triton_client.is_server_live(headers=dict(auth)) and triton_client.is_model_ready(
        "drivemamba", headers=dict(auth)
    )
    config = triton_client.get_model_config("drivemamba", headers=dict(auth))
    assert config["sequence_batching"]["max_sequence_idle_microseconds"] == int(IDLE_TIMEOUT_S * 1e6)
    metadata = triton_client.get_model_metadata("drivemamba", headers=dict(auth))
    assert {i["name"] for i in metadata["inputs"]} >= {"images", "ego_to_global", "timestamp"}

    expected = shared_reference(runtime, frames)
    for k, frame in enumerate(frames):
        result = triton_client.infer(
            "drivemamba",
            inputs(frame, with_rig=k == 0),
            sequence_id=77,
            sequence_start=k == 0,
            sequence_end=k == len(frames) - 1,
            headers=dict(auth),
        )
        parameters = result.get_response()["parameters"]
        assert (parameters["reset"], parameters["frame_index"]) == (k == 0, k)
        for name, want in expected[k].items():
            np.testing.assert_allclose(result.as_numpy(name)[0], want, atol=ATOL, rtol=0, err_msg=f"{name} @ {k}")
    with pytest.raises(InferenceServerException, match="has not started"):  # the sequence ended
        triton_client.infer("drivemamba", inputs(frames[1], with_rig=False), sequence_id=77, headers=dict(auth))
    with pytest.raises(InferenceServerException, match="has not started"):
        triton_client.infer("drivemamba", inputs(frames[0], with_rig=True), sequence_id=78, headers=dict(auth))
    alone = triton_client.infer(  # no sequence: empty memory, JSON tensors both ways
        "drivemamba",
        inputs(frames[0], with_rig=True, binary=False),
        outputs=[triton.InferRequestedOutput("plan_commanded", binary_data=False)],
        headers=dict(auth),
    )
    assert alone.get_response()["parameters"]["reset"]
    np.testing.assert_allclose(alone.as_numpy("plan_commanded")[0], expected[0]["plan_commanded"], atol=ATOL, rtol=0)


def test_tritonclient_over_grpc_streams_a_sequence_and_gets_the_runtime_results(server, grpc_port, runtime):
    import queue

    import tritonclient.grpc as triton

    cfg = runtime.config
    frames = shared_drive(cfg, seed=0)
    cameras = {c.name: c for c in camera_rig(cfg.image_width, cfg.image_height)}
    rig_arrays = {
        "intrinsics": np.stack([cameras[c].intrinsics for c in cfg.cameras]).astype(np.float32)[None],
        "cam_to_ego": np.stack([cameras[c].cam_to_ego for c in cfg.cameras]).astype(np.float32)[None],
    }
    metadata = {"authorization": f"Bearer {TOKEN}"}

    def inputs(frame: dict, with_rig: bool) -> list:
        meta = frame["meta"]
        arrays = {
            "images": np.ascontiguousarray(frame["images"].transpose(0, 3, 1, 2)[None]),
            "ego_to_global": np.asarray(meta["ego_to_global"], np.float64)[None],
            "timestamp": np.array([meta["timestamp"]], np.float64),
            "command": np.array([meta["command"]], np.int64),
            "can_bus": np.asarray(meta["can_bus"], np.float32)[None],
        } | (rig_arrays if with_rig else {})
        result = []
        for name, array in arrays.items():
            tensor = triton.InferInput(name, list(array.shape), triton.np_to_triton_dtype(array.dtype))
            tensor.set_data_from_numpy(array)
            result.append(tensor)
        return result

    grpc_client = triton.InferenceServerClient(f"127.0.0.1:{grpc_port}")
    assert grpc_client.is_server_live() and grpc_client.is_model_ready("drivemamba", headers=metadata)
    config = grpc_client.get_model_config("drivemamba", headers=metadata, as_json=True)["config"]
    assert config["sequence_batching"]["oldest"]["max_candidate_sequences"]
    with pytest.raises(triton.InferenceServerException, match="bearer token"):
        grpc_client.get_model_metadata("drivemamba")

    expected = shared_reference(runtime, frames)
    first = grpc_client.infer(
        "drivemamba", inputs(frames[0], True), sequence_id=90, sequence_start=True, headers=metadata
    )
    assert first.get_response(as_json=True)["parameters"]["reset"]["bool_param"]
    answers: queue.Queue = queue.Queue()
    grpc_client.start_stream(callback=lambda result, error: answers.put((result, error)), headers=metadata)
    try:
        for k, frame in enumerate(frames[1:], start=1):
            grpc_client.async_stream_infer(
                "drivemamba", inputs(frame, False), sequence_id=90, sequence_end=k == len(frames) - 1
            )
        results = [answers.get(timeout=60) for _ in frames[1:]]
    finally:
        grpc_client.stop_stream()
    for k, (result, error) in enumerate([(first, None), *results]):
        assert error is None, error
        for name, want in expected[k].items():
            np.testing.assert_allclose(result.as_numpy(name)[0], want, atol=ATOL, rtol=0, err_msg=f"{name} @ {k}")
    with pytest.raises(triton.InferenceServerException, match="has not started"):  # the sequence ended
        grpc_client.infer("drivemamba", inputs(frames[1], False), sequence_id=90, headers=metadata)


def metric(base: str, name: str) -> float:
    text = client(base).get("/metrics").text
    return float(next(line.split()[-1] for line in text.splitlines() if line.startswith(name + " ")))


@pytest.mark.slow
def test_32_streams_for_20_seconds_without_errors_leaks_or_growth(tmp_path, runtime, running_server):
    cfg, streams, seconds = runtime.config, 32, 20.0
    flags = {"--variant": "test", "--threads": "1", "--token": TOKEN, "--max-streams": "40", "--max-batch": "8"}
    drives = {f"load-{i}": drive(cfg, seed=100 + i, n=12) for i in range(streams)}
    bodies = {s: [parts(cfg, frame) for frame in frames] for s, frames in drives.items()}
    with running_server(tmp_path, flags) as (base, _):
        start = time.monotonic()

        def run(stream_id: str) -> list[dict]:
            answers = []
            with client(base) as http:
                assert http.put(f"/v1/streams/{stream_id}", json=rig(cfg.image_width, cfg.image_height)).is_success
                for files in bodies[stream_id]:
                    if time.monotonic() - start > seconds:
                        break
                    response = post(http, stream_id, files)
                    assert response.status_code == 200, response.text
                    answers.append(response.json())
            return answers

        with ThreadPoolExecutor(streams) as pool:
            running = [pool.submit(run, s) for s in drives]
            time.sleep(seconds / 4)
            early_rss = metric(base, "process_resident_memory_bytes")
            answers = dict(zip(drives, [r.result() for r in running], strict=True))
        late_rss = metric(base, "process_resident_memory_bytes")
        memory = metric(base, "drivemamba_stream_memory_bytes")
    per_stream = sum(a.nbytes for a in runtime.initial_state(1).values())
    assert memory == streams * per_stream
    assert late_rss - early_rss < 150e6, (early_rss, late_rss)
    frames = sum(len(a) for a in answers.values())
    assert frames >= streams and max(a["batch_size"] for v in answers.values() for a in v) > 1
    for got in answers.values():
        assert [a["frame_index"] for a in got] == list(range(len(got)))
        assert [a["memory"]["reset"] for a in got] == [k == 0 for k in range(len(got))]
    for stream_id in list(drives)[:6]:  # no state leaked between streams: each is what it would be alone
        got = answers[stream_id]
        for answer, out in zip(got, reference(runtime, drives[stream_id][: len(got)]), strict=True):
            assert_answer_matches(answer, out, cfg)


def test_shutdown_finishes_the_frame_in_flight(tmp_path, runtime, running_server):
    cfg = runtime.config
    frame = shared_drive(cfg, seed=0)[0]
    flags = {"--variant": "test", "--threads": "1", "--warmup-frames": "0", "--graceful-shutdown-s": "30"}
    with running_server(tmp_path, flags) as (base, process), httpx.Client(base_url=base, timeout=60) as http:
        http.put("/v1/streams/last", json=rig(cfg.image_width, cfg.image_height))
        with ThreadPoolExecutor(1) as pool:
            answer = pool.submit(post, http, "last", parts(cfg, frame))
            deadline = time.monotonic() + 30
            while metric(base, "drivemamba_requests_in_flight") < 2:  # this /metrics request and the frame
                assert time.monotonic() < deadline and not answer.done()
                time.sleep(0.01)
            process.terminate()  # SIGTERM while the frame runs: uvicorn stops accepting, the frame finishes
            response = answer.result()
    assert response.status_code == 200 and response.json()["frame_index"] == 0
