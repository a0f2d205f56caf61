"""Where the served model comes from: settings in, a ``Runtime`` out.

``load_runtime(settings)`` is the one place that turns the model source (an ONNX file, a
checkpoint, a random-weight variant or the embedded default) into a
``drivemamba.export.runtime.Runtime``; the rest of the server sees only that interface. The
tests build their in-process reference with the same function, so both sides hold the same
weights.

The embedded default (no source given) is the package's trained nano checkpoint
(``model.checkpoint.default_checkpoint()``). Checkpoints and variants run on PyTorch by default,
although for one stream onnxruntime with the fused scan is faster (nano: 1.21-1.24x,
``drivemamba bench runtimes``): an exported graph has a fixed batch, so the cached export
(batch 1) would serve every frame alone, where PyTorch runs up to ``max_batch`` streams'
frames in one step. ``runtime="onnx"`` exports them once into the cache
(``export.onnx_export.cached_export``, the fused-scan graph) and serves that file.
"""

from __future__ import annotations

from pathlib import Path

from drivemamba.engine.settings import EngineSettings
from drivemamba.export.runtime import Runtime

DEFAULT_MODEL_NAME = "drivemamba-nano"


def describe_source(settings: EngineSettings) -> str:
    if settings.onnx:
        return f"onnx file {settings.onnx}"
    runtime = settings.runtime or "torch"
    if settings.checkpoint:
        return f"checkpoint {settings.checkpoint} on {runtime}"
    if settings.variant:
        return f"variant {settings.variant} with random weights (seed {settings.seed}) on {runtime}"
    return f"the embedded default model {DEFAULT_MODEL_NAME} on {runtime}"


def load_runtime(settings: EngineSettings) -> Runtime:
    """The runtime for the settings' model source (slow: loads weights; does not warm up)."""
    import torch

    from drivemamba.core.config import DriveMambaConfig
    from drivemamba.export.onnx_export import cached_export
    from drivemamba.export.runtime import OnnxRuntime, TorchRuntime
    from drivemamba.model.checkpoint import default_checkpoint, load_checkpoint
    from drivemamba.model.drivemamba import DriveMamba

    if settings.threads:
        torch.set_num_threads(settings.threads)
    if settings.onnx:
        return OnnxRuntime(settings.onnx, threads=settings.threads)
    if settings.variant:
        torch.manual_seed(settings.seed)
        model = DriveMamba(DriveMambaConfig.variant(settings.variant)).eval()
        name = f"{settings.variant}-random-{settings.seed}"
    elif settings.checkpoint:
        model, name = load_checkpoint(settings.checkpoint), Path(settings.checkpoint).name
    else:
        model, name = load_checkpoint(default_checkpoint()), DEFAULT_MODEL_NAME
    if settings.runtime == "onnx":
        return OnnxRuntime(cached_export(model, name, scan="fused"), threads=settings.threads)
    return TorchRuntime(model, name=name)
