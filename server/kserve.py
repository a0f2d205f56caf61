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

Datatypes: every protocol datatype with a numpy type is read (BOOL, UINT8..UINT64, INT8..INT64,
FP16, FP32, FP64); BYTES, BF16 and unknown names are refused with a 400 that names them.
``images`` must be UINT8, ``command`` an integer type, the other inputs any integer or float
type (never BOOL); JSON ``data`` must hold numbers of that kind (no booleans, no strings).

Sequences, as Triton's sequence batcher does them: ``sequence_id`` names the stream
(``kserve/<id>`` in the stream table: a name of its own namespace, which the native API, whose
stream IDs have no ``/``, cannot reach), ``sequence_start`` (re)registers it from empty memory,
and ``sequence_end`` removes it after answering; both are booleans and need a ``sequence_id``
(400 without, as Triton needs the correlation ID). A request without a ``sequence_id`` runs
alone from empty memory. The answer's ``parameters`` say ``sequence_id``, ``reset``,
``reset_reason``, ``frame_index``, ``memory_frames`` and ``stream_id``.
"""

from __future__ import annotations

import json
import re
import time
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
DATATYPES = {  # the protocol's datatypes that have a numpy type
    "BOOL": np.bool_,
    "UINT8": np.uint8,
    "UINT16": np.uint16,
    "UINT32": np.uint32,
    "UINT64": np.uint64,
    "INT8": np.int8,
    "INT16": np.int16,
    "INT32": np.int32,
    "INT64": np.int64,
    "FP16": np.float16,
    "FP32": np.float32,
    "FP64": np.float64,
}
UNSUPPORTED_DATATYPES = ("BYTES", "BF16")  # the protocol's too, but not numbers numpy holds
NAMES_OF = {np.dtype(v): k for k, v in DATATYPES.items()}
INTEGERS = tuple(name for name in DATATYPES if name.startswith(("INT", "UINT")))
NUMBERS = (*INTEGERS, "FP16", "FP32", "FP64")
SEQUENCE_ID = re.compile(r"^[A-Za-z0-9._:-]{1,120}$")
STREAM_PREFIX = "kserve/"  # the protocol's streams: a '/' no native stream ID can hold


class KServeError(BaseModel):
    """The Open Inference Protocol's error: a message."""

    error: str


KSERVE_ERRORS = {
    status: {"model": KServeError, "description": text}
    for status, text in (
        (400, "bad request: not an inference request, an unknown input, output or datatype, a sequence not started"),
        (401, "missing or wrong bearer token"),
        (404, "no such model or version"),
        (409, "frame out of order"),
        (413, "body too large"),
        (422, "invalid values (a pose that is no rotation, a command out of range, ...)"),
        (503, "not ready, or full"),
    )
}
EMPTY = {"content": {}}  # a health answer: the status says it all


def numpy_dtype(name: str, datatype: str) -> np.dtype:
    """The numpy type of a protocol datatype; 400 for BYTES, BF16 and names the protocol does not have."""
    if datatype in DATATYPES:
        return np.dtype(DATATYPES[datatype])
    if datatype in UNSUPPORTED_DATATYPES:
        message = (
            f"input {name!r}: datatype {datatype} is not supported; this model takes numbers: {', '.join(NUMBERS)}"
        )
    else:
        message = f"input {name!r}: unknown datatype {datatype!r}; the protocol's are {', '.join(DATATYPES)}, BYTES"
    raise errors.bad_request(message, code="unsupported_datatype")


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
    router = APIRouter(prefix="/v2", tags=["kserve v2"], responses=KSERVE_ERRORS)

    def model(name: str, version: str | None = None) -> None:
        check_model(plane, name, version)

    @router.get("")
    async def server_metadata() -> dict:
        return {"name": "drivemamba", "version": __version__, "extensions": ["binary_tensor_data", "sequence"]}

    @router.get("/health/live", response_class=Response, responses={200: {"description": "live", **EMPTY}})
    async def live() -> Response:
        """200, an empty body: the server answers."""
        return Response(status_code=200)

    @router.get(
        "/health/ready",
        response_class=Response,
        responses={200: {"description": "ready", **EMPTY}, 400: {"description": "not ready", **EMPTY}},
    )
    async def ready() -> Response:
        """200 once the model is loaded and warmed up, 400 before (or after it failed); an empty body."""
        return Response(status_code=200 if plane.ready else 400)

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

    ready_responses = {
        200: {"description": "ready", **EMPTY},
        400: {"description": "not ready", **EMPTY},
        404: {"description": "no such model or version", **EMPTY},
    }

    @router.get("/models/{name}/ready", response_class=Response, responses=ready_responses)
    @router.get("/models/{name}/versions/{version}/ready", response_class=Response, responses=ready_responses)
    async def model_ready(name: str, version: str | None = None) -> Response:
        """200 when the model is ready, 400 while it is not, 404 for another model; an empty body."""
        if not plane.ready:
            return Response(status_code=400)
        try:
            check_model(plane, name, version)
        except errors.ServerError as error:
            return Response(status_code=error.status)
        return Response(status_code=200)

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
        body = await request.body()
        t0 = time.perf_counter()
        header, tensors = _read_request(body, request.headers.get(HEADER_LENGTH))
        check_outputs(plane, [o.name for o in header.outputs or []])
        decode_s = time.perf_counter() - t0
        run, stream_id = await run_request(plane, tensors, header.parameters)
        t0 = time.perf_counter()
        answer = _answer(header, name, run, stream_id)
        observe(plane, "kserve_rest", request.state.started, decode_s, run, time.perf_counter() - t0)
        return answer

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
        dtype = numpy_dtype(entry.name, entry.datatype)
        try:
            length = entry.parameters.get("binary_data_size")
            if length is not None:
                if isinstance(length, bool) or not isinstance(length, int):
                    raise ValueError(f"binary_data_size must be an integer, not {length!r}")
                if not 0 <= length <= len(binary) - offset:
                    raise ValueError(f"binary_data_size {length} runs past the body")
                array = np.frombuffer(binary[offset : offset + length], dtype=dtype).reshape(entry.shape)
                offset += length
            else:
                array = _json_data(entry.name, entry.datatype, entry.data, dtype).reshape(entry.shape)
        except (TypeError, ValueError, OverflowError) as error:
            raise errors.bad_request(f"input {entry.name!r}: {type(error).__name__}: {error}") from None
        tensors[entry.name] = array
    return header, tensors


def _json_data(name: str, datatype: str, data: Any, dtype: np.dtype) -> np.ndarray:
    """JSON ``data`` as ``dtype``, refusing what numpy would coerce: booleans as numbers, strings, a
    float for an integer type, an integer out of the type's range."""
    if data is None:
        raise ValueError("no data (neither 'data' nor the binary_data_size parameter)")
    leaves = np.array(data, dtype=object)
    kinds = set(map(type, leaves.ravel().tolist())) if leaves.size else set()
    allowed = {bool} if dtype.kind == "b" else {int} if dtype.kind in "iu" else {int, float}
    if not kinds <= allowed:
        wanted = {"b": "booleans", "i": "integers", "u": "integers"}.get(dtype.kind, "numbers")
        given = ", ".join(
            sorted(
                {"bool": "booleans", "str": "strings", "float": "floats", "list": "ragged lists"}.get(
                    k.__name__, k.__name__
                )
                for k in kinds - allowed
            )
        )
        raise ValueError(f"{datatype} data must hold {wanted}, not {given}")
    if dtype.kind in "iu" and leaves.size:
        info, values = np.iinfo(dtype), leaves.ravel().tolist()
        if min(values) < info.min or max(values) > info.max:
            raise ValueError(f"{datatype} data must lie in {info.min}..{info.max}")
    return np.asarray(data, dtype=dtype)


def _one(
    tensors: dict[str, np.ndarray], name: str, shape: tuple[int, ...], datatypes: tuple[str, ...] = NUMBERS
) -> np.ndarray | None:
    """Input ``name`` with its leading batch axis of 1 dropped, checked against ``shape`` and ``datatypes``."""
    if name not in tensors:
        return None
    array = tensors[name]
    if NAMES_OF[array.dtype] not in datatypes:
        allowed = (
            datatypes[0] if len(datatypes) == 1 else "an integer type" if datatypes == INTEGERS else "a number type"
        )
        raise errors.bad_request(f"input {name!r} must be {allowed}, not {NAMES_OF[array.dtype]}")
    if array.shape[:1] == (1,) and array.shape[1:] == shape:
        array = array[0]
    if array.shape != shape:
        raise errors.bad_request(
            f"input {name!r} must have shape [1, {', '.join(map(str, shape))}], got {list(array.shape)}"
        )
    return array


def _flag(parameters: dict, name: str) -> bool:
    value = parameters.get(name, False)
    if not isinstance(value, bool):
        raise errors.bad_request(f"the parameter {name} must be true or false, not {value!r}")
    return value


def _sequence(parameters: dict) -> tuple[str | None, bool, bool]:
    """The stream of a request's ``sequence_id`` (None: no sequence), and its start and end flags."""
    value = parameters.get("sequence_id")
    start, end = _flag(parameters, "sequence_start"), _flag(parameters, "sequence_end")
    if isinstance(value, bool) or not isinstance(value, (int, str, type(None))):
        raise errors.bad_request(f"sequence_id must be an integer or a string, not {value!r}")
    if value in (None, 0, ""):
        if start or end:
            flags = " and ".join(name for name, given in (("sequence_start", start), ("sequence_end", end)) if given)
            raise errors.bad_request(f"{flags} needs a sequence_id (Triton's correlation ID) naming the sequence")
        return None, False, False
    text = str(value)
    if not SEQUENCE_ID.match(text):
        raise errors.bad_request(f"sequence_id {value!r} is not a usable identifier")
    return f"{STREAM_PREFIX}{text}", start, end


async def run_request(plane: DataPlane, tensors: dict[str, np.ndarray], parameters: dict) -> tuple[FrameRun, str]:
    """One inference request of either transport: its input tensors and parameters, run on its stream."""
    cfg = plane.runtime.config
    n = cfg.num_cameras
    images = _one(tensors, "images", (n, 3, cfg.image_height, cfg.image_width), ("UINT8",))
    pose = _one(tensors, "ego_to_global", (4, 4))
    timestamp = _one(tensors, "timestamp", ())
    if images is None or pose is None or timestamp is None:
        raise errors.bad_request("the inputs images, ego_to_global and timestamp are required")
    can_bus, command = _one(tensors, "can_bus", (cfg.can_bus_dim,)), _one(tensors, "command", (), INTEGERS)
    intrinsics, cam_to_ego = _one(tensors, "intrinsics", (n, 3, 3)), _one(tensors, "cam_to_ego", (n, 4, 4))
    try:
        meta = FrameMeta(
            timestamp=float(timestamp),
            ego_to_global=pose.astype(np.float64).tolist(),
            can_bus=None if can_bus is None else can_bus.astype(np.float64).tolist(),
            command=2 if command is None else int(command),  # its range too, before a sequence start resets anything
        )
    except ValidationError as error:
        raise errors.invalid(errors.describe(error.errors()), code="invalid_meta") from None
    rig = None
    if intrinsics is not None and cam_to_ego is not None:
        try:
            rig = RigRequest(
                cameras={
                    c: {"intrinsics": intrinsics[i].tolist(), "cam_to_ego": cam_to_ego[i].tolist()}
                    for i, c in enumerate(cfg.cameras)
                }
            )
        except ValidationError as error:
            raise errors.invalid(errors.describe(error.errors()), code="invalid_request") from None

    stream_id, start, end = _sequence(parameters)
    alone = stream_id is None
    if alone:
        stream_id = f"{STREAM_PREFIX}oneshot/{uuid.uuid4().hex}"
    if alone or start:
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
    if end:
        plane.delete_stream(stream_id)
    return run, stream_id


def observe(plane: DataPlane, transport: str, started: float, decode_s: float, run: FrameRun, answer_s: float) -> None:
    """A protocol frame's stages: decode (reading the tensors), queue, inference, postprocess (the answer)."""
    stages = {"decode": decode_s, "queue": run.queue_s, "inference": run.inference_s, "postprocess": answer_s}
    plane.metrics.observe_frame(transport, time.perf_counter() - started, **stages)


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
