"""The evaluation of a model's answers (``eval/evaluate.py``) and ``drivemamba eval`` of a model,
on a small generated folder (conftest's ``eval_drive_folder``: two synth_train and two synth_val
scenes at the test variant's image size)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivemamba.core.schemas import FrameResult
from drivemamba.core.vocabulary import DETECTION_CLASSES, MAP_CLASSES
from drivemamba.data.dataset import DriveLogDataset
from drivemamba.eval.evaluate import detection_submission, evaluate_results


@pytest.fixture(scope="module")
def folder(eval_drive_folder):
    return eval_drive_folder


@pytest.fixture(scope="module")
def val_set(folder):
    return DriveLogDataset(folder, split="synth_val", width=160, height=64)


def ground_truth_answers(dataset: DriveLogDataset) -> dict[str, FrameResult]:
    """The ground truth written as the server writes its answers (every score 1)."""
    answers = {}
    for index, token in enumerate(dataset.samples):
        item = dataset.item_without_images(index)
        targets = item["targets"]
        boxes, motion = targets["boxes"].astype(np.float64), targets["motion"].astype(np.float64)
        detections = [
            {
                "query": j,
                "label": DETECTION_CLASSES[label],
                "score": 1.0,
                "center": box[:3].tolist(),
                "size": box[3:6].tolist(),
                "yaw": math.atan2(box[6], box[7]),
                "velocity": box[8:10].tolist(),
                "forecast": [{"mode": 0, "probability": 1.0, "trajectory": (box[None, :2] + motion[j]).tolist()}],
            }
            for j, (box, label) in enumerate(zip(boxes, targets["labels"].tolist(), strict=True))
        ]
        elements = zip(targets["map_points"], targets["map_labels"].tolist(), strict=True)
        map_elements = [
            {"query": j, "label": MAP_CLASSES[c], "score": 1.0, "points": p.tolist()}
            for j, (p, c) in enumerate(elements)
        ]
        answers[token] = FrameResult.model_validate(
            {
                "stream_id": "ground-truth",
                "frame_index": index,
                "timestamp": item["meta"]["timestamp"],
                "memory": {"frames": 0, "reset": False},
                "detections": detections,
                "map": map_elements,
                "plan": {"command": "straight", "trajectory": targets["ego_future"].tolist(), "step_s": 0.5},
                "timing_ms": {"decode": 0, "queue": 0, "inference": 0, "postprocess": 0, "total": 0},
                "batch_size": 1,
                "model": {"name": "ground truth", "version": "-", "runtime": "-"},
            }
        )
    return answers


def test_ground_truth_as_answers_scores_perfectly(val_set):
    metrics = evaluate_results(ground_truth_answers(val_set), val_set)
    assert metrics["samples"] == 8 and len(metrics["scenes"]) == 2
    detection = metrics["detection"]
    assert detection["mAP"] == pytest.approx(1.0) and detection["NDS"] == pytest.approx(1.0, abs=1e-4)
    assert all(error < 1e-3 for error in detection["tp_errors"].values()), detection["tp_errors"]
    assert metrics["map"]["mAP"] == 1.0
    motion = metrics["motion"]
    assert motion["num_matched"] > 0 and motion["minADE"] < 1e-3 and motion["MR"] == 0.0
    assert metrics["planning"]["L2_avg"] == 0.0 and metrics["planning"]["col_avg"] == 0.0


def test_the_submission_holds_global_boxes_and_a_shifted_answer_scores_less(val_set):
    from drivemamba.eval.metrics import ground_truth_results

    answers = ground_truth_answers(val_set)
    submission = detection_submission(answers, val_set)
    assert set(submission["meta"]) >= {"use_camera", "use_lidar"} and set(submission["results"]) == set(answers)
    truth = ground_truth_results(val_set.nusc, "synth_val")
    for token, boxes in truth.items():  # the devkit's kept boxes are among ours, in the global frame
        ours = np.array([b["translation"] for b in submission["results"][token]])
        for box in boxes:
            assert np.linalg.norm(ours - box["translation"], axis=1).min() < 1e-3
    for answer in answers.values():  # 3 m to the left of where they are: beyond the devkit's 2 m threshold
        for detection in answer.detections:
            detection.center[1] += 3.0
    shifted = evaluate_results(answers, val_set)["detection"]
    assert shifted["mAP"] < 0.5


def test_the_submission_ranks_each_detection_under_every_class(val_set):
    """Every box's true class scores 0.4 and a class the ground truth never holds 0.6: taking
    each detection's best class only submits no true box (mAP 0); the (detection, class) pairs
    rank each box under its true class too, best first, at most 500 per sample. (Not exactly
    mAP 1: the devkit's precision at full recall counts the lower-scored boxes of other classes
    put there after the last true one.)"""
    answers = ground_truth_answers(val_set)
    best_only = {}
    for token, answer in answers.items():
        for detection in answer.detections:
            detection.class_scores = {name: 0.01 for name in DETECTION_CLASSES}
            detection.class_scores |= {detection.label: 0.4, "trailer": 0.6}
            detection.label, detection.score = "trailer", 0.6
        best_only[token] = answer.model_copy(deep=True)
        for detection in best_only[token].detections:
            detection.class_scores = None
    assert evaluate_results(best_only, val_set)["detection"]["mAP"] == 0.0
    assert evaluate_results(answers, val_set)["detection"]["mAP"] > 0.98

    token, crowded = next((t, a) for t, a in answers.items() if a.detections)
    crowded.detections = crowded.detections * (500 // len(crowded.detections) + 1)  # > 500 pairs
    boxes = detection_submission({token: crowded}, val_set)["results"][token]
    scores = [b["detection_score"] for b in boxes]
    assert len(boxes) == 500 and scores == sorted(scores, reverse=True) and scores[0] == 0.6
    assert {b["attribute_name"] for b in boxes if b["detection_name"] == "barrier"} <= {""}


def test_answers_must_cover_whole_scenes(val_set):
    answers = ground_truth_answers(val_set)
    del answers[val_set.samples[1]]
    with pytest.raises(ValueError, match="scored whole"):
        evaluate_results(answers, val_set)


def test_eval_command_scores_a_model_beside_the_baselines(folder, tmp_path, capsys):
    from drivemamba.cli import main

    out = tmp_path / "metrics.json"
    argv = ["eval", "--variant", "test", "--seed", "0", "--data", str(folder), "--split", "test"]
    assert main([*argv, "--out", str(out), "--baseline-epochs", "5", "--threads", "1", "--no-progress"]) == 0
    text = capsys.readouterr().out
    for row in ("expert (GT)", "constant velocity", "AD-MLP", "test-random-0", "ms/frame", "samples around"):
        assert row in text
    report = json.loads(out.read_text())
    assert report["split"] == "synth_val" and report["model"]["name"] == "test-random-0"
    metrics = report["metrics"]
    assert metrics["samples"] == 8 and set(metrics) >= {"detection", "map", "motion", "planning", "planning_events"}
    assert 0.0 <= metrics["detection"]["NDS"] <= 1.0 and metrics["planning"]["L2_avg"] > 0.0
    assert report["latency_ms"]["total"]["frames"] == 8 and report["latency_ms"]["inference"]["mean"] > 0
    assert report["baselines"]["val_samples"] == 8


@pytest.fixture(scope="module")
def held_out_folder(tmp_path_factory):
    """Two generated scenes of 4 keyframes, both held out (synth_val): no synth_train of its own."""
    from drivemamba.data.generate import GenerateOptions, generate

    out = tmp_path_factory.mktemp("held-out")
    generate(out, 2, GenerateOptions(seed=1, num_keyframes=4, width=160, height=64, val_every=1))
    return out


def test_a_held_out_folder_is_scored_beside_baselines_trained_on_another(folder, held_out_folder, tmp_path, capsys):
    from drivemamba.cli import main
    from drivemamba.eval.baselines import baseline_table

    argv = ["eval", "--variant", "test", "--seed", "0", "--data", str(held_out_folder), "--baseline-epochs", "5"]
    argv += ["--threads", "1", "--no-progress"]
    assert main(argv) == 2  # nothing to train the baselines on: said before the model runs
    assert "--baseline-train-data" in capsys.readouterr().err
    assert main([*argv, "--baseline-train-data", str(held_out_folder)]) == 2
    assert "no synth_train scenes" in capsys.readouterr().err

    out = tmp_path / "metrics.json"
    assert main([*argv, "--baseline-train-data", str(folder), "--out", str(out)]) == 0
    assert f"synth_train samples of {folder}" in capsys.readouterr().out
    report = json.loads(out.read_text())  # the whole report
    assert set(report) >= {"model", "data", "split", "metrics", "latency_ms", "baselines"}
    assert report["data"] == str(held_out_folder) and report["metrics"]["samples"] == 8
    baselines = report["baselines"]
    assert baselines["train_data"] == str(folder)
    assert baselines["train_samples"] == 8 and baselines["val_samples"] == 8  # folder's 2 training scenes, ours 2
    # AD-MLP is the one trained on folder's synth_train, scored on the held-out scenes.
    expected = baseline_table(str(held_out_folder), epochs=5, seed=0, train_root=str(folder))
    assert baselines["planning"]["AD-MLP"] == pytest.approx(expected["planning"]["AD-MLP"])
    assert baselines["planning"]["AD-MLP"] != pytest.approx(baselines["planning"]["constant velocity"])


def _planning_sample(speed: float, command: int, rng: np.random.Generator):
    from drivemamba.eval.baselines import PlanningSample
    from drivemamba.eval.metrics import MotionSample, Obstacles

    t = np.arange(1, 7) * 0.5
    future = np.stack([speed * t, {0: -0.4, 1: 0.4, 2: 0.0}[command] * t**2], axis=-1)
    past = np.stack([-speed * np.arange(4, 0, -1) * 0.5, np.zeros(4)], axis=-1)
    status = np.array([speed, speed, 0.0, rng.normal(0, 0.1), 0.0, 0.0, 0.0])
    empty = MotionSample(np.zeros((0, 2)), [], np.zeros((0, 1, 12, 2)), np.zeros((0, 2)), [], np.zeros((0, 12, 2)),
                         np.zeros((0, 12), bool))  # fmt: skip
    return PlanningSample(status, command, past, future, np.ones(6, bool), Obstacles.empty(6), empty)


def test_ad_mlp_stays_sane_for_a_command_its_small_training_set_never_saw():
    from drivemamba.eval.baselines import score_plan, train_ad_mlp

    rng = np.random.default_rng(3)
    train = [_planning_sample(float(rng.uniform(5, 15)), int(rng.integers(1, 3)), rng) for _ in range(24)]  # no 0
    unseen = [_planning_sample(float(rng.uniform(5, 15)), 0, rng) for _ in range(8)]
    seen = [_planning_sample(float(rng.uniform(5, 15)), 2, rng) for _ in range(8)]
    predict = train_ad_mlp(train, epochs=100, seed=0)
    plan = predict(unseen)
    assert np.isfinite(plan).all() and np.abs(plan).max() < 3 * 15 * 3  # within 3x the fastest 3 s drive
    unseen_l2, seen_l2 = score_plan(plan, unseen)["L2_avg"], score_plan(predict(seen), seen)["L2_avg"]
    assert unseen_l2 < min(seen_l2 + 3.0, 5.0), (unseen_l2, seen_l2)  # a few metres off, not a kilometre
