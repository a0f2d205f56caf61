"""Fixtures shared by test modules: a real server process on 127.0.0.1."""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running_server(folder: Path, flags: dict[str, str], grpc_port: int = 0) -> Iterator[tuple[str, subprocess.Popen]]:
    """``python -m drivemamba.server`` with ``flags`` on free ports, once it is ready: its URL and process."""
    port, grpc_port = free_port(), grpc_port or free_port()
    log_path = folder / "server.log"
    ports = ["--port", str(port), "--grpc-port", str(grpc_port)]
    command = [sys.executable, "-m", "drivemamba.server", *ports, *[x for kv in flags.items() for x in kv]]
    env = {k: v for k, v in os.environ.items() if not k.startswith("DRIVEMAMBA_")}
    with open(log_path, "w") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
    # with TLS (--tls-certfile), readiness is checked over https trusting that certificate
    ca = flags.get("--tls-certfile")
    base = f"{'https' if ca else 'http'}://127.0.0.1:{port}"
    verify = ssl.create_default_context(cafile=ca) if ca else True
    try:
        deadline = time.monotonic() + 300  # a niced server on a busy machine takes minutes to import and warm up
        while True:
            assert process.poll() is None, f"the server exited:\n{log_path.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"the server never got ready:\n{log_path.read_text()[-3000:]}"
            try:
                if httpx.get(f"{base}/readyz", timeout=2, verify=verify).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.3)
        yield base, process
    finally:
        process.terminate()
        try:
            code = process.wait(30)
        except subprocess.TimeoutExpired:
            process.kill()
            code = process.wait()
    # uvicorn re-raises the SIGTERM it handled, once the app has shut down
    assert code in (0, -15) and "Application shutdown complete" in log_path.read_text(), log_path.read_text()[-3000:]


@pytest.fixture(scope="session", name="free_port")
def free_port_fixture() -> Callable[[], int]:
    """A function giving a free TCP port on 127.0.0.1."""
    return free_port


@pytest.fixture(scope="session", name="running_server")
def running_server_fixture() -> Callable:
    """``running_server(folder, flags, grpc_port=0)``: a context manager serving on free ports."""
    return running_server


@pytest.fixture(scope="session")
def eval_drive_folder(tmp_path_factory) -> Path:
    """Four generated scenes (two synth_train, two synth_val) of 4 keyframes at the test variant's
    image size: the evaluation and replay tests share it."""
    from drivemamba.data.generate import GenerateOptions, generate

    out = tmp_path_factory.mktemp("eval-drive")
    generate(out, 4, GenerateOptions(seed=0, num_keyframes=4, width=160, height=64, val_every=2))
    return out


# --- a real redis-server --------------------------------------------------------------------------


def redis_server_binary() -> str:
    """``redis-server``'s path, installing Debian's package when it is missing and this is root."""
    found = shutil.which("redis-server")
    if found is None and hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("apt-get"):
        for command in (["apt-get", "update"], ["apt-get", "install", "-y", "--no-install-recommends", "redis-server"]):
            subprocess.run(command, capture_output=True, timeout=600, check=False)
        found = shutil.which("redis-server")
    if found is None:
        pytest.skip("no redis-server (and it could not be installed with apt-get install redis-server)")
    return found


class RedisServer:
    """``redis-server --port PORT --save "" --appendonly no`` in a folder; stop and start again (empty)."""

    def __init__(self, binary: str, folder: Path, port: int) -> None:
        self.binary, self.folder, self.port = binary, folder, port
        self.process: subprocess.Popen | None = None
        self.url = f"redis://127.0.0.1:{port}/0"

    def start(self) -> None:
        command = [self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"]
        with open(self.folder / "redis.log", "a") as log:
            self.process = subprocess.Popen([*command, "--dir", str(self.folder)], stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30
        while not self._answers():
            assert self.process.poll() is None, (self.folder / "redis.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "redis-server never answered"
            time.sleep(0.05)

    def _answers(self) -> bool:
        import redis

        try:
            return bool(redis.Redis(port=self.port, socket_timeout=1).ping())
        except redis.RedisError:
            return False

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(30)
        self.process = None

    def client(self):
        import redis

        return redis.Redis(port=self.port, socket_timeout=2)


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory, free_port):
    """A real redis-server on a free port for the module's tests (``RedisServer``)."""
    pytest.importorskip("redis", reason="the state store needs redis-py (pip install redis)")
    server = RedisServer(redis_server_binary(), tmp_path_factory.mktemp("redis"), free_port())
    server.start()
    try:
        yield server
    finally:
        server.stop()
