"""The Open Inference Protocol (KServe v2) over REST, beside the native API, on the same data plane.

So that Triton's clients (``tritonclient.http``) work unchanged: ``GET /v2``,
``/v2/health/live|ready``, ``/v2/models/{m}``, ``/v2/models/{m}/ready``,
``/v2/models/{m}/config`` (with ``sequence_batching``) and ``POST /v2/models/{m}/infer``, with
JSON tensors or the binary tensor extension (a JSON header of ``Inference-Header-Content-Length``
bytes, then the raw tensors), both ways. The model answers as ``drivemamba`` and under its own
name; its one version is ``1``. Errors are the protocol's ``{"error": "message"}``.

A request is one frame of one stream. Inputs: ``images`` UINT8 [1, cameras, 3, H, W],
``ego_to_global`` [1, 4, 4] and ``timestamp`` FP64 [1] (seconds; the server takes the time step,
as in the native API), optional ``can_bus`` [1, 7] and ``command`` INT64 [1], and the rig
``intrinsics`` [1, cameras, 3, 3] and ``cam_to_ego`` [1, cameras, 4, 4], needed when a sequence
starts (a later request may repeat the same rig; a different one needs a new start). Outputs:
the model's raw tensors with their batch axis of 1 (``boxes``, ``agent_logits``, ...).

Sequences, as Triton's sequence batcher does them: ``sequence_id`` names the stream
(``seq-<id>`` in the stream table), ``sequence_start`` (re)registers it from empty memory, and
``sequence_end`` removes it after answering; a request without a ``sequence_id`` runs alone from
empty memory. The answer's ``parameters`` say ``sequence_id``, ``reset``, ``reset_reason``,
``frame_index`` and ``memory_frames``.
"""

from __future__ import annotations

import json
import re
import uuid
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field, ValidationError

from drivemamba import __version__
from drivemamba.core.schemas import FrameMeta, RigRequest
from drivemamba.engine import errors
from drivemamba.engine.dataplane import DataPlane, FrameRun

MODEL_ALIAS = "drivemamba"
MODEL_VERSION = "1"
HEADER_LENGTH = "Inference-Header-Content-Length"
DATATYPES = {
    "BOOL": np.bool_,
    "UINT8": np.uint8,
    "INT32": np.int32,
    "INT64": np.int64,
    "FP32": np.float32,
    "FP64": np.float64,
}
NAMES_OF = {np.dtype(v): k for k, v in DATATYPES.items()}
SEQUENCE_ID = re.compile(r"^[A-Za-z0-9._:-]{1,120}$")


def model_inputs(plane: DataPlane) -> list[dict]:
    """The protocol's input descriptions: name, datatype, shape, whether it may be left out."""
    cfg = plane.runtime.config
    n, h, w = cfg.num_cameras, cfg.image_height, cfg.image_width
    return [
        {"name": "images", "datatype": "UINT8", "shape": [1, n, 3, h, w], "optional": False},
        {"name": "ego_to_global", "datatype": "FP64", "shape": [1, 4, 4], "optional": False},
        {"name": "timestamp", "datatype": "FP64", "shape": [1], "optional": False},
        {"name": "can_bus", "datatype": "FP32", "shape": [1, cfg.can_bus_dim], "optional": True},
        {"name": "command", "datatype": "INT64", "shape": [1], "optional": True},
        {"name": "intrinsics", "datatype": "FP32", "shape": [1, n, 3, 3], "optional": True},
        {"name": "cam_to_ego", "datatype": "FP32", "shape": [1, n, 4, 4], "optional": True},
    ]


def model_outputs(plane: DataPlane) -> list[dict]:
    from drivemamba.core.contract import output_spec

    return [
        {"name": s.name, "datatype": "FP32", "shape": list(s.concrete_shape(1))}
        for s in output_spec(plane.runtime.config)
    ]


def platform(plane: DataPlane) -> str:
    return "onnxruntime_onnx" if plane.runtime.info.runtime == "onnxruntime" else "pytorch_libtorch"


def check_model(plane: DataPlane, name: str, version: str | None = None) -> None:
    """503 until the model is ready, 404 for another model or version."""
    plane.require_ready()
    if name not in (MODEL_ALIAS, plane.runtime.info.name) or version not in (None, "", MODEL_VERSION):
        raise errors.not_found(f"no model {name!r}" + (f" version {version!r}" if version else ""))


def check_outputs(plane: DataPlane, names: list[str]) -> None:
    """400 for an output the model does not have (before anything runs)."""
    known = [t["name"] for t in model_outputs(plane)]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise errors.bad_request(f"unknown outputs {unknown}; the model has {known}")


def kserve_router(plane: DataPlane) -> APIRouter:
    router = APIRouter(prefix="/v2", tags=["kserve v2"])

    def model(name: str, version: str | None = None) -> None:
        check_model(plane, name, version)

    @router.get("")
    async def server_metadata() -> dict:
        return {"name": "drivemamba", "version": __version__, "extensions": ["binary_tensor_data", "sequence"]}

    @router.get("/health/live")
    async def live() -> dict:
        return {"live": True}

    @router.get("/health/ready")
    async def ready() -> JSONResponse:
        return JSONResponse({"ready": plane.ready}, status_code=200 if plane.ready else 503)

    @router.get("/models/{name}")
    @router.get("/models/{name}/versions/{version}")
    async def model_metadata(name: str, version: str | None = None) -> dict:
        model(name, version)
        info = plane.runtime.info
        inputs = [{k: v for k, v in i.items() if k != "optional"} for i in model_inputs(plane)]
        return {
            "name": name,
            "versions": [MODEL_VERSION],
            "platform": platform(plane),
            "inputs": inputs,
            "outputs": model_outputs(plane),
            "parameters": {"model_name": info.name, "model_version": info.version, "runtime": info.runtime},
        }

    @router.get("/models/{name}/ready")
    @router.get("/models/{name}/versions/{version}/ready")
    async def model_ready(name: str, version: str | None = None) -> dict:
        model(name, version)
        return {"name": name, "ready": True}

    @router.get("/models/{name}/config")
    @router.get("/models/{name}/versions/{version}/config")
    async def model_config(name: str, version: str | None = None) -> dict:
        model(name, version)
        s = plane.settings

        def tensor(t: dict) -> dict:
            return {"name": t["name"], "data_type": f"TYPE_{t['datatype']}", "dims": t["shape"]}

        return {
            "name": name,
            "platform": platform(plane),
            "backend": plane.runtime.info.runtime,
            "max_batch_size": 0,  # one stream per request; the server batches streams itself
            "input": [tensor(t) | {"optional": t["optional"]} for t in model_inputs(plane)],
            "output": [tensor(t) for t in model_outputs(plane)],
            "sequence_batching": {
                "max_sequence_idle_microseconds": int(s.idle_timeout_s * 1e6),
                "control_input": [],  # the start and end flags travel as request parameters
                "oldest": {
                    "max_candidate_sequences": s.max_streams,
                    "preferred_batch_size": [plane.batcher.max_batch],
                    "max_queue_delay_microseconds": int(s.max_queue_delay_ms * 1000),
                },
            },
        }

    @router.post("/models/{name}/infer")
    @router.post("/models/{name}/versions/{version}/infer")
    async def infer(request: Request, name: str, version: str | None = None) -> Response:
        model(name, version)
        header, tensors = _read_request(await request.body(), request.headers.get(HEADER_LENGTH))
        check_outputs(plane, [o.name for o in header.outputs or []])
        run, stream_id = await run_request(plane, tensors, header.parameters)
        return _answer(header, name, run, stream_id)

    return router


# --- requests -------------------------------------------------------------------------------------


class _Tensor(BaseModel):
    name: str
    datatype: str
    shape: list[Annotated[int, Field(ge=0, le=1 << 31)]]
    parameters: dict[str, Any] = {}
    data: Any = None


class _Output(BaseModel):
    name: str
    parameters: dict[str, Any] = {}


class InferRequest(BaseModel):
    """The JSON header of an inference request."""

    id: str | None = None
    parameters: dict[str, Any] = {}
    inputs: list[_Tensor]
    outputs: list[_Output] | None = None


def _read_request(body: bytes, header_length: str | None) -> tuple[InferRequest, dict[str, np.ndarray]]:
    """The JSON header and the input tensors, from JSON data or the binary extension."""
    try:
        size = int(header_length) if header_length is not None else len(body)
        if not 0 <= size <= len(body):
            raise ValueError(f"{HEADER_LENGTH} is {size}, the body {len(body)} bytes")
        header = InferRequest.model_validate_json(body[:size])
    except ValidationError as error:
        raise errors.bad_request(f"not an inference request: {errors.describe(error.errors())}") from None
    except ValueError as error:
        raise errors.bad_request(f"not an inference request: {error}") from None
    binary, offset, tensors = body[size:], 0, {}
    for entry in header.inputs:
        try:
            dtype = np.dtype(DATATYPES[entry.datatype])
            length = entry.parameters.get("binary_data_size")
            if length is not None:
                length = int(length)
                if not 0 <= length <= len(binary) - offset:
                    raise ValueError(f"binary_data_size {length} runs past the body")
                array = np.frombuffer(binary[offset : offset + length], dtype=dtype).reshape(entry.shape)
                offset += length
            else:
                array = np.asarray(entry.data, dtype=dtype).reshape(entry.shape)
        except (KeyError, TypeError, ValueError, OverflowError) as error:
            raise errors.bad_request(f"input {entry.name!r}: {type(error).__name__}: {error}") from None
        tensors[entry.name] = array
    return header, tensors


def _one(tensors: dict[str, np.ndarray], name: str, shape: tuple[int, ...]) -> np.ndarray | None:
    """Input ``name`` with its leading batch axis of 1 dropped, checked against ``shape``."""
    if name not in tensors:
        return None
    array = tensors[name]
    if array.shape[:1] == (1,) and array.shape[1:] == shape:
        array = array[0]
    if array.shape != shape:
        raise errors.bad_request(
            f"input {name!r} must have shape [1, {', '.join(map(str, shape))}], got {list(array.shape)}"
        )
    return array


def _sequence(parameters: dict) -> str | None:
    value = parameters.get("sequence_id")
    if value in (None, 0, ""):
        return None
    text = str(value)
    if not SEQUENCE_ID.match(text):
        raise errors.bad_request(f"sequence_id {value!r} is not a usable identifier")
    return f"seq-{text}"


async def run_request(plane: DataPlane, tensors: dict[str, np.ndarray], parameters: dict) -> tuple[FrameRun, str]:
    """One inference request of either transport: its input tensors and parameters, run on its stream."""
    cfg = plane.runtime.config
    n = cfg.num_cameras
    images = _one(tensors, "images", (n, 3, cfg.image_height, cfg.image_width))
    pose = _one(tensors, "ego_to_global", (4, 4))
    timestamp = _one(tensors, "timestamp", ())
    if images is None or pose is None or timestamp is None:
        raise errors.bad_request("the inputs images, ego_to_global and timestamp are required")
    if images.dtype != np.uint8:
        raise errors.bad_request("images must be UINT8")
    can_bus, command = _one(tensors, "can_bus", (cfg.can_bus_dim,)), _one(tensors, "command", ())
    intrinsics, cam_to_ego = _one(tensors, "intrinsics", (n, 3, 3)), _one(tensors, "cam_to_ego", (n, 4, 4))
    try:
        meta = FrameMeta(
            timestamp=float(timestamp),
            ego_to_global=pose.astype(np.float64).tolist(),
            can_bus=None if can_bus is None else can_bus.astype(np.float64).tolist(),
            command=2 if command is None else int(command),
        )
        rig = None
        if intrinsics is not None and cam_to_ego is not None:
            rig = RigRequest(
                cameras={
                    c: {"intrinsics": intrinsics[i].tolist(), "cam_to_ego": cam_to_ego[i].tolist()}
                    for i, c in enumerate(cfg.cameras)
                }
            )
        meta.command_index()  # its range too, before a sequence start resets anything
    except ValidationError as error:
        raise errors.invalid(errors.describe(error.errors())) from None
    except (ValueError, OverflowError) as error:  # a command that is no integer, or out of range
        raise errors.invalid(f"command: {error}") from None

    stream_id = _sequence(parameters)
    alone = stream_id is None
    if alone:
        stream_id = f"oneshot-{uuid.uuid4().hex}"
    start = alone or bool(parameters.get("sequence_start"))
    if start:
        if rig is None:
            raise errors.bad_request("the first request of a sequence needs the inputs intrinsics and cam_to_ego")
        await plane.register_stream(stream_id, rig)
    elif stream_id not in plane.streams:
        raise errors.bad_request(f"sequence {parameters.get('sequence_id')!r} has not started: send sequence_start")
    elif rig is not None:
        stream = plane.streams.get(stream_id)
        if not (
            np.allclose(stream.intrinsics, intrinsics, atol=1e-5)
            and np.allclose(stream.cam_to_ego, cam_to_ego, atol=1e-5)
        ):
            raise errors.bad_request("the rig of a sequence changes only with sequence_start")
    try:
        run = await plane.step_frame(stream_id, np.ascontiguousarray(images), meta)
    finally:
        if alone:
            plane.delete_stream(stream_id)
    if parameters.get("sequence_end") and not alone:
        plane.delete_stream(stream_id)
    plane.observe(queue=run.queue_s, inference=run.inference_s)
    return run, stream_id


# --- answers --------------------------------------------------------------------------------------


def answer_parameters(parameters: dict, run: FrameRun, stream_id: str) -> dict:
    """The parameters of an inference answer (REST and gRPC alike): the sequence and the memory."""
    return {
        "sequence_id": parameters.get("sequence_id", 0),
        "reset": run.reset_reason is not None,
        "reset_reason": run.reset_reason or "",
        "frame_index": run.frame_index,
        "memory_frames": run.memory_frames,
        "stream_id": stream_id,
    }


def _answer(header: InferRequest, name: str, run: FrameRun, stream_id: str) -> Response:
    parameters = header.parameters
    names = [o.name for o in header.outputs] if header.outputs else list(run.outputs)
    binary_default = bool(parameters.get("binary_data_output"))
    binary_of = {o.name: bool(o.parameters.get("binary_data", binary_default)) for o in header.outputs or []}
    outputs, blobs = [], []
    for output_name in names:
        array = np.ascontiguousarray(run.outputs[output_name][None])
        entry = {"name": output_name, "datatype": NAMES_OF[array.dtype], "shape": list(array.shape)}
        if binary_of.get(output_name, binary_default):
            blobs.append(array.tobytes())
            entry["parameters"] = {"binary_data_size": len(blobs[-1])}
        else:
            entry["data"] = array.ravel().tolist()
        outputs.append(entry)
    body = {
        "model_name": name,
        "model_version": MODEL_VERSION,
        "outputs": outputs,
        "parameters": answer_parameters(parameters, run, stream_id),
    }
    if header.id is not None:
        body["id"] = header.id
    if not blobs:
        return JSONResponse(body)
    text = json.dumps(body).encode()
    return Response(
        text + b"".join(blobs), media_type="application/octet-stream", headers={HEADER_LENGTH: str(len(text))}
    )
