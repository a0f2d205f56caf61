"""The server's settings: the engine's (``drivemamba.engine.settings``) and the transports',
read from ``DRIVEMAMBA_*`` variables.

Every field is also a ``drivemamba serve`` flag (``server/commands.py`` builds the flags from
the fields, so the two never drift apart): ``DRIVEMAMBA_MAX_STREAMS=64`` and
``--max-streams 64`` set the same thing, and a flag wins over the variable.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, model_validator

from drivemamba.engine.settings import EngineSettings


class ServerSettings(EngineSettings):
    # transport
    host: str = Field("127.0.0.1", description="address to listen on")
    port: int = Field(8000, ge=0, le=65535, description="TCP port of HTTP (REST and KServe v2)")
    grpc_port: int = Field(8001, ge=0, le=65535, description="TCP port of KServe v2 over gRPC (0: no gRPC)")
    token: str | None = Field(None, description="bearer token required on every endpoint but the health ones")
    tls_certfile: str | None = Field(None, description="PEM certificate (chain): HTTPS and gRPC over TLS")
    tls_keyfile: str | None = Field(None, description="PEM private key of --tls-certfile")
    max_body_mb: float = Field(32.0, gt=0, description="largest request body accepted, MiB (413 beyond)")
    log_level: str = Field("info", description="log level of the server's JSON-line logs")
    graceful_shutdown_s: float = Field(10.0, ge=0, description="seconds to finish in-flight requests on shutdown")

    @model_validator(mode="after")
    def _tls_pair(self) -> ServerSettings:
        if bool(self.tls_certfile) != bool(self.tls_keyfile):
            raise ValueError("TLS needs both --tls-certfile and --tls-keyfile")
        for path in (self.tls_certfile, self.tls_keyfile):
            if path and not Path(path).is_file():
                raise ValueError(f"no such file: {path}")
        return self

    @property
    def tls(self) -> bool:
        return bool(self.tls_certfile)

    @property
    def max_body_bytes(self) -> int:
        return int(self.max_body_mb * 1024 * 1024)
