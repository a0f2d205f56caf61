"""The FIFO memory of agent queries (StreamPETR's mechanics) and the motion-aware layer norm.

After the last decoder block, the top-K agent queries by maximum class score are detached and
pushed to the front of a queue of T frames, with their box centres and velocities (in that
frame's ego coordinates) and the frame's pose; the oldest frame falls off. Before a frame is
decoded, every memory frame's points are moved into the current ego frame with the relative
pose inv(current) @ pose_f, and ages grow by the time since the previous frame. The motion-aware
layer norm (MLN) then conditions the memory's content and position embeddings on each slot's
velocity, age and relative pose; it starts as a plain LayerNorm (gamma 1, beta 0).

Empty slots carry ``memory_valid = False``; the decoder's scans give them delta = 0, so they
change no output whatever they hold.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.contract import state_spec
from drivemamba.model.embeddings import sine_encoding
from drivemamba.model.geometry import invert_rigid, transform_points

MOTION_FEATURES = 2 + 1 + 12  # velocity, age, relative pose [:3, :]
MOTION_ENCODING = 12  # sine-encoding dims per motion feature


def empty_state(cfg: DriveMambaConfig, batch_size: int, device: torch.device | str = "cpu") -> dict[str, Tensor]:
    """Empty memory: every slot invalid, poses the identity."""
    state = {
        s.name: torch.zeros(s.concrete_shape(batch_size), dtype=getattr(torch, s.dtype), device=device)
        for s in state_spec(cfg)
    }
    state["memory_pose"][:] = torch.eye(4, device=device)
    return state


class MotionLayerNorm(nn.Module):
    """MLN: gamma(c) * LN(x) + beta(c), LN without affine; c = ReLU(Linear(encoded motion)).

    gamma and beta are Linear layers with zero weights and biases 1 and 0, so the module is the
    identity LayerNorm at initialisation (StreamPETR)."""

    def __init__(self, dim: int, cond_dim: int = MOTION_FEATURES * MOTION_ENCODING) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.reduce = nn.Sequential(nn.Linear(cond_dim, dim), nn.ReLU())
        self.gamma = nn.Linear(dim, dim)
        self.beta = nn.Linear(dim, dim)
        nn.init.zeros_(self.gamma.weight)
        nn.init.ones_(self.gamma.bias)
        nn.init.zeros_(self.beta.weight)
        nn.init.zeros_(self.beta.bias)

    def forward(self, x: Tensor, motion: Tensor) -> Tensor:
        c = self.reduce(motion)
        return self.gamma(c) * self.norm(x) + self.beta(c)


def memory_in_current_frame(
    state: dict[str, Tensor], ego_to_global: Tensor, time_delta: Tensor, cfg: DriveMambaConfig
) -> dict[str, Tensor]:
    """The memory seen from the current frame: positions [B, S, 3], velocities [B, S, 2], ages
    [B, S] (seconds before now), the encoded motion for the MLN [B, S, *] and validity [B, S]."""
    batch = ego_to_global.shape[0]
    frames, k = cfg.memory_frames, cfg.memory_topk
    relative = invert_rigid(ego_to_global)[:, None] @ state["memory_pose"]  # [B, T, 4, 4] frame f -> now
    positions = transform_points(relative, state["memory_position"].view(batch, frames, k, 3))
    velocity = state["memory_velocity"].view(batch, frames, k, 2)
    velocity = velocity @ relative[..., :2, :2].transpose(-1, -2)  # rotate into the current frame
    age = (state["memory_age"] + time_delta[:, None]).unsqueeze(-1).expand(batch, frames, k)
    pose_features = relative[..., :3, :].flatten(-2).unsqueeze(2).expand(batch, frames, k, 12)
    motion = torch.cat([velocity, age.unsqueeze(-1), pose_features], dim=-1)  # [B, T, K, 15]
    # Scale so that typical values (m/s, s, metres) land in about [0, 1] before the encoding.
    motion = sine_encoding(motion / 30.0, MOTION_ENCODING)
    return {
        "position": positions.reshape(batch, frames * k, 3),
        "velocity": velocity.reshape(batch, frames * k, 2),
        "age": age.reshape(batch, frames * k),
        "frame": torch.arange(1, frames + 1, device=age.device).repeat_interleave(k).expand(batch, -1),
        "motion": motion.reshape(batch, frames * k, -1),
        "valid": state["memory_valid"],
    }


def push(
    state: dict[str, Tensor],
    embedding: Tensor,
    scores: Tensor,
    boxes: Tensor,
    ego_to_global: Tensor,
    time_delta: Tensor,
    cfg: DriveMambaConfig,
) -> dict[str, Tensor]:
    """The next state: the top-K agent queries of this frame in front, the oldest frame dropped.

    embedding [B, Na, C]; scores [B, Na] (maximum class probability); boxes [B, Na, 10]."""
    k = cfg.memory_topk
    top = scores.topk(k, dim=1).indices  # [B, K]
    new_embedding = embedding.detach().gather(1, top[..., None].expand(-1, -1, embedding.shape[-1]))
    new_boxes = boxes.detach().gather(1, top[..., None].expand(-1, -1, boxes.shape[-1]))
    keep = cfg.memory_slots - k
    keep_frames = cfg.memory_frames - 1
    valid_now = torch.ones_like(state["memory_valid"][:, :k])
    return {
        "memory_embedding": torch.cat([new_embedding, state["memory_embedding"][:, :keep]], dim=1),
        "memory_position": torch.cat([new_boxes[..., :3], state["memory_position"][:, :keep]], dim=1),
        "memory_velocity": torch.cat([new_boxes[..., 8:10], state["memory_velocity"][:, :keep]], dim=1),
        "memory_pose": torch.cat([ego_to_global[:, None], state["memory_pose"][:, :keep_frames]], dim=1),
        "memory_age": torch.cat(
            [torch.zeros_like(time_delta)[:, None], state["memory_age"][:, :keep_frames] + time_delta[:, None]], dim=1
        ),
        "memory_valid": torch.cat([valid_now, state["memory_valid"][:, :keep]], dim=1),
    }
