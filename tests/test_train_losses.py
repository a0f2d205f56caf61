"""The training losses: hand-made cases with known answers, matching invariance, point orders,
winner-takes-all, VAD's constraints, depth bins, and one backward through the ``test`` model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.geometry import resample_polyline
from drivemamba.model.drivemamba import DriveMamba, example_frame
from drivemamba.train.losses import (
    TERMS,
    DriveMambaLoss,
    FrameTargets,
    boundary_loss,
    collision_loss,
    depth_bins,
    direction_loss,
    point_orders,
    proposal_targets,
    resample_polylines,
)

CFG = DriveMambaConfig.variant("test", num_layers=1)  # one block: outputs without block prefixes
NA, NM, P = CFG.num_agent_queries, CFG.num_map_instances, CFG.map_points
MODES, STEPS, T = CFG.motion_modes, CFG.motion_steps, CFG.num_waypoints


def line(x0: float, x1: float, y: float, n: int = 20) -> torch.Tensor:
    return torch.stack([torch.linspace(x0, x1, n), torch.full((n,), y)], dim=-1)


def square(cx: float, cy: float, half: float, n: int = 20) -> torch.Tensor:
    corners = np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]])
    ring = np.concatenate([corners, corners[:1]])
    return torch.tensor(resample_polyline(ring, n), dtype=torch.float32)


def make_targets(seed: int = 0) -> FrameTargets:
    g = torch.Generator().manual_seed(seed)
    n = 3
    xy = torch.rand(n, 2, generator=g) * 40 - 20
    size = torch.tensor([[1.9, 4.5, 1.6], [2.5, 10.0, 3.0], [0.7, 0.7, 1.8]])
    yaw = torch.rand(n, 1, generator=g) * 2 * math.pi
    boxes = torch.cat([xy, torch.full((n, 1), -1.0), size, yaw.sin(), yaw.cos(), torch.randn(n, 2, generator=g)], 1)
    return FrameTargets(
        boxes=boxes,
        labels=torch.tensor([0, 3, 8]),
        motion=torch.randn(n, STEPS, 2, generator=g).cumsum(dim=1),
        motion_valid=torch.ones(n, STEPS, dtype=torch.bool),
        map_points=torch.stack([line(-20, 25, 5.0), square(10, -5, 2.0)]),
        map_labels=torch.tensor([0, 1]),
        ego_future=torch.stack([torch.arange(1, T + 1) * 2.0, torch.zeros(T)], dim=-1),
        ego_future_valid=torch.ones(T, dtype=torch.bool),
    )


def perfect_outputs(targets: list[FrameTargets]) -> dict[str, torch.Tensor]:
    """Predictions equal to the targets in queries 0..n-1, confident background elsewhere."""
    b = len(targets)
    g = torch.Generator().manual_seed(1)
    out = {
        "boxes": torch.cat([torch.rand(b, NA, 2, generator=g) * 80 - 40, torch.rand(b, NA, 8, generator=g) + 0.5], -1),
        "agent_logits": torch.full((b, NA, len(CFG.detection_classes)), -12.0),
        "motion": torch.randn(b, NA, MODES, STEPS, 2, generator=g),
        "motion_logits": torch.zeros(b, NA, MODES),
        "map_points": torch.rand(b, NM, P, 2, generator=g) * torch.tensor([60.0, 30.0]) - torch.tensor([30.0, 15.0]),
        "map_logits": torch.full((b, NM, len(CFG.map_classes)), -12.0),
        "plan": torch.zeros(b, CFG.num_commands, T, 2),
    }
    for i, t in enumerate(targets):
        n, m = len(t.labels), len(t.map_labels)
        out["boxes"][i, :n] = t.boxes
        out["agent_logits"][i, torch.arange(n), t.labels] = 12.0
        out["motion"][i, :n, 2] = t.motion  # mode 2 is right
        out["motion_logits"][i, :n, 2] = 12.0
        out["map_points"][i, :m] = resample_polylines(t.map_points, P)
        out["map_logits"][i, torch.arange(m), t.map_labels] = 12.0
        out["plan"][i, 2] = t.ego_future
    out["plan_commanded"] = out["plan"][:, 2]
    return out


def loss_terms(outputs, targets, cfg=CFG):
    total, terms = DriveMambaLoss(cfg)(outputs, targets)
    return total, {k: float(v) for k, v in terms.items()}


def test_perfect_predictions_give_about_zero_loss():
    targets = [make_targets(0), make_targets(1)]
    total, terms = loss_terms(perfect_outputs(targets), targets)
    assert set(terms) == set(TERMS)
    for name in ("det_box", "map_pts", "plan_reg", "motion_reg"):
        assert terms[name] < 1e-5, (name, terms[name])
    for name in ("det_cls", "map_cls", "motion_cls"):
        assert terms[name] < 1e-3, (name, terms[name])
    assert float(total) < 1e-2


def test_an_imperfect_prediction_costs_what_it_misses():
    targets = [make_targets(0)]
    out = perfect_outputs(targets)
    out["plan_commanded"] = out["plan_commanded"] + torch.tensor([0.5, 0.0])  # 0.5 m too far ahead
    out["boxes"][0, 0, 0] += 1.2  # one box 1.2 m off in x, of 3 boxes
    _, terms = loss_terms(out, targets)
    assert terms["plan_reg"] == pytest.approx(0.25, abs=1e-5)  # mean over x and y
    assert terms["det_box"] == pytest.approx(0.25 * 1.2 / 3, abs=1e-5)


def test_permuted_predictions_give_the_same_loss():
    targets = [make_targets(0), make_targets(1)]
    g = torch.Generator().manual_seed(3)
    out = perfect_outputs(targets)
    out = {k: v + 0.3 * torch.randn(v.shape, generator=g) for k, v in out.items()}  # noisy, not perfect
    out["boxes"][..., 3:6] = out["boxes"][..., 3:6].abs() + 0.1
    agent_perm, map_perm = torch.randperm(NA, generator=g), torch.randperm(NM, generator=g)
    permuted = dict(out)
    for name in ("boxes", "agent_logits", "motion", "motion_logits"):
        permuted[name] = out[name][:, agent_perm]
    for name in ("map_points", "map_logits"):
        permuted[name] = out[name][:, map_perm]
    total, terms = loss_terms(out, targets)
    total_p, terms_p = loss_terms(permuted, targets)
    assert terms["det_box"] > 0.01 and terms["map_pts"] > 0.01
    assert float(total_p) == pytest.approx(float(total), rel=1e-5)
    for name in TERMS:
        assert terms_p[name] == pytest.approx(terms[name], rel=1e-5, abs=1e-7), name


def test_the_best_point_order_picks_the_reversed_polyline_and_a_shifted_polygon():
    targets = [make_targets(0)]
    out = perfect_outputs(targets)
    out["map_points"][0, 0] = out["map_points"][0, 0].flip(0)  # the divider, drawn backwards
    ring = out["map_points"][0, 1, :-1]
    shifted = ring.roll(2, dims=0).flip(0)  # the crossing from another corner, the other way round
    out["map_points"][0, 1] = torch.cat([shifted, shifted[:1]])
    _, terms = loss_terms(out, targets)
    assert terms["map_pts"] < 1e-5
    # a shifted open polyline is not an equivalent order
    out["map_points"][0, 0] = out["map_points"][0, 0].roll(1, dims=0)
    _, terms = loss_terms(out, targets)
    assert terms["map_pts"] > 0.01


def test_point_orders_counts():
    open_line = resample_polylines(line(0, 10, 0)[None], 5)
    closed = resample_polylines(square(0, 0, 1)[None], 5)
    orders = point_orders(torch.cat([open_line, closed]))
    assert orders.shape == (2, 8, 5, 2)
    assert torch.equal(orders[0, 1], open_line[0].flip(0))
    distinct_closed = {tuple(o.flatten().round(decimals=4).tolist()) for o in orders[1]}
    assert len(distinct_closed) == 8  # 4 starting corners x 2 directions


def test_winner_takes_all_supervises_the_closest_mode_only():
    targets = [make_targets(0)]
    out = perfect_outputs(targets)
    truth = targets[0].motion[0]
    motion = out["motion"].clone()
    motion[0, 0] = truth + 5.0  # every mode 5 m off in x and y ...
    motion[0, 0, 4] = truth + 0.5  # ... except mode 4, 0.5 m off
    motion.requires_grad_(True)
    out["motion"] = motion
    out["motion_logits"][0, 0] = 0.0
    _, terms = DriveMambaLoss(CFG)(out, targets)
    n_agents = 3
    assert float(terms["motion_reg"]) == pytest.approx(0.2 * 0.5 / n_agents, rel=1e-5)
    assert float(terms["motion_cls"]) == pytest.approx(0.2 * math.log(MODES) / n_agents, rel=1e-3)
    total, _ = DriveMambaLoss(CFG)(out, targets)
    total.backward()
    grad = motion.grad[0, 0].abs().sum(dim=(-2, -1))
    assert grad[4] > 0 and torch.all(grad[torch.arange(MODES) != 4] == 0)


def test_collision_is_zero_far_away_and_positive_when_the_plan_runs_into_an_agent():
    plan = torch.stack([torch.arange(1, T + 1) * 2.0, torch.zeros(T)], dim=-1)[None]  # 2 m per step ahead
    valid = torch.ones(1, T, dtype=torch.bool)
    keep = torch.ones(1, 1, dtype=torch.bool)
    far = torch.tensor([30.0, 10.0]).expand(1, 1, T, 2)
    assert float(collision_loss(plan, valid, far, keep)) == 0.0
    parked = torch.tensor([8.0, 0.5]).expand(1, 1, T, 2)  # an agent parked in the plan's way
    hit = collision_loss(plan, valid, parked, keep)
    assert float(hit) > 0
    # by hand: steps 3, 4, 5 (x = 6, 8, 10) are within 3 m; |dx| = 2, 0, 2 -> 1, 3, 1; |dy| = 0.5 -> 1.0
    assert float(hit) == pytest.approx((1 + 3 + 1 + 3 * 1.0) / (2 * T))
    assert float(collision_loss(plan, valid, parked, ~keep)) == 0.0  # filtered out
    # the gradient pushes the plan away from the agent
    plan = plan.clone().requires_grad_(True)
    collision_loss(plan, valid, parked, keep).backward()
    assert plan.grad[0, 3, 1] > 0  # descending moves the plan right, away from the agent at y = 0.5


def test_collision_loss_uses_only_confident_vehicles():
    targets = [make_targets(0)]
    out = perfect_outputs(targets)
    out["plan_commanded"] = out["plan_commanded"].clone()
    for i in range(3):  # every ground-truth agent sits on the ego's plan, standing still
        out["boxes"][0, i, :2] = out["plan_commanded"][0, 2] + torch.tensor([0.0, 0.3])
        out["motion"][0, i] = 0.0
    _, terms = loss_terms(out, targets)
    assert terms["plan_collision"] > 0  # agents 0 (car) and 1 (bus) are vehicles with score 1
    out["agent_logits"][0, :2] = -12.0
    out["agent_logits"][0, 0, 0] = 0.0  # score 0.5 stays in (VAD: >= 0.5), ...
    out["agent_logits"][0, 1, 3] = -0.1  # ... 0.475 is out
    _, kept = loss_terms(out, targets)
    out["agent_logits"][0, 0, 0] = -0.1
    _, none = loss_terms(out, targets)
    assert kept["plan_collision"] > 0 and none["plan_collision"] == 0.0  # the pedestrian never counts


def test_boundary_overstep_costs_near_a_boundary_and_stops_after_crossing():
    valid = torch.ones(1, T, dtype=torch.bool)
    keep = torch.ones(1, 1, dtype=torch.bool)
    plan = torch.stack([torch.arange(1, T + 1) * 2.0, torch.zeros(T)], dim=-1)[None]
    far = line(-10, 30, 5.0)[None, None]
    assert float(boundary_loss(plan, valid, far, keep)) == 0.0
    close = line(-10, 30, 0.6, n=81)[None, None]  # 0.6 m to the left, points every 0.5 m
    assert float(boundary_loss(plan, valid, close, keep)) == pytest.approx(0.4, abs=1e-5)
    assert float(boundary_loss(plan, valid, close, ~keep)) == 0.0
    # a boundary across the road at x = 6.5: the steps at 6.5 m and beyond cross it, and from the
    # crossing step (x = 8) on nothing counts; before it, only x = 6 is within 1 m (0.5 m)
    across = torch.stack([torch.full((41,), 6.5), torch.linspace(-10, 10, 41)], dim=-1)[None, None]
    assert float(boundary_loss(plan, valid, across, keep)) == pytest.approx(0.5 / 3, abs=1e-5)


def test_direction_is_zero_along_a_divider_and_grows_with_the_angle():
    valid = torch.ones(1, T, dtype=torch.bool)
    keep = torch.ones(1, 1, dtype=torch.bool)
    divider = line(-10, 30, 1.0, n=81)[None, None]
    straight = torch.stack([torch.arange(1, T + 1) * 2.0, torch.zeros(T)], dim=-1)[None]
    assert float(direction_loss(straight, valid, divider, keep)) == pytest.approx(0.0, abs=1e-6)
    backwards = line(30, -10, 1.0, n=81)[None, None]  # direction-agnostic
    assert float(direction_loss(straight, valid, backwards, keep)) == pytest.approx(0.0, abs=1e-6)
    angle = 0.2
    slanted = torch.stack(
        [torch.arange(1, T + 1) * 0.5 * math.cos(angle), torch.arange(1, T + 1) * 0.5 * math.sin(angle)], -1
    )
    assert float(direction_loss(slanted[None], valid, divider, keep)) == pytest.approx(angle, abs=1e-4)
    still = slanted[None] * 0.1  # moves 0.3 m in 3 s: static
    assert float(direction_loss(still, valid, divider, keep)) == 0.0
    far = line(-10, 30, 5.0)[None, None]
    assert float(direction_loss(slanted[None], valid, far, keep)) == 0.0


def test_depth_bins_take_the_nearest_valid_depth_of_each_patch():
    depth = torch.zeros(1, 4, 4)
    depth[0, :2, :2] = torch.tensor([[0.0, 12.0], [11.0, 30.0]])  # token (0, 0): nearest 11 m
    depth[0, :2, 2:] = 0.0  # token (0, 1): no depth
    depth[0, 2:, :2] = 500.0  # token (1, 0): beyond the range
    depth[0, 2:, 2:] = 1.0  # token (1, 1): the first bin
    bins = depth_bins(depth, (2, 2), (1.0, 61.0), 7)  # centres 1, 11, ..., 61
    assert bins.tolist() == [[[1, -1], [-1, 0]]]


@pytest.mark.parametrize("agent_query_init", ["learned", "proposals"])
def test_the_model_trains_through_the_loss_with_finite_gradients(agent_query_init):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = DriveMambaConfig.variant("test", agent_query_init=agent_query_init)
    model = DriveMamba(cfg).train()
    frame = example_frame(cfg, 2)
    targets = []
    for seed in range(2):
        t = make_targets(seed)
        t.depth = torch.rand(cfg.num_cameras, cfg.image_height, cfg.image_width) * 70
        # as the dataset yields them: a dict of tensors
        targets.append({k: v for k, v in vars(t).items()})
    outputs, _ = model(frame, model.initial_state(2))
    total, terms = DriveMambaLoss(cfg)(outputs, targets)
    assert torch.isfinite(total) and total > 0
    assert terms["depth"] > 0 and terms["det_cls"] > 0 and terms["plan_reg"] > 0
    total.backward()
    grads = {name: p.grad for name, p in model.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
    for name in ("image_tokens.depth_net", "blocks.0.heads.det_reg", "blocks.1.heads.map_reg", "blocks.1.heads.plan"):
        assert any(g.abs().sum() > 0 for n, g in grads.items() if n.startswith(name)), name


def test_every_block_counts():
    targets = [make_targets(0)]
    out = perfect_outputs(targets)
    out["plan_commanded"] = out["plan_commanded"] + 1.0
    two = DriveMambaConfig.variant("test", num_layers=2)
    prefixed = {f"block{i}.{k}": v for i in range(2) for k, v in out.items()} | out
    _, one_block = loss_terms(out, targets)
    _, two_blocks = loss_terms(prefixed, targets, cfg=two)
    assert two_blocks["plan_reg"] == pytest.approx(2 * one_block["plan_reg"])


def test_a_frame_without_ground_truth_costs_only_its_background():
    empty = FrameTargets(
        boxes=torch.zeros(0, 10),
        labels=torch.zeros(0, dtype=torch.long),
        motion=torch.zeros(0, STEPS, 2),
        motion_valid=torch.zeros(0, STEPS, dtype=torch.bool),
        map_points=torch.zeros(0, 20, 2),
        map_labels=torch.zeros(0, dtype=torch.long),
        ego_future=torch.zeros(T, 2),
        ego_future_valid=torch.zeros(T, dtype=torch.bool),  # the scene's last frame: no future
        depth=torch.zeros(CFG.num_cameras, CFG.image_height, CFG.image_width),  # no depth anywhere
    )
    out = perfect_outputs([make_targets(0)])
    out["agent_logits"][:] = 0.0  # unsure everywhere: background focal loss > 0
    out["depth_logits"] = torch.zeros(1, CFG.num_cameras, CFG.depth_bins, CFG.feature_height, CFG.feature_width)
    out = {k: v.requires_grad_(True) for k, v in out.items()}
    total, terms = DriveMambaLoss(CFG)(out, [empty])
    assert torch.isfinite(total) and terms["det_cls"] > 0
    assert all(float(terms[name]) == 0.0 for name in TERMS if name not in ("det_cls", "map_cls"))
    total.backward()
    assert torch.isfinite(out["agent_logits"].grad).all() and out["agent_logits"].grad.abs().sum() > 0


def box(x: float, y: float, yaw: float, w: float = 2.0, length: float = 4.0) -> list[float]:
    return [x, y, 0.8, w, length, 1.6, math.sin(yaw), math.cos(yaw), 0.0, 0.0]


def test_a_token_belongs_to_the_box_whose_widened_footprint_holds_its_point():
    boxes = torch.tensor([box(10, 0, 0.0), box(0, 10, math.pi / 2), box(11.5, 1.0, 0.0, w=1.0, length=1.0)])
    points = torch.tensor(
        [
            [12.4, -0.3],  # inside box 0 along its length (2 + 0.5 m)
            [12.6, 0.0],  # beyond it
            [10.0, 1.45],  # inside across its width (1 + 0.5 m)
            [0.0, 12.4],  # box 1 is turned: its length runs along y
            [2.4, 10.0],  # ... so 2.4 m across it is outside
            [11.2, 1.2],  # in boxes 0 and 2: the nearest centre (box 2) wins
        ]
    )
    assert proposal_targets(points, boxes).tolist() == [0, -1, 0, 1, -1, 2]
    assert proposal_targets(points, boxes[:0]).tolist() == [-1] * 6


def test_proposal_losses_reward_the_right_class_and_offset_per_positive_token():
    cfg = DriveMambaConfig.variant("test", num_layers=1)
    target = make_targets(0)
    g = target.boxes.shape[0] + 2
    points = torch.zeros(1, g, 3)
    points[0, : g - 2, :2] = target.boxes[:, :2] + 0.3  # one token on each box, 0.3 m off its centre
    points[0, g - 2 :, :2] = torch.tensor([[200.0, 0.0], [0.0, 200.0]])  # two on nothing
    out = perfect_outputs([target])
    offsets = torch.full((1, g, 2), -0.3)
    right = torch.full((1, g, len(cfg.detection_classes)), -12.0)
    right[0, torch.arange(g - 2), target.labels] = 12.0
    wrong = right.roll(1, dims=-1)
    terms = {}
    for name, logits, off in (("perfect", right, offsets), ("wrong", wrong, offsets), ("off", right, offsets + 1.0)):
        out.update(proposal_logits=logits, proposal_offsets=off, sensor_points=points)
        _, terms[name] = DriveMambaLoss(cfg)(out, [target])
    assert terms["perfect"]["proposal_cls"] < 1e-3 and terms["perfect"]["proposal_offset"] < 1e-5
    assert terms["wrong"]["proposal_cls"] > 1.0
    # 1 m off in x and y: 2 m of L1 per positive token, times the weight 0.25
    assert math.isclose(float(terms["off"]["proposal_offset"]), 0.5, rel_tol=1e-4)


def test_proposal_positives_come_from_the_true_depth_and_offsets_from_the_predicted_point():
    cfg = DriveMambaConfig.variant("test", num_layers=1)
    target = make_targets(0)
    target.boxes = torch.tensor([box(10.0, 0.0, 0.0)])
    target.labels = torch.tensor([3])
    target.motion, target.motion_valid = target.motion[:1], target.motion_valid[:1]
    target.depth = torch.zeros(cfg.num_cameras, cfg.image_height, cfg.image_width)
    target.depth[0, 5, 5] = 10.0  # token 0 (camera 0, patch 0) sees something 10 m away
    target.depth[0, 5, 21] = 40.0  # token 1: 40 m away, on nothing
    g = cfg.num_sensor_tokens
    rays = torch.zeros(1, g, 3)
    rays[..., 0] = 1.0  # every token looks along x
    points = torch.full((1, g, 3), 30.0)  # the model puts token 0 at 30 m: behind the box
    out = perfect_outputs([target])
    logits = torch.full((1, g, len(cfg.detection_classes)), -12.0)
    logits[0, 0, 3] = 12.0
    offsets = torch.zeros(1, g, 2)
    offsets[0, 0] = torch.tensor([-20.0, -30.0])  # from (30, 30) to the centre (10, 0)
    out.update(
        proposal_logits=logits,
        proposal_offsets=offsets,
        sensor_points=points,
        sensor_origins=torch.zeros(1, g, 3),
        sensor_rays=rays,
    )
    _, terms = DriveMambaLoss(cfg)(out, [target])
    assert terms["proposal_cls"] < 1e-3 and terms["proposal_offset"] < 1e-5
    logits[0, 0, 3] = -12.0  # calling token 0 background is wrong
    _, terms = DriveMambaLoss(cfg)(out, [target])
    assert terms["proposal_cls"] > 1.0


def test_the_object_weighted_depth_loss_weighs_only_the_tokens_on_an_object():
    """Tokens whose ground-truth 3D point falls in a box weigh depth_object_weight: with the box
    in view, a token that sees it but has the wrong depth costs more than one beside it would."""
    from drivemamba.model.drivemamba import DriveMamba, example_frame

    cfg = DriveMambaConfig.variant("test")
    torch.manual_seed(0)
    model = DriveMamba(cfg).train()
    outputs, _ = model(example_frame(cfg, 1), model.initial_state(1))
    depth = torch.full((cfg.num_cameras, cfg.image_height, cfg.image_width), 10.0)  # a wall 10 m from each camera
    ahead = torch.tensor([[10.5, 0.0, 1.0, 3.0, 2.0, 2.0, 0.0, 1.0, 0.0, 0.0]])  # a box across the front wall
    behind = ahead.clone()
    behind[0, 0] = -60.0  # where no token's point lies
    loss = {}
    for name, boxes in (("ahead", ahead), ("behind", behind)):
        targets = make_targets(0)
        targets = FrameTargets(**{**targets.__dict__, "boxes": boxes, "labels": torch.tensor([0]), "depth": depth})
        for weight in (1.0, 10.0):
            fn = DriveMambaLoss(cfg, depth_object_weight=weight)
            owners = fn._owners_at_true_depth(outputs, [targets])
            loss[name, weight] = float(fn._depth(outputs["depth_logits"], [targets], owners).detach())
    assert loss["behind", 1.0] == pytest.approx(loss["behind", 10.0])  # no token on an object: unweighted
    assert loss["ahead", 1.0] == pytest.approx(loss["behind", 1.0])
    assert loss["ahead", 10.0] != pytest.approx(loss["ahead", 1.0], rel=1e-4)
