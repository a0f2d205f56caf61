"""The engine: the stateful serving core that every transport and evaluation sits on.

| module | what it owns |
|---|---|
| ``dataplane.py`` | streams and frames, whichever transport (or the in-process evaluation) asks |
| ``streams.py`` | the stream table: order, resets, expiry, bounds; a cache of the state store if there is one |
| ``state_store.py`` | streams' state outside the process: its format (safetensors) and the Redis store |
| ``batching.py`` | dynamic batching across streams in the inference thread |
| ``decode.py``, ``postprocess.py`` | images in; detections, forecasts, map and plan out |
| ``models.py`` | the model source (ONNX file, checkpoint, random variant, embedded default) -> a ``Runtime`` |
| ``errors.py`` | the errors it raises (each maps to an HTTP status and a gRPC code) |
| ``metrics.py`` | its Prometheus metrics |
| ``viewer_cache.py`` | each stream's last frame and answer, for the viewer page (bounded; ``--no-viewer``) |
| ``settings.py`` | ``EngineSettings``: the ``DRIVEMAMBA_*`` settings of the model source, streams and batches |

The server (``drivemamba.server``), the offline evaluation and the closed loop
(``drivemamba.eval``) and the benchmarks all run frames through ``DataPlane`` or ``load_runtime``.
"""
