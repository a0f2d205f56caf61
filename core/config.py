"""``DriveMambaConfig``: every size, count, range and switch of the model, in one dataclass.

``DriveMambaConfig.variant(name)`` gives the paper's variants (Tab. "architecture": tiny, small,
base, large) and two CPU-sized ones: ``nano`` (the embedded default model) and ``test`` (unit
tests, a fraction of a second per forward).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from drivemamba.core.vocabulary import (
    CAMERAS,
    CAN_BUS_FIELDS,
    COMMANDS,
    DETECTION_CLASSES,
    DETECTION_RANGE,
    MAP_CLASSES,
    MAP_POINTS,
    MAP_RANGE,
    MOTION_STEPS,
    PLAN_STEPS,
)

# Spatial scan choices (the rows of the paper's scan table) and temporal ones.
SPATIAL_SCANS = ("horizontal", "vertical", "horizontal_vertical", "ego_l2g", "trajectory_l2g", "hybrid")
TEMPORAL_SCANS = ("spatial_first", "temporal_first")
# How the agent queries start: "learned" (the paper: learnable embeddings and reference points)
# or "proposals" (chosen from the sensor tokens by a dense head; drivemamba.model.agent_proposals).
AGENT_QUERY_INITS = ("learned", "proposals")
# Where the first block's plan starts: "zero" (every waypoint at the ego's origin) or
# "constant_velocity" (the CAN bus's velocity carried over each 0.5 s step; the blocks refine it).
PLAN_INITS = ("zero", "constant_velocity")
BACKBONES = ("resnet18", "resnet34", "resnet50", "resnet101", "vim_b16", "vit_l16")


@dataclass
class DriveMambaConfig:
    name: str = "custom"
    # input
    image_height: int = 256
    image_width: int = 704
    cameras: tuple[str, ...] = CAMERAS
    backbone: str = "resnet50"
    stride: int = 16  # image pixels per sensor token
    # decoder
    embed_dim: int = 256  # C
    num_layers: int = 3  # decoder blocks
    d_state: int = 16
    d_conv: int = 4
    expand: int = 2
    ffn_ratio: int = 4  # feed-forward width / C after each block's layers (0: none)
    # task tokens
    num_agent_queries: int = 900
    agent_query_init: str = "learned"
    plan_init: str = "zero"
    num_map_instances: int = 125
    map_points: int = MAP_POINTS  # point-level map queries per instance
    num_waypoints: int = PLAN_STEPS  # planning steps (and waypoint tokens), 0.5 s apart
    motion_modes: int = 6
    motion_steps: int = MOTION_STEPS  # 0.5 s apart
    detection_classes: tuple[str, ...] = DETECTION_CLASSES
    map_classes: tuple[str, ...] = MAP_CLASSES
    num_commands: int = len(COMMANDS)
    can_bus_dim: int = len(CAN_BUS_FIELDS)
    # memory (StreamPETR): T frames x top-K agent queries
    memory_frames: int = 4
    memory_topk: int = 256
    # geometry (ego frame, metres)
    detection_range: tuple[float, float, float, float] = DETECTION_RANGE  # x_min, x_max, y_min, y_max
    map_range: tuple[float, float, float, float] = MAP_RANGE
    z_range: tuple[float, float] = (-5.0, 3.0)
    depth_range: tuple[float, float] = (1.0, 60.0)
    depth_bins: int = 64
    bev_grid: int = 50  # cells per side for serialisation
    # the range (x_min, x_max, y_min, y_max) that grid covers; None: map_range, the paper's
    # 60 m x 30 m perception range. Tokens outside it clamp to the border cells.
    scan_range: tuple[float, float, float, float] | None = None
    trajectory_points: int = 30  # waypoints interpolated for the trajectory-centric scan
    # scans and ablations (the paper's scan and design tables)
    spatial_scan: str = "hybrid"
    temporal_scan: str = "spatial_first"
    use_vcl: bool = True  # view correspondence learning
    use_trm: bool = True  # task relation modelling
    use_ltf: bool = True  # long-term temporal fusion
    iterative_refinement: bool = True
    residual_learning: bool = True
    scan_backend: str = "auto"
    extra: dict = field(default_factory=dict)  # free-form notes carried into checkpoints and exports

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.detection_classes = tuple(self.detection_classes)
        self.map_classes = tuple(self.map_classes)
        for name in ("detection_range", "map_range", "z_range", "depth_range"):
            setattr(self, name, tuple(float(v) for v in getattr(self, name)))
        if self.scan_range is not None:
            self.scan_range = tuple(float(v) for v in self.scan_range)
        if self.spatial_scan not in SPATIAL_SCANS:
            raise ValueError(f"spatial_scan must be one of {SPATIAL_SCANS}, got {self.spatial_scan!r}")
        if self.temporal_scan not in TEMPORAL_SCANS:
            raise ValueError(f"temporal_scan must be one of {TEMPORAL_SCANS}, got {self.temporal_scan!r}")
        if self.backbone not in BACKBONES and not self.backbone.startswith("timm:"):
            raise ValueError(f"backbone must be one of {BACKBONES} or 'timm:<model name>', got {self.backbone!r}")
        if self.image_height % 32 or self.image_width % 32:
            raise ValueError("image height and width must be multiples of 32")
        if self.agent_query_init not in AGENT_QUERY_INITS:
            raise ValueError(f"agent_query_init must be one of {AGENT_QUERY_INITS}, got {self.agent_query_init!r}")
        if self.agent_query_init == "proposals" and self.num_agent_queries > self.num_sensor_tokens:
            raise ValueError(
                f"agent_query_init='proposals' chooses {self.num_agent_queries} agent queries from "
                f"{self.num_sensor_tokens} sensor tokens: use fewer queries or more tokens"
            )
        if self.plan_init not in PLAN_INITS:
            raise ValueError(f"plan_init must be one of {PLAN_INITS}, got {self.plan_init!r}")
        if self.memory_topk > self.num_agent_queries:
            raise ValueError("memory_topk cannot exceed num_agent_queries")

    # derived sizes
    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    @property
    def feature_height(self) -> int:
        return self.image_height // self.stride

    @property
    def feature_width(self) -> int:
        return self.image_width // self.stride

    @property
    def num_sensor_tokens(self) -> int:
        return self.num_cameras * self.feature_height * self.feature_width

    @property
    def bev_scan_range(self) -> tuple[float, float, float, float]:
        """The range of the serialisation grid: scan_range, or map_range when it is None."""
        return self.map_range if self.scan_range is None else self.scan_range

    @property
    def num_map_queries(self) -> int:
        return self.num_map_instances * self.map_points

    @property
    def memory_slots(self) -> int:
        return self.memory_frames * self.memory_topk

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, values: dict) -> DriveMambaConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - names
        if unknown:
            raise ValueError(f"unknown config fields: {sorted(unknown)}")
        return cls(**values)

    @classmethod
    def variant(cls, name: str, **overrides) -> DriveMambaConfig:
        """The named variant, with any field overridden."""
        if name not in VARIANTS:
            raise ValueError(f"unknown variant {name!r}; choose from {', '.join(VARIANTS)}")
        return cls(**(VARIANTS[name] | {"name": name} | overrides))


# The paper's Tab. "architecture" (tiny, small, base, large) and the CPU-sized variants.
# base: VMamba-B/16 is not available as a maintained package; a Vision-Mamba-style bidirectional
# backbone of similar size (24 B-Mamba blocks, width 768, patch 16) stands in ("vim_b16").
VARIANTS: dict[str, dict] = {
    "tiny": dict(num_layers=3, embed_dim=256, backbone="resnet50", image_height=256, image_width=704),
    "small": dict(num_layers=6, embed_dim=256, backbone="resnet50", image_height=384, image_width=1056),
    "base": dict(num_layers=6, embed_dim=512, backbone="vim_b16", image_height=384, image_width=1056),
    "large": dict(num_layers=12, embed_dim=768, backbone="vit_l16", image_height=512, image_width=1408),
    # nano: the embedded default; MobileNetV3-Small keeps the backbone ~13x cheaper than
    # ResNet-18 on the CPU and the whole model a few MB.
    "nano": dict(
        num_layers=2,
        embed_dim=128,
        backbone="timm:mobilenetv3_small_100",
        image_height=128,
        image_width=352,
        num_agent_queries=300,
        num_map_instances=30,
        map_points=20,
        memory_frames=4,
        memory_topk=64,
        depth_bins=32,
        plan_init="constant_velocity",
        scan_range=(-51.2, 51.2, -51.2, 51.2),
    ),
    "test": dict(
        num_layers=2,
        embed_dim=32,
        backbone="resnet18",
        image_height=64,
        image_width=160,
        num_agent_queries=24,
        num_map_instances=4,
        map_points=5,
        memory_frames=2,
        memory_topk=8,
        depth_bins=8,
        d_state=8,
        bev_grid=10,
        trajectory_points=10,
    ),
}
