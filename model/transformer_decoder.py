"""A DriveTransformer-style attention decoder block: the baseline the unified Mamba decoder is measured against.

DriveTransformer (Jia et al., 2025) is the closest Transformer design to DriveMamba: sparse sensor
tokens with 3D position embeddings, one set of task queries (agents, map, ego) decoded in
parallel, and a streaming memory of past queries. Each of its decoder layers runs

1. task self-attention: every task token attends to every task token (the counterpart of TRM);
2. sensor cross-attention: task queries attend to all sensor tokens (the counterpart of VCL);
3. temporal cross-attention: task queries attend to the memory's tokens (the counterpart of LTF);

then a feed-forward layer. Each sub-layer is pre-norm and residual; position embeddings are added
to queries and keys, never to values (DETR's and PETR's convention, which DriveTransformer keeps).
Widths, token counts and the FFN are the Mamba ``DecoderBlock``'s (same config), so the two differ
only in the mixing operator: quadratic attention against linear selective scans.

``TransformerDecoderBlock.forward`` takes the Mamba block's arguments, so either block drops into
the same call; attention needs no scan orders, so ``task_xy`` and ``waypoint_xy`` (which the Mamba
block uses to serialise) are accepted and not used. Invalid memory slots are masked out of the
temporal attention, so whatever they hold changes no output (the contract's rule for empty slots).
Attention runs through ``torch.nn.functional.scaled_dot_product_attention``, torch's fastest
attention kernel on the CPU (a fused flash-attention kernel that never holds the full score matrix).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from drivemamba.core.config import DriveMambaConfig


def default_heads(embed_dim: int) -> int:
    """Attention heads of width C: C / 32 (8 at the tiny variant's 256), at least one."""
    return max(1, embed_dim // 32)


class Attention(nn.Module):
    """Multi-head attention with q, k, v and output projections, computed by SDPA."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.q, self.k, self.v, self.out = (nn.Linear(dim, dim) for _ in range(4))

    def forward(self, query: Tensor, key: Tensor, value: Tensor, mask: Tensor | None = None) -> Tensor:
        """query [B, Lq, C], key and value [B, Lk, C]; mask [B, 1, 1, Lk] bool (True = attend) or None."""
        batch, length, dim = query.shape

        def split(x: Tensor) -> Tensor:  # [B, L, C] -> [B, heads, L, C / heads]
            return x.view(batch, -1, self.heads, dim // self.heads).transpose(1, 2)

        out = F.scaled_dot_product_attention(split(self.q(query)), split(self.k(key)), split(self.v(value)), mask)
        return self.out(out.transpose(1, 2).reshape(batch, length, dim))


class TransformerDecoderBlock(nn.Module):
    """Task self-attention, sensor cross-attention, temporal cross-attention and FFN; see the module docstring."""

    def __init__(self, cfg: DriveMambaConfig, heads: int | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dim
        self.num_heads = heads or default_heads(c)
        # The config's ablation switches keep their meaning: TRM <-> self-attention, VCL <-> sensor
        # cross-attention, LTF <-> temporal cross-attention.
        self.self_norm = nn.LayerNorm(c) if cfg.use_trm else None
        self.self_attn = Attention(c, self.num_heads) if cfg.use_trm else None
        self.sensor_norm = nn.LayerNorm(c) if cfg.use_vcl else None
        self.sensor_kv_norm = nn.LayerNorm(c) if cfg.use_vcl else None
        self.sensor_attn = Attention(c, self.num_heads) if cfg.use_vcl else None
        self.temporal_norm = nn.LayerNorm(c) if cfg.use_ltf else None
        self.temporal_kv_norm = nn.LayerNorm(c) if cfg.use_ltf else None
        self.temporal_attn = Attention(c, self.num_heads) if cfg.use_ltf else None
        # The same feed-forward layer as the Mamba decoder block's.
        self.ffn_norm = nn.LayerNorm(c)
        self.ffn = (
            nn.Sequential(nn.Linear(c, cfg.ffn_ratio * c), nn.GELU(), nn.Linear(cfg.ffn_ratio * c, c))
            if cfg.ffn_ratio
            else None
        )

    def forward(
        self,
        task: Tensor,
        task_pos: Tensor,
        task_xy: Tensor | None,
        waypoint_xy: Tensor | None,
        sensor: dict[str, Tensor],
        memory: dict[str, Tensor] | None,
    ) -> Tensor:
        """task [B, Nt, C] content, task_pos [B, Nt, C]; sensor: tokens and pos [B, Ns, C]; memory:
        content and pos [B, S, C], valid [B, S] bool. Returns the updated task tokens [B, Nt, C]."""
        if self.self_attn is not None:
            h = self.self_norm(task)
            q = h + task_pos
            task = task + self.self_attn(q, q, h)
        if self.sensor_attn is not None:
            kv = self.sensor_kv_norm(sensor["tokens"])
            task = task + self.sensor_attn(self.sensor_norm(task) + task_pos, kv + sensor["pos"], kv)
        if self.temporal_attn is not None and memory is not None:
            valid = memory["valid"]
            # A stream whose memory is empty (its first frame) would have no key to attend to, and
            # softmax over nothing is NaN: let such a row attend everywhere and zero its result.
            any_valid = valid.any(dim=-1)
            mask = (valid | ~any_valid[:, None])[:, None, None, :]
            kv = self.temporal_kv_norm(memory["content"])
            fused = self.temporal_attn(self.temporal_norm(task) + task_pos, kv + memory["pos"], kv, mask)
            task = task + fused * any_valid[:, None, None].to(fused.dtype)
        if self.ffn is not None:
            task = task + self.ffn(self.ffn_norm(task + task_pos))
        return task
