"""Moving a stream between two server processes without Redis: its state as a snapshot.

Two ``python -m drivemamba.server --variant test --seed 0`` processes (D and E, the same random
weights, streams in-process) started together; ``GET /v1/streams/{id}/state`` on one and ``PUT``
on the other carry a stream over, and its next frames answer exactly as if it had stayed (the
"uninterrupted" answers: D alone, under another stream ID). A snapshot of another model is
refused. The helpers are ``test_state_store_servers.py``'s.
"""

from __future__ import annotations

import pytest

from drivemamba.core.config import DriveMambaConfig
from drivemamba.engine.state_store import ModelIdentity, StateCodec

from .test_state_store_servers import CFG, Server, answer, register, send, started, uninterrupted


@pytest.fixture(scope="module")
def servers(tmp_path_factory, free_port) -> dict[str, Server]:
    with started(tmp_path_factory.mktemp("servers"), {"D": {}, "E": {}}, free_port) as servers:
        yield servers


def test_a_snapshot_moves_a_stream_between_servers_without_redis(servers):
    d, e = servers["D"], servers["E"]
    expected = uninterrupted(d)
    register(d, "moved")
    for k in range(3):
        assert answer(send(d, "moved", k)) == expected[k]
    with d.client() as c:
        snapshot = c.get("/v1/streams/moved/state")
        assert snapshot.status_code == 200 and snapshot.headers["content-type"] == "application/octet-stream"
        assert d.client(token=None).get("/v1/streams/moved/state").status_code == 401
        assert c.get("/v1/streams/nobody/state").status_code == 404
    octet = {"Content-Type": "application/octet-stream"}
    with e.client() as c:
        assert e.client(token=None).put("/v1/streams/moved/state", content=snapshot.content).status_code == 401
        restored = c.put("/v1/streams/moved/state", content=snapshot.content, headers=octet)
        assert restored.status_code == 201, restored.text
        assert restored.json()["frames"] == 3 and restored.json()["memory_frames"] == min(3, CFG.memory_frames)
    assert answer(send(e, "moved", 3)) == expected[3]
    assert answer(send(d, "moved", 3)) == expected[3]  # the snapshot left the source as it was
    with e.client() as c:  # back again: the older state replaces the newer one (200: the stream exists)
        assert c.put("/v1/streams/moved/state", content=snapshot.content, headers=octet).status_code == 200
    assert answer(send(e, "moved", 3)) == expected[3]

    with d.client() as c:
        model = c.get("/v1/model").json()
        ours = StateCodec(ModelIdentity.of(model["name"], model["version"], CFG), CFG)
        record = ours.decode(snapshot.content)
        for other in (
            ModelIdentity.of("test-random-1", model["version"], CFG),
            ModelIdentity.of(model["name"], model["version"], DriveMambaConfig.variant("test", map_points=11)),
        ):
            refused = c.put("/v1/streams/other/state", content=StateCodec(other, CFG).encode(record), headers=octet)
            assert refused.status_code == 409 and refused.json()["error"]["code"] == "model_mismatch", refused.text
        refused = c.put("/v1/streams/other/state", content=b"\x00" * 100, headers=octet)
        assert refused.status_code == 422 and refused.json()["error"]["code"] == "invalid_state", refused.text
        wrong = c.put("/v1/streams/other/state", content=snapshot.content, headers={"Content-Type": "text/plain"})
        assert wrong.status_code == 415
        assert c.get("/v1/streams/other").status_code == 404  # nothing was registered
