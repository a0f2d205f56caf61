"""Export of the whole per-frame step to ONNX: images and memory in, outputs and memory out.

The graph's inputs are the frame's tensors then the state's, in the order of
``drivemamba.core.contract``; its outputs are the model outputs then the next state, named
``next_<state name>``. Camera count, resolution and batch size are fixed per export. Float64
timestamps stay outside: the graph takes ``time_delta`` in float32.

The selective scan goes into the graph in its plain-operations form (``ssm.selective_scan_chunked``:
exp, mul, add, slice, concat, einsum), so stock onnxruntime runs the file with nothing else
installed, and the graph does not grow with sequence length beyond a few levels of ~32 steps
(no Loop or Scan operator: onnxruntime pays per iteration of those). The exporter is
torch.export + onnxscript (``torch.onnx.export(dynamo=True)``); the TorchScript exporter
mistranslates the scan's shapes here (onnxruntime refuses its graph).

The model's config, class names, version and contract go into the file's metadata.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import torch
from torch import Tensor, nn

from drivemamba import __version__
from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.contract import frame_spec, names, output_spec, state_spec
from drivemamba.model.drivemamba import DriveMamba, example_frame

OPSET = 18
NEXT = "next_"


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


def export_onnx(
    model: DriveMamba, path: str | Path, batch_size: int = 1, model_name: str = "drivemamba", scan: str = "plain"
) -> Path:
    """Write ``model``'s per-frame step as an ONNX file; returns its path.

    ``scan="plain"``: the scan in plain operators (stock onnxruntime runs the file);
    ``scan="fused"``: each scan one ``drivemamba::SelectiveScan`` node (``fused_scan``).
    """
    import onnx

    if scan not in SCANS:
        raise ValueError(f"scan must be one of {SCANS}, got {scan!r}")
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
        frame = example_frame(cfg, batch_size)
        state = model.initial_state(batch_size)
        args = tuple(frame[k] for k in names(frame_spec(cfg))) + tuple(state[k] for k in names(state_spec(cfg)))
        start = time.perf_counter()
        with torch.no_grad():
            program = torch.onnx.export(
                FlatStep(model).eval(),
                args,
                input_names=graph_input_names(cfg),
                output_names=graph_output_names(cfg),
                opset_version=OPSET,
                dynamo=True,
                external_data=False,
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
    proto = program.model_proto
    metadata = {
        "drivemamba.name": model_name,
        "drivemamba.version": __version__,
        "drivemamba.config": cfg.to_json(),
        "drivemamba.detection_classes": json.dumps(list(cfg.detection_classes)),
        "drivemamba.map_classes": json.dumps(list(cfg.map_classes)),
        "drivemamba.batch_size": str(batch_size),
        "drivemamba.scan": scan,
        "drivemamba.export_seconds": f"{seconds:.1f}",
    }
    del proto.metadata_props[:]
    for key, value in metadata.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(proto)
    onnx.save(proto, path)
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
    version and the source of the model and export code; the file is written under a temporary
    name and renamed, so an interrupted export is never picked up.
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
        partial = path.with_name(f"{path.stem}.{os.getpid()}.partial.onnx")
        export_onnx(model, partial, model_name=model_name, scan=scan)
        partial.rename(path)
    return path
