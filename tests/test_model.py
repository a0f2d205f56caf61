"""The DriveMamba model: the contract, streaming with memory, batching, state round trips,
ablation switches, parameter counts and gradients."""

from __future__ import annotations

import math

import pytest
import torch
from safetensors.torch import load, save

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.contract import check, frame_spec, output_spec, state_spec
from drivemamba.model import memory as memory_ops
from drivemamba.model.agent_proposals import AgentProposals
from drivemamba.model.drivemamba import DriveMamba, example_frame


@pytest.fixture(scope="module")
def model() -> DriveMamba:
    torch.manual_seed(0)
    return DriveMamba(DriveMambaConfig.variant("test")).eval()


def stream(model, frames, state=None):
    """Run frames in order; the list of outputs and the last state."""
    state = model.initial_state(frames[0]["images"].shape[0]) if state is None else state
    outs = []
    with torch.no_grad():
        for frame in frames:
            out, state = model(frame, state)
            outs.append(out)
    return outs, state


def moving_frames(cfg, batch, n, seed=0):
    """n consecutive frames: the ego drives forward 5 m per 0.5 s."""
    frames = []
    for k in range(n):
        f = example_frame(cfg, batch, seed=seed + k)
        if k:
            f["ego_to_global"] = frames[0]["ego_to_global"].clone()
            heading = f["ego_to_global"][:, :3, 0]
            f["ego_to_global"][:, :3, 3] += 5.0 * k * heading
        frames.append(f)
    return frames


def test_three_streamed_frames_have_the_documented_outputs(model):
    cfg = model.cfg
    frames = moving_frames(cfg, 2, 3)
    outs, state = stream(model, frames)
    for out in outs:
        assert check(out, output_spec(cfg), "outputs") == 2
        assert all(torch.isfinite(v).all() for v in out.values())
    check(state, state_spec(cfg), "state")
    assert state["memory_valid"].sum(1).tolist() == [cfg.memory_slots] * 2  # 3 frames fill 2 memory frames
    # the memory is used: the third frame's outputs differ from those with empty memory
    fresh, _ = stream(model, frames[2:])
    assert not torch.allclose(fresh[0]["boxes"], outs[2]["boxes"], atol=1e-4)


def test_a_batch_of_two_streams_gives_each_its_own_outputs(model):
    cfg = model.cfg
    a, b = moving_frames(cfg, 1, 3, seed=0), moving_frames(cfg, 1, 3, seed=10)
    batched = [{k: torch.cat([fa[k], fb[k]]) for k in fa} for fa, fb in zip(a, b, strict=True)]
    outs_a, _ = stream(model, a)
    outs_b, _ = stream(model, b)
    outs_ab, _ = stream(model, batched)
    for oa, ob, oab in zip(outs_a, outs_b, outs_ab, strict=True):
        for name in oab:
            torch.testing.assert_close(oab[name][:1], oa[name], rtol=1e-5, atol=1e-5, msg=name)
            torch.testing.assert_close(oab[name][1:], ob[name], rtol=1e-5, atol=1e-5, msg=name)


def test_garbage_in_invalid_memory_slots_changes_nothing(model):
    cfg = model.cfg
    frame = example_frame(cfg, 2)
    empty = model.initial_state(2)
    garbage = {k: v.clone() for k, v in empty.items()}
    g = torch.Generator().manual_seed(3)
    for name in ("memory_embedding", "memory_position", "memory_velocity", "memory_age"):
        garbage[name] = torch.randn(garbage[name].shape, generator=g) * 100
    garbage["memory_pose"] = garbage["memory_pose"] + torch.randn(garbage["memory_pose"].shape, generator=g)
    with torch.no_grad():
        out_empty, _ = model(frame, empty)
        out_garbage, _ = model(frame, garbage)
    for name in out_empty:
        torch.testing.assert_close(out_garbage[name], out_empty[name], rtol=0, atol=1e-6, msg=name)


def test_state_survives_a_round_trip_through_safetensors_bytes(model):
    cfg = model.cfg
    frames = moving_frames(cfg, 2, 3)
    _outs, state = stream(model, frames[:2])
    restored = load(save(state))
    assert restored.keys() == state.keys()
    with torch.no_grad():
        direct, _ = model(frames[2], state)
        via_bytes, _ = model(frames[2], restored)
    for name in direct:
        torch.testing.assert_close(via_bytes[name], direct[name], rtol=0, atol=0, msg=name)


def test_memory_points_follow_a_known_ego_motion():
    cfg = DriveMambaConfig.variant("test")
    state = memory_ops.empty_state(cfg, 1)
    # one memory frame stored at the origin pose, a point 10 m ahead moving 2 m/s left
    state["memory_position"][0, 0] = torch.tensor([10.0, 0.0, 0.5])
    state["memory_velocity"][0, 0] = torch.tensor([0.0, 2.0])
    state["memory_age"][0, 0] = 0.0
    # now: the ego moved 4 m forward and turned 90 degrees left
    now = torch.eye(4)
    now[:2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]])
    now[0, 3] = 4.0
    seen = memory_ops.memory_in_current_frame(state, now[None], torch.tensor([0.5]), cfg)
    # the point is 6 m ahead of the old heading, i.e. 6 m to the right of the new one
    torch.testing.assert_close(seen["position"][0, 0], torch.tensor([0.0, -6.0, 0.5]), atol=1e-5, rtol=0)
    torch.testing.assert_close(seen["velocity"][0, 0], torch.tensor([2.0, 0.0]), atol=1e-5, rtol=0)
    assert seen["age"][0, 0].item() == pytest.approx(0.5)


def test_push_is_first_in_first_out():
    cfg = DriveMambaConfig.variant("test")
    state = memory_ops.empty_state(cfg, 1)
    k = cfg.memory_topk
    for step in range(3):
        emb = torch.full((1, cfg.num_agent_queries, cfg.embed_dim), float(step))
        scores = torch.arange(cfg.num_agent_queries, dtype=torch.float32)[None]
        boxes = torch.zeros(1, cfg.num_agent_queries, 10)
        state = memory_ops.push(state, emb, scores, boxes, torch.eye(4)[None], torch.tensor([0.5]), cfg)
    assert state["memory_embedding"][0, :k, 0].eq(2).all() and state["memory_embedding"][0, k:, 0].eq(1).all()
    assert state["memory_age"][0].tolist() == [0.0, 0.5]
    assert state["memory_valid"].all()


@pytest.mark.parametrize(
    "overrides",
    [dict(spatial_scan=s) for s in ("horizontal", "vertical", "horizontal_vertical", "ego_l2g", "trajectory_l2g")]
    + [
        dict(temporal_scan="temporal_first"),
        dict(use_vcl=False),
        dict(use_trm=False),
        dict(use_ltf=False),
        dict(iterative_refinement=False),
        dict(residual_learning=False),
        dict(agent_query_init="proposals"),
        dict(plan_init="constant_velocity"),
        dict(scan_range=(-51.2, 51.2, -51.2, 51.2)),
    ],
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()),
)
def test_every_row_of_the_scan_and_design_tables_runs(overrides):
    cfg = DriveMambaConfig.variant("test", num_agent_queries=12, memory_topk=4, **overrides)
    torch.manual_seed(0)
    model = DriveMamba(cfg).eval()
    outs, _ = stream(model, moving_frames(cfg, 1, 2))
    assert all(torch.isfinite(v).all() for v in outs[-1].values())


def test_parameter_counts_match_the_paper():
    counts = {}
    for name in ("tiny", "small", "base", "large"):
        with torch.device("meta"):
            counts[name] = sum(p.numel() for p in DriveMamba(DriveMambaConfig.variant(name)).parameters())
    assert math.isclose(counts["tiny"], 40.2e6, rel_tol=0.10), counts
    assert math.isclose(counts["small"], 48.2e6, rel_tol=0.10), counts
    assert math.isclose(counts["base"], 172.2e6, rel_tol=0.10), counts
    assert math.isclose(counts["large"], 607.5e6, rel_tol=0.10), counts


def test_every_parameter_that_should_learn_gets_a_gradient():
    cfg = DriveMambaConfig.variant("test")
    torch.manual_seed(0)
    model = DriveMamba(cfg).train()
    frames = moving_frames(cfg, 2, 2)
    state = model.initial_state(2)
    _, state = model(frames[0], state)  # fill the memory (detached), then learn on frame 2
    out, _ = model(frames[1], state)
    g = torch.Generator().manual_seed(0)
    loss = sum((v - torch.randn(v.shape, generator=g)).square().mean() for v in out.values() if v.is_floating_point())
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    # The MLN's gamma and beta start with zero weights (an identity LayerNorm), so on the first
    # step nothing flows back into the layer before them.
    expected = [f"memory_{kind}_norm.reduce.0.{p}" for kind in ("content", "pos") for p in ("weight", "bias")]
    assert sorted(missing) == sorted(expected)


def test_bad_frames_are_refused_with_a_clear_error(model):
    cfg = model.cfg
    frame = example_frame(cfg, 1)
    state = model.initial_state(1)
    with pytest.raises(ValueError, match="images"):
        model(dict(frame, images=frame["images"][:, :5]), state)
    with pytest.raises(ValueError, match="missing"):
        model({k: v for k, v in frame.items() if k != "can_bus"}, state)
    with pytest.raises(ValueError, match="batch"):
        model(frame, model.initial_state(2))
    check(frame, frame_spec(cfg), "frame")


def test_config_round_trips_and_rejects_nonsense():
    cfg = DriveMambaConfig.variant("nano")
    assert DriveMambaConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="spatial_scan"):
        DriveMambaConfig.variant("test", spatial_scan="zigzag")
    with pytest.raises(ValueError, match="unknown variant"):
        DriveMambaConfig.variant("huge")
    with pytest.raises(ValueError, match="agent_query_init"):
        DriveMambaConfig.variant("test", agent_query_init="random")
    with pytest.raises(ValueError, match="sensor tokens"):
        DriveMambaConfig.variant("test", agent_query_init="proposals", num_agent_queries=241)  # 240 tokens
    with pytest.raises(ValueError, match="plan_init"):
        DriveMambaConfig.variant("test", plan_init="teleport")
    wide = DriveMambaConfig.variant("test", scan_range=[-50, 50, -20, 20])
    assert wide.bev_scan_range == (-50.0, 50.0, -20.0, 20.0) and DriveMambaConfig.from_dict(wide.to_dict()) == wide
    assert DriveMambaConfig.variant("tiny").bev_scan_range == DriveMambaConfig.variant("tiny").map_range  # the paper's


@pytest.mark.parametrize("plan_init", ["zero", "constant_velocity"])
def test_the_first_blocks_plan_starts_where_plan_init_says(plan_init):
    cfg = DriveMambaConfig.variant("test", plan_init=plan_init)
    torch.manual_seed(0)
    model = DriveMamba(cfg).eval()
    for block in model.blocks:  # no refinement: every block's plan is its reference
        torch.nn.init.zeros_(block.heads.plan_reg[-1].weight)
        torch.nn.init.zeros_(block.heads.plan_reg[-1].bias)
    frame = example_frame(cfg, batch_size=2)
    frame["can_bus"][:, 1:3] = torch.tensor([[12.0, 0.5], [3.0, -1.0]])  # velocity_x, velocity_y
    with torch.no_grad():
        out, _ = model(frame, model.initial_state(2))
    t = 0.5 * torch.arange(1, cfg.num_waypoints + 1)
    expected = frame["can_bus"][:, None, 1:3] * t[None, :, None]
    if plan_init == "zero":
        expected = torch.zeros_like(expected)
    assert torch.allclose(out["plan_commanded"], expected, atol=1e-5)
    assert torch.allclose(out["plan"], expected[:, None].expand_as(out["plan"]), atol=1e-5)


def test_agent_queries_learn_their_references_unless_chosen_from_the_sensor_tokens():
    assert all(DriveMambaConfig.variant(v).agent_query_init == "learned" for v in ("tiny", "nano"))  # the paper's
    learned = DriveMamba(DriveMambaConfig.variant("test"))
    chosen = DriveMamba(DriveMambaConfig.variant("test", agent_query_init="proposals"))
    assert hasattr(learned, "agent_ref") and not hasattr(learned, "agent_proposals")
    assert hasattr(chosen, "agent_proposals") and not hasattr(chosen, "agent_ref")


def test_proposals_take_the_best_scored_tokens_points_plus_offsets():
    cfg = DriveMambaConfig.variant("test", num_agent_queries=3, memory_topk=2)
    torch.manual_seed(0)
    head = AgentProposals(cfg).eval()
    g, c = 10, cfg.embed_dim
    tokens, pos = torch.randn(2, g, c), torch.randn(2, g, c)
    points = torch.rand(2, g, 3) * 40 - 20
    points[1, 4, :2] = torch.tensor([500.0, -500.0])  # far outside the detection range
    with torch.no_grad():
        out = head(tokens, pos, points)
        best = out["logits"].amax(dim=-1)
        expected = best.topk(3, dim=1).indices
        assert torch.equal(out["index"], expected)
        centre = points[..., :2] + out["offsets"]
        for b in range(2):
            for k, j in enumerate(expected[b].tolist()):
                x, y = centre[b, j].tolist()
                x_min, x_max, y_min, y_max = cfg.detection_range
                assert x_min < out["reference"][b, k, 0] < x_max and y_min < out["reference"][b, k, 1] < y_max
                if x_min < x < x_max and y_min < y < y_max:
                    assert torch.allclose(out["reference"][b, k], centre[b, j])
        assert torch.allclose(out["content"], head.content(tokens.gather(1, expected[..., None].expand(-1, -1, c))))
