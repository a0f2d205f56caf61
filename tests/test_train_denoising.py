"""Query denoising: the noised queries and their targets, the model's denoising path (which must
leave the real outputs untouched), the DN loss on hand-made outputs, and a short training run."""

from __future__ import annotations

import argparse
import csv

import pytest
import torch

from drivemamba.core.config import DriveMambaConfig
from drivemamba.data.generate import GenerateOptions, generate
from drivemamba.model.drivemamba import DriveMamba, example_frame
from drivemamba.train import commands
from drivemamba.train.denoising import MAX_QUERIES, MIN_NOISE_M, POSITIVE_RADIUS, denoising_queries
from drivemamba.train.losses import DriveMambaLoss

from .test_train_losses import CFG as LOSS_CFG
from .test_train_losses import make_targets, perfect_outputs

CFG = DriveMambaConfig.variant("test")
RANGE = CFG.detection_range


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def boxes_at(xy: list[tuple[float, float]], size=(1.9, 4.5, 1.6)) -> torch.Tensor:
    n = len(xy)
    yaw = torch.zeros(n)
    return torch.cat(
        [
            torch.tensor(xy),
            torch.zeros(n, 1),
            torch.tensor([size] * n),
            yaw.sin()[:, None],
            yaw.cos()[:, None],
            torch.zeros(n, 2),
        ],
        dim=1,
    )


def test_queries_sit_near_their_box_and_positives_are_the_near_ones():
    boxes = [boxes_at([(10.0, 2.0), (-20.0, -5.0), (3.0, 30.0)]), boxes_at([(0.0, 8.0)])]
    q = denoising_queries(boxes, 4, RANGE, torch.Generator().manual_seed(0))
    assert q.ref.shape == (2, 12, 2) and q.target.shape == q.positive.shape == (2, 12)
    # frame 0: every box in each of the 4 groups; frame 1: one box per group, then padding
    assert q.target[0].tolist() == [0, 1, 2] * 4
    assert q.target[1].tolist() == [0] * 4 + [-1] * 8 and not q.positive[1, 4:].any()
    # a car along x (length 4.5, width 1.9): within half its length in x, 1 m (the floor) in y
    offset = (q.ref[0] - boxes[0][q.target[0], :2]).abs()
    assert (offset[:, 0] <= 4.5 / 2 + 1e-5).all() and (offset[:, 1] <= MIN_NOISE_M + 1e-5).all()
    normalised = offset / torch.tensor([4.5 / 2, MIN_NOISE_M])
    assert torch.equal(q.positive[0], normalised.norm(dim=-1) <= POSITIVE_RADIUS)


def test_queries_are_seeded_clamped_into_the_range_and_capped():
    boxes = [boxes_at([(51.0, -51.0), (0.0, 0.0)])]
    a = denoising_queries(boxes, 10, RANGE, torch.Generator().manual_seed(1))
    b = denoising_queries(boxes, 10, RANGE, torch.Generator().manual_seed(1))
    assert torch.equal(a.ref, b.ref) and torch.equal(a.positive, b.positive)
    x_min, x_max, y_min, y_max = RANGE
    assert (a.ref[..., 0] > x_min).all() and (a.ref[..., 0] < x_max).all()
    assert (a.ref[..., 1] > y_min).all() and (a.ref[..., 1] < y_max).all()
    crowded = [boxes_at([(float(i), 0.0) for i in range(60)])]
    assert denoising_queries(crowded, 10, RANGE, torch.Generator()).ref.shape[1] <= MAX_QUERIES
    assert denoising_queries([boxes_at([])[:0]], 10, RANGE, torch.Generator()) is None
    assert denoising_queries(boxes, 0, RANGE, torch.Generator()) is None


def test_the_model_gives_denoising_outputs_and_leaves_its_real_outputs_alone():
    torch.manual_seed(0)
    model = DriveMamba(CFG).eval()
    frame = example_frame(CFG, 2)
    state = model.initial_state(2)
    ref = torch.rand(2, 7, 2) * 60 - 30
    with torch.no_grad():
        plain, plain_state = model(frame, state)
        with_dn, dn_state = model(frame, state, ref)
    assert all(torch.equal(plain[k], with_dn[k]) for k in plain)
    assert all(torch.equal(plain_state[k], dn_state[k]) for k in plain_state)
    assert with_dn["dn_boxes"].shape == (2, 7, 10)
    assert with_dn["dn_logits"].shape == (2, 7, len(CFG.detection_classes))
    # the denoising queries read the sensor tokens: other images, other boxes
    other = dict(frame, images=torch.roll(frame["images"], 1, dims=0))
    with torch.no_grad():
        moved, _ = model(other, state, ref)
    assert not torch.allclose(moved["dn_boxes"], with_dn["dn_boxes"])
    with pytest.raises(ValueError, match="denoise_ref"):
        model(frame, state, torch.zeros(2, 7, 3))


def test_the_dn_loss_is_about_zero_for_perfect_answers_and_counts_what_it_misses():
    targets = [make_targets(0), make_targets(1)]
    q = denoising_queries([t.boxes for t in targets], 3, RANGE, torch.Generator().manual_seed(2))
    q.target[1, -2:] = -1  # padding in row 1
    q.positive[1, -2:] = False
    out = perfect_outputs(targets)
    n, k = q.ref.shape[1], len(CFG.detection_classes)
    boxes = torch.zeros(2, n, 10)
    logits = torch.full((2, n, k), -12.0)
    for b, t in enumerate(targets):
        real = q.target[b] >= 0
        boxes[b, real] = t.boxes[q.target[b, real]]
        pos = q.positive[b] & real
        logits[b, pos, t.labels[q.target[b, pos]]] = 12.0
    perfect = out | {"dn_boxes": boxes, "dn_logits": logits}
    loss = DriveMambaLoss(LOSS_CFG)
    _, terms = loss(perfect, targets, q)
    assert float(terms["dn_cls"]) < 1e-3 and float(terms["dn_box"]) < 1e-4
    _, without = loss(perfect, targets)
    assert float(without["dn_cls"]) == 0 and float(without["dn_box"]) == 0

    # one positive query one metre off in x: L1 of 1 m over the positives, times the weight
    wrong = boxes.clone()
    b, i = next((b, int(i)) for b in range(2) for i in q.positive[b].nonzero().squeeze(1))
    wrong[b, i, 0] += 1.0
    _, terms = loss(perfect | {"dn_boxes": wrong}, targets, q)
    assert float(terms["dn_box"]) == pytest.approx(0.25 * 1.0 / int(q.positive.sum()), rel=1e-4)
    # a negative query answering its box's class is penalised
    neg = (~q.positive & (q.target >= 0)).nonzero()
    assert len(neg)
    fooled = logits.clone()
    b, i = map(int, neg[0])
    fooled[b, i, targets[b].labels[q.target[b, i]]] = 12.0
    _, terms = loss(perfect | {"dn_logits": fooled}, targets, q)
    assert float(terms["dn_cls"]) > 1.0


def test_training_with_denoising_logs_its_terms(tmp_path):
    data = tmp_path / "drive"
    generate(data, 1, GenerateOptions(seed=3, num_keyframes=2, width=CFG.image_width, height=CFG.image_height))
    parser = argparse.ArgumentParser(prog="drivemamba")
    commands.register(parser.add_subparsers())
    run = tmp_path / "run"
    argv = ["train", "--config", "test", "--data", str(data), "--out", str(run), "--batch-size", "1", "--split", "all"]
    args = parser.parse_args([*argv, "--max-steps", "2", "--no-progress", "--denoise-groups", "3"])
    assert args.func(args) == 0
    with open(run / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2
    assert all(float(r["dn_cls"]) > 0 and float(r["dn_box"]) > 0 for r in rows)
