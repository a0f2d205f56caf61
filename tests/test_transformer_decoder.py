"""The DriveTransformer-style attention decoder block: it runs, its size, its heads, and masking of
invalid memory slots."""

from __future__ import annotations

import pytest
import torch

from drivemamba.bench.decoder import build_block, decoder_inputs, decoding_parameters
from drivemamba.core.config import DriveMambaConfig
from drivemamba.model.transformer_decoder import TransformerDecoderBlock


def expected_parameters(c: int, ffn_ratio: int) -> int:
    attention = 4 * (c * c + c)  # q, k, v, out with biases
    norms = 6 * 2 * c  # self; sensor query and key/value; temporal query and key/value; FFN
    ffn = c * ffn_ratio * c + ffn_ratio * c + ffn_ratio * c * c + c
    return 3 * attention + norms + ffn


def test_tiny_block_has_the_expected_size_next_to_the_mamba_block():
    cfg = DriveMambaConfig.variant("tiny")
    attention = build_block("attention", cfg)
    assert attention.num_heads == 8  # C / 32
    assert decoding_parameters(attention) == expected_parameters(256, cfg.ffn_ratio)  # ~1.3M
    mamba = decoding_parameters(build_block("mamba", cfg))
    assert 0.25 < decoding_parameters(attention) / mamba < 4  # same order of magnitude at the same width


def test_block_runs_and_every_part_changes_the_task_tokens():
    cfg = DriveMambaConfig.variant("test")
    torch.manual_seed(0)
    block = TransformerDecoderBlock(cfg, heads=4).eval()
    task, task_pos, task_xy, waypoint_xy, sensor, memory = decoder_inputs(cfg, 2, 40, 2, seed=0)
    with torch.no_grad():
        out = block(task, task_pos, task_xy, waypoint_xy, sensor, memory)
        assert out.shape == task.shape and torch.isfinite(out).all()
        other_sensor = {**sensor, "tokens": torch.randn_like(sensor["tokens"])}
        assert not torch.allclose(out, block(task, task_pos, task_xy, waypoint_xy, other_sensor, memory), atol=1e-4)
        assert not torch.allclose(out, block(task, task_pos, task_xy, waypoint_xy, sensor, None), atol=1e-4)
        # self-attention: a change in one task token reaches the others
        other_task = task.clone()
        other_task[:, 0] = torch.randn_like(other_task[:, 0])  # (a constant offset would vanish in the norm)
        changed = block(other_task, task_pos, task_xy, waypoint_xy, sensor, memory)
        assert not torch.allclose(out[:, 1:], changed[:, 1:], atol=1e-4)
    with pytest.raises(ValueError, match="divisible"):
        TransformerDecoderBlock(cfg, heads=5)


def test_garbage_in_invalid_memory_slots_changes_nothing():
    cfg = DriveMambaConfig.variant("test")
    torch.manual_seed(0)
    block = TransformerDecoderBlock(cfg).eval()
    task, task_pos, task_xy, waypoint_xy, sensor, memory = decoder_inputs(cfg, 2, 40, 2, seed=0)
    slots = memory["valid"].shape[1]
    memory["valid"][0, slots // 2 :] = False  # stream 0: half its memory empty
    memory["valid"][1] = False  # stream 1: a first frame, no memory at all
    garbage = {k: v.clone() for k, v in memory.items()}
    g = torch.Generator().manual_seed(1)
    invalid = ~memory["valid"]
    garbage["content"][invalid] = torch.randn(int(invalid.sum()), cfg.embed_dim, generator=g) * 100
    garbage["pos"][invalid] = torch.randn(int(invalid.sum()), cfg.embed_dim, generator=g) * 100
    with torch.no_grad():
        clean = block(task, task_pos, task_xy, waypoint_xy, sensor, memory)
        dirty = block(task, task_pos, task_xy, waypoint_xy, sensor, garbage)
        no_memory = block(task, task_pos, task_xy, waypoint_xy, sensor, None)
    torch.testing.assert_close(dirty, clean, rtol=0, atol=1e-6)
    assert torch.isfinite(clean).all()
    torch.testing.assert_close(clean[1], no_memory[1], rtol=0, atol=1e-6)  # empty memory = no temporal layer
    assert not torch.allclose(clean[0], no_memory[0], atol=1e-4)  # the valid half is used
