"""DriveMamba: image and task tokens through the unified Mamba decoder to every task's outputs.

One call processes one frame of a batch of streams::

    state = model.initial_state(batch_size)
    outputs, state = model(frame, state)           # names and shapes: drivemamba.core.contract

The frame's images become sensor tokens with depth-based 3D points (``image_tokens``); the task
tokens are learnable agent and point-level map queries with reference points spread over the
range (or agent queries chosen from the sensor tokens: ``agent_proposals``), an ego query from
the standardised CAN bus (Linear + ReLU) and waypoint tokens at the first block's plan: the
origin, or (``plan_init = "constant_velocity"``, the nano model) the CAN bus's velocity held
for 3 s, so that even the first block's trajectory-centric scan follows a real path and the
planner learns a correction to it. Each decoder block runs three B-Mamba layers, each on its
own serialised sequence (joint modelling):

1. view correspondence learning (VCL): task tokens with the sensor tokens;
2. long-term temporal fusion (LTF): task tokens with the memory's tokens (MLN-conditioned);
3. task relation modelling (TRM): the task tokens alone;

then the block's heads predict from the task tokens (plus their position embedding: residual
learning), and the refined reference points give the next block's positions, embeddings and
scan orders (iterative refinement). After the last block the top-K agent queries go into the
memory. The order VCL -> LTF -> TRM (the paper lists the three without fixing one) lets the
relation layer see queries that already hold temporal evidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from drivemamba.core.config import DriveMambaConfig
from drivemamba.core.contract import check, frame_spec, state_spec
from drivemamba.core.vocabulary import CAN_BUS_FIELDS, PLAN_STEP_S
from drivemamba.model import memory as memory_ops
from drivemamba.model import scan_orders
from drivemamba.model.agent_proposals import AgentProposals
from drivemamba.model.bimamba import BiMambaBlock
from drivemamba.model.embeddings import AGENT, EGO, MAP, SENSOR, PositionEmbedding
from drivemamba.model.heads import TaskHeads, from_unit
from drivemamba.model.image_tokens import ImageTokenizer
from drivemamba.model.profiling import section


def _spatial_orders(cfg: DriveMambaConfig, block: int) -> tuple[str, str]:
    """(VCL order, TRM order) of a block for the configured spatial scan (the paper's scan table)."""
    alternating = "horizontal" if block % 2 == 0 else "vertical"
    if cfg.spatial_scan == "hybrid":
        return alternating, "trajectory_l2g"
    if cfg.spatial_scan == "horizontal_vertical":
        return alternating, alternating
    return cfg.spatial_scan, cfg.spatial_scan


class DecoderBlock(nn.Module):
    """One block of the unified decoder: VCL, LTF and TRM B-Mamba layers and the task heads."""

    def __init__(self, cfg: DriveMambaConfig, index: int) -> None:
        super().__init__()
        self.cfg, self.index = cfg, index
        self.vcl_order, self.trm_order = _spatial_orders(cfg, index)
        # the BEV grid every cell-based order of this block serialises on
        self.grid = scan_orders.BevGrid(cfg.bev_grid, cfg.bev_grid, *cfg.bev_scan_range)
        n_layers = 3 * cfg.num_layers  # Mamba's out_proj rescaling counts every residual layer

        def layer() -> BiMambaBlock:
            return BiMambaBlock(
                cfg.embed_dim,
                n_layers=n_layers,
                backend=cfg.scan_backend,
                d_state=cfg.d_state,
                d_conv=cfg.d_conv,
                expand=cfg.expand,
            )

        self.vcl = layer() if cfg.use_vcl else None
        self.ltf = layer() if cfg.use_ltf else None
        self.trm = layer() if cfg.use_trm else None
        # Our choices where the paper is silent (they also bring the parameter counts to the
        # paper's, about 2.7M per block at width 256): each block recomputes its task position
        # embedding from the refined references with its own projection (DriveTransformer), and
        # ends with a feed-forward layer on the task tokens, as decoder layers usually do.
        self.position = PositionEmbedding(cfg.embed_dim, cfg.detection_range)
        self.ffn_norm = nn.LayerNorm(cfg.embed_dim)
        self.ffn = (
            nn.Sequential(
                nn.Linear(cfg.embed_dim, cfg.ffn_ratio * cfg.embed_dim),
                nn.GELU(),
                nn.Linear(cfg.ffn_ratio * cfg.embed_dim, cfg.embed_dim),
            )
            if cfg.ffn_ratio
            else None
        )
        self.heads = TaskHeads(cfg)

    def _scan(
        self, name: str, layer: BiMambaBlock, tokens: Tensor, pos: Tensor, perm: Tensor, valid: Tensor | None
    ) -> Tensor:
        """Run ``layer`` on the tokens in the order ``perm`` and put the outputs back in place."""
        with section("serialisation"):
            tokens, pos = scan_orders.apply_order(tokens, perm), scan_orders.apply_order(pos, perm)
            valid = None if valid is None else scan_orders.apply_order(valid, perm)
        with section(name):
            out = layer(tokens, valid, pos)
        with section("serialisation"):
            return scan_orders.undo_order(out, perm)

    def forward(
        self,
        task: Tensor,
        task_pos: Tensor,
        task_xy: Tensor,
        waypoint_xy: Tensor,
        sensor: dict[str, Tensor],
        memory: dict[str, Tensor] | None,
    ) -> Tensor:
        """task [B, Nt, C] content, task_pos [B, Nt, C], task_xy [B, Nt, 2] (detached references),
        waypoint_xy [B, Tw, 2] (the current plan); returns the updated task tokens."""
        cfg, n_task = self.cfg, task.shape[1]
        n_interp = cfg.trajectory_points
        if self.vcl is not None:
            task = self._view_correspondence(task, task_pos, task_xy, waypoint_xy, sensor)
        if self.ltf is not None and memory is not None:
            with section("serialisation"):
                tokens = torch.cat([task, memory["content"]], dim=1)
                pos = torch.cat([task_pos, memory["pos"]], dim=1)
                xy = torch.cat([task_xy, memory["position"][..., :2]], dim=1)
                valid = torch.cat([torch.ones_like(task[..., 0], dtype=torch.bool), memory["valid"]], dim=1)
                frame = torch.cat([torch.zeros_like(task[..., 0], dtype=torch.long), memory["frame"]], dim=1)
                perm = scan_orders.scan_order(cfg.temporal_scan, xy, valid, frame=frame, grid=self.grid)
            task = self._scan("ltf", self.ltf, tokens, pos, perm, valid)[:, :n_task]
        if self.trm is not None:
            with section("serialisation"):
                perm = scan_orders.scan_order(
                    self.trm_order, task_xy, waypoints=waypoint_xy, grid=self.grid, n_interp=n_interp
                )
            task = self._scan("trm", self.trm, task, task_pos, perm, None)
        return self._feed_forward(task, task_pos)

    def denoise(
        self, queries: Tensor, pos: Tensor, xy: Tensor, waypoint_xy: Tensor, sensor: dict[str, Tensor]
    ) -> Tensor:
        """Training only: the denoising agent queries [B, Nd, C] (position embedding ``pos``,
        references ``xy`` [B, Nd, 2], detached) through this block's VCL layer and FFN, in a
        sequence of their own with the sensor tokens. A B-Mamba layer has no attention mask: in
        the task tokens' sequence the real queries would read the denoising queries, which sit
        at ground-truth boxes. Here they read the sensor tokens as a real query does, and no
        real query reads them."""
        if self.vcl is not None:
            queries = self._view_correspondence(queries, pos, xy, waypoint_xy, sensor)
        return self._feed_forward(queries, pos)

    def _view_correspondence(
        self, task: Tensor, task_pos: Tensor, task_xy: Tensor, waypoint_xy: Tensor, sensor: dict[str, Tensor]
    ) -> Tensor:
        """The VCL layer: the task tokens serialised with the sensor tokens by BEV position;
        returns the updated task tokens (the sensor tokens' outputs are not kept)."""
        cfg, n_task = self.cfg, task.shape[1]
        with section("serialisation"):
            tokens = torch.cat([task, sensor["tokens"]], dim=1)
            pos = torch.cat([task_pos, sensor["pos"]], dim=1)
            xy = torch.cat([task_xy, sensor["points"][..., :2]], dim=1)
            perm = scan_orders.scan_order(
                self.vcl_order, xy, waypoints=waypoint_xy, grid=self.grid, n_interp=cfg.trajectory_points
            )
        return self._scan("vcl", self.vcl, tokens, pos, perm, None)[:, :n_task]

    def _feed_forward(self, task: Tensor, task_pos: Tensor) -> Tensor:
        if self.ffn is None:
            return task
        with section("ffn"):
            return task + self.ffn(self.ffn_norm(task + task_pos))


@dataclass(frozen=True)
class TaskGroups:
    """Where each task's tokens sit in the task sequence, in this order: the agent queries, the
    point-level map queries, the ego query and the waypoint tokens."""

    agents: slice
    maps: slice
    ego: slice
    waypoints: slice

    @classmethod
    def of(cls, cfg: DriveMambaConfig) -> TaskGroups:
        na, nm = cfg.num_agent_queries, cfg.num_map_queries
        return cls(slice(0, na), slice(na, na + nm), slice(na + nm, na + nm + 1), slice(na + nm + 1, None))

    def split(self, tokens: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """[B, Nt, ...] -> the agents', the map's, the ego's and the waypoints' tokens."""
        return tokens[:, self.agents], tokens[:, self.maps], tokens[:, self.ego], tokens[:, self.waypoints]


class DriveMamba(nn.Module):
    """The whole model; see the module docstring."""

    def __init__(self, cfg: DriveMambaConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dim
        self.image_tokens = ImageTokenizer(cfg)
        self.position = PositionEmbedding(c, cfg.detection_range)
        self.agent_queries = nn.Parameter(torch.randn(cfg.num_agent_queries, c) * 0.02)
        self.map_queries = nn.Parameter(torch.randn(cfg.num_map_queries, c) * 0.02)
        self.waypoint_queries = nn.Parameter(torch.randn(cfg.num_waypoints, c) * 0.02)
        # Reference points, learnable, spread uniformly over each range (unit coordinates); or,
        # for the agents, chosen from the sensor tokens (agent_query_init = "proposals").
        if cfg.agent_query_init == "proposals":
            self.agent_proposals = AgentProposals(cfg)
        else:
            self.agent_ref = nn.Parameter(torch.rand(cfg.num_agent_queries, 2))
        self.map_ref = nn.Parameter(torch.rand(cfg.num_map_queries, 2))
        self.ego_query = nn.Sequential(nn.Linear(cfg.can_bus_dim, c), nn.ReLU())
        # The CAN bus is standardised before the paper's Linear + ReLU. Raw, a speed of 0-30 m/s
        # mostly scales one direction of the ego query, and every LayerNorm after it (the
        # pre-norm Mamba layers, the heads) divides scale away: the planner could hardly see
        # the ego's speed. The trainer sets these from its training data (saved with the
        # weights); identity until then.
        self.register_buffer("can_bus_mean", torch.zeros(cfg.can_bus_dim))
        self.register_buffer("can_bus_std", torch.ones(cfg.can_bus_dim))
        self.memory_content_norm = memory_ops.MotionLayerNorm(c)
        self.memory_pos_norm = memory_ops.MotionLayerNorm(c)
        self.blocks = nn.ModuleList(DecoderBlock(cfg, i) for i in range(cfg.num_layers))
        self.groups = TaskGroups.of(cfg)
        task_ids = [AGENT] * cfg.num_agent_queries + [MAP] * cfg.num_map_queries + [EGO] * (1 + cfg.num_waypoints)
        self.register_buffer("task_ids", torch.tensor(task_ids), persistent=False)

    def set_can_bus_statistics(self, mean: Tensor, std: Tensor) -> None:
        """The per-field mean and standard deviation [can_bus_dim] that standardise the CAN bus."""
        if mean.shape != self.can_bus_mean.shape or std.shape != self.can_bus_std.shape or not (std > 0).all():
            raise ValueError(f"CAN bus statistics must be [{self.cfg.can_bus_dim}] with a positive std")
        self.can_bus_mean.copy_(mean)
        self.can_bus_std.copy_(std)

    def initial_state(self, batch_size: int, device: torch.device | str | None = None) -> dict[str, Tensor]:
        """Empty memory for ``batch_size`` new streams."""
        return memory_ops.empty_state(self.cfg, batch_size, device or self.agent_queries.device)

    def _memory_tokens(self, state: dict[str, Tensor], frame: dict[str, Tensor]) -> dict[str, Tensor]:
        """The memory in the current frame, with MLN-conditioned content and position embedding."""
        memory = memory_ops.memory_in_current_frame(state, frame["ego_to_global"], frame["time_delta"], self.cfg)
        agent_task = torch.full_like(memory["frame"][0], AGENT)
        memory_pos = self.position(memory["position"][..., :2], memory["age"], agent_task)
        memory["pos"] = self.memory_pos_norm(memory_pos, memory["motion"])
        memory["content"] = self.memory_content_norm(state["memory_embedding"], memory["motion"])
        return memory

    def _initial_plan(self, can_bus: Tensor) -> Tensor:
        """The first block's plan reference [B, n_commands, Tw, 2] (metres, ego frame): the origin,
        or the CAN bus's velocity held for each 0.5 s step (``plan_init``), for every command."""
        cfg = self.cfg
        batch = can_bus.shape[0]
        if cfg.plan_init == "zero":
            return can_bus.new_zeros(batch, cfg.num_commands, cfg.num_waypoints, 2)
        velocity = can_bus[:, [CAN_BUS_FIELDS.index("velocity_x"), CAN_BUS_FIELDS.index("velocity_y")]]
        times = PLAN_STEP_S * torch.arange(1, cfg.num_waypoints + 1, device=can_bus.device, dtype=can_bus.dtype)
        plan = velocity[:, None, :] * times[None, :, None]  # [B, Tw, 2]
        return plan.unsqueeze(1).expand(-1, cfg.num_commands, -1, -1)

    def _sensor_tokens(self, frame: dict[str, Tensor]) -> dict[str, Tensor]:
        """The frame's sensor tokens, their 3D points and depth (``ImageTokenizer``), with their
        position embedding (the BEV position of the depth-based point) and the calibration."""
        image = self.image_tokens(frame["images"], frame["intrinsics"], frame["cam_to_ego"])
        with section("embeddings"):
            sensor_xy = image["points"][..., :2]
            sensor_task = torch.full_like(sensor_xy[0, :, 0], SENSOR, dtype=torch.long)
            image["pos"] = self.position(sensor_xy, torch.zeros_like(sensor_xy[..., 0]), sensor_task)
        image["intrinsics"], image["cam_to_ego"] = frame["intrinsics"], frame["cam_to_ego"]
        return image

    def _task_tokens(
        self, frame: dict[str, Tensor], image: dict[str, Tensor]
    ) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor] | None]:
        """The task tokens' content [B, Nt, C] in ``TaskGroups`` order, the agents' and map's
        initial references (metres), and the proposals (``agent_query_init = "proposals"``)."""
        cfg, batch = self.cfg, frame["can_bus"].shape[0]
        agent_content, proposals = self.agent_queries.expand(batch, -1, -1), None
        if cfg.agent_query_init == "proposals":
            with section("proposals"):
                proposals = self.agent_proposals(image["tokens"], image["pos"], image["points"])
            agent_content = agent_content + proposals["content"]
            agent_ref = proposals["reference"]
        else:
            agent_ref = from_unit(self.agent_ref.clamp(0, 1), cfg.detection_range).expand(batch, -1, -1)
        can_bus = (frame["can_bus"] - self.can_bus_mean) / self.can_bus_std
        ego = self.ego_query(can_bus).unsqueeze(1)  # [B, 1, C]
        maps, waypoints = self.map_queries.expand(batch, -1, -1), self.waypoint_queries.expand(batch, -1, -1)
        task = torch.cat([agent_content, maps, ego, waypoints], dim=1)
        map_ref = from_unit(self.map_ref.clamp(0, 1), cfg.map_range).expand(batch, -1, -1)
        return task, agent_ref, map_ref, proposals

    def forward(
        self, frame: dict[str, Tensor], state: dict[str, Tensor], denoise_ref: Tensor | None = None
    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """One frame for every stream of the batch -> (outputs, new state). ``denoise_ref``
        [B, Nd, 2] (metres, ego frame; training only) adds query denoising: agent queries started
        at those references (noised ground-truth centres, ``drivemamba.train.denoising``) go
        through every block beside the real ones and give ``block{i}.dn_boxes`` and
        ``block{i}.dn_logits``; the real outputs do not depend on them."""
        cfg = self.cfg
        batch = check(frame, frame_spec(cfg), "frame")
        if check(state, state_spec(cfg), "state") != batch:
            raise ValueError("frame and state have different batch sizes")
        if denoise_ref is not None and (denoise_ref.dim() != 3 or denoise_ref.shape[::2] != (batch, 2)):
            raise ValueError(f"denoise_ref must be [{batch}, Nd, 2], got {list(denoise_ref.shape)}")
        command = frame["command"].clamp(0, cfg.num_commands - 1)
        image = self._sensor_tokens(frame)
        # the memory seen from this frame, MLN-conditioned on motion (content and positions separately)
        memory = None
        if cfg.use_ltf:
            with section("memory"):
                memory = self._memory_tokens(state, frame)
        task, agent_ref, map_ref, proposals = self._task_tokens(frame, image)
        plan_ref = self._initial_plan(frame["can_bus"])
        initial_refs = (agent_ref, map_ref, plan_ref)
        if denoise_ref is not None:
            # Denoising queries start as the mean agent query: a query that knows only where it is.
            dn_ref = denoise_ref.detach()
            dn = self.agent_queries.mean(dim=0).expand(batch, dn_ref.shape[1], -1)
            dn_task = self.task_ids[:1].expand(dn_ref.shape[1])

        outputs: dict[str, Tensor] = {}
        for i, block in enumerate(self.blocks):
            waypoint_xy = plan_ref.gather(1, command.view(-1, 1, 1, 1).expand(-1, 1, cfg.num_waypoints, 2)).squeeze(1)
            ego_xy = agent_ref.new_zeros(batch, 1, 2)  # the ego query sits at the origin
            task_xy = torch.cat([agent_ref, map_ref, ego_xy, waypoint_xy], dim=1).detach()  # TaskGroups' order
            with section("embeddings"):
                task_pos = block.position(task_xy, torch.zeros_like(task_xy[..., 0]), self.task_ids)
            task = block(task, task_pos, task_xy, waypoint_xy.detach(), image, memory)
            head_in = task + task_pos if cfg.residual_learning else task
            refs = (agent_ref, map_ref, plan_ref) if cfg.iterative_refinement else initial_refs
            # The initial references are learnable (they learn through the first block's boxes);
            # refined ones were detached above.
            with section("heads"):
                pred = block.heads(*self.groups.split(head_in), *refs, command)
            if denoise_ref is not None:
                dn_pos = block.position(dn_ref, torch.zeros_like(dn_ref[..., 0]), dn_task)
                dn = block.denoise(dn, dn_pos, dn_ref, waypoint_xy.detach(), image)
                dn_boxes, dn_logits = block.heads.detect(dn + dn_pos if cfg.residual_learning else dn, dn_ref)
                pred["dn_boxes"], pred["dn_logits"] = dn_boxes, dn_logits
                if cfg.iterative_refinement:
                    dn_ref = dn_boxes[..., :2].detach()
            if cfg.iterative_refinement:
                agent_ref = pred["boxes"][..., :2].detach()
                map_ref = pred["map_points"].flatten(1, 2).detach()
                plan_ref = pred["plan"].detach()
            if self.training:
                outputs.update({f"block{i}.{k}": v for k, v in pred.items()})

        outputs.update(pred)
        outputs["depth"] = image["depth"]
        if self.training:
            outputs["depth_logits"] = image["depth_logits"]
            # each token's camera ray: the losses place tokens at their ground-truth depth
            outputs["sensor_origins"], outputs["sensor_rays"] = image["origins"], image["rays"]
            if proposals is not None:
                outputs["proposal_logits"] = proposals["logits"]
                outputs["proposal_offsets"] = proposals["offsets"]
                outputs["sensor_points"] = image["points"].detach()

        with section("memory"):
            scores = pred["agent_logits"].sigmoid().amax(dim=-1)
            agents = task[:, self.groups.agents]
            new_state = memory_ops.push(
                state, agents, scores, pred["boxes"], frame["ego_to_global"], frame["time_delta"], cfg
            )
        return outputs, new_state


def example_frame(cfg: DriveMambaConfig, batch_size: int = 1, seed: int = 0) -> dict[str, Tensor]:
    """A valid frame: random images, the default six-camera rig, a plausible pose and CAN bus."""
    import numpy as np

    from drivemamba.core.rig import camera_rig

    g = torch.Generator().manual_seed(seed)
    rig = {cam.name: cam for cam in camera_rig(cfg.image_width, cfg.image_height)}
    intrinsics = torch.tensor(np.stack([rig[name].intrinsics for name in cfg.cameras]), dtype=torch.float32)
    cam_to_ego = torch.tensor(np.stack([rig[name].cam_to_ego for name in cfg.cameras]), dtype=torch.float32)
    yaw = torch.rand(batch_size, generator=g) * 2 * torch.pi
    pose = torch.eye(4).repeat(batch_size, 1, 1)
    pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0], pose[:, 1, 1] = yaw.cos(), -yaw.sin(), yaw.sin(), yaw.cos()
    pose[:, :2, 3] = torch.rand(batch_size, 2, generator=g) * 400 - 200
    speed = torch.rand(batch_size, generator=g) * 15
    can_bus = torch.zeros(batch_size, cfg.can_bus_dim)
    can_bus[:, 0], can_bus[:, 1] = speed, speed
    return {
        "images": torch.randint(
            0, 256, (batch_size, cfg.num_cameras, 3, cfg.image_height, cfg.image_width), generator=g, dtype=torch.uint8
        ),
        "intrinsics": intrinsics.expand(batch_size, -1, -1, -1).clone(),
        "cam_to_ego": cam_to_ego.expand(batch_size, -1, -1, -1).clone(),
        "ego_to_global": pose,
        "time_delta": torch.full((batch_size,), 0.5),
        "can_bus": can_bus,
        "command": torch.full((batch_size,), 2, dtype=torch.long),
    }
