"""The ``native`` selective-scan backend: a fused C kernel for the CPU, built on first use.

``csrc/selective_scan.c`` holds a forward and a backward kernel for the core recurrence. The
first call compiles it with the system's C compiler (``$DRIVEMAMBA_CC``, else ``$CC``, else
``cc``) into a cache folder (``$DRIVEMAMBA_CACHE_DIR``, else ``~/.cache/drivemamba``), keyed by
the source, the flags and the processor, and loads it with ctypes (which releases the GIL while
the kernel runs). Without a compiler the backend is unavailable, ``auto`` falls back to
``chunked``, and one warning says why.

Everything of the scan runs in C, the bias, the softplus, D and the silu(z) gate included (in
torch these elementwise passes cost as much as the recurrence itself); python only transposes
B and C to [batch, L, N] and pads N to a multiple of 8. ``_NativeScan`` is the autograd
Function; its backward is the C backward kernel.

``selective_scan_native_rows`` (forward only) takes the model's [batch, L, d] token rows in
any strides: blocks of 8 adjacent channels run one channel to a vector lane, reading and writing
each step's 8 values in place; other strides are gathered into per-channel rows. In the model
this saves the copies to and from mamba's layout (nano, torch eager: ~5% of a frame).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

SOURCE = Path(__file__).with_name("csrc") / "selective_scan.c"
FLAGS = ["-O3", "-march=native", "-fopenmp", "-shared", "-fPIC", "-std=gnu11"]  # gnu11: FMA contraction
MAX_STATE = 256
VECTOR_WIDTH = 8  # the kernel's state length must be a multiple of this

_warned = False


def _cache_dir() -> Path:
    root = os.environ.get("DRIVEMAMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "drivemamba"
    )
    return Path(root) / "native"


def _compiler() -> str | None:
    name = os.environ.get("DRIVEMAMBA_CC") or os.environ.get("CC") or "cc"
    return shutil.which(name)


def _cpu_signature() -> str:
    """What -march=native depends on: the processor's model and flags."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        keep = [line for line in lines if line.startswith(("model name", "flags"))][:2]
        return "\n".join(keep)
    except OSError:
        return platform.processor()


def compile_library(name: str, sources: list[Path]) -> Path:
    """Compile C ``sources`` into one shared library in the cache (once per source, the headers
    beside them, flags and processor) with the kernel's flags; its path. RuntimeError without a
    compiler or on errors."""
    compiler = _compiler()
    if compiler is None:
        raise RuntimeError("no C compiler found (set DRIVEMAMBA_CC or CC, or install gcc)")
    digest = hashlib.sha256(" ".join(FLAGS).encode() + _cpu_signature().encode())
    headers = sorted({header for source in sources for header in source.parent.glob("*.h")})
    for path in [*sources, *headers]:
        digest.update(path.read_bytes())
    target = _cache_dir() / f"{name}-{digest.hexdigest()[:16]}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    # Compile to a private name, then rename: concurrent first uses never load a partial file.
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        partial = Path(tmp) / target.name
        result = subprocess.run(
            [compiler, *FLAGS, *map(str, sources), "-o", str(partial), "-lm"], capture_output=True, text=True
        )
        if result.returncode != 0:
            names = ", ".join(source.name for source in sources)
            raise RuntimeError(f"compiling {names} failed:\n{result.stderr.strip()}")
        os.replace(partial, target)
    return target


@functools.cache
def _library() -> ctypes.CDLL | str:
    """The loaded kernel library, or the reason it could not be had."""
    try:
        lib = ctypes.CDLL(str(compile_library("selective_scan", [SOURCE])))
    except (RuntimeError, OSError) as error:
        return str(error)
    p, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    lib.drivemamba_scan_fwd.argtypes = [p] * 8 + [i32] + [p] * 2 + [i64] * 4 + [i32]
    lib.drivemamba_scan_fwd.restype = i32
    strides = ctypes.POINTER(i64)
    lib.drivemamba_scan_fwd_strided.argtypes = [p, strides, p, strides] + [p] * 5 + [strides, p, i32, i32, p, strides]
    lib.drivemamba_scan_fwd_strided.argtypes += [i64] * 4 + [i32]
    lib.drivemamba_scan_fwd_strided.restype = i32
    lib.drivemamba_causal_conv1d_silu.argtypes = [p, strides, p, p, i32, p] + [i64] * 5 + [i32]
    lib.drivemamba_causal_conv1d_silu.restype = i32
    lib.drivemamba_scan_bwd.argtypes = [p] * 8 + [i32] + [p] * 10 + [i64] * 4 + [i32]
    lib.drivemamba_scan_bwd.restype = i32
    lib.drivemamba_state_to_steps.argtypes = [p, p] + [i64] * 4 + [i32]
    lib.drivemamba_state_to_steps.restype = i32
    return lib


def is_available(warn: bool = False) -> bool:
    """Whether the kernel compiled and loaded; with ``warn``, say once why not."""
    global _warned
    lib = _library()
    if isinstance(lib, str):
        if warn and not _warned:
            warnings.warn(f"native selective scan unavailable, falling back to 'chunked': {lib}", stacklevel=3)
            _warned = True
        return False
    return True


def _lib() -> ctypes.CDLL:
    lib = _library()
    if isinstance(lib, str):
        raise RuntimeError(f"native selective scan unavailable: {lib}")
    return lib


def _ptr(t: Tensor | None) -> int | None:
    """A tensor's data pointer for ctypes; None (NULL) for an absent optional input."""
    return None if t is None else t.data_ptr()


def _pointers(*tensors: Tensor | None) -> list[int | None]:
    return [_ptr(t) for t in tensors]


class _NativeScan(torch.autograd.Function):
    """The whole scan on the C kernels. Inputs are float32 contiguous CPU tensors, B and C in the
    kernel's [batch, L, N] layout with N a multiple of 8; D, z, delta_bias may be None."""

    @staticmethod
    def forward(ctx, u, delta, A, B, C, D, z, delta_bias, delta_softplus: bool):
        batch, d, length = u.shape
        out = torch.empty_like(u)
        keep_ypre = z is not None and any(ctx.needs_input_grad)
        ypre = torch.empty_like(u) if keep_ypre else None  # y before the gate, for dz
        inputs = _pointers(u, delta, A, B, C, D, z, delta_bias)
        status = _lib().drivemamba_scan_fwd(
            *inputs, int(delta_softplus), *_pointers(out, ypre), batch, d, length, A.shape[1], torch.get_num_threads()
        )
        if status != 0:
            raise RuntimeError(f"native selective scan forward failed (status {status})")
        ctx.save_for_backward(u, delta, A, B, C, D, z, delta_bias, ypre)
        ctx.delta_softplus = delta_softplus
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        u, delta, A, B, C, D, z, delta_bias, ypre = ctx.saved_tensors
        batch, d, length = u.shape
        n = A.shape[1]
        threads = torch.get_num_threads()
        g = grad_out.float().contiguous()
        du, ddelta = torch.empty_like(u), torch.empty_like(delta)
        dA = torch.zeros_like(A)
        dD = None if D is None else torch.zeros_like(D)
        dz = None if z is None else torch.empty_like(z)
        dbias = None if delta_bias is None else torch.zeros_like(delta_bias)
        parts = torch.zeros(2, threads, batch, length, n)  # per-thread dB and dC
        inputs = _pointers(u, delta, A, B, C, D, z, delta_bias)
        grads = _pointers(du, ddelta, dA, parts[0], parts[1], dD, dz, dbias)
        status = _lib().drivemamba_scan_bwd(
            *inputs, int(ctx.delta_softplus), *_pointers(ypre, g), *grads, batch, d, length, n, threads
        )
        if status != 0:
            raise RuntimeError(f"native selective scan backward failed (status {status})")
        dB, dC = parts.sum(dim=1).unbind(0)
        return du, ddelta, dA, dB, dC, dD, dz, dbias, None


def selective_scan_native(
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
    """``selective_scan`` on the C kernels (CPU tensors; computed in float32)."""

    def f32(t: Tensor | None) -> Tensor | None:
        return None if t is None else t.float().contiguous()

    tensors = (u, delta, A, B, C, D, z, delta_bias)
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors):
        A, B, C = _kernel_state_inputs(u, A, B.transpose(1, 2), C.transpose(1, 2))  # B, C: [batch, L, N]
    else:  # no gradient through the re-layout: the kernel's own, faster one
        A, B, C = _kernel_A(u, A), _steps_layout(B), _steps_layout(C)
    out = _NativeScan.apply(f32(u), f32(delta), A, B, C, f32(D), f32(z), f32(delta_bias), delta_softplus)
    return out.to(u.dtype)


def _steps_layout(x: Tensor) -> Tensor:
    """B or C [batch, N, L] -> the kernel's [batch, L, N padded to a multiple of 8], float32."""
    x = x.float().contiguous()
    batch, n, length = x.shape
    out = torch.empty(batch, length, n + (-n % VECTOR_WIDTH))
    status = _lib().drivemamba_state_to_steps(
        _ptr(x), _ptr(out), batch, n, length, out.shape[2], torch.get_num_threads()
    )
    if status != 0:
        raise RuntimeError(f"native state re-layout failed (status {status})")
    return out


def _kernel_state_inputs(u: Tensor, A: Tensor, B: Tensor, C: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A [d, N] and B, C [batch, L, N] as the kernel reads them: float32, contiguous, N padded
    with zeros to a multiple of 8 (a padded state starts at 0, never decays, never receives or
    gives). Refuses what the kernel cannot run: tensors off the CPU, N above MAX_STATE."""
    pad = -A.shape[1] % VECTOR_WIDTH
    A, B, C = _kernel_A(u, A), B.float(), C.float()
    if pad:
        B, C = F.pad(B, (0, pad)), F.pad(C, (0, pad))
    return A, B.contiguous(), C.contiguous()


def _kernel_A(u: Tensor, A: Tensor) -> Tensor:
    """A [d, N] float32, contiguous, N padded with zeros (see ``_kernel_state_inputs``), after the
    checks of what the kernel cannot run."""
    if u.device.type != "cpu":
        raise RuntimeError("the native selective scan runs on CPU tensors only")
    if A.shape[1] > MAX_STATE:
        raise ValueError(f"the native selective scan supports N <= {MAX_STATE}, got {A.shape[1]}")
    return F.pad(A.float(), (0, -A.shape[1] % VECTOR_WIDTH)).contiguous()


def selective_scan_native_rows(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    reverse: bool = False,
) -> Tensor:
    """``ssm.selective_scan_rows`` on the C kernel, forward only: u, delta, z [batch, L, d] in any
    strides (read where they lie), B, C [batch, L, N]; returns a contiguous [batch, L, d]. With
    ``reverse`` the recurrence runs from the last step to the first."""
    A, B, C = _kernel_state_inputs(u, A, B, C)
    batch, length, d = u.shape
    u, delta = u.float(), delta.float()
    z = None if z is None else z.float()
    D = None if D is None else D.float().contiguous()
    delta_bias = None if delta_bias is None else delta_bias.float().contiguous()
    out = torch.empty(batch, length, d)

    def strides(t: Tensor | None):  # (batch, step, channel) strides in floats
        return None if t is None else (ctypes.c_int64 * 3)(*t.stride())

    with torch.no_grad():
        status = _lib().drivemamba_scan_fwd_strided(
            _ptr(u), strides(u), _ptr(delta), strides(delta), *_pointers(A, B, C, D, z), strides(z),
            _ptr(delta_bias), int(delta_softplus), int(reverse), _ptr(out), strides(out), batch, d, length, A.shape[1],
            torch.get_num_threads(),
        )  # fmt: skip
    if status != 0:
        raise RuntimeError(f"native selective scan forward failed (status {status})")
    return out


def causal_conv1d_silu_rows(x: Tensor, weight: Tensor, bias: Tensor | None = None, reverse: bool = False) -> Tensor:
    """silu(causal depthwise conv1d) on [batch, L, d] rows in any strides, forward only: what
    ``F.silu(nn.Conv1d(d, d, K, groups=d, padding=K - 1)(x.transpose(1, 2))[..., :L])`` gives,
    transposed, without the transposes. weight: [d, 1, K]; returns a contiguous [batch, L, d].
    With ``reverse``, the same over the time-reversed sequence, returned in the original order."""
    if x.device.type != "cpu":
        raise RuntimeError("the native convolution runs on CPU tensors only")
    batch, length, d = x.shape
    if weight.shape[0] != d or weight.shape[1] != 1:
        raise ValueError(f"weight must be [d={d}, 1, K], got {tuple(weight.shape)}")
    x = x.float()
    w = weight.detach().float().reshape(d, -1).contiguous()
    b = None if bias is None else bias.detach().float().contiguous()
    out = torch.empty(batch, length, d)
    with torch.no_grad():
        status = _lib().drivemamba_causal_conv1d_silu(
            _ptr(x), (ctypes.c_int64 * 3)(*x.stride()), _ptr(w), _ptr(b), int(reverse), _ptr(out), d, batch, length,
            d, w.shape[1],
            torch.get_num_threads(),
        )  # fmt: skip
    if status != 0:
        raise RuntimeError(f"native causal convolution failed (status {status})")
    return out
