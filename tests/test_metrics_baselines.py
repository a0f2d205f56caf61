"""The ego-status baselines: constant velocity and AD-MLP, on hand-made and generated data."""

from __future__ import annotations

import numpy as np
import pytest

from drivemamba.eval.baselines import (
    PlanningSample,
    baseline_table,
    constant_velocity_plan,
    format_table,
    main,
    score_plan,
    train_ad_mlp,
)
from drivemamba.eval.metrics import MotionSample, Obstacles


def _sample(speed: float, command: int, rng: np.random.Generator, obstacle_x: float | None = None) -> PlanningSample:
    t = np.arange(1, 7) * 0.5
    lateral = {0: -0.4, 1: 0.4, 2: 0.0}[command] * t**2  # turns bend the future
    future = np.stack([speed * t, lateral], axis=-1)
    past = np.stack([-speed * np.arange(4, 0, -1) * 0.5, np.zeros(4)], axis=-1)
    status = np.array([speed, speed, 0.0, rng.normal(0, 0.1), 0.0, 0.0, 0.0])
    obstacles = Obstacles.empty(6)
    if obstacle_x is not None:
        obstacles = Obstacles(np.tile([obstacle_x, 0.0], (1, 6, 1)), np.zeros((1, 6)), np.array([[2.0, 4.5]]),
                              np.ones((1, 6), bool))  # fmt: skip
    empty = MotionSample(np.zeros((0, 2)), [], np.zeros((0, 1, 12, 2)), np.zeros((0, 2)), [], np.zeros((0, 12, 2)),
                         np.zeros((0, 12), bool))  # fmt: skip
    return PlanningSample(status, command, past, future, np.ones(6, bool), obstacles, empty)


def test_constant_velocity_holds_the_velocity():
    rng = np.random.default_rng(0)
    samples = [_sample(10.0, 2, rng), _sample(4.0, 1, rng)]
    plan = constant_velocity_plan(samples)
    assert plan.shape == (2, 6, 2)
    assert np.allclose(plan[0, :, 0], 10.0 * np.arange(1, 7) * 0.5) and np.allclose(plan[:, :, 1], 0.0)
    scores = score_plan(plan, samples)
    assert scores["L2_1s"] == pytest.approx((0.1 + 0.4) / 4)  # only the turn is off: 0.1 m, 0.4 m
    # A stopped car 12 m ahead: holding 10 m/s hits it, the expert (stopping in front) does not.
    blocked = [_sample(10.0, 2, rng, obstacle_x=12.0)]
    blocked[0].future[:] = np.stack([np.minimum(np.arange(1, 7) * 2.0, 6.0), np.zeros(6)], axis=-1)
    assert score_plan(constant_velocity_plan(blocked), blocked)["col_3s"] > 0.3
    assert score_plan(blocked[0].future[None], blocked)["col_3s"] == 0.0


def test_ad_mlp_learns_what_the_ego_status_tells():
    rng = np.random.default_rng(1)
    train = [_sample(float(rng.uniform(2, 25)), int(rng.integers(3)), rng) for _ in range(300)]
    test = [_sample(float(rng.uniform(2, 25)), int(rng.integers(3)), rng) for _ in range(50)]
    predict = train_ad_mlp(train, epochs=60, seed=0)
    mlp = score_plan(predict(test), test)
    cv = score_plan(constant_velocity_plan(test), test)
    assert mlp["L2_avg"] < 0.5 * cv["L2_avg"]  # it learns the command's bend, which CV cannot
    assert np.allclose(predict(test[:3]), predict(test[:3]))


def test_the_baseline_table_on_a_generated_folder(tmp_path, capsys):
    from drivemamba.data.generate import GenerateOptions, generate

    generate(tmp_path, 3, GenerateOptions(seed=5, num_keyframes=4, scenarios=("highway", "merge"), val_every=3))
    result = baseline_table(str(tmp_path), epochs=5)
    assert result["train_samples"] == 8 and result["val_samples"] == 4
    planning = result["planning"]
    assert planning["expert (GT)"]["L2_avg"] == 0.0 and planning["expert (GT)"]["col_avg"] == 0.0
    assert planning["constant velocity"]["L2_avg"] > 0.0
    assert result["motion_constant_velocity"]["num_matched"] > 0
    assert 0 < result["event_samples"] <= result["val_samples"]  # the val scene has an event at 1-1.5 s
    assert set(result["planning_events"]) == set(planning)
    text = format_table(result)
    assert "AD-MLP" in text and "constant velocity" in text
    assert main(["--root", str(tmp_path), "--epochs", "2"]) == 0
    assert "L2_avg" in capsys.readouterr().out
