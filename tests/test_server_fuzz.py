"""A fuzzer over the native API (hypothesis, in-process through Starlette's TestClient): whatever comes
in - odd stream IDs and query strings, broken or extreme rigs and metas, damaged images - the answer is
never a 5xx, always JSON in the error shape when it is an error, and a refused frame never moves a
stream on."""

from __future__ import annotations

import json
import math
import time
from urllib.parse import quote

import cv2
import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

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
PNG = cv2.imencode(".png", np.full((CFG.image_height, CFG.image_width, 3), 128, np.uint8))[1].tobytes()
FUZZ = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=20,
)
numbers = st.floats() | st.integers(-(10**12), 10**12) | st.sampled_from([1e7, -1e7, 1e-30, 0.0, 1.0])


@pytest.fixture(scope="module")
def client():
    torch.manual_seed(0)
    runtime = TorchRuntime(DriveMamba(CFG))
    config = ServerSettings(grpc_port=0, warmup_frames=0, max_body_mb=1, score_threshold=0.0)
    app = create_app(config, plane=DataPlane(config, runtime=runtime))
    with TestClient(app, raise_server_exceptions=False) as test_client:
        deadline = time.monotonic() + 30
        while test_client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert test_client.put("/v1/streams/fz", json=RIG).status_code == 201
        yield test_client


def assert_sound(response) -> None:
    assert response.status_code < 500, response.text
    if response.status_code >= 400:
        error = response.json()["error"]
        assert isinstance(error["code"], str) and isinstance(error["message"], str)


def perturbed(value, replacement):
    """``value`` (nested lists and dicts) with one leaf, chosen by ``replacement``'s path, replaced."""
    path, new = replacement
    if not path or not isinstance(value, (list, dict)) or not value:
        return new
    keys = list(value) if isinstance(value, dict) else list(range(len(value)))
    key = keys[path[0] % len(keys)]
    copy = dict(value) if isinstance(value, dict) else list(value)
    copy[key] = perturbed(copy[key], (path[1:], new))
    return copy


replacements = st.tuples(st.lists(st.integers(0, 20), max_size=4), numbers | json_values)


@FUZZ
@given(stream_id=st.text(max_size=12), body=json_values | replacements.map(lambda r: perturbed(RIG, r)))
def test_registering_rigs(client, stream_id, body):
    path = f"/v1/streams/{quote(stream_id, safe='') or 'x'}"
    response = client.put(path, content=json.dumps(body), headers={"Content-Type": "application/json"})
    assert_sound(response)
    if response.status_code < 300:
        assert client.delete(path).status_code == 204


@FUZZ
@given(
    meta=json_values
    | replacements.map(lambda r: perturbed({"timestamp": 1.0, "ego_to_global": np.eye(4).tolist()}, r)),
    image=st.sampled_from([PNG, PNG[:80], b"\xff\xd8\xff" + bytes(40), b"GIF89a"]) | st.binary(max_size=64),
    query=st.dictionaries(st.sampled_from(["score_threshold", "top_k"]), st.text(max_size=5), max_size=2),
)
def test_posting_frames_that_cannot_run(client, meta, image, query):
    before = client.get("/v1/streams/fz").json()
    files = {c.name: (f"{c.name}.png", image, "image/png") for c in CAMERAS} | {"meta": (None, json.dumps(meta))}
    response = client.post("/v1/streams/fz/frames", files=files, params=query)
    assert_sound(response)
    if response.status_code >= 400:
        assert client.get("/v1/streams/fz").json()["frames"] == before["frames"]


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    step=st.floats(1e-6, 1e4) | st.sampled_from([1e-9, 1e6]),
    translation=st.lists(st.floats(-1e7, 1e7), min_size=3, max_size=3),
    yaw=st.floats(-10, 10),
    can_bus=st.lists(st.floats(-1e7, 1e7) | st.sampled_from([0.0, 1e7]), min_size=7, max_size=7),
    command=st.sampled_from([0, 1, 2, "right", "left", "straight"]),
)
def test_frames_with_extreme_but_valid_values_are_answered(client, step, translation, yaw, can_bus, command):
    last = client.get("/v1/streams/fz").json()["last_timestamp"] or 0.0
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:3, 3] = translation
    # The stream's clock runs on across examples; once it is large, last + 1e-9 rounds back to last
    # (float64), which the server rightly refuses as out of order: take the next later float then.
    timestamp = max(last + step, math.nextafter(last, math.inf))
    meta = {"timestamp": timestamp, "ego_to_global": pose.tolist(), "can_bus": can_bus, "command": command}
    files = {c.name: (f"{c.name}.png", PNG, "image/png") for c in CAMERAS} | {"meta": (None, json.dumps(meta))}
    response = client.post("/v1/streams/fz/frames", files=files, params={"top_k": 2})
    assert_sound(response)
    assert response.status_code == 200


def v2_request(inputs, parameters, outputs) -> dict:
    return {"inputs": inputs, "parameters": parameters, "outputs": outputs}


valid_inputs = [
    {"name": "timestamp", "datatype": "FP64", "shape": [1], "data": [1.0]},
    {"name": "ego_to_global", "datatype": "FP64", "shape": [1, 4, 4], "data": np.eye(4).ravel().tolist()},
]


@FUZZ
@given(
    body=json_values
    | st.builds(
        v2_request,
        st.lists(json_values, max_size=3) | replacements.map(lambda r: perturbed(valid_inputs, r)),
        json_values | st.fixed_dictionaries({"sequence_id": json_values, "sequence_start": json_values}),
        json_values | st.lists(st.fixed_dictionaries({"name": json_values}), max_size=2),
    ),
    binary=st.none() | st.tuples(st.integers(-5, 10**6), st.binary(max_size=32)),
)
def test_kserve_requests(client, body, binary):
    content = json.dumps(body).encode()
    headers = {"Content-Type": "application/json"}
    if binary is not None:
        headers["Inference-Header-Content-Length"] = str(binary[0])
        content += binary[1]
    response = client.post("/v2/models/drivemamba/infer", content=content, headers=headers)
    assert response.status_code < 500, response.text
    if response.status_code >= 400:
        assert isinstance(response.json()["error"], str)
