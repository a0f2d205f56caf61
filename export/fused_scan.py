"""The selective scan as one ONNX node, for runtimes with a fused kernel.

Exported with ``scan="fused"``, every selective scan of the model becomes one node
``drivemamba::SelectiveScan`` (inputs u, delta, A, B, C, D, z, delta_bias; attributes
``delta_softplus`` and ``layout``: 0 for mamba's [batch, d, L], 1 for the model's [batch, L, d]
rows, as the model now exports it, with fewer Transpose nodes around each scan; and ``reverse``,
which runs B-Mamba's backward direction without flipping its inputs and output) instead of the
few hundred plain operators of the chunked form. Stock onnxruntime cannot run such a file;
``OnnxRuntime`` loads this package's custom-operator library into the session
(``csrc/ort_selective_scan.c``, built with the native scan kernel ``model/csrc/selective_scan.c``
on first use, like the ``native`` backend), whose kernel reads the node's inputs and writes its
output in onnxruntime's own buffers. The same export makes each direction's causal convolution
and SiLU one node, ``drivemamba::CausalConv1dSiLU``, on the same rows (in onnxruntime a grouped
Conv with a Transpose either side cost ~1.3 ms a direction for nano). The plain export
(``scan="plain"``, the default) stays the portable file; the benchmark measures both. Both
kernels take every size, the batch included, from their inputs at each call (and the torch
operators' fake implementations keep the input's shape), so the nodes sit in a graph with a
dynamic batch axis as they do in a fixed one.

Pieces: the torch custom operators (``drivemamba.model.fused_ops``; the model calls them when
its scan backend is ``"fused_op"``, as export sets it), their translation to the ONNX node for
torch.onnx's exporter (here), and the onnxruntime library (here).
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import torch

# Importing fused_ops registers torch.ops.drivemamba.* (the operators this module translates).
from drivemamba.model import fused_ops  # noqa: F401

DOMAIN = "drivemamba"  # the node's ONNX domain; the library registers its kernel there
OP_TYPE = "SelectiveScan"


INPUTS = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")
CONV_OP_TYPE = "CausalConv1dSiLU"


@functools.cache
def register_schema(op_type: str):
    """Declare one of the package's nodes to onnx (inputs, output, type, attributes), once per
    process: ``OP_TYPE`` (the scan) or ``CONV_OP_TYPE`` (the convolution)."""
    from onnx import defs

    try:
        return defs.get_schema(op_type, 1, DOMAIN)
    except defs.SchemaError:
        pass
    INT = defs.OpSchema.AttrType.INT
    reverse = defs.OpSchema.Attribute("reverse", INT, "1: over the sequence from its last step back")
    if op_type == OP_TYPE:
        doc = (
            "mamba_ssm's selective_scan_fn: u, delta, z [B, d, L]; A [d, N]; B, C [B, N, L]; D, delta_bias [d]; "
            "with layout = 1 the sequence axis comes first: u, delta, z, out [B, L, d]; B, C [B, L, N]"
        )
        inputs = INPUTS
        attributes = [
            defs.OpSchema.Attribute("delta_softplus", INT, "softplus on delta + bias"),
            defs.OpSchema.Attribute("layout", INT, "0: mamba's [B, d, L]; 1: [B, L, d]"),
            reverse,  # with layout 1 only
        ]
    else:
        doc = "silu(causal depthwise conv1d): x [B, L, d], weight [d, 1, K], bias [d] -> [B, L, d]"
        inputs, attributes = ("x", "weight", "bias"), [reverse]
    schema = defs.OpSchema(
        op_type,
        DOMAIN,
        1,
        doc=doc,
        inputs=[defs.OpSchema.FormalParameter(name, "T") for name in inputs],
        outputs=[defs.OpSchema.FormalParameter("out", "T")],
        type_constraints=[("T", ["tensor(float)"], "float32 tensors")],
        attributes=attributes,
    )
    defs.register_schema(schema)
    return schema


def onnx_translation_table() -> dict:
    """For ``torch.onnx.export(custom_translation_table=...)``: the operator -> the ONNX node."""
    import onnxscript

    opset = onnxscript.values.Opset(domain=DOMAIN, version=1)
    scan_node = onnxscript.values.Op(opset, OP_TYPE, register_schema(OP_TYPE))

    def translate(u, delta, A, B, C, D, z, delta_bias, delta_softplus: bool = False):
        return scan_node(u, delta, A, B, C, D, z, delta_bias, delta_softplus=int(delta_softplus), layout=0)

    def translate_rows(u, delta, A, B, C, D, z, delta_bias, delta_softplus: bool = False, reverse: bool = False):
        softplus = int(delta_softplus)
        return scan_node(u, delta, A, B, C, D, z, delta_bias, delta_softplus=softplus, layout=1, reverse=int(reverse))

    conv_node = onnxscript.values.Op(opset, CONV_OP_TYPE, register_schema(CONV_OP_TYPE))

    def translate_conv(x, weight, bias, reverse: bool = False):
        return conv_node(x, weight, bias, reverse=int(reverse))

    return {
        torch.ops.drivemamba.selective_scan.default: translate,
        torch.ops.drivemamba.selective_scan_rows.default: translate_rows,
        torch.ops.drivemamba.causal_conv1d_silu.default: translate_conv,
    }


LIBRARY_SOURCE = Path(__file__).with_name("csrc") / "ort_selective_scan.c"


@functools.cache
def _library_path() -> Path:
    from drivemamba.model.ssm_native import SOURCE, compile_library

    return compile_library("ort_selective_scan", [LIBRARY_SOURCE, SOURCE])


def onnxruntime_library(threads: int | None = None) -> str:
    """The path of the onnxruntime custom-operator library that runs the node (compiled into the
    cache on first use), for ``SessionOptions.register_custom_ops_library``. ``threads``: the
    scan's threads (default: OpenMP's, the number of cores), a setting of the loaded library, so
    the last call's holds for every session in the process. RuntimeError without a compiler."""
    path = _library_path()
    # onnxruntime dlopens the same file, so this handle's setting is the one its kernel reads
    ctypes.CDLL(str(path)).drivemamba_ort_set_threads(ctypes.c_int(threads or 0))
    return str(path)
