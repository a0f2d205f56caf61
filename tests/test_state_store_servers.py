"""Streams that outlive a process: real server processes sharing a real Redis, and moving streams.

One module-wide ``redis-server`` (``test_state_store.py``'s) on 127.0.0.1, and five ``python -m
drivemamba.server --variant test --seed 0`` processes started together, so that all hold the same
random weights: A, B and C keep their streams in the Redis (B drains for 1.5 s on SIGTERM;
``test_state_store_snapshots.py`` has two servers without Redis, and shares this module's
helpers). A stream's "uninterrupted" answers come from one server alone (A, under another
stream ID); every other answer must be identical to them, bit for bit (the JSON less its
timings and stream ID). Images travel as PNG (lossless). The tests run in file order: the
Redis outage and the drain come last.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.rig import camera_rig

TOKEN = "state-token"
CFG = DriveMambaConfig.variant("test")
FRAMES = 8


@dataclass
class Server:
    name: str
    base: str
    process: subprocess.Popen
    log: Path

    def client(self, token: str | None = TOKEN) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.base, headers=headers, timeout=60)

    def text(self) -> str:
        return self.log.read_text()


def launch(name: str, folder: Path, flags: dict[str, str], free_port) -> Server:
    port, grpc_port = free_port(), free_port()
    log = folder / f"server-{name}.log"
    base_flags = {"--variant": "test", "--seed": "0", "--threads": "1", "--warmup-frames": "1", "--token": TOKEN}
    args = [x for kv in (base_flags | flags).items() for x in kv]
    command = [sys.executable, "-m", "drivemamba.server", "--port", str(port), "--grpc-port", str(grpc_port), *args]
    env = {k: v for k, v in os.environ.items() if not k.startswith("DRIVEMAMBA_")}
    with open(log, "w") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env)
    return Server(name, f"http://127.0.0.1:{port}", process, log)


def wait_ready(servers: list[Server], timeout_s: float = 300) -> None:
    deadline = time.monotonic() + timeout_s
    waiting = list(servers)
    while waiting:
        for server in list(waiting):
            assert server.process.poll() is None, f"server {server.name} exited:\n{server.text()[-3000:]}"
            try:
                if httpx.get(f"{server.base}/readyz", timeout=2).status_code == 200:
                    waiting.remove(server)
            except httpx.TransportError:
                pass
        assert time.monotonic() < deadline, f"never ready: {[s.name for s in waiting]}"
        time.sleep(0.3)


def stop(server: Server) -> None:
    if server.process.poll() is None:
        server.process.terminate()
        try:
            server.process.wait(60)
        except subprocess.TimeoutExpired:
            server.process.kill()
            server.process.wait()


@contextlib.contextmanager
def started(folder: Path, flags: dict[str, dict[str, str]], free_port) -> Iterator[dict[str, Server]]:
    """One server process per name with its flags, all ready; stopped on exit."""
    servers = {name: launch(name, folder, f, free_port) for name, f in flags.items()}
    try:
        wait_ready(list(servers.values()))
        yield servers
    finally:
        for server in servers.values():
            stop(server)


@pytest.fixture(scope="module")
def servers(redis_server, tmp_path_factory, free_port) -> dict[str, Server]:
    store = {"--state-store": redis_server.url}
    flags = {"A": store, "B": store | {"--drain-s": "1.5"}, "C": store}
    with started(tmp_path_factory.mktemp("servers"), flags, free_port) as servers:
        yield servers


# --- frames -------------------------------------------------------------------------------------


def rig() -> dict:
    cameras = camera_rig(CFG.image_width, CFG.image_height)
    return {
        "cameras": {c.name: {"intrinsics": c.intrinsics.tolist(), "cam_to_ego": c.cam_to_ego.tolist()} for c in cameras}
    }


def drive(seed: int = 0, n: int = FRAMES) -> list[tuple[dict, str]]:
    """``n`` frames: PNG files per camera (random pixels) and the meta; 3 m and 0.5 s apart."""
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        pose = np.eye(4)
        pose[0, 3] = 3.0 * k
        meta = {"timestamp": 100.0 + 0.5 * k, "ego_to_global": pose.tolist(), "command": k % 3}
        files = {}
        for camera in CFG.cameras:
            rgb = rng.integers(0, 256, (CFG.image_height, CFG.image_width, 3), dtype=np.uint8)
            files[camera] = (f"{camera}.png", cv2.imencode(".png", rgb)[1].tobytes(), "image/png")
        frames.append((files, json.dumps(meta)))
    return frames


DRIVE = drive()
ALL = {"score_threshold": 0.0, "top_k": 1000}


def send(server: Server, stream_id: str, k: int) -> httpx.Response:
    files, meta = DRIVE[k]
    with server.client() as c:
        return c.post(f"/v1/streams/{stream_id}/frames", files=files | {"meta": (None, meta)}, params=ALL)


def answer(response: httpx.Response) -> dict:
    assert response.status_code == 200, response.text
    body = response.json()
    body.pop("timing_ms")
    body.pop("stream_id")
    return body


def register(server: Server, stream_id: str) -> None:
    with server.client() as c:
        assert c.put(f"/v1/streams/{stream_id}", json=rig()).status_code in (200, 201)


def uninterrupted(server: Server, frames: list[int] | None = None) -> list[dict]:
    """The answers of one server alone to the frames (all: 0..FRAMES-1), under a stream of its own."""
    stream_id = f"solo-{uuid.uuid4().hex[:8]}"
    register(server, stream_id)
    return [answer(send(server, stream_id, k)) for k in (range(FRAMES) if frames is None else frames)]


# --- the tests ----------------------------------------------------------------------------------


def test_frames_sent_alternately_to_two_servers_answer_like_one_server(servers):
    a, b = servers["A"], servers["B"]
    expected = uninterrupted(a)
    register(a, "alternate")
    got = [answer(send((a, b)[k % 2], "alternate", k)) for k in range(FRAMES)]
    for k in range(FRAMES):
        assert got[k]["frame_index"] == k and got[k]["memory"]["reset"] == (k == 0)
        assert got[k] == expected[k], f"frame {k} differs"


def test_two_servers_racing_on_one_stream_never_mix_it(servers):
    """Pairs of frames (k to A, k + 1 to B) at once: each is answered (200) or refused (409), and the
    answered ones are exactly what one server gives for that sequence of frames."""
    a, b = servers["A"], servers["B"]
    register(a, "race")
    accepted, codes = {0: answer(send(a, "race", 0))}, []
    with ThreadPoolExecutor(2) as pool:
        for k in range(1, FRAMES - 1, 2):
            replies = list(pool.map(lambda job: send(*job), [(a, "race", k), (b, "race", k + 1)]))
            for frame, reply in zip((k, k + 1), replies, strict=True):
                if reply.status_code == 200:
                    accepted[frame] = answer(reply)
                else:
                    assert reply.status_code == 409, reply.text
                    codes.append(reply.json()["error"]["code"])
    assert set(codes) <= {"stream_conflict", "out_of_order"}, codes
    order = sorted(accepted)
    expected = uninterrupted(a, order)
    for i, frame in enumerate(order):
        assert accepted[frame]["frame_index"] == i
        assert accepted[frame] == {**expected[i], "frame_index": i}, f"frame {frame} mixed"
    print(f"race: accepted frames {order}, refused {codes}")


def test_a_server_killed_mid_stream_loses_nothing(servers):
    a, b, c = servers["A"], servers["B"], servers["C"]
    expected = uninterrupted(a)
    register(c, "killed")
    for k in range(3):
        assert answer(send(c, "killed", k)) == expected[k]
    c.process.send_signal(signal.SIGKILL)
    c.process.wait(30)
    assert answer(send(a, "killed", 3)) == expected[3]
    assert answer(send(b, "killed", 4)) == expected[4]


def test_redis_down_is_503_and_restarted_empty_is_a_state_lost_reset(servers, redis_server):
    a, b = servers["A"], servers["B"]
    expected_fresh = uninterrupted(a, [2, 3])  # a stream that starts at frame 2
    register(a, "outage")
    for k in range(2):
        answer(send((a, b)[k], "outage", k))
    redis_server.stop()
    try:
        for server in (a, b):
            refused = send(server, "outage", 2)
            assert refused.status_code == 503, refused.text
            assert refused.json()["error"]["code"] == "state_store_unavailable" and "Retry-After" in refused.headers
        with a.client() as c:
            assert c.put("/v1/streams/outage", json=rig()).json()["error"]["code"] == "state_store_unavailable"
        with httpx.Client() as c:
            assert c.get(f"{a.base}/readyz").status_code == 200  # the model serves; the store's frames wait
    finally:
        redis_server.start()  # empty
    lost = answer(send(b, "outage", 2))
    assert lost["memory"] == {"frames": 0, "reset": True, "reason": "state_lost"}
    assert {**lost, "frame_index": 0, "memory": expected_fresh[0]["memory"]} == expected_fresh[0]
    after = answer(send(a, "outage", 3))  # A held frame 0's state: it takes B's new one
    assert after["memory"] == {"frames": 1, "reset": False, "reason": None}
    assert {**after, "frame_index": 1} == expected_fresh[1]


def test_a_drain_loses_nothing(servers):
    a, b = servers["A"], servers["B"]
    expected = uninterrupted(a)
    register(b, "drained")
    for k in range(3):
        assert answer(send(b, "drained", k)) == expected[k]
    with ThreadPoolExecutor(1) as pool:
        in_flight = pool.submit(send, b, "drained", 3)
        b.process.send_signal(signal.SIGTERM)
        assert answer(in_flight.result()) == expected[3]
    ready = httpx.get(f"{b.base}/readyz", timeout=5)
    assert ready.status_code == 503 and ready.json()["status"] == "draining"
    assert answer(send(b, "drained", 4)) == expected[4]  # still served while the load balancer catches up
    code = b.process.wait(60)
    log = b.text()
    assert code in (0, -15) and "Application shutdown complete" in log, log[-3000:]
    assert "drained:" in log and "flushed to the state store" in log, log[-3000:]
    assert answer(send(a, "drained", 5)) == expected[5]
