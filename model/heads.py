"""The task heads of one decoder block: detection, motion, map and planning (paper, Sec. 3.3).

Each head is LayerNorm then two fully connected layers. Positions are refined iteratively:
a head predicts offsets from the block's (detached) reference points, in inverse-sigmoid space
for points inside a range (Deformable DETR's box refinement), and the refined points become the
next block's references.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from drivemamba.core.config import DriveMambaConfig

# Output units of the regressions whose targets run to tens of metres: a head's raw outputs are
# O(1), so per-step offsets are predicted in units of 5 m (a 0.5 s step at 10 m/s) and
# velocities in units of 10 m/s; learning them in raw metres from a near-zero start is slow.
STEP_SCALE = 5.0
VELOCITY_SCALE = 10.0
# The last bias of every focal-loss classifier (RetinaNet's prior): sigmoid(-4.6) = 0.01, so
# the many background queries start with a small loss.
FOCAL_PRIOR_BIAS = -4.6


def mlp_head(dim: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, out))


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


def to_unit(xy: Tensor, xy_range: tuple[float, float, float, float]) -> Tensor:
    """Metres -> [0, 1] over the range (x_min, x_max, y_min, y_max)."""
    x_min, x_max, y_min, y_max = xy_range
    lo = xy.new_tensor([x_min, y_min])
    return (xy - lo) / xy.new_tensor([x_max - x_min, y_max - y_min])


def from_unit(unit: Tensor, xy_range: tuple[float, float, float, float]) -> Tensor:
    x_min, x_max, y_min, y_max = xy_range
    return unit * unit.new_tensor([x_max - x_min, y_max - y_min]) + unit.new_tensor([x_min, y_min])


def clamp_inside(xy: Tensor, xy_range: tuple[float, float, float, float]) -> Tensor:
    """Points [..., 2] (metres) clamped strictly inside the range (by 0.1% of its x extent), as
    references must be: the heads refine them in inverse-sigmoid space."""
    x_min, x_max, y_min, y_max = xy_range
    margin = 1e-3 * (x_max - x_min)
    low = xy.new_tensor([x_min + margin, y_min + margin])
    high = xy.new_tensor([x_max - margin, y_max - margin])
    return torch.maximum(torch.minimum(xy, high), low)


class TaskHeads(nn.Module):
    """Detection, motion, map and planning heads of one decoder block."""

    def __init__(self, cfg: DriveMambaConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dim
        self.det_cls = mlp_head(c, len(cfg.detection_classes))
        self.det_reg = mlp_head(c, 10)  # dx, dy (logit space or steps), z, log w, log l, log h, sin, cos, vx, vy
        self.mode_embedding = nn.Embedding(cfg.motion_modes, c)
        self.motion_reg = mlp_head(c, cfg.motion_steps * 2)  # per-step offsets, summed up
        self.motion_cls = mlp_head(c, 1)
        self.map_reg = mlp_head(c, 2)  # point offset (logit space)
        self.map_cls = mlp_head(c, len(cfg.map_classes))  # from the mean of an instance's points
        self.plan_reg = mlp_head(c, cfg.num_commands * 2)  # per-step offsets per command, summed up
        # Start from sensible boxes (about a car) and near-zero plan offsets (not exactly zero:
        # a zero last layer would pass no gradient to the layers before it on the first step).
        nn.init.normal_(self.plan_reg[-1].weight, std=1e-3)
        nn.init.zeros_(self.plan_reg[-1].bias)
        with torch.no_grad():
            self.det_reg[-1].bias.copy_(torch.tensor([0, 0, -1.0, 0.6, 1.4, 0.4, 0, 1.0, 0, 0]))
            self.det_cls[-1].bias.fill_(FOCAL_PRIOR_BIAS)
            self.map_cls[-1].bias.fill_(FOCAL_PRIOR_BIAS)

    def detect(self, agents: Tensor, agent_ref: Tensor) -> tuple[Tensor, Tensor]:
        """Agent tokens [B, N, C] and their references [B, N, 2] (metres) -> boxes [B, N, 10]
        (x, y, z, w, l, h, sin, cos, vx, vy; the centre refined from the reference, the rest
        regressed directly) and class logits [B, N, classes]."""
        cfg = self.cfg
        reg = self.det_reg(agents)
        centre = from_unit(
            (inverse_sigmoid(to_unit(agent_ref, cfg.detection_range)) + reg[..., :2]).sigmoid(), cfg.detection_range
        )
        size = reg[..., 3:6].clamp(max=4.0).exp()
        yaw = torch.nn.functional.normalize(reg[..., 6:8], dim=-1, eps=1e-6)
        velocity = reg[..., 8:10] * VELOCITY_SCALE
        return torch.cat([centre, reg[..., 2:3], size, yaw, velocity], dim=-1), self.det_cls(agents)

    def forward(
        self,
        agents: Tensor,
        maps: Tensor,
        ego: Tensor,
        waypoints: Tensor,
        agent_ref: Tensor,
        map_ref: Tensor,
        plan_ref: Tensor,
        command: Tensor,
    ) -> dict[str, Tensor]:
        """agents [B, Na, C], maps [B, Nm * P, C], ego [B, 1, C], waypoints [B, Tw, C];
        references (metres, detached): agent_ref [B, Na, 2], map_ref [B, Nm * P, 2],
        plan_ref [B, n_commands, Tw, 2]; command [B]."""
        cfg = self.cfg
        batch = agents.shape[0]
        boxes, agent_logits = self.detect(agents, agent_ref)

        # motion: agent query + mode embedding -> per-step offsets, cumulated, relative to the centre
        modes = agents.unsqueeze(2) + self.mode_embedding.weight  # [B, Na, M, C]
        steps = self.motion_reg(modes).view(batch, agents.shape[1], cfg.motion_modes, cfg.motion_steps, 2) * STEP_SCALE
        motion = steps.cumsum(dim=3)
        motion_logits = self.motion_cls(modes).squeeze(-1)

        # map: each point token refines its point; an instance's class from its points' mean
        points = from_unit(
            (inverse_sigmoid(to_unit(map_ref, cfg.map_range)) + self.map_reg(maps)).sigmoid(), cfg.map_range
        )
        points = points.view(batch, cfg.num_map_instances, cfg.map_points, 2)
        instances = maps.view(batch, cfg.num_map_instances, cfg.map_points, -1).mean(dim=2)
        map_logits = self.map_cls(instances)

        # planning: waypoint tokens (with the ego query) -> per-step offsets for each command,
        # summed over time and added to the previous block's plan
        offsets = self.plan_reg(waypoints + ego).view(batch, -1, cfg.num_commands, 2).transpose(1, 2) * STEP_SCALE
        plan = plan_ref + offsets.cumsum(dim=2)  # [B, n_commands, Tw, 2]
        index = command.view(batch, 1, 1, 1).expand(-1, 1, *plan.shape[2:])
        plan_commanded = plan.gather(1, index).squeeze(1)
        return {
            "boxes": boxes,
            "agent_logits": agent_logits,
            "motion": motion,
            "motion_logits": motion_logits,
            "map_points": points,
            "map_logits": map_logits,
            "plan": plan,
            "plan_commanded": plan_commanded,
        }
