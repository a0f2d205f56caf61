"""Prometheus metrics of one server, in a registry of its own (so that apps built in one process,
as tests do, never collide), exposed at ``/metrics``.

- ``drivemamba_requests_total{transport, method, route, status}``,
  ``drivemamba_request_seconds{transport, route}`` and ``drivemamba_requests_in_flight``: every
  request of every transport (``TRANSPORTS``: the native REST API, KServe v2 over REST, KServe v2
  over gRPC). Over HTTP ``method`` is the verb and ``status`` the HTTP status (499: the client
  hung up before its request was read); over gRPC ``route`` is the full method name
  (``/inference.GRPCInferenceService/ModelInfer``), ``method`` its kind (``unary``,
  ``server_stream``, ``client_stream``, ``bidi_stream``) and ``status`` the status code's name
  (``OK``, ``INVALID_ARGUMENT``, ...);
- ``drivemamba_stage_seconds{transport, stage}``: each frame's decode (images, or the
  protocol's tensors), queue, inference and postprocess (the answer's body);
- ``drivemamba_frame_seconds{transport}``: each frame's total, from its request's arrival to its
  answer (a histogram of its own: a sum of the stages is not one of them);
- ``drivemamba_streams`` (registered), ``drivemamba_stream_memory_bytes``,
  ``drivemamba_streams_expired_total``, ``drivemamba_stream_resets_total{reason}``;
- ``drivemamba_batch_size`` (frames per runtime step) and ``drivemamba_queue_depth``;
- the process's own (``process_resident_memory_bytes``, CPU seconds, open files).
"""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    disable_created_metrics,
    generate_latest,
)

disable_created_metrics()  # no *_created series beside every counter and histogram

# seconds; finer from 0.1 to 2 s, where a frame's latency lies on CPUs (a p50 between 0.25 and 0.5 s
# was a guess between two buckets)
LATENCY_BUCKETS = (
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075,
    0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.25, 1.5, 1.75, 2.0,
    2.5, 3.0, 4.0, 5.0, 10.0,
)  # fmt: skip
TRANSPORTS = ("rest", "kserve_rest", "grpc", "in_process")  # in_process: the evaluation's frames, no transport


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self, max_batch: int = 64) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "drivemamba_requests", "requests answered", ["transport", "method", "route", "status"], registry=r
        )
        self.in_flight = Gauge("drivemamba_requests_in_flight", "requests being answered", registry=r)
        self.request_seconds = Histogram(
            "drivemamba_request_seconds",
            "request latency",
            ["transport", "route"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.stage_seconds = Histogram(
            "drivemamba_stage_seconds",
            "per-frame time by stage",
            ["transport", "stage"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.frame_seconds = Histogram(
            "drivemamba_frame_seconds",
            "per-frame total, arrival to answer",
            ["transport"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.streams = Gauge("drivemamba_streams", "registered streams", registry=r)
        self.memory_bytes = Gauge("drivemamba_stream_memory_bytes", "memory held by the streams", registry=r)
        self.expired = Counter("drivemamba_streams_expired", "streams whose memory expired", registry=r)
        self.resets = Counter(
            "drivemamba_stream_resets", "frames that started from empty memory", ["reason"], registry=r
        )
        batch_buckets = sorted({1, 2, 4, 8, 16, 32, 64, max_batch})
        self.batch_size = Histogram(
            "drivemamba_batch_size", "frames per runtime step", buckets=batch_buckets, registry=r
        )
        self.queue_depth = Gauge("drivemamba_queue_depth", "frames waiting for the runtime", registry=r)
        ProcessCollector(registry=r)  # process_resident_memory_bytes, process_cpu_seconds_total, ...

    def observe_frame(self, transport: str, total: float, **stage_seconds: float) -> None:
        """One frame's stage times (decode, queue, inference, postprocess) and its total, in seconds."""
        for stage, seconds in stage_seconds.items():
            self.stage_seconds.labels(transport, stage).observe(seconds)
        self.frame_seconds.labels(transport).observe(total)

    def render(self) -> bytes:
        return generate_latest(self.registry)
