"""Small geometry in plain tensor operations (they export to ONNX, which has no matrix inverse)."""

from __future__ import annotations

import torch
from torch import Tensor


def invert_rigid(transform: Tensor) -> Tensor:
    """The inverse of rigid 4x4 transforms [..., 4, 4]: [R^T, -R^T t]."""
    rotation_t = transform[..., :3, :3].transpose(-1, -2)
    translation = -(rotation_t @ transform[..., :3, 3:])
    top = torch.cat([rotation_t, translation], dim=-1)
    bottom = torch.zeros_like(transform[..., 3:, :])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def invert_intrinsics(k: Tensor) -> Tensor:
    """The inverse of pinhole intrinsics [..., 3, 3] = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]."""
    fx, s, cx = k[..., 0, 0], k[..., 0, 1], k[..., 0, 2]
    fy, cy = k[..., 1, 1], k[..., 1, 2]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [
        torch.stack([1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)], dim=-1),
        torch.stack([zero, 1 / fy, -cy / fy], dim=-1),
        torch.stack([zero, zero, one], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def transform_points(transform: Tensor, points: Tensor) -> Tensor:
    """Apply [..., 4, 4] transforms to [..., P, 3] points."""
    return points @ transform[..., :3, :3].transpose(-1, -2) + transform[..., None, :3, 3]
