"""The data plane: what the server does, independent of the transport that asks for it.

The native REST app (``app.py``) and the Open Inference Protocol over REST and gRPC
(``kserve.py``, ``kserve_grpc.py``) call the same methods: register, inspect, list and delete
streams, and run a frame. ``infer`` takes encoded images (decode, validate, run, the result
JSON); ``infer_arrays`` takes decoded ones; ``step_frame`` is the stateful core that both end in:
under the stream's lock it admits the frame (order, resets), builds the model's frame (rig,
pose, float32 time step computed in float64), waits for the batcher and commits the new memory.
Every check happens before the commit, so a refused frame leaves the stream as it was.

``load`` (blocking, run in a thread by the app's lifespan) builds the runtime, warms it up and
starts the batcher; until it has finished the plane is not ready (503).

With ``settings.state_store`` the stream table keeps every stream in the store too
(``streams.py``, ``state_store.py``): ``step_frame`` resolves a stream held elsewhere, refreshes
it under the lock and saves the new memory with a compare-and-set before committing it.
``snapshot`` and ``restore`` send a stream's state as safetensors bytes (any server, store or
not). ``start_drain`` turns readiness off (SIGTERM); ``drain`` then waits for the frames in flight
and flushes every stream's state to the store, if there is one.

With ``settings.viewer`` on, every frame is also recorded in ``viewer`` (``viewer_cache.py``:
the last frame of each stream, for the live viewer page); the ``viewer_*`` methods read it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

import numpy as np

from drivemamba.core.frame import build_frame, stack_frames
from drivemamba.core.schemas import FrameMeta, ModelInfo, RigRequest, StreamInfo, StreamList
from drivemamba.core.vocabulary import CAN_BUS_FIELDS, COMMANDS
from drivemamba.engine import errors, postprocess
from drivemamba.engine.batching import Batcher
from drivemamba.engine.decode import decode_cameras
from drivemamba.engine.metrics import Metrics
from drivemamba.engine.models import describe_source, load_runtime
from drivemamba.engine.settings import EngineSettings
from drivemamba.engine.state_store import ModelIdentity, StateCodec, StateStore, open_store
from drivemamba.engine.streams import Stream, StreamTable
from drivemamba.engine.viewer_cache import ViewerCache, image_media_type
from drivemamba.export.runtime import Runtime

log = logging.getLogger("drivemamba.server")


@dataclass(frozen=True)
class FrameRun:
    """What one frame's model step gave a stream."""

    outputs: dict[str, np.ndarray]  # the model's outputs for this stream, no batch axis
    command: int
    frame_index: int
    memory_frames: int  # earlier frames the answer drew on
    reset_reason: str | None  # why it started from empty memory, if it did
    queue_s: float
    inference_s: float
    batch_size: int


@dataclass(frozen=True)
class Options:
    """Per-request choices of the answer."""

    score_threshold: float
    top_k: int


def check_camera_set(cameras, given, requirement: str, unknown_label: str) -> None:
    """422 unless ``given`` names exactly the model's ``cameras``."""
    missing = [c for c in cameras if c not in given]
    unknown = [name for name in given if name not in cameras]
    if missing or unknown:
        raise errors.invalid(
            f"{requirement} {list(cameras)}"
            + (f"; missing {missing}" if missing else "")
            + (f"; {unknown_label} {unknown}" if unknown else ""),
            code="camera_set",
        )


class DataPlane:
    def __init__(self, settings: EngineSettings, runtime: Runtime | None = None) -> None:
        """``runtime``: serve this one instead of the settings' model source (tests)."""
        self.settings = settings
        self.metrics = Metrics(settings.max_batch)
        self._given_runtime = runtime
        self.runtime: Runtime | None = None
        self.batcher: Batcher | None = None
        self.streams: StreamTable | None = None
        self.load_error: str | None = None
        self.incoming = 0  # frames between arrival and the end of their model step (the batcher reads it)
        self.warmup_s: float | None = None
        self.store: StateStore | None = None  # settings.state_store's, once loaded
        self.draining = False  # SIGTERM: readiness is off, the process is on its way out
        self.viewer: ViewerCache | None = None  # the live viewer's last frames (None: settings.viewer is off)

    # --- life cycle -------------------------------------------------------------------------

    def load(self) -> None:
        """Build (or take) the runtime, warm it up and start the batcher (blocking)."""
        s = self.settings
        log.info("loading %s", "the given runtime" if self._given_runtime else describe_source(s))
        runtime = self._given_runtime or load_runtime(s)
        self.warmup_s = runtime.warmup(s.warmup_frames) if s.warmup_frames else 0.0
        cfg = runtime.config
        self.streams = StreamTable(
            max_streams=s.max_streams,
            idle_timeout_s=s.idle_timeout_s,
            forget_after_s=s.forget_after_s,
            max_time_gap_s=s.max_time_gap_s,
            max_pose_jump_m=s.max_pose_jump_m,
            memory_frames=cfg.memory_frames,
            store=self._open_store(),
            codec=StateCodec(ModelIdentity.of(runtime.info.name, runtime.info.version, cfg), cfg),
        )
        self.streams.on_expire = lambda stream: self.metrics.expired.inc()
        self.viewer = ViewerCache(cfg.cameras) if s.viewer else None
        self.batcher = Batcher(
            runtime, s.max_batch, s.max_queue_delay_ms / 1000, s.max_queue, self.metrics, incoming=lambda: self.incoming
        )
        self.batcher.start()
        self.runtime = runtime
        info = runtime.info
        log.info(
            "ready: %s %s on %s, %d x %d, batch %s, warm-up frame %.0f ms",
            info.name,
            info.version,
            info.runtime,
            cfg.image_width,
            cfg.image_height,
            self.batcher.max_batch,
            self.warmup_s * 1000,
        )

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.stop()

    def _open_store(self) -> StateStore | None:
        s = self.settings
        if not s.state_store:
            return None
        store = open_store(s.state_store, ttl_s=s.forget_after_s, timeout_s=s.state_store_timeout_s)
        try:
            store.ping()
            log.info("streams are kept in the state store %s", store.where)
        except errors.ServerError as error:  # not fatal: its frames answer 503 until it is back
            log.warning("%s", error.message)
        self.store = store
        return store

    @property
    def ready(self) -> bool:
        return self.runtime is not None and not self.draining

    def require_ready(self) -> tuple[Runtime, StreamTable, Batcher]:
        if self.runtime is None or self.streams is None or self.batcher is None:
            raise errors.unavailable(self.load_error or "the model is still loading", code="not_ready", retry_after_s=5)
        return self.runtime, self.streams, self.batcher

    def model_info(self) -> ModelInfo:
        runtime, _, _ = self.require_ready()
        info, cfg = runtime.info, runtime.config
        return ModelInfo(
            name=info.name,
            version=info.version,
            runtime=info.runtime,
            batch_size=info.batch_size,
            cameras=list(cfg.cameras),
            image_width=cfg.image_width,
            image_height=cfg.image_height,
            detection_classes=list(cfg.detection_classes),
            map_classes=list(cfg.map_classes),
            can_bus_dim=cfg.can_bus_dim,
            commands=list(COMMANDS),
        )

    def sweep(self) -> None:
        if self.streams is not None:
            self.streams.sweep()
            self._update_stream_gauges()
            if self.viewer is not None:
                self.viewer.keep_only(self.streams.__contains__)

    # --- streams ----------------------------------------------------------------------------

    async def register_stream(self, stream_id: str, rig: RigRequest) -> tuple[StreamInfo, bool]:
        """Register a stream's rig, or reset the stream; returns its info and whether it is new."""
        runtime, table, _ = self.require_ready()
        cameras = runtime.config.cameras
        check_camera_set(cameras, rig.cameras, "the rig must calibrate exactly the cameras", "unknown")
        intrinsics = np.array([rig.cameras[c].intrinsics for c in cameras], dtype=np.float32)
        cam_to_ego = np.array([rig.cameras[c].cam_to_ego for c in cameras], dtype=np.float32)
        stream, created = await table.put(stream_id, intrinsics, cam_to_ego)
        self._update_stream_gauges()
        return self._info(stream), created

    def stream_info(self, stream_id: str) -> StreamInfo:
        _, table, _ = self.require_ready()
        return self._info(table.get(stream_id))

    def delete_stream(self, stream_id: str) -> None:
        _, table, _ = self.require_ready()
        table.delete(stream_id)
        self._update_stream_gauges()
        if self.viewer is not None:
            self.viewer.forget(stream_id)

    def list_streams(self) -> StreamList:
        _, table, _ = self.require_ready()
        return StreamList(streams=[self._info(s) for s in table.streams()], max_streams=table.max_streams)

    # --- the live viewer ----------------------------------------------------------------------

    def require_viewer(self) -> ViewerCache:
        self.require_ready()
        if self.viewer is None:
            raise errors.not_found("the viewer is off on this server (it runs with --no-viewer)")
        return self.viewer

    def viewer_streams(self) -> dict:
        """The viewer's streams table: each stream's info with its frames/s, last reset, latency
        and last frame, and what the page needs to draw (cameras, classes, default threshold)."""
        viewer = self.require_viewer()
        runtime, table, _ = self.require_ready()
        cfg = runtime.config
        return {
            "streams": [
                {**self._info(stream).model_dump(), **viewer.summary(stream.stream_id)} for stream in table.streams()
            ],
            "max_streams": table.max_streams,
            "model": {
                "name": runtime.info.name,
                "runtime": runtime.info.runtime,
                "cameras": list(cfg.cameras),
                "image_width": cfg.image_width,
                "image_height": cfg.image_height,
                "detection_classes": list(cfg.detection_classes),
                "map_classes": list(cfg.map_classes),
            },
            "score_threshold": self.settings.score_threshold,
        }

    def viewer_last(self, stream_id: str) -> tuple[bytes, int]:
        """The JSON of a stream's last frame (answer, rig, ego path) and its key."""
        viewer = self.require_viewer()
        _, table, _ = self.require_ready()
        table.get(stream_id)  # 404 for an unknown stream
        body = viewer.last_body(stream_id)
        if body is None:
            raise errors.not_found(f"stream {stream_id!r} has no frame yet")
        return body

    def viewer_image(self, stream_id: str, camera: str, key: int | None = None) -> tuple[bytes, str, int]:
        """A camera's image of a stream's last frame: bytes, media type, the frame's key. With
        ``key``, 404 unless the last frame is still that one (a newer one has replaced it)."""
        viewer = self.require_viewer()
        _, table, _ = self.require_ready()
        table.get(stream_id)
        found = viewer.image(stream_id, camera)
        if found is None:
            raise errors.not_found(f"stream {stream_id!r} keeps no image of camera {camera!r}")
        data, last_key = found
        if key is not None and key != last_key:
            raise errors.not_found(f"frame {key} of stream {stream_id!r} is gone: the last is {last_key}")
        return data, image_media_type(data), last_key

    def _info(self, stream: Stream) -> StreamInfo:
        assert self.runtime is not None and self.streams is not None
        return StreamInfo(
            stream_id=stream.stream_id,
            cameras=list(self.runtime.config.cameras),
            frames=stream.frames,
            memory_frames=stream.memory_frames,
            last_timestamp=stream.last_timestamp,
            idle_s=round(self.streams.idle_s(stream), 3),
            expired=stream.pending_reset == "expired",
            memory_bytes=stream.memory_bytes,
        )

    def _update_stream_gauges(self) -> None:
        if self.streams is not None:
            streams = self.streams.streams()
            self.metrics.streams.set(len(streams))
            self.metrics.memory_bytes.set(sum(s.memory_bytes for s in streams))

    # --- frames -----------------------------------------------------------------------------

    async def infer(
        self,
        stream_id: str,
        parts: dict[str, bytes],
        meta: FrameMeta,
        options: Options,
        started: float,
        transport: str = "in_process",
    ) -> dict:
        """Decode a frame's images and run it (``started``: ``time.perf_counter()`` at arrival;
        ``transport``: the metrics' label of who asked)."""
        runtime, table, _ = self.require_ready()
        if table.store is None:
            table.check_order(table.get(stream_id), meta.timestamp)  # 404, 409 before decoding (checked again later)
        else:
            await table.resolve(stream_id)  # 404 before decoding; the copy held here may be stale: no order check
        cfg = runtime.config
        check_camera_set(cfg.cameras, parts, "a frame needs one image part per camera", "unknown parts")
        t0 = time.perf_counter()
        self.incoming += 1
        try:
            images = await asyncio.to_thread(decode_cameras, parts, cfg.cameras, cfg.image_height, cfg.image_width)
        finally:
            self.incoming -= 1
        decode_s = time.perf_counter() - t0
        return await self.infer_arrays(stream_id, images, meta, options, started, decode_s, transport, parts)

    async def infer_arrays(
        self,
        stream_id: str,
        images: np.ndarray,
        meta: FrameMeta,
        options: Options,
        started: float,
        decode_s: float = 0.0,
        transport: str = "in_process",
        encoded: dict[str, bytes] | None = None,
    ) -> dict:
        """Run one frame of decoded images (uint8 [cameras, 3, H, W]) for a stream: the result JSON
        (``encoded``: the images as they arrived, which the viewer keeps)."""
        run = await self.step_frame(stream_id, images, meta)
        runtime = self.runtime
        assert runtime is not None
        t0 = time.perf_counter()
        body = postprocess.result_body(run.outputs, runtime.config, run.command, options.score_threshold, options.top_k)
        postprocess_s = time.perf_counter() - t0
        total_s = time.perf_counter() - started
        stages = {"decode": decode_s, "queue": run.queue_s, "inference": run.inference_s, "postprocess": postprocess_s}
        self.metrics.observe_frame(transport, total_s, **stages)
        info = runtime.info
        answer = {
            "stream_id": stream_id,
            "frame_index": run.frame_index,
            "timestamp": meta.timestamp,
            "memory": {"frames": run.memory_frames, "reset": run.reset_reason is not None, "reason": run.reset_reason},
            **body,
            "timing_ms": {
                "decode": round(decode_s * 1000, 3),
                "queue": round(run.queue_s * 1000, 3),
                "inference": round(run.inference_s * 1000, 3),
                "postprocess": round(postprocess_s * 1000, 3),
                "total": round(total_s * 1000, 3),
            },
            "batch_size": run.batch_size,
            "model": {"name": info.name, "version": info.version, "runtime": info.runtime},
        }
        if self.viewer is not None:
            self.viewer.record_answer(stream_id, run.frame_index, answer, encoded, total_s * 1000)
        return answer

    async def step_frame(self, stream_id: str, images: np.ndarray, meta: FrameMeta) -> FrameRun:
        """The stateful core: admit the frame, run it in the next batch, commit the new memory."""
        runtime, table, batcher = self.require_ready()
        cfg = runtime.config
        if images.shape != (cfg.num_cameras, 3, cfg.image_height, cfg.image_width) or images.dtype != np.uint8:
            expected = (cfg.num_cameras, 3, cfg.image_height, cfg.image_width)
            raise errors.invalid(f"images must be uint8 {expected}, got {images.dtype} {images.shape}", "image_size")
        pose = np.asarray(meta.ego_to_global, dtype=np.float64)
        can_bus = np.zeros(cfg.can_bus_dim, dtype=np.float32)
        if meta.can_bus is not None:
            if len(meta.can_bus) != cfg.can_bus_dim:
                message = f"can_bus must hold {cfg.can_bus_dim} numbers: {', '.join(CAN_BUS_FIELDS)}"
                raise errors.invalid(message, code="invalid_meta")
            can_bus[:] = meta.can_bus
        try:
            command = meta.command_index()
        except ValueError as error:
            raise errors.invalid(str(error), code="invalid_meta") from None

        stream = await table.resolve(stream_id)
        self.incoming += 1
        try:
            async with stream.lock:
                if table.get(stream_id) is not stream:  # deleted or replaced while this frame waited
                    raise errors.not_found(f"stream {stream_id!r} was deleted")
                await table.refresh(stream)
                admission = table.admit(stream, meta.timestamp, pose)
                one = build_frame(
                    images, stream.intrinsics, stream.cam_to_ego, pose, admission.time_delta, can_bus, command
                )
                frame = stack_frames([one])
                state = admission.state if admission.state is not None else runtime.initial_state(1)
                step = await batcher.submit(stream_id, frame, state)
                frame_index = await table.save(stream, admission, meta.timestamp, pose, step.state)
        finally:
            self.incoming -= 1
        if admission.reset_reason is not None:
            self.metrics.resets.labels(admission.reset_reason).inc()
        if self.viewer is not None:
            if len(self.viewer) >= table.max_streams:  # streams the table displaced since the last sweep
                self.viewer.keep_only(table.__contains__)
            latency_ms = (step.queue_s + step.inference_s) * 1000  # until the answer's own
            self.viewer.record_step(
                stream_id, frame_index, meta.timestamp, pose, stream.intrinsics, stream.cam_to_ego,
                admission.reset_reason, latency_ms,
            )  # fmt: skip
        return FrameRun(
            outputs=step.outputs,
            command=command,
            frame_index=frame_index,
            memory_frames=admission.memory_frames,
            reset_reason=admission.reset_reason,
            queue_s=step.queue_s,
            inference_s=step.inference_s,
            batch_size=step.batch_size,
        )

    # --- snapshots and the drain --------------------------------------------------------------

    async def snapshot(self, stream_id: str) -> bytes:
        """A stream's state (rig, memory, last timestamp and pose, counts) as safetensors bytes,
        taken between its frames (and, with a store, at its stored version)."""
        _, table, _ = self.require_ready()
        assert table.codec is not None
        stream = await table.resolve(stream_id)
        async with stream.lock:
            if table.get(stream_id) is not stream:
                raise errors.not_found(f"stream {stream_id!r} was deleted")
            await table.refresh(stream)
            return table.codec.encode(table.record(stream))

    async def restore(self, stream_id: str, data: bytes) -> tuple[StreamInfo, bool]:
        """Register a stream from a snapshot (replacing what it held; written to the store, if any):
        409 ``model_mismatch`` for another model's, 422 ``invalid_state`` for anything else."""
        _, table, _ = self.require_ready()
        assert table.codec is not None
        record = table.codec.decode(data)
        record.stream_id = stream_id
        stream, created = await table.install(stream_id, record)
        self._update_stream_gauges()
        return self._info(stream), created

    def start_drain(self) -> None:
        """Readiness off (SIGTERM): /readyz and the protocol's readiness say not ready; frames still run."""
        if not self.draining:
            self.draining = True
            log.info("draining: readiness is off")

    async def drain(self, timeout_s: float = 30.0) -> None:
        """Readiness off, wait for the frames in flight (``timeout_s`` at most), then flush every
        stream's state to the store (if any) and close it. The batcher still runs meanwhile."""
        self.start_drain()
        table = self.streams
        if table is None:
            return

        async def settled() -> None:
            for stream in list(table.streams()):
                async with stream.lock:
                    pass

        try:
            await asyncio.wait_for(settled(), timeout_s)
        except TimeoutError:
            log.warning("drain: frames still in flight after %.0f s", timeout_s)
        if self.store is None:
            log.info("drained: %d streams (no state store: they end with this process)", len(table))
            return
        try:
            counts = await table.flush()
            log.info("drained: %d streams flushed to the state store (%s)", len(table), counts)
        except errors.ServerError as error:
            log.error("drain: the streams' state could not be flushed: %s", error.message)
        finally:
            await self.store.close()
