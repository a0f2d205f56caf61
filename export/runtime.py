"""The runtimes: one interface, ``step(frame, state) -> (outputs, state)``, two implementations.

- ``OnnxRuntime`` runs an exported file (``onnx_export``) in an onnxruntime session set up for
  CPU latency: all graph optimisations, a fixed number of intra-op threads, one inter-op
  thread, and spinning off by default (a server idles between frames, and spinning threads
  would steal the cores from the request handlers). A file with the dynamic batch axis (the
  export's default) runs any number of streams per step; an older or ``batch_size=n`` export
  runs exactly its n (``RuntimeInfo.batch_size``).
- ``TorchRuntime`` runs the PyTorch model in eager mode with the native scan, or compiled with
  torch.compile as an option.

The server and the clients use only this interface. Tensors cross it as numpy arrays keyed by
the contract's names (``drivemamba.core.contract``).
"""

from __future__ import annotations

import json
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.contract import check, frame_spec, names, output_spec, state_spec
from drivemamba.model.drivemamba import DriveMamba, example_frame

Arrays = dict[str, np.ndarray]


@dataclass
class RuntimeInfo:
    name: str  # the model's name
    version: str
    runtime: str  # "onnxruntime" or "torch"
    config: DriveMambaConfig
    batch_size: int | None  # fixed batch of the graph, None when any batch works (dynamic exports, torch)
    extra: dict = field(default_factory=dict)


class Runtime(ABC):
    """Runs the model one frame at a time for a batch of streams."""

    info: RuntimeInfo

    @property
    def config(self) -> DriveMambaConfig:
        return self.info.config

    def initial_state(self, batch_size: int) -> Arrays:
        """Empty memory for new streams."""
        cfg = self.config
        state = {s.name: np.zeros(s.concrete_shape(batch_size), dtype=s.dtype) for s in state_spec(cfg)}
        state["memory_pose"][:] = np.eye(4, dtype=np.float32)
        return state

    @abstractmethod
    def step(self, frame: Arrays, state: Arrays) -> tuple[Arrays, Arrays]:
        """One frame for each stream of the batch: the outputs and the next state."""

    def warmup(self, frames: int = 2) -> float:
        """Run a few example frames (first-call costs: allocation, kernels, compilation);
        returns the seconds taken by the last one."""
        batch = self.info.batch_size or 1
        state = self.initial_state(batch)
        seconds = 0.0
        for k in range(frames):
            frame = {n: t.numpy() for n, t in example_frame(self.config, batch, seed=k).items()}
            start = time.perf_counter()
            _, state = self.step(frame, state)
            seconds = time.perf_counter() - start
        return seconds


class OnnxRuntime(Runtime):
    """An exported DriveMamba step in an onnxruntime session."""

    def __init__(self, path: str | Path, threads: int | None = None, spinning: bool = False) -> None:
        import onnxruntime as ort

        from drivemamba.export.onnx_export import DYNAMIC, NEXT, read_metadata

        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        options.log_severity_level = 3  # errors only: its constant-folding notes are not for users
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        if read_metadata(path).get("drivemamba.scan") == "fused":  # the fused scan's kernel
            from drivemamba.export.fused_scan import onnxruntime_library

            options.register_custom_ops_library(onnxruntime_library(options.intra_op_num_threads))
        start = time.perf_counter()
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        load_seconds = time.perf_counter() - start
        meta = self.session.get_modelmeta().custom_metadata_map
        cfg = DriveMambaConfig.from_dict(json.loads(meta["drivemamba.config"]))
        batch = meta.get("drivemamba.batch_size", DYNAMIC)
        self.info = RuntimeInfo(
            name=meta.get("drivemamba.name", "drivemamba"),
            version=meta.get("drivemamba.version", "?"),
            runtime="onnxruntime",
            config=cfg,
            batch_size=None if batch == DYNAMIC else int(batch),
            extra={
                "path": str(path),
                "load_seconds": load_seconds,
                "threads": options.intra_op_num_threads,
                "scan": meta.get("drivemamba.scan", "plain"),
            },
        )
        self._frame_specs, self._state_specs = frame_spec(cfg), state_spec(cfg)
        self._dtypes = {s.name: np.dtype(s.dtype) for s in [*self._frame_specs, *self._state_specs]}
        self._inputs = [i.name for i in self.session.get_inputs()]
        self._outputs = [o.name for o in self.session.get_outputs()]
        self._state_names = names(self._state_specs)
        self._output_names = names(output_spec(cfg))
        self._next = NEXT

    def step(self, frame: Arrays, state: Arrays) -> tuple[Arrays, Arrays]:
        """One frame for each of the B streams (every array's first axis, B rows alike) -> the
        outputs and the next state, B rows each. ValueError for arrays off the contract, frame
        and state of different batches, or a B other than a fixed-batch graph's."""
        batch = check(frame, self._frame_specs, "frame")
        if check(state, self._state_specs, "state") != batch:
            raise ValueError("frame and state have different batch sizes")
        fixed = self.info.batch_size
        if fixed is not None and batch != fixed:
            raise ValueError(f"this graph was exported for batch {fixed}, got {batch} streams")
        feeds = {**frame, **state}
        # onnxruntime reads a C-contiguous array of the graph's dtype in place (no copy here then);
        # anything else is converted once: a strided view copied, float images (0..255) cast to uint8.
        values = self.session.run(
            self._outputs, {k: np.ascontiguousarray(feeds[k], dtype=self._dtypes[k]) for k in self._inputs}
        )
        results = dict(zip(self._outputs, values, strict=True))
        outputs = {k: results[k] for k in self._output_names}
        new_state = {k: results[self._next + k] for k in self._state_names}
        return outputs, new_state


class TorchRuntime(Runtime):
    """The PyTorch model, eager (native scan) or torch.compile-d."""

    def __init__(self, model: DriveMamba, name: str = "drivemamba", compile: bool = False) -> None:
        from drivemamba import __version__

        self.model = model.eval()
        self.forward = torch.compile(self.model, dynamic=False) if compile else self.model
        self.info = RuntimeInfo(
            name=name,
            version=__version__,
            runtime="torch.compile" if compile else "torch",
            config=model.cfg,
            batch_size=None,
            extra={"threads": torch.get_num_threads()},
        )
        self._frame_names = names(frame_spec(model.cfg))
        self._output_names = names(output_spec(model.cfg))

    def step(self, frame: Arrays, state: Arrays) -> tuple[Arrays, Arrays]:
        with torch.inference_mode():
            outputs, new_state = self.forward(
                {k: torch.from_numpy(np.asarray(frame[k])) for k in self._frame_names},
                {k: torch.from_numpy(np.asarray(v)) for k, v in state.items()},
            )
        return {k: outputs[k].numpy() for k in self._output_names}, {k: v.numpy() for k, v in new_state.items()}
