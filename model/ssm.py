"""The selective scan (Mamba's S6 recurrence) and its backends.

``selective_scan`` has the signature, the shapes and the maths of mamba_ssm's
``selective_scan_fn``::

    u, delta, z : [batch, d, L]      A : [d, N]      B, C : [batch, N, L]      D, delta_bias : [d]

    dt_t  = delta_t + delta_bias           (then softplus when delta_softplus)
    x_t   = exp(dt_t * A) * x_{t-1} + dt_t * B_t * u_t        x_{-1} = 0, x_t : [batch, d, N]
    y_t   = <C_t, x_t> + D * u_t
    out_t = y_t * silu(z_t)                                    -> [batch, d, L]

Backends (``available_backends()`` lists those usable here):

- ``reference``: the recurrence written out step by step; the ground truth of the tests.
- ``chunked``: plain tensor operations only (exp, multiply, add, slice, stack, reshape), so that
  it exports to ONNX without a custom operator, and autograd differentiates it. See
  ``selective_scan_chunked`` for the algorithm, its error bound and why it cannot overflow.
- ``native``: a fused C kernel for the CPU with its own backward kernel (``ssm_native``).
- ``cuda``: mamba_ssm's kernel, where mamba_ssm imports and the tensors are on a GPU.
- ``auto``: ``cuda`` for GPU tensors when present, else ``native`` on the CPU, else ``chunked``.
- ``fused_op``: the native scan as one opaque torch operator, which export turns into one ONNX
  node for runtimes with a fused kernel (``drivemamba.export.fused_scan``); forward only.

Training may use ``chunked`` (autograd) or ``native`` (custom backward); both are tested
against the reference's gradients.
"""

from __future__ import annotations

import functools
import importlib.util

import torch
import torch.nn.functional as F
from torch import Tensor

BACKENDS = ("reference", "chunked", "native", "cuda")

# Chunk length of the chunked form: the unrolled recurrence inside a chunk has this many steps,
# and each level up scans L / CHUNK_SIZE carries the same way. 32 keeps the ONNX graph around a
# hundred steps for L up to 32k while the per-step tensors stay large enough to vectorise.
CHUNK_SIZE = 32


def _exporting() -> bool:
    """Whether the code runs under a tracer or the ONNX exporter (no native calls, one graph)."""
    return torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()


def _prepare_delta(delta: Tensor, delta_bias: Tensor | None, delta_softplus: bool) -> Tensor:
    if delta_bias is not None:
        delta = delta + delta_bias[None, :, None]
    if delta_softplus:
        delta = F.softplus(delta)
    return delta


def _finish_output(y: Tensor, u: Tensor, D: Tensor | None, z: Tensor | None) -> Tensor:
    if D is not None:
        y = y + u * D[None, :, None]
    if z is not None:
        y = y * F.silu(z)
    return y


def selective_scan_reference(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
) -> Tensor:
    """The recurrence one time step at a time, in float32 (mamba_ssm's ``selective_scan_ref``)."""
    dtype = u.dtype
    u, delta, A, B, C = (t.float() for t in (u, delta, A, B, C))
    delta = _prepare_delta(delta, None if delta_bias is None else delta_bias.float(), delta_softplus)
    batch, d, length = u.shape
    x = u.new_zeros(batch, d, A.shape[1])
    ys = []
    for t in range(length):
        dt = delta[:, :, t, None]  # [batch, d, 1]
        x = torch.exp(dt * A) * x + dt * B[:, None, :, t] * u[:, :, t, None]
        ys.append(torch.einsum("bdn,bn->bd", x, C[:, :, t]))
    y = torch.stack(ys, dim=-1) if ys else u.new_zeros(batch, d, 0)
    D = None if D is None else D.float()
    z = None if z is None else z.float()
    return _finish_output(y, u, D, z).to(dtype)


def _linear_recurrence(a: Tensor, b: Tensor, chunk: int) -> Tensor:
    """All states of x_t = a_t * x_{t-1} + b_t (x_{-1} = 0) along dim -2; a, b: [..., L, N].

    A two-level scheme, applied recursively: inside each chunk of ``chunk`` steps the
    recurrence is unrolled, every step running for all chunks at once; each chunk's end state
    and its total decay (the product of its a's) then form a sequence ``chunk`` times shorter,
    scanned the same way one level up, and the carry into each chunk is added back with the
    running product of decays inside it. The number of operations is about ``chunk`` per
    level, and there are ceil(log_chunk(L)) levels, so a graph for L = 32k has ~3 levels.
    """
    length = a.shape[-2]
    if length <= chunk:
        states, x = [], torch.zeros_like(b[..., 0, :])
        for t in range(length):
            x = a[..., t, :] * x + b[..., t, :]
            states.append(x)
        return torch.stack(states, dim=-2)

    n_chunks = -(-length // chunk)
    pad = n_chunks * chunk - length
    if pad:  # padded steps come after the real ones, so they change none of them
        # (torch.cat rather than F.pad: the ONNX exporter mistranslates this pad of a 4-D tensor)
        a = torch.cat([a, torch.ones_like(a[..., :pad, :])], dim=-2)
        b = torch.cat([b, torch.zeros_like(b[..., :pad, :])], dim=-2)
    lead = a.shape[:-2]
    a = a.reshape(*lead, n_chunks, chunk, a.shape[-1])
    b = b.reshape(*lead, n_chunks, chunk, b.shape[-1])

    # Within-chunk states from a zero start, and the running product of decays P_t <= 1.
    local, decay = [], []
    x = torch.zeros_like(b[..., 0, :])
    p = torch.ones_like(a[..., 0, :])
    for t in range(chunk):
        a_t = a[..., t, :]
        x = a_t * x + b[..., t, :]
        p = p * a_t
        local.append(x)
        decay.append(p)
    local_t = torch.stack(local, dim=-2)  # [..., n_chunks, chunk, N]
    decay_t = torch.stack(decay, dim=-2)

    # States at the chunk ends, carried across chunks: the same recurrence one level up.
    ends = _linear_recurrence(decay_t[..., -1, :], local_t[..., -1, :], chunk)  # [..., n_chunks, N]
    carry_in = torch.cat([torch.zeros_like(ends[..., :1, :]), ends[..., :-1, :]], dim=-2)  # entering each chunk
    states = local_t + decay_t * carry_in.unsqueeze(-2)
    return states.reshape(*lead, n_chunks * chunk, states.shape[-1])[..., :length, :]


def selective_scan_chunked(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    chunk_size: int = CHUNK_SIZE,
) -> Tensor:
    """The scan in plain tensor operations, vectorised over chunks (see ``_linear_recurrence``).

    Overflow and underflow: the recurrence is evaluated as an associative (a, b) scan with
    a = exp(dt * A). For A <= 0 (Mamba's A = -exp(A_log)) every a and every product of a's is
    in [0, 1], so nothing overflows, and a product that underflows to 0 is the correct limit of
    a decay that has forgotten everything. The tempting alternative, exp(cumsum(dt * A)) with a
    division by the cumulative decay, overflows as soon as a chunk's total log-decay passes
    ~88 (about one step with dt = 20 and A = -5), which is why it is not used.

    Error bound: each state is a sum of terms b_s * prod(a) with non-negative weights <= 1. Every
    term passes through at most ``chunk + levels * chunk`` multiply-adds, each adding one
    rounding of at most 2^-24 relative, and decays <= 1 do not amplify earlier errors, so
    |x_hat - x| <= (levels + 1) * chunk * 2^-24 * sum_s |b_s| * prod(a)  (about 6e-6 relative
    for chunk 32 and L <= 32k, two orders below mamba's fp32 test tolerance rtol 6e-4).

    Cost: the states [batch, d, L, N] are materialised (as autograd needs them anyway); memory
    is a few times batch * d * L * N floats.
    """
    dtype = u.dtype
    u, delta, A, B, C = (t.float() for t in (u, delta, A, B, C))
    dt = _prepare_delta(delta, None if delta_bias is None else delta_bias.float(), delta_softplus)
    batch, d, length = u.shape
    per_channel = batch * length * A.shape[1]
    if _exporting() or d * per_channel <= _BLOCK_ELEMENTS:
        y = _chunked_core(u, dt, A, B, C, chunk_size)
    else:  # eager: a few channels at a time, so the [.., L, N] temporaries stay in cache
        step = max(1, _BLOCK_ELEMENTS // per_channel)
        y = torch.cat(
            [
                _chunked_core(u[:, i : i + step], dt[:, i : i + step], A[i : i + step], B, C, chunk_size)
                for i in range(0, d, step)
            ],
            dim=1,
        )
    D = None if D is None else D.float()
    z = None if z is None else z.float()
    return _finish_output(y, u, D, z).to(dtype)


# Eager runs of the chunked form split the channels so that each block's [batch, d, L, N]
# temporaries hold about this many floats (4 MiB): fresh multi-hundred-MB tensors cost more in
# page faults than in arithmetic. An exported graph keeps one block (the runtime plans memory).
_BLOCK_ELEMENTS = 1 << 20


def _chunked_core(u: Tensor, dt: Tensor, A: Tensor, B: Tensor, C: Tensor, chunk_size: int) -> Tensor:
    """y = <C_t, x_t> of the recurrence, with dt final (biased, softplus-ed); float32 inputs."""
    a = torch.exp(dt.unsqueeze(-1) * A[None, :, None, :])  # [batch, d, L, N]
    b = (dt * u).unsqueeze(-1) * B.transpose(1, 2).unsqueeze(1)  # [batch, d, L, N]
    states = _linear_recurrence(a, b, chunk_size)
    return torch.einsum("bdln,bnl->bdl", states, C)


@functools.cache
def _cuda_scan():
    """mamba_ssm's selective_scan_fn, or None when it is not installed."""
    if importlib.util.find_spec("mamba_ssm") is None:
        return None
    try:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn
    except Exception:  # mamba_ssm needs triton and a matching CUDA build
        return None
    return selective_scan_fn


def available_backends(device: torch.device | str | None = None) -> list[str]:
    """The backend names usable here (for ``device``'s tensors when given)."""
    from drivemamba.model import ssm_native

    names = ["reference", "chunked"]
    if ssm_native.is_available():
        names.append("native")
    cuda_ok = _cuda_scan() is not None and torch.cuda.is_available()
    if cuda_ok and (device is None or torch.device(device).type == "cuda"):
        names.append("cuda")
    if device is not None and torch.device(device).type != "cpu":
        names = [n for n in names if n != "native"]
    return names


def _auto_backend(u: Tensor) -> str:
    from drivemamba.model import ssm_native

    if u.is_cuda and _cuda_scan() is not None:
        return "cuda"
    if u.device.type == "cpu" and not _exporting():
        if ssm_native.is_available(warn=True):
            return "native"
    return "chunked"


def _check_shapes(
    u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor | None, z: Tensor | None,
    delta_bias: Tensor | None, rows: bool = False,
) -> None:  # fmt: skip
    """ValueError unless the inputs have mamba's shapes (the module docstring), or with ``rows``
    those of ``selective_scan_rows`` (the sequence axis before the channels)."""

    def seq(batch: int, channels: int, length: int, name: str) -> tuple[tuple[int, int, int], str]:
        if rows:
            return (batch, length, channels), f"[batch, L, {name}]"
        return (batch, channels, length), f"[batch, {name}, L]"

    if u.dim() != 3 or delta.shape != u.shape:
        layout = seq(0, 0, 0, "d")[1]
        raise ValueError(f"u and delta must be {layout} alike, got {tuple(u.shape)}, {tuple(delta.shape)}")
    batch, d, length = (u.shape[0], u.shape[2], u.shape[1]) if rows else u.shape
    if A.shape[0] != d or A.dim() != 2:
        raise ValueError(f"A must be [d={d}, N], got {tuple(A.shape)}")
    shape, text = seq(batch, A.shape[1], length, "N")
    for name, t in (("B", B), ("C", C)):
        if t.shape != shape:
            raise ValueError(f"{name} must be {text} = {shape}, got {tuple(t.shape)}")
    if z is not None and z.shape != u.shape:
        raise ValueError(f"z must be shaped like u {tuple(u.shape)}, got {tuple(z.shape)}")
    for name, t in (("D", D), ("delta_bias", delta_bias)):
        if t is not None and t.shape != (d,):
            raise ValueError(f"{name} must be [d={d}], got {tuple(t.shape)}")


def selective_scan(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    backend: str = "auto",
) -> Tensor:
    """Run the selective scan (shapes and maths in the module docstring) on ``backend``.

    ``auto`` picks the fastest backend for the tensors' device; while tracing for ONNX export it
    picks ``chunked``, the form that exports with plain operators.
    """
    _check_shapes(u, delta, A, B, C, D, z, delta_bias)
    if backend == "auto":
        backend = _auto_backend(u)
    args = (u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    if backend == "reference":
        return selective_scan_reference(*args)
    if backend == "chunked":
        return selective_scan_chunked(*args)
    if backend == "native":
        from drivemamba.model import ssm_native

        return ssm_native.selective_scan_native(*args)
    if backend == "fused_op":  # one opaque operator, for export to a runtime with a fused kernel
        from drivemamba.model import fused_ops

        if D is None or z is None or delta_bias is None:
            raise ValueError("the fused_op backend needs D, z and delta_bias")
        return fused_ops.selective_scan_op(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    if backend == "cuda":
        fn = _cuda_scan()
        if fn is None or not u.is_cuda:
            raise RuntimeError("the cuda backend needs mamba_ssm installed and CUDA tensors")
        return fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    raise ValueError(f"unknown selective-scan backend {backend!r}; choose from auto, {', '.join(BACKENDS)}")


def selective_scan_rows(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    backend: str = "auto",
    reverse: bool = False,
) -> Tensor:
    """``selective_scan`` with the sequence axis before the channels, as a layer's token rows lie:
    u, delta, z [batch, L, d]; B, C [batch, L, N]; returns [batch, L, d]. Same maths, same backends.
    ``reverse``: the recurrence runs from the last step to the first (what flipping the inputs
    along L, scanning and flipping the output back gives, which the other backends do).

    ``native`` (where no gradient is needed) and ``fused_op`` read and write the rows where they
    are, in any strides: no transposes to mamba's [batch, d, L] and back, which cost a Mamba layer
    about as much as its x_proj in torch and several Transpose nodes per scan in onnxruntime.
    The other backends, and ``native`` under autograd, run ``selective_scan`` on transposed views.
    """
    _check_shapes(u, delta, A, B, C, D, z, delta_bias, rows=True)
    if backend == "auto":
        backend = _auto_backend(u)
    inputs = (u, delta, A, B, C, D, z, delta_bias)
    needs_grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in inputs)
    if backend == "native" and not needs_grad:
        from drivemamba.model import ssm_native

        return ssm_native.selective_scan_native_rows(*inputs, delta_softplus, reverse)
    if backend == "fused_op":
        from drivemamba.model import fused_ops

        if D is None or z is None or delta_bias is None:
            raise ValueError("the fused_op backend needs D, z and delta_bias")
        return fused_ops.selective_scan_rows_op(*inputs, delta_softplus, reverse)

    def prepare(t: Tensor | None) -> Tensor | None:  # mamba's layout, in scan order
        return None if t is None else (t.flip(1) if reverse else t).transpose(1, 2)

    u, delta, B, C, z = map(prepare, (u, delta, B, C, z))
    out = selective_scan(u, delta, A, B, C, D, z, delta_bias, delta_softplus, backend).transpose(1, 2)
    return out.flip(1) if reverse else out
