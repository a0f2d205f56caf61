"""The torch Dataset over a drive-log folder: the model's frame contract, targets, and the
fallbacks that a real nuScenes folder (no extra files) takes."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from drivemamba.core.vocabulary import DETECTION_CLASSES
from drivemamba.data import nuscenes_format as nf
from drivemamba.data.dataset import DriveLogDataset, StreamBatchSampler
from drivemamba.data.generate import GenerateOptions, generate
from drivemamba.train.trainer import collate_frames

OPTIONS = GenerateOptions(seed=3, num_keyframes=4, scenarios=("highway", "roundabout", "exit"), val_every=3)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("drive")
    generate(out, 3, OPTIONS)
    return out


@pytest.fixture(scope="module")
def dataset(folder):
    return DriveLogDataset(folder, load_depth=True)


def test_items_follow_the_models_frame_contract(dataset):
    from drivemamba.core.config import DriveMambaConfig
    from drivemamba.core.contract import frame_spec

    cfg = DriveMambaConfig(image_height=dataset.height, image_width=dataset.width)
    batch = collate_frames([dataset[0], dataset[1]])
    for spec in frame_spec(cfg):
        tensor = batch["frame"][spec.name]
        assert tuple(tensor.shape) == spec.concrete_shape(2), spec.name
        assert str(tensor.dtype) == f"torch.{spec.dtype}", spec.name
    assert len(batch["targets"]) == 2 and batch["meta"][0]["sample_token"] == dataset.samples[0]


def test_items_come_in_scene_order_with_time_deltas(dataset):
    assert len(dataset) == 12 and len(dataset.scene_ranges) == 3
    names = []
    for start, end in dataset.scene_ranges:
        items = [dataset[i] for i in range(start, end)]
        assert [it["meta"]["first_in_scene"] for it in items] == [True, False, False, False]
        assert [float(it["frame"]["time_delta"]) for it in items] == [0.0, 0.5, 0.5, 0.5]
        assert np.all(np.diff([it["meta"]["timestamp"] for it in items]) > 0)
        names.append(items[0]["meta"]["scene_name"])
    assert names == sorted(names)
    train = DriveLogDataset(dataset.dataroot, split="synth_train", nusc=dataset.nusc)
    val = DriveLogDataset(dataset.dataroot, split="synth_val", nusc=dataset.nusc)
    assert len(train) == 8 and len(val) == 4


def test_targets_agree_with_the_devkit_and_the_next_frame(dataset):
    nusc = dataset.nusc
    item, following = dataset[4], dataset[5]
    targets = item["targets"]
    boxes = targets["boxes"]
    assert len(boxes) > 0
    # The devkit's own transform into LIDAR_TOP (our lidar: ego axes, 1.84 m up).
    sample = nusc.get("sample", item["meta"]["sample_token"])
    _, devkit_boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    devkit_centers = np.array([b.center + np.array([0, 0, nf.LIDAR_HEIGHT_M]) for b in devkit_boxes])
    for box in boxes:
        assert np.min(np.linalg.norm(devkit_centers - box[:3], axis=1)) < 1e-4
        assert box[6] ** 2 + box[7] ** 2 == pytest.approx(1.0, abs=1e-5)
    assert all(
        DETECTION_CLASSES[i] in ("car", "truck", "bus", "barrier", "traffic_cone", "pedestrian")
        for i in targets["labels"].tolist()
    )
    # The ego future's first waypoint is where the next frame's ego is.
    relative = np.linalg.inv(item["frame"]["ego_to_global"]) @ following["frame"]["ego_to_global"]
    assert np.allclose(targets["ego_future"][0], relative[:2, 3], atol=1e-3)
    # Motion targets are relative to the box centre: a moving box's first step is its velocity x 0.5 s.
    moving = (np.hypot(boxes[:, 8], boxes[:, 9]) > 3) & targets["motion_valid"][:, 0]
    assert moving.any()
    steps = targets["motion"][moving, 0]
    assert np.allclose(steps, boxes[moving, 8:10] * 0.5, atol=1.0)
    depth = targets["depth"]
    assert depth.shape == (6, dataset.height, dataset.width) and depth.max() > 10 and depth.min() == 0
    assert targets["map_points"].shape[1:] == (20, 2) and len(targets["map_labels"]) == len(targets["map_points"])


def test_a_folder_without_the_extra_files_reads_like_real_nuscenes(folder, dataset, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(folder, bare, ignore=shutil.ignore_patterns("_work"))
    for name in ("can_bus", "command", "ego_future", "agent_future", "map_vectors", "depth"):
        (bare / nf.VERSION / f"{name}.json").unlink()
    plain = DriveLogDataset(bare)
    assert len(plain) == len(dataset)
    for i in range(len(plain)):
        ours, derived = dataset[i], plain[i]
        valid = derived["targets"]["ego_future_valid"]
        assert valid.sum() == 3 - i % 4  # the future ends with the scene
        assert np.allclose(derived["targets"]["ego_future"][valid], ours["targets"]["ego_future"][valid], atol=1e-3)
        speed_ours, speed_derived = float(ours["frame"]["can_bus"][0]), float(derived["frame"]["can_bus"][0])
        assert speed_derived == pytest.approx(speed_ours, rel=0.15, abs=1.0)
        assert len(derived["targets"]["map_points"]) == 0
        motion_valid = derived["targets"]["motion_valid"]
        both = motion_valid & ours["targets"]["motion_valid"]
        assert np.allclose(derived["targets"]["motion"][both], ours["targets"]["motion"][both], atol=1e-3)
    assert np.array_equal(plain[0]["frame"]["images"], dataset[0]["frame"]["images"])


def test_images_are_resized_with_their_intrinsics(folder, dataset):
    small = DriveLogDataset(folder, width=176, height=64, nusc=dataset.nusc)
    big, little = dataset[0]["frame"], small[0]["frame"]
    assert little["images"].shape == (6, 3, 64, 176)
    assert np.allclose(little["intrinsics"][:, :2], big["intrinsics"][:, :2] / 2, atol=1e-4)
    # Same picture, half the size: the mean colour of each camera barely changes.
    little_means, big_means = (x["images"].astype(np.float32).mean((2, 3)) for x in (little, big))
    assert np.allclose(little_means, big_means, atol=3.0)


def test_stream_batches_continue_each_stream(dataset):
    sampler = StreamBatchSampler(dataset, batch_size=2, seed=0)
    batches = list(sampler)
    assert len(batches) == len(sampler) == 4  # 3 scenes of 4 over 2 streams: the shorter stream has 4
    for b in range(2):
        stream = [batch[b] for batch in batches]
        assert np.all(np.diff(stream) == 1)  # consecutive frames of one scene
    assert len({i for batch in batches for i in batch}) == 8


def test_show_draws_cameras_boxes_and_the_birds_eye_view(folder, tmp_path, capsys):
    import cv2

    from drivemamba.cli import main
    from drivemamba.data.show import CLASS_COLOURS, EGO_FUTURE_COLOUR

    out = tmp_path / "sample.png"
    assert main(["data", "show", "--root", str(folder), "--out", str(out), "--sample", "5"]) == 0
    assert "wrote" in capsys.readouterr().out
    picture = cv2.imread(str(out))
    h, w = 128, 352
    assert picture.shape[0] == 2 * h and picture.shape[1] > 3 * w
    cameras, bev = picture[:, : 3 * w], picture[:, 3 * w :]
    car = np.all(np.abs(cameras.astype(int) - CLASS_COLOURS["car"]) < 40, axis=-1)
    assert car.sum() > 20  # box edges drawn in the camera panels
    future = np.all(bev == EGO_FUTURE_COLOUR, axis=-1)
    assert future.sum() > 20
    rows = np.nonzero(future)[0]
    assert rows.mean() < bev.shape[0] / 2  # the ego drives forward: up the picture


def test_a_torch_dataloader_streams_the_batches(dataset):
    loader = torch.utils.data.DataLoader(
        dataset, batch_sampler=StreamBatchSampler(dataset, batch_size=2, seed=1), collate_fn=collate_frames
    )
    batches = list(loader)
    assert len(batches) == 4
    assert batches[0]["frame"]["images"].shape == (2, 6, 3, dataset.height, dataset.width)
    assert all(meta["first_in_scene"] for meta in batches[0]["meta"])
    assert not any(meta["first_in_scene"] for meta in batches[1]["meta"])
