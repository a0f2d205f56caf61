"""The camera renderer: RGB images and ground-truth depth for the six cameras.

This module owns what a camera sees of a simulated keyframe: a flat ground (road surface,
lane markings by line type, road boundaries, grass), shaded cuboid objects with colour
variety and class-specific detail (windows, wheels, cone bands, barrier stripes), a sky with
haze towards the horizon, and per-scene light (sun direction, ambient level, exposure) and
sensor noise. Besides RGB it returns, per pixel, the camera depth (z in the camera frame, in
metres; 0 on the sky) and the index of the object seen (-1 for ground and sky).

Choice of renderer: a numpy ray caster, not panda3d's headless GL. Both work on these
machines, and GL is faster at high resolution. The ray caster was chosen because
- its depth is exact and analytic (ray-plane and ray-box intersections in float64), with no
  z-buffer quantisation or near/far-plane trade-off, and it is the same geometry the tests
  and the projections in ``rig`` use, so "boxes fall on their pixels" is checkable exactly;
- it is bit-for-bit deterministic under a seed on any machine: no GL driver, EGL library or
  llvmpipe version in the loop, which matters for a data generator that must be resumable
  and reproducible, and for running in CI and containers without a GL stack;
- the world is made of planes and cuboids, which a vectorised ray caster handles in a few
  array operations per object (restricted to the object's projected bounding rectangle),
  fast enough at the default 352 x 128 per camera: about 0.13 s for the six cameras of a
  keyframe on one core, about half of the generation time (panda3d was measured at 27 ms for
  six 704 x 256 cameras; at 704 x 256 the ray caster takes about four times as long as at
  the default size).
The ground is textured from a bird's-eye image of the road drawn with OpenCV per keyframe
(a fine 0.1 m level near the ego and a coarse 0.4 m level out to 240 m), looked up with
``cv2.remap``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from drivemamba.core.rig import Camera, yaw_rotation
from drivemamba.data.world import Keyframe, MapLine, SceneLog

MAX_DEPTH_M = 250.0  # ground beyond this reads as "no depth" (0), like a lidar's range


@dataclass(frozen=True)
class Lighting:
    """Per-scene light and colours (RGB in [0, 255] as floats)."""

    sun: np.ndarray  # unit vector towards the sun, world frame
    ambient: float
    exposure: float
    noise_sigma: float
    sky_top: np.ndarray
    sky_horizon: np.ndarray
    road: np.ndarray
    grass: np.ndarray
    marking: np.ndarray
    haze_m: float


def scene_lighting(rng: np.random.Generator) -> Lighting:
    """Draw a scene's light: time of day from low sun to noon, overcast to clear."""
    elevation = rng.uniform(np.deg2rad(15), np.deg2rad(70))
    azimuth = rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    overcast = rng.uniform(0, 1)
    grey = rng.uniform(70, 110)
    return Lighting(
        sun=sun,
        ambient=float(0.35 + 0.3 * overcast),
        exposure=float(rng.uniform(0.8, 1.15)),
        noise_sigma=float(rng.uniform(1.5, 5.0)),
        sky_top=np.array([70, 120, 200]) * (1 - overcast) + np.array([170, 175, 180]) * overcast,
        sky_horizon=np.array([190, 205, 225]) * (1 - overcast) + np.array([200, 200, 200]) * overcast,
        road=np.array([grey, grey, grey * rng.uniform(0.97, 1.05)]),
        grass=np.array([rng.uniform(60, 100), rng.uniform(100, 140), rng.uniform(50, 80)]),
        marking=np.array([235.0, 235.0, 225.0]),
        haze_m=float(rng.uniform(250, 600)),
    )


# --- the ground texture -------------------------------------------------------------------------


@dataclass
class GroundLevel:
    image: np.ndarray  # [N, N, 3] uint8, row = Y, column = X
    origin: np.ndarray  # world (X, Y) of the image's corner
    resolution: float  # metres per pixel


def _dashes(line: MapLine, on: float = 3.0, off: float = 6.0) -> list[np.ndarray]:
    """Cut a dashed line into its painted pieces by arc length."""
    points = line.points
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    pieces = []
    for start in np.arange(0.0, arc[-1], on + off):
        s = np.linspace(start, min(start + on, arc[-1]), 4)
        pieces.append(np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=-1))
    return pieces


def _zebra_stripes(outline: np.ndarray, stripe: float = 0.5) -> list[tuple[np.ndarray, float]]:
    """The white bars of a zebra crossing whose outline is (kerb-side short edge, long edge,
    other short edge, long edge): bars run along the traffic, every 2 x ``stripe`` across."""
    a, b, c = outline[0], outline[1], outline[3]  # a-b along the traffic, a-c across the road
    across = np.linalg.norm(c - a)
    bars = []
    for t in np.arange(stripe, across - stripe / 2, 2 * stripe) / across:
        start = a + (c - a) * t
        bars.append((np.stack([start, start + (b - a)]), stripe))
    return bars


def _painted_lines(log: SceneLog) -> list[tuple[np.ndarray, float]]:
    """Every painted stroke of the scene as (polyline, width in metres), computed once."""
    cached = log.info.get("_painted")
    if cached is None:
        cached = []
        for line in log.map_lines:
            if line.style == "zebra":
                cached.extend(_zebra_stripes(line.points))
                continue
            width = 0.15 if line.kind == "divider" else 0.25
            strokes = _dashes(line) if line.style == "dashed" else [line.points]
            cached.extend((stroke, width) for stroke in strokes)
        log.info["_painted"] = cached
    return cached


def _extents(log: SceneLog, key: str, shapes: list[np.ndarray]) -> np.ndarray:
    """Bounding boxes [N, 4] (x_min, y_min, x_max, y_max) of a scene's shapes, computed once."""
    cached = log.info.get(key)
    if cached is None or len(cached) != len(shapes):
        cached = np.array([[*p.min(axis=0), *p.max(axis=0)] for p in shapes]).reshape(-1, 4)
        log.info[key] = cached
    return cached


def ground_levels(log: SceneLog, center: np.ndarray, lighting: Lighting) -> list[GroundLevel]:
    """The bird's-eye ground images around ``center`` (world X, Y): fine, then coarse."""
    levels = []
    for half, resolution in ((60.0, 0.1), (240.0, 0.4)):
        n = round(2 * half / resolution)
        origin = np.asarray(center, dtype=np.float64) - half
        image = np.empty((n, n, 3), np.uint8)
        image[:] = np.clip(lighting.grass, 0, 255).astype(np.uint8)

        def to_px(points: np.ndarray, origin=origin, resolution=resolution) -> np.ndarray:
            return np.round((points - origin) / resolution * 4).astype(np.int32)  # 2 bits of sub-pixel

        road = tuple(float(c) for c in lighting.road)
        surfaces_near = _near(_extents(log, "_surface_extents", log.lane_surfaces), center, half)
        for polygon in (p for p, near in zip(log.lane_surfaces, surfaces_near, strict=True) if near):
            cv2.fillPoly(image, [to_px(polygon)], road, lineType=cv2.LINE_AA, shift=2)
        marking = tuple(float(c) for c in lighting.marking)
        strokes = _painted_lines(log)
        strokes_near = _near(_extents(log, "_stroke_extents", [stroke for stroke, _ in strokes]), center, half)
        for stroke, width in (x for x, near in zip(strokes, strokes_near, strict=True) if near):
            thickness = max(1, round(width / resolution))
            cv2.polylines(image, [to_px(stroke)], False, marking, thickness, cv2.LINE_AA, shift=2)
        levels.append(GroundLevel(image, origin, resolution))
    return levels


def _near(extents: np.ndarray, center: np.ndarray, half: float) -> np.ndarray:
    """Which bounding boxes [N, 4] overlap the square of half-size ``half`` around ``center``."""
    lo, hi = center - half, center + half
    return (extents[:, 2] >= lo[0]) & (extents[:, 3] >= lo[1]) & (extents[:, 0] <= hi[0]) & (extents[:, 1] <= hi[1])


def _sample_ground(levels: list[GroundLevel], xy: np.ndarray) -> np.ndarray:
    """Ground colour [N, 3] (float) at world points [N, 2], from the finest level covering them."""
    colour = None
    for level in reversed(levels):  # coarse first, then overwrite with finer where inside
        n = level.image.shape[0]
        map_xy = ((xy - level.origin) / level.resolution - 0.5).astype(np.float32)
        # remap wants 2-D maps of fewer than 32767 rows: fold the points into rows of 1024.
        padded = np.zeros((-(-len(map_xy) // 1024) * 1024, 2), np.float32)
        padded[: len(map_xy)] = map_xy
        sampled = (
            cv2.remap(
                level.image,
                padded[:, 0].reshape(-1, 1024),
                padded[:, 1].reshape(-1, 1024),
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
            .reshape(-1, 3)[: len(map_xy)]
            .astype(np.float32)
        )
        if colour is None:
            colour = sampled
        else:
            inside = np.all((map_xy >= 0) & (map_xy <= n - 1), axis=1)
            colour[inside] = sampled[inside]
    return colour


# --- objects ------------------------------------------------------------------------------------

_CAR_COLOURS = np.array(
    [
        [200, 200, 200],
        [30, 30, 35],
        [120, 120, 125],
        [150, 20, 25],
        [20, 40, 110],
        [230, 230, 230],
        [60, 90, 60],
        [180, 150, 60],
        [90, 50, 30],
        [40, 110, 160],
        [210, 110, 30],
        [100, 100, 140],
    ],
    dtype=np.float64,
)
_BUS_COLOURS = np.array([[200, 40, 40], [230, 190, 40], [40, 80, 170], [235, 235, 235], [40, 140, 80]], np.float64)
_TRUCK_COLOURS = np.array([[235, 235, 235], [120, 125, 130], [30, 60, 130], [170, 30, 30], [220, 200, 170]], np.float64)


@dataclass
class RenderBox:
    """An object to draw: a box in the world frame with a class and a base colour."""

    center: np.ndarray
    size: np.ndarray  # width, length, height
    yaw: float
    cls: str
    colour: np.ndarray


def object_colour(cls: str, track_id: int, scene_seed: int) -> np.ndarray:
    """A fixed colour per track, varied within its class's palette."""
    rng = np.random.default_rng([scene_seed, track_id, 11])
    if cls == "car":
        base = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
    elif cls == "bus":
        base = _BUS_COLOURS[rng.integers(len(_BUS_COLOURS))]
    elif cls == "truck":
        base = _TRUCK_COLOURS[rng.integers(len(_TRUCK_COLOURS))]
    elif cls == "traffic_cone":
        base = np.array([240.0, 110.0, 20.0])
    elif cls == "barrier":
        base = np.array([225.0, 225.0, 225.0])
    else:  # pedestrian clothing
        base = rng.uniform(20, 200, size=3)
    return np.clip(base * rng.uniform(0.9, 1.1, size=3), 0, 255)


def _box_detail(box: RenderBox, local: np.ndarray, axis: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Class-specific paint at the hit points (box-frame coordinates, hit face axis)."""
    w, length, h = box.size
    z_rel = local[:, 2] / h + 0.5  # 0 at the bottom, 1 at the top
    colour = np.repeat(base[None], len(local), axis=0)
    side = axis != 2
    if box.cls in ("car", "bus", "truck"):
        low, high = {"car": (0.55, 0.9), "bus": (0.45, 0.85), "truck": (0.6, 0.9)}[box.cls]
        window = side & (z_rel > low) & (z_rel < high)
        if box.cls == "truck":  # only the cab, at the front, has glass
            window &= local[:, 0] > length / 2 - 2.2
        colour[window] = [45, 55, 70]
        colour[side & (z_rel < 0.18)] = [25, 25, 25]  # wheels and the dark underside
    elif box.cls == "traffic_cone":
        colour[side & (z_rel > 0.45) & (z_rel < 0.65)] = [240, 240, 240]
    elif box.cls == "barrier":
        stripe = np.floor((local[:, 1] + w / 2) / 0.5).astype(int) % 2 == 1
        colour[stripe & (z_rel > 0.4)] = [200, 30, 30]
    elif box.cls == "pedestrian":
        colour[z_rel < 0.5] = [35, 35, 50]
        colour[z_rel > 0.87] = [200, 160, 130]
    return colour


# --- one camera --------------------------------------------------------------------------------


@dataclass
class CameraImage:
    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32, metres of camera z; 0 where nothing is within range
    object_index: np.ndarray  # [H, W] int32, index into the boxes; -1 for ground and sky
    coverage: np.ndarray  # [num boxes] pixels each box would cover if nothing hid it


def render_camera(
    camera: Camera,
    ego_to_world: np.ndarray,
    boxes: list[RenderBox],
    levels: list[GroundLevel],
    lighting: Lighting,
    rng: np.random.Generator,
) -> CameraImage:
    """Ray-cast one camera: ground plane z = 0, then every box, nearest hit wins."""
    h, w = camera.height, camera.width
    cam_to_world = ego_to_world @ camera.cam_to_ego
    rays = _camera_rays(camera) @ cam_to_world[:3, :3].T  # world directions, camera z = 1
    origin = cam_to_world[:3, 3]
    n = len(rays)

    # Ground and sky.
    depth = np.full(n, np.inf)
    down = rays[:, 2] < -1e-9
    t_ground = np.where(down, -origin[2] / np.where(down, rays[:, 2], -1.0), np.inf)
    ground = down & (t_ground <= MAX_DEPTH_M * 4)
    depth[ground] = t_ground[ground]
    # Colours in float32 (geometry stays float64): [0, 255] needs no more.
    sky_horizon, sky_top = lighting.sky_horizon.astype(np.float32), lighting.sky_top.astype(np.float32)
    elevation = (rays[:, 2] / np.linalg.norm(rays, axis=1)).astype(np.float32)
    blend = np.clip(elevation * 4.0, 0.0, 1.0)[:, None]
    colour = sky_horizon * (1 - blend) + sky_top * blend
    hit_xy = origin[:2] + t_ground[ground, None] * rays[ground, :2]
    ground_light = lighting.ambient + (1 - lighting.ambient) * max(lighting.sun[2], 0.0)
    colour[ground] = _sample_ground(levels, hit_xy) * ground_light

    # Boxes, each tested only on the rays inside its projected bounding rectangle.
    index = np.full(n, -1, np.int32)
    world_to_cam = np.linalg.inv(cam_to_world)
    pixel_index = np.arange(n).reshape(h, w)
    coverage = np.zeros(len(boxes), np.int64)
    for k, box in enumerate(boxes):
        rect = _projected_rect(box, world_to_cam, camera)
        if rect is None:
            continue
        u0, v0, u1, v1 = rect
        sel = pixel_index[v0:v1, u0:u1].ravel()
        rotation = yaw_rotation(box.yaw)
        o_local = rotation.T @ (origin - box.center)
        d_local = rays[sel] @ rotation  # = (R^T d) for each ray
        half = np.asarray(box.size, dtype=np.float64)[[1, 0, 2]] / 2  # length along x, width along y
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d_local
            t1 = (-half - o_local) * inv
            t2 = (half - o_local) * inv
        t_min = np.nanmax(np.minimum(t1, t2), axis=1)
        t_max = np.nanmin(np.maximum(t1, t2), axis=1)
        on_box = (t_min <= t_max) & (t_min > 0.05)
        coverage[k] = int(on_box.sum())
        hit = on_box & (t_min < depth[sel])
        if not hit.any():
            continue
        rows = sel[hit]
        t_hit = t_min[hit]
        axis = np.argmax(np.minimum(t1, t2)[hit], axis=1)
        normal_local = np.zeros((len(rows), 3))
        normal_local[np.arange(len(rows)), axis] = -np.sign(d_local[hit, axis])
        normal = normal_local @ rotation.T
        local = o_local + t_hit[:, None] * d_local[hit]
        shade = lighting.ambient + (1 - lighting.ambient) * np.clip(normal @ lighting.sun, 0.0, 1.0)
        colour[rows] = (_box_detail(box, local, axis, box.colour) * shade[:, None]).astype(np.float32)
        depth[rows] = t_hit
        index[rows] = k

    # Haze, exposure and sensor noise.
    finite = np.isfinite(depth)
    fog = np.zeros(n, np.float32)
    fog[finite] = 1.0 - np.exp(-depth[finite] / lighting.haze_m)
    colour = colour * (1 - fog[:, None]) + sky_horizon * fog[:, None]
    colour *= np.float32(lighting.exposure)
    colour += np.float32(lighting.noise_sigma) * rng.standard_normal(colour.shape, dtype=np.float32)
    rgb = np.clip(colour, 0, 255).astype(np.uint8).reshape(h, w, 3)
    depth_out = np.where(finite & (depth <= MAX_DEPTH_M), depth, 0.0).astype(np.float32).reshape(h, w)
    return CameraImage(rgb, depth_out, index.reshape(h, w), coverage)


@functools.lru_cache(maxsize=64)
def _rays_for(width: int, height: int, intrinsics: bytes) -> np.ndarray:
    k = np.frombuffer(intrinsics, np.float64).reshape(3, 3)
    u = np.arange(width, dtype=np.float64) + 0.5
    v = np.arange(height, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu, vv, np.ones_like(uu)], axis=-1).reshape(-1, 3) @ np.linalg.inv(k).T
    rays.setflags(write=False)
    return rays


def _camera_rays(camera: Camera) -> np.ndarray:
    """Camera.pixel_rays() as [H * W, 3], cached per image size and intrinsics."""
    return _rays_for(camera.width, camera.height, np.ascontiguousarray(camera.intrinsics, np.float64).tobytes())


def _projected_rect(box: RenderBox, world_to_cam: np.ndarray, camera: Camera):
    """The pixel rectangle (u0, v0, u1, v1) that holds the box's image, None if it is behind."""
    from drivemamba.core.rig import box_corners

    corners = box_corners(box.center, box.size, box.yaw) @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = corners[:, 2]
    if np.all(z <= 0.05):
        return None
    if np.any(z <= 0.05):  # straddles the camera plane: test the whole image
        return 0, 0, camera.width, camera.height
    uv = (camera.intrinsics @ corners.T).T
    uv = uv[:, :2] / uv[:, 2:3]
    u0, v0 = np.floor(uv.min(axis=0)).astype(int)
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    u0, u1 = max(u0, 0), min(u1, camera.width)
    v0, v1 = max(v0, 0), min(v1, camera.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


# --- a keyframe ---------------------------------------------------------------------------------


def ego_to_world_matrix(keyframe: Keyframe) -> np.ndarray:
    """The ego pose at a keyframe as a 4x4 ego-to-world transform."""
    matrix = np.eye(4)
    matrix[:3, :3] = yaw_rotation(keyframe.ego.yaw)
    matrix[:2, 3] = keyframe.ego.position
    return matrix


def render_keyframe(
    log: SceneLog,
    keyframe: Keyframe,
    cameras: list[Camera],
    lighting: Lighting,
    rng: np.random.Generator,
    max_distance: float = 150.0,
) -> tuple[list[CameraImage], np.ndarray, np.ndarray]:
    """Render every camera at a keyframe. Returns the images and, for each agent of the
    keyframe (in order), the number of pixels where it is visible over all cameras and the
    number it would cover unoccluded (the ratio is the nuScenes visibility)."""
    ego_to_world = ego_to_world_matrix(keyframe)
    boxes, agent_of_box = [], []
    for i, agent in enumerate(keyframe.agents):
        if np.linalg.norm(agent.center[:2] - keyframe.ego.position) > max_distance:
            continue
        boxes.append(
            RenderBox(
                agent.center,
                agent.size,
                agent.yaw,
                agent.cls,
                object_colour(agent.cls, agent.track_id, log.seed),
            )
        )
        agent_of_box.append(i)
    levels = ground_levels(log, keyframe.ego.position, lighting)
    images = [render_camera(camera, ego_to_world, boxes, levels, lighting, rng) for camera in cameras]
    visible = np.zeros(len(keyframe.agents), np.int64)
    covered = np.zeros(len(keyframe.agents), np.int64)
    box_agents = np.asarray(agent_of_box, dtype=np.int64)
    for image in images:
        counts = np.bincount(image.object_index[image.object_index >= 0].ravel(), minlength=len(boxes))
        np.add.at(visible, box_agents, counts[: len(boxes)])
        np.add.at(covered, box_agents, image.coverage)
    return images, visible, covered
