"""Prometheus metrics of one server, in a registry of its own (so that apps built in one process,
as tests do, never collide), exposed at ``/metrics``.

- ``drivemamba_requests_total{method, route, status}``, ``drivemamba_request_seconds{route}`` and
  ``drivemamba_requests_in_flight``;
- ``drivemamba_stage_seconds{stage}``: decode, queue, inference, postprocess, total per frame;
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

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self, max_batch: int = 64) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("drivemamba_requests", "HTTP requests", ["method", "route", "status"], registry=r)
        self.in_flight = Gauge("drivemamba_requests_in_flight", "HTTP requests being answered", registry=r)
        self.request_seconds = Histogram(
            "drivemamba_request_seconds", "HTTP request latency", ["route"], buckets=LATENCY_BUCKETS, registry=r
        )
        self.stage_seconds = Histogram(
            "drivemamba_stage_seconds", "per-frame time by stage", ["stage"], buckets=LATENCY_BUCKETS, registry=r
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

    def render(self) -> bytes:
        return generate_latest(self.registry)
