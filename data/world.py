"""The synthetic driving world: highway-env scenes, an expert ego, scripted events, and logs.

This module owns everything that happens in the world before a camera looks at it:

- Scenes: a highway-env environment (highway, merge, roundabout, intersection, exit,
  two-way, u-turn) with its traffic density, speeds and layout drawn from the scene's seed.
  Only the environment's ``reset`` is used; the world is then stepped with ``road.act()`` and
  ``road.step(dt)`` directly, so the ego is driven by our expert and the library's reward
  functions (which fail for continuous actions in merge and roundabout) never run.
- Frames: highway-env's screen axes (y down, heading clockwise on screen) become the
  right-handed, z-up world frame of DESIGN.md: X = x, Y = -y, yaw = -heading.
- Objects: every vehicle gets a class (car, truck, bus) and a size drawn around the nuScenes
  mean sizes; static traffic cones and barriers appear as highway-env obstacles, so that
  traffic collides with them and IDM stops for them.
- The expert ego: IDM (following) and MOBIL (lane changes) with gaps measured bumper to
  bumper, following the scenario's route through roundabouts and intersections; its future
  trajectory and the driving command (VAD's rule) come from its simulated future.
- Events, scripted so that the ego's own state cannot tell what comes: a lead vehicle braking
  hard, a stopped vehicle in the ego's lane, cones or a barrier closing the ego's lane, a
  cut-in from the next lane, a cut-out (the lead swerves away at the last moment from a
  stopped vehicle it hid), a pedestrian crossing on a zebra, and crossing traffic (the
  intersection scenes). Each scripted event is a function of its own (``EVENT_SCRIPTS``) on one
  small context (``_World``: road, ego, random generator, clock, track ids, class
  probabilities); it logs its site, where its hazard is (``info['event_site']``).
- The log: per keyframe (2 Hz) the ego state (pose, CAN bus) and every object's box, plus
  the scene's road geometry (lane surfaces) and map lines (divider, boundary) in world
  coordinates; in ``info``, the ego's pose at every simulation step and its first collision.
- Other drivers (the closed loop, ``drive_scene``): a driver is called at each keyframe with
  the keyframe and returns a planned trajectory (6 waypoints 0.5 s apart in the ego frame, the
  model's plan format); until the next keyframe the ego tracks it (``track_plan``: pure pursuit
  steering, a proportional speed controller). Everything else in the scene is seeded as in
  the expert's run, and the scripted events react to wherever the driven ego is; with an
  ``EventCue`` (the closed loop's routes) the event begins where it began for the expert
  instead of at its time.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from drivemamba.core.vocabulary import EGO_SIZE_WLH, PLAN_STEP_S

if TYPE_CHECKING:
    import gymnasium
    from highway_env.road.road import Road

SIM_DT = 0.1  # seconds per simulation step
KEYFRAME_DT = 0.5  # seconds between keyframes (2 Hz, nuScenes)
STEPS_PER_KEYFRAME = round(KEYFRAME_DT / SIM_DT)
FUTURE_KEYFRAMES = 12  # agents' futures: 12 x 0.5 s; the ego's: the first 6
EGO_FUTURE_STEPS = 6

SCENARIOS: dict[str, str] = {
    "highway": "highway-v0",
    "merge": "merge-v0",
    "roundabout": "roundabout-v0",
    "intersection": "intersection-v0",
    "exit": "exit-v0",
    "two_way": "two-way-v0",
    "u_turn": "u-turn-v0",
}

EVENTS: tuple[str, ...] = (
    "none",
    "lead_brake",
    "stopped_vehicle",
    "obstacle",
    "cut_in",
    "cut_out",
    "crossing_traffic",
    "pedestrian_crossing",
)

# The scripted events that each scenario's layout admits (crossing traffic comes with the
# intersection itself), and the cruise speed range of its expert ego in m/s.
SCENARIO_EVENTS: dict[str, tuple[str, ...]] = {
    "highway": ("none", "lead_brake", "stopped_vehicle", "obstacle", "cut_in", "cut_out"),
    "exit": ("none", "lead_brake", "stopped_vehicle", "obstacle", "cut_in", "cut_out"),
    "merge": ("none", "lead_brake", "stopped_vehicle", "obstacle"),
    "two_way": ("none", "lead_brake", "stopped_vehicle", "obstacle", "pedestrian_crossing"),
    "roundabout": ("none", "lead_brake", "pedestrian_crossing"),
    "u_turn": ("none", "lead_brake", "pedestrian_crossing"),
    "intersection": ("crossing_traffic", "lead_brake", "pedestrian_crossing"),
}
_EGO_SPEED: dict[str, tuple[float, float]] = {
    "highway": (22.0, 30.0),
    "exit": (20.0, 27.0),
    "merge": (20.0, 27.0),
    "two_way": (18.0, 24.0),
    "roundabout": (8.0, 11.0),
    "u_turn": (10.0, 14.0),
    "intersection": (7.0, 9.0),
}

# Scenarios with straight shoulders where rows of cones or barriers stand beside the road.
ROADSIDE_SCENARIOS = ("highway", "exit", "merge", "two_way", "u_turn")
# Scenarios slow enough for people walking along the roadside.
SIDEWALK_SCENARIOS = ("two_way", "u_turn", "intersection", "roundabout")



@dataclass(frozen=True)
class ObjectClass:
    """An object class: its nuScenes category and mean size (width, length, height)."""

    name: str
    category: str
    attribute_moving: str | None
    attribute_stopped: str | None
    mean_wlh: tuple[float, float, float]
    spread: float  # relative standard deviation of the size


OBJECT_CLASSES: dict[str, ObjectClass] = {
    c.name: c
    for c in (
        ObjectClass("car", "vehicle.car", "vehicle.moving", "vehicle.stopped", (1.95, 4.6, 1.7), 0.06),
        ObjectClass("truck", "vehicle.truck", "vehicle.moving", "vehicle.stopped", (2.5, 8.0, 3.1), 0.10),
        ObjectClass("bus", "vehicle.bus.rigid", "vehicle.moving", "vehicle.stopped", (2.6, 11.5, 3.3), 0.05),
        ObjectClass(
            "pedestrian",
            "human.pedestrian.adult",
            "pedestrian.moving",
            "pedestrian.standing",
            (0.65, 0.7, 1.75),
            0.06,
        ),
        ObjectClass("traffic_cone", "movable_object.trafficcone", None, None, (0.42, 0.42, 0.8), 0.05),
        ObjectClass("barrier", "movable_object.barrier", None, None, (2.5, 0.5, 1.0), 0.05),
    )
}


# --- highway-env <-> world frame ---------------------------------------------------------------


def to_world_xy(points: np.ndarray) -> np.ndarray:
    """highway-env (x, y-down) points [..., 2] to the z-up world frame (X, Y) = (x, -y)."""
    points = np.asarray(points, dtype=np.float64)
    return np.stack([points[..., 0], -points[..., 1]], axis=-1)


def to_world_yaw(heading: float) -> float:
    """highway-env heading (clockwise on screen) to a counter-clockwise yaw in (-pi, pi]."""
    return math.atan2(-math.sin(heading), math.cos(heading))


# --- the log ----------------------------------------------------------------------------------


@dataclass
class Agent:
    """One object at one keyframe, in the world frame."""

    track_id: int
    cls: str
    center: np.ndarray  # (X, Y, Z) of the box centre
    size: np.ndarray  # (width, length, height)
    yaw: float
    velocity: np.ndarray  # (vX, vY)
    moving: bool


@dataclass
class EgoState:
    """The ego at one keyframe: pose in the world frame and its CAN bus (CAN_BUS_FIELDS order)."""

    position: np.ndarray  # (X, Y), on the ground under the footprint's centre
    yaw: float
    can_bus: np.ndarray


@dataclass
class Keyframe:
    time: float
    ego: EgoState
    agents: list[Agent]
    # The scripted event as of this keyframe, for the closed loop's route ends (not logged data):
    # its site once known (as ``info['event_site']``), and whether it may still happen or has
    # and its site is not known yet.
    event_site: dict | None = None
    event_pending: bool = False


@dataclass
class MapLine:
    """A map element in the world frame: kind is divider, boundary or ped_crossing; style is
    how it is painted (dashed, solid, zebra). A ped_crossing is its closed outline."""

    kind: str
    style: str
    points: np.ndarray  # [N, 2]


@dataclass
class SceneLog:
    """A simulated scene: keyframes (the logged ones and FUTURE_KEYFRAMES more) and geometry."""

    name: str
    scenario: str
    seed: int
    event: str
    event_triggered: bool
    event_time: float | None
    keyframes: list[Keyframe]
    num_logged: int
    lane_surfaces: list[np.ndarray]  # closed polygons [N, 2], one per lane piece
    map_lines: list[MapLine]
    attempts: int = 1
    info: dict = field(default_factory=dict)


def quietly(function: Callable, *args):
    """``function(*args)`` with highway-env's route notices and gymnasium's API warnings silenced,
    so that they stay out of progress bars and tables."""
    library_logger = logging.getLogger("highway_env")
    level = library_logger.level
    library_logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            return function(*args)
    finally:
        library_logger.setLevel(level)


# --- vehicles with sizes, scripts and the expert ----------------------------------------------


def _vehicle_classes():
    """The highway-env vehicle subclasses, built on first use so that importing this module
    does not import highway-env (and gymnasium) for commands that do not simulate."""
    from highway_env import utils
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    class TrafficVehicle(IDMVehicle):
        """IDM/MOBIL traffic with its own size and class, bumper-to-bumper gaps, no reversing,
        and two script hooks: a hard-braking window and a forced lane (a cut-in)."""

        # The library's IDM defaults, pinned: intersection-v0 overwrites IDMVehicle's class
        # attributes when it resets, which would leak into every later scene of the process.
        DISTANCE_WANTED = 5.0 + Vehicle.LENGTH
        COMFORT_ACC_MAX = 3.0
        COMFORT_ACC_MIN = -5.0
        TIME_WANTED = 1.5

        dm_class = "car"
        dm_height = 1.7
        dm_id = -1
        brake_window: tuple[float, float] | None = None
        brake_decel = 7.0
        swerve_from = None  # an obstacle to swerve around at the last moment (a cut-out) ...
        swerve_lane = None  # ... into this lane
        swerve_time_s = 1.0  # time to reach the obstacle when the swerve starts
        clock: list[float] | None = None  # shared [time] of the world

        def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
            acc = super().acceleration(ego_vehicle, None, rear_vehicle)
            if front_vehicle is not None and isinstance(ego_vehicle, Vehicle):
                # The library's gap is centre to centre, tuned for 5 m cars: keep that for
                # cars and add what longer vehicles take up.
                gap = ego_vehicle.lane_distance_to(front_vehicle)
                gap -= (ego_vehicle.LENGTH + front_vehicle.LENGTH) / 2 - Vehicle.LENGTH
                acc -= self.COMFORT_ACC_MAX * (self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(gap)) ** 2
            return acc

        def act(self, action=None) -> None:
            swerving = self.swerve_from is not None and self.lane_index != self.swerve_lane
            if swerving and self.target_lane_index != self.swerve_lane:
                gap = self.lane_distance_to(self.swerve_from) - (self.LENGTH + self.swerve_from.LENGTH) / 2
                if 0 < gap < self.speed * self.swerve_time_s:
                    self.target_lane_index = self.swerve_lane
            super().act(action)
            if self.crashed:
                return
            if swerving:
                # It does not slow for what it will swerve around (the lane ahead was cleared of
                # anything else), and it keeps its speed while it swerves.
                free = self.acceleration(self, None) if self.target_lane_index != self.swerve_lane else 0.0
                self.action["acceleration"] = free
            now = self.clock[0] if self.clock else 0.0
            if self.brake_window and self.brake_window[0] <= now < self.brake_window[1]:
                self.action["acceleration"] = -self.brake_decel
            # IDM would reverse a vehicle stopped too close to an obstacle: stop at zero instead.
            self.action["acceleration"] = max(self.action["acceleration"], -self.speed / SIM_DT)

    class StoppedVehicle(TrafficVehicle):
        """A vehicle standing still in its lane (broken down, parked)."""

        def act(self, action=None) -> None:
            self.action = {"steering": 0.0, "acceleration": -self.speed / SIM_DT}

    class Pedestrian(TrafficVehicle):
        """A pedestrian walking straight at constant speed (across the road, on a zebra)."""

        def act(self, action=None) -> None:
            self.action = {"steering": 0.0, "acceleration": 0.0}

    class ExpertEgo(TrafficVehicle):
        """The expert ego: a cautious IDM/MOBIL driver that follows the scenario's route."""

        TIME_WANTED = 1.6
        COMFORT_ACC_MIN = -6.0
        POLITENESS = 0.3
        LANE_CHANGE_DELAY = 1.5

    class PlannedEgo(ExpertEgo):
        """An ego that a driver other than the expert drives: handed a planned trajectory at each
        keyframe, it tracks that plan until the next one (``track_plan``)."""

        plan_hw: np.ndarray | None = None  # the plan's polyline in highway-env coordinates, from the ego
        plan_time = 0.0  # when the plan was handed over

        def set_plan(self, plan_ego: np.ndarray) -> None:
            """Take a plan: waypoints [6, 2] 0.5 s apart in the ego's frame (x forward, y left)."""
            yaw = to_world_yaw(self.heading)
            c, s = math.cos(yaw), math.sin(yaw)
            plan = np.asarray(plan_ego, dtype=np.float64).reshape(-1, 2)
            world = to_world_xy(self.position) + plan @ np.array([[c, s], [-s, c]])
            # to_world_xy flips y: it also takes world points back to highway-env's frame.
            self.plan_hw = np.concatenate([self.position[None], to_world_xy(world)])
            self.plan_time = self.clock[0]

        def act(self, action=None) -> None:
            self.follow_road()  # the lane and route bookkeeping that traffic and the events read
            steering, acceleration = track_plan(
                self.plan_hw, self.clock[0] - self.plan_time, self.position, self.heading, self.speed, self.LENGTH
            )
            # No reversing: a plan that stops brakes to zero.
            self.action = {"steering": steering, "acceleration": max(acceleration, -self.speed / SIM_DT)}

    return TrafficVehicle, StoppedVehicle, Pedestrian, ExpertEgo, PlannedEgo


def _set_size(obj, cls: str, rng: np.random.Generator) -> None:
    """Give a highway-env object (vehicle or obstacle) a class and a size drawn for it."""
    spec = OBJECT_CLASSES[cls]
    w, length, h = (m * (1.0 + spec.spread * float(np.clip(rng.standard_normal(), -2, 2))) for m in spec.mean_wlh)
    obj.dm_class = cls
    obj.LENGTH, obj.WIDTH, obj.dm_height = length, w, h
    obj.diagonal = math.hypot(length, w)


# --- tracking a plan (the closed loop's controller) ----------------------------------------------

LOOKAHEAD_S = 0.7  # pure pursuit aims this many seconds (at the current speed) along the plan ...
MIN_LOOKAHEAD_M = 4.0  # ... and at least this many metres
SPEED_GAIN = 2.0  # acceleration (m/s^2) per m/s of speed error
SPEED_PREVIEW_S = 0.25  # the speed aimed at is the plan's this far ahead (the controller lags)
ACCEL_RANGE = (-8.0, 4.0)  # m/s^2: the ego's hardest braking (traffic brakes up to 8) and acceleration
MAX_STEERING = math.pi / 4
STOP_PLAN_M = 0.5  # a plan shorter than this asks the ego to stand still: it brakes and does not steer


def track_plan(
    plan: np.ndarray, elapsed: float, position: np.ndarray, heading: float, speed: float, wheelbase: float
) -> tuple[float, float]:
    """Steering (rad) and acceleration (m/s^2) that track a plan ``elapsed`` seconds after it was
    made. ``plan`` is a polyline [7, 2]: the ego's position when the plan was made, then the
    waypoints 0.5 s apart (all in one frame, the vehicle's). Pure pursuit steers onto the arc
    through the point ``lookahead`` metres along the plan past the vehicle's nearest point (the
    last segment extended where the plan ends), for highway-env's bicycle model (yaw rate
    speed * tan(steering) / wheelbase for small angles); the speed controller drives towards the
    plan's speed (segment lengths / 0.5 s, interpolated between segment midpoints)."""
    lengths = np.linalg.norm(np.diff(plan, axis=0), axis=1)
    midpoints = (np.arange(len(lengths)) + 0.5) * PLAN_STEP_S
    target_speed = float(np.interp(elapsed + SPEED_PREVIEW_S, midpoints, lengths / PLAN_STEP_S))
    acceleration = float(np.clip(SPEED_GAIN * (target_speed - speed), *ACCEL_RANGE))
    if lengths.sum() < STOP_PLAN_M:
        return 0.0, acceleration
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    lookahead = max(MIN_LOOKAHEAD_M, LOOKAHEAD_S * speed)
    aim = _point_along(plan, cumulative, _arc_position(plan, cumulative, position) + lookahead)
    offset = aim - position
    alpha = math.remainder(math.atan2(offset[1], offset[0]) - heading, 2 * math.pi)
    if abs(alpha) > math.pi / 2:  # the aim is behind the vehicle: turn towards it as hard as allowed
        return math.copysign(MAX_STEERING, alpha), acceleration
    curvature = 2.0 * math.sin(alpha) / max(float(np.linalg.norm(offset)), 1e-3)
    return float(np.clip(math.atan(curvature * wheelbase), -MAX_STEERING, MAX_STEERING)), acceleration


def _arc_position(polyline: np.ndarray, cumulative: np.ndarray, point: np.ndarray) -> float:
    """The arc length along ``polyline`` of its point nearest to ``point``."""
    start, step = polyline[:-1], np.diff(polyline, axis=0)
    squared = np.maximum((step**2).sum(axis=1), 1e-12)
    t = np.clip(((point - start) * step).sum(axis=1) / squared, 0.0, 1.0)
    distances = np.linalg.norm(start + t[:, None] * step - point, axis=1)
    k = int(np.argmin(distances))
    return float(cumulative[k] + t[k] * (cumulative[k + 1] - cumulative[k]))


def _point_along(polyline: np.ndarray, cumulative: np.ndarray, s: float) -> np.ndarray:
    """The point at arc length ``s`` along ``polyline``, past its end along its last segment."""
    if s < cumulative[-1]:
        return np.array([np.interp(s, cumulative, polyline[:, 0]), np.interp(s, cumulative, polyline[:, 1])])
    last = int(np.flatnonzero(np.diff(cumulative) > 1e-6)[-1])
    direction = (polyline[last + 1] - polyline[last]) / (cumulative[last + 1] - cumulative[last])
    return polyline[-1] + (s - cumulative[-1]) * direction


# --- scenes ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneSpec:
    """What to simulate: the scenario, the seed of everything random, and how long."""

    name: str
    scenario: str
    seed: int
    num_keyframes: int = 20
    event: str | None = None  # None: drawn from the seed among the scenario's events


def _env_config(scenario: str, rng: np.random.Generator) -> dict:
    config: dict = {"simulation_frequency": round(1 / SIM_DT), "policy_frequency": 2, "duration": 1000}
    if scenario == "highway":
        config |= {
            "lanes_count": int(rng.integers(2, 5)),
            "vehicles_count": int(rng.integers(12, 30)),
            "vehicles_density": float(rng.uniform(0.8, 1.6)),
        }
    elif scenario == "exit":
        config |= {
            "vehicles_count": int(rng.integers(10, 22)),
            "vehicles_density": float(rng.uniform(0.8, 1.5)),
        }
    elif scenario == "intersection":
        config |= {"initial_vehicle_count": int(rng.integers(6, 13)), "spawn_probability": 0.0}
    return config


def make_env(scenario: str, seed: int, rng: np.random.Generator) -> gymnasium.Env:
    """A highway-env environment of ``scenario``, reset under ``seed``."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    with warnings.catch_warnings():  # v0 ids are "out of date" to gymnasium; their layouts are the ones we use
        warnings.simplefilter("ignore")
        env = gym.make(SCENARIOS[scenario], config=_env_config(scenario, rng))
    env.reset(seed=seed)
    return env


def simulate_scene(
    spec: SceneSpec,
    max_attempts: int = 6,
    future_keyframes: int = FUTURE_KEYFRAMES,
    accept: Callable[[SceneLog], bool] | None = None,
) -> SceneLog:
    """Simulate a scene (its keyframes and ``future_keyframes`` more); a scene whose expert ego
    crashes (or, with ``accept``, that it refuses) is simulated again under the next attempt's
    seed (the attempt count is logged). After ``max_attempts``, the last attempt's log."""
    for attempt in range(max_attempts):
        log = _simulate_once(spec, attempt, future_keyframes=future_keyframes)
        if (not log.info["ego_crashed"]) if accept is None else accept(log):
            log.attempts = attempt + 1
            return log
    log.attempts = max_attempts
    return log


# A driver other than the expert: keyframe in, planned trajectory out ([6, 2], 0.5 s apart, ego
# frame), or None to end the run.
Driver = Callable[[Keyframe], "np.ndarray | None"]


@dataclass(frozen=True)
class EventCue:
    """Where a driven run's scripted event happens, from the expert's run of the scene (the
    closed loop's routes, as CARLA's scenarios trigger by location): it begins once ``due`` says
    the ego has reached the place where the expert was when its event began (not at the event's
    time, which a faster or slower driver meets elsewhere), and its hazard is put as far ahead as
    for the expert (``speed``: the expert's speed then). Without a cue, events begin at their
    drawn time, placed by the ego's own speed."""

    due: Callable[[np.ndarray], bool]  # the ego's position (world X, Y) at each step -> whether it is there yet
    speed: float


def drive_scene(
    spec: SceneSpec, attempt: int, driver: Driver, future_keyframes: int = FUTURE_KEYFRAMES, cue: EventCue | None = None
) -> SceneLog:
    """Simulate the scene of ``spec`` (its ``attempt``-th draw, counted from 0: ``simulate_scene``
    logs ``attempts``) with ``driver`` in place of the expert. The run ends when the driver
    returns None, at the ego's first collision (a crashed highway-env vehicle brakes to a stop
    and never drives again), or after the scene's keyframes and ``future_keyframes`` more (the
    expert's run of the same scene must have used the same count: the roadside pedestrians
    drawn depend on how long the scene lasts). With ``cue``, the scripted event happens where it
    did for the expert (``EventCue``)."""
    return _simulate_once(spec, attempt, driver, future_keyframes, cue)


def _simulate_once(
    spec: SceneSpec,
    attempt: int,
    driver: Driver | None = None,
    future_keyframes: int = FUTURE_KEYFRAMES,
    cue: EventCue | None = None,
) -> SceneLog:
    TrafficVehicle, StoppedVehicle, Pedestrian, ExpertEgo, PlannedEgo = _vehicle_classes()
    from highway_env.vehicle.objects import Obstacle

    if spec.event is not None and spec.event not in EVENTS:
        raise ValueError(f"unknown event {spec.event!r}; known: {', '.join(EVENTS)}")
    rng = np.random.default_rng([spec.seed, attempt, 7])
    env = make_env(spec.scenario, int(rng.integers(2**31)), rng)
    base = env.unwrapped
    road = base.road
    # Traffic: every vehicle becomes a TrafficVehicle with a class and a size.
    class_probs = (0.75, 0.15, 0.10) if spec.scenario in ("highway", "exit", "merge", "two_way") else (0.86, 0.1, 0.04)
    world = _World(road, None, rng, [0.0], iter(range(1, 1_000_000)).__next__, class_probs,
                   _Types(TrafficVehicle, StoppedVehicle, Pedestrian, Obstacle))  # fmt: skip
    ego = world.ego = _adopt_initial_traffic(world, base, ExpertEgo if driver is None else PlannedEgo, spec.scenario)
    if spec.scenario == "intersection":
        _spawn_crossing_traffic(world, base, 4, (40.0, 80.0))
    _undo_overlaps(road, rng)
    for obj in road.objects:  # e.g. the block at the end of merge's on-ramp
        _set_size(obj, "barrier", rng)
        obj.LENGTH = max(obj.LENGTH, 1.0)  # a block, not a thin board: traffic must not clip through it
        obj.diagonal = math.hypot(obj.LENGTH, obj.WIDTH)
        obj.dm_id = world.new_id()

    roadside = 0
    if spec.scenario in ROADSIDE_SCENARIOS and rng.random() < 0.7:
        roadside = _place_roadside(road, ego, rng, world.new_id, Obstacle)
    if spec.scenario in SIDEWALK_SCENARIOS:
        for _ in range(int(rng.integers(0, 4))):
            duration = (spec.num_keyframes + future_keyframes) * KEYFRAME_DT
            walker = _place_sidewalk_walker(road, ego, rng, Pedestrian, duration)
            if walker is not None:
                walker.clock, walker.dm_id = world.clock, world.new_id()
                world.walkers.append(walker)

    event = spec.event or str(rng.choice(SCENARIO_EVENTS[spec.scenario]))
    script = EVENT_SCRIPTS.get(event)  # none for "none" and "crossing_traffic" (the intersection's own)
    total_keyframes = spec.num_keyframes + future_keyframes
    # Events happen within the logged part, early enough that their effect is logged too.
    event_time = float(rng.uniform(1.0, max(1.5, (spec.num_keyframes - 4) * KEYFRAME_DT)))
    triggered = False
    due_since = event_time if cue is None else None  # when the event became due (a cue: once the ego is there)
    world.cue_speed = None if cue is None else cue.speed
    if event == "crossing_traffic":  # the junction is the event: its site is where the ego's route leaves it
        world.mark_site(_junction_exit(road, ego))

    clock = world.clock
    keyframes: list[Keyframe] = []
    previous_velocity = None
    previous_yaw = None
    trace = [_pose(ego)]  # the ego's pose at every simulation step
    collision = None  # what the ego hit first, and when
    for step in range(total_keyframes * STEPS_PER_KEYFRAME):
        clock[0] = step * SIM_DT
        if step % STEPS_PER_KEYFRAME == 0:
            keyframes.append(_snapshot(road, ego, clock[0], previous_velocity, previous_yaw))
            keyframes[-1].event_site = world.site_info()
            keyframes[-1].event_pending = world.pending_site is not None or (
                script is not None and not triggered and (due_since is None or clock[0] < due_since + EVENT_TRY_S)
            )
            if driver is not None:
                plan = driver(keyframes[-1])
                if plan is None:
                    break
                ego.set_plan(plan)
            if step % (4 * STEPS_PER_KEYFRAME) == 0:
                _drop_far_traffic(road, ego, radius=700.0)
            if spec.scenario == "intersection" and step % (2 * STEPS_PER_KEYFRAME) == 0:
                _spawn_crossing_traffic(world, base, 1, (0.0, 30.0))
        if script is not None and not triggered:
            if due_since is None and cue.due(to_world_xy(ego.position)):
                due_since = clock[0]
            if due_since is not None and due_since <= clock[0] < due_since + EVENT_TRY_S:
                triggered = script(world)  # tried for a while if the layout did not allow it yet
        previous_velocity = np.array(ego.velocity, dtype=np.float64)
        previous_yaw = ego.heading
        road.act()
        road.step(SIM_DT)
        touched = [walker for walker in world.walkers if _touching(ego, walker)]
        if touched:
            ego.crashed = True
        trace.append(_pose(ego))
        world.settle_site(clock[0] + SIM_DT)
        if ego.crashed and collision is None:
            collision = _collision(road, ego, touched, clock[0] + SIM_DT)
            if driver is not None:
                break

    if event == "crossing_traffic":
        triggered = _saw_crossing_traffic(keyframes[: spec.num_keyframes])
    env.close()
    lane_surfaces, map_lines = extract_road_geometry(road, keyframes)
    map_lines += world.map_lines
    return SceneLog(
        name=spec.name,
        scenario=spec.scenario,
        seed=spec.seed,
        event=event,
        event_triggered=bool(triggered),
        event_time=event_time if script is not None else None,
        keyframes=keyframes,
        num_logged=spec.num_keyframes,
        lane_surfaces=lane_surfaces,
        map_lines=map_lines,
        info={
            "ego_crashed": bool(ego.crashed),
            "roadside_objects": roadside,
            "ego_trace": np.array(trace),  # [steps + 1, 3]: X, Y, yaw every SIM_DT from time 0
            "ego_collision": collision,
            # Where the event's hazard is once it has played out (world X, Y), when the event
            # began and the ego's speed then; None without an event or if it did not play out.
            "event_site": world.site_info(),
        },
    )


@dataclass
class _Types:
    """The highway-env classes of one simulation (``_vehicle_classes`` builds them per scene)."""

    traffic: type
    stopped: type
    pedestrian: type
    obstacle: type


@dataclass
class _World:
    """What the scene's set-up and its scripted events read and change: the road, the ego, the
    scene's one random generator (every script draws from it in a fixed order: the generated
    data depend on that order), the clock that every vehicle shares, the track ids, the traffic's
    class probabilities, the pedestrians whose touch the ego's collision check looks for, and
    the map elements that events bring (a zebra crossing)."""

    road: Road
    ego: object | None
    rng: np.random.Generator
    clock: list[float]  # [time]: one list that every vehicle holds
    new_id: Callable[[], int]  # the next track id
    class_probs: tuple[float, float, float]  # car, truck, bus among traffic
    types: _Types
    walkers: list = field(default_factory=list)
    map_lines: list[MapLine] = field(default_factory=list)
    # The event's site: where its hazard stands, or where a moving one is once the script has
    # played (a vehicle's position at a later time: ``pending_site``); the closed loop's routes
    # go on past it. Recording it draws nothing from ``rng``.
    site: list[float] | None = None
    site_time: float | None = None
    site_speed: float | None = None  # the ego's speed when the event began
    pending_site: tuple[object, float] | None = None
    cue_speed: float | None = None  # a driven run's EventCue.speed

    def placement_speed(self) -> float:
        """The speed that sets how far ahead an event puts its hazard: the ego's, or in a driven
        run with a cue the expert's when its event began (the hazard stands where it stood for
        the expert)."""
        return self.ego.speed if self.cue_speed is None else self.cue_speed

    def mark_site(self, position, vehicle=None, at: float | None = None) -> None:
        """The event began now; its site is ``position`` (highway-env coordinates), or, with
        ``vehicle``, where that vehicle is at time ``at``."""
        self.site_time = round(self.clock[0], 6)
        self.site_speed = float(self.ego.speed)
        if vehicle is None:
            self.site = [float(v) for v in to_world_xy(position)]
        else:
            self.pending_site = (vehicle, at)

    def site_info(self) -> dict | None:
        """The site as the log gives it: position (world X, Y) and the time the event began."""
        return None if self.site is None else {"position": self.site, "time": self.site_time, "speed": self.site_speed}

    def settle_site(self, time: float) -> None:
        """Record a pending site once the simulation has reached its time."""
        if self.pending_site is not None and time >= self.pending_site[1] - 1e-9:
            self.site = [float(v) for v in to_world_xy(self.pending_site[0].position)]
            self.pending_site = None

    def traffic_class(self) -> str:
        return str(self.rng.choice(["car", "truck", "bus"], p=self.class_probs))

    def add_traffic(self, vehicle, *, append: bool = True):
        """A new scripted vehicle joins: it gets the clock and a track id (and a place on the road)."""
        vehicle.clock, vehicle.dm_id = self.clock, self.new_id()
        if append:
            self.road.vehicles.append(vehicle)
        return vehicle


def _adopt_initial_traffic(world: _World, base, ego_class: type, scenario: str):
    """Replace the environment's vehicles by sized TrafficVehicles, and its ego by ``ego_class``
    (the expert, or the ego that tracks a driver's plans); returns the ego."""
    road, rng = world.road, world.rng
    new_vehicles = []
    ego = None
    for v in road.vehicles:
        if v is base.vehicle:
            ego = ego_class.create_from(v)
            ego.target_speed = float(rng.uniform(*_EGO_SPEED[scenario]))
            ego.LENGTH, ego.WIDTH, ego.dm_height = EGO_SIZE_WLH[1], EGO_SIZE_WLH[0], EGO_SIZE_WLH[2]
            ego.diagonal = math.hypot(ego.LENGTH, ego.WIDTH)
            ego.dm_class = "ego"
            # two-way's left lane is the oncoming traffic's lane: the expert does not overtake there.
            ego.enable_lane_change = scenario != "two_way"
            nv = ego
        else:
            nv = world.types.traffic.create_from(v)
            nv.randomize_behavior()
            _set_size(nv, world.traffic_class(), rng)
        world.add_traffic(nv, append=False)
        new_vehicles.append(nv)
    road.vehicles = new_vehicles
    base.vehicle = ego
    return ego


def _spawn_crossing_traffic(world: _World, base, count: int, near: tuple[float, float]) -> None:
    """intersection-v0 spawns traffic from its own step(), which we do not call: call its spawner
    (a private method of the environment) the same way, and size what it spawned."""
    for _ in range(count):
        base._spawn_vehicle(longitudinal=float(world.rng.uniform(*near)), spawn_probability=0.7)
    for k, v in enumerate(world.road.vehicles):
        if not isinstance(v, world.types.traffic):
            nv = world.types.traffic.create_from(v)
            nv.randomize_behavior()
            _set_size(nv, world.traffic_class(), world.rng)
            world.road.vehicles[k] = world.add_traffic(nv, append=False)


# --- scripted events: each returns whether it happened (False: the layout does not allow it yet) --


def _lead_brake(world: _World) -> bool:
    """The lead vehicle brakes hard (5-8 m/s^2 for 1.5-3 s). Without a lead within 60 m, one
    merges in ahead at the ego's speed, settles for 1.5 s, then brakes."""
    road, ego, rng = world.road, world.ego, world.rng
    front, _ = road.neighbour_vehicles(ego, ego.lane_index)
    delay = 0.0
    if not (isinstance(front, world.types.traffic) and 0 < ego.lane_distance_to(front) < 60):
        ahead = _lane_ahead(road, ego, world.placement_speed() * 1.8 + 10.0)
        if ahead is None:
            return False
        lane, s = ahead
        _clear_lane_stretch(road, ego, lane, s - 15, s + 15)
        front = world.types.traffic(road, lane.position(s, 0.0), lane.heading_at(s), ego.speed, target_speed=ego.speed)
        _set_size(front, world.traffic_class(), rng)
        world.add_traffic(front)
        delay = 1.5
    start = world.clock[0] + delay
    front.brake_window = (start, start + float(rng.uniform(1.5, 3.0)))
    front.brake_decel = float(rng.uniform(5.0, 8.0))
    world.mark_site(None, front, front.brake_window[1])  # where the lead is when it stops braking
    return True


def _blocked_spot_ahead(world: _World):
    """A spot in the ego's lane 2.8-4 s ahead (plus 15 m), the lane cleared of traffic from 30 m
    before it to 15 m after it: where something will stand in the way. (lane, s) or None."""
    ego = world.ego
    ahead = _lane_ahead(world.road, ego, world.placement_speed() * float(world.rng.uniform(2.8, 4.0)) + 15.0)
    if ahead is not None:
        lane, s = ahead
        _clear_lane_stretch(world.road, ego, lane, s - 30, s + 15)
    return ahead


def _stopped_vehicle(world: _World) -> bool:
    """A vehicle stands still in the ego's lane ahead (broken down)."""
    ahead = _blocked_spot_ahead(world)
    if ahead is None:
        return False
    lane, s = ahead
    v = world.types.stopped(world.road, lane.position(s, 0.0), lane.heading_at(s), 0.0)
    _set_size(v, str(world.rng.choice(["car", "truck", "bus"], p=(0.7, 0.2, 0.1))), world.rng)
    v.target_speed = 0.0
    world.add_traffic(v)
    world.mark_site(v.position)
    return True


def _obstacle(world: _World) -> bool:
    """A barrier across the ego's lane ahead, or a taper of cones closing it."""
    ahead = _blocked_spot_ahead(world)
    if ahead is None:
        return False
    lane, s_at = ahead
    rng = world.rng
    width = lane.width_at(s_at)
    if rng.random() < 0.5:  # a barrier across the lane
        items = [("barrier", s_at, 0.0)]
    else:  # a taper of cones closing the lane
        n = int(rng.integers(4, 7))
        items = [("traffic_cone", s_at + 2.5 * k, (0.5 - k / (n - 1)) * 0.7 * width) for k in range(n)]
    for cls, s, lat in items:
        obstacle = world.types.obstacle(world.road, lane.position(s, lat), lane.heading_at(s))
        _set_size(obstacle, cls, rng)
        obstacle.dm_id = world.new_id()
        world.road.objects.append(obstacle)
    world.mark_site(obstacle.position)  # the last of them, the farthest
    return True


def _pedestrian_crossing(world: _World) -> bool:
    """A zebra across the ego's lane and the one to its left, about 4 s ahead; a pedestrian steps
    off the right kerb as the ego approaches."""
    road, ego, rng = world.road, world.ego, world.rng
    ahead = _lane_ahead(road, ego, max(world.placement_speed(), 5.0) * float(rng.uniform(3.5, 4.5)) + 10.0)
    if ahead is None:
        return False
    lane, s_at = ahead
    width = lane.width_at(s_at)
    right, left = width / 2, -1.5 * width
    corners = [lane.position(s_at + ds, lat) for ds, lat in ((-2, right), (2, right), (2, left), (-2, left))]
    world.map_lines.append(MapLine("ped_crossing", "zebra", to_world_xy(np.array([*corners, corners[0]]))))
    start = lane.position(s_at + float(rng.uniform(-1.0, 1.0)), right + 2.0)
    walker = world.types.pedestrian(road, start, lane.heading_at(s_at) - math.pi / 2, float(rng.uniform(1.2, 1.7)))
    _set_size(walker, "pedestrian", rng)
    world.add_traffic(walker, append=False)
    # Traffic brakes for pedestrians in its lane (IDM sees every road user) but does not bump
    # them aside; whether the ego touches one is the world's own check.
    walker.collidable = False
    world.walkers.append(walker)
    road.vehicles.append(walker)
    world.mark_site(lane.position(s_at, 0.0))  # the zebra, on the ego's lane
    return True


def _cut_out(world: _World) -> bool:
    """The lead vehicle swerves into the next lane at the last moment and reveals a stopped
    vehicle that it hid: the ego's own state says nothing until then."""
    road, ego, rng = world.road, world.ego, world.rng
    side_lanes = road.network.side_lanes(ego.lane_index)
    lead_gap = world.placement_speed() * 1.7 + 12.0  # about where the ego's IDM settles behind it
    stop_at = lead_gap + world.placement_speed() * float(rng.uniform(2.5, 4.0)) + 15.0
    lead_ahead, stop_ahead = _lane_ahead(road, ego, lead_gap), _lane_ahead(road, ego, stop_at)
    if not side_lanes or lead_ahead is None or stop_ahead is None:
        return False
    side = side_lanes[int(rng.integers(len(side_lanes)))]
    side_lane = road.network.get_lane(side)
    s_side = side_lane.local_coordinates(stop_ahead[0].position(stop_ahead[1], 0.0))[0]
    if s_side + 20 > side_lane.length:
        return False
    s_ego = ego.lane.local_coordinates(ego.position)[0]
    _clear_lane_stretch(road, ego, ego.lane, s_ego + 3.0, s_ego + stop_at + 15.0)
    _clear_lane_stretch(road, ego, side_lane, s_side - 25.0, s_side + 20.0)
    stop_lane, s_stop = stop_ahead
    stopped = world.types.stopped(road, stop_lane.position(s_stop, 0.0), stop_lane.heading_at(s_stop), 0.0)
    _set_size(stopped, str(rng.choice(["car", "truck"], p=(0.7, 0.3))), rng)
    stopped.target_speed = 0.0
    world.add_traffic(stopped, append=False)
    lead_lane, s_lead = lead_ahead
    # It keeps the ego's speed: the ego follows it at its usual gap.
    lead = world.types.traffic(road, lead_lane.position(s_lead, 0.0), lead_lane.heading_at(s_lead), ego.speed,
                               target_speed=ego.speed, enable_lane_change=False)  # fmt: skip
    _set_size(lead, str(rng.choice(["car", "truck", "bus"], p=(0.6, 0.25, 0.15))), rng)
    world.add_traffic(lead, append=False)
    lead.swerve_from, lead.swerve_lane = stopped, side
    lead.swerve_time_s = float(rng.uniform(0.9, 1.4))
    road.vehicles += [stopped, lead]
    world.mark_site(stopped.position)
    return True


CUT_IN_SETTLE_S = 4.0  # a cut-in's site: where its vehicle is this long after it appeared (in the ego's lane by then)


def _cut_in(world: _World) -> bool:
    """A vehicle from the next lane cuts in 8-16 m ahead of the ego, slower than it."""
    road, ego, rng = world.road, world.ego, world.rng
    side_lanes = road.network.side_lanes(ego.lane_index)
    if not side_lanes:
        return False
    side = side_lanes[int(rng.integers(len(side_lanes)))]
    side_lane = road.network.get_lane(side)
    s_cut = side_lane.local_coordinates(ego.position)[0] + float(rng.uniform(8.0, 16.0))
    if s_cut + 20 > side_lane.length:
        return False
    s_ego = ego.lane.local_coordinates(ego.position)[0]
    _clear_lane_stretch(road, ego, side_lane, s_cut - 12, s_cut + 12)
    _clear_lane_stretch(road, ego, ego.lane, s_ego + 4, s_ego + 25)
    v = world.types.traffic(
        road,
        side_lane.position(s_cut, 0.0),
        side_lane.heading_at(s_cut),
        ego.speed * float(rng.uniform(0.75, 0.95)),
        target_lane_index=ego.lane_index,
        target_speed=ego.speed * 0.9,
        enable_lane_change=False,
    )
    _set_size(v, "car", rng)
    world.add_traffic(v)
    world.mark_site(None, v, world.clock[0] + CUT_IN_SETTLE_S)
    return True


def _junction_exit(road, ego) -> np.ndarray:
    """Where the ego's route leaves the intersection (the end of its lane through the junction,
    whose nodes are intersection-v0's ``ir*``), in highway-env coordinates."""
    for from_node, to_node, index in ego.route or []:
        if from_node.startswith("ir"):
            lane = road.network.get_lane((from_node, to_node, index or 0))
            return lane.position(lane.length, 0.0)
    raise ValueError("the ego's route does not cross a junction")


EVENT_TRY_S = 3.0  # an event whose layout does not allow it at its time is tried for this long

# The scripted events by name; "none" has no script and "crossing_traffic" is the intersection's
# own traffic (it happened if the ego saw a vehicle cross its way).
EVENT_SCRIPTS: dict[str, Callable[[_World], bool]] = {
    "lead_brake": _lead_brake,
    "stopped_vehicle": _stopped_vehicle,
    "obstacle": _obstacle,
    "pedestrian_crossing": _pedestrian_crossing,
    "cut_out": _cut_out,
    "cut_in": _cut_in,
}


def _pose(vehicle) -> tuple[float, float, float]:
    x, y = to_world_xy(vehicle.position)
    return float(x), float(y), to_world_yaw(vehicle.heading)


def _collision(road, ego, touched_walkers: list, time: float) -> dict:
    """What the ego hit: a pedestrian it touched, else the road object nearest to its footprint
    (the one it crashed into), as a kind (pedestrian, vehicle, static) and a class."""
    if touched_walkers:
        other = touched_walkers[0]
    else:
        others = [o for o in list(road.vehicles) + list(road.objects) if o is not ego and hasattr(o, "dm_class")]
        other = min(others, key=lambda o: np.linalg.norm(o.position - ego.position) - o.diagonal / 2)
    cls = other.dm_class
    kind = "pedestrian" if cls == "pedestrian" else "static" if cls in ("traffic_cone", "barrier") else "vehicle"
    return {"time": round(time, 6), "kind": kind, "class": cls, "track_id": int(other.dm_id)}


def _snapshot(road, ego, time: float, previous_velocity, previous_yaw) -> Keyframe:
    heading = ego.heading
    velocity = np.array(ego.velocity, dtype=np.float64)
    if previous_velocity is None:
        accel_world = np.zeros(2)
        yaw_rate = 0.0
    else:
        accel_world = (velocity - previous_velocity) / SIM_DT
        yaw_rate = math.atan2(math.sin(heading - previous_yaw), math.cos(heading - previous_yaw)) / SIM_DT
    # highway-env's frame to the ego's (x forward, y left): rotate by -heading, flip y.
    c, s = math.cos(heading), math.sin(heading)
    accel_x = c * accel_world[0] + s * accel_world[1]
    accel_y = -(-s * accel_world[0] + c * accel_world[1])
    steering = -float(ego.action.get("steering", 0.0)) if getattr(ego, "action", None) else 0.0
    # The kinematic bicycle moves at the slip angle beta off its heading (highway-env's model).
    beta = math.atan(0.5 * math.tan(steering))
    velocity_x, velocity_y = ego.speed * math.cos(beta), ego.speed * math.sin(beta)
    can_bus = np.array([ego.speed, velocity_x, velocity_y, accel_x, accel_y, -yaw_rate, steering], np.float64)
    ego_state = EgoState(to_world_xy(ego.position), to_world_yaw(heading), can_bus)

    agents = []
    for obj in list(road.vehicles) + list(road.objects):
        if obj is ego or not hasattr(obj, "dm_class"):
            continue
        speed = float(getattr(obj, "speed", 0.0))
        velocity = to_world_xy(np.array(getattr(obj, "velocity", np.zeros(2)), dtype=np.float64))
        cls = obj.dm_class
        agents.append(
            Agent(
                track_id=obj.dm_id,
                cls=cls,
                center=np.array([*to_world_xy(obj.position), obj.dm_height / 2]),
                size=np.array([obj.WIDTH, obj.LENGTH, obj.dm_height]),
                yaw=to_world_yaw(obj.heading),
                velocity=velocity,
                moving=abs(speed) > 0.3,
            )
        )
    return Keyframe(time=time, ego=ego_state, agents=agents)


def _touching(a, b) -> bool:
    """Whether two road objects' footprints overlap."""
    from highway_env import utils

    return bool(utils.are_polygons_intersecting(a.polygon(), b.polygon(), np.zeros(2), np.zeros(2))[0])


def _undo_overlaps(road, rng: np.random.Generator) -> None:
    """Shrink back to a car any resized vehicle that now overlaps another one."""
    vehicles = road.vehicles
    for v in vehicles:
        if v.dm_class == "car" or v.dm_class == "ego":
            continue
        for u in vehicles:
            if u is v:
                continue
            gap = abs(v.lane_distance_to(u)) - (v.LENGTH + u.LENGTH) / 2
            same_lane = abs(v.lane.local_coordinates(u.position)[1]) < 2.5
            if same_lane and gap < 3.0:
                _set_size(v, "car", rng)
                break


def _lane_ahead(road, ego, distance: float, with_index: bool = False):
    """The lane and longitudinal position ``distance`` metres ahead of the ego along its route
    (with the lane's index first if ``with_index``), or None where the road ends first."""
    lane_index = ego.lane_index
    lane = road.network.get_lane(lane_index)
    s = lane.local_coordinates(ego.position)[0] + distance
    route = list(ego.route or [])  # next_lane pops what it passes: walk a copy, not the ego's own route
    for _ in range(6):
        if s <= lane.length - 10.0:
            return (lane_index, lane, s) if with_index else (lane, s)
        s -= lane.length
        end = lane.position(lane.length, 0.0)
        next_index = road.network.next_lane(lane_index, route=route, position=end, np_random=road.np_random)
        if next_index == lane_index:
            return None
        lane_index, lane = next_index, road.network.get_lane(next_index)
    return None


def _place_roadside(road, ego, rng: np.random.Generator, new_id, obstacle_class) -> int:
    """A row of traffic cones or barriers on the shoulder somewhere ahead (never on a lane:
    traffic ignores them). Returns how many were placed."""
    ahead = _lane_ahead(road, ego, float(rng.uniform(15.0, 120.0)), with_index=True)
    if ahead is None:
        return 0
    (from_node, to_node, _), _, s = ahead
    group = road.network.graph[from_node][to_node]
    right = rng.random() < 0.75
    edge = group[-1] if right else group[0]  # highway-env numbers the lanes from the left
    cls = "barrier" if rng.random() < 0.5 else "traffic_cone"
    spacing = 2.7 if cls == "barrier" else float(rng.uniform(2.5, 5.0))
    offset = (1.0 if right else -1.0) * (edge.width_at(s) / 2 + float(rng.uniform(1.4, 2.4)))
    lanes = [lane for to_dict in road.network.graph.values() for ls in to_dict.values() for lane in ls]
    placed = 0
    for k in range(int(rng.integers(3, 9))):
        s_k = s + k * spacing
        if s_k > edge.length:
            break
        position = edge.position(s_k, offset)
        if any(lane.on_lane(position, margin=0.5) for lane in lanes):
            continue
        # A barrier's long side (its width) runs along the road.
        heading = edge.heading_at(s_k) + (math.pi / 2 if cls == "barrier" else 0.0)
        obstacle = obstacle_class(road, position, heading)
        _set_size(obstacle, cls, rng)
        obstacle.dm_id = new_id()
        road.objects.append(obstacle)
        placed += 1
    return placed


def _place_sidewalk_walker(road, ego, rng: np.random.Generator, pedestrian_class, duration: float):
    """A pedestrian walking along the roadside (beside the outermost lane, off every lane) near
    the ego's path, on a straight stretch long enough for the whole scene; None if the spot
    drawn does not allow it."""
    from highway_env.road.lane import StraightLane

    ahead = _lane_ahead(road, ego, float(rng.uniform(-10.0, 80.0)), with_index=True)
    if ahead is None:
        return None
    (from_node, to_node, _), _, s = ahead
    edge = road.network.graph[from_node][to_node][-1]
    speed = float(rng.uniform(1.0, 1.6))
    forward = rng.random() < 0.5
    room = (edge.length - s) if forward else s
    if not isinstance(edge, StraightLane) or room < speed * duration + 5.0:
        return None
    position = edge.position(s, edge.width_at(s) / 2 + float(rng.uniform(1.6, 3.0)))
    lanes = [lane for to_dict in road.network.graph.values() for ls in to_dict.values() for lane in ls]
    if any(lane.on_lane(position, margin=1.0) for lane in lanes):
        return None
    walker = pedestrian_class(road, position, edge.heading_at(s) + (0.0 if forward else math.pi), speed)
    _set_size(walker, "pedestrian", rng)
    walker.collidable = False
    road.vehicles.append(walker)
    return walker


def _clear_lane_stretch(road, ego, lane, s_start: float, s_end: float) -> None:
    """Remove the traffic (never the ego) on ``lane`` between two longitudinal positions."""
    keep = []
    for v in road.vehicles:
        s, lat = lane.local_coordinates(v.position)
        if v is not ego and s_start <= s <= s_end and abs(lat) < lane.width_at(s) / 2 + 1.0:
            continue
        keep.append(v)
    road.vehicles = keep


def _drop_far_traffic(road, ego, radius: float) -> None:
    road.vehicles = [v for v in road.vehicles if v is ego or np.linalg.norm(v.position - ego.position) < radius]


def _saw_crossing_traffic(keyframes: list[Keyframe]) -> bool:
    """Whether a moving vehicle crossed the ego's heading (by more than 45 degrees) within
    30 m ahead at some keyframe."""
    for frame in keyframes:
        ego = frame.ego
        c, s = math.cos(ego.yaw), math.sin(ego.yaw)
        for agent in frame.agents:
            dx, dy = agent.center[:2] - ego.position
            x_ego, y_ego = c * dx + s * dy, -s * dx + c * dy
            relative_yaw = abs(math.atan2(math.sin(agent.yaw - ego.yaw), math.cos(agent.yaw - ego.yaw)))
            if agent.moving and 0 < x_ego < 30 and abs(y_ego) < 15 and 0.785 < relative_yaw < 2.356:
                return True
    return False


# --- road geometry -----------------------------------------------------------------------------


def _lane_samples(lane, s_range: tuple[float, float], step: float) -> np.ndarray:
    start, end = max(0.0, s_range[0]), min(lane.length, s_range[1])
    if end <= start:
        return np.zeros((0,))
    n = max(2, math.ceil((end - start) / step) + 1)
    return np.linspace(start, end, n)


def extract_road_geometry(
    road: Road, keyframes: list[Keyframe], margin: float = 150.0
) -> tuple[list[np.ndarray], list[MapLine]]:
    """The lane surfaces (polygons) and the map lines of the road near the ego's path, in the
    world frame.

    A lane side painted striped is a divider; a continuous one is a boundary unless another
    lane lies just beyond it (then it is a divider too, e.g. a two-way road's centre line).
    Lanes inside a junction (intersection nodes ``ir*``) keep their surface but no lines.
    """
    from highway_env.road.lane import LineType

    path = np.array([k.ego.position for k in keyframes])
    path_hw = np.stack([path[:, 0], -path[:, 1]], axis=-1)
    lanes = [lane for to_dict in road.network.graph.values() for lane_list in to_dict.values() for lane in lane_list]
    surfaces: list[np.ndarray] = []
    lines: list[MapLine] = []
    for from_node, to_dict in road.network.graph.items():
        for _, lane_list in to_dict.items():
            for lane in lane_list:
                s_path = [lane.local_coordinates(p)[0] for p in path_hw]
                s_range = (min(s_path) - margin, max(s_path) + margin)
                s = _lane_samples(lane, s_range, step=1.0)
                if len(s) < 2:
                    continue
                left = np.array([lane.position(si, -lane.width_at(si) / 2) for si in s])
                right = np.array([lane.position(si, lane.width_at(si) / 2) for si in s])
                if min(np.linalg.norm(left - p, axis=1).min() for p in path_hw) > margin:
                    continue
                surfaces.append(to_world_xy(np.concatenate([left, right[::-1]])))
                if from_node.startswith("ir"):
                    continue
                for side, edge in ((0, left), (1, right)):
                    line_type = lane.line_types[side]
                    if line_type == LineType.NONE:
                        continue
                    if line_type == LineType.STRIPED:
                        kind, style = "divider", "dashed"
                    else:
                        beyond = (side - 0.5) * (lane.width_at(s[len(s) // 2]) + 1.0)
                        probe = lane.position(s[len(s) // 2], beyond)
                        covered = any(other is not lane and other.on_lane(probe) for other in lanes)
                        kind, style = ("divider" if covered else "boundary"), "solid"
                    lines.append(MapLine(kind, style, to_world_xy(edge)))
    return surfaces, lines
