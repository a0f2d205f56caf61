"""DriveMamba's training losses (the paper's end-to-end training section).

This module owns the ground truth that the losses read (``FrameTargets``, one frame of one
stream), the matching of predictions to it (Hungarian, ``scipy.optimize.linear_sum_assignment``)
and every loss term. ``DriveMambaLoss`` sums them over all decoder blocks::

    loss_fn = DriveMambaLoss(cfg)
    total, terms = loss_fn(outputs, targets)   # outputs of model.train(); targets: one per row

The terms (each already multiplied by its ``LossWeights`` entry, summed over the blocks):

- ``det_cls``, ``det_box``: detection (DETR3D / StreamPETR). Queries are matched to the boxes
  on focal classification cost plus L1 cost of the encoded box (x, y, z, log w, log l, log h,
  sin, cos); the loss is sigmoid focal loss over all queries (unmatched ones are background)
  and L1 on the matched encoded boxes (velocity at 0.2), both per ground-truth box.
- ``proposal_cls``, ``proposal_offset`` (``agent_query_init = "proposals"`` only): the dense
  head that chooses the agent queries (``drivemamba.model.agent_proposals``). A sensor token
  whose 3D point at its ground-truth depth (the nearest in its patch; the model's predicted
  depth where a frame has no depth maps) lies in a box's footprint widened by 0.5 m is that
  box's (the nearest centre's, if several): sigmoid focal loss on every token's class scores
  and L1 of the offset from its predicted point to the box centre (metres), both per positive
  token. Counted once.
- ``dn_cls``, ``dn_box`` (training with query denoising only, ``drivemamba.train.denoising``):
  the denoising queries against their fixed targets, as StreamPETR's DN loss: focal loss over
  every (non-padding) denoising query, the positives towards their box's class and the others
  background, and L1 on the positives' encoded boxes, both per positive query.
- ``map_cls``, ``map_pts``: map (MapTR). Instances are matched on focal cost plus point-wise
  L1 under the best point order of the ground truth (both directions of an open polyline;
  every cyclic shift and both directions of a closed one, i.e. one that ends where it starts,
  as a ped_crossing outline does); points are compared in unit coordinates of the map range.
- ``depth``: cross-entropy on the depth bins of every sensor token against the ground-truth
  depth map cut to the token grid (the nearest valid depth in each token's patch, as BEVDepth);
  tokens without a depth inside the bins' range are ignored. Counted once (one depth branch).
- ``motion_reg``, ``motion_cls``: motion, for the agents matched by the detection matching:
  L1 of the best mode (winner takes all, by average displacement over the valid steps) and
  cross-entropy of the mode logits towards that mode.
- ``plan_reg``: L1 of the commanded plan against the ego's future over the valid steps.
- ``plan_collision``, ``plan_boundary``, ``plan_direction``: VAD's constraints
  (``VAD/utils/plan_loss.py``) on the commanded plan, against the last block's perception
  (detached: the constraints move the plan, not the perception), with VAD's thresholds and
  filters: agents with a score >= 0.5 of a vehicle class, their best mode, within 3 m of the
  waypoint, hinges at 3.0 m longitudinal and 1.5 m lateral (VAD's y 3.0 / x 1.5: VAD's frame
  has x to the right and y forward, ours x forward and y left); boundaries with score >= 0.5,
  hinge at 1.0 m, zero from the first step whose segment crosses the nearest boundary;
  dividers with score >= 0.5 within 2 m, the absolute yaw difference folded to +-90 degrees,
  zero when the plan moves less than 1 m.

Weights (``LossWeights``) are the ones of the projects each term comes from (StreamPETR, MapTR,
VAD), which those projects tuned to bring their terms to the same magnitude. Measured here at
initialisation on generated drives, the weighted terms summed over blocks lie within about one
order of magnitude (``test``: det 14, map 4, depth 3, motion 13, plan 38; planning and motion are
the largest, as the highway's speeds give futures of tens of metres), and they fall together
when the ``test`` model overfits a scene.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor
from torchvision.ops import sigmoid_focal_loss

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.geometry import resample_polyline
from drivemamba.model.heads import to_unit
from drivemamba.train.denoising import DenoisingQueries

DIVIDER, PED_CROSSING, BOUNDARY = 0, 1, 2  # indices into MAP_CLASSES
NUM_VEHICLE_CLASSES = 5  # DETECTION_CLASSES[:5]: car, truck, construction_vehicle, bus, trailer
BOX_CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
FOCAL_ALPHA, FOCAL_GAMMA = 0.25, 2.0

# VAD's constraint thresholds and filters (metres, scores after the sigmoid)
SCORE_THRESHOLD = 0.5
PROPOSAL_MARGIN_M = 0.5  # a token is an object's when its point is within 0.5 m of the box
COLLISION_RADIUS_M = 3.0
COLLISION_LONGITUDINAL_M = 3.0  # VAD's y_dis_thresh (VAD's y is forward)
COLLISION_LATERAL_M = 1.5  # VAD's x_dis_thresh (VAD's x is lateral)
BOUNDARY_MARGIN_M = 1.0
DIRECTION_RADIUS_M = 2.0
DIRECTION_MIN_TRAVEL_M = 1.0


# --- the targets ---------------------------------------------------------------------------


@dataclass
class FrameTargets:
    """The ground truth of one frame of one stream, in that frame's ego coordinates (x forward,
    y left, metres), as ``DriveLogDataset`` yields it under ``item["targets"]``.

    - ``boxes`` [N, 10]: x, y, z, w, l, h, sin(yaw), cos(yaw), vx, vy; ``labels`` [N] indices
      into DETECTION_CLASSES.
    - ``motion`` [N, S, 2]: each box's future positions relative to its centre, 0.5 s apart;
      ``motion_valid`` [N, S] bool.
    - ``map_points`` [M, P, 2]: polylines (evenly resampled, a closed one repeats its first point
      at the end); ``map_labels`` [M] indices into MAP_CLASSES.
    - ``ego_future`` [T, 2]: the ego's future positions, 0.5 s apart; ``ego_future_valid`` [T].
    - ``depth`` [Ncam, H, W] or None: camera z depth in metres at the model's image size, 0 where
      there is none (None: no depth loss, e.g. on real nuScenes).
    """

    boxes: Tensor
    labels: Tensor
    motion: Tensor
    motion_valid: Tensor
    map_points: Tensor
    map_labels: Tensor
    ego_future: Tensor
    ego_future_valid: Tensor
    depth: Tensor | None = None

    @classmethod
    def from_item(cls, targets: Mapping[str, Tensor] | FrameTargets) -> FrameTargets:
        """From a dataset item's ``targets`` dict of arrays or tensors (or a FrameTargets, returned
        as it is)."""
        if isinstance(targets, FrameTargets):
            return targets
        names = {f.name for f in fields(cls)}
        missing = names - {"depth"} - set(targets)
        if missing:
            raise ValueError(f"targets are missing {sorted(missing)}")
        return cls(**{k: torch.as_tensor(v) for k, v in targets.items() if k in names})

    def to(self, device: torch.device | str) -> FrameTargets:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return FrameTargets(**{k: None if v is None else v.to(device) for k, v in values.items()})


@dataclass(frozen=True)
class LossWeights:
    """The weight of each term; defaults from the projects each term comes from (StreamPETR's
    detection, MapTR's map, VAD's motion and planning), BEVDepth-style depth at 1.0."""

    det_cls: float = 2.0
    det_box: float = 0.25
    dn_cls: float = 2.0
    dn_box: float = 0.25
    proposal_cls: float = 2.0
    proposal_offset: float = 0.25
    map_cls: float = 2.0
    map_pts: float = 5.0
    depth: float = 1.0
    motion_reg: float = 0.2
    motion_cls: float = 0.2
    plan_reg: float = 1.0
    plan_collision: float = 1.0
    plan_boundary: float = 1.0
    plan_direction: float = 0.5
    # matching costs
    match_cls: float = 2.0
    match_box: float = 0.25
    match_pts: float = 5.0


TERMS = tuple(f.name for f in fields(LossWeights) if not f.name.startswith("match_"))


# --- building blocks -----------------------------------------------------------------------


def hungarian(cost: Tensor) -> tuple[Tensor, Tensor]:
    """Minimum-cost assignment of a [rows, cols] cost matrix: (row indices, col indices)."""
    rows, cols = linear_sum_assignment(np.nan_to_num(cost.detach().cpu().double().numpy(), nan=1e8, posinf=1e8))
    return torch.as_tensor(rows, dtype=torch.long), torch.as_tensor(cols, dtype=torch.long)


def focal_cost(logits: Tensor, labels: Tensor, alpha: float = FOCAL_ALPHA, gamma: float = FOCAL_GAMMA) -> Tensor:
    """Focal classification cost [Q, N] of each prediction (logits [Q, K]) for each label [N]."""
    p = logits.sigmoid()
    negative = -(1 - p + 1e-8).log() * (1 - alpha) * p.pow(gamma)
    positive = -(p + 1e-8).log() * alpha * (1 - p).pow(gamma)
    return (positive - negative)[:, labels]


def encode_boxes(boxes: Tensor) -> Tensor:
    """Boxes [..., 10] -> the regression code: x, y, z, log w, log l, log h, sin, cos, vx, vy."""
    return torch.cat([boxes[..., :3], boxes[..., 3:6].clamp(min=1e-3).log(), boxes[..., 6:]], dim=-1)


def resample_polylines(points: Tensor, num_points: int) -> Tensor:
    """Target polylines [M, P0, 2] -> [M, num_points, 2], evenly spaced by arc length (the ends
    kept): ``core.geometry.resample_polyline`` on each (targets need no gradient)."""
    if points.shape[1] == num_points:
        return points
    resampled = [resample_polyline(p, num_points) for p in points.detach().cpu().double().numpy()]
    out = np.stack(resampled) if resampled else np.zeros((0, num_points, 2))
    return torch.as_tensor(out, dtype=points.dtype, device=points.device)


def is_closed(points: Tensor, tolerance_m: float = 1e-2) -> Tensor:
    """[M] whether each polyline [M, P, 2] ends where it starts (a polygon's outline)."""
    return (points[:, 0] - points[:, -1]).norm(dim=-1) < tolerance_m


def point_orders(points: Tensor, closed: Tensor | None = None) -> Tensor:
    """The equivalent point orders of each polyline [M, P, 2] -> [M, O, P, 2] (MapTR): an open
    polyline in both directions; a closed one (``closed`` [M], default ``is_closed``) from each of
    its P - 1 distinct points, in both directions. Polylines with fewer orders repeat their first."""
    _, p, _ = points.shape
    n_orders = 2 * max(p - 1, 1)
    orders = points.unsqueeze(1).repeat(1, n_orders, 1, 1)
    orders[:, 1] = points.flip(1)
    closed = is_closed(points) if closed is None else closed
    if closed.any() and p > 2:
        ring = points[closed, :-1]  # [Mc, P - 1, 2]
        shifts = torch.stack([ring.roll(-k, dims=1) for k in range(p - 1)], dim=1)  # [Mc, P - 1, P - 1, 2]
        shifts = torch.cat([shifts, shifts[:, :, :1]], dim=2)  # close each ring again
        orders[closed] = torch.cat([shifts, shifts.flip(2)], dim=1)
    return orders


def token_depths(depth: Tensor, grid: tuple[int, int]) -> Tensor:
    """Ground-truth depth [..., H, W] (metres, 0 = none) -> each token's [..., h, w]: the nearest
    valid depth of its pixel patch (BEVDepth), inf where the patch has none."""
    h, w = grid
    height, width = depth.shape[-2:]
    if height % h or width % w:
        raise ValueError(f"depth maps of {height} x {width} do not divide into a {h} x {w} token grid")
    patches = depth.reshape(*depth.shape[:-2], h, height // h, w, width // w)
    return torch.where(patches > 0, patches, torch.full_like(patches, math.inf)).amin(dim=(-3, -1))


def depth_bins(depth: Tensor, grid: tuple[int, int], depth_range: tuple[float, float], bins: int) -> Tensor:
    """Ground-truth depth [..., H, W] (metres, 0 = none) -> the bin of each token [..., h, w]
    (bin centres ``linspace(*depth_range, bins)``, as the model's), -1 where there is no depth in
    range. A token takes the nearest valid depth of its pixel patch (BEVDepth)."""
    nearest = token_depths(depth, grid)
    lo, hi = depth_range
    step = (hi - lo) / max(bins - 1, 1)
    index = torch.round((nearest - lo) / step)
    valid = torch.isfinite(nearest) & (index >= 0) & (index <= bins - 1)
    return torch.where(valid, index, torch.full_like(index, -1)).long()


def proposal_targets(points: Tensor, boxes: Tensor, margin_m: float = PROPOSAL_MARGIN_M) -> Tensor:
    """For each token's BEV point [G, 2], the index of the box [N, 10] whose footprint (widened by
    ``margin_m``) holds it, the nearest centre first; -1 for none. Boxes are x, y, z, w, l, h,
    sin, cos, ...; the length runs along the heading."""
    if not len(boxes):
        return torch.full(points.shape[:1], -1, dtype=torch.long, device=points.device)
    offset = points[:, None, :] - boxes[None, :, :2]  # [G, N, 2]
    sin, cos = boxes[:, 6], boxes[:, 7]
    along = offset[..., 0] * cos + offset[..., 1] * sin
    across = -offset[..., 0] * sin + offset[..., 1] * cos
    inside = (along.abs() <= boxes[:, 4] / 2 + margin_m) & (across.abs() <= boxes[:, 3] / 2 + margin_m)
    distance = torch.where(inside, offset.norm(dim=-1), torch.full_like(along, math.inf))
    nearest, index = distance.min(dim=1)
    return torch.where(torch.isfinite(nearest), index, torch.full_like(index, -1))


def _weighted_mean(values: Tensor, weight: Tensor) -> Tensor:
    """Sum of values * weight over the sum of weight (0 if the weights are all 0)."""
    return (values * weight).sum() / weight.sum().clamp(min=1.0)


def _start_points(plan: Tensor) -> Tensor:
    """The start of each plan segment [B, T, 2]: the ego's current position (0, 0), then the
    previous waypoint."""
    return torch.cat([torch.zeros_like(plan[:, :1]), plan[:, :-1]], dim=1)


def collision_loss(plan: Tensor, valid: Tensor, agent_future: Tensor, agent_keep: Tensor) -> Tensor:
    """VAD's ego-agent collision constraint. plan [B, T, 2] ego waypoints; valid [B, T];
    agent_future [B, A, T, 2] the agents' positions at the same times; agent_keep [B, A].

    At each step, of the kept agents within COLLISION_RADIUS_M, the smallest longitudinal and
    lateral distances are hinged at 3.0 and 1.5 m; the mean over valid steps and the two axes."""
    offset = (plan.unsqueeze(1) - agent_future).abs()  # [B, A, T, 2]
    near = agent_keep.unsqueeze(-1) & ((plan.unsqueeze(1) - agent_future).norm(dim=-1) <= COLLISION_RADIUS_M)
    offset = torch.where(near.unsqueeze(-1), offset, torch.full_like(offset, math.inf))
    closest = offset.amin(dim=1) if offset.shape[1] else torch.full_like(plan, math.inf)  # [B, T, 2]
    thresholds = plan.new_tensor([COLLISION_LONGITUDINAL_M, COLLISION_LATERAL_M])
    hinge = torch.where(torch.isfinite(closest), (thresholds - closest).clamp(min=0), torch.zeros_like(closest))
    return _weighted_mean(hinge, valid.unsqueeze(-1).expand_as(hinge).float())


def _segments_intersect(a0: Tensor, a1: Tensor, b0: Tensor, b1: Tensor) -> Tensor:
    """Whether segments a0-a1 and b0-b1 ([..., 2], broadcast) cross (parallel ones do not)."""
    da, db, ab = a1 - a0, b1 - b0, b0 - a0
    det = da[..., 0] * db[..., 1] - da[..., 1] * db[..., 0]
    safe = torch.where(det == 0, torch.ones_like(det), det)
    t = (ab[..., 0] * db[..., 1] - ab[..., 1] * db[..., 0]) / safe
    u = (ab[..., 0] * da[..., 1] - ab[..., 1] * da[..., 0]) / safe
    return (det != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)


def _nearest_instance(plan: Tensor, lines: Tensor, keep: Tensor) -> tuple[Tensor, Tensor]:
    """For each waypoint [B, T, 2], the nearest kept polyline (lines [B, M, P, 2], keep [B, M]):
    its points [B, T, P, 2] and the distance to its nearest point [B, T] (inf when none)."""
    b, t = plan.shape[:2]
    if lines.shape[1] == 0:
        return plan.new_zeros(b, t, max(lines.shape[2], 2), 2), plan.new_full((b, t), math.inf)
    dist = (plan[:, :, None, None] - lines[:, None]).norm(dim=-1).amin(dim=-1)  # [B, T, M]
    dist = torch.where(keep[:, None], dist, torch.full_like(dist, math.inf))
    nearest, index = dist.min(dim=-1)
    points = lines.gather(1, index[..., None, None].expand(-1, -1, *lines.shape[2:]))
    return points, nearest


def boundary_loss(plan: Tensor, valid: Tensor, boundaries: Tensor, keep: Tensor) -> Tensor:
    """VAD's boundary-overstep constraint. plan [B, T, 2]; valid [B, T]; boundaries [B, M, P, 2]
    with keep [B, M]. Each waypoint closer than 1.0 m to a kept boundary point costs the
    difference; from the first step whose segment crosses its nearest boundary on, nothing."""
    if boundaries.shape[1] == 0 or not keep.any():
        return plan.sum() * 0.0
    flat = boundaries.flatten(1, 2)  # [B, M * P, 2]
    flat_keep = keep.unsqueeze(-1).expand(-1, -1, boundaries.shape[2]).flatten(1)
    dist = (plan.unsqueeze(2) - flat.unsqueeze(1)).norm(dim=-1)  # [B, T, M * P]
    dist = torch.where(flat_keep.unsqueeze(1), dist, torch.full_like(dist, math.inf)).amin(dim=-1)
    hinge = torch.where(torch.isfinite(dist), (BOUNDARY_MARGIN_M - dist).clamp(min=0), torch.zeros_like(dist))
    with torch.no_grad():
        line, near = _nearest_instance(plan, boundaries, keep)  # [B, T, P, 2]
        start, end = _start_points(plan).unsqueeze(2), plan.unsqueeze(2)
        crossed = _segments_intersect(start, end, line[:, :, :-1], line[:, :, 1:]).any(dim=-1) & torch.isfinite(near)
        after = crossed.long().cumsum(dim=1) > 0
    return _weighted_mean(hinge, (valid & ~after).float())


def direction_loss(plan: Tensor, valid: Tensor, dividers: Tensor, keep: Tensor) -> Tensor:
    """VAD's lane-direction constraint. plan [B, T, 2]; valid [B, T]; dividers [B, M, P, 2] with
    keep [B, M]. At each waypoint, the absolute difference (folded to +-90 degrees) between the
    plan's heading and the direction of the nearest kept divider at its nearest point, where that
    point is within 2 m; nothing for a plan that moves less than 1 m."""
    if dividers.shape[1] == 0 or dividers.shape[2] < 2 or not keep.any():
        return plan.sum() * 0.0
    with torch.no_grad():
        line, near = _nearest_instance(plan, dividers, keep)  # [B, T, P, 2]
        index = (plan.unsqueeze(2) - line).norm(dim=-1).argmin(dim=-1)  # [B, T]
        last = line.shape[2] - 1
        following = torch.where(index == last, index - 1, index + 1)
        pick = lambda i: line.gather(2, i[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)  # noqa: E731
        lane = pick(following) - pick(index)
        lane_yaw = torch.atan2(lane[..., 1], lane[..., 0])
        moving = plan[:, -1].norm(dim=-1) >= DIRECTION_MIN_TRAVEL_M  # [B]
    step = plan - _start_points(plan)
    has_step = step.norm(dim=-1) > 1e-4
    step = torch.where(has_step.unsqueeze(-1), step, torch.ones_like(step))  # atan2 has no gradient at 0
    yaw_diff = torch.atan2(step[..., 1], step[..., 0]) - lane_yaw
    folded = torch.remainder(yaw_diff + math.pi / 2, math.pi) - math.pi / 2  # direction-agnostic
    weight = valid & has_step & (near <= DIRECTION_RADIUS_M) & moving.unsqueeze(1)
    return _weighted_mean(folded.abs(), weight.float())


# --- the loss ------------------------------------------------------------------------------


class DriveMambaLoss:
    """The paper's loss: detection, map, depth, motion and planning terms, summed over the decoder
    blocks. See the module docstring for each term."""

    def __init__(
        self, cfg: DriveMambaConfig, weights: LossWeights | None = None, depth_object_weight: float = 1.0
    ) -> None:
        self.cfg = cfg
        self.weights = weights or LossWeights()
        # The depth loss's weight on the tokens that see an object (1: every token alike). Only
        # 0.3% of the tokens with a depth see an object, and an object's depth is what places
        # its agent boxes; a 400-step pilot at 10 learned it twice as fast (docs/model_notes.md).
        self.depth_object_weight = depth_object_weight

    def __call__(
        self,
        outputs: Mapping[str, Tensor],
        targets: Sequence[FrameTargets | Mapping[str, Tensor]],
        denoising: DenoisingQueries | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """outputs: the model's (training mode: every block's ``block{i}.*``; otherwise the last
        block's only); targets: one per batch row; denoising: the queries whose references the
        model was given as ``denoise_ref``, if any. Returns the total and the weighted terms
        (detached)."""
        cfg, w = self.cfg, self.weights
        device = outputs["boxes"].device
        targets = [FrameTargets.from_item(t).to(device) for t in targets]
        if len(targets) != outputs["boxes"].shape[0]:
            raise ValueError(f"{len(targets)} targets for a batch of {outputs['boxes'].shape[0]}")
        map_gt = [resample_polylines(t.map_points.float(), cfg.map_points) for t in targets]
        map_orders = [point_orders(to_unit(p, cfg.map_range), is_closed(p)) for p in map_gt]
        plan_gt = torch.stack([t.ego_future for t in targets]).float()
        plan_valid = torch.stack([t.ego_future_valid for t in targets]).bool()
        perception = self._perception(outputs, plan_gt.shape[1])

        terms = {name: outputs["boxes"].new_zeros(()) for name in TERMS}
        for block in self._blocks(outputs):
            for name, value in self._detection_and_motion(block, targets).items():
                terms[name] = terms[name] + value
            for name, value in self._map(block, targets, map_orders).items():
                terms[name] = terms[name] + value
            for name, value in self._planning(block, plan_gt, plan_valid, perception).items():
                terms[name] = terms[name] + value
            if denoising is not None:
                dn_cls, dn_box = self._denoising(block, targets, denoising)
                terms["dn_cls"], terms["dn_box"] = terms["dn_cls"] + dn_cls, terms["dn_box"] + dn_box
        owners = None  # each token's object at its true depth, found once for the two losses that use it
        if "proposal_logits" in outputs or self.depth_object_weight != 1.0:
            owners = self._owners_at_true_depth(outputs, targets)
        if "depth_logits" in outputs:
            terms["depth"] = self._depth(outputs["depth_logits"], targets, owners)
        if "proposal_logits" in outputs:
            terms["proposal_cls"], terms["proposal_offset"] = self._proposals(outputs, targets, owners)

        weighted = {name: getattr(w, name) * value for name, value in terms.items()}
        total = torch.stack(list(weighted.values())).sum()
        return total, {name: value.detach() for name, value in weighted.items()}

    def _blocks(self, outputs: Mapping[str, Tensor]) -> list[dict[str, Tensor]]:
        """Every block's predictions (training outputs), or the last block's only."""
        prefixed = [
            {k.split(".", 1)[1]: v for k, v in outputs.items() if k.startswith(f"block{i}.")}
            for i in range(self.cfg.num_layers)
        ]
        return prefixed if all(prefixed) else [dict(outputs)]

    def _perception(self, outputs: Mapping[str, Tensor], steps: int) -> dict[str, Tensor]:
        """The last block's agents and map, detached and filtered as VAD's constraints take them."""
        with torch.no_grad():
            scores, label = outputs["agent_logits"].sigmoid().max(dim=-1)
            mode = outputs["motion_logits"].argmax(dim=-1)  # [B, A]
            motion = outputs["motion"]
            index = mode[..., None, None, None].expand(-1, -1, 1, *motion.shape[3:])
            best = motion.gather(2, index).squeeze(2)[:, :, :steps]  # [B, A, T, 2]
            map_scores = outputs["map_logits"].sigmoid()
            return {
                "agent_future": outputs["boxes"][..., None, :2] + best,
                "agent_keep": (scores >= SCORE_THRESHOLD) & (label < NUM_VEHICLE_CLASSES),
                "map_points": outputs["map_points"],
                "boundary_keep": map_scores[..., BOUNDARY] >= SCORE_THRESHOLD,
                "divider_keep": map_scores[..., DIVIDER] >= SCORE_THRESHOLD,
            }

    def _detection_and_motion(self, block: dict[str, Tensor], targets: list[FrameTargets]) -> dict[str, Tensor]:
        w = self.weights
        zero = block["boxes"].new_zeros(())
        cls, box, motion_reg, motion_cls = zero, zero, zero, zero
        num_boxes, num_agents = 0, 0
        code_weights = block["boxes"].new_tensor(BOX_CODE_WEIGHTS)
        for b, gt in enumerate(targets):
            logits, boxes = block["agent_logits"][b], block["boxes"][b]
            labels = torch.zeros_like(logits)
            if len(gt.labels):
                with torch.no_grad():
                    pred_code, gt_code = encode_boxes(boxes), encode_boxes(gt.boxes.float())
                    cost = w.match_cls * focal_cost(logits, gt.labels) + w.match_box * torch.cdist(
                        pred_code[:, :8], gt_code[:, :8], p=1
                    )
                rows, cols = hungarian(cost)
                rows, cols = rows.to(boxes.device), cols.to(boxes.device)
                labels[rows, gt.labels[cols]] = 1.0
                diff = (encode_boxes(boxes[rows]) - encode_boxes(gt.boxes[cols].float())).abs()
                box = box + (diff * code_weights).sum()
                num_boxes += len(gt.labels)
                reg, mode_ce, n = self._motion(block, b, rows, gt, cols)
                motion_reg, motion_cls, num_agents = motion_reg + reg, motion_cls + mode_ce, num_agents + n
            cls = cls + sigmoid_focal_loss(logits, labels, alpha=FOCAL_ALPHA, gamma=FOCAL_GAMMA, reduction="sum")
        return {
            "det_cls": cls / max(num_boxes, 1),
            "det_box": box / max(num_boxes, 1),
            "motion_reg": motion_reg / max(num_agents, 1),
            "motion_cls": motion_cls / max(num_agents, 1),
        }

    @staticmethod
    def _motion(
        block: dict[str, Tensor], b: int, rows: Tensor, gt: FrameTargets, cols: Tensor
    ) -> tuple[Tensor, Tensor, int]:
        """Winner-takes-all motion loss of the matched agents of batch row b: (summed L1 of the best
        mode, summed mode cross-entropy, number of agents with a valid future)."""
        steps = min(block["motion"].shape[3], gt.motion.shape[1])
        valid = gt.motion_valid[cols, :steps].float()  # [K, S]
        has_future = valid.sum(dim=1) > 0
        rows, valid = rows[has_future], valid[has_future]
        if not len(rows):
            zero = block["motion"].new_zeros(())
            return zero, zero, 0
        pred = block["motion"][b, rows, :, :steps]  # [K, M, S, 2]
        target = gt.motion[cols[has_future], :steps].float().unsqueeze(1)  # [K, 1, S, 2]
        with torch.no_grad():
            ade = ((pred - target).norm(dim=-1) * valid.unsqueeze(1)).sum(-1) / valid.sum(-1, keepdim=True)
            best = ade.argmin(dim=1)  # [K]
        chosen = pred[torch.arange(len(rows), device=pred.device), best]  # [K, S, 2]
        l1 = ((chosen - target.squeeze(1)).abs().sum(-1) * valid).sum(-1) / (2 * valid.sum(-1))
        mode_ce = F.cross_entropy(block["motion_logits"][b, rows], best, reduction="sum")
        return l1.sum(), mode_ce, len(rows)

    def _map(self, block: dict[str, Tensor], targets: list[FrameTargets], orders: list[Tensor]) -> dict[str, Tensor]:
        cfg, w = self.cfg, self.weights
        zero = block["map_points"].new_zeros(())
        cls, pts, num_lines = zero, zero, 0
        for b, gt in enumerate(targets):
            logits = block["map_logits"][b]
            points = to_unit(block["map_points"][b], cfg.map_range)  # [Q, P, 2]
            labels = torch.zeros_like(logits)
            m = len(gt.map_labels)
            if m:
                gt_orders = orders[b]  # [M, O, P, 2]
                n_orders = gt_orders.shape[1]
                flat_pred = points.flatten(1)  # [Q, 2P]
                with torch.no_grad():
                    order_cost = torch.cdist(flat_pred, gt_orders.flatten(2).flatten(0, 1), p=1)
                    order_cost = order_cost.view(len(points), m, n_orders) / flat_pred.shape[1]
                    cost = w.match_cls * focal_cost(logits, gt.map_labels) + w.match_pts * order_cost.amin(dim=-1)
                rows, cols = hungarian(cost)
                rows, cols = rows.to(points.device), cols.to(points.device)
                labels[rows, gt.map_labels[cols]] = 1.0
                candidates = gt_orders[cols]  # [K, O, P, 2]
                l1 = (points[rows].unsqueeze(1) - candidates).abs().mean(dim=(-2, -1))  # [K, O]
                pts = pts + l1.amin(dim=1).sum()  # the best order of each matched polyline
                num_lines += m
            cls = cls + sigmoid_focal_loss(logits, labels, alpha=FOCAL_ALPHA, gamma=FOCAL_GAMMA, reduction="sum")
        return {"map_cls": cls / max(num_lines, 1), "map_pts": pts / max(num_lines, 1)}

    def _planning(
        self, block: dict[str, Tensor], plan_gt: Tensor, plan_valid: Tensor, perception: dict[str, Tensor]
    ) -> dict[str, Tensor]:
        plan = block["plan_commanded"]  # [B, T, 2]
        valid = plan_valid.float().unsqueeze(-1).expand_as(plan)
        reg = _weighted_mean((plan - plan_gt).abs(), valid)
        map_points = perception["map_points"]
        return {
            "plan_reg": reg,
            "plan_collision": collision_loss(plan, plan_valid, perception["agent_future"], perception["agent_keep"]),
            "plan_boundary": boundary_loss(plan, plan_valid, map_points, perception["boundary_keep"]),
            "plan_direction": direction_loss(plan, plan_valid, map_points, perception["divider_keep"]),
        }

    def _denoising(
        self, block: dict[str, Tensor], targets: list[FrameTargets], queries: DenoisingQueries
    ) -> tuple[Tensor, Tensor]:
        """Focal loss of the denoising queries' classes and L1 of the positives' boxes, per
        positive query (see ``drivemamba.train.denoising``)."""
        logits, boxes = block["dn_logits"], block["dn_boxes"]  # [B, Nd, K], [B, Nd, 10]
        target, positive = queries.target.to(logits.device), queries.positive.to(logits.device)
        code_weights = boxes.new_tensor(BOX_CODE_WEIGHTS)
        cls, box, positives = logits.sum() * 0.0, boxes.sum() * 0.0, 0
        for b, gt in enumerate(targets):
            real = (target[b] >= 0).nonzero().squeeze(1)
            where = positive[b, real].nonzero().squeeze(1)  # the positives among the real queries
            pos = real[where]
            labels = torch.zeros_like(logits[b, real])
            if len(pos):
                labels[where, gt.labels[target[b, pos]]] = 1.0
                gt_boxes = gt.boxes[target[b, pos]].float()
                diff = (encode_boxes(boxes[b, pos]) - encode_boxes(gt_boxes)).abs()
                box = box + (diff * code_weights).sum()
                positives += len(pos)
            cls = cls + sigmoid_focal_loss(
                logits[b, real], labels, alpha=FOCAL_ALPHA, gamma=FOCAL_GAMMA, reduction="sum"
            )
        return cls / max(positives, 1), box / max(positives, 1)

    def _owners_at_true_depth(
        self, outputs: Mapping[str, Tensor], targets: list[FrameTargets]
    ) -> list[Tensor | None]:
        """Per batch row, each sensor token's object [G]: the box whose widened footprint holds the
        token's 3D point at its ground-truth depth (``proposal_targets``; -1 for none, or a token
        without a depth), or None for a row without depth maps (or outputs without the rays)."""
        cfg = self.cfg
        if "sensor_rays" not in outputs:
            return [None] * len(targets)
        owners: list[Tensor | None] = []
        for b, gt in enumerate(targets):
            if gt.depth is None:
                owners.append(None)
                continue
            depth = token_depths(gt.depth.float(), (cfg.feature_height, cfg.feature_width)).reshape(-1, 1)
            seen = torch.isfinite(depth)
            points = outputs["sensor_origins"][b] + outputs["sensor_rays"][b] * torch.where(seen, depth, 0.0)
            where = torch.where(seen, points[:, :2].detach(), torch.full_like(points[:, :2], math.inf))
            owners.append(proposal_targets(where, gt.boxes.float()))
        return owners

    def _proposals(
        self, outputs: Mapping[str, Tensor], targets: list[FrameTargets], owners: list[Tensor | None]
    ) -> tuple[Tensor, Tensor]:
        """Focal loss of the sensor tokens' class scores and L1 of the positives' centre offsets
        (from the token's predicted point), each per positive token. A token's object is found
        where its ground-truth depth puts it (``proposal_targets``), or, for frames without depth
        maps, its predicted depth: with the predicted depth of a model in training, most tokens
        that see an object land behind or before it and would be taught that they see nothing."""
        logits, offsets = outputs["proposal_logits"], outputs["proposal_offsets"]  # [B, G, K], [B, G, 2]
        points = outputs["sensor_points"][..., :2]
        labels = torch.zeros_like(logits)
        offset_l1, positives = offsets.sum() * 0.0, 0  # a gradient (zero) even without positives, for DDP
        for b, gt in enumerate(targets):
            box = gt.boxes.float()
            owner = owners[b] if owners[b] is not None else proposal_targets(points[b], box)
            tokens = (owner >= 0).nonzero().squeeze(1)
            if len(tokens):
                labels[b, tokens, gt.labels[owner[tokens]]] = 1.0
                target = box[owner[tokens], :2] - points[b, tokens]
                offset_l1 = offset_l1 + (offsets[b, tokens] - target).abs().sum()
                positives += len(tokens)
        cls = sigmoid_focal_loss(logits, labels, alpha=FOCAL_ALPHA, gamma=FOCAL_GAMMA, reduction="sum")
        return cls / max(positives, 1), offset_l1 / max(positives, 1)

    def _depth(
        self, depth_logits: Tensor, targets: list[FrameTargets], owners: list[Tensor | None] | None = None
    ) -> Tensor:
        """Cross-entropy of the depth bins over the tokens with a ground-truth depth; the tokens
        whose ground-truth 3D point lies in an object's box weigh ``depth_object_weight``."""
        cfg = self.cfg
        rows = [b for b, t in enumerate(targets) if t.depth is not None]
        if not rows:
            return depth_logits.sum() * 0.0
        h, w = depth_logits.shape[-2:]
        gt = torch.stack([targets[b].depth.float() for b in rows])  # [B', Ncam, H, W]
        bins = depth_bins(gt, (h, w), cfg.depth_range, cfg.depth_bins)  # [B', Ncam, h, w]
        logits = depth_logits[rows].flatten(0, 1)  # [B' * Ncam, D, h, w]
        if not (bins >= 0).any():
            return depth_logits.sum() * 0.0
        if self.depth_object_weight == 1.0 or owners is None or all(owners[b] is None for b in rows):
            return F.cross_entropy(logits, bins.flatten(0, 1), ignore_index=-1)
        per_token = F.cross_entropy(logits, bins.flatten(0, 1), ignore_index=-1, reduction="none")  # [B'Ncam, h, w]
        weight = torch.ones_like(per_token)
        for i, b in enumerate(rows):
            on_object = (owners[b] >= 0).view(-1, h, w)  # [Ncam, h, w]
            weight[i * cfg.num_cameras : (i + 1) * cfg.num_cameras][on_object] = self.depth_object_weight
        weight = weight * (bins.flatten(0, 1) >= 0)
        return (per_token * weight).sum() / weight.sum().clamp(min=1.0)
