"""The app in-process (Starlette's TestClient runs its lifespan): readiness while the model loads, a model
that fails to load, and the not-ready answers."""

from __future__ import annotations

import threading
import time

import torch
from fastapi.testclient import TestClient

from drivemamba.core.config import DriveMambaConfig
from drivemamba.engine.dataplane import DataPlane
from drivemamba.export.runtime import TorchRuntime
from drivemamba.model.drivemamba import DriveMamba
from drivemamba.server.app import create_app
from drivemamba.server.settings import ServerSettings


class SlowRuntime(TorchRuntime):
    """Warms up only once the test says so."""

    def __init__(self, release: threading.Event) -> None:
        torch.manual_seed(0)
        super().__init__(DriveMamba(DriveMambaConfig.variant("test")))
        self.release = release

    def warmup(self, frames: int = 2) -> float:
        assert self.release.wait(30)
        return 0.0


def test_readyz_says_503_until_the_model_has_loaded_and_warmed_up():
    release = threading.Event()
    settings = ServerSettings(warmup_frames=1, grpc_port=0)
    app = create_app(settings, plane=DataPlane(settings, runtime=SlowRuntime(release)))
    with TestClient(app) as client:
        assert client.get("/healthz").json() == {"status": "ok", "detail": None}
        loading = client.get("/readyz")
        assert loading.status_code == 503 and loading.json()["status"] == "loading"
        assert client.get("/v1/streams").json()["error"]["code"] == "not_ready"
        release.set()
        deadline = time.monotonic() + 30
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        model = client.get("/v1/model").json()
        assert (model["runtime"], model["image_width"], model["image_height"]) == ("torch", 160, 64)


def test_a_model_that_fails_to_load_is_reported_and_stops_the_server(tmp_path):
    stopped = threading.Event()
    settings = ServerSettings(onnx=str(tmp_path / "missing.onnx"), grpc_port=0)
    with TestClient(create_app(settings, on_fatal=stopped.set)) as client:
        assert stopped.wait(30)
        failed = client.get("/readyz")
        assert failed.status_code == 503 and failed.json()["status"] == "failed"
        assert "missing.onnx" in failed.json()["detail"]
        error = client.put("/v1/streams/a", json={"cameras": {}}).json()["error"]
        assert error["code"] == "not_ready" and "failed to load" in error["message"]
