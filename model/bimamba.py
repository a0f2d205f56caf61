"""The bidirectional Mamba layer (Vision Mamba's "v2" B-Mamba) and its pre-norm residual block.

One layer reads a token sequence in both directions::

    x, z      = in_proj(h)                              (shared by both directions)
    forward   = ssm_f(x, z)                             (conv1d, x_proj, dt_proj, A_log, D: forward's)
    backward  = flip(ssm_b(flip(x), flip(z)))           (conv1d_b, x_proj_b, dt_proj_b, A_b_log, D_b)
    out       = out_proj((forward + backward) / 2)      (shared)

where ssm(x, z) = selective_scan(silu(conv1d(x)), dt, A, B, C, D, z) with dt, B, C from x_proj of
the convolved x, as in Mamba. ``BiMambaBlock`` adds the pre-norm residual: h + layer(norm(h)).
Everything runs on the [batch, L, channels] token rows; the native kernels (and the fused ONNX
nodes) run the causal convolution and the scan on them in place, the backward direction read
from the last token back, so its flips are never materialised (other backends do flip).

Validity mask: DriveMamba's sequences hold memory slots that may be empty. A token marked
invalid must not change any valid token's output, whatever its content. Zeroing it is not
enough (the conv mixes neighbours, and the dt bias alone would still decay the state), so an
invalid token's input is zeroed before the conv and after it, and its delta (before the bias
and softplus, which the scan applies) is set to -100, so that dt = softplus(-100 + bias) < 1e-40:
exp(dt * A) = 1 and dt * B * u = 0 in float32, and the state passes the token unchanged in both
directions. (Setting dt itself to 0 would need the softplus outside the scan, where it costs
as much as the native scan's whole recurrence.)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from drivemamba.model import ssm
from drivemamba.model.ssm import selective_scan_rows

# delta of an invalid token: softplus(-100 + bias) underflows to 0 for any bias below ~10.
INVALID_DELTA = 100.0


def causal_conv1d_silu(x: Tensor, conv: nn.Conv1d, backend: str, reverse: bool = False) -> Tensor:
    """silu(conv(x)) over [batch, L, d] rows, causal: the first L outputs of the left-padded
    depthwise convolution, as Mamba's; with ``reverse``, causal in reversed time (the backward
    direction's, on the unflipped rows). Where the scan runs natively (and no gradient is needed)
    one C kernel does it on the rows in place (nano: ~20x less time than Conv1d on the transposed
    rows, the transposes and the SiLU); exported with the fused scan it is one node; otherwise
    torch's Conv1d, as in training."""
    if backend == "auto":
        backend = ssm._auto_backend(x)
    if backend == "fused_op":
        from drivemamba.model import fused_ops

        return fused_ops.causal_conv1d_silu_op(x, conv.weight, conv.bias, reverse)
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or conv.weight.requires_grad)
    if backend == "native" and not needs_grad:
        from drivemamba.model import ssm_native

        return ssm_native.causal_conv1d_silu_rows(x, conv.weight, conv.bias, reverse)
    if reverse:
        x = x.flip(1)
    out = F.silu(conv(x.transpose(1, 2))[..., : x.shape[1]]).transpose(1, 2)
    return out.flip(1) if reverse else out


class _Direction(nn.Module):
    """The parameters one direction owns: conv1d, x_proj, dt_proj, A_log and D (Mamba's init)."""

    def __init__(
        self,
        d_inner: int,
        d_state: int,
        d_conv: int,
        dt_rank: int,
        dt_min: float,
        dt_max: float,
        dt_init_floor: float,
    ) -> None:
        super().__init__()
        self.d_state, self.dt_rank = d_state, dt_rank
        self.conv1d = nn.Conv1d(d_inner, d_inner, d_conv, groups=d_inner, padding=d_conv - 1, bias=True)
        self.x_proj = nn.Linear(d_inner, dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(dt_rank, d_inner, bias=True)

        # dt_proj: weights uniform in +-dt_rank^-0.5; its bias is the inverse softplus of dt drawn
        # log-uniformly in [dt_min, dt_max] (floored), so softplus(bias) starts at those dt's.
        bound = dt_rank**-0.5
        nn.init.uniform_(self.dt_proj.weight, -bound, bound)
        dt = torch.exp(torch.rand(d_inner) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        dt = dt.clamp(min=dt_init_floor)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        self.dt_proj.bias._no_reinit = True

        # S4D-real: A = -(1..N) per channel, stored as its log; D = 1. Neither gets weight decay.
        a = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(d_inner, 1)
        self.A_log = nn.Parameter(torch.log(a))
        self.A_log._no_weight_decay = True
        self.D = nn.Parameter(torch.ones(d_inner))
        self.D._no_weight_decay = True

    def forward(self, x: Tensor, z: Tensor, valid: Tensor | None, backend: str, reverse: bool = False) -> Tensor:
        """x, z: [batch, L, d_inner] (views of in_proj's output); valid: [batch, L] bool or None.
        Returns [batch, L, d_inner]. The convolution and the scan take the token rows as they are
        (``selective_scan_rows``); ``reverse`` runs both from the last token to the first, which
        equals flipping x, z and valid along L, running forward and flipping the output back."""
        if valid is not None:
            x = x * valid[..., None].to(x.dtype)
        x = causal_conv1d_silu(x, self.conv1d, backend, reverse)  # [batch, L, d_inner]
        x_dbl = self.x_proj(x)  # [batch, L, dt_rank + 2N]
        dt, B, C = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        delta = F.linear(dt, self.dt_proj.weight)  # [batch, L, d_inner]; bias in the scan
        if valid is not None:  # arithmetic, not torch.where: it exports to plain ONNX operators
            mask = valid[..., None].to(x.dtype)
            delta = delta * mask + (mask - 1.0) * INVALID_DELTA
            x = x * mask
        A = -torch.exp(self.A_log.float())
        return selective_scan_rows(
            x,
            delta,
            A,
            B,
            C,
            self.D.float(),
            z,
            delta_bias=self.dt_proj.bias.float(),
            delta_softplus=True,
            backend=backend,
            reverse=reverse,
        )


class BiMamba(nn.Module):
    """Vision Mamba's bidirectional Mamba mixer ("v2"): in_proj and out_proj shared, the SSM
    parameters separate per direction, the two outputs averaged. Input and output [batch, L, d_model].

    Initialisation (Mamba's): ``n_layers`` rescales out_proj by 1/sqrt(n_layers). The backward
    direction gets the same dt_proj initialisation as the forward one. Vision Mamba's released
    code leaves dt_proj_b at the default Linear init with its bias zeroed by the model-level
    init (so its dt starts at softplus(0) = 0.69 for every channel), which looks like an
    accident of which parameters were flagged ``_no_reinit``; we do not copy it, so both
    directions start with the same spread of time scales.
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        dt_rank: int | None = None,
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        n_layers: int = 1,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        self.d_model, self.d_inner = d_model, expand * d_model
        self.backend = backend
        dt_rank = dt_rank or math.ceil(d_model / 16)
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=False)
        self.forward_ssm = _Direction(self.d_inner, d_state, d_conv, dt_rank, dt_min, dt_max, dt_init_floor)
        self.backward_ssm = _Direction(self.d_inner, d_state, d_conv, dt_rank, dt_min, dt_max, dt_init_floor)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)
        with torch.no_grad():  # GPT-2's rescaling of the residual branch, as mamba_ssm applies it
            self.out_proj.weight /= math.sqrt(n_layers)

    def forward(self, hidden: Tensor, valid: Tensor | None = None) -> Tensor:
        """hidden: [batch, L, d_model]; valid: [batch, L] bool (True = a real token) or None."""
        xz = self.in_proj(hidden)  # [batch, L, 2 d_inner]
        x, z = xz.chunk(2, dim=-1)  # each [batch, L, d_inner]
        y_forward = self.forward_ssm(x, z, valid, self.backend)
        # The backward direction: the same x and z read from the last token to the first. The
        # native kernels (and the fused ONNX nodes) run in reverse on the rows as they are; the
        # other backends flip x, z and the output along the sequence (torch's and onnxruntime's
        # flips copy: ~0.4 ms each for nano).
        y_backward = self.backward_ssm(x, z, valid, self.backend, reverse=True)
        return self.out_proj((y_forward + y_backward) / 2)


class BiMambaBlock(nn.Module):
    """Pre-norm residual block around a B-Mamba layer: h + BiMamba(LayerNorm(h + pos)).

    ``pos`` (optional, like h) is a position embedding added to the layer's input only, so the
    residual stream carries content and every layer sees the positions afresh (as DETR-style
    decoders add query positions at every layer)."""

    def __init__(self, d_model: int, n_layers: int = 1, backend: str = "auto", **mamba_kwargs) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_model)
        self.mixer = BiMamba(d_model, n_layers=n_layers, backend=backend, **mamba_kwargs)

    def forward(self, hidden: Tensor, valid: Tensor | None = None, pos: Tensor | None = None) -> Tensor:
        return hidden + self.mixer(self.norm(hidden if pos is None else hidden + pos), valid)
