"""The selective scan as one ONNX node, for runtimes with a fused kernel.

Exported with ``scan="fused"``, every selective scan of the model becomes one node
``ai.onnx.contrib::SelectiveScan`` (inputs u, delta, A, B, C, D, z, delta_bias; attribute
``delta_softplus``) instead of the few hundred plain operators of the chunked form. Stock
onnxruntime cannot run such a file; ``OnnxRuntime`` registers a kernel for the node through
onnxruntime-extensions' Python custom operators, and that kernel is the native C scan
(``model/ssm_native.py``) on the session's buffers. The plain export (``scan="plain"``, the
default) stays the portable file; the benchmark measures both.

Pieces: a torch custom operator ``drivemamba::selective_scan`` (the model calls it when its scan
backend is ``"fused_op"``, as export sets it), its translation to the ONNX node for
torch.onnx's exporter, and the onnxruntime kernel.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import Tensor

DOMAIN = "ai.onnx.contrib"  # the domain onnxruntime-extensions serves Python operators in
OP_TYPE = "SelectiveScan"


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


INPUTS = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")


@functools.cache
def register_onnx_schema():
    """Declare the node to onnx (its inputs, output, type and attribute), once per process."""
    from onnx import defs

    try:
        return defs.get_schema(OP_TYPE, 1, DOMAIN)
    except defs.SchemaError:
        pass
    schema = defs.OpSchema(
        OP_TYPE,
        DOMAIN,
        1,
        doc="mamba_ssm's selective_scan_fn: u, delta, z [B, d, L]; A [d, N]; B, C [B, N, L]; D, delta_bias [d]",
        inputs=[defs.OpSchema.FormalParameter(name, "T") for name in INPUTS],
        outputs=[defs.OpSchema.FormalParameter("out", "T")],
        type_constraints=[("T", ["tensor(float)"], "float32 tensors")],
        attributes=[defs.OpSchema.Attribute("delta_softplus", defs.OpSchema.AttrType.INT, "softplus on delta + bias")],
    )
    defs.register_schema(schema)
    return schema


def onnx_translation_table() -> dict:
    """For ``torch.onnx.export(custom_translation_table=...)``: the operator -> the ONNX node."""
    import onnxscript

    scan_node = onnxscript.values.Op(onnxscript.values.Opset(domain=DOMAIN, version=1), OP_TYPE, register_onnx_schema())

    def translate(u, delta, A, B, C, D, z, delta_bias, delta_softplus: bool = False):
        return scan_node(u, delta, A, B, C, D, z, delta_bias, delta_softplus=int(delta_softplus))

    return {torch.ops.drivemamba.selective_scan.default: translate}


@functools.cache
def register_onnxruntime_kernel() -> str:
    """Register the node's kernel with onnxruntime-extensions; returns the library path that a
    session's options must load (``register_custom_ops_library``)."""
    from onnxruntime_extensions import PyOp, get_library_path, onnx_op

    from drivemamba.model.ssm_native import selective_scan_native

    @onnx_op(
        op_type=OP_TYPE,
        inputs=[PyOp.dt_float] * 8,
        outputs=[PyOp.dt_float],
        attrs={"delta_softplus": PyOp.dt_int64},
    )
    def selective_scan_kernel(u, delta, A, B, C, D, z, delta_bias, **attrs) -> np.ndarray:
        args = (torch.from_numpy(np.ascontiguousarray(a)) for a in (u, delta, A, B, C, D, z, delta_bias))
        with torch.inference_mode():
            return selective_scan_native(*args, delta_softplus=bool(attrs.get("delta_softplus", 0))).numpy()

    return get_library_path()
