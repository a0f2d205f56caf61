"""Checkpoints: a run folder holding ``model.safetensors`` (the weights) and ``config.json``
(``{"model": the DriveMambaConfig, "train": the training options, or {}}``).

``save_checkpoint(model, folder)`` is the one writer of that format (training writes its run
folder through it, ``embed_default_model`` the embedded model), and ``load_checkpoint(folder)``
the reader that export, evaluation and serving use.

The embedded default model is such a folder inside the package (``model/default_model/``, the
nano variant trained on the synthetic world; its weights stored as float16 to keep the package
small, and cast back to float32 on load). ``default_checkpoint()`` gives its path; every command
whose checkpoint is optional uses it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from drivemamba.core.config import DriveMambaConfig
from drivemamba.model.drivemamba import DriveMamba

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
DEFAULT_CHECKPOINT = Path(__file__).parent / "default_model"


def default_checkpoint() -> Path:
    """The embedded default model's folder; FileNotFoundError if this build has none."""
    if not (DEFAULT_CHECKPOINT / WEIGHTS).is_file() or not (DEFAULT_CHECKPOINT / CONFIG).is_file():
        raise FileNotFoundError(
            f"this build has no embedded default model ({DEFAULT_CHECKPOINT}): pass a checkpoint or a variant"
        )
    return DEFAULT_CHECKPOINT


def save_checkpoint(
    model: DriveMamba,
    folder: str | Path,
    extra: dict | None = None,
    dtype: torch.dtype | None = None,
    train: dict | None = None,
) -> Path:
    """Write the model's weights and config into ``folder`` (created if needed), each file
    atomically. ``extra``: strings for the weights' metadata; ``dtype`` (e.g. float16) stores the
    floating-point tensors in that type (``load_checkpoint`` casts them back to the model's);
    ``train``: the training options (and provenance) that made the weights."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {name: t.detach().contiguous().cpu() for name, t in model.state_dict().items()}
    if dtype is not None:
        tensors = {name: t.to(dtype) if t.is_floating_point() else t for name, t in tensors.items()}
    metadata = {"format": "pt", **{k: str(v) for k, v in (extra or {}).items()}}
    _write_atomic(folder / WEIGHTS, lambda path: save_file(tensors, path, metadata=metadata))
    config = {"model": model.cfg.to_dict(), "train": train or {}}
    _write_atomic(folder / CONFIG, lambda path: path.write_text(json.dumps(config, indent=2) + "\n"))
    return folder


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def read_config(folder: str | Path) -> dict:
    """The folder's ``config.json``: ``{"model": ..., "train": ...}``."""
    return json.loads((Path(folder) / CONFIG).read_text())


def load_config(folder: str | Path) -> DriveMambaConfig:
    """The folder's model config."""
    return DriveMambaConfig.from_dict(read_config(folder)["model"])


def load_checkpoint(folder: str | Path, **overrides) -> DriveMamba:
    """The model saved in ``folder``, in eval mode; ``overrides`` change config fields that do
    not affect the weights (for example ``scan_backend``)."""
    folder = Path(folder)
    if not (folder / WEIGHTS).is_file() or not (folder / CONFIG).is_file():
        raise FileNotFoundError(f"{folder} is not a checkpoint: it needs {WEIGHTS} and {CONFIG}")
    cfg = load_config(folder)
    for name, value in overrides.items():
        setattr(cfg, name, value)
    model = DriveMamba(cfg)  # on the CPU: its non-persistent buffers (pixel grids, ...) are built here
    missing, unexpected = model.load_state_dict(load_file(folder / WEIGHTS), strict=False)
    # Checkpoints from before the CAN bus was standardised took it raw: identity statistics.
    missing = [name for name in missing if name not in ("can_bus_mean", "can_bus_std")]
    if missing or unexpected:
        raise ValueError(f"checkpoint {folder} does not fit its config: missing {missing}, unexpected {unexpected}")
    return model.eval()


def embed_default_model(run: str | Path) -> Path:
    """Copy a trained run's weights (as float16), config and training options into the package
    as the default model."""
    model = load_checkpoint(run)
    train = read_config(run)["train"]
    return save_checkpoint(
        model, DEFAULT_CHECKPOINT, extra={"source_run": Path(run).name}, dtype=torch.float16, train=train
    )
