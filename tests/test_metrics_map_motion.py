"""Map AP (Chamfer, MapTR convention) and motion minADE / minFDE / miss rate on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivemamba.eval.metrics import (
    MapElement,
    MotionSample,
    average_precision,
    chamfer_distance,
    map_ap,
    match_by_distance,
    motion_metrics,
    resample_polyline,
)


def _line(y: float, x0: float = 0.0, x1: float = 19.0) -> np.ndarray:
    return np.array([[x0, y], [x1, y]])


def test_resampling_and_chamfer_distance():
    points = resample_polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 9.0]]), 20)
    assert points.shape == (20, 2)
    assert np.allclose(np.linalg.norm(np.diff(points, axis=0), axis=1), 1.0)
    a, b = resample_polyline(_line(0.0)), resample_polyline(_line(1.0))
    assert chamfer_distance(a, b) == pytest.approx(1.0)
    assert chamfer_distance(a, a) == 0.0
    # Asymmetric cover: a short line on a long one is close one way, far the other.
    short = resample_polyline(_line(0.0, 0.0, 1.9))
    a_to_short = np.mean([min(abs(p[0] - q[0]) for q in short) for p in a])  # 0 .. 17.1 m
    short_to_a = np.mean([min(abs(p[0] - q[0]) for q in a) for p in short])  # at most 0.5 m
    assert a_to_short > 7 and short_to_a < 0.5
    assert chamfer_distance(short, a) == pytest.approx((a_to_short + short_to_a) / 2)


def test_average_precision_area_mode():
    assert average_precision(np.array([0.9, 0.8]), np.array([True, True]), 2) == pytest.approx(1.0)
    assert average_precision(np.array([0.9, 0.8]), np.array([True, True]), 4) == pytest.approx(0.5)
    # FP first, then TP: precision 1/2 up to recall 1.
    assert average_precision(np.array([0.9, 0.8]), np.array([False, True]), 1) == pytest.approx(0.5)
    assert math.isnan(average_precision(np.array([]), np.array([], bool), 0))


def test_map_ap_perfect_and_a_known_case():
    gts = [
        [
            MapElement("divider", _line(0.0)),
            MapElement("divider", _line(3.5)),
            MapElement("boundary", _line(-1.75)),
            MapElement("ped_crossing", _line(8.0, 20, 25)),
        ]
    ]
    perfect = map_ap(gts, gts)
    assert perfect["mAP"] == pytest.approx(1.0)
    preds = [
        [
            MapElement("divider", _line(50.0), 0.95),  # a false positive, scored highest
            MapElement("divider", _line(0.0), 0.9),  # exact
            MapElement("divider", _line(3.5 + 0.75), 0.8),  # 0.75 m off: a miss at 0.5 m, a hit from 1.0 m
        ]
    ]
    out = map_ap(preds, [[g for g in gts[0] if g.label == "divider"]])
    assert out["AP_divider@0.5"] == pytest.approx(0.25)
    assert out["AP_divider@1.0"] == pytest.approx(2 / 3)
    assert out["AP_divider@1.5"] == pytest.approx(2 / 3)
    assert out["AP_divider"] == pytest.approx((0.25 + 2 / 3 + 2 / 3) / 3)
    assert math.isnan(out["AP_boundary"]) and out["mAP"] == pytest.approx(out["AP_divider"])


def test_map_matching_is_one_to_one_and_per_sample():
    gt = [[MapElement("divider", _line(0.0))], []]
    duplicate = [[MapElement("divider", _line(0.0), 0.9), MapElement("divider", _line(0.1), 0.8)], []]
    assert map_ap(duplicate, gt)["AP_divider@0.5"] == pytest.approx(1.0)  # the duplicate ranks below the TP
    assert map_ap(duplicate, gt, thresholds=(0.5,))["AP_divider"] == pytest.approx(1.0)
    duplicate_first = [[MapElement("divider", _line(0.1), 0.9), MapElement("divider", _line(0.0), 0.8)], []]
    # The best-scored one takes the ground truth; the exact one comes second and is a false positive.
    assert map_ap(duplicate_first, gt)["AP_divider@0.5"] == pytest.approx(1.0)
    other_sample = [[], [MapElement("divider", _line(0.0), 0.9)]]
    assert map_ap(other_sample, gt)["AP_divider"] == 0.0


def test_hungarian_matching_beats_greedy():
    pred = np.array([[0.0, 0.0], [1.2, 0.0]])
    gt = np.array([[0.3, 0.0], [-0.6, 0.0]])
    assert sorted(match_by_distance(pred, gt, 1.0)) == [(0, 1), (1, 0)]
    assert match_by_distance(pred, gt[:0], 1.0) == []
    assert match_by_distance(np.array([[0.0, 0.0]]), np.array([[1.5, 0.0]]), 1.0) == []


def test_motion_metrics_on_matched_vehicles():
    t = np.arange(1, 13, dtype=float)
    future_a = np.stack([t * 2.0, np.zeros(12)], axis=-1)
    future_b = np.stack([-t * 1.0, np.full(12, 5.0)], axis=-1)
    good_mode = future_a + np.array([0.0, 0.5])  # 0.5 m beside the truth all along
    bad_mode = future_a * 0.5
    b_mode = future_b + np.stack([np.zeros(12), t * 0.25], axis=-1)  # drifts to 3 m at the end
    valid = np.ones((3, 12), bool)
    valid[1, 6:] = False  # b's truth ends after 6 steps: FDE at step 6
    sample = MotionSample(
        pred_centers=np.array([[0.2, 0.0], [0.0, 5.3], [30.0, 0.0], [10.0, 10.0]]),
        pred_labels=["car", "truck", "car", "pedestrian"],
        pred_modes=np.stack(
            [
                np.stack([bad_mode, good_mode]),
                np.stack([b_mode, b_mode]),
                np.stack([bad_mode, bad_mode]),
                np.stack([bad_mode, bad_mode]),
            ]
        ),
        gt_centers=np.array([[0.0, 0.0], [0.0, 5.0], [10.0, 10.0]]),
        gt_labels=["car", "bus", "pedestrian"],
        gt_futures=np.stack([future_a, future_b, future_a]),
        gt_valid=valid,
    )
    out = motion_metrics([sample])
    assert out["num_matched"] == 2  # the far car is unmatched; pedestrians are not scored
    ade_b = np.mean(t[:6] * 0.25)
    assert out["minADE"] == pytest.approx((0.5 + ade_b) / 2)
    assert out["minFDE"] == pytest.approx((0.5 + 6 * 0.25) / 2)
    assert out["MR"] == 0.0
    valid[1, 6:] = True  # with the whole truth, b ends 3 m off: a miss
    out = motion_metrics([sample])
    assert out["minFDE"] == pytest.approx((0.5 + 3.0) / 2) and out["MR"] == pytest.approx(0.5)
    assert math.isnan(motion_metrics([])["minADE"])
