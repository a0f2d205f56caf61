"""Export of the whole per-frame step to ONNX: images and memory in, outputs and memory out.

The graph's inputs are the frame's tensors then the state's, in the order of
``drivemamba.core.contract``; its outputs are the model outputs then the next state, named
``next_<state name>``. Camera count and resolution are fixed per export; the batch (one row per
stream) is a symbolic axis, ``batch``, of every input and output, so one file runs any number
of streams per call (traced at batch 2: torch.export specialises sizes 0 and 1). An export
whose batch came out fixed anyway (a model path that reads the batch as a Python int) is
refused. ``batch_size=n`` still writes a graph fixed at n streams, for callers that want one.
Float64 timestamps stay outside: the graph takes ``time_delta`` in float32.

The selective scan goes into the graph in its plain-operations form (``ssm.selective_scan_chunked``:
exp, mul, add, slice, concat, einsum), so stock onnxruntime runs the file with nothing else
installed, and the graph does not grow with sequence length beyond a few levels of ~32 steps
(no Loop or Scan operator: onnxruntime pays per iteration of those). The exporter is
torch.export + onnxscript (``torch.onnx.export(dynamo=True)``); the TorchScript exporter
mistranslates the scan's shapes here (onnxruntime refuses its graph).

The model's config, class names, version, scan form and batch (``"dynamic"`` or the fixed
size) go into the file's metadata. Weights past ``EXTERNAL_DATA_BYTES`` (protobuf cannot
serialise a message of 2 GiB) go into a file beside the graph, ``<name>.onnx.data``
(``needs_external_data``), which onnxruntime finds by itself.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from drivemamba import __version__
from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.contract import frame_spec, names, output_spec, state_spec
from drivemamba.model.drivemamba import DriveMamba, example_frame

OPSET = 18
NEXT = "next_"
BATCH = "batch"  # the name of the graph's symbolic batch axis
DYNAMIC = "dynamic"  # the metadata's drivemamba.batch_size of a graph that runs any batch
TRACE_BATCH = 2  # the example batch a dynamic graph is traced at (torch.export fixes sizes 0 and 1)
# Weights beyond this go to an external data file: an ONNX file is one protobuf message, which
# cannot pass 2 GiB; the margin covers the graph itself and the constants folded at export.
EXTERNAL_DATA_BYTES = 1_800_000_000


class FlatStep(nn.Module):
    """The model's step with positional tensor inputs and a tuple of outputs, for the exporter."""

    def __init__(self, model: DriveMamba) -> None:
        super().__init__()
        self.model = model
        cfg = model.cfg
        self.frame_names = names(frame_spec(cfg))
        self.state_names = names(state_spec(cfg))
        self.output_names = names(output_spec(cfg))

    def forward(self, *tensors: Tensor) -> tuple[Tensor, ...]:
        n = len(self.frame_names)
        frame = dict(zip(self.frame_names, tensors[:n], strict=True))
        state = dict(zip(self.state_names, tensors[n:], strict=True))
        outputs, new_state = self.model(frame, state)
        return tuple(outputs[k] for k in self.output_names) + tuple(new_state[k] for k in self.state_names)


def graph_input_names(cfg: DriveMambaConfig) -> list[str]:
    return names(frame_spec(cfg)) + names(state_spec(cfg))


def graph_output_names(cfg: DriveMambaConfig) -> list[str]:
    return names(output_spec(cfg)) + [NEXT + n for n in names(state_spec(cfg))]


SCANS = ("plain", "fused")


def weight_bytes(model: nn.Module) -> int:
    """The bytes of ``model``'s parameters and buffers (each shared tensor once; meta tensors count
    their size): about what the exported file's initializers hold."""
    seen: set[int] = set()
    total = 0
    for tensor in itertools.chain(model.parameters(), model.buffers()):
        if id(tensor) not in seen:
            seen.add(id(tensor))
            total += tensor.numel() * tensor.element_size()
    return total


def needs_external_data(model: nn.Module, limit: int | None = None) -> bool:
    """Whether ``model``'s export must keep its weights in an external data file: over ``limit``
    bytes (default ``EXTERNAL_DATA_BYTES``)."""
    return weight_bytes(model) > (EXTERNAL_DATA_BYTES if limit is None else limit)


def _batch_dynamic_shapes(n_inputs: int) -> tuple[tuple[dict[int, Any], ...]]:
    """torch.export's ``dynamic_shapes`` for ``FlatStep``'s ``*tensors``: axis 0 of each is the batch."""
    batch = torch.export.Dim(BATCH)
    return (tuple({0: batch} for _ in range(n_inputs)),)


def check_batch_axis(graph: Any, batch_size: int | None) -> None:
    """RuntimeError unless every input and output of ``graph`` (onnxscript's IR) starts with the
    batch asked for: the symbolic axis ``batch`` (``batch_size`` None) or that fixed size.
    torch.onnx's exporter does not fail where torch.export specialises a dynamic axis (it takes
    torch.export's suggested fix, the axis fixed at the example's size, and exports again), so
    this is what catches a model path that does."""
    wrong = []
    for value in [*graph.inputs, *graph.outputs]:
        first = value.shape[0] if value.shape is not None and len(value.shape) else None
        ok = first == batch_size if batch_size else getattr(first, "value", None) == BATCH
        if not ok:
            wrong.append(f"{value.name}: {first}")
    if wrong:
        shown = ", ".join(wrong[:4]) + (f" and {len(wrong) - 4} more" if len(wrong) > 4 else "")
        raise RuntimeError(
            f"the exported graph's batch axis is not {batch_size or BATCH!r} ({shown}): the model specialises "
            "the batch to a constant somewhere (TORCH_LOGS=+dynamic shows where: look for 'set_replacement')"
        )


def export_onnx(
    model: DriveMamba,
    path: str | Path,
    batch_size: int | None = None,
    model_name: str = "drivemamba",
    scan: str = "plain",
    external_data: bool | None = None,
) -> Path:
    """Write ``model``'s per-frame step as an ONNX file; returns its path.

    ``batch_size``: None (the default) for a graph that runs any batch, or a number of streams
    fixed in the graph. ``scan="plain"``: the scan in plain operators (stock onnxruntime runs
    the file); ``scan="fused"``: each scan one ``drivemamba::SelectiveScan`` node
    (``fused_scan``). ``external_data``: the weights in ``<path>.data`` beside the file; None
    (the default) decides by their size (``needs_external_data``).
    """
    import onnx
    from onnxscript import ir

    if scan not in SCANS:
        raise ValueError(f"scan must be one of {SCANS}, got {scan!r}")
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"batch_size must be None (any batch) or at least 1, got {batch_size}")
    if external_data is None:
        external_data = needs_external_data(model)
    translations = {}
    if scan == "fused":
        from drivemamba.export.fused_scan import onnx_translation_table

        translations = onnx_translation_table()

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = model.cfg
    # The exported graph uses the scan form asked for, whatever the model was built with.
    backends = {m: m.backend for m in model.modules() if hasattr(m, "backend") and hasattr(m, "in_proj")}
    for m in backends:
        m.backend = "chunked" if scan == "plain" else "fused_op"
    was_training = model.training
    model.eval()
    try:
        batch = batch_size or TRACE_BATCH
        frame = example_frame(cfg, batch)
        state = model.initial_state(batch)
        args = tuple(frame[k] for k in names(frame_spec(cfg))) + tuple(state[k] for k in names(state_spec(cfg)))
        start = time.perf_counter()
        with torch.no_grad(), warnings.catch_warnings():
            # every input's axis 0 is the one Dim: torch.onnx notes that it names the axis once
            warnings.filterwarnings("ignore", message=f"# The axis name: {BATCH} will not be used")
            program = torch.onnx.export(
                FlatStep(model).eval(),
                args,
                input_names=graph_input_names(cfg),
                output_names=graph_output_names(cfg),
                opset_version=OPSET,
                dynamo=True,
                dynamic_shapes=None if batch_size else _batch_dynamic_shapes(len(args)),
                verbose=False,
                # onnxscript's full optimiser takes ~80% of the export time (its rewriter matches
                # patterns across thousands of nodes) for what onnxruntime's own graph
                # optimisation does again at load; only its constant folding runs (below).
                optimize=False,
                custom_translation_table=translations or None,
            )
        seconds = time.perf_counter() - start
    finally:
        for m, backend in backends.items():
            m.backend = backend
        model.train(was_training)

    # onnxruntime cannot fold the CastLike nodes torch's exporter writes (it has no CPU kernel for
    # them), and what hangs off them stays computed at run time: the zero bias of every bias-free
    # convolution (which then blocks onnxruntime's Conv + BatchNorm fusion and its NCHWc
    # convolutions) and the splits (left as SplitToSequence + SequenceAt, which copy). onnxscript's
    # constant folding, under two seconds here, folds them: nano's fused graph 213 -> 173 ms a frame.
    from onnxscript.optimizer import fold_constants, remove_unused_nodes

    fold_constants(program.model)
    remove_unused_nodes(program.model)
    check_batch_axis(program.model.graph, batch_size)
    metadata = {
        "drivemamba.name": model_name,
        "drivemamba.version": __version__,
        "drivemamba.config": cfg.to_json(),
        "drivemamba.detection_classes": json.dumps(list(cfg.detection_classes)),
        "drivemamba.map_classes": json.dumps(list(cfg.map_classes)),
        "drivemamba.batch_size": str(batch_size) if batch_size else DYNAMIC,
        "drivemamba.scan": scan,
        "drivemamba.export_seconds": f"{seconds:.1f}",
    }
    program.model.metadata_props.clear()
    program.model.metadata_props.update(metadata)
    data = path.with_name(path.name + ".data")
    data.unlink(missing_ok=True)  # no stale weights beside a file that no longer reads them
    # saved from onnxscript's IR: no second in-memory copy of the weights as one protobuf message
    ir.save(program.model, path, external_data=data.name if external_data else None)
    onnx.checker.check_model(str(path))  # by path: works with external data and past 2 GiB
    return path


def read_metadata(path: str | Path) -> dict[str, str]:
    """The drivemamba metadata of an exported file (without loading its weights)."""
    import onnx

    proto = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in proto.metadata_props}


def cache_dir() -> Path:
    """Where exported files are kept: ``$DRIVEMAMBA_CACHE_DIR/onnx`` or ``~/.cache/drivemamba/onnx``."""
    return Path(os.environ.get("DRIVEMAMBA_CACHE_DIR") or Path.home() / ".cache" / "drivemamba") / "onnx"


def cached_export(model: DriveMamba, model_name: str, scan: str = "plain") -> Path:
    """``model``'s ONNX file, exported on first use and kept in the cache (export takes minutes).

    The key covers what decides the file: the weights, the config, the scan form, the package
    version and the source of the model and export code. The graph runs any batch. The file
    (and its external data, if any) is written in a temporary folder and moved into the cache,
    the graph last, so an interrupted export is never picked up.
    """
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().float().contiguous().cpu().numpy().tobytes())
    package = Path(__file__).parents[1]
    for source in sorted([*package.glob("model/*.py"), *package.glob("export/*.py")]):
        digest.update(source.read_bytes())
    digest.update((model.cfg.to_json() + __version__ + scan).encode())
    safe_name = "".join(c if c.isalnum() or c in "-_." else "_" for c in model_name)
    path = cache_dir() / f"{safe_name}-{scan}-{digest.hexdigest()[:12]}.onnx"
    if not path.exists():
        partial = path.with_name(f".{path.stem}.{os.getpid()}.partial")
        try:
            written = export_onnx(model, partial / path.name, model_name=model_name, scan=scan)
            for file in sorted(partial.iterdir(), key=lambda f: f == written):  # the graph last
                file.replace(path.parent / file.name)
        finally:
            shutil.rmtree(partial, ignore_errors=True)
    return path
