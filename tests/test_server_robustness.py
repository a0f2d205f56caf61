"""Requests a careless or broken client sends, against a real uvicorn process: a client that hangs up
mid-body, and the metrics and logs it leaves behind."""

from __future__ import annotations

import re
import socket
import time

import httpx
import pytest


@pytest.fixture(scope="module")
def server(tmp_path_factory, running_server):
    folder = tmp_path_factory.mktemp("robust")
    flags = {"--variant": "test", "--seed": "0", "--threads": "1", "--warmup-frames": "0"}
    with running_server(folder, flags) as (base, _):
        yield base, folder / "server.log"


def requests_total(base: str) -> dict[tuple[str, str], float]:
    """``drivemamba_requests_total`` by (route, status)."""
    counts = {}
    for line in httpx.get(f"{base}/metrics", timeout=30).text.splitlines():
        if line.startswith("drivemamba_requests_total{"):
            labels = dict(re.findall(r'(\w+)="([^"]*)"', line))
            key = (labels["route"], labels["status"])
            counts[key] = counts.get(key, 0.0) + float(line.split()[-1])
    return counts


MULTIPART_HEAD = b'--x\r\nContent-Disposition: form-data; name="CAM_FRONT"; filename="f.png"\r\n\r\n' + b"y" * 1000


@pytest.mark.parametrize(
    ("method", "path", "route", "content_type", "head"),
    [
        (
            "POST",
            "/v1/streams/veh-0/frames",
            "/v1/streams/{stream_id}/frames",
            "multipart/form-data; boundary=x",
            MULTIPART_HEAD,
        ),
        ("PUT", "/v1/streams/veh-0", "/v1/streams/{stream_id}", "application/json", b'{"cameras": {"CAM_FRONT": '),
        ("POST", "/v2/models/drivemamba/infer", "/v2/models/{name}/infer", "application/json", b'{"inputs": ['),
    ],
)
def test_a_client_that_hangs_up_mid_body_is_no_server_error(server, method, path, route, content_type, head):
    base, log_path = server
    port = int(base.rsplit(":", 1)[1])
    request = (
        f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {content_type}\r\nContent-Length: 100000\r\n\r\n"
    ).encode() + head
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(request)
        time.sleep(0.5)  # the server is reading the body when the client goes
    deadline = time.monotonic() + 60
    while not any(r == route for r, _ in requests_total(base)):
        assert time.monotonic() < deadline, "the request was never counted"
        time.sleep(0.2)
    counts = requests_total(base)
    assert (route, "500") not in counts, counts
    assert counts[route, "499"] == 1, counts
    log = log_path.read_text()
    assert "unhandled error" not in log and "Traceback" not in log and "ClientDisconnect" not in log
    assert "client closed the connection" in log
