"""``drivemamba train``: streaming training of a model variant on a drive-log folder.

::

    drivemamba train --config nano --data DIR --out RUN [--epochs N] [--resume]

The run folder's layout is ``drivemamba.train.trainer``'s.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train a model on a drive-log folder (streaming, memory carried across frames)",
        description="Streaming training: consecutive frames of each scene with the memory carried (detached "
        "between frames) and reset at scene starts; AdamW, cosine schedule, gradient clipping; checkpoints "
        "(safetensors + config JSON), a CSV log and a loss-curve PNG in the run folder.",
    )
    parser.add_argument("--config", default="nano", help="a model variant (test, nano, tiny, ...) or a config JSON")
    parser.add_argument("--data", required=True, help="a nuScenes-format folder (drivemamba generate's)")
    parser.add_argument("--out", required=True, help="the run folder to write")
    parser.add_argument("--epochs", type=int, default=1, help="passes over the split (default 1)")
    parser.add_argument("--batch-size", type=int, default=2, help="parallel streams per batch (default 2)")
    parser.add_argument("--lr", type=float, default=2e-4, help="peak learning rate (default 2e-4)")
    parser.add_argument("--weight-decay", type=float, default=0.01, help="AdamW weight decay (default 0.01)")
    parser.add_argument("--warmup-steps", type=int, default=0, help="linear warm-up steps (default 0)")
    parser.add_argument("--grad-clip", type=float, default=35.0, help="max gradient norm (default 35)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial weights and data order")
    parser.add_argument("--split", default="synth_train", help="the split to train on, or 'all' (default synth_train)")
    parser.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="stop (with a checkpoint) after this many steps in all; the schedule still spans --epochs",
    )
    parser.add_argument("--save-every", type=int, default=0, help="steps between extra checkpoints (default 0)")
    parser.add_argument("--workers", type=int, default=0, help="data-loading processes (default 0)")
    parser.add_argument("--device", default="auto", help="cpu, cuda, ... (default: cuda if present)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument(
        "--augment", action="store_true", help="global augmentation: random rotation and flip of each frame"
    )
    parser.add_argument(
        "--denoise-groups",
        type=int,
        default=0,
        help="query denoising: groups of agent queries at noised ground-truth boxes (default 0: off)",
    )
    parser.add_argument(
        "--depth-object-weight",
        type=float,
        default=1.0,
        help="the depth loss's weight on the tokens that see an object (default 1: every token alike)",
    )
    parser.add_argument("--resume", action="store_true", help="continue the run folder's last checkpoint")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    import torch

    from drivemamba.train.trainer import TrainOptions, resolve_config, train

    if args.threads:
        torch.set_num_threads(args.threads)
    options = TrainOptions(
        data=args.data,
        out=args.out,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        warmup_steps=args.warmup_steps,
        grad_clip=args.grad_clip,
        seed=args.seed,
        split=None if args.split == "all" else args.split,
        max_steps=args.max_steps,
        save_every=args.save_every,
        workers=args.workers,
        device=args.device,
        progress=not args.no_progress,
        augment=args.augment,
        denoise_groups=args.denoise_groups,
        depth_object_weight=args.depth_object_weight,
    )
    run = train(resolve_config(args.config), options, resume=args.resume)
    print(f"run folder: {run}")
    return 0
