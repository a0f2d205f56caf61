"""Closed-loop driving evaluation: a driver under test drives the ego over a fixed set of routes.

This module owns ``drivemamba eval closed-loop``: the route set, the drivers (the expert, constant
velocity, AD-MLP, a model through the ``Runtime`` interface), the metrics, and the table.

Routes: ``ROUTE_SCENES`` lists (scenario, scripted event) pairs over the world's scenarios and
events; route i is scene i of that list (cycled) under a seed drawn from (route seed, i) with a
key of its own, so the routes are not the training data's scenes (``generate.scene_spec`` draws
from (seed, i, 2)). A route is first simulated with the expert (``world.simulate_scene``, with
its retries when the expert crashes): the route is the expert's path over the scene's first
``ROUTE_KEYFRAMES`` keyframes (15.5 s), and its road geometry is what the cameras render and
what "on the road" means. The same seeded scene is then simulated again with the driver under
test (``world.drive_scene``): at each keyframe the driver gets the keyframe and the route's
command (VAD's rule on the expert's next 3 s from where the expert passed the ego's current
route position, as the generator computes it from the expert's future) and plans 6 waypoints;
between keyframes the ego tracks that plan (``world.track_plan``). Traffic, events and seeds
are the expert's scene; they react to the driven ego.

A run ends when the ego gets within ``ROUTE_END_M`` of the route's end (route complete), at
its first collision (highway-env's crashed vehicles brake to a stop and never drive again, so
the route ends there, and what was driven until then counts), when it is more than
``ROUTE_DEVIATION_M`` from the route (CARLA's route deviation), or after ``TIMEOUT_FACTOR``
times the expert's time on the route (a timeout; CARLA's route timeouts are generous too).

Metrics per route (every 0.1 s simulation step counts), averaged over the routes:

- route completion: the progress along the route (projection of the ego's footprint centre
  onto the expert's path, never backwards) as a fraction of its length; progress made while
  off the road does not count, as on the CARLA leaderboard ("the percentage of the route
  driven off-road is not counted towards route completion");
- collisions per route, by kind: pedestrian (the world's touch check), vehicle (moving or
  stopped), static (cones, barriers, the merge lane's end block);
- off-road time: seconds the ego's footprint centre is off every lane surface (by more than
  ``ROAD_TOLERANCE_M``, the polygons' sampling error; reported: it costs route completion,
  not a penalty factor);
- Driving Score (CARLA leaderboard, Bench2Drive): route completion x the infraction penalty,
  the product of 0.50 per pedestrian collision, 0.60 per vehicle collision and 0.65 per static
  collision, in 0..100;
- success rate (Bench2Drive): the fraction of routes completed (100%) with no infraction.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from drivemamba.data import nuscenes_format as nf
from drivemamba.data.world import (
    EGO_FUTURE_STEPS,
    SIM_DT,
    STEPS_PER_KEYFRAME,
    Keyframe,
    SceneLog,
    SceneSpec,
    drive_scene,
    quietly,
    simulate_scene,
)

if TYPE_CHECKING:
    from drivemamba.export.runtime import Runtime

ROUTE_SCENES: tuple[tuple[str, str], ...] = (
    ("merge", "obstacle"),  # first: the cheapest scene to simulate, for a one-route run
    ("highway", "none"),
    ("highway", "lead_brake"),
    ("highway", "cut_in"),
    ("exit", "stopped_vehicle"),
    ("highway", "cut_out"),
    ("two_way", "pedestrian_crossing"),
    ("roundabout", "none"),
    ("intersection", "crossing_traffic"),
    ("u_turn", "lead_brake"),
)
ROUTE_KEYFRAMES = 32  # 15.5 s of the expert's drive
ROUTE_END_M = 2.0  # within this of the route's end, the route is complete
ROUTE_DEVIATION_M = 30.0  # farther than this from the route ends the run (CARLA)
TIMEOUT_FACTOR = 1.3  # a driver gets the expert's time on the route plus 30%
# The lane surfaces are polygons sampled every metre along each lane: chords of curves and seams
# between lane pieces leave slivers (the expert crosses one in a roundabout, 6 cm off). A centre
# within this of a lane surface counts as on it.
ROAD_TOLERANCE_M = 0.5
PENALTIES = {"pedestrian": 0.50, "vehicle": 0.60, "static": 0.65}  # the CARLA leaderboard's coefficients
PAST_STEPS = 4  # AD-MLP's 2 s of history, as eval/baselines.py reads it
JPEG_QUALITY = 90  # the generator's: the model sees the compression it was trained on


def route_specs(count: int = len(ROUTE_SCENES), seed: int = 0, keyframes: int = ROUTE_KEYFRAMES) -> list[SceneSpec]:
    """The first ``count`` routes' scene specs (ROUTE_SCENES cycled, each with its own seed)."""
    specs = []
    for i in range(count):
        scenario, event = ROUTE_SCENES[i % len(ROUTE_SCENES)]
        scene_seed = int(np.random.default_rng([seed, i, 11]).integers(2**31))
        specs.append(SceneSpec(f"route-{i:02d}", scenario, scene_seed, keyframes, event))
    return specs


# --- routes -------------------------------------------------------------------------------------


@dataclass
class Route:
    """A route: the expert's run of its scene and, from it, the path to follow and the road."""

    spec: SceneSpec
    log: SceneLog  # the expert's run: its road geometry renders the cameras
    path: np.ndarray  # [n, 2] the expert's footprint centre every SIM_DT over the route
    cumulative: np.ndarray  # [n] arc length along the path
    road: object  # shapely geometry: the union of the lane surfaces, grown by ROAD_TOLERANCE_M

    @classmethod
    def from_expert(cls, spec: SceneSpec, log: SceneLog) -> Route:
        import shapely

        trace = log.info["ego_trace"]
        path = trace[: (spec.num_keyframes - 1) * STEPS_PER_KEYFRAME + 1, :2]
        cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        lanes = shapely.union_all([shapely.Polygon(p).buffer(0) for p in log.lane_surfaces])
        road = lanes.buffer(ROAD_TOLERANCE_M)
        shapely.prepare(road)
        return cls(spec, log, path, cumulative, road)

    @property
    def length(self) -> float:
        return float(self.cumulative[-1])

    def locate(self, point: np.ndarray, s_previous: float, back: float = 5.0, ahead: float = 60.0):
        """The arc length of the path's point nearest to ``point`` among those from ``back`` metres
        before ``s_previous`` to ``ahead`` metres after it (a window, so that a path that comes
        back near itself, a roundabout or a U-turn, is not skipped along), and the distance."""
        start, end = self.path[:-1], self.path[1:]
        window = (self.cumulative[1:] >= s_previous - back) & (self.cumulative[:-1] <= s_previous + ahead)
        if not window.any():
            window[-1] = True
        k = np.flatnonzero(window)
        step = end[k] - start[k]
        t = np.clip(((point - start[k]) * step).sum(1) / np.maximum((step**2).sum(1), 1e-12), 0.0, 1.0)
        distances = np.linalg.norm(start[k] + t[:, None] * step - point, axis=1)
        best = int(np.argmin(distances))
        s = self.cumulative[k[best]] + t[best] * (self.cumulative[k[best] + 1] - self.cumulative[k[best]])
        return float(s), float(distances[best])

    def command(self, position: np.ndarray, yaw: float, s: float) -> int:
        """VAD's command at route position ``s``: the expert's next EGO_FUTURE_STEPS keyframe
        positions from the step where it passed ``s``, in the ego's current frame."""
        trace = self.log.info["ego_trace"]
        step = min(int(np.searchsorted(self.cumulative, s)), len(self.cumulative) - 1)
        later = step + STEPS_PER_KEYFRAME * np.arange(1, EGO_FUTURE_STEPS + 1)
        valid = later < len(trace)
        future = np.zeros((EGO_FUTURE_STEPS, 2))
        future[valid] = nf.world_to_ego_xy(trace[later[valid], :2], position, yaw)
        return nf.driving_command(future, valid)

    def on_road(self, points: np.ndarray) -> np.ndarray:
        import shapely

        return shapely.intersects_xy(self.road, points[:, 0], points[:, 1])


def prepare_route(spec: SceneSpec) -> Route:
    """Simulate a route's scene with the expert."""
    return Route.from_expert(spec, quietly(simulate_scene, spec))


# --- scoring ------------------------------------------------------------------------------------


def score_run(route: Route, log: SceneLog) -> dict:
    """The metrics of one run of ``route`` (the expert's own run or a driver's), from the ego's
    pose at every simulation step (``log.info['ego_trace']``) and its first collision."""
    trace = log.info["ego_trace"]
    on_road = route.on_road(trace[:, :2])
    s_best, on_road_progress, off_road_steps = 0.0, 0.0, 0
    outcome, end = "timeout", len(trace) - 1
    for i in range(1, len(trace)):
        s, distance = route.locate(trace[i, :2], s_best)
        if distance > ROUTE_DEVIATION_M:
            outcome, end = "deviated", i
            break
        if s > s_best:
            on_road_progress += (s - s_best) if on_road[i] else 0.0
            s_best = s
        off_road_steps += int(not on_road[i])
        if s_best >= route.length - ROUTE_END_M:
            outcome, end = "completed", i
            break
    collision = log.info["ego_collision"]
    if collision is not None and collision["time"] > end * SIM_DT + 1e-6:
        collision = None  # after the route ended
    if collision is not None:
        outcome = "collision"
    completion = min(1.0, on_road_progress / max(route.length - ROUTE_END_M, 1e-6))
    penalty = PENALTIES[collision["kind"]] if collision else 1.0
    return {
        "route": route.spec.name,
        "scenario": route.spec.scenario,
        "event": route.log.event,
        "event_happened": bool(log.event_triggered),
        "route_length_m": round(route.length, 2),
        "outcome": outcome,
        "duration_s": round(end * SIM_DT, 2),
        "route_completion": completion,
        "collisions": {kind: int(collision is not None and collision["kind"] == kind) for kind in PENALTIES},
        "collision": collision,
        "off_road_s": round(off_road_steps * SIM_DT, 2),
        "infraction_penalty": penalty,
        "driving_score": 100.0 * completion * penalty,
        "success": bool(completion >= 1.0 and collision is None),
    }


def summarize(runs: Sequence[dict]) -> dict:
    """The averages over the routes (CARLA's Driving Score is the mean of the routes' scores)."""
    n = max(len(runs), 1)
    return {
        "routes": len(runs),
        "route_completion": 100.0 * sum(r["route_completion"] for r in runs) / n,
        "collisions_per_route": sum(sum(r["collisions"].values()) for r in runs) / n,
        "collisions_by_kind": {kind: sum(r["collisions"][kind] for r in runs) for kind in PENALTIES},
        "off_road_s": sum(r["off_road_s"] for r in runs) / n,
        "driving_score": sum(r["driving_score"] for r in runs) / n,
        "success_rate": 100.0 * sum(r["success"] for r in runs) / n,
    }


# --- drivers ------------------------------------------------------------------------------------


class Policy(Protocol):
    """What plans at each keyframe of a route."""

    name: str

    def start(self, route: Route) -> None:
        """A route begins (memory resets)."""

    def plan(self, keyframe: Keyframe, command: int, history: Sequence[Keyframe]) -> np.ndarray:
        """Waypoints [6, 2], 0.5 s apart, in the keyframe's ego frame; ``history`` holds the
        route's earlier keyframes, oldest first."""


class RouteDriver:
    """The world's driver for one run of a route: follows the progress along the route at each
    keyframe, ends the run when the route is complete or left, and asks the policy for a plan
    under the route's command."""

    def __init__(self, route: Route, policy: Policy) -> None:
        self.route, self.policy = route, policy
        self.s = 0.0
        self.history: list[Keyframe] = []
        self.max_keyframes = math.ceil(TIMEOUT_FACTOR * route.spec.num_keyframes)
        self.invalid_plans = 0  # plans with NaN or infinite waypoints, replaced by standing still
        policy.start(route)

    def __call__(self, keyframe: Keyframe) -> np.ndarray | None:
        s, distance = self.route.locate(keyframe.ego.position, self.s)
        self.s = max(self.s, s)
        done = self.s >= self.route.length - ROUTE_END_M or distance > ROUTE_DEVIATION_M
        if done or len(self.history) >= self.max_keyframes:
            return None
        command = self.route.command(keyframe.ego.position, keyframe.ego.yaw, s)
        plan = np.asarray(self.policy.plan(keyframe, command, self.history), dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(plan).all():
            self.invalid_plans += 1
            plan = np.zeros_like(plan)
        self.history.append(keyframe)
        return plan


@dataclass
class EgoStatus:
    """What the ego-status baselines read of a keyframe: the fields of
    ``baselines.PlanningSample`` that ``constant_velocity_plan`` and AD-MLP use."""

    status: np.ndarray  # CAN bus, rounded as the generator stores it
    command: int
    past: np.ndarray  # [PAST_STEPS, 2] earlier keyframe positions in this frame, oldest first (zeros if none)


def ego_status(keyframe: Keyframe, command: int, history: Sequence[Keyframe]) -> EgoStatus:
    past = np.zeros((PAST_STEPS, 2))
    for k in range(PAST_STEPS):
        j = len(history) - (PAST_STEPS - k)
        if j >= 0:
            past[k] = nf.world_to_ego_xy(history[j].ego.position, keyframe.ego.position, keyframe.ego.yaw)
    status = np.round(keyframe.ego.can_bus, 5).astype(np.float32).astype(np.float64)
    return EgoStatus(status, command, past)


class ConstantVelocityPolicy:
    """The ego keeps its current velocity (CAN bus velocity_x, velocity_y) for 3 s."""

    name = "constant velocity"

    def start(self, route: Route) -> None:
        pass

    def plan(self, keyframe: Keyframe, command: int, history: Sequence[Keyframe]) -> np.ndarray:
        from drivemamba.eval.baselines import constant_velocity_plan

        return constant_velocity_plan([ego_status(keyframe, command, history)])[0]


class ADMLPPolicy:
    """AD-MLP (``baselines.train_ad_mlp``): ego status (past 2 s, CAN bus, command) to waypoints."""

    name = "AD-MLP"

    def __init__(self, predict: Callable[[Sequence], np.ndarray]) -> None:
        self.predict = predict

    @classmethod
    def train(cls, train_data: str | Path, epochs: int = 300, seed: int = 0) -> ADMLPPolicy:
        """Fit AD-MLP on a drive-log folder's synth_train split."""
        from drivemamba.data.dataset import DriveLogDataset
        from drivemamba.eval.baselines import load_samples, train_ad_mlp

        samples = load_samples(DriveLogDataset(train_data, split=nf.SPLIT_NAMES[0]))
        return cls(train_ad_mlp(samples, epochs=epochs, seed=seed))

    def start(self, route: Route) -> None:
        pass

    def plan(self, keyframe: Keyframe, command: int, history: Sequence[Keyframe]) -> np.ndarray:
        return self.predict([ego_status(keyframe, command, history)])[0]


class ModelPolicy:
    """A DriveMamba model through the ``Runtime`` interface: the six cameras rendered from the
    route's road and the keyframe's objects, as the generator renders them (its rig, scene
    lighting and per-keyframe noise seed, JPEG at its quality), turned into frame tensors as
    ``DriveLogDataset`` builds them, one ``step`` per keyframe with the memory carried; the
    plan is the commanded one."""

    def __init__(self, runtime: Runtime, name: str | None = None) -> None:
        from drivemamba.data.rig import DEFAULT_HEIGHT, DEFAULT_WIDTH, camera_rig

        self.runtime = runtime
        self.name = name or f"model ({runtime.info.name})"
        self.cameras = camera_rig(DEFAULT_WIDTH, DEFAULT_HEIGHT)  # the generator's default image size

    def start(self, route: Route) -> None:
        from drivemamba.data.render import scene_lighting

        self.route = route
        self.lighting = scene_lighting(np.random.default_rng([route.spec.seed, 3]))
        self.state = self.runtime.initial_state(1)

    def plan(self, keyframe: Keyframe, command: int, history: Sequence[Keyframe]) -> np.ndarray:
        from drivemamba.data.render import render_keyframe

        index = len(history)
        rng = np.random.default_rng([self.route.spec.seed, 4, index])
        images, _, _ = render_keyframe(self.route.log, keyframe, self.cameras, self.lighting, rng)
        time_delta = keyframe.time - history[-1].time if history else 0.0
        frame = self.frame([image.rgb for image in images], keyframe, command, time_delta)
        outputs, self.state = self.runtime.step(frame, self.state)
        return outputs["plan_commanded"][0].astype(np.float64)

    def frame(self, images: Sequence[np.ndarray], keyframe: Keyframe, command: int, time_delta: float) -> dict:
        """The model's frame (batch of one) from the rendered RGB images, as the dataset reads a
        generated sample: JPEG round trip, ``fit_image`` to the model's size, the rig's
        calibration, the ego pose, the rounded CAN bus."""
        import cv2

        from drivemamba.data.dataset import fit_image
        from drivemamba.data.render import ego_to_world_matrix

        cfg = self.runtime.config
        pixels, intrinsics, cam_to_ego = [], [], []
        for camera, rgb in zip(self.cameras, images, strict=True):
            ok, jpeg = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            assert ok
            decoded = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)[..., ::-1]
            image, k = fit_image(decoded, camera.intrinsics, cfg.image_width, cfg.image_height)
            pixels.append(image.transpose(2, 0, 1))
            intrinsics.append(k)
            cam_to_ego.append(camera.cam_to_ego)
        status = ego_status(keyframe, command, [])
        return {
            "images": np.ascontiguousarray(np.stack(pixels)[None], dtype=np.uint8),
            "intrinsics": np.stack(intrinsics)[None].astype(np.float32),
            "cam_to_ego": np.stack(cam_to_ego)[None].astype(np.float32),
            "ego_to_global": ego_to_world_matrix(keyframe)[None].astype(np.float32),
            "time_delta": np.array([time_delta], np.float32),
            "can_bus": status.status[None].astype(np.float32),
            "command": np.array([command], np.int64),
        }


def load_runtime(
    checkpoint: str | None = None,
    onnx: str | None = None,
    variant: str | None = None,
    seed: int = 0,
    threads: int | None = None,
    runtime: str | None = None,
) -> Runtime:
    """The model to evaluate: an ONNX file, a checkpoint, a variant with random weights from
    ``seed``, or (none of them) the embedded default model; built by the server's own
    ``load_runtime`` so that the served and the evaluated weights agree."""
    from drivemamba.server.models import load_runtime as server_runtime
    from drivemamba.server.settings import ServerSettings

    source = {"checkpoint": checkpoint, "onnx": onnx, "variant": variant, "runtime": runtime}
    return server_runtime(ServerSettings(**source, seed=seed, threads=threads))


# --- the evaluation -------------------------------------------------------------------------------


def drive(route: Route, policy: Policy | None) -> dict:
    """One route's metrics for a policy (None: the expert, scored on its own run)."""
    if policy is None:
        return score_run(route, route.log) | {"invalid_plans": 0}
    driver = RouteDriver(route, policy)
    result = score_run(route, quietly(drive_scene, route.spec, route.log.attempts - 1, driver))
    return result | {"invalid_plans": driver.invalid_plans}


def evaluate(policies: Sequence[Policy | None], specs: Sequence[SceneSpec], progress: bool = True) -> dict[str, dict]:
    """Every policy (None: the expert) over every route: per-route metrics and the summary,
    keyed by the policy's name."""
    from tqdm import tqdm

    names = ["expert" if p is None else p.name for p in policies]
    results: dict[str, dict] = {name: {"routes": []} for name in names}
    steps = len(specs) * (1 + sum(p is not None for p in policies))
    with tqdm(total=steps, desc="closed loop", unit="route", disable=not progress) as bar:
        for spec in specs:
            bar.set_postfix_str(f"{spec.name} {spec.scenario}/{spec.event}: expert")
            route = prepare_route(spec)
            bar.update(1)
            for name, policy in zip(names, policies, strict=True):
                bar.set_postfix_str(f"{spec.name} {spec.scenario}/{spec.event}: {name}")
                results[name]["routes"].append(drive(route, policy))
                bar.update(policy is not None)
    for entry in results.values():
        entry["summary"] = summarize(entry["routes"])
    return results


def format_table(results: dict[str, dict]) -> str:
    columns = ("route compl. %", "collisions/route", "off-road s", "driving score", "success %")
    width = max(len(name) for name in results) + 2
    lines = [f"{'driver':<{width}}" + "".join(f"{c:>18}" for c in columns)]
    for name, entry in results.items():
        s = entry["summary"]
        cells = (s["route_completion"], s["collisions_per_route"], s["off_road_s"], s["driving_score"],
                 s["success_rate"])  # fmt: skip
        lines.append(f"{name:<{width}}" + "".join(f"{v:>18.2f}" for v in cells))
    n = next(iter(results.values()))["summary"]["routes"] if results else 0
    lines.append(f"({n} routes; collisions: pedestrian x0.50, vehicle x0.60, static x0.65 on the Driving Score)")
    return "\n".join(lines)


def write_json(path: str | Path, report: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1, default=_json_default))
    return path


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def closed_loop_report(
    policies: Sequence[Policy | None], specs: Sequence[SceneSpec], progress: bool = True, settings: dict | None = None
) -> dict:
    """The report that ``drivemamba eval closed-loop`` prints and writes."""
    results = evaluate(policies, specs, progress)
    return {
        "settings": settings or {},
        "routes": [
            {"name": s.name, "scenario": s.scenario, "event": s.event, "seed": s.seed, "keyframes": s.num_keyframes}
            for s in specs
        ],
        "penalties": PENALTIES,
        "drivers": results,
        "time_step_s": SIM_DT,
    }


# --- the command ----------------------------------------------------------------------------------

DRIVERS = ("expert", "constant-velocity", "ad-mlp", "model")


def run_command(args) -> int:
    """``drivemamba eval closed-loop``: build the drivers the flags ask for, drive the routes,
    print the table and write the JSON report."""
    import sys

    wanted = [d.strip() for d in args.drivers.split(",") if d.strip()]
    unknown = sorted(set(wanted) - set(DRIVERS))
    if unknown:
        print(f"drivemamba eval closed-loop: unknown drivers {unknown}; known: {', '.join(DRIVERS)}", file=sys.stderr)
        return 2
    policies: list[Policy | None] = []
    for name in wanted:
        if name == "expert":
            policies.append(None)
        elif name == "constant-velocity":
            policies.append(ConstantVelocityPolicy())
        elif name == "ad-mlp":
            if not args.train_data:
                print("drivemamba eval closed-loop: no --train-data DIR, so no AD-MLP row", file=sys.stderr)
                continue
            policies.append(ADMLPPolicy.train(args.train_data, epochs=args.epochs, seed=args.seed))
        else:
            try:
                runtime = load_runtime(args.checkpoint, args.onnx, args.variant, args.seed, args.threads)
            except (FileNotFoundError, ValueError) as error:
                print(f"drivemamba eval closed-loop: {error}", file=sys.stderr)
                return 2
            policies.append(ModelPolicy(runtime))
    specs = route_specs(args.routes, args.route_seed, args.keyframes)
    settings = {key: getattr(args, key) for key in ("checkpoint", "onnx", "variant", "seed", "train_data", "epochs",
                                                    "routes", "route_seed", "keyframes", "drivers")}  # fmt: skip
    report = closed_loop_report(policies, specs, progress=not args.no_progress, settings=settings)
    print(format_table(report["drivers"]))
    if args.out:
        print(f"wrote {write_json(args.out, report)}")
    return 0


def add_arguments(parser) -> None:
    """The flags of ``drivemamba eval closed-loop``."""
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--checkpoint", default=None, help="a run folder (default: the embedded default model)")
    source.add_argument("--onnx", default=None, help="an exported .onnx file (onnxruntime)")
    source.add_argument("--variant", default=None, help="a variant with random weights from --seed (tests)")
    parser.add_argument("--seed", type=int, default=0, help="seed of --variant's weights and of AD-MLP's training")
    parser.add_argument("--train-data", default=None, help="a drive-log folder whose synth_train trains AD-MLP")
    parser.add_argument("--epochs", type=int, default=300, help="AD-MLP training epochs")
    parser.add_argument("--routes", type=int, default=len(ROUTE_SCENES), help="how many routes (cycling the set)")
    parser.add_argument("--route-seed", type=int, default=0, help="seed of the routes' scenes")
    parser.add_argument("--keyframes", type=int, default=ROUTE_KEYFRAMES, help="route length in keyframes (0.5 s)")
    parser.add_argument("--drivers", default=",".join(DRIVERS), help=f"comma-separated, of {', '.join(DRIVERS)}")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads of the model's runtime")
    parser.add_argument("--out", default=None, help="write the report as JSON here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
