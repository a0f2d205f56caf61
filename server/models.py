"""Where the served model comes from: settings in, a ``Runtime`` out.

``load_runtime(settings)`` is the one place that turns the model source (an ONNX file, a
checkpoint, a random-weight variant or the embedded default) into a
``drivemamba.export.runtime.Runtime``; the rest of the server sees only that interface. The
tests build their in-process reference with the same function, so both sides hold the same
weights.

The embedded default: ``EMBEDDED_MODEL`` names the ONNX file that the package will ship
(``server/assets/``, filled by the training issue). Until it exists, starting the server
without a model source fails with a message that says what to pass instead.
"""

from __future__ import annotations

from pathlib import Path

from drivemamba.export.runtime import Runtime
from drivemamba.server.settings import ServerSettings

EMBEDDED_MODEL = Path(__file__).parent / "assets" / "drivemamba-nano.onnx"


def describe_source(settings: ServerSettings) -> str:
    if settings.onnx:
        return f"onnx file {settings.onnx}"
    if settings.checkpoint:
        return f"checkpoint {settings.checkpoint}"
    if settings.variant:
        return f"variant {settings.variant} with random weights (seed {settings.seed})"
    return f"the embedded model {EMBEDDED_MODEL.name}"


def load_runtime(settings: ServerSettings) -> Runtime:
    """The runtime for the settings' model source (slow: loads weights; does not warm up)."""
    import torch

    from drivemamba.export.runtime import OnnxRuntime, TorchRuntime
    from drivemamba.model.checkpoint import load_checkpoint
    from drivemamba.model.config import DriveMambaConfig
    from drivemamba.model.drivemamba import DriveMamba

    if settings.threads:
        torch.set_num_threads(settings.threads)
    if settings.onnx:
        return OnnxRuntime(settings.onnx, threads=settings.threads)
    if settings.checkpoint:
        return TorchRuntime(load_checkpoint(settings.checkpoint), name=Path(settings.checkpoint).name)
    if settings.variant:
        torch.manual_seed(settings.seed)
        model = DriveMamba(DriveMambaConfig.variant(settings.variant)).eval()
        return TorchRuntime(model, name=f"{settings.variant}-random-{settings.seed}")
    if not EMBEDDED_MODEL.is_file():
        raise FileNotFoundError(
            f"the embedded default model ({EMBEDDED_MODEL}) is not built yet: "
            "serve --onnx FILE, --checkpoint RUN or --variant NAME instead"
        )
    return OnnxRuntime(EMBEDDED_MODEL, threads=settings.threads)
