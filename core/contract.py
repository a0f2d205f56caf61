"""The model contract: the names, shapes and dtypes of a frame, the memory state and the outputs.

``outputs, new_state = model(frame, state)`` takes and returns plain ``dict[str, Tensor]``s
whose entries are listed here, once (dtypes by name, so that this module needs no torch). They
become the ONNX graph's inputs and outputs, the
server's stored state (safetensors) and the training code's targets. ``B`` is the batch (one
row per stream); every other size comes from the config.

Conventions: the ego frame is x forward, y left, z up, metres, yaw counter-clockwise from x.
Absolute timestamps (float64) stay outside the network: a frame carries ``time_delta``, the
seconds since the stream's previous frame, and the memory keeps each slot's age in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivemamba.core.config import DriveMambaConfig


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[str | int, ...]  # "B" is the batch
    dtype: str  # numpy's and torch's name of it: "uint8", "float32", "int64", "bool"
    doc: str

    def concrete_shape(self, batch_size: int) -> tuple[int, ...]:
        return tuple(batch_size if s == "B" else s for s in self.shape)


def frame_spec(cfg: DriveMambaConfig) -> list[TensorSpec]:
    """One frame of a batch of streams."""
    n, h, w = cfg.num_cameras, cfg.image_height, cfg.image_width
    return [
        TensorSpec("images", ("B", n, 3, h, w), "uint8", f"RGB, cameras in the order {', '.join(cfg.cameras)}"),
        TensorSpec("intrinsics", ("B", n, 3, 3), "float32", "K of each camera, for the image size above"),
        TensorSpec("cam_to_ego", ("B", n, 4, 4), "float32", "camera-to-ego extrinsics"),
        TensorSpec("ego_to_global", ("B", 4, 4), "float32", "the ego pose in the world"),
        TensorSpec("time_delta", ("B",), "float32", "seconds since the stream's previous frame (0 at the first)"),
        TensorSpec("can_bus", ("B", cfg.can_bus_dim), "float32", "speed, vx, vy, ax, ay, yaw rate, steering"),
        TensorSpec("command", ("B",), "int64", "0 = turn right, 1 = turn left, 2 = go straight"),
    ]


def state_spec(cfg: DriveMambaConfig) -> list[TensorSpec]:
    """The FIFO memory: T frames x top-K agent queries, newest frame first."""
    slots, frames, c = cfg.memory_slots, cfg.memory_frames, cfg.embed_dim
    return [
        TensorSpec("memory_embedding", ("B", slots, c), "float32", "the queries' content, detached"),
        TensorSpec("memory_position", ("B", slots, 3), "float32", "box centres in their own frame's ego coordinates"),
        TensorSpec("memory_velocity", ("B", slots, 2), "float32", "velocities in their own frame's ego coordinates"),
        TensorSpec("memory_pose", ("B", frames, 4, 4), "float32", "ego_to_global of each memory frame"),
        TensorSpec("memory_age", ("B", frames), "float32", "seconds from each memory frame to the last frame"),
        TensorSpec("memory_valid", ("B", slots), "bool", "False for empty slots, which change no output"),
    ]


def output_spec(cfg: DriveMambaConfig) -> list[TensorSpec]:
    """The last decoder block's predictions (training also gets every block's, prefixed)."""
    na, nm, p = cfg.num_agent_queries, cfg.num_map_instances, cfg.map_points
    return [
        TensorSpec("boxes", ("B", na, 10), "float32", "x, y, z, w, l, h, sin(yaw), cos(yaw), vx, vy (ego frame)"),
        TensorSpec("agent_logits", ("B", na, len(cfg.detection_classes)), "float32", "class logits (sigmoid)"),
        TensorSpec(
            "motion",
            ("B", na, cfg.motion_modes, cfg.motion_steps, 2),
            "float32",
            "future positions relative to the box centre, 0.5 s apart",
        ),
        TensorSpec("motion_logits", ("B", na, cfg.motion_modes), "float32", "mode logits (softmax)"),
        TensorSpec("map_points", ("B", nm, p, 2), "float32", "polyline points (ego frame)"),
        TensorSpec("map_logits", ("B", nm, len(cfg.map_classes)), "float32", "class logits (sigmoid)"),
        TensorSpec(
            "plan",
            ("B", cfg.num_commands, cfg.num_waypoints, 2),
            "float32",
            "ego waypoints for each command, 0.5 s apart",
        ),
        TensorSpec("plan_commanded", ("B", cfg.num_waypoints, 2), "float32", "the plan for the given command"),
        TensorSpec(
            "depth",
            ("B", cfg.num_cameras, cfg.feature_height, cfg.feature_width),
            "float32",
            "predicted depth of each sensor token (metres)",
        ),
    ]


def names(specs: list[TensorSpec]) -> list[str]:
    return [s.name for s in specs]


def _dtype_name(array: Any) -> str:
    """numpy's name of an array's or a tensor's dtype ("float32"; torch's prints "torch.float32")."""
    return str(array.dtype).removeprefix("torch.")


def check(tensors: dict[str, Any], specs: list[TensorSpec], what: str) -> int:
    """Raise a clear ValueError unless ``tensors`` (numpy arrays or torch tensors) holds exactly
    ``specs``; returns the batch size. Images may also come as floats (0..255)."""
    missing = [s.name for s in specs if s.name not in tensors]
    if missing:
        raise ValueError(f"{what} is missing {missing}")
    batch = None
    for s in specs:
        t = tensors[s.name]
        if batch is None:
            batch = t.shape[0] if len(t.shape) else 0
        expected = s.concrete_shape(batch)
        if tuple(t.shape) != expected:
            raise ValueError(f"{what}[{s.name!r}] must be {expected} ({s.doc}), got {tuple(t.shape)}")
        dtype = _dtype_name(t)
        if dtype != s.dtype and not (s.dtype == "uint8" and dtype.startswith(("float", "bfloat"))):
            raise ValueError(f"{what}[{s.name!r}] must be {s.dtype}, got {dtype}")
    return 0 if batch is None else batch  # not int(): under torch.export the batch stays symbolic
