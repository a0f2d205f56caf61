"""The embedded default model: it ships in the package, loads by default, and is what the
server serves when no model is named."""

from __future__ import annotations

import httpx
import torch
from safetensors import safe_open

from drivemamba.model.checkpoint import (
    DEFAULT_CHECKPOINT,
    WEIGHTS,
    default_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from drivemamba.model.config import DriveMambaConfig
from drivemamba.model.drivemamba import DriveMamba, example_frame
from drivemamba.server.models import DEFAULT_MODEL_NAME


def test_the_default_model_is_a_small_float16_nano_checkpoint():
    folder = default_checkpoint()
    assert folder == DEFAULT_CHECKPOINT
    assert (folder / WEIGHTS).stat().st_size < 10e6  # a few MB: it ships inside the package
    with safe_open(str(folder / WEIGHTS), "pt") as f:
        dtypes = {f.get_tensor(k).dtype for k in f.keys()}
    assert torch.float16 in dtypes and torch.float32 not in dtypes
    model = load_checkpoint(folder)
    assert model.cfg.backbone == DriveMambaConfig.variant("nano").backbone
    assert all(p.dtype == torch.float32 for p in model.parameters())
    # trained: its weights are not a fresh initialisation's
    fresh = DriveMamba(model.cfg)
    name, param = next((n, p) for n, p in model.named_parameters() if n.startswith("blocks.") and p.dim() == 2)
    assert not torch.allclose(param, dict(fresh.named_parameters())[name])
    outputs, _ = model(example_frame(model.cfg, 1, seed=0), model.initial_state(1))
    assert all(torch.isfinite(v).all() for v in outputs.values())


def test_float16_storage_round_trips_to_the_rounded_weights(tmp_path):
    torch.manual_seed(0)
    model = DriveMamba(DriveMambaConfig.variant("test")).eval()
    loaded = load_checkpoint(save_checkpoint(model, tmp_path / "run", dtype=torch.float16))
    for (name, a), b in zip(model.state_dict().items(), loaded.state_dict().values(), strict=True):
        expected = a.half().float() if a.is_floating_point() else a
        assert b.dtype == a.dtype and torch.equal(b, expected), name


def test_the_server_serves_the_default_model_when_none_is_named(running_server, tmp_path):
    with running_server(tmp_path, {"--threads": "1", "--warmup-frames": "1"}) as (base, _):
        info = httpx.get(f"{base}/v1/model", timeout=10).json()
    nano = DriveMambaConfig.variant("nano")
    assert (info["name"], info["runtime"]) == (DEFAULT_MODEL_NAME, "torch")
    assert (info["image_width"], info["image_height"]) == (nano.image_width, nano.image_height)
