"""The live viewer's server side, in process: the page, its data routes, the token, the last-frame
cache's bounds and --no-viewer. (tests/test_viewer_browser.py loads the page in a real browser.)"""

from __future__ import annotations

import argparse
import base64
import contextlib
import hashlib
import json
import re
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import simplejpeg
from fastapi.testclient import TestClient

from drivemamba.core.rig import camera_rig
from drivemamba.engine.viewer_cache import ViewerCache
from drivemamba.server.app import VIEWER_DIR, create_app
from drivemamba.server.commands import add_arguments
from drivemamba.server.settings import ServerSettings

TOKEN = "s3cret-viewer"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ROOT = Path(__file__).resolve().parents[1]


def rig_body() -> dict:
    return {
        "cameras": {
            c.name: {"intrinsics": c.intrinsics.tolist(), "cam_to_ego": c.cam_to_ego.tolist()}
            for c in camera_rig(160, 64)
        }
    }


def images(seed: int, png_camera: str | None = None) -> dict[str, bytes]:
    import cv2

    rng = np.random.default_rng(seed)
    out = {}
    for camera in camera_rig(160, 64):
        pixels = rng.integers(0, 256, (64, 160, 3), dtype=np.uint8)
        if camera.name == png_camera:
            out[camera.name] = cv2.imencode(".png", pixels)[1].tobytes()
        else:
            out[camera.name] = simplejpeg.encode_jpeg(pixels, quality=90, colorspace="RGB")
    return out


def post_frame(client: TestClient, stream: str, index: int, parts: dict[str, bytes]) -> dict:
    pose = np.eye(4)
    pose[0, 3] = float(index)  # a metre forward per frame
    meta = {"timestamp": 100.0 + 0.5 * index, "ego_to_global": pose.tolist(), "command": "left"}
    files = {name: (f"{name}.jpg", data, "image/jpeg") for name, data in parts.items()}
    response = client.post(
        f"/v1/streams/{stream}/frames", files=files, data={"meta": json.dumps(meta)}, params={"score_threshold": 0.0},
        headers=AUTH,
    )  # fmt: skip
    assert response.status_code == 200, response.text
    return response.json()


@contextlib.contextmanager
def ready_client(settings: ServerSettings) -> Iterator[TestClient]:
    """The app of ``settings`` in a TestClient, once its model is loaded (/readyz 200)."""
    with TestClient(create_app(settings)) as client:
        deadline = time.monotonic() + 120
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        yield client


@pytest.fixture(scope="module")
def client():
    with ready_client(ServerSettings(variant="test", grpc_port=0, warmup_frames=0, token=TOKEN)) as client:
        yield client


def test_the_page_is_one_self_contained_document_under_a_strict_policy(client):
    page = client.get("/", params={"token": TOKEN})
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    html = page.text
    assert "<script src=" not in html and "stylesheet" not in html  # inlined: one request, no other files
    assert not re.search(r"(src|href)=\"(https?:)?//", html), "no CDN: the page works offline"
    script = re.search(r"<script>(.*?)</script>", html, re.S).group(1)
    style = re.search(r"<style>(.*?)</style>", html, re.S).group(1)
    assert script.strip() == (VIEWER_DIR / "viewer.js").read_text().strip()
    policy = page.headers["content-security-policy"]

    def digest(text: str) -> str:
        return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode()).digest()).decode() + "'"

    assert f"script-src {digest(script)};" in policy and f"style-src {digest(style)};" in policy
    assert "default-src 'none'" in policy and "connect-src 'self'" in policy


def test_the_page_and_its_data_need_the_token(client):
    client.cookies.clear()
    assert client.get("/").status_code == 401
    assert "?token=" in client.get("/").json()["error"]["message"]
    assert client.get("/", params={"token": "wrong"}).status_code == 401
    assert client.get("/", headers=AUTH).status_code == 200
    # the query parameter opens the page only: the data wants the bearer header
    assert client.get("/v1/viewer/streams", params={"token": TOKEN}).status_code == 401
    assert client.get("/v1/viewer/streams", headers=AUTH).status_code == 200
    # ?token= sets a cookie that opens the page again (a reload, once the script took the token out of the URL)
    opened = client.get("/", params={"token": TOKEN})
    cookie = opened.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Path=/" in cookie
    assert client.get("/").status_code == 200
    assert client.get("/v1/viewer/streams").status_code == 401  # the cookie opens the page only
    client.cookies.clear()
    client.cookies.set("drivemamba_viewer", "wrong")
    assert client.get("/").status_code == 401
    client.cookies.clear()


def test_the_last_frame_its_answer_images_and_figures_are_kept(client):
    assert client.put("/v1/streams/view-a", json=rig_body(), headers=AUTH).status_code == 201
    assert client.get("/v1/streams/view-a/last", headers=AUTH).status_code == 404  # no frame yet
    first = images(0)
    post_frame(client, "view-a", 0, first)
    second = images(1, png_camera="CAM_BACK")
    answer = post_frame(client, "view-a", 1, second)

    table = client.get("/v1/viewer/streams", headers=AUTH).json()
    assert table["model"]["cameras"] == [c.name for c in camera_rig(160, 64)]
    assert table["score_threshold"] == 0.3
    (row,) = [s for s in table["streams"] if s["stream_id"] == "view-a"]
    assert row["frames"] == 2 and row["frames_per_s"] > 0
    assert row["last_reset"]["reason"] == "new" and row["last_reset"]["frame_index"] == 0
    assert row["latency_ms"]["last"] == pytest.approx(answer["timing_ms"]["total"], rel=0.05)
    assert row["last_frame"]["frame_index"] == 1 and row["last_frame"]["detections"] == len(answer["detections"])

    last = client.get("/v1/streams/view-a/last", headers=AUTH)
    assert last.status_code == 200
    body = last.json()
    assert body["answer"] == answer  # the answer as it was sent back
    assert body["frame_index"] == 1 and body["reset_reason"] is None
    sent = rig_body()["cameras"]
    assert set(body["rig"]) == set(sent)
    for camera, calibration in body["rig"].items():  # the rig the frame ran with (float32 on the server)
        assert np.allclose(calibration["intrinsics"], sent[camera]["intrinsics"], atol=1e-4)
        assert np.allclose(calibration["cam_to_ego"], sent[camera]["cam_to_ego"], atol=1e-5)
    assert np.allclose(body["ego_path"], [[-1.0, 0.0], [0.0, 0.0]])  # in the last frame's ego frame
    # a poll with the ETag gets 304 until the next frame
    etag = last.headers["etag"]
    assert client.get("/v1/streams/view-a/last", headers={**AUTH, "If-None-Match": etag}).status_code == 304

    key = body["key"]
    front = client.get("/v1/streams/view-a/last/CAM_FRONT", params={"key": key}, headers=AUTH)
    assert front.status_code == 200 and front.content == second["CAM_FRONT"]
    assert front.headers["content-type"] == "image/jpeg"
    back = client.get("/v1/streams/view-a/last/CAM_BACK", headers=AUTH)
    assert back.content == second["CAM_BACK"] and back.headers["content-type"] == "image/png"
    assert client.get("/v1/streams/view-a/last/CAM_NOPE", headers=AUTH).status_code == 404

    post_frame(client, "view-a", 2, images(2))
    gone = client.get("/v1/streams/view-a/last/CAM_FRONT", params={"key": key}, headers=AUTH)
    assert gone.status_code == 404 and "gone" in gone.json()["error"]["message"]
    assert client.get("/v1/streams/view-a/last", headers={**AUTH, "If-None-Match": etag}).status_code == 200

    plane = client.app.state.plane
    assert "view-a" in plane.viewer
    assert client.delete("/v1/streams/view-a", headers=AUTH).status_code == 204
    assert "view-a" not in plane.viewer  # a deleted stream's frame is dropped with it
    assert client.get("/v1/streams/view-a/last", headers=AUTH).status_code == 404


def test_no_viewer_keeps_nothing_and_serves_no_page():
    with ready_client(ServerSettings(variant="test", grpc_port=0, warmup_frames=0, viewer=False)) as client:
        assert client.get("/").status_code == 404
        assert client.get("/v1/viewer/streams").status_code == 404
        assert client.put("/v1/streams/quiet", json=rig_body()).status_code == 201
        assert client.app.state.plane.viewer is None
        assert client.get("/v1/streams/quiet/last").status_code == 404


def test_the_viewer_flag_is_a_serve_flag():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--no-viewer"]).viewer is False
    assert parser.parse_args(["--viewer"]).viewer is True
    assert "viewer" not in vars(parser.parse_args([]))  # unset: the variable or the default (on)


def test_the_cache_holds_one_frame_per_stream_and_forgets_the_gone():
    now = [0.0]
    cache = ViewerCache(["CAM_A"], clock=lambda: now[0])
    k, t = np.eye(3)[None], np.eye(4)[None]
    for index in range(100):
        now[0] = index * 0.5
        pose = np.eye(4)
        pose[1, 3] = index
        reset = "new" if index == 0 else ("pose_jump" if index == 60 else None)
        cache.record_step("s", index, float(index), pose, k, t, reset, 10.0)
        cache.record_answer("s", index, {"detections": [{}] * index}, {"CAM_A": b"\xff\xd8\xff" + bytes([index])}, 20.0)
    cache.record_answer("s", 50, {"detections": []}, {"CAM_A": b"old"}, 1.0)  # a stale frame's answer changes nothing
    assert cache.image("s", "CAM_A")[0] == b"\xff\xd8\xff" + bytes([99])
    summary = cache.summary("s")
    assert summary["frames_per_s"] == pytest.approx(2.0, abs=0.25)  # a frame every 0.5 s
    assert summary["last_reset"] == {"frame_index": 60, "reason": "pose_jump", "age_s": 19.5}
    assert summary["latency_ms"] == {"last": 20.0, "mean": 20.0}
    body = json.loads(cache.last_body("s")[0])
    assert len(body["ego_path"]) == 40  # bounded, and cleared at the pose jump (40 frames since)
    assert body["ego_path"][-1] == [0.0, 0.0] and body["ego_path"][0] == [0.0, -39.0]
    cache.record_step("t", 0, 0.0, np.eye(4), k, t, "new", 1.0)
    cache.keep_only(lambda stream_id: stream_id == "t")
    assert "s" not in cache and len(cache) == 1


def test_the_viewer_files_ship_in_the_wheel():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    patterns = data["drivemamba.server"]
    for path in VIEWER_DIR.iterdir():
        assert any(path.match(p) for p in patterns), f"{path.name} is not in drivemamba.server's package-data"
