"""Drive logs in nuScenes format: the devkit loads them, DetectionEval scores them, and the
generator is deterministic, resumable and reachable from the command line."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivemamba.cli import main
from drivemamba.core.rig import camera_rig
from drivemamba.core.vocabulary import CAMERAS, CAN_BUS_FIELDS
from drivemamba.data import nuscenes_format as nf
from drivemamba.data.generate import GenerateOptions, generate

OPTIONS = GenerateOptions(seed=7, num_keyframes=5, scenarios=("highway", "merge"), val_every=2)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("drive")
    argv = [
        "data",
        "generate",
        "--out",
        str(out),
        "--scenes",
        "2",
        "--frames",
        "5",
        "--seed",
        "7",
        "--scenarios",
        "highway,merge",
        "--val-every",
        "2",
        "--no-progress",
    ]
    assert main(argv) == 0
    return out


@pytest.fixture(scope="module")
def nusc(folder):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=nf.VERSION, dataroot=str(folder), verbose=False)


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.md5(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and "_work" not in p.parts
    }


def test_the_devkit_loads_the_folder(nusc, folder):
    assert len(nusc.scene) == 2 and len(nusc.sample) == 10
    splits = json.loads((folder / nf.VERSION / "splits.json").read_text())
    assert splits == {"synth_train": ["scene-0000"], "synth_val": ["scene-0001"]}
    for scene in nusc.scene:
        sample = nusc.get("sample", scene["first_sample_token"])
        count = 1
        while sample["next"]:
            sample = nusc.get("sample", sample["next"])
            count += 1
        assert count == scene["nbr_samples"] == 5
        assert set(sample["data"]) == {*CAMERAS, "LIDAR_TOP"}
    rig = {c.name: c for c in camera_rig()}
    for sd in nusc.sample_data:
        if sd["channel"] in rig:
            calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            assert np.allclose(calib["camera_intrinsic"], rig[sd["channel"]].intrinsics)
            image = cv2.imread(str(folder / sd["filename"]))
            assert image.shape == (sd["height"], sd["width"], 3)
    assert all(ann["num_lidar_pts"] >= 0 and len(ann["attribute_tokens"]) <= 1 for ann in nusc.sample_annotation)
    assert any(ann["num_lidar_pts"] > 0 for ann in nusc.sample_annotation)


def test_boxes_through_the_devkit_land_on_their_depth(nusc, folder):
    """The devkit's own box transform (ego pose + calibrated_sensor) puts every well-visible
    box where the written depth map sees a surface of that box."""
    from nuscenes.utils.geometry_utils import view_points

    depth_files = json.loads((folder / nf.VERSION / "depth.json").read_text())
    checked = 0
    for sd in nusc.sample_data:
        if sd["channel"] not in CAMERAS:
            continue
        depth = cv2.imread(str(folder / depth_files["files"][sd["token"]]), cv2.IMREAD_UNCHANGED) / nf.DEPTH_SCALE
        _, boxes, intrinsic = nusc.get_sample_data(sd["token"])
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            if box.center[2] < 1.0 or ann["num_lidar_pts"] < 30:
                continue
            u, v = view_points(box.center[:, None], np.array(intrinsic), normalize=True)[:2, 0]
            if not (0 <= u < sd["width"] and 0 <= v < sd["height"]):
                continue
            seen = depth[int(v), int(u)]
            assert 0 < seen <= box.center[2] + 0.02  # the box's surface or something in front of it
            if ann["visibility_token"] == "4":  # fully visible: it is this box's surface
                assert seen >= box.center[2] - max(box.wlh[:2]) / 2 * 1.01 - 0.02
                checked += 1
    assert checked >= 3


def test_detection_eval_scores_ground_truth_perfectly_and_shuffled_boxes_low(nusc):
    from drivemamba.eval.metrics import detection_metrics, ground_truth_results

    for split in nf.SPLIT_NAMES:
        results = ground_truth_results(nusc, split)
        metrics = detection_metrics(nusc, results, split)
        assert metrics["mAP"] >= 0.99 and metrics["NDS"] >= 0.99, (split, metrics)
        tokens = list(results)
        shuffled = {
            t: [dict(b, sample_token=t) for b in results[s]]
            for t, s in zip(tokens, tokens[2:] + tokens[:2], strict=True)
        }
        assert detection_metrics(nusc, shuffled, split)["mAP"] < 0.3


def test_extra_files_cover_every_sample(nusc, folder):
    version = folder / nf.VERSION
    load = lambda name: json.loads((version / f"{name}.json").read_text())  # noqa: E731
    can_bus, command, ego_future = load("can_bus"), load("command"), load("ego_future")
    agent_future, map_vectors = load("agent_future"), load("map_vectors")
    assert can_bus["fields"] == list(CAN_BUS_FIELDS)
    for sample in nusc.sample:
        token = sample["token"]
        assert len(can_bus["samples"][token]) == len(CAN_BUS_FIELDS)
        future = np.array(ego_future["samples"][token]["trajectory"])
        assert future.shape == (6, 2) and all(ego_future["samples"][token]["valid"])
        assert future[0, 0] > 0  # it moves forward
        assert command["samples"][token] == nf.driving_command(future, np.ones(6, bool))
        for element in map_vectors["samples"][token]:
            points = np.array(element["points"])
            assert element["label"] in ("divider", "boundary", "ped_crossing")
            assert np.all(np.abs(points[:, 0]) <= 30.001) and np.all(np.abs(points[:, 1]) <= 15.001)
        for ann_token in sample["anns"]:
            assert np.array(agent_future["annotations"][ann_token]["trajectory"]).shape == (12, 2)
    assert sum(len(v) for v in map_vectors["samples"].values()) > 0
    # An agent's future starts next to where its box is now (0.5 s later).
    ann = next(a for a in nusc.sample_annotation if all(agent_future["annotations"][a["token"]]["valid"]))
    sample = nusc.get("sample", ann["sample_token"])
    pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
    yaw = 2 * np.arctan2(pose["rotation"][3], pose["rotation"][0])
    now = nf.world_to_ego_xy(np.array(ann["translation"][:2]), np.array(pose["translation"][:2]), yaw)
    first = np.array(agent_future["annotations"][ann["token"]]["trajectory"][0])
    assert np.linalg.norm(first - now) < 20.0


def test_generation_is_deterministic_and_resumes(folder, tmp_path):
    """Regenerating under the same seed gives the same bytes, also in parallel and when resumed
    after an interruption; other options for a started folder are refused."""
    again = tmp_path / "again"
    generate(again, 2, OPTIONS, workers=2)  # the same, scenes built in two processes
    assert _digest(again) == _digest(folder)
    with pytest.raises(ValueError, match="other options"):
        generate(again, 2, GenerateOptions(seed=8, num_keyframes=5, scenarios=("highway", "merge")))
    # A scene whose images were written but whose fragment was not is redone identically.
    (again / "_work" / "scene-0001.json").unlink()
    next((again / "samples" / "CAM_FRONT").glob("scene-0001*")).write_bytes(b"broken")
    generate(again, 2, OPTIONS)
    assert _digest(again) == _digest(folder)


def test_events_are_counted_per_split(folder, capsys):
    events = json.loads((folder / nf.VERSION / "events.json").read_text())
    assert set(events) == {"scene-0000", "scene-0001"}
    assert {e["split"] for e in events.values()} == set(nf.SPLIT_NAMES)
    assert all(e["scenario"] in ("highway", "merge") for e in events.values())
