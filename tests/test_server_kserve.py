"""The Open Inference Protocol's edges in-process (Starlette's TestClient over the test variant): health
answers with empty bodies, sequence flags, every datatype numpy maps, the error shape and its OpenAPI
page, the protocol's own stream namespace, and the standard gRPC health service."""

from __future__ import annotations

import itertools
import json
import re
import threading
import time

import cv2
import grpc
import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.rig import camera_rig
from drivemamba.engine.dataplane import DataPlane
from drivemamba.export.runtime import TorchRuntime
from drivemamba.model.drivemamba import DriveMamba
from drivemamba.server.app import create_app
from drivemamba.server.settings import ServerSettings

CFG = DriveMambaConfig.variant("test")
CAMERAS = camera_rig(CFG.image_width, CFG.image_height)
RIG = {"cameras": {c.name: {"intrinsics": c.intrinsics.tolist(), "cam_to_ego": c.cam_to_ego.tolist()} for c in CAMERAS}}
INFER = "/v2/models/drivemamba/infer"


class SlowRuntime(TorchRuntime):
    """Warms up only once the test says so."""

    def __init__(self, release: threading.Event) -> None:
        torch.manual_seed(0)
        super().__init__(DriveMamba(CFG))
        self.release = release

    def warmup(self, frames: int = 2) -> float:
        assert self.release.wait(60)
        return 0.0


def wait_ready(client: TestClient) -> None:
    deadline = time.monotonic() + 60
    while client.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline
        time.sleep(0.05)


@pytest.fixture(scope="module")
def client():
    torch.manual_seed(0)
    settings = ServerSettings(grpc_port=0, warmup_frames=0)
    app = create_app(settings, plane=DataPlane(settings, runtime=TorchRuntime(DriveMamba(CFG))))
    with TestClient(app, raise_server_exceptions=False) as test_client:
        wait_ready(test_client)
        yield test_client


def tensors(timestamp: float = 1.0, rig: bool = True) -> dict[str, tuple[str, np.ndarray]]:
    """A frame's inputs by name: (datatype, array)."""
    rng = np.random.default_rng(0)
    arrays = {
        "images": (
            "UINT8",
            rng.integers(0, 256, (1, len(CFG.cameras), 3, CFG.image_height, CFG.image_width), np.uint8),
        ),
        "ego_to_global": ("FP64", np.eye(4)[None]),
        "timestamp": ("FP64", np.array([timestamp])),
        "can_bus": ("FP32", np.array([[6, 6, 0, 0, 0, 0, 0]], np.float32)),
        "command": ("INT64", np.array([1], np.int64)),
    }
    if rig:
        arrays["intrinsics"] = ("FP32", np.stack([c.intrinsics for c in CAMERAS]).astype(np.float32)[None])
        arrays["cam_to_ego"] = ("FP32", np.stack([c.cam_to_ego for c in CAMERAS]).astype(np.float32)[None])
    return arrays


def infer(client: TestClient, inputs: dict, parameters: dict | None = None, json_inputs: dict | None = None):
    """A request with ``inputs`` as binary tensors and ``json_inputs`` (name: (datatype, shape, data)) as JSON."""
    entries, blobs = [], []
    for name, (datatype, array) in inputs.items():
        blob = np.ascontiguousarray(array).tobytes()
        entries.append({"name": name, "datatype": datatype, "shape": list(array.shape)})
        entries[-1]["parameters"] = {"binary_data_size": len(blob)}
        blobs.append(blob)
    for name, (datatype, shape, data) in (json_inputs or {}).items():
        entries.append({"name": name, "datatype": datatype, "shape": shape, "data": data})
    header = json.dumps({"inputs": entries, "parameters": parameters or {}}).encode()
    return client.post(
        INFER,
        content=header + b"".join(blobs),
        headers={"Inference-Header-Content-Length": str(len(header)), "Content-Type": "application/octet-stream"},
    )


def plan(response) -> list:
    assert response.status_code == 200, response.text
    return next(o["data"] for o in response.json()["outputs"] if o["name"] == "plan_commanded")


def assert_kserve_error(response, status: int, *words: str) -> str:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and isinstance(body["error"], str), body
    for word in words:
        assert word in body["error"], body
    return body["error"]


# --- health ---------------------------------------------------------------------------------------


def test_health_answers_with_the_status_and_an_empty_body_as_the_protocol_says(free_port):
    pytest.importorskip("grpc_health")
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    release = threading.Event()
    port = free_port()
    settings = ServerSettings(warmup_frames=1, grpc_port=port)
    app = create_app(settings, plane=DataPlane(settings, runtime=SlowRuntime(release)))

    def health(service: str) -> int:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=10).status

    with TestClient(app) as client:
        for path in ("/v2/health/ready", "/v2/models/drivemamba/ready", "/v2/models/drivemamba/versions/1/ready"):
            loading = client.get(path)
            assert (loading.status_code, loading.content) == (400, b""), path
        live = client.get("/v2/health/live")
        assert (live.status_code, live.content) == (200, b"")
        for service in ("", "inference.GRPCInferenceService"):
            assert health(service) == health_pb2.HealthCheckResponse.NOT_SERVING
        release.set()
        wait_ready(client)
        for path in ("/v2/health/ready", "/v2/models/drivemamba/ready", "/v2/models/drivemamba/versions/1/ready"):
            ready = client.get(path)
            assert (ready.status_code, ready.content) == (200, b""), path
        for path in ("/v2/models/other/ready", "/v2/models/drivemamba/versions/2/ready"):
            unknown = client.get(path)
            assert (unknown.status_code, unknown.content) == (404, b""), path
        deadline = time.monotonic() + 10
        while health("") != health_pb2.HealthCheckResponse.SERVING:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert health("inference.GRPCInferenceService") == health_pb2.HealthCheckResponse.SERVING
        with pytest.raises(grpc.RpcError) as unknown_service:
            health("no.such.Service")
        assert unknown_service.value.code() == grpc.StatusCode.NOT_FOUND


# --- sequences ------------------------------------------------------------------------------------


@pytest.mark.parametrize("flag", ["sequence_start", "sequence_end"])
def test_a_sequence_flag_without_a_sequence_id_is_refused(client, flag):
    for parameters in ({flag: True}, {flag: True, "sequence_id": 0}, {flag: True, "sequence_id": ""}):
        assert_kserve_error(infer(client, tensors(), parameters), 400, flag, "sequence_id")


def test_sequence_parameters_are_typed(client):
    assert_kserve_error(infer(client, tensors(), {"sequence_id": 8, "sequence_start": "yes"}), 400, "true or false")
    assert_kserve_error(infer(client, tensors(), {"sequence_id": True, "sequence_start": True}), 400, "sequence_id")


def test_a_native_stream_is_not_a_protocol_sequence(client):
    assert client.put("/v1/streams/seq-5", json=RIG).status_code == 201
    assert client.put("/v1/streams/kserve-5", json=RIG).status_code == 201
    native = infer(client, tensors(rig=False), {"sequence_id": 5})
    assert_kserve_error(native, 400, "has not started")
    started = infer(client, tensors(), {"sequence_id": 5, "sequence_start": True})
    assert started.status_code == 200, started.text
    stream_id = started.json()["parameters"]["stream_id"]
    assert stream_id not in ("seq-5", "kserve-5")
    assert client.get("/v1/streams/seq-5").json()["frames"] == 0  # the native streams are untouched
    assert client.get("/v1/streams/kserve-5").json()["frames"] == 0
    assert infer(client, tensors(2.0, rig=False), {"sequence_id": 5, "sequence_end": True}).status_code == 200
    assert client.get("/v1/streams/seq-5").status_code == 200


# --- datatypes ------------------------------------------------------------------------------------

NUMERIC = ["UINT8", "UINT16", "UINT32", "UINT64", "INT8", "INT16", "INT32", "INT64", "FP16", "FP32", "FP64"]
NUMPY = {name: np.dtype(name.lower().replace("fp", "float")) for name in NUMERIC}


@pytest.fixture(scope="module")
def baseline(client) -> list:
    return plan(infer(client, tensors()))


@pytest.mark.parametrize("datatype", NUMERIC)
def test_every_numeric_datatype_is_read_binary_and_json(client, baseline, datatype):
    inputs = tensors()
    can_bus = inputs["can_bus"][1]
    inputs["can_bus"] = (datatype, can_bus.astype(NUMPY[datatype]))
    assert plan(infer(client, inputs)) == baseline
    del inputs["can_bus"]
    json_can_bus = {"can_bus": (datatype, [1, 7], can_bus.astype(int).ravel().tolist())}
    assert plan(infer(client, inputs, json_inputs=json_can_bus)) == baseline
    if datatype.startswith(("INT", "UINT")):
        inputs = tensors() | {"command": (datatype, np.array([1], NUMPY[datatype]))}
        assert plan(infer(client, inputs)) == baseline


@pytest.mark.parametrize("datatype", ["BYTES", "BF16", "FP8", "float32"])
def test_a_datatype_without_a_numpy_type_is_refused_by_name(client, datatype):
    inputs = tensors()
    del inputs["can_bus"]
    response = infer(client, inputs, json_inputs={"can_bus": (datatype, [1, 7], ["6"] * 7)})
    assert_kserve_error(response, 400, "can_bus", datatype)


@pytest.mark.parametrize(
    ("name", "datatype", "shape", "data", "words"),
    [
        ("timestamp", "FP64", [1], [True], ("timestamp", "booleans")),
        ("timestamp", "FP64", [1], ["1.0"], ("timestamp", "strings")),
        ("can_bus", "FP32", [1, 7], [6, 6, 0, 0, 0, True, 0], ("can_bus", "booleans")),
        ("command", "INT64", [1], [1.0], ("command", "floats")),
        ("command", "INT64", [1], [True], ("command", "booleans")),
        ("command", "FP32", [1], [1.0], ("command", "integer", "FP32")),
        ("command", "BOOL", [1], [True], ("command", "integer", "BOOL")),
        ("timestamp", "BOOL", [1], [True], ("timestamp", "number", "BOOL")),
        ("images", "UINT8", [1], [300], ("images", "0..255")),
    ],
)
def test_json_data_of_the_wrong_kind_is_refused(client, name, datatype, shape, data, words):
    inputs = tensors()
    del inputs[name]
    assert_kserve_error(infer(client, inputs, json_inputs={name: (datatype, shape, data)}), 400, *words)


# --- the error shape ------------------------------------------------------------------------------


def test_v2_errors_are_the_protocols_shape_and_the_openapi_page_says_so(client):
    assert_kserve_error(client.get("/v2/models/other"), 404, "other")
    assert_kserve_error(client.post(INFER, content=b"{"), 400)
    assert_kserve_error(client.get("/v2/no/such/route"), 404)
    assert_kserve_error(client.delete("/v2/models/drivemamba"), 405)
    openapi = client.get("/openapi.json").json()
    schemas = openapi["components"]["schemas"]
    assert schemas["KServeError"]["properties"]["error"]["type"] == "string"
    ready = ("/v2/health/ready", "/v2/models/{name}/ready", "/v2/models/{name}/versions/{version}/ready")
    empty = {(path, "400") for path in ready} | {(path, "404") for path in ready[1:]}
    for path, operations in openapi["paths"].items():
        for operation in operations.values():
            for status, response in operation["responses"].items():
                if (path, status) in empty:
                    assert not response.get("content"), (path, status, response)  # the status says it all
                elif status.startswith(("4", "5")):
                    schema = response["content"]["application/json"]["schema"]
                    want = "KServeError" if path.startswith("/v2") else "ErrorBody"
                    want = "Health" if (path, status) == ("/readyz", "503") else want
                    assert schema["$ref"].endswith("/" + want), (path, status, response)


# --- metrics --------------------------------------------------------------------------------------


def samples(text: str, name: str) -> dict[frozenset, float]:
    """The samples of metric ``name`` in a /metrics page, by their labels."""
    found = {}
    for line in text.splitlines():
        if line.startswith(name + "{") or line.startswith(name + " "):
            labels = frozenset(re.findall(r'(\w+)="([^"]*)"', line))
            found[labels] = float(line.split()[-1])
    return found


def test_every_transport_is_counted_and_every_stage_timed(free_port):
    import tritonclient.grpc as triton

    port = free_port()
    torch.manual_seed(0)
    settings = ServerSettings(warmup_frames=0, grpc_port=port)
    app = create_app(settings, plane=DataPlane(settings, runtime=TorchRuntime(DriveMamba(CFG))))
    with TestClient(app) as client:
        wait_ready(client)
        assert client.put("/v1/streams/m", json=RIG).status_code == 201
        inputs = tensors()
        images = inputs["images"][1][0].transpose(0, 2, 3, 1)
        files = {
            c: (f"{c}.png", cv2.imencode(".png", np.ascontiguousarray(images[i][..., ::-1]))[1].tobytes(), "image/png")
            for i, c in enumerate(CFG.cameras)
        }
        meta = {"timestamp": 1.0, "ego_to_global": np.eye(4).tolist()}
        assert client.post("/v1/streams/m/frames", files=files | {"meta": (None, json.dumps(meta))}).status_code == 200
        assert infer(client, inputs).status_code == 200
        grpc_client = triton.InferenceServerClient(f"127.0.0.1:{port}")
        grpc_inputs = []
        for name, (datatype, array) in inputs.items():
            grpc_inputs.append(triton.InferInput(name, list(array.shape), datatype))
            grpc_inputs[-1].set_data_from_numpy(array)
        assert grpc_client.infer("drivemamba", grpc_inputs).as_numpy("plan_commanded") is not None
        with pytest.raises(triton.InferenceServerException):
            grpc_client.get_model_metadata("other")
        text = client.get("/metrics").text

    requests = samples(text, "drivemamba_requests_total")
    infer_route = "/inference.GRPCInferenceService/ModelInfer"
    grpc_ok = {("transport", "grpc"), ("method", "unary"), ("route", infer_route), ("status", "OK")}
    assert requests[frozenset(grpc_ok)] == 1
    metadata_route = "/inference.GRPCInferenceService/ModelMetadata"
    grpc_missing = {("transport", "grpc"), ("method", "unary"), ("route", metadata_route), ("status", "NOT_FOUND")}
    assert requests[frozenset(grpc_missing)] == 1
    kserve = {("transport", "kserve_rest"), ("method", "POST"), ("route", "/v2/models/{name}/infer"), ("status", "200")}
    assert requests[frozenset(kserve)] == 1
    rest = {("transport", "rest"), ("method", "POST"), ("route", "/v1/streams/{stream_id}/frames"), ("status", "200")}
    assert requests[frozenset(rest)] == 1

    stages = samples(text, "drivemamba_stage_seconds_count")
    assert {dict(labels)["stage"] for labels in stages} == {"decode", "queue", "inference", "postprocess"}
    for transport in ("rest", "kserve_rest", "grpc"):
        for stage in ("decode", "queue", "inference", "postprocess"):
            assert stages[frozenset({("transport", transport), ("stage", stage)})] == 1, (transport, stage)
        assert samples(text, "drivemamba_frame_seconds_count")[frozenset({("transport", transport)})] == 1
    bounds = {float(dict(labels)["le"]) for labels in samples(text, "drivemamba_frame_seconds_bucket")}
    between = sorted(b for b in bounds if 0.1 <= b <= 2.0)
    assert len(between) >= 12 and max(b / a for a, b in itertools.pairwise(between)) <= 1.5
