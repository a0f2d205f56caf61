"""Agent queries chosen from the sensor tokens (two-stage query selection), an option.

The paper initialises the agent queries as learnable embeddings with learnable reference points
spread over the range (DAB-DETR; ``agent_query_init = "learned"``, every variant's default).
Such queries need tens of epochs before a query learns to find the object near its reference:
the embedded default model, trained for 76 minutes of a 2-core CPU that way, does not detect
(mAP 0.002). With ``agent_query_init = "proposals"``, a dense head on the sensor tokens scores
every token for each class and predicts the offset from the token's depth-based 3D point to the
centre of the object it sees; the top-``num_agent_queries`` tokens give the agent queries their
reference points (point + offset) and add their projected features to the learned content, as
two-stage Deformable DETR and DINO's query selection do. The head is trained by
``proposal_cls`` and ``proposal_offset`` in ``drivemamba.train.losses``.

Measured with the default model's recipe (nano, 3200 steps, the same data and seed): the dense
head learns to rank tokens on objects first, but its centres are metres off (the token depth's
error), the decoder's class head still collapsed to one score for every query, and the result
was no better (mAP 0.000, NDS 0.047, L2 1.234 m, collisions 0.85%, closed-loop Driving Score
40.81, against 0.002, 0.050, 1.195 m, 0.90% and 42.06 for learned queries), so the default
model keeps the paper's queries and this stays an option.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from drivemamba.core.config import DriveMambaConfig
from drivemamba.model.heads import FOCAL_PRIOR_BIAS, clamp_inside, mlp_head

# The offsets run to a few metres (half an object, plus the depth's error): raw head outputs are
# O(1), so they are in units of 2 m.
OFFSET_SCALE_M = 2.0


class AgentProposals(nn.Module):
    """Scores, centre offsets and top-K selection over the sensor tokens."""

    def __init__(self, cfg: DriveMambaConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dim
        self.cls = mlp_head(c, len(cfg.detection_classes))
        self.offset = mlp_head(c, 2)
        self.content = nn.Sequential(nn.LayerNorm(c), nn.Linear(c, c))
        with torch.no_grad():
            self.cls[-1].bias.fill_(FOCAL_PRIOR_BIAS)
            self.offset[-1].weight.mul_(0.1)
            self.offset[-1].bias.zero_()

    def forward(self, tokens: Tensor, pos: Tensor, points: Tensor) -> dict[str, Tensor]:
        """tokens, pos [B, G, C] (sensor tokens and their position embedding), points [B, G, 3]
        (their 3D points, ego frame) -> ``logits`` [B, G, classes] and ``offsets`` [B, G, 2]
        (metres) of every token; of the top-K tokens by best class score, ``index`` [B, K],
        ``reference`` [B, K, 2] (point + offset, detached, inside the detection range) and
        ``content`` [B, K, C] (their projected features)."""
        cfg = self.cfg
        features = tokens + pos
        logits = self.cls(features)
        offsets = self.offset(features) * OFFSET_SCALE_M
        index = logits.detach().amax(dim=-1).topk(cfg.num_agent_queries, dim=1).indices  # [B, K]
        centre = (points[..., :2] + offsets).detach()
        reference = centre.gather(1, index.unsqueeze(-1).expand(-1, -1, 2))
        reference = clamp_inside(reference, cfg.detection_range)
        chosen = tokens.gather(1, index.unsqueeze(-1).expand(-1, -1, tokens.shape[-1]))
        return {
            "logits": logits,
            "offsets": offsets,
            "index": index,
            "reference": reference,
            "content": self.content(chosen),
        }
