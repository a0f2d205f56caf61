"""``drivemamba replay`` against a real server (the ``test`` variant, random weights, seed 0):
two scenes on two streams give the answers and the metrics that the offline evaluation gives
in process on the same data; a damaged camera file is reported and the other scene goes on."""

from __future__ import annotations

import json
import math
import shutil

import cv2
import numpy as np
import pytest

from drivemamba.cli import main
from drivemamba.data.dataset import DriveLogDataset
from drivemamba.data.drives import drives
from drivemamba.engine.models import load_runtime
from drivemamba.eval.evaluate import MAX_BOXES_PER_SAMPLE, evaluate_results
from drivemamba.eval.offline import predict
from drivemamba.server.settings import ServerSettings

FLAGS = {"--variant": "test", "--seed": "0", "--threads": "1", "--warmup-frames": "1"}


@pytest.fixture(scope="module")
def server(tmp_path_factory, running_server):
    with running_server(tmp_path_factory.mktemp("server"), FLAGS) as (base, _):
        yield base


def _assert_same(a, b, path="metrics"):
    """Equal structure; numbers equal within float tolerance (NaN equals NaN)."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for key in a:
            _assert_same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), path
    elif isinstance(a, int | float) and not isinstance(a, bool):
        assert b == pytest.approx(a, rel=1e-6, abs=1e-9), path
    else:
        assert a == b, path


def test_replay_gives_the_offline_evaluations_answers_and_metrics(server, eval_drive_folder, tmp_path, capsys):
    out = tmp_path / "replay"
    argv = ["replay", "--server", server, "--data", str(eval_drive_folder), "--split", "test"]
    assert main([*argv, "--scenes", "2", "--streams", "2", "--out", str(out), "--no-progress"]) == 0
    assert "2 scenes (8 of 8 frames answered)" in capsys.readouterr().out
    report = json.loads((out / "metrics.json").read_text())
    assert report["errors"] == [] and report["resets"]["count"] == 0 and report["left_out_scenes"] == []
    assert report["latency_ms"]["client"]["frames"] == 8

    # The same scenes offline: the same weights (the server's load_runtime), the same bytes.
    runtime = load_runtime(ServerSettings(variant="test", seed=0, threads=1))
    dataset = DriveLogDataset(eval_drive_folder, split="synth_val", width=160, height=64)
    offline = predict(runtime, drives(dataset), progress=False)
    _assert_same(evaluate_results(offline.results, dataset), report["metrics"])

    replayed = json.loads((out / "results.json").read_text())
    assert set(replayed["results"]) == set(offline.results)
    for token, answer in offline.results.items():
        served = replayed["results"][token]
        assert served["memory"]["frames"] == answer.memory.frames
        _assert_same(answer.plan.trajectory, served["plan"]["trajectory"], "plan")
        _assert_same([d.score for d in answer.detections], [d["score"] for d in served["detections"]], "scores")

    submission = json.loads((out / "submission.json").read_text())
    assert set(submission["results"]) == set(offline.results)
    pairs = runtime.config.num_agent_queries * len(runtime.config.detection_classes)  # (query, class)
    assert all(len(boxes) == min(pairs, MAX_BOXES_PER_SAMPLE) for boxes in submission["results"].values())
    picture = cv2.imread(str(out / f"replay_{report['metrics']['scenes'][0]}.png"))
    assert picture is not None and picture.shape[0] > 64 * 2 and picture.shape[1] >= 4 * 160


def test_replay_reports_a_refused_frame_and_keeps_going(server, eval_drive_folder, tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(eval_drive_folder, data, ignore=shutil.ignore_patterns("_work", "depth"))
    dataset = DriveLogDataset(data, split="synth_val", width=160, height=64)
    damaged = dataset.nusc.get("sample", dataset.samples[1])  # the first scene's second frame
    path = data / dataset.nusc.get("sample_data", damaged["data"]["CAM_FRONT"])["filename"]
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a truncated JPEG: the header still reads

    out = tmp_path / "replay"
    argv = ["replay", "--server", server, "--data", str(data), "--split", "synth_val", "--rate", "real"]
    assert main([*argv, "--streams", "2", "--out", str(out), "--no-progress"]) == 1
    captured = capsys.readouterr()
    assert "errors: 1" in captured.err and "frame 1" in captured.err and "corrupt" in captured.err
    report = json.loads((out / "metrics.json").read_text())
    first, second = (d.scene_name for d in drives(dataset))
    assert report["frames"] == {"sent": 8, "answered": 7}  # the frames after the refused one were answered
    assert report["left_out_scenes"] == [first] and report["metrics"]["scenes"] == [second]
    assert report["resets"]["count"] == 0  # a refused frame changes nothing: the stream kept its memory
    assert report["wall_s"] >= 1.5  # real rate: a scene's 4 frames span 1.5 s of recording
    assert report["rendering"].endswith(f"replay_{second}.png")  # a scene answered in full is the one shown
    assert np.isfinite(report["metrics"]["planning"]["L2_avg"])


def test_replay_of_an_empty_split_names_the_splits_the_folder_has(server, eval_drive_folder, tmp_path, capsys):
    data = tmp_path / "train-only"
    shutil.copytree(eval_drive_folder, data)
    splits = data / "v1.0-drivemamba" / "splits.json"
    held_out = json.loads(splits.read_text())
    splits.write_text(json.dumps({"synth_train": held_out["synth_train"], "synth_val": []}))
    argv = ["replay", "--server", server, "--data", str(data), "--split", "test", "--out", str(tmp_path / "out")]
    assert main([*argv, "--no-progress"]) == 2
    captured = capsys.readouterr()
    assert "no scenes to replay in split 'test'" in captured.err
    assert "synth_train (2 scenes), synth_val (0 scenes)" in captured.err
    assert "frame/s" not in captured.err and "|" not in captured.err  # no progress bar
