"""Global augmentation: targets and extrinsics move together, the world stays put, a flip swaps
left and right, and perfect predictions stay perfect."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.vocabulary import CAN_BUS_FIELDS
from drivemamba.model.drivemamba import example_frame
from drivemamba.train.losses import DriveMambaLoss, FrameTargets
from drivemamba.train.trainer import GlobalAugmentation, augment, augment_batch, ego_transform

CFG = DriveMambaConfig.variant("test", num_layers=1)
CAN = {name: i for i, name in enumerate(CAN_BUS_FIELDS)}


def item(seed: int = 0) -> tuple[dict, FrameTargets]:
    frame = {k: v[0] for k, v in example_frame(CFG, 1, seed=seed).items()}
    frame["can_bus"] = torch.tensor([10.0, 9.8, 2.0, 0.5, 0.3, 0.1, 0.05])
    frame["command"] = torch.tensor(0)
    g = torch.Generator().manual_seed(seed)
    n = 4
    yaw = torch.rand(n, generator=g) * 2 * math.pi
    boxes = torch.cat(
        [
            torch.rand(n, 3, generator=g) * 20 - 10,
            torch.rand(n, 3, generator=g) + 1,
            yaw.sin()[:, None],
            yaw.cos()[:, None],
            torch.randn(n, 2, generator=g),
        ],
        dim=1,
    )
    targets = FrameTargets(
        boxes=boxes,
        labels=torch.arange(n),
        motion=torch.randn(n, CFG.motion_steps, 2, generator=g).cumsum(1),
        motion_valid=torch.ones(n, CFG.motion_steps, dtype=torch.bool),
        map_points=torch.rand(3, 20, 2, generator=g) * 20 - 10,
        map_labels=torch.tensor([0, 1, 2]),
        ego_future=torch.stack([torch.arange(1, 7) * 2.0, torch.arange(1, 7) * 0.3], dim=-1),
        ego_future_valid=torch.ones(6, dtype=torch.bool),
        depth=torch.rand(CFG.num_cameras, CFG.image_height, CFG.image_width, generator=g),
    )
    return frame, targets


def to_global(frame: dict, xy: torch.Tensor) -> torch.Tensor:
    pose = frame["ego_to_global"].double()
    return xy.double() @ pose[:2, :2].T + pose[:2, 3]


def pixels(frame: dict, xyz: torch.Tensor) -> torch.Tensor:
    """Ego points [N, 3] -> pixel coordinates [Ncam, N, 2] in each camera."""
    ego_to_cam = torch.linalg.inv(frame["cam_to_ego"].double())
    cam = torch.einsum("cij,nj->cni", ego_to_cam[:, :3, :3], xyz.double()) + ego_to_cam[:, None, :3, 3]
    uvw = torch.einsum("cij,cnj->cni", frame["intrinsics"].double(), cam)
    return uvw[..., :2] / uvw[..., 2:]


@pytest.mark.parametrize("flip", [False, True])
def test_targets_and_cameras_move_together_and_the_world_stays_put(flip):
    frame, targets = item()
    a = ego_transform(0.4, (1.5, -2.0), flip)
    new_frame, moved = augment(frame, targets, a)
    # every target is where it was in the world, and in the same pixels of every camera
    for before, after in ((targets.boxes[:, :2], moved.boxes[:, :2]), (targets.ego_future, moved.ego_future)):
        torch.testing.assert_close(to_global(new_frame, after), to_global(frame, before), atol=1e-4, rtol=0)
    flat = lambda t: t.map_points.reshape(-1, 2)  # noqa: E731
    torch.testing.assert_close(to_global(new_frame, flat(moved)), to_global(frame, flat(targets)), atol=1e-4, rtol=0)
    np.testing.assert_allclose(
        pixels(new_frame, moved.boxes[:, :3]).numpy(), pixels(frame, targets.boxes[:, :3]).numpy(), atol=1e-3
    )
    # headings and velocities turn (and mirror) with the frame; sizes, z and depth stay
    yaw_before = torch.atan2(targets.boxes[:, 6], targets.boxes[:, 7])
    yaw_after = torch.atan2(moved.boxes[:, 6], moved.boxes[:, 7])
    expected = (-yaw_before if flip else yaw_before) + 0.4
    torch.testing.assert_close(torch.remainder(yaw_after - expected + math.pi, 2 * math.pi) - math.pi, 0 * expected)
    assert torch.equal(moved.boxes[:, 2:6], targets.boxes[:, 2:6]) and moved.depth is targets.depth
    speed = lambda v: v.norm(dim=-1)  # noqa: E731
    torch.testing.assert_close(speed(moved.boxes[:, 8:10]), speed(targets.boxes[:, 8:10]))
    torch.testing.assert_close(speed(moved.motion), speed(targets.motion))
    assert torch.equal(new_frame["images"], frame["images"])


def test_a_flip_swaps_left_and_right():
    frame, targets = item()
    new_frame, moved = augment(frame, targets, ego_transform(0.0, flip=True))
    assert int(new_frame["command"]) == 1  # right -> left
    can, new_can = frame["can_bus"], new_frame["can_bus"]
    for name in ("velocity_y", "accel_y", "yaw_rate", "steering"):
        assert float(new_can[CAN[name]]) == pytest.approx(-float(can[CAN[name]]))
    for name in ("speed", "velocity_x", "accel_x"):
        assert float(new_can[CAN[name]]) == pytest.approx(float(can[CAN[name]]))
    torch.testing.assert_close(moved.ego_future[:, 1], -targets.ego_future[:, 1])
    again, back = augment(new_frame, moved, ego_transform(0.0, flip=True))
    assert int(again["command"]) == 0
    torch.testing.assert_close(back.boxes, targets.boxes)
    torch.testing.assert_close(again["cam_to_ego"], frame["cam_to_ego"])


def test_a_rotation_turns_the_ego_velocity_and_keeps_straight():
    frame, targets = item()
    frame["command"] = torch.tensor(2)
    new_frame, _ = augment(frame, targets, ego_transform(math.pi / 2))
    can = new_frame["can_bus"]
    assert int(new_frame["command"]) == 2
    assert float(can[CAN["velocity_x"]]) == pytest.approx(-2.0, abs=1e-5)
    assert float(can[CAN["velocity_y"]]) == pytest.approx(9.8, abs=1e-5)
    assert float(can[CAN["yaw_rate"]]) == pytest.approx(0.1)


def test_perfect_predictions_stay_perfect_and_batches_are_seeded():
    frame, targets = item()
    batch = {"frame": {k: v[None] for k, v in frame.items()}, "targets": [targets], "meta": [{}]}
    first = augment_batch(batch, GlobalAugmentation(), torch.Generator().manual_seed(7))
    second = augment_batch(batch, GlobalAugmentation(), torch.Generator().manual_seed(7))
    assert torch.equal(first["frame"]["cam_to_ego"], second["frame"]["cam_to_ego"])
    assert not torch.equal(first["frame"]["cam_to_ego"], batch["frame"]["cam_to_ego"])
    moved = first["targets"][0]
    na, nm = CFG.num_agent_queries, CFG.num_map_instances
    out = {
        "boxes": torch.zeros(1, na, 10),
        "agent_logits": torch.full((1, na, len(CFG.detection_classes)), -12.0),
        "motion": torch.zeros(1, na, CFG.motion_modes, CFG.motion_steps, 2),
        "motion_logits": torch.zeros(1, na, CFG.motion_modes),
        "map_points": torch.zeros(1, nm, CFG.map_points, 2),
        "map_logits": torch.full((1, nm, len(CFG.map_classes)), -12.0),
    }
    out["boxes"][..., 3:6] = 1.0
    out["boxes"][0, :4] = moved.boxes
    out["agent_logits"][0, torch.arange(4), moved.labels] = 12.0
    out["motion"][0, :4, 0] = moved.motion
    out["plan_commanded"] = moved.ego_future[None]
    _, terms = DriveMambaLoss(CFG)(out, [moved])
    assert float(terms["det_box"]) < 1e-4 and float(terms["plan_reg"]) < 1e-5 and float(terms["motion_reg"]) < 1e-5
