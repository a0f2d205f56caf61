"""The selective-scan backends against the sequential reference (mamba's fp32 tolerances)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap

import pytest
import torch

from drivemamba.model import ssm
from drivemamba.model.ssm import available_backends, selective_scan, selective_scan_reference

RTOL, ATOL = 6e-4, 2e-3  # mamba_ssm's tests/ops/test_selective_scan.py, float32
FAST_BACKENDS = [b for b in ("chunked", "native") if b in available_backends()]


def make_inputs(batch, d, length, n, seed, delta_range=(1e-4, 20.0), with_options=True):
    """Random inputs; delta log-uniform over delta_range (from 1e-4 up to 20 by default)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.log10(torch.tensor(delta_range))
    delta = 10 ** (lo + (hi - lo) * torch.rand(batch, d, length, generator=g))
    inputs = {
        "u": torch.randn(batch, d, length, generator=g),
        "delta": delta,
        "A": -0.5 - 4 * torch.rand(d, n, generator=g),
        "B": torch.randn(batch, n, length, generator=g),
        "C": torch.randn(batch, n, length, generator=g),
    }
    if with_options:
        inputs |= {
            "D": torch.randn(d, generator=g),
            "z": torch.randn(batch, d, length, generator=g),
            "delta_bias": 0.5 * torch.randn(d, generator=g),
        }
    return inputs


def test_native_backend_is_built_where_a_compiler_exists():
    if shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler on this machine")
    assert "native" in available_backends()


@pytest.mark.parametrize("backend", FAST_BACKENDS)
@pytest.mark.parametrize("length", [1, 2, 7, 64, 1000])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("with_options", [False, True], ids=["bare", "D-z-bias-softplus"])
def test_backend_matches_reference(backend, length, batch, with_options):
    inputs = make_inputs(batch, 6, length, 16, seed=length * 10 + batch, with_options=with_options)
    softplus = with_options
    expected = selective_scan_reference(**inputs, delta_softplus=softplus)
    got = selective_scan(**inputs, delta_softplus=softplus, backend=backend)
    torch.testing.assert_close(got, expected, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("backend", FAST_BACKENDS)
@pytest.mark.parametrize("batch", [1, 3])
def test_backend_matches_reference_at_8192_steps(backend, batch):
    inputs = make_inputs(batch, 3, 8192, 16, seed=batch)
    expected = selective_scan_reference(**inputs, delta_softplus=True)
    got = selective_scan(**inputs, delta_softplus=True, backend=backend)
    torch.testing.assert_close(got, expected, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_slow_decay_over_a_long_sequence(backend):
    """delta = 1e-4 everywhere: each decay is ~1 - 1e-4, so errors could pile up over 8192 steps."""
    inputs = make_inputs(1, 4, 8192, 16, seed=7, delta_range=(1e-4, 1e-4), with_options=False)
    expected = selective_scan_reference(**inputs)
    torch.testing.assert_close(selective_scan(**inputs, backend=backend), expected, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_underflowing_decay_inside_a_chunk(backend):
    """A chunk of steps with delta = 20 and A <= -0.5: every decay and every product of them
    underflows float32 (exp(-10) per step, exp(-320) over a chunk); around it, normal steps.
    A form that divides by the cumulative decay returns inf or NaN here."""
    inputs = make_inputs(2, 5, 200, 16, seed=3, delta_range=(1e-3, 1.0), with_options=False)
    inputs["delta"][:, :, 40:140] = 20.0
    inputs["A"][0] = -100.0  # one channel whose decay underflows at every step
    expected = selective_scan_reference(**inputs)
    got = selective_scan(**inputs, backend=backend)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, expected, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("backend", FAST_BACKENDS)
@pytest.mark.parametrize("n", [1, 5, 16, 24])
def test_state_sizes_that_are_not_a_multiple_of_the_vector_width(backend, n):
    inputs = make_inputs(2, 4, 77, n, seed=n)
    expected = selective_scan_reference(**inputs, delta_softplus=True)
    got = selective_scan(**inputs, delta_softplus=True, backend=backend)
    torch.testing.assert_close(got, expected, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("backend", FAST_BACKENDS)
@pytest.mark.parametrize("length", [7, 150])
@pytest.mark.parametrize("with_options", [False, True], ids=["bare", "D-z-bias-softplus"])
def test_gradients_match_reference(backend, length, with_options):
    inputs = make_inputs(2, 5, length, 16, seed=length, delta_range=(1e-3, 2.0), with_options=with_options)

    def grads(name):
        leaves = {k: v.clone().requires_grad_() for k, v in inputs.items()}
        out = selective_scan(**leaves, delta_softplus=with_options, backend=name)
        weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
        (out * weight).sum().backward()
        return {k: v.grad for k, v in leaves.items()}

    expected, got = grads("reference"), grads(backend)
    for name in inputs:
        torch.testing.assert_close(got[name], expected[name], rtol=RTOL, atol=ATOL, msg=name)


def test_auto_uses_native_on_cpu_and_chunked_while_exporting(monkeypatch):
    if "native" not in available_backends():
        pytest.skip("native backend unavailable")
    x = torch.zeros(1, 2, 3)
    assert ssm._auto_backend(x) == "native"
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
    assert ssm._auto_backend(x) == "chunked"


def test_unknown_backend_and_bad_shapes_are_refused():
    inputs = make_inputs(1, 4, 10, 16, seed=0)
    with pytest.raises(ValueError, match="unknown selective-scan backend"):
        selective_scan(**inputs, backend="fortran")
    bad = dict(inputs, B=inputs["B"][:, :8])
    with pytest.raises(ValueError, match="B must be"):
        selective_scan(**bad)
    with pytest.raises(ValueError, match="A must be"):
        selective_scan(**dict(inputs, A=inputs["A"][:3]))
    with pytest.raises(ValueError, match="z must be"):
        selective_scan(**dict(inputs, z=inputs["z"][..., :5]))
    with pytest.raises(ValueError, match="D must be"):
        selective_scan(**dict(inputs, D=torch.ones(5)))


def as_rows(inputs):
    """The same inputs in selective_scan_rows's layout, as views of a layer's buffers: u and z
    the two halves of one [batch, L, 2d] tensor (as in_proj's output is chunked), B and C slices
    of one [batch, L, 2N + 3] tensor (as x_proj's), delta a transposed view."""
    rows = dict(inputs)
    if "z" in inputs:
        xz = torch.cat([inputs["u"], inputs["z"]], dim=1).transpose(1, 2).contiguous()
        rows["u"], rows["z"] = xz.chunk(2, dim=-1)
    else:
        rows["u"] = inputs["u"].transpose(1, 2)
    x_dbl = torch.cat([torch.zeros_like(inputs["B"][:, :3]), inputs["B"], inputs["C"]], dim=1).transpose(1, 2)
    rows["B"], rows["C"] = x_dbl.contiguous()[..., 3:].chunk(2, dim=-1)
    rows["delta"] = inputs["delta"].transpose(1, 2)
    return rows


@pytest.mark.parametrize("backend", [*FAST_BACKENDS, "reference"])
@pytest.mark.parametrize("length", [1, 7, 300])
@pytest.mark.parametrize("n", [16, 5])
@pytest.mark.parametrize("with_options", [False, True], ids=["bare", "D-z-bias-softplus"])
@pytest.mark.parametrize("reverse", [False, True], ids=["forward", "reverse"])
def test_rows_layout_matches_reference(backend, length, n, with_options, reverse):
    """selective_scan_rows on strided views ([batch, L, d]; d = 13 leaves a partial block of 8
    channels) gives the reference's values, transposed; reversed, the reference's on the
    sequence flipped along L, flipped back."""
    inputs = make_inputs(3, 13, length, n, seed=length + n, with_options=with_options)
    flipped = {k: v.flip(-1) if v.dim() == 3 else v for k, v in inputs.items()}
    expected = selective_scan_reference(**(flipped if reverse else inputs), delta_softplus=with_options)
    expected = expected.flip(-1) if reverse else expected
    with torch.no_grad():
        rows = as_rows(inputs)
        got = ssm.selective_scan_rows(**rows, delta_softplus=with_options, backend=backend, reverse=reverse)
    assert got.shape == (3, length, 13)
    torch.testing.assert_close(got.transpose(1, 2), expected, rtol=RTOL, atol=ATOL)


def test_rows_layout_keeps_gradients_and_refuses_bad_shapes():
    """Under autograd the rows form runs the differentiable path; wrong shapes are named in the
    rows layout."""
    inputs = make_inputs(2, 4, 20, 16, seed=3, delta_range=(1e-3, 2.0))
    leaves = {k: v.clone().requires_grad_() for k, v in inputs.items()}
    out = ssm.selective_scan_rows(**as_rows(leaves), delta_softplus=True, backend=FAST_BACKENDS[-1])
    out.sum().backward()
    expected = {k: v.clone().requires_grad_() for k, v in inputs.items()}
    selective_scan_reference(**expected, delta_softplus=True).sum().backward()
    for name in inputs:
        torch.testing.assert_close(leaves[name].grad, expected[name].grad, rtol=RTOL, atol=ATOL, msg=name)
    rows = as_rows(inputs)
    with pytest.raises(ValueError, match=r"B must be \[batch, L, N\]"):
        ssm.selective_scan_rows(**dict(rows, B=rows["B"][:, :, :8]))
    with pytest.raises(ValueError, match=r"u and delta must be \[batch, L, d\]"):
        ssm.selective_scan_rows(**dict(rows, delta=rows["delta"][:, :5]))


def test_cuda_backend_needs_mamba_ssm_and_a_gpu():
    inputs = make_inputs(1, 4, 10, 16, seed=0)
    if "cuda" in available_backends():
        cuda = {k: v.cuda() for k, v in inputs.items()}
        expected = selective_scan_reference(**inputs)
        torch.testing.assert_close(selective_scan(**cuda, backend="cuda").cpu(), expected, rtol=RTOL, atol=ATOL)
    else:
        with pytest.raises(RuntimeError, match="mamba_ssm"):
            selective_scan(**inputs, backend="cuda")


def test_without_a_compiler_native_falls_back_to_chunked_with_one_warning(tmp_path):
    script = textwrap.dedent(
        """
        import warnings, torch
        from drivemamba.model.ssm import available_backends, selective_scan
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            x = torch.randn(1, 2, 5)
            for _ in range(3):
                selective_scan(x, x.abs(), -torch.ones(2, 4), torch.randn(1, 4, 5), torch.randn(1, 4, 5))
        messages = [str(w.message) for w in caught]
        print(available_backends())
        print(len(messages))
        print(messages[0])
        """
    )
    env = dict(os.environ, DRIVEMAMBA_CC="/nonexistent/cc", DRIVEMAMBA_CACHE_DIR=str(tmp_path))
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    backends, count, message = result.stdout.strip().splitlines()
    assert "native" not in backends
    assert count == "1"
    assert "falling back to 'chunked'" in message and "no C compiler" in message


def test_native_kernel_is_cached_and_rebuilt_in_a_fresh_cache(tmp_path):
    if shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler on this machine")
    script = "from drivemamba.model import ssm_native; print(ssm_native.is_available())"
    env = dict(os.environ, DRIVEMAMBA_CACHE_DIR=str(tmp_path))
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
        assert out.stdout.strip() == "True"
    assert len(list((tmp_path / "native").glob("selective_scan-*.so"))) == 1


@pytest.mark.parametrize("shape", [(2, 5, 19), (1, 16, 64), (3, 8, 7), (1, 24, 8)])
def test_the_kernels_relayout_of_b_and_c_is_a_padded_transpose(shape):
    from drivemamba.model import ssm_native

    x = torch.randn(*shape)
    n = shape[1]
    expected = torch.nn.functional.pad(x.transpose(1, 2), (0, -n % 8))
    assert torch.equal(ssm_native._steps_layout(x), expected)
