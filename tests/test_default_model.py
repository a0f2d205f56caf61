"""The embedded default model: it ships in the package, loads by default, and is what the
server serves when no model is named."""

from __future__ import annotations

import httpx
import pytest
import torch
from safetensors import safe_open

from drivemamba.core.config import DriveMambaConfig
from drivemamba.engine.models import DEFAULT_MODEL_NAME
from drivemamba.model.checkpoint import (
    DEFAULT_CHECKPOINT,
    WEIGHTS,
    default_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from drivemamba.model.drivemamba import DriveMamba, example_frame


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


def test_the_can_bus_is_standardised_by_statistics_saved_with_the_weights(tmp_path):
    torch.manual_seed(0)
    cfg = DriveMambaConfig.variant("test")
    model = DriveMamba(cfg).eval()
    frame = example_frame(cfg, 1, seed=0)
    mean = torch.linspace(1.0, 7.0, cfg.can_bus_dim)
    std = torch.linspace(0.5, 2.0, cfg.can_bus_dim)
    with torch.no_grad():
        raw, _ = model({**frame, "can_bus": (frame["can_bus"] - mean) / std}, model.initial_state(1))
        model.set_can_bus_statistics(mean, std)
        standardised, _ = model(frame, model.initial_state(1))
        loaded = load_checkpoint(save_checkpoint(model, tmp_path / "run"))
        again, _ = loaded(frame, loaded.initial_state(1))
    torch.testing.assert_close(standardised["plan"], raw["plan"])
    assert torch.equal(loaded.can_bus_mean, mean) and torch.equal(loaded.can_bus_std, std)
    torch.testing.assert_close(again["plan"], standardised["plan"])
    for bad in (torch.zeros(cfg.can_bus_dim), torch.ones(cfg.can_bus_dim - 1)):
        with pytest.raises(ValueError, match="CAN bus statistics"):
            model.set_can_bus_statistics(mean, bad)


def test_a_checkpoint_from_before_the_standardisation_loads_as_identity(tmp_path):
    from safetensors.torch import load_file, save_file

    cfg = DriveMambaConfig.variant("test")
    folder = save_checkpoint(DriveMamba(cfg), tmp_path / "old")
    tensors = {k: v for k, v in load_file(folder / WEIGHTS).items() if not k.startswith("can_bus_")}
    save_file(tensors, folder / WEIGHTS)
    model = load_checkpoint(folder)
    assert torch.equal(model.can_bus_mean, torch.zeros(cfg.can_bus_dim))
    assert torch.equal(model.can_bus_std, torch.ones(cfg.can_bus_dim))
    del tensors[next(k for k in tensors if k.startswith("blocks."))]
    save_file(tensors, folder / WEIGHTS)
    with pytest.raises(ValueError, match="does not fit"):
        load_checkpoint(folder)


@pytest.fixture(scope="module")
def held_out_folder(tmp_path_factory):
    """Four scenes of a seed used nowhere else in the project, every one held out (synth_val)."""
    from drivemamba.data.generate import GenerateOptions, generate

    out = tmp_path_factory.mktemp("held-out")
    generate(out, 4, GenerateOptions(seed=4711, num_keyframes=10, val_every=1), workers=2)
    return out


def test_the_shipped_model_beats_constant_velocity_and_detects_on_held_out_scenes(held_out_folder):
    """Real inference of the embedded model on scenes it never saw: its plan's L2 is below
    constant velocity's, and at least one class has a detection AP above 0."""
    from drivemamba.data.dataset import DriveLogDataset
    from drivemamba.engine.models import load_runtime
    from drivemamba.engine.settings import EngineSettings
    from drivemamba.eval.baselines import constant_velocity_plan, load_samples, score_plan
    from drivemamba.eval.offline import evaluate_model

    runtime = load_runtime(EngineSettings(runtime="torch"))
    report, _ = evaluate_model(runtime, held_out_folder, split="synth_val", baselines=False, progress=False)
    samples = load_samples(DriveLogDataset(held_out_folder, split="synth_val"))
    constant_velocity = score_plan(constant_velocity_plan(samples), samples)
    planning, detection = report["metrics"]["planning"], report["metrics"]["detection"]
    assert planning["L2_avg"] < constant_velocity["L2_avg"], (planning, constant_velocity)
    assert max(detection["per_class_AP"].values()) > 0, detection["per_class_AP"]
