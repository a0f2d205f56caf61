"""Agent queries reading the image at their references (drivemamba.model.image_sampling)."""

from __future__ import annotations

import numpy as np
import torch

from drivemamba.data.rig import camera_rig
from drivemamba.model.config import DriveMambaConfig
from drivemamba.model.drivemamba import DriveMamba, example_frame
from drivemamba.model.image_sampling import sample_image_features

WIDTH, HEIGHT, STRIDE = 352, 128, 16
HEIGHT_M = 1.0


def coordinate_maps(n_cam: int) -> torch.Tensor:
    """Feature maps [1, Ncam, 3, h, w] whose channels are each cell centre's u and v (pixels)
    and the camera's index: bilinear sampling between cell centres then returns the pixel."""
    h, w = HEIGHT // STRIDE, WIDTH // STRIDE
    v, u = torch.meshgrid(torch.arange(h) * STRIDE + STRIDE / 2, torch.arange(w) * STRIDE + STRIDE / 2, indexing="ij")
    maps = torch.stack([torch.stack([u, v, torch.full_like(u, float(c))]) for c in range(n_cam)])
    return maps.unsqueeze(0).float()


def test_a_point_reads_the_feature_at_its_pixel_in_the_camera_that_sees_it():
    rig = camera_rig(WIDTH, HEIGHT)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-40, 40, size=(400, 2))
    points = np.concatenate([xy, np.full((400, 1), HEIGHT_M)], axis=1)
    intrinsics = torch.tensor(np.stack([c.intrinsics for c in rig]), dtype=torch.float32)[None]
    cam_to_ego = torch.tensor(np.stack([c.cam_to_ego for c in rig]), dtype=torch.float32)[None]
    sampled, count = sample_image_features(
        torch.tensor(xy, dtype=torch.float32)[None],
        coordinate_maps(len(rig)),
        intrinsics,
        cam_to_ego,
        (HEIGHT, WIDTH),
        heights=(HEIGHT_M,),
    )
    # which cameras see each point, by the rig's own projection (numpy, float64)
    seen = []
    for cam in rig:
        uv, depth = cam.project(points)
        inside = (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] <= WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] <= HEIGHT)
        seen.append((inside, uv))
    n_seen = sum(inside.astype(int) for inside, _ in seen)
    margin = STRIDE / 2  # between the outer cell centres, bilinear sampling of a linear map is exact
    checked = 0
    for c, (inside, uv) in enumerate(seen):
        interior = (uv[:, 0] > margin + 0.5) & (uv[:, 0] < WIDTH - margin - 0.5)
        interior &= (uv[:, 1] > margin + 0.5) & (uv[:, 1] < HEIGHT - margin - 0.5)
        only = inside & interior & (n_seen == 1)
        for i in np.flatnonzero(only):
            assert count[0, i] == 1
            np.testing.assert_allclose(sampled[0, i].numpy(), [uv[i, 0], uv[i, 1], c], atol=2e-2)
            checked += 1
    assert checked > 100
    unseen = np.flatnonzero(n_seen == 0)
    assert len(unseen) > 0  # the rig has blind spots near the ego and between some cameras
    assert (count[0, unseen] == 0).all() and (sampled[0, unseen] == 0).all()


def agent_logit_gradient_on_the_neck(sampling: bool) -> torch.Tensor | None:
    """The gradient of the agents' class logits on the neck's first weights, with no
    view-correspondence layer: the sampling is then the agents' only way to the images."""
    cfg = DriveMambaConfig.variant("test", agent_image_sampling=sampling, use_vcl=False)
    torch.manual_seed(0)
    model = DriveMamba(cfg)
    outputs, _ = model(example_frame(cfg), model.initial_state(1))
    outputs["agent_logits"].sum().backward()
    return model.image_tokens.smooth[0][0].weight.grad


def test_the_agent_queries_read_the_images_through_the_sampling():
    assert agent_logit_gradient_on_the_neck(sampling=False) is None
    grad = agent_logit_gradient_on_the_neck(sampling=True)
    assert grad is not None and grad.abs().sum() > 0


def test_the_denoising_queries_read_the_images_too():
    cfg = DriveMambaConfig.variant("test", agent_image_sampling=True, use_vcl=False)
    torch.manual_seed(0)
    model = DriveMamba(cfg)
    frame = example_frame(cfg)
    ahead = torch.tensor([[[8.0, 0.0], [15.0, 3.0]]])
    outputs, _ = model(frame, model.initial_state(1), denoise_ref=ahead)
    other = dict(frame, images=torch.roll(frame["images"], shifts=1, dims=1))  # each camera sees another's image
    changed, _ = model(other, model.initial_state(1), denoise_ref=ahead)
    assert not torch.allclose(outputs["block0.dn_logits"], changed["block0.dn_logits"])
