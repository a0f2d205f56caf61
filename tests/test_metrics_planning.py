"""Planning metrics on hand-made cases: L2 in the VAD convention, collisions with heading."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivemamba.eval.metrics import Obstacles, collision_rate, planning_l2, trajectory_yaws


def _static(boxes: list[tuple[float, float, float, float, float]], steps: int = 6) -> Obstacles:
    """Obstacles standing still: (x, y, width, length, yaw) each."""
    b = np.array(boxes, float).reshape(-1, 5)
    return Obstacles(
        centers=np.repeat(b[:, None, :2], steps, axis=1),
        yaws=np.repeat(b[:, None, 4], steps, axis=1),
        sizes=b[:, 2:4],
        valid=np.ones((len(b), steps), bool),
    )


def test_l2_is_the_mean_over_the_steps_up_to_each_horizon():
    gt = np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], axis=-1)[None]
    offset = planning_l2(gt + np.array([3.0, 4.0]), gt)
    assert offset == pytest.approx({"L2_1s": 5, "L2_2s": 5, "L2_3s": 5, "L2_avg": 5})
    growing = gt + np.stack([np.zeros(6), np.arange(1, 7.0)], axis=-1)  # error t at step t
    out = planning_l2(growing, gt)
    assert out == pytest.approx({"L2_1s": 1.5, "L2_2s": 2.5, "L2_3s": 3.5, "L2_avg": 2.5})
    mask = np.ones((1, 6), bool)
    mask[0, 1] = False  # step 2 has no ground truth
    assert planning_l2(growing, gt, mask)["L2_1s"] == pytest.approx(1.0)
    # Averaged over samples too.
    two = planning_l2(np.concatenate([gt, growing]), np.concatenate([gt, gt]))
    assert two["L2_3s"] == pytest.approx(3.5 / 2)


def test_heading_comes_from_the_trajectory():
    left = np.stack([np.zeros(6), np.arange(1, 7.0)], axis=-1)
    assert np.allclose(trajectory_yaws(left), math.pi / 2)
    stop = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 2.0]])
    assert np.allclose(trajectory_yaws(stop), [math.pi / 4, math.pi / 4, math.pi / 2])


def test_driving_into_a_stopped_car_collides_from_the_first_overlapping_step():
    gt = np.array([[1.0, 0], [2, 0], [3, 0], [3, 0], [3, 0], [3, 0]])[None]  # the expert stops
    plan = np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], axis=-1)[None]  # the plan does not
    car = _static([(10.0, 0.0, 2.0, 4.0, 0.0)])  # spans x 8..12; the ego is 4.8 m long
    out = collision_rate(plan, gt, [car])
    # Overlap from step 3 (ego front at 6 + 2.4 = 8.4 m) on: steps 3-6 of 6.
    assert out == pytest.approx({"col_1s": 0.0, "col_2s": 2 / 4, "col_3s": 4 / 6, "col_avg": (0 + 0.5 + 4 / 6) / 3})
    assert collision_rate(gt, gt, [car])["col_3s"] == 0.0


def test_the_ego_box_turns_with_the_trajectory():
    """Moving sideways (+y): a box beside the path is missed and one ahead is hit, which a
    heading fixed along x would get the other way round."""
    plan = np.stack([np.zeros(6), np.arange(1, 7) * 2.0], axis=-1)[None]
    gt = np.zeros((1, 6, 2))
    beside = _static([(1.8, 6.0, 1.0, 1.0, 0.0)])  # x 1.3..2.3: clear of a 1.9 m wide ego going +y
    ahead = _static([(0.0, 9.5, 1.0, 1.0, 0.0)])  # y 9..10
    assert collision_rate(plan, gt, [beside])["col_3s"] == 0.0
    # The ego (4.8 long along y) reaches y 9 at step 4 (centre 8, front 10.4): steps 4, 5, 6.
    assert collision_rate(plan, gt, [ahead]) == pytest.approx(
        {"col_1s": 0.0, "col_2s": 1 / 4, "col_3s": 3 / 6, "col_avg": (0 + 0.25 + 0.5) / 3}
    )


def test_steps_where_the_expert_collides_too_do_not_count_and_moving_obstacles_move():
    plan = np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], axis=-1)[None]
    blocker = _static([(6.0, 0.0, 2.0, 4.0, 0.0)])
    assert collision_rate(plan, plan, [blocker])["col_3s"] == 0.0
    # A car driving away ahead at the ego's speed is never hit; the same car standing still is.
    moving = _static([(8.0, 0.0, 2.0, 4.0, 0.0)])
    moving.centers[0, :, 0] = 8.0 + np.arange(1, 7) * 2.0
    standing = _static([(14.0, 0.0, 2.0, 4.0, 0.0)])
    assert collision_rate(plan, np.zeros((1, 6, 2)), [moving])["col_3s"] == 0.0
    assert collision_rate(plan, np.zeros((1, 6, 2)), [standing])["col_3s"] > 0.0
    invalid = _static([(6.0, 0.0, 2.0, 4.0, 0.0)])
    invalid.valid[:] = False  # an obstacle with no ground truth at those steps is ignored
    assert collision_rate(plan, np.zeros((1, 6, 2)), [invalid])["col_3s"] == 0.0
    assert collision_rate(plan, np.zeros((1, 6, 2)), [Obstacles.empty(6)])["col_3s"] == 0.0
