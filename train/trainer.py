"""Streaming training of DriveMamba over a drive-log folder.

This module owns the training loop, its optimiser and schedule, and the run folder. Training
is streaming (StreamPETR): ``StreamBatchSampler`` deals the scenes out to B streams and batch t
holds frame t of every stream, so the memory state is carried from one batch to the next
(detached: the gradient stops at frame boundaries) and reset, row by row, at scene starts.

- Optimiser: AdamW, lr 2e-4, weight decay 0.01 except for biases, norm weights (every
  parameter of one dimension) and parameters flagged ``_no_weight_decay`` (Mamba's A_log, D);
  a linear warm-up, then a cosine decay to ``min_lr_ratio`` of the peak; gradient clipping.
- Optionally (``--augment``) the appendix's global augmentation: a random rotation, translation
  and flip of each frame's ego frame, applied to the targets with the camera extrinsics and the
  ego pose moved to match (``GlobalAugmentation``, ``augment``).
- Optionally (``--denoise-groups G``) query denoising: G groups of agent queries started at
  noised ground-truth centres, with fixed targets (``drivemamba.train.denoising``).
- Several processes through torchrun (DDP): each trains its share of the streams.
- The run folder (``--out RUN``):

  - ``config.json``: the model config (``DriveMambaConfig.to_dict``) and the training options;
  - ``model.safetensors``: the weights (``load_model(RUN)`` gives the model back);
  - ``trainer_state.pt``: optimiser, step, RNG and memory state, for ``--resume``;
  - ``log.csv``: one row per step (step, epoch, lr, loss, each term, gradient norm, frames/s);
  - ``loss.png``: the loss curve, redrawn at each checkpoint.

Resuming restores the weights, the optimiser, the step and the memory state, and skips the
batches of the epoch already done, so that it continues the curve of an uninterrupted run.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from drivemamba.core.config import VARIANTS, DriveMambaConfig
from drivemamba.core.vocabulary import CAN_BUS_FIELDS
from drivemamba.model.checkpoint import CONFIG, WEIGHTS
from drivemamba.model.drivemamba import DriveMamba
from drivemamba.train.denoising import denoising_queries
from drivemamba.train.losses import TERMS, DriveMambaLoss, FrameTargets

STATE_FILE = "trainer_state.pt"
LOG_FILE = "log.csv"
PLOT_FILE = "loss.png"
LOG_COLUMNS = ("step", "epoch", "lr", "loss", *TERMS, "grad_norm", "frames_per_s", "elapsed_s")


@dataclass
class TrainOptions:
    """Everything that decides a training run besides the model config."""

    data: str
    out: str
    epochs: int = 1
    batch_size: int = 2  # parallel streams
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_steps: int = 0
    min_lr_ratio: float = 1e-3
    grad_clip: float = 35.0  # max gradient norm (StreamPETR's, VAD's)
    seed: int = 0
    split: str | None = "synth_train"  # None: every scene
    max_steps: int | None = None  # stop after this many steps in all (the schedule still spans the epochs)
    save_every: int = 0  # steps between checkpoints besides each epoch's end (0: none)
    workers: int = 0
    device: str = "auto"
    progress: bool = True
    augment: bool = False  # GlobalAugmentation's defaults on every frame
    denoise_groups: int = 0  # query denoising (drivemamba.train.denoising): groups of noised boxes, 0 = off
    depth_object_weight: float = 1.0  # the depth loss's weight on tokens that see an object (1: none)


# --- global augmentation (the paper's appendix) --------------------------------------------

_CAN = {name: i for i, name in enumerate(CAN_BUS_FIELDS)}


@dataclass(frozen=True)
class GlobalAugmentation:
    """Random rotation about z, translation and flip (y -> -y) of the ego frame, applied to the
    targets (boxes, velocities, agent and ego futures, map) with the camera extrinsics moved to
    match, so that images and targets stay aligned (BEVDet's and StreamPETR's global
    augmentation; DriveMamba's appendix). Defaults: StreamPETR's +-22.5 degrees and no
    translation (the plan starts at the ego's origin), BEVDet's flip with probability 0.5."""

    rotation_rad: float = math.pi / 8
    translation_std_m: float = 0.0
    flip_probability: float = 0.5

    def sample(self, generator: torch.Generator) -> Tensor:
        """A random ego-frame transform A [4, 4] (new ego coordinates = A @ old)."""
        u = torch.rand(4, generator=generator, dtype=torch.float64)
        angle = (2 * u[0] - 1) * self.rotation_rad
        flip = bool(u[1] < self.flip_probability)
        shift = torch.randn(2, generator=generator, dtype=torch.float64) * self.translation_std_m
        return ego_transform(float(angle), (float(shift[0]), float(shift[1])), flip)


def ego_transform(angle: float, translation: tuple[float, float] = (0.0, 0.0), flip: bool = False) -> Tensor:
    """[4, 4] float64: flip y (if asked), then rotate by ``angle`` about z, then translate in x, y."""
    c, s = math.cos(angle), math.sin(angle)
    transform = torch.eye(4, dtype=torch.float64)
    transform[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    if flip:
        transform[:2, 1] *= -1
    transform[0, 3], transform[1, 3] = translation
    return transform


def augment(frame: dict[str, Tensor], targets: FrameTargets, transform: Tensor) -> tuple[dict, FrameTargets]:
    """One frame (unbatched: the dataset's item["frame"]) and its targets in the ego frame moved by
    ``transform`` [4, 4] (from ``ego_transform``). The world does not move: ego_to_global takes the
    inverse, so the memory's poses stay consistent. With a flip, left and right swap: the command
    (0 right <-> 1 left) and the CAN bus's lateral velocity and acceleration, yaw rate and steering."""
    a = transform.to(torch.float64)
    m = a[:2, :2]
    t = a[:2, 3]
    flipped = bool(torch.linalg.det(m) < 0)

    def points(xy: Tensor) -> Tensor:  # positions
        return (xy.double() @ m.T + t).to(xy.dtype)

    def vectors(xy: Tensor) -> Tensor:  # directions, velocities, offsets
        return (xy.double() @ m.T).to(xy.dtype)

    out = dict(frame)
    out["cam_to_ego"] = (a @ frame["cam_to_ego"].double()).to(frame["cam_to_ego"].dtype)
    out["ego_to_global"] = (frame["ego_to_global"].double() @ torch.linalg.inv(a)).to(frame["ego_to_global"].dtype)
    can = frame["can_bus"].clone()
    for x, y in (("velocity_x", "velocity_y"), ("accel_x", "accel_y")):
        can[[_CAN[x], _CAN[y]]] = vectors(can[[_CAN[x], _CAN[y]]][None])[0]
    if flipped:
        can[[_CAN["yaw_rate"], _CAN["steering"]]] *= -1
        command = frame["command"]
        out["command"] = torch.where(command == 0, 1, torch.where(command == 1, 0, command)).to(command.dtype)
    out["can_bus"] = can

    boxes = targets.boxes.clone()
    boxes[:, :2] = points(boxes[:, :2])
    heading = vectors(torch.stack([boxes[:, 7], boxes[:, 6]], dim=-1))  # (cos, sin)
    boxes[:, 6], boxes[:, 7] = heading[:, 1], heading[:, 0]
    boxes[:, 8:10] = vectors(boxes[:, 8:10])
    moved = FrameTargets(
        boxes=boxes,
        labels=targets.labels,
        motion=vectors(targets.motion),
        motion_valid=targets.motion_valid,
        map_points=points(targets.map_points),
        map_labels=targets.map_labels,
        ego_future=points(targets.ego_future),
        ego_future_valid=targets.ego_future_valid,
        depth=targets.depth,
    )
    return out, moved


def augment_batch(batch: dict, augmentation: GlobalAugmentation, generator: torch.Generator) -> dict:
    """``augment`` each row of a collated batch with its own random transform."""
    frames, targets = [], []
    for b, item_targets in enumerate(batch["targets"]):
        frame = {k: v[b] for k, v in batch["frame"].items()}
        frame, moved = augment(frame, FrameTargets.from_item(item_targets), augmentation.sample(generator))
        frames.append(frame)
        targets.append(moved)
    stacked = {k: torch.stack([f[k] for f in frames]) for k in batch["frame"]}
    return {**batch, "frame": stacked, "targets": targets}


# --- pieces of the loop --------------------------------------------------------------------


# The smallest standard deviation a CAN bus field is divided by (CAN_BUS_FIELDS order: speed,
# vx, vy in m/s; ax, ay in m/s^2; yaw rate in rad/s; steering): a field that barely varies in
# the training data (vy on a straight road) must not blow up when it varies at test time.
CAN_BUS_STD_FLOOR = (1.0, 1.0, 1.0, 0.5, 0.5, 0.05, 0.05)


def can_bus_statistics(dataset) -> tuple[Tensor, Tensor]:
    """Per-field mean and standard deviation (floored) of the CAN bus over ``dataset``'s items,
    as the model standardises it (``DriveMamba.set_can_bus_statistics``)."""
    values = torch.tensor(np.stack([dataset.can_bus(i) for i in range(len(dataset))]), dtype=torch.float64)
    floor = torch.tensor(CAN_BUS_STD_FLOOR, dtype=torch.float64)[: values.shape[1]]
    floor = torch.cat([floor, floor.new_full((values.shape[1] - len(floor),), 1.0)])
    std = values.std(dim=0, correction=0).maximum(floor)
    return values.mean(dim=0).float(), std.float()


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: weight decay for matrices and kernels; none for biases, norm weights (any
    one-dimensional parameter) and parameters flagged ``_no_weight_decay``."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        if getattr(param, "_no_weight_decay", False) or param.ndim <= 1 or name.endswith(".bias"):
            no_decay.append(param)
        else:
            decay.append(param)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def learning_rate(step: int, total_steps: int, peak: float, warmup_steps: int = 0, min_ratio: float = 1e-3) -> float:
    """The learning rate of ``step`` (0-based): linear warm-up, then cosine decay to
    ``min_ratio * peak`` at ``total_steps``."""
    if warmup_steps and step < warmup_steps:
        return peak * (step + 1) / warmup_steps
    progress = min(max(step - warmup_steps, 0) / max(total_steps - warmup_steps, 1), 1.0)
    return peak * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def collate_frames(items: Sequence[dict]) -> dict:
    """The training boundary: the drive-log reader's items (numpy) -> a batch of torch tensors.
    Frames are stacked (one row per stream); targets and meta stay lists."""
    frame = {key: torch.from_numpy(np.stack([item["frame"][key] for item in items])) for key in items[0]["frame"]}
    targets = [{key: torch.from_numpy(value) for key, value in item["targets"].items()} for item in items]
    return {"frame": frame, "targets": targets, "meta": [item["meta"] for item in items]}


def reset_streams(state: dict[str, Tensor], initial: dict[str, Tensor], first: Tensor) -> dict[str, Tensor]:
    """The state with the rows where ``first`` [B] is True replaced by the initial (empty) state,
    every row detached from the previous frame's graph."""
    out = {}
    for name, value in state.items():
        mask = first.view(-1, *([1] * (value.dim() - 1))).to(value.device)
        out[name] = torch.where(mask, initial[name], value.detach())
    return out


def resolve_config(name_or_path: str) -> DriveMambaConfig:
    """A variant name (``test``, ``nano``, ...) or a config JSON file."""
    if name_or_path in VARIANTS:
        return DriveMambaConfig.variant(name_or_path)
    path = Path(name_or_path)
    if path.is_file():
        values = json.loads(path.read_text())
        return DriveMambaConfig.from_dict(values.get("model", values))
    raise ValueError(f"--config must be one of {', '.join(VARIANTS)} or a config JSON file, got {name_or_path!r}")


def load_model(run: str | os.PathLike, device: str = "cpu") -> DriveMamba:
    """The model of a run folder (its config.json and model.safetensors), in eval mode."""
    from drivemamba.model.checkpoint import load_checkpoint

    return load_checkpoint(run).to(device)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _to(frame: dict[str, Tensor], device: torch.device) -> dict[str, Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in frame.items()}


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


# --- the trainer ---------------------------------------------------------------------------


class Trainer:
    """One training run: ``Trainer(cfg, options).run()``; ``resume=True`` continues the run
    folder's last checkpoint.

    Under torchrun (``WORLD_SIZE`` > 1) each process trains ``batch_size`` of the
    ``batch_size x world size`` streams through DistributedDataParallel (gloo on CPU, nccl on
    GPUs); process 0 writes the run folder, the memory of every stream gathered into it."""

    def __init__(self, cfg: DriveMambaConfig, options: TrainOptions, resume: bool = False) -> None:
        from drivemamba.data.dataset import DriveLogDataset, StreamBatchSampler

        self.out = Path(options.out)
        has_checkpoint = (self.out / STATE_FILE).exists()
        if resume and has_checkpoint:
            # The run's own model and data order; the length, checkpoints and machinery may change.
            saved = json.loads((self.out / CONFIG).read_text())
            cfg = DriveMambaConfig.from_dict(saved["model"])
            keep = {"data", "out", "epochs", "max_steps", "save_every", "workers", "device", "progress"}
            options = options_from_dict(saved["train"] | {k: getattr(options, k) for k in keep})
        elif has_checkpoint:
            raise FileExistsError(f"{self.out} holds a run already: pass --resume to continue it, or another --out")
        self.cfg, self.options = cfg, options
        self.device = _device(options.device)
        self.rank, self.world = _start_distributed(self.device)
        if self.device.type == "cuda" and self.world > 1:
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.manual_seed(options.seed)
        self.model = DriveMamba(cfg).to(self.device).train()
        self.net: nn.Module = self.model
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            # A frame without, say, map ground truth leaves the map heads out of the graph.
            self.net = DistributedDataParallel(self.model, find_unused_parameters=True)
        self.loss_fn = DriveMambaLoss(cfg, depth_object_weight=options.depth_object_weight)
        self.optimizer = torch.optim.AdamW(
            parameter_groups(self.model, options.weight_decay), lr=options.lr, weight_decay=options.weight_decay
        )
        self.dataset = DriveLogDataset(
            options.data,
            split=options.split,
            width=cfg.image_width,
            height=cfg.image_height,
            cameras=cfg.cameras,
            load_depth=True,
        )
        streams = options.batch_size * self.world
        self._sampler = lambda epoch: StreamBatchSampler(self.dataset, streams, seed=options.seed + epoch)
        self.model.set_can_bus_statistics(*(t.to(self.device) for t in can_bus_statistics(self.dataset)))
        self.steps_per_epoch = len(self._sampler(0))
        if self.steps_per_epoch == 0:
            raise ValueError(f"{options.data} has no frames for {streams} streams in split {options.split}")
        self.total_steps = options.epochs * self.steps_per_epoch  # the schedule's length
        self.stop_step = self.total_steps if options.max_steps is None else min(self.total_steps, options.max_steps)
        self.step = 0
        self.state = self.model.initial_state(options.batch_size, self.device)
        if resume and has_checkpoint:
            self._load()

    @property
    def _rows(self) -> slice:
        """This process's streams within a batch of every process's."""
        b = self.options.batch_size
        return slice(self.rank * b, (self.rank + 1) * b)

    # checkpoints

    def save(self) -> None:
        """Write the weights, config, trainer state and loss curve of the current step (process 0;
        every process takes part in gathering the memory)."""
        from drivemamba.model.checkpoint import save_checkpoint

        memory = {k: _gather_rows(v, self.world).cpu() for k, v in self.state.items()}
        if self.rank != 0:
            return
        train = asdict(self.options) | {"processes": self.world}
        save_checkpoint(self.model, self.out, extra={"step": self.step}, train=train)
        trainer_state = {
            "step": self.step,
            "optimizer": self.optimizer.state_dict(),
            "memory": memory,
            "torch_rng": torch.get_rng_state(),
        }
        _write_atomic(self.out / STATE_FILE, lambda p: torch.save(trainer_state, p))
        plot_loss_curve(self.out / LOG_FILE, self.out / PLOT_FILE)

    def _load(self) -> None:
        from safetensors.torch import load_file

        self.model.load_state_dict(load_file(str(self.out / WEIGHTS), device=str(self.device)))
        trainer_state = torch.load(self.out / STATE_FILE, map_location=self.device, weights_only=True)
        self.step = int(trainer_state["step"])
        self.optimizer.load_state_dict(trainer_state["optimizer"])
        memory = trainer_state["memory"]
        streams = self.options.batch_size * self.world
        if memory["memory_valid"].shape[0] != streams:
            raise ValueError(
                f"{self.out} was trained with {memory['memory_valid'].shape[0]} streams, not {streams}: "
                "resume with the same --batch-size and number of processes"
            )
        self.state = {k: v[self._rows].to(self.device) for k, v in memory.items()}
        torch.set_rng_state(trainer_state["torch_rng"].cpu())
        if self.rank == 0:
            _truncate_log(self.out / LOG_FILE, self.step)

    # the loop

    def batches(self) -> Iterable[tuple[int, dict]]:
        """(epoch, this process's part of the batch) from the current step on."""
        from torch.utils.data import DataLoader

        epoch, offset = divmod(self.step, self.steps_per_epoch)
        while self.step < self.stop_step:
            order = [indices[self._rows] for indices in self._sampler(epoch)][offset:]
            loader = DataLoader(
                self.dataset, batch_sampler=order, collate_fn=collate_frames, num_workers=self.options.workers
            )
            for batch in loader:
                if self.step >= self.stop_step:
                    return
                yield epoch, batch
            epoch, offset = epoch + 1, 0

    def train_step(self, batch: dict) -> tuple[Tensor, dict[str, Tensor], float]:
        """One optimiser step on one batch of stream frames: (loss, terms, gradient norm); under
        torchrun the loss and terms are the mean over the processes."""
        options = self.options
        if options.augment:
            # seeded by step and process, so that a resumed run draws the same transforms
            generator = torch.Generator().manual_seed(options.seed * 1_000_003 + self.step * 101 + self.rank)
            batch = augment_batch(batch, GlobalAugmentation(), generator)
        first = torch.tensor([m["first_in_scene"] for m in batch["meta"]])
        initial = self.model.initial_state(len(first), self.device)
        state = reset_streams(self.state, initial, first)
        lr = learning_rate(self.step, self.total_steps, options.lr, options.warmup_steps, options.min_lr_ratio)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        denoising = None
        if options.denoise_groups:
            generator = torch.Generator().manual_seed(options.seed * 1_000_033 + self.step * 103 + self.rank)
            boxes = [FrameTargets.from_item(t).boxes for t in batch["targets"]]
            denoising = denoising_queries(boxes, options.denoise_groups, self.model.cfg.detection_range, generator)
        denoise_ref = None if denoising is None else denoising.ref.to(self.device)
        outputs, new_state = self.net(_to(batch["frame"], self.device), state, denoise_ref)
        total, terms = self.loss_fn(outputs, batch["targets"], denoising)
        self.optimizer.zero_grad(set_to_none=True)
        # A non-finite loss or gradient skips the update (the same on every process: DDP
        # averages the gradients, so a NaN anywhere reaches every process's norm).
        total.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), options.grad_clip))
        if math.isfinite(grad_norm):
            self.optimizer.step()
        self.state = {k: v.detach() for k, v in new_state.items()}
        self.step += 1
        report = torch.stack([total.detach(), *(terms[name] for name in TERMS)])
        if self.world > 1:
            import torch.distributed as dist

            dist.all_reduce(report)
            report /= self.world
        return report[0], dict(zip(TERMS, report[1:], strict=True)), grad_norm

    def run(self) -> Path:
        """Train to the end of the last epoch (or to ``max_steps``, with a checkpoint there, from
        which ``--resume`` continues the same schedule); returns the run folder."""
        try:
            self._run()
        finally:
            _stop_distributed()
        return self.out

    def _run(self) -> None:
        from tqdm import tqdm

        main = self.rank == 0
        if self.step == 0:
            self.save()  # the config and initial weights, so that the folder is a run from the start
        start = time.perf_counter()
        bar = tqdm(total=self.stop_step, initial=self.step, disable=not (self.options.progress and main), unit="step")
        log_file = open(self.out / LOG_FILE, "a", newline="") if main else None
        try:
            log = csv.writer(log_file) if log_file else None
            if log_file and log_file.tell() == 0:
                log.writerow(LOG_COLUMNS)
            tick = time.perf_counter()
            for epoch, batch in self.batches():
                total, terms, grad_norm = self.train_step(batch)
                now = time.perf_counter()
                frames_per_s = len(batch["meta"]) * self.world / (now - tick)  # loading included
                tick = now
                if log:
                    lr = self.optimizer.param_groups[0]["lr"]
                    log.writerow(
                        [self.step, epoch, f"{lr:.6g}", f"{float(total):.6g}"]
                        + [f"{float(terms[name]):.6g}" for name in TERMS]
                        + [f"{grad_norm:.6g}", f"{frames_per_s:.3f}", f"{time.perf_counter() - start:.2f}"]
                    )
                    log_file.flush()
                bar.set_postfix(
                    loss=f"{float(total):.3f}",
                    det=f"{float(terms['det_cls'] + terms['det_box']):.2f}",
                    map=f"{float(terms['map_cls'] + terms['map_pts']):.2f}",
                    plan=f"{float(terms['plan_reg']):.2f}",
                    fps=f"{frames_per_s:.2f}",
                )
                bar.update(1)
                end_of_epoch = self.step % self.steps_per_epoch == 0
                every = self.options.save_every and self.step % self.options.save_every == 0
                if end_of_epoch or every or self.step == self.stop_step:
                    self.save()
        finally:
            bar.close()
            if log_file:
                log_file.close()


def _start_distributed(device: torch.device) -> tuple[int, int]:
    """(rank, world size): under torchrun the process group is started (gloo on CPU, nccl on
    CUDA); otherwise (0, 1)."""
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size()


def _stop_distributed() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _gather_rows(tensor: Tensor, world: int) -> Tensor:
    """Every process's rows of ``tensor``, in process order (the tensor itself without torchrun)."""
    if world == 1:
        return tensor
    import torch.distributed as dist

    send = tensor.to(torch.uint8) if tensor.dtype == torch.bool else tensor  # gloo has no bool
    parts = [torch.empty_like(send) for _ in range(world)]
    dist.all_gather(parts, send.contiguous())
    return torch.cat(parts).to(tensor.dtype)


def train(cfg: DriveMambaConfig, options: TrainOptions, resume: bool = False) -> Path:
    """Run (or resume) a training run; returns the run folder."""
    return Trainer(cfg, options, resume=resume).run()


# --- the log -------------------------------------------------------------------------------


def pack_run(run: str | os.PathLike, out: str | os.PathLike) -> Path:
    """A copy of run folder ``run`` in ``out`` small enough to commit between sittings: the weights
    and the optimiser's moments in float16 (about a third of the size; ``--resume`` casts them
    back to float32, as ``Optimizer.load_state_dict`` casts state to its parameters' dtype), the
    config, log and loss curve as they are. ``drivemamba train --out OUT --resume`` continues it."""
    import shutil

    from safetensors.torch import load_file, save_file

    run, out = Path(run), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name in (CONFIG, LOG_FILE, PLOT_FILE):
        if (run / name).exists():
            shutil.copy2(run / name, out / name)
    weights = load_file(str(run / WEIGHTS))
    half = {k: v.half() if v.is_floating_point() else v for k, v in weights.items()}
    _write_atomic(out / WEIGHTS, lambda p: save_file(half, str(p), metadata={"packed": "float16"}))
    state = torch.load(run / STATE_FILE, map_location="cpu", weights_only=True)
    for slots in state["optimizer"]["state"].values():
        for key, value in slots.items():
            if key != "step" and torch.is_tensor(value) and value.is_floating_point():
                slots[key] = value.half()
    _write_atomic(out / STATE_FILE, lambda p: torch.save(state, p))
    return out


def read_log(path: str | os.PathLike) -> list[dict[str, float]]:
    """The rows of a run's log.csv as numbers."""
    path = Path(path)
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _truncate_log(path: Path, step: int) -> None:
    """Drop the log rows past ``step`` (written after the checkpoint that a resume starts from)."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    kept = [rows[0]] + [r for r in rows[1:] if r and int(float(r[0])) <= step]
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(kept)


def plot_loss_curve(log: Path, out: Path, window: int = 50) -> None:
    """The loss (and each task's share) against the step, as a PNG; nothing without a log. Each
    curve is a centred moving mean over ``window`` steps (scipy's uniform filter; per-step
    values swing by 2x with the scenes a batch holds), the total's raw values faint behind it."""
    rows = read_log(log)
    if not rows:
        return
    import matplotlib
    from scipy.ndimage import uniform_filter1d

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    groups = {
        "total": ("loss",),
        "detection": ("det_cls", "det_box", "dn_cls", "dn_box", "proposal_cls", "proposal_offset"),
        "map": ("map_cls", "map_pts"),
        "depth": ("depth",),
        "motion": ("motion_reg", "motion_cls"),
        "planning": ("plan_reg", "plan_collision", "plan_boundary", "plan_direction"),
    }
    size = max(1, min(window, len(rows)))
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    total = np.array([r["loss"] for r in rows])
    ax.plot(steps, total, color="C0", alpha=0.2, linewidth=0.6)
    for label, names in groups.items():
        values = np.array([sum(r.get(n, 0.0) for n in names) for r in rows])
        smooth = uniform_filter1d(values, size=size, mode="nearest")
        ax.plot(steps, smooth, label=label, linewidth=1.8 if label == "total" else 1.1)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (weighted, summed over blocks)")
    ax.set_title(f"training loss, moving mean over {size} steps (raw total faint)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _write_atomic(out, lambda p: fig.savefig(p, format="png"))
    plt.close(fig)


def options_from_dict(values: dict) -> TrainOptions:
    """TrainOptions from a dict (a run's config.json "train"), ignoring unknown keys."""
    names = {f.name for f in fields(TrainOptions)}
    return TrainOptions(**{k: v for k, v in values.items() if k in names})
