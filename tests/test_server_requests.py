"""The native API's request checking in-process (Starlette's TestClient over the test variant): values
that pydantic's lax mode would take (a boolean as 1.0, a numeric string as 25.0) are refused with a 422
that says what was wrong, and a refused request leaves its stream exactly as it was: the next good
frame's answer is the one an undisturbed stream gives."""

from __future__ import annotations

import copy
import json
import time

import cv2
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
RIG = {
    "cameras": {
        c.name: {"intrinsics": c.intrinsics.tolist(), "cam_to_ego": c.cam_to_ego.tolist()}
        for c in camera_rig(CFG.image_width, CFG.image_height)
    }
}
ALL = {"score_threshold": 0.0, "top_k": 1000}


def frame(k: int) -> tuple[dict, dict]:
    """Frame ``k`` of one drive: its PNG parts by camera and its meta."""
    rng = np.random.default_rng(k)
    images = rng.integers(0, 256, (len(CFG.cameras), CFG.image_height, CFG.image_width, 3), dtype=np.uint8)
    pose = np.eye(4)
    yaw = 0.3
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:2, 3] = [10.0 + 3.0 * k * np.cos(yaw), -5.0 + 3.0 * k * np.sin(yaw)]
    meta = {
        "timestamp": 0.5 + 0.5 * k,
        "ego_to_global": pose.tolist(),
        "can_bus": [6.0, 6.0, 0.0, 0.1, 0.0, 0.01, 0.0],
        "command": 0,
    }
    files = {
        cam: (f"{cam}.png", cv2.imencode(".png", np.ascontiguousarray(images[i][..., ::-1]))[1].tobytes(), "image/png")
        for i, cam in enumerate(CFG.cameras)
    }
    return files, meta


FRAMES = [frame(k) for k in range(2)]


@pytest.fixture(scope="module")
def client():
    torch.manual_seed(0)
    runtime = TorchRuntime(DriveMamba(CFG))
    config = ServerSettings(grpc_port=0, warmup_frames=0)
    app = create_app(config, plane=DataPlane(config, runtime=runtime))
    with TestClient(app, raise_server_exceptions=False) as test_client:
        deadline = time.monotonic() + 60
        while test_client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        yield test_client


def post(client: TestClient, stream_id: str, k: int, meta: dict | None = None):
    files, good = FRAMES[k]
    return client.post(
        f"/v1/streams/{stream_id}/frames", files=files | {"meta": (None, json.dumps(meta or good))}, params=ALL
    )


def outcome(answer: dict) -> dict:
    """What the model answered (not where, when or how fast)."""
    return {k: answer[k] for k in ("frame_index", "timestamp", "memory", "detections", "map", "plan")}


@pytest.fixture(scope="module")
def undisturbed(client) -> dict:
    """The second frame's answer of a stream that saw only good frames."""
    assert client.put("/v1/streams/calm", json=RIG).status_code == 201
    assert post(client, "calm", 0).status_code == 200
    second = post(client, "calm", 1)
    assert second.status_code == 200
    return outcome(second.json())


def with_leaf(value, path: tuple, leaf):
    changed = copy.deepcopy(value)
    target = changed
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = leaf
    return changed


LAX_METAS = {  # each would run as a real frame in lax mode
    "timestamp true": (("timestamp",), True),
    "timestamp numeric string": (("timestamp",), "1.0"),
    "command true": (("command",), True),
    "command numeric string": (("command",), "1"),
    "can_bus true": (("can_bus", 0), True),
    "can_bus numeric string": (("can_bus", 0), "6.0"),
    "ego_to_global true": (("ego_to_global", 3, 3), True),
    "ego_to_global numeric string": (("ego_to_global", 0, 3), "25"),
}


@pytest.mark.parametrize("case", list(LAX_METAS))
def test_a_lax_typed_meta_is_refused_and_changes_nothing(client, undisturbed, case):
    path, leaf = LAX_METAS[case]
    stream_id = "lax-" + case.replace(" ", "-")
    assert client.put(f"/v1/streams/{stream_id}", json=RIG).status_code == 201
    assert post(client, stream_id, 0).status_code == 200
    bad = with_leaf(FRAMES[1][1], path, leaf)
    refused = post(client, stream_id, 1, bad)
    assert refused.status_code == 422, refused.text
    error = refused.json()["error"]
    assert error["code"] == "invalid_meta"
    where = ".".join(map(str, path))
    assert where in error["message"] and "not a" in error["message"] and "Value error" not in error["message"]
    assert client.get(f"/v1/streams/{stream_id}").json()["frames"] == 1
    answer = post(client, stream_id, 1)
    assert answer.status_code == 200, answer.text
    assert outcome(answer.json()) == undisturbed


LAX_RIGS = {
    "intrinsics true": (("cameras", CFG.cameras[0], "intrinsics", 2, 2), True),
    "intrinsics numeric string": (("cameras", CFG.cameras[0], "intrinsics", 0, 2), "80"),
    "cam_to_ego true": (("cameras", CFG.cameras[1], "cam_to_ego", 3, 3), True),
}


@pytest.mark.parametrize("case", list(LAX_RIGS))
def test_a_lax_typed_rig_is_refused_and_does_not_reset_the_stream(client, undisturbed, case):
    path, leaf = LAX_RIGS[case]
    stream_id = "laxrig-" + case.replace(" ", "-")
    assert client.put(f"/v1/streams/{stream_id}", json=RIG).status_code == 201
    assert post(client, stream_id, 0).status_code == 200
    refused = client.put(f"/v1/streams/{stream_id}", json=with_leaf(RIG, path, leaf))
    assert refused.status_code == 422, refused.text
    message = refused.json()["error"]["message"]
    assert ".".join(map(str, path)) in message and "must be a number" in message
    answer = post(client, stream_id, 1)
    assert answer.status_code == 200, answer.text
    assert outcome(answer.json()) == undisturbed


def test_integers_are_numbers_where_floats_are_wanted(client, undisturbed):
    assert client.put("/v1/streams/ints", json=RIG).status_code == 201
    assert post(client, "ints", 0).status_code == 200
    meta = FRAMES[1][1] | {"timestamp": 1, "can_bus": [6, 6, 0, 0.1, 0, 0.01, 0], "command": "right"}
    answer = post(client, "ints", 1, meta)
    assert answer.status_code == 200, answer.text
    assert outcome(answer.json()) == undisturbed


# --- what a newcomer meets ------------------------------------------------------------------------


@pytest.mark.parametrize("headers", [{}, {"Content-Type": "text/plain"}])
def test_a_rig_without_a_json_content_type_says_which_header_to_send(client, headers):
    path = f"/v1/streams/no-type-{len(headers)}"
    refused = client.put(path, content=json.dumps(RIG), headers=headers)
    assert refused.status_code == 415, refused.text
    error = refused.json()["error"]
    assert error["code"] == "unsupported_media_type" and "Content-Type: application/json" in error["message"]
    assert client.get(path).status_code == 404
    assert client.put(path, json=RIG).status_code == 201


def test_an_unknown_command_says_which_commands_there_are(client):
    assert client.put("/v1/streams/forward", json=RIG).status_code == 201
    refused = post(client, "forward", 0, FRAMES[0][1] | {"command": "forward"})
    assert refused.status_code == 422, refused.text
    message = refused.json()["error"]["message"]
    for name in ("'right'", "'left'", "'straight'", "'forward'", "0", "1", "2"):
        assert name in message, message
    for internal in ("literal", "int_parsing", "command.int", "Input should"):
        assert internal not in message, message


def test_error_codes_are_one_vocabulary(client):
    from drivemamba.engine.errors import CODES

    assert client.put("/v1/streams/codes", json=RIG).status_code == 201
    files, meta = FRAMES[0]
    answers = [
        post(client, "codes", 0, meta | {"can_bus": [1.0, 2.0]}),  # once "invalid", beside "invalid_meta"
        post(client, "codes", 0, meta | {"command": 7}),
        post(client, "codes", 0, meta | {"timestamp": "soon"}),
        client.post("/v1/streams/codes/frames", files={k: v for k, v in files.items() if k != "CAM_BACK"}),
        client.post("/v1/streams/codes/frames", json=meta),
        client.put("/v1/streams/codes", content=b"{", headers={"Content-Type": "application/json"}),
        client.get("/v1/streams/nobody"),
        client.delete("/v1/model"),
        client.post("/v1/streams/codes/frames", files=files, params={"top_k": -1}),
        client.get("/v1/streams/codes/frames"),
    ]
    for answer in answers[:3]:
        assert answer.json()["error"]["code"] == "invalid_meta", answer.text
    for answer in answers:
        error = answer.json()["error"]
        assert CODES[error["code"]] == answer.status_code, (answer.status_code, error)
    assert "not JSON" in answers[5].json()["error"]["message"]
