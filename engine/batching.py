"""Dynamic batching: frames of different streams run through the runtime together.

One worker thread owns the runtime (inference never runs on the event loop). ``submit`` queues
one stream's frame and memory (batch 1) and waits for its outputs and new memory. The worker
takes the first waiting frame, then gathers more until it has ``max_batch`` or
``max_queue_delay`` has passed since the first one arrived (it does not wait when no other
frame is on its way: ``incoming`` counts the frames in the data plane), stacks them along the batch axis,
runs one ``step`` and splits the answers. A batch holds at most one frame per stream (the
stream table's lock already ensures one frame in flight per stream; a second one would wait
for the next batch). A graph with a fixed batch size (ONNX exports, usually 1) caps the batch
at that size and is padded with copies of the first frame when fewer are waiting.

A full queue (``max_queue`` frames) refuses new frames with 503.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from drivemamba.engine import errors
from drivemamba.engine.metrics import Metrics
from drivemamba.export.runtime import Runtime

Arrays = dict[str, np.ndarray]
log = logging.getLogger("drivemamba.server")


@dataclass
class StepResult:
    outputs: Arrays  # one stream's outputs, batch axis dropped
    state: Arrays  # its new memory, batch 1
    queue_s: float  # from submit to the start of its batch
    inference_s: float  # the batch's step
    batch_size: int  # real frames in the batch


@dataclass
class _Job:
    key: str
    frame: Arrays
    state: Arrays
    submitted: float
    future: Future


_STOP = object()


class Batcher:
    def __init__(
        self,
        runtime: Runtime,
        max_batch: int,
        max_queue_delay_s: float,
        max_queue: int,
        metrics: Metrics,
        incoming: Callable[[], int] = lambda: 0,
    ) -> None:
        fixed = runtime.info.batch_size
        self.runtime = runtime
        self.graph_batch = fixed
        self.max_batch = min(max_batch, fixed) if fixed else max_batch
        self.max_delay_s = max_queue_delay_s
        self.max_queue = max_queue
        self.metrics = metrics
        self.incoming = incoming  # frames decoding, waiting for their stream, queued or running
        self._queue: queue.Queue = queue.Queue()
        self._carry: list[_Job] = []  # frames of a stream already in the batch being gathered
        self._thread = threading.Thread(target=self._run, name="drivemamba-inference", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        """Finish the frames already queued, then end the worker."""
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join(timeout_s)

    @property
    def depth(self) -> int:
        return self._queue.qsize() + len(self._carry)

    async def submit(self, key: str, frame: Arrays, state: Arrays) -> StepResult:
        """Run one stream's frame (arrays with batch 1) in the next batch that has room."""
        if self.depth >= self.max_queue:
            raise errors.unavailable(f"{self.depth} frames are waiting already", code="queue_full", retry_after_s=1)
        job = _Job(key, frame, state, time.perf_counter(), Future())
        self._queue.put(job)
        self.metrics.queue_depth.set(self.depth)
        return await asyncio.wrap_future(job.future)

    # --- the worker thread ------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            batch = self._gather()
            if batch is None:
                return
            self._step(batch)

    def _gather(self) -> list[_Job] | None:
        first = self._carry.pop(0) if self._carry else self._queue.get()
        if first is _STOP:
            self._drain_after_stop()
            return None
        batch, keys = [first], {first.key}
        deadline = first.submitted + self.max_delay_s
        while len(batch) < self.max_batch:
            on_the_way = self.incoming() - len(batch) - self._queue.qsize() - len(self._carry)
            wait = max(0.0, deadline - time.perf_counter()) if on_the_way > 0 else 0.0
            try:
                job = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if job is _STOP:
                self._queue.put(_STOP)  # seen again once this batch is done
                break
            if job.key in keys:
                self._carry.append(job)
                continue
            batch.append(job)
            keys.add(job.key)
        return batch

    def _drain_after_stop(self) -> None:
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                return
            if job is not _STOP:
                self._step([job])

    def _step(self, batch: list[_Job]) -> None:
        started = time.perf_counter()
        self.metrics.queue_depth.set(self.depth)
        self.metrics.batch_size.observe(len(batch))
        rows = len(batch)
        padded = batch + [batch[0]] * ((self.graph_batch or rows) - rows)
        try:
            frame = {k: np.concatenate([j.frame[k] for j in padded]) for k in batch[0].frame}
            state = {k: np.concatenate([j.state[k] for j in padded]) for k in batch[0].state}
            outputs, new_state = self.runtime.step(frame, state)
        except Exception as error:  # the runtime failed: every frame of the batch fails, no memory changes
            log.exception("runtime step failed for a batch of %d", rows)
            for job in batch:
                job.future.set_exception(errors.ServerError(500, "runtime_error", f"the model failed: {error}"))
            return
        inference_s = time.perf_counter() - started
        for i, job in enumerate(batch):
            job.future.set_result(
                StepResult(
                    outputs={k: v[i] for k, v in outputs.items()},
                    state={k: v[i : i + 1].copy() for k, v in new_state.items()},
                    queue_s=started - job.submitted,
                    inference_s=inference_s,
                    batch_size=rows,
                )
            )
