"""The Open Inference Protocol over gRPC: ``inference.GRPCInferenceService``, on the same data plane.

The protocol's messages and service stubs are the ones that tritonclient ships
(``tritonclient.grpc.service_pb2``, ``model_config_pb2``), so Triton's gRPC client works
unchanged. Served: ServerLive, ServerReady, ModelReady, ServerMetadata, ModelMetadata,
ModelConfig (with ``sequence_batching``), ModelInfer and ModelStreamInfer (a bidirectional
stream answered in order, one response per request, an error as the response's
``error_message``). Tensors arrive as ``raw_input_contents`` or typed ``contents`` and leave as
``raw_output_contents``; the request, the sequence parameters and the answer's parameters are
those of the REST side (``kserve.py``: ``run_request``). With a bearer token set, every call
but ServerLive and ServerReady needs ``authorization: Bearer <token>`` metadata.

Beside it, the standard health service (``grpc.health.v1.Health``, from grpcio-health-checking
when it is installed; open, as ServerReady is): the server (``""``) and
``inference.GRPCInferenceService`` say NOT_SERVING until the model is loaded and warmed up,
SERVING then, and NOT_SERVING again from the start of shutdown.

``start_grpc(plane, settings)`` starts a ``grpc.aio`` server on the app's event loop and returns
a ``GrpcTransport``, whose ``stop(grace)`` shuts it down.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import secrets
import time
from collections.abc import AsyncIterator

import grpc
import numpy as np
from tritonclient.grpc import model_config_pb2, service_pb2, service_pb2_grpc

from drivemamba import __version__
from drivemamba.engine import errors
from drivemamba.engine.dataplane import DataPlane
from drivemamba.engine.metrics import Metrics
from drivemamba.server.kserve import (
    MODEL_VERSION,
    NAMES_OF,
    answer_parameters,
    check_model,
    check_outputs,
    model_inputs,
    model_outputs,
    numpy_dtype,
    observe,
    platform,
    run_request,
)
from drivemamba.server.settings import ServerSettings

log = logging.getLogger("drivemamba.server")
SERVICE = "inference.GRPCInferenceService"

STATUS = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    404: grpc.StatusCode.NOT_FOUND,
    409: grpc.StatusCode.FAILED_PRECONDITION,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    415: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    429: grpc.StatusCode.RESOURCE_EXHAUSTED,
    503: grpc.StatusCode.UNAVAILABLE,
}
CONTENTS = {  # the InferTensorContents field of each datatype (FP16 travels as raw_input_contents only)
    "BOOL": "bool_contents",
    "UINT8": "uint_contents",
    "UINT16": "uint_contents",
    "UINT32": "uint_contents",
    "UINT64": "uint64_contents",
    "INT8": "int_contents",
    "INT16": "int_contents",
    "INT32": "int_contents",
    "INT64": "int64_contents",
    "FP32": "fp32_contents",
    "FP64": "fp64_contents",
}


def _parameters(parameters) -> dict:
    chosen = {key: value.WhichOneof("parameter_choice") for key, value in parameters.items()}
    return {key: getattr(parameters[key], field) for key, field in chosen.items() if field is not None}


def _parameter(value) -> service_pb2.InferParameter:
    if isinstance(value, bool):
        return service_pb2.InferParameter(bool_param=value)
    if isinstance(value, int):
        return service_pb2.InferParameter(int64_param=value)
    return service_pb2.InferParameter(string_param=str(value))


def _tensors(request: service_pb2.ModelInferRequest) -> dict[str, np.ndarray]:
    tensors = {}
    for index, tensor in enumerate(request.inputs):
        dtype = numpy_dtype(tensor.name, tensor.datatype)
        if not request.raw_input_contents and tensor.datatype not in CONTENTS:
            raise errors.bad_request(f"input {tensor.name!r}: {tensor.datatype} travels in raw_input_contents only")
        try:
            shape = list(tensor.shape)
            if request.raw_input_contents:
                array = np.frombuffer(request.raw_input_contents[index], dtype=dtype).reshape(shape)
            else:
                array = np.asarray(getattr(tensor.contents, CONTENTS[tensor.datatype]), dtype=dtype).reshape(shape)
        except (IndexError, ValueError, OverflowError) as error:
            raise errors.bad_request(f"input {tensor.name!r}: {type(error).__name__}: {error}") from None
        tensors[tensor.name] = array
    return tensors


class InferenceService(service_pb2_grpc.GRPCInferenceServiceServicer):
    def __init__(self, plane: DataPlane, token: str | None) -> None:
        self.plane = plane
        self.token = token

    async def _guard(self, context: grpc.aio.ServicerContext, name: str | None = None, version: str = "") -> None:
        """Abort the call unless its token is right and (given ``name``) the model is there and ready."""
        try:
            if self.token:
                given = dict(context.invocation_metadata()).get("authorization", "")
                scheme, _, value = given.partition(" ")
                expected = self.token.encode()
                if scheme.lower() != "bearer" or not secrets.compare_digest(value.strip().encode(), expected):
                    raise errors.ServerError(401, "unauthorized", "a bearer token is required")
            if name is not None:
                check_model(self.plane, name, version)
        except errors.ServerError as error:
            await context.abort(STATUS.get(error.status, grpc.StatusCode.INTERNAL), error.message)

    async def ServerLive(self, request, context):
        return service_pb2.ServerLiveResponse(live=True)

    async def ServerReady(self, request, context):
        return service_pb2.ServerReadyResponse(ready=self.plane.ready)

    async def ModelReady(self, request, context):
        await self._guard(context)
        try:
            check_model(self.plane, request.name, request.version)
        except errors.ServerError:
            return service_pb2.ModelReadyResponse(ready=False)
        return service_pb2.ModelReadyResponse(ready=True)

    async def ServerMetadata(self, request, context):
        await self._guard(context)
        return service_pb2.ServerMetadataResponse(
            name="drivemamba", version=__version__, extensions=["binary_tensor_data", "sequence"]
        )

    async def ModelMetadata(self, request, context):
        await self._guard(context, request.name, request.version)

        def metadata(t: dict) -> service_pb2.ModelMetadataResponse.TensorMetadata:
            return service_pb2.ModelMetadataResponse.TensorMetadata(
                name=t["name"], datatype=t["datatype"], shape=t["shape"]
            )

        return service_pb2.ModelMetadataResponse(
            name=request.name,
            versions=[MODEL_VERSION],
            platform=platform(self.plane),
            inputs=[metadata(t) for t in model_inputs(self.plane)],
            outputs=[metadata(t) for t in model_outputs(self.plane)],
        )

    async def ModelConfig(self, request, context):
        await self._guard(context, request.name, request.version)
        s, mc = self.plane.settings, model_config_pb2
        data_type = lambda t: mc.DataType.Value(f"TYPE_{t['datatype']}")  # noqa: E731
        config = mc.ModelConfig(
            name=request.name,
            platform=platform(self.plane),
            backend=self.plane.runtime.info.runtime,
            max_batch_size=0,
            input=[
                mc.ModelInput(name=t["name"], data_type=data_type(t), dims=t["shape"], optional=t["optional"])
                for t in model_inputs(self.plane)
            ],
            output=[
                mc.ModelOutput(name=t["name"], data_type=data_type(t), dims=t["shape"])
                for t in model_outputs(self.plane)
            ],
            sequence_batching=mc.ModelSequenceBatching(
                max_sequence_idle_microseconds=int(s.idle_timeout_s * 1e6),
                oldest=mc.ModelSequenceBatching.StrategyOldest(
                    max_candidate_sequences=s.max_streams,
                    preferred_batch_size=[self.plane.batcher.max_batch],
                    max_queue_delay_microseconds=int(s.max_queue_delay_ms * 1000),
                ),
            ),
        )
        return service_pb2.ModelConfigResponse(config=config)

    async def _infer(self, request: service_pb2.ModelInferRequest) -> service_pb2.ModelInferResponse:
        started = time.perf_counter()
        check_model(self.plane, request.model_name, request.model_version)
        parameters = _parameters(request.parameters)
        check_outputs(self.plane, [o.name for o in request.outputs])
        tensors = _tensors(request)
        decode_s = time.perf_counter() - started
        run, stream_id = await run_request(self.plane, tensors, parameters)
        t0 = time.perf_counter()
        names = [o.name for o in request.outputs] or list(run.outputs)
        response = service_pb2.ModelInferResponse(model_name=request.model_name, model_version=MODEL_VERSION)
        response.id = request.id
        for name in names:
            array = np.ascontiguousarray(run.outputs[name][None])
            response.outputs.add(name=name, datatype=NAMES_OF[array.dtype], shape=list(array.shape))
            response.raw_output_contents.append(array.tobytes())
        for key, value in answer_parameters(parameters, run, stream_id).items():
            response.parameters[key].CopyFrom(_parameter(value))
        observe(self.plane, "grpc", started, decode_s, run, time.perf_counter() - t0)
        return response

    async def ModelInfer(self, request, context):
        await self._guard(context)
        try:
            return await self._infer(request)
        except errors.ServerError as error:
            await context.abort(STATUS.get(error.status, grpc.StatusCode.INTERNAL), error.message)

    async def ModelStreamInfer(self, request_iterator, context) -> AsyncIterator[service_pb2.ModelStreamInferResponse]:
        await self._guard(context)
        async for request in request_iterator:
            try:
                yield service_pb2.ModelStreamInferResponse(infer_response=await self._infer(request))
            except errors.ServerError as error:
                yield service_pb2.ModelStreamInferResponse(error_message=error.message)


RPC_KINDS = {  # a handler's attribute: (the metric's method label, the handler's factory)
    "unary_unary": ("unary", grpc.unary_unary_rpc_method_handler),
    "unary_stream": ("server_stream", grpc.unary_stream_rpc_method_handler),
    "stream_unary": ("client_stream", grpc.stream_unary_rpc_method_handler),
    "stream_stream": ("bidi_stream", grpc.stream_stream_rpc_method_handler),
}


def _code_name(context: grpc.aio.ServicerContext, error: BaseException | None) -> str:
    """The status an RPC ended with: the code it set (or aborted with), else OK, CANCELLED or UNKNOWN."""
    code = context.code()
    if isinstance(code, grpc.StatusCode):
        return code.name
    if isinstance(code, int):
        return next((c.name for c in grpc.StatusCode if c.value[0] == code), str(code))
    if error is None:
        return "OK"
    return "CANCELLED" if isinstance(error, asyncio.CancelledError) else "UNKNOWN"


class MetricsInterceptor(grpc.aio.ServerInterceptor):
    """Counts and times every RPC, as ``RequestContext`` does every HTTP request (``engine/metrics.py``)."""

    def __init__(self, metrics: Metrics) -> None:
        self.metrics = metrics

    def _done(self, route: str, kind: str, started: float, context, error: BaseException | None) -> None:
        self.metrics.in_flight.dec()
        self.metrics.requests.labels("grpc", kind, route, _code_name(context, error)).inc()
        self.metrics.request_seconds.labels("grpc", route).observe(time.perf_counter() - started)

    async def intercept_service(self, continuation, handler_call_details):
        handler = await continuation(handler_call_details)
        if handler is None:
            return None
        route = handler_call_details.method
        attribute = next(a for a in RPC_KINDS if getattr(handler, a) is not None)
        kind, factory = RPC_KINDS[attribute]
        behaviour = getattr(handler, attribute)

        if inspect.isasyncgenfunction(behaviour):

            async def wrapped(request, context):
                started, error = time.perf_counter(), None
                self.metrics.in_flight.inc()
                try:
                    async for response in behaviour(request, context):
                        yield response
                except BaseException as caught:
                    error = caught
                    raise
                finally:
                    self._done(route, kind, started, context, error)

        else:

            async def wrapped(request, context):
                started, error = time.perf_counter(), None
                self.metrics.in_flight.inc()
                try:
                    return await behaviour(request, context)
                except BaseException as caught:
                    error = caught
                    raise
                finally:
                    self._done(route, kind, started, context, error)

        return factory(
            wrapped, request_deserializer=handler.request_deserializer, response_serializer=handler.response_serializer
        )


class GrpcTransport:
    """The started gRPC server, and the health service that follows the plane's readiness."""

    def __init__(self, server: grpc.aio.Server, plane: DataPlane, health) -> None:
        self.server = server
        self.health = health
        self._tracking = asyncio.create_task(self._track(plane)) if health is not None else None

    async def _track(self, plane: DataPlane) -> None:
        from grpc_health.v1 import health_pb2

        while not plane.ready:
            await asyncio.sleep(0.1)
        for service in ("", SERVICE):
            await self.health.set(service, health_pb2.HealthCheckResponse.SERVING)

    async def stop(self, grace: float | None) -> None:
        if self._tracking is not None:
            self._tracking.cancel()
            await self.health.enter_graceful_shutdown()
        await self.server.stop(grace)


async def _health_service(server: grpc.aio.Server):
    """``grpc.health.v1.Health`` on ``server``, both services NOT_SERVING; None without grpcio-health-checking."""
    try:
        from grpc_health.v1 import health, health_pb2, health_pb2_grpc
    except ImportError:
        log.warning("no grpc.health.v1 service: grpcio-health-checking is not installed")
        return None
    servicer = health.aio.HealthServicer()
    for service in ("", SERVICE):
        await servicer.set(service, health_pb2.HealthCheckResponse.NOT_SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(servicer, server)
    return servicer


async def start_grpc(plane: DataPlane, settings: ServerSettings) -> GrpcTransport:
    """The gRPC server on ``settings.host:grpc_port``, started."""
    server = grpc.aio.server(
        interceptors=[MetricsInterceptor(plane.metrics)],
        options=[
            ("grpc.max_receive_message_length", settings.max_body_bytes),
            ("grpc.max_send_message_length", 64 * 1024 * 1024),
        ],
    )
    service_pb2_grpc.add_GRPCInferenceServiceServicer_to_server(InferenceService(plane, settings.token), server)
    health = await _health_service(server)
    address = f"{settings.host}:{settings.grpc_port}"
    if settings.tls:
        from pathlib import Path

        key, chain = Path(settings.tls_keyfile).read_bytes(), Path(settings.tls_certfile).read_bytes()
        port = server.add_secure_port(address, grpc.ssl_server_credentials([(key, chain)]))
    else:
        port = server.add_insecure_port(address)
    if port == 0:
        raise RuntimeError(f"cannot listen for gRPC on {address}")
    await server.start()
    return GrpcTransport(server, plane, health)
