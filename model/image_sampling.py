"""Agent queries read the image where they stand (``agent_image_sampling``), an option.

The paper's agent queries learn what an object is only through the view-correspondence scan:
the B-Mamba layer that runs them in one sequence with the sensor tokens, ordered by BEV cell.
Trained for 93 minutes of a 2-core CPU, that reading does not generalise: a denoising query put
0.5 m from a truck, a bus or a pedestrian still answers "car", with a car's size, though a linear
probe names the class from the sensor tokens that see the object (README, "The default model").

With ``agent_image_sampling``, each decoder block first adds to every agent query the image
features at its reference, as DETR3D reads its queries' features: the reference (x, y) is lifted
to a few heights above the ground (``SAMPLE_HEIGHTS_M``), projected into every camera with K and
the extrinsics, the stride-16 feature map is sampled bilinearly there, and the samples that fall
inside an image in front of its camera are averaged, then normalised and projected into the
query. It is a gather at a point, not attention: no query reads another, and a reference that
no camera sees adds nothing. Every variant keeps it off. Measured with the default model's
recipe (README, "The default model"): the denoising queries get the sizes of small objects right
and name 55% of pedestrians (0% without; trucks and buses are still "car", most barriers
"traffic_cone"), but detection moves little (mAP 0.006, NDS 0.081 against 0.005 and 0.064:
the agent queries' boxes rarely land on the objects, README) and the run took 139 minutes on
that day's machine, over the default model's 90-minute budget, so the default model does not
use it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from drivemamba.model.config import DriveMambaConfig
from drivemamba.model.geometry import invert_rigid, transform_points

# Heights above the ground (ego frame, metres) at which a reference is looked for: low objects
# (barriers, cones), a car's body and a bus's or truck's side.
SAMPLE_HEIGHTS_M = (0.25, 1.0, 2.0)
# A point must be this far in front of a camera (metres) to be projected into it.
MIN_CAMERA_DEPTH_M = 0.5


def sample_image_features(
    xy: Tensor,
    features: Tensor,
    intrinsics: Tensor,
    cam_to_ego: Tensor,
    image_size: tuple[int, int],
    heights: tuple[float, ...] = SAMPLE_HEIGHTS_M,
) -> tuple[Tensor, Tensor]:
    """Points ``xy`` [B, N, 2] (ego frame, metres), feature maps [B, Ncam, C, h, w] covering
    images of ``image_size`` (height, width) pixels, K [B, Ncam, 3, 3] and camera-to-ego
    [B, Ncam, 4, 4] -> the mean feature over the cameras and ``heights`` that see each point
    [B, N, C] and how many did [B, N] (0: no camera sees it; its feature is zero)."""
    batch, n_cam, channels = features.shape[:3]
    n_points, n_heights = xy.shape[1], len(heights)
    z = xy.new_tensor(heights).view(1, 1, -1, 1).expand(batch, n_points, -1, 1)
    points = torch.cat([xy.unsqueeze(2).expand(-1, -1, n_heights, -1), z], dim=-1)  # [B, N, H, 3]
    points = points.reshape(batch, 1, n_points * n_heights, 3).expand(-1, n_cam, -1, -1)
    in_camera = transform_points(invert_rigid(cam_to_ego), points)  # [B, Ncam, N*H, 3]
    pixels = in_camera @ intrinsics.transpose(-1, -2)
    depth = pixels[..., 2]
    uv = pixels[..., :2] / depth.clamp(min=MIN_CAMERA_DEPTH_M).unsqueeze(-1)
    height, width = image_size
    # grid_sample's [-1, 1] spans the image's outer pixel edges (align_corners=False), which is
    # where the stride-16 feature map's cells lie too
    grid = torch.stack([2 * uv[..., 0] / width - 1, 2 * uv[..., 1] / height - 1], dim=-1)
    seen = (depth > MIN_CAMERA_DEPTH_M) & (grid.abs() <= 1).all(dim=-1)  # [B, Ncam, N*H]
    sampled = F.grid_sample(
        features.flatten(0, 1),
        grid.flatten(0, 1).unsqueeze(2),  # [B*Ncam, N*H, 1, 2]
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    )  # [B*Ncam, C, N*H, 1]
    sampled = sampled.view(batch, n_cam, channels, n_points, n_heights)
    weight = seen.view(batch, n_cam, 1, n_points, n_heights).to(sampled.dtype)
    count = weight.sum(dim=(1, 4))  # [B, 1, N]
    mean = (sampled * weight).sum(dim=(1, 4)) / count.clamp(min=1)  # [B, C, N]
    return mean.transpose(1, 2), count.squeeze(1)


class ImageSampling(nn.Module):
    """One decoder block's read of the image features at the agent queries' references."""

    def __init__(self, cfg: DriveMambaConfig) -> None:
        super().__init__()
        self.image_size = (cfg.image_height, cfg.image_width)
        self.norm = nn.LayerNorm(cfg.embed_dim)
        self.project = nn.Linear(cfg.embed_dim, cfg.embed_dim)

    def forward(self, queries: Tensor, xy: Tensor, sensor: dict[str, Tensor]) -> Tensor:
        """Agent queries [B, N, C] at references ``xy`` [B, N, 2] -> the queries with what the
        cameras see there added (unchanged where no camera sees the reference)."""
        features, seen = sample_image_features(
            xy, sensor["feature_maps"], sensor["intrinsics"], sensor["cam_to_ego"], self.image_size
        )
        return queries + self.project(self.norm(features)) * (seen > 0).unsqueeze(-1).to(queries.dtype)
