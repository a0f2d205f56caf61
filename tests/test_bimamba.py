"""The bidirectional Mamba layer: its wiring, its initialisation and its validity mask."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from drivemamba.model.bimamba import BiMamba, BiMambaBlock
from drivemamba.model.ssm import available_backends

BACKENDS = [b for b in ("reference", "chunked", "native") if b in available_backends()]


def make_layer(backend="chunked", d_model=16, n_layers=1, seed=0):
    torch.manual_seed(seed)
    layer = BiMamba(d_model, d_state=8, n_layers=n_layers, backend=backend)
    with torch.no_grad():  # make the two directions clearly different
        for p in layer.backward_ssm.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return layer


def test_reversed_input_with_swapped_directions_gives_reversed_output():
    layer = make_layer()
    hidden = torch.randn(2, 23, 16)
    valid = torch.rand(2, 23) > 0.3
    out = layer(hidden, valid)

    swapped = make_layer()
    swapped.forward_ssm, swapped.backward_ssm = layer.backward_ssm, layer.forward_ssm
    swapped.in_proj, swapped.out_proj = layer.in_proj, layer.out_proj
    out_reversed = swapped(hidden.flip(1), valid.flip(1))
    torch.testing.assert_close(out_reversed, out.flip(1), rtol=1e-5, atol=1e-5)
    # and without the swap it does not: the two directions really are different
    assert not torch.allclose(layer(hidden.flip(1), valid.flip(1)), out.flip(1), atol=1e-3)


def test_backward_direction_reads_the_future():
    """Changing the last token changes the first token's output (only through the backward
    branch), and the forward branch alone is causal."""
    layer = make_layer()
    hidden = torch.randn(1, 12, 16)
    changed = hidden.clone()
    changed[:, -1] += 1.0
    assert not torch.allclose(layer(hidden)[:, 0], layer(changed)[:, 0], atol=1e-6)
    x, z = layer.in_proj(hidden).chunk(2, dim=-1)  # [batch, L, d_inner] rows
    x2, z2 = layer.in_proj(changed).chunk(2, dim=-1)
    forward_only = layer.forward_ssm(x, z, None, "chunked")
    forward_only_changed = layer.forward_ssm(x2, z2, None, "chunked")
    torch.testing.assert_close(forward_only[:, :-1], forward_only_changed[:, :-1])
    assert not torch.allclose(forward_only[:, -1], forward_only_changed[:, -1], atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_garbage_in_invalid_slots_changes_no_valid_output(backend):
    block = BiMambaBlock(16, backend=backend, d_state=8)
    batch, length = 3, 40
    valid = torch.rand(batch, length, generator=torch.Generator().manual_seed(0)) > 0.4
    valid[:, :3] = False  # invalid at the start, in runs and at the end
    valid[:, -2:] = False
    clean = torch.randn(batch, length, 16)
    zeros = clean * valid[..., None]
    garbage = torch.where(valid[..., None], clean, 1e3 * torch.randn(batch, length, 16))
    out_zeros = block(zeros, valid)
    out_garbage = block(garbage, valid)
    assert torch.isfinite(out_garbage).all()
    diff = (out_zeros - out_garbage).abs()[valid]
    assert diff.max() <= 1e-6


def test_invalid_tokens_pass_the_state_unchanged():
    """An invalid token inserted into a sequence changes the valid outputs only through the
    convolution's window (it reads as zeros), never through the recurrence: with d_conv = 1
    (no window) the valid outputs equal those of the sequence without it."""
    torch.manual_seed(0)
    layer = BiMamba(16, d_state=8, d_conv=1, backend="chunked")
    hidden = torch.randn(1, 10, 16)
    inserted = torch.cat([hidden[:, :4], torch.randn(1, 3, 16), hidden[:, 4:]], dim=1)
    valid = torch.ones(1, 13, dtype=torch.bool)
    valid[:, 4:7] = False
    out = layer(inserted, valid)
    torch.testing.assert_close(out[:, valid[0]], layer(hidden), rtol=1e-5, atol=1e-6)


def test_mamba_initialisation():
    layer = BiMamba(64, d_state=16, n_layers=4)
    for direction in (layer.forward_ssm, layer.backward_ssm):
        dt = F.softplus(direction.dt_proj.bias)
        assert dt.min() >= 1e-4 - 1e-7 and dt.max() <= 0.1 + 1e-6
        assert dt.max() / dt.min() > 10  # spread log-uniformly, not constant
        bound = direction.dt_proj.weight.shape[1] ** -0.5
        assert direction.dt_proj.weight.abs().max() <= bound
        torch.testing.assert_close(direction.A_log, torch.log(torch.arange(1, 17.0)).repeat(128, 1))
        torch.testing.assert_close(direction.D, torch.ones(128))
        assert direction.A_log._no_weight_decay and direction.D._no_weight_decay
    assert layer.forward_ssm.dt_proj.weight.shape == (128, 4)  # dt_rank = ceil(64 / 16)
    # out_proj: PyTorch's default init, rescaled by 1 / sqrt(n_layers)
    default_bound = 1 / math.sqrt(128)
    assert layer.out_proj.weight.abs().max() <= default_bound / 2 + 1e-6
    assert layer.out_proj.weight.abs().max() > 0.9 * default_bound / 2
    assert layer.in_proj.bias is None and layer.out_proj.bias is None and layer.forward_ssm.x_proj.bias is None


def test_backends_agree_and_every_parameter_learns():
    block_ref = BiMambaBlock(16, backend="reference", d_state=8)
    hidden = torch.randn(2, 30, 16)
    valid = torch.rand(2, 30) > 0.2
    expected = block_ref(hidden, valid)
    for backend in BACKENDS:
        block_ref.mixer.backend = backend
        block_ref.zero_grad()
        out = block_ref(hidden, valid)
        torch.testing.assert_close(out, expected, rtol=6e-4, atol=2e-3)
        out.square().mean().backward()
        missing = [n for n, p in block_ref.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
        assert not missing, f"{backend}: no gradient for {missing}"


def test_block_is_a_pre_norm_residual():
    block = BiMambaBlock(8, d_state=4)
    with torch.no_grad():
        block.mixer.out_proj.weight.zero_()
    hidden = torch.randn(2, 5, 8)
    torch.testing.assert_close(block(hidden), hidden)


@pytest.mark.skipif("native" not in available_backends(), reason="native backend unavailable")
@pytest.mark.parametrize(("batch", "length", "d", "k"), [(1, 300, 64, 4), (3, 7, 13, 4), (2, 1, 16, 3), (1, 20, 24, 1)])
@pytest.mark.parametrize("reverse", [False, True], ids=["causal", "reverse"])
def test_native_causal_convolution_matches_conv1d(batch, length, d, k, reverse):
    """The C kernel's silu(causal depthwise conv) on [batch, L, d] rows (here the first half of a
    wider tensor, as in_proj's output is chunked; d = 13 leaves channels outside the 8-wide vectors)
    equals torch's Conv1d with left padding, cut to L, on the transposed rows; reversed, the same
    on the rows flipped along L, flipped back."""
    from drivemamba.model.bimamba import causal_conv1d_silu

    torch.manual_seed(batch + length)
    conv = torch.nn.Conv1d(d, d, k, groups=d, padding=k - 1)
    x = torch.randn(batch, length, 2 * d)[..., :d]
    with torch.no_grad():
        source = x.flip(1) if reverse else x
        expected = F.silu(conv(source.transpose(1, 2))[..., :length]).transpose(1, 2)
        expected = expected.flip(1) if reverse else expected
        got = causal_conv1d_silu(x, conv, "native", reverse=reverse)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    # under autograd the convolution stays torch's, which differentiates it
    x.requires_grad_()
    out = causal_conv1d_silu(x, conv, "native")
    out.sum().backward()
    assert x.grad is not None and conv.weight.grad is not None
