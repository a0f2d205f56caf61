"""TLS: with a certificate and key the server speaks HTTPS and gRPC over TLS, and nothing else."""

from __future__ import annotations

import subprocess

import grpc
import httpx
import pytest
from tritonclient.grpc import service_pb2, service_pb2_grpc

from drivemamba.clients import DriveMambaClient
from drivemamba.server.settings import ServerSettings


@pytest.fixture(scope="module")
def certificate(tmp_path_factory) -> tuple[str, str]:
    """A self-signed certificate for 127.0.0.1 (openssl), and its key."""
    folder = tmp_path_factory.mktemp("tls")
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1",
         "-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )  # fmt: skip
    return str(cert), str(key)


def test_tls_needs_both_files_and_they_must_exist(certificate, tmp_path):
    cert, key = certificate
    assert ServerSettings(tls_certfile=cert, tls_keyfile=key).tls
    with pytest.raises(ValueError, match="both"):
        ServerSettings(tls_certfile=cert)
    with pytest.raises(ValueError, match="no such file"):
        ServerSettings(tls_certfile=cert, tls_keyfile=str(tmp_path / "missing.pem"))


def test_https_and_grpc_over_tls(certificate, running_server, free_port, tmp_path):
    cert, key = certificate
    grpc_port = free_port()
    flags = {"--variant": "test", "--threads": "1", "--warmup-frames": "0"}
    flags |= {"--tls-certfile": cert, "--tls-keyfile": key}
    with running_server(tmp_path, flags, grpc_port=grpc_port) as (base, _):
        assert base.startswith("https://")
        with DriveMambaClient(base, verify=cert) as client:
            assert client.model()["name"] == "test-random-0"
        with pytest.raises(httpx.ConnectError):  # a client that does not trust the certificate
            httpx.get(f"{base}/healthz", timeout=5)
        with pytest.raises(httpx.RemoteProtocolError):  # plain HTTP on the TLS port
            httpx.get(base.replace("https", "http") + "/healthz", timeout=5)
        with open(cert, "rb") as f:
            credentials = grpc.ssl_channel_credentials(root_certificates=f.read())
        with grpc.secure_channel(f"127.0.0.1:{grpc_port}", credentials) as channel:
            stub = service_pb2_grpc.GRPCInferenceServiceStub(channel)
            assert stub.ServerLive(service_pb2.ServerLiveRequest(), timeout=10).live
