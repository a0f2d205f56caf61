"""Query denoising for training (DN-DETR, as StreamPETR trains its queries): extra agent queries
started at noised ground-truth centres, each with a fixed target.

Why: the default model's agent queries are learned embeddings at learned references, trained by
Hungarian matching alone. In the 3200 steps a 2-core CPU gives, they learn where objects tend to
be but not what is there: measured on that model, the query features of matched queries carry
no class (a linear probe does no better than the majority class) and every box has a car's size,
although the sensor tokens do carry class (a probe on them reaches 0.80 against 0.58). A
denoising query sits next to an object by construction, so every step teaches the decoder to
read the object's class, size and centre from the sensor tokens around a reference, with no
matching in the way. The queries exist only in training (``DriveMamba.forward(...,
denoise_ref=...)``); inference, export and serving do not change.

Measured with the default model's recipe (nano, 3200 steps, the same data and seed), 10 groups:
0.3 s more a step (1.47 to 1.76 s); detection mAP 0.003 -> 0.005, NDS 0.050 -> 0.064, L2 1.013
-> 0.995 m, collisions 0.76% -> 0.79%, Driving Score 44.58 -> 44.72, so the default model trains
with it. It did not teach the classes: a denoising query put 0.5 m from an object still answers
"car" for every class (the README's "The default model").

The noise follows StreamPETR's ``prepare_for_dn``: the centre moves by a uniform offset of up to
half the box in each direction (``r * scale``, ``r`` uniform in [-1, 1]^2; here ``scale`` is at
least ``MIN_NOISE_M``, so that cones and pedestrians also train queries a metre off, as the real
queries are); a query whose ``|r|`` is within ``POSITIVE_RADIUS`` (StreamPETR's split, 0.75) has
the box as its target, one further out has background. Each frame's boxes are repeated in
``groups`` groups with independent noise, padded to the batch's largest count.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from drivemamba.model.heads import clamp_inside

POSITIVE_RADIUS = 0.75
MIN_NOISE_M = 1.0
MAX_QUERIES = 200  # per frame: groups shrink for crowded batches to keep the sequence short


@dataclass
class DenoisingQueries:
    """``ref`` [B, Nd, 2] (metres, ego frame) where the queries start; ``target`` [B, Nd] the
    index of each query's box in its frame's targets (-1 for padding); ``positive`` [B, Nd]
    whether the query is taught that box (else background)."""

    ref: Tensor
    target: Tensor
    positive: Tensor


def denoising_queries(
    boxes: Sequence[Tensor],
    groups: int,
    detection_range: tuple[float, float, float, float],
    generator: torch.Generator,
) -> DenoisingQueries | None:
    """Denoising queries for a batch, from each frame's boxes [N, 10] (x, y, z, w, l, h, sin,
    cos, vx, vy; ego frame); None when no frame has a box or ``groups`` is 0."""
    most = max((len(b) for b in boxes), default=0)
    if groups <= 0 or most == 0:
        return None
    groups = max(1, min(groups, MAX_QUERIES // most))
    n = groups * most
    ref = torch.zeros(len(boxes), n, 2)
    target = torch.full((len(boxes), n), -1, dtype=torch.long)
    positive = torch.zeros(len(boxes), n, dtype=torch.bool)
    for b, frame_boxes in enumerate(boxes):
        k = len(frame_boxes)
        if not k:
            continue
        box = frame_boxes.detach().float().cpu()
        # half the box along x and y of the ego frame (its footprint's extent), at least MIN_NOISE_M
        cos, sin = box[:, 7].abs(), box[:, 6].abs()
        half = 0.5 * torch.stack([box[:, 4] * cos + box[:, 3] * sin, box[:, 4] * sin + box[:, 3] * cos], dim=-1)
        scale = half.clamp(min=MIN_NOISE_M).repeat(groups, 1)  # [groups * k, 2]
        r = torch.rand(groups * k, 2, generator=generator) * 2 - 1
        ref[b, : groups * k] = clamp_inside(box[:, :2].repeat(groups, 1) + r * scale, detection_range)
        target[b, : groups * k] = torch.arange(k).repeat(groups)
        positive[b, : groups * k] = r.norm(dim=-1) <= POSITIVE_RADIUS
    return DenoisingQueries(ref, target, positive)
