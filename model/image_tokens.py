"""Image tokenisation: backbone, neck to stride-16 tokens of width C, the depth branch, and each
sensor token's 3D point P = R K^-1 [u d, v d, d] + t (camera to ego; paper, Sec. 3.2).

Backbones come from torchvision and timm (no pretrained weights are downloaded, ever):
ResNet-18/34/50/101 (torchvision) and any timm model with stride-16 and stride-32 features
(``timm:mobilenetv3_small_100`` for the CPU default) feed layers at strides 16 and 32 into a
two-level FPN-style neck; ViT-L/16 is built
from torchvision's ViT encoder for the non-square grid of the camera images. VMamba-B/16 is not
available as a maintained package; ``vim_b16`` stands in for it: a Vision-Mamba-style backbone
of 24 bidirectional Mamba blocks of width 768 on 16 x 16 patches (about VMamba-B's 89M
parameters, but without VMamba's 2D cross-scan).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
import torchvision
from torch import Tensor, nn
from torchvision.models.vision_transformer import Encoder as VitEncoder

from drivemamba.core.config import DriveMambaConfig
from drivemamba.model.bimamba import BiMambaBlock
from drivemamba.model.geometry import invert_intrinsics
from drivemamba.model.profiling import section

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def conv_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU())


class ResNetFeatures(nn.Module):
    """A torchvision ResNet's stride-16 and stride-32 feature maps."""

    def __init__(self, name: str) -> None:
        super().__init__()
        net = getattr(torchvision.models, name)(weights=None)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2)
        self.layer3, self.layer4 = net.layer3, net.layer4
        self.channels = (net.layer3[-1].conv1.in_channels, net.fc.in_features)

    def forward(self, images: Tensor) -> list[Tensor]:
        c4 = self.layer3(self.stem(images))
        return [c4, self.layer4(c4)]


class TimmFeatures(nn.Module):
    """A timm model's stride-16 and stride-32 feature maps (``backbone = "timm:<name>"``), for
    the small CPU backbones torchvision lacks (MobileNetV3, RegNet); created without weights."""

    def __init__(self, name: str) -> None:
        super().__init__()
        import timm

        self.net = timm.create_model(name, pretrained=False, features_only=True, out_indices=(3, 4))
        if self.net.feature_info.reduction() != [16, 32]:
            raise ValueError(f"timm:{name} does not give stride-16 and stride-32 features")
        self.channels = tuple(self.net.feature_info.channels())

    def forward(self, images: Tensor) -> list[Tensor]:
        return self.net(images)


class PatchBackbone(nn.Module):
    """A plain stride-16 backbone: patch embedding, learned positions, then blocks (ViT or Vim)."""

    def __init__(self, kind: str, grid: tuple[int, int]) -> None:
        super().__init__()
        tokens = grid[0] * grid[1]
        self.grid = grid
        if kind == "vit_l16":
            width = 1024
            self.blocks = VitEncoder(
                tokens, num_layers=24, num_heads=16, hidden_dim=width, mlp_dim=4096, dropout=0.0, attention_dropout=0.0
            )
            self.pos = None  # the torchvision encoder adds its own position embedding
        else:  # vim_b16
            width = 768
            self.blocks = nn.Sequential(*[BiMambaBlock(width, n_layers=24) for _ in range(24)])
            self.pos = nn.Parameter(torch.zeros(1, tokens, width))
            nn.init.trunc_normal_(self.pos, std=0.02)
        self.patch = nn.Conv2d(3, width, kernel_size=16, stride=16)
        self.norm = nn.LayerNorm(width)
        self.channels = (width,)

    def forward(self, images: Tensor) -> list[Tensor]:
        x = self.patch(images).flatten(2).transpose(1, 2)  # [N, h*w, width]
        if self.pos is not None:
            x = x + self.pos
        x = self.norm(self.blocks(x))
        return [x.transpose(1, 2).reshape(x.shape[0], -1, *self.grid)]


class ImageTokenizer(nn.Module):
    """Images of all cameras -> sensor tokens [B, G, C], their 3D points [B, G, 3] and depth."""

    def __init__(self, cfg: DriveMambaConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dim
        if cfg.backbone.startswith("resnet"):
            self.backbone = ResNetFeatures(cfg.backbone)
        elif cfg.backbone.startswith("timm:"):
            self.backbone = TimmFeatures(cfg.backbone.removeprefix("timm:"))
        else:
            self.backbone = PatchBackbone(cfg.backbone, (cfg.feature_height, cfg.feature_width))
        self.lateral = nn.ModuleList([nn.Conv2d(ch, c, 1) for ch in self.backbone.channels])
        self.smooth = nn.Sequential(conv_bn_relu(c, c), conv_bn_relu(c, c))
        # Depth branch (as BEVDepth's and 3DPPE's depth nets, smaller): two residual blocks, then
        # a distribution over depth bins; the token's depth is its expectation.
        self.depth_net = nn.Sequential(
            torchvision.models.resnet.BasicBlock(c, c),
            torchvision.models.resnet.BasicBlock(c, c),
            nn.Conv2d(c, cfg.depth_bins, 1),
        )
        lo, hi = cfg.depth_range
        self.register_buffer("depth_centres", torch.linspace(lo, hi, cfg.depth_bins), persistent=False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1) * 255, persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) * 255, persistent=False)
        h, w, s = cfg.feature_height, cfg.feature_width, cfg.stride
        v, u = torch.meshgrid(torch.arange(h) * s + s / 2, torch.arange(w) * s + s / 2, indexing="ij")
        self.register_buffer("pixels", torch.stack([u, v], dim=-1).float(), persistent=False)  # [h, w, 2]

    def features(self, images: Tensor) -> Tensor:
        """[B * Ncam, 3, H, W] uint8 or float 0..255 -> neck features [B * Ncam, C, h, w]."""
        x = (images.float() - self.mean) / self.std
        levels = self.backbone(x)
        out = self.lateral[-1](levels[-1])
        for feat, lateral in zip(reversed(levels[:-1]), reversed(self.lateral[:-1]), strict=True):
            out = lateral(feat) + F.interpolate(out, size=feat.shape[-2:], mode="nearest")
        return self.smooth(out)

    def forward(self, images: Tensor, intrinsics: Tensor, cam_to_ego: Tensor) -> dict[str, Tensor]:
        batch, n_cam = images.shape[:2]
        with section("backbone"):
            feats = self.features(images.flatten(0, 1))  # [B * Ncam, C, h, w]
        with section("depth"):
            return self._depth_and_points(feats, batch, n_cam, intrinsics, cam_to_ego)

    def _depth_and_points(
        self, feats: Tensor, batch: int, n_cam: int, intrinsics: Tensor, cam_to_ego: Tensor
    ) -> dict[str, Tensor]:
        depth_logits = self.depth_net(feats)
        depth_prob = depth_logits.softmax(dim=1)
        depth = (depth_prob * self.depth_centres.view(1, -1, 1, 1)).sum(1)  # [B * Ncam, h, w]
        h, w = feats.shape[-2:]
        depth = depth.view(batch, n_cam, h, w)

        # P_ego = R K^-1 [u d, v d, d] + t, for every token's pixel centre and predicted depth.
        uv1 = torch.cat([self.pixels, torch.ones_like(self.pixels[..., :1])], dim=-1)  # [h, w, 3]
        rays = torch.einsum("bcij,hwj->bchwi", invert_intrinsics(intrinsics), uv1)  # K^-1 [u, v, 1]
        ego_rays = torch.einsum("bcij,bchwj->bchwi", cam_to_ego[..., :3, :3], rays)  # per metre of depth
        origins = cam_to_ego[:, :, None, None, :3, 3].expand_as(ego_rays)
        points = origins + ego_rays * depth.unsqueeze(-1)

        tokens = feats.view(batch, n_cam, -1, h * w).transpose(2, 3).reshape(batch, n_cam * h * w, -1)
        return {
            "tokens": tokens,  # [B, G, C]
            "feature_maps": feats.view(batch, n_cam, -1, h, w),  # the same features, [B, Ncam, C, h, w]
            "points": points.reshape(batch, n_cam * h * w, 3),  # [B, G, 3] ego frame
            "depth": depth,  # [B, Ncam, h, w]
            "depth_logits": depth_logits.view(batch, n_cam, -1, h, w),
            # each token's camera centre and ray (ego frame, per metre of camera depth): a depth d
            # puts it at origin + d * ray (the proposal loss places tokens at their true depth)
            "origins": origins.reshape(batch, n_cam * h * w, 3),
            "rays": ego_rays.reshape(batch, n_cam * h * w, 3),
        }
