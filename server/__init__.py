"""The inference server: REST and gRPC transports over one data plane, with per-vehicle temporal memory.

Layered as MLServer is: the transports here, over one data plane over the runtime, both in
``drivemamba.engine``.

| module | what it owns |
|---|---|
| ``app.py`` | the FastAPI app: lifespan, request context (IDs, body limit, token, metrics, logs), native REST |
| ``kserve.py``, ``kserve_grpc.py`` | the Open Inference Protocol (KServe v2) over REST and over gRPC |
| ``settings.py``, ``commands.py`` | ``ServerSettings`` (the engine's and the transports') and ``drivemamba serve`` |
| ``logs.py`` | JSON-line logs |
| ``viewer/`` | the live viewer page served at ``/`` (plain JavaScript, no CDN) |

``python -m drivemamba.server --variant test`` serves a random-weight test model.
"""
