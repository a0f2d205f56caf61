"""Streaming training: the schedule, the weight-decay groups, memory resets at scene starts, a
short run of the ``test`` model with its run folder, resuming mid-epoch, and the command line."""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math

import pytest
import torch

from drivemamba.core.config import DriveMambaConfig
from drivemamba.data.generate import GenerateOptions, generate
from drivemamba.model.drivemamba import DriveMamba
from drivemamba.train import commands
from drivemamba.train.losses import TERMS
from drivemamba.train.trainer import (
    CAN_BUS_STD_FLOOR,
    Trainer,
    TrainOptions,
    can_bus_statistics,
    learning_rate,
    load_model,
    pack_run,
    parameter_groups,
    read_log,
    reset_streams,
    train,
)

CFG = DriveMambaConfig.variant("test")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Two scenes of three frames at the test model's image size (3 steps of 2 streams)."""
    out = tmp_path_factory.mktemp("drive")
    options = GenerateOptions(seed=3, num_keyframes=3, width=CFG.image_width, height=CFG.image_height)
    generate(out, 2, options)
    return out


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic, and fair to a busy machine
    yield
    torch.set_num_threads(threads)


def test_the_schedule_warms_up_then_decays_by_cosine():
    lrs = [learning_rate(s, 100, 2e-4, warmup_steps=10, min_ratio=1e-3) for s in range(101)]
    assert lrs[0] == pytest.approx(2e-5) and lrs[9] == pytest.approx(2e-4)
    assert lrs[10] == pytest.approx(2e-4) and lrs[100] == pytest.approx(2e-7)
    assert lrs[55] == pytest.approx(2e-4 * (1e-3 + (1 - 1e-3) * 0.5), rel=1e-6)
    assert all(a >= b for a, b in itertools.pairwise(lrs[10:]))
    assert learning_rate(0, 10, 1.0) == pytest.approx(1.0)


def test_weight_decay_spares_biases_norms_and_flagged_parameters():
    torch.manual_seed(0)
    model = DriveMamba(CFG)
    decay, no_decay = parameter_groups(model, 0.01)
    assert decay["weight_decay"] == 0.01 and no_decay["weight_decay"] == 0.0
    spared = {id(p) for p in no_decay["params"]}
    names = dict(model.named_parameters())
    for name, param in names.items():
        flagged = getattr(param, "_no_weight_decay", False)
        if flagged or name.endswith(".bias") or ("norm" in name and param.ndim == 1):
            assert id(param) in spared, name
    assert any(name.endswith("A_log") for name in names)
    assert id(names["blocks.0.heads.det_reg.1.weight"]) not in spared
    assert len(decay["params"]) + len(no_decay["params"]) == len(names)


def test_streams_reset_at_scene_starts_and_the_rest_is_detached():
    torch.manual_seed(0)
    model = DriveMamba(CFG)
    initial = model.initial_state(3)
    weight = torch.tensor(2.0, requires_grad=True)  # a carried state still tied to a graph
    carried = {k: v * weight if v.dtype.is_floating_point else ~v for k, v in initial.items() if k != "memory_pose"}
    carried["memory_pose"] = initial["memory_pose"] + weight
    out = reset_streams(carried, initial, torch.tensor([False, True, False]))
    assert out["memory_valid"][1].sum() == 0 and out["memory_valid"][[0, 2]].all()
    assert torch.equal(out["memory_pose"][1], torch.eye(4).expand_as(out["memory_pose"][1]))
    assert torch.equal(out["memory_pose"][0], initial["memory_pose"][0] + 2)
    assert not any(v.requires_grad for v in out.values())


def test_a_short_run_writes_its_folder_and_resuming_continues_the_same_curve(folder, tmp_path):
    options = dict(data=str(folder), epochs=1, batch_size=2, progress=False)
    whole = train(CFG, TrainOptions(out=str(tmp_path / "whole"), **options))
    rows = read_log(whole / "log.csv")
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert all(math.isfinite(r["loss"]) and r["frames_per_s"] > 0 for r in rows)
    assert rows[0]["lr"] == pytest.approx(2e-4)
    assert set(TERMS) <= set(rows[0])
    for name in ("config.json", "model.safetensors", "trainer_state.pt", "loss.png"):
        assert (whole / name).exists(), name
    assert json.loads((whole / "config.json").read_text())["model"]["name"] == "test"
    model = load_model(whole)
    assert not model.training and model.cfg.name == "test"

    # interrupted after step 1 (mid-epoch, memory carried), then resumed to the end
    split = tmp_path / "split"
    train(CFG, TrainOptions(out=str(split), max_steps=1, **options))
    with pytest.raises(FileExistsError):
        Trainer(CFG, TrainOptions(out=str(split), **options))
    trainer = Trainer(CFG, TrainOptions(out=str(split), **options), resume=True)
    assert trainer.step == 1 and trainer.state["memory_valid"].any()
    trainer.run()
    resumed = read_log(split / "log.csv")
    assert [r["step"] for r in resumed] == [1, 2, 3]
    for a, b in zip(rows, resumed, strict=True):
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-4), (a["step"], a["loss"], b["loss"])
        assert b["lr"] == pytest.approx(a["lr"])
    trained, again = load_model(whole).state_dict(), load_model(split).state_dict()
    assert all(torch.allclose(trained[k].float(), again[k].float(), atol=1e-5) for k in trained)


def test_a_packed_run_is_half_the_size_and_resumes_close_to_the_full_one(folder, tmp_path):
    options = dict(data=str(folder), epochs=1, batch_size=2, progress=False)
    full = tmp_path / "full"
    train(CFG, TrainOptions(out=str(full), max_steps=1, **options))
    packed = pack_run(full, tmp_path / "packed")
    for name in ("model.safetensors", "trainer_state.pt"):
        assert (packed / name).stat().st_size < 0.6 * (full / name).stat().st_size, name
    state = torch.load(packed / "trainer_state.pt", weights_only=True)["optimizer"]["state"]
    assert all(v["exp_avg"].dtype == torch.float16 and v["step"].dtype == torch.float32 for v in state.values())
    for run in (full, packed):
        Trainer(CFG, TrainOptions(out=str(run), **options), resume=True).run()
    a, b = read_log(full / "log.csv"), read_log(packed / "log.csv")
    assert [r["step"] for r in b] == [1, 2, 3]
    assert b[-1]["loss"] == pytest.approx(a[-1]["loss"], rel=2e-2)  # float16 rounding of the packed state only


def test_the_command_line_trains(folder, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="drivemamba")
    commands.register(parser.add_subparsers())
    run = tmp_path / "cli"
    argv = ["train", "--config", "test", "--data", str(folder), "--out", str(run)]
    args = parser.parse_args([*argv, "--max-steps", "1", "--no-progress", "--augment"])
    assert args.func(args) == 0
    with open(run / "log.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 1
    assert str(run) in capsys.readouterr().out
    assert json.loads((run / "config.json").read_text())["train"]["augment"] is True


DDP_SCRIPT = """
import sys
import torch
torch.set_num_threads(1)
from drivemamba.core.config import DriveMambaConfig
from drivemamba.train.trainer import TrainOptions, train
data, out, steps, resume = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "resume"
options = TrainOptions(data=data, out=out, batch_size=1, max_steps=steps, progress=False)
train(DriveMambaConfig.variant("test"), options, resume=resume)
"""


@pytest.mark.slow
def test_two_processes_train_through_torchrun_and_resume(folder, tmp_path):
    import subprocess
    import sys

    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT)
    run = tmp_path / "ddp"

    def torchrun(steps: int, mode: str) -> None:
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
        done = subprocess.run(
            [*command, str(script), str(folder), str(run), str(steps), mode], capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr[-3000:]

    torchrun(1, "new")
    torchrun(3, "resume")
    rows = read_log(run / "log.csv")
    assert [r["step"] for r in rows] == [1, 2, 3] and all(math.isfinite(r["loss"]) for r in rows)
    assert json.loads((run / "config.json").read_text())["train"]["processes"] == 2
    memory = torch.load(run / "trainer_state.pt", weights_only=False)["memory"]
    assert memory["memory_valid"].shape[0] == 2  # both processes' streams


def test_a_run_standardises_the_can_bus_by_its_training_data(folder, tmp_path):
    from drivemamba.data.dataset import DriveLogDataset

    dataset = DriveLogDataset(folder, split="synth_train")
    values = torch.tensor([dataset.can_bus(i).tolist() for i in range(len(dataset))], dtype=torch.float64)
    mean, std = can_bus_statistics(dataset)
    torch.testing.assert_close(mean, values.mean(0).float())
    assert (std >= torch.tensor(CAN_BUS_STD_FLOOR)).all() and (std > 1.0).any()  # the speeds vary
    trainer = Trainer(CFG, TrainOptions(data=str(folder), out=str(tmp_path / "run"), epochs=1, progress=False))
    assert torch.equal(trainer.model.can_bus_mean, mean) and torch.equal(trainer.model.can_bus_std, std)


def test_training_lowers_the_loss(tmp_path):
    """The default suite's check that training learns (the slow test below asks for 10x in 240
    steps): 30 passes over a two-frame scene take the test model's loss below 0.6x its start
    (measured: 77.6 -> 37.7)."""
    frames, epochs = 2, 30
    drive = tmp_path / "two"
    options = GenerateOptions(
        seed=5, num_keyframes=frames, width=CFG.image_width, height=CFG.image_height, scenarios=("highway",)
    )
    generate(drive, 1, options)
    out = str(tmp_path / "run")
    run = train(CFG, TrainOptions(data=str(drive), out=out, epochs=epochs, batch_size=1, lr=1e-3, progress=False))
    losses = [r["loss"] for r in read_log(run / "log.csv")]
    assert len(losses) == frames * epochs
    first, last = sum(losses[:frames]) / frames, sum(losses[-frames:]) / frames
    assert last < 0.6 * first, (first, last)


@pytest.mark.slow
def test_the_test_model_overfits_one_scene(tmp_path):
    frames, epochs = 4, 60  # 240 steps
    drive = tmp_path / "one"
    options = GenerateOptions(
        seed=5, num_keyframes=frames, width=CFG.image_width, height=CFG.image_height, scenarios=("highway",)
    )
    generate(drive, 1, options)
    run = train(
        CFG,
        TrainOptions(data=str(drive), out=str(tmp_path / "run"), epochs=epochs, batch_size=1, lr=1e-3, progress=False),
    )
    losses = [r["loss"] for r in read_log(run / "log.csv")]
    assert len(losses) == frames * epochs
    first, last = sum(losses[:frames]) / frames, sum(losses[-frames:]) / frames  # one pass over the scene each
    assert last < first / 10, (first, last)  # issue 9's "down by 10x"
