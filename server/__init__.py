"""The inference server: REST and gRPC transports over one data plane, with per-vehicle temporal memory.

Layered as MLServer is (transports over one data plane over the runtime):

| module | what it owns |
|---|---|
| ``app.py`` | the FastAPI app: lifespan, request context (IDs, body limit, token, metrics, logs), native REST |
| ``kserve.py``, ``kserve_grpc.py`` | the Open Inference Protocol (KServe v2) over REST and over gRPC |
| ``dataplane.py`` | streams and frames, whichever transport asks |
| ``streams.py`` | the stream table: order, resets, expiry, bounds |
| ``batching.py`` | dynamic batching across streams in the inference thread |
| ``decode.py``, ``postprocess.py`` | images in; detections, forecasts, map and plan out |
| ``schemas.py``, ``errors.py`` | the JSON shapes and the errors |
| ``models.py`` | the model source (ONNX file, checkpoint, random variant, embedded default) -> a ``Runtime`` |
| ``settings.py``, ``commands.py`` | ``DRIVEMAMBA_*`` settings and ``drivemamba serve`` |
| ``metrics.py``, ``logs.py`` | Prometheus metrics and JSON-line logs |

``python -m drivemamba.server --variant test`` serves a random-weight test model.
"""
