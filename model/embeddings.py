"""Position embeddings: PE = project(Cat(SE(position), SE(time), task embedding)) (paper, Sec. 3.2).

Every token of every sequence (sensor, agent, map, ego/waypoint) gets one from the same module:
the sine encoding of its BEV position, the sine encoding of its time offset (0 now, the age in
seconds for memory tokens) and one of four learnable task embeddings, concatenated and projected
to the model width.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

SENSOR, AGENT, MAP, EGO = 0, 1, 2, 3  # task ids of the task embedding
TIME_HORIZON_S = 4.0  # time offsets are encoded over [0, 4 s]: the paper's 2 s of memory, with room


def sine_encoding(values: Tensor, dims: int, temperature: float = 10000.0) -> Tensor:
    """DETR's sine encoding of each value (expected in about [0, 1]): [..., k] -> [..., k * dims]."""
    half = dims // 2
    freq = temperature ** (torch.arange(half, device=values.device, dtype=torch.float32) / half)
    angles = values.unsqueeze(-1) * (2 * math.pi) / freq  # [..., k, half]
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)


class PositionEmbedding(nn.Module):
    """Spatial + temporal + task position embedding, projected to ``dim`` by a two-layer MLP."""

    def __init__(self, dim: int, xy_range: tuple[float, float, float, float]) -> None:
        super().__init__()
        self.dim = dim
        x_min, x_max, y_min, y_max = xy_range
        self.register_buffer("xy_low", torch.tensor([x_min, y_min]), persistent=False)
        self.register_buffer("xy_size", torch.tensor([x_max - x_min, y_max - y_min]), persistent=False)
        self.task = nn.Embedding(4, dim // 2)
        in_dim = dim + dim // 2 + dim // 2  # xy: dim / 2 each; time: dim / 2; task: dim / 2
        self.project = nn.Sequential(nn.Linear(in_dim, dim), nn.ReLU(), nn.Linear(dim, dim))

    def forward(self, xy: Tensor, time: Tensor, task: Tensor) -> Tensor:
        """xy [B, L, 2] metres (ego frame); time [B, L] seconds; task [B, L] or [L] ids -> [B, L, dim]."""
        xy_norm = (xy - self.xy_low) / self.xy_size
        spatial = sine_encoding(xy_norm, self.dim // 2)
        temporal = sine_encoding((time / TIME_HORIZON_S).unsqueeze(-1), self.dim // 2)
        task_emb = self.task(task)
        if task_emb.dim() == 2:
            task_emb = task_emb.expand(xy.shape[0], -1, -1)
        return self.project(torch.cat([spatial, temporal, task_emb], dim=-1))
