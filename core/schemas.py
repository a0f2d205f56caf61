"""The JSON the server reads and writes: pydantic models of DESIGN.md section 6.

Requests: a stream's rig (``RigRequest``, ``PUT /v1/streams/{id}``) and a frame's ``meta`` part
(``FrameMeta``). Answers: the per-frame result (``FrameResult``), a stream's description
(``StreamInfo``), the model (``ModelInfo``) and the one error shape,
``{"error": {"code", "message", "request_id"}}``.

Only shapes and plain value checks live here (finite numbers, matrix sizes, a proper rotation);
what depends on the model (the camera set, the image size) is checked by the data plane.

Request values are typed strictly: a number is a JSON number (an integer where a float is
wanted is fine), never a boolean or a numeric string, which pydantic's lax mode would read as
1.0 or 25.0 and run as a real frame; a command is one of ``COMMANDS`` or its index.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field

from drivemamba.core.vocabulary import COMMANDS

ROTATION_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1| at most; rigs are often stored to 4-6 digits
MAX_MAGNITUDE = 1e7  # metres, pixels, CAN bus values: far beyond any real one, and safe in float32


def _kind(value: object) -> str:
    """How an error names a value of the wrong type, in JSON's words."""
    if isinstance(value, (bool, np.bool_)):
        return f"a boolean ({str(bool(value)).lower()})"
    if isinstance(value, str):
        return f"a string ({value!r})"
    if value is None:
        return "null"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _number(value: object) -> object:
    """Refuse what lax mode would turn into a number: ``true`` (1.0), ``"25"`` (25.0)."""
    if not _is_number(value):
        raise ValueError(f"must be a number, not {_kind(value)}")
    return value


def _command(value: object) -> object:
    """One of ``COMMANDS`` or its index (an integer, not a boolean, a float or a numeric string)."""
    if isinstance(value, str) and value in COMMANDS:
        return value
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)) and 0 <= value < len(COMMANDS):
        return int(value)
    names = ", ".join(f"{i} = {name!r}" for i, name in enumerate(COMMANDS))
    given = repr(value) if _is_number(value) else _kind(value)
    raise ValueError(f"must be a command: {names} (the index or the name), not {given}")


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number")
    return value


def _bounded(value: float) -> float:
    if not abs(value) <= MAX_MAGNITUDE:
        raise ValueError(f"must be a finite number within +-{MAX_MAGNITUDE:g}")
    return value


Finite = Annotated[float, BeforeValidator(_number), AfterValidator(_finite)]  # timestamps: float64 seconds, any epoch
Bounded = Annotated[float, BeforeValidator(_number), AfterValidator(_bounded)]  # what the model sees, in float32
Command = Annotated[int | Literal["right", "left", "straight"], BeforeValidator(_command)]


def _matrix(rows: int, cols: int):
    def check(value: list[list[float]]) -> list[list[float]]:
        if len(value) != rows or any(len(row) != cols for row in value):
            raise ValueError(f"must be a {rows}x{cols} matrix (a list of {rows} rows of {cols} numbers)")
        return value

    return check


def _rigid_transform(value: list[list[float]]) -> list[list[float]]:
    """A 4x4 homogeneous transform: a proper rotation, a translation, last row 0 0 0 1."""
    m = np.asarray(value, dtype=np.float64)
    rotation = m[:3, :3]
    if np.abs(rotation.T @ rotation - np.eye(3)).max() > ROTATION_TOLERANCE:
        raise ValueError("the upper-left 3x3 block must be a rotation (orthonormal)")
    if abs(np.linalg.det(rotation) - 1.0) > ROTATION_TOLERANCE:
        raise ValueError("the upper-left 3x3 block must be a proper rotation (determinant +1, no reflection)")
    if np.abs(m[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise ValueError("the last row must be 0 0 0 1")
    return value


def _intrinsics(value: list[list[float]]) -> list[list[float]]:
    k = np.asarray(value, dtype=np.float64)
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError("the focal lengths K[0][0] and K[1][1] must be positive")
    if np.abs(k[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or abs(k[1, 0]) > 1e-6:
        raise ValueError("must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    return value


Transform = Annotated[list[list[Bounded]], AfterValidator(_matrix(4, 4)), AfterValidator(_rigid_transform)]
Intrinsics = Annotated[list[list[Bounded]], AfterValidator(_matrix(3, 3)), AfterValidator(_intrinsics)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --- requests ---------------------------------------------------------------------------------


class CameraCalibration(_Strict):
    intrinsics: Intrinsics = Field(description="K (3x3) for the image size the model takes")
    cam_to_ego: Transform = Field(description="camera-to-ego transform (4x4), OpenCV camera axes")


class RigRequest(_Strict):
    """A stream's camera rig; registering it again resets the stream."""

    cameras: dict[str, CameraCalibration] = Field(description="one entry per camera, named as the model names them")


class FrameMeta(_Strict):
    """The ``meta`` part of a frame."""

    timestamp: Finite = Field(description="seconds (float64), increasing within a stream")
    ego_to_global: Transform = Field(description="the ego pose in the world (4x4)")
    can_bus: list[Bounded] | None = Field(
        None, description="speed, velocity_x, velocity_y, accel_x, accel_y, yaw_rate, steering (default zeros)"
    )
    command: Command = Field(2, description="0 = turn right, 1 = turn left, 2 = go straight (or the names)")

    def command_index(self) -> int:
        if isinstance(self.command, str):
            return COMMANDS.index(self.command)
        if not 0 <= self.command < len(COMMANDS):
            raise ValueError(f"command must be 0..{len(COMMANDS) - 1}")
        return self.command


# --- answers ----------------------------------------------------------------------------------


class Forecast(BaseModel):
    mode: int = Field(description="the motion mode (its index in the model's output)")
    probability: float
    trajectory: list[list[float]] = Field(description="ego-frame x, y every 0.5 s")


class Detection(BaseModel):
    query: int = Field(description="the agent query that made it")
    label: str
    score: float
    class_scores: dict[str, float] | None = Field(
        None, description="the sigmoid score of every detection class (label is the best)"
    )
    center: list[float]
    size: list[float] = Field(description="w, l, h")
    yaw: float
    velocity: list[float]
    forecast: list[Forecast] = Field(description="motion modes, most probable first")


class MapElement(BaseModel):
    query: int = Field(description="the map instance query that made it")
    label: str
    score: float
    points: list[list[float]]


class Plan(BaseModel):
    command: str
    trajectory: list[list[float]] = Field(description="ego-frame x, y every step_s seconds")
    step_s: float


class Memory(BaseModel):
    frames: int = Field(description="earlier frames of this stream that the answer drew on")
    reset: bool = Field(description="true when this frame started from empty memory")
    reason: str | None = Field(None, description="why it reset: new, expired, time_gap or pose_jump")


class Timing(BaseModel):
    decode: float
    queue: float
    inference: float
    postprocess: float
    total: float


class ModelRef(BaseModel):
    name: str
    version: str
    runtime: str


class FrameResult(BaseModel):
    stream_id: str
    frame_index: int
    timestamp: float
    memory: Memory
    detections: list[Detection]
    map: list[MapElement]
    plan: Plan
    timing_ms: Timing
    batch_size: int = Field(description="frames of different streams that ran in the same model step")
    model: ModelRef


class StreamInfo(BaseModel):
    stream_id: str
    cameras: list[str]
    frames: int = Field(description="frames answered since the stream was registered")
    memory_frames: int = Field(description="frames in its memory now")
    last_timestamp: float | None
    idle_s: float
    expired: bool
    memory_bytes: int


class StreamList(BaseModel):
    streams: list[StreamInfo]
    max_streams: int


class ModelInfo(BaseModel):
    name: str
    version: str
    runtime: str
    batch_size: int | None
    cameras: list[str]
    image_width: int
    image_height: int
    detection_classes: list[str]
    map_classes: list[str]
    can_bus_dim: int
    commands: list[str]


class ErrorDetail(BaseModel):
    code: str
    message: str
    request_id: str | None = None


class ErrorBody(BaseModel):
    error: ErrorDetail


class Health(BaseModel):
    status: str
    detail: str | None = None
