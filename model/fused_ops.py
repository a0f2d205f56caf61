"""The selective scan and the causal convolution as opaque torch operators, for export.

``drivemamba::selective_scan``, ``drivemamba::selective_scan_rows`` and
``drivemamba::causal_conv1d_silu`` run the native kernels (forward only). The model calls them
when its scan backend is ``"fused_op"``, as export sets it, so that torch.onnx sees one node per
scan; ``drivemamba.export.fused_scan`` translates them to the ONNX nodes that the onnxruntime
library runs. Importing this module registers them.
"""

from __future__ import annotations

import torch
from torch import Tensor


@torch.library.custom_op("drivemamba::selective_scan", mutates_args=())
def selective_scan_op(
    u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor, z: Tensor, delta_bias: Tensor,
    delta_softplus: bool,
) -> Tensor:  # fmt: skip
    """The scan as one opaque operator (forward only), run by the native kernel."""
    from drivemamba.model.ssm_native import selective_scan_native

    with torch.no_grad():
        return selective_scan_native(u, delta, A, B, C, D, z, delta_bias, delta_softplus)


@selective_scan_op.register_fake
def _(u, delta, A, B, C, D, z, delta_bias, delta_softplus):
    return torch.empty_like(u)


@torch.library.custom_op("drivemamba::selective_scan_rows", mutates_args=())
def selective_scan_rows_op(
    u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor, z: Tensor, delta_bias: Tensor,
    delta_softplus: bool, reverse: bool,
) -> Tensor:  # fmt: skip
    """The scan in ``ssm.selective_scan_rows``'s layout (u, delta, z [B, L, d]; B, C [B, L, N]) as
    one opaque operator (forward only): the node with ``layout = 1`` (and ``reverse``)."""
    from drivemamba.model.ssm_native import selective_scan_native_rows

    with torch.no_grad():
        return selective_scan_native_rows(u, delta, A, B, C, D, z, delta_bias, delta_softplus, reverse)


@selective_scan_rows_op.register_fake
def _(u, delta, A, B, C, D, z, delta_bias, delta_softplus, reverse):
    return torch.empty(u.shape, dtype=u.dtype, device=u.device)


@torch.library.custom_op("drivemamba::causal_conv1d_silu", mutates_args=())
def causal_conv1d_silu_op(x: Tensor, weight: Tensor, bias: Tensor, reverse: bool) -> Tensor:
    """A B-Mamba direction's causal depthwise convolution and SiLU on [B, L, d] rows as one opaque
    operator (forward only): the node ``drivemamba::CausalConv1dSiLU``."""
    from drivemamba.model.ssm_native import causal_conv1d_silu_rows

    with torch.no_grad():
        return causal_conv1d_silu_rows(x, weight, bias, reverse)


@causal_conv1d_silu_op.register_fake
def _(x, weight, bias, reverse):
    return torch.empty(x.shape, dtype=x.dtype, device=x.device)
