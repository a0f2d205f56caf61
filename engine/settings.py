"""The engine's settings: one pydantic-settings class, read from ``DRIVEMAMBA_*`` variables.

Model source, at most one of: ``onnx`` (an exported file, on onnxruntime), ``checkpoint`` (a
run folder), ``variant`` (random weights from ``seed``, for tests and benchmarks); none of them:
the embedded default model (``engine/models.py``). All but ``onnx`` run on PyTorch unless
``runtime`` is ``onnx``. Streams live in this process unless ``state_store`` names a Redis that
servers share (``engine/state_store.py``); ``drain_s`` is how long a SIGTERM-ed server says it is
not ready before it stops. The transports add their own fields (``server/settings.py``).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class EngineSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DRIVEMAMBA_", extra="ignore")

    # model
    onnx: str | None = Field(None, description="an exported .onnx file to serve")
    checkpoint: str | None = Field(None, description="a run folder (model.safetensors + config.json) to serve")
    variant: str | None = Field(None, description="a model variant with random weights (tests, benchmarks)")
    seed: int = Field(0, description="seed of the random weights of --variant")
    runtime: Literal["onnx", "torch"] | None = Field(
        None,
        description="onnx or torch (default: onnx for --onnx, else torch; onnx with a checkpoint, a variant or "
        "the default model exports it once into the cache)",
    )
    threads: int | None = Field(None, ge=1, description="intra-op threads of the runtime (default: all cores)")
    warmup_frames: int = Field(2, ge=0, description="example frames run before /readyz says ready")

    # streams
    max_streams: int = Field(64, ge=1, description="registered streams at most (503 for a new one beyond)")
    idle_timeout_s: float = Field(60.0, gt=0, description="a stream idle this long loses its memory (reset: true)")
    forget_after_s: float = Field(3600.0, gt=0, description="an expired stream idle this long is removed (404)")
    max_time_gap_s: float = Field(2.0, gt=0, description="a larger gap between frames resets the memory")
    max_pose_jump_m: float = Field(50.0, gt=0, description="a larger jump of the ego between frames resets the memory")

    # the state store and draining
    state_store: str | None = Field(
        None,
        description="redis://HOST:PORT/DB: keep every stream's state in this Redis, shared by the servers that "
        "name it, so that any of them takes a stream's next frame (none: streams live in this process only)",
    )
    state_store_timeout_s: float = Field(2.0, gt=0, description="seconds a state store call may take (503 beyond)")
    drain_s: float = Field(
        0.0,
        ge=0,
        description="after SIGTERM, seconds the server answers readiness 503 (draining) while it still serves, "
        "before it stops taking connections, finishes the frames in flight and flushes the streams' state",
    )

    # batching
    max_batch: int = Field(4, ge=1, description="frames of different streams run together at most")
    max_queue_delay_ms: float = Field(2.0, ge=0, description="how long a batch waits for more frames")
    max_queue: int = Field(256, ge=1, description="frames waiting at most (503 beyond)")

    # answers
    score_threshold: float = Field(0.3, ge=0, le=1, description="default score threshold of detections and map")
    top_k: int = Field(100, ge=0, description="default number of detections and map elements at most")

    # the live viewer
    viewer: bool = Field(
        True,
        description="keep each stream's last frame (images as received, answer) for the live viewer page at / "
        "(--no-viewer: keep nothing, no page)",
    )

    @model_validator(mode="after")
    def _one_model_source(self) -> EngineSettings:
        given = [name for name in ("onnx", "checkpoint", "variant") if getattr(self, name)]
        if len(given) > 1:
            raise ValueError(f"give one model source, not {' and '.join(given)}")
        if self.onnx and self.runtime == "torch":
            raise ValueError("an .onnx file runs on the onnx runtime only")
        if self.state_store:
            from drivemamba.engine.state_store import check_url

            check_url(self.state_store)
        return self
