"""The ``drivemamba export`` sub-command."""

from __future__ import annotations

import argparse


def _export(args: argparse.Namespace) -> int:
    import torch

    from drivemamba.core.config import DriveMambaConfig
    from drivemamba.export.onnx_export import export_onnx
    from drivemamba.model.checkpoint import default_checkpoint, load_checkpoint
    from drivemamba.model.drivemamba import DriveMamba

    if args.checkpoint:
        model, name = load_checkpoint(args.checkpoint), str(args.checkpoint)
    elif args.variant:
        torch.manual_seed(args.seed)
        model, name = DriveMamba(DriveMambaConfig.variant(args.variant)).eval(), f"{args.variant}-random-{args.seed}"
    else:
        model, name = load_checkpoint(default_checkpoint()), "drivemamba-nano"
    path = export_onnx(model, args.out, batch_size=args.batch_size, model_name=args.name or name, scan=args.scan)
    data = path.with_name(path.name + ".data")
    size = path.stat().st_size + (data.stat().st_size if data.exists() else 0)
    print(f"wrote {path} ({size / 1e6:.1f} MB{', weights in ' + data.name if data.exists() else ''})")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("export", help="export the per-frame step to ONNX")
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--checkpoint",
        help="a run folder (model.safetensors + config.json; default: the embedded model)",
    )
    source.add_argument("--variant", help="a variant with random weights (for tests and benchmarks)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random weights of --variant")
    parser.add_argument("--out", required=True, help="the .onnx file to write")
    parser.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="streams per call fixed in the graph (default: a dynamic batch axis, any number of streams)",
    )
    parser.add_argument("--name", help="the model name stored in the file's metadata")
    parser.add_argument(
        "--scan",
        choices=("plain", "fused"),
        default="plain",
        help="plain: the scan in stock operators (any onnxruntime); fused: one node per scan, run by "
        "drivemamba's runtime with the native kernel (faster)",
    )
    parser.set_defaults(func=_export)
