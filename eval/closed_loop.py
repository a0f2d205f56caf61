"""Closed-loop driving evaluation: a driver under test drives the ego over a fixed set of routes.

This module owns ``drivemamba eval closed-loop``: the route set, the drivers (the expert, constant
velocity, AD-MLP, a model through the ``Runtime`` interface), the metrics, and the table.

Routes: ``ROUTE_SCENES`` lists (scenario, scripted event) pairs over the world's scenarios and
events; route i is scene i of that list (cycled; ``ROUTE_COUNT`` routes by default, so every
pair comes three times) under a seed drawn from (route seed, i) with a key of its own, so the
routes are not the training data's scenes (``generate.scene_spec`` draws from (seed, i, 2)).
A route is first simulated with the expert (``world.simulate_scene``) for ``ROUTE_HORIZON_S``;
its road geometry is what the cameras render and what "on the road" means, and the route is the
expert's path from the start to the route's goal.

The goal lies past the scripted event, so that no driver completes a route before its event
has tested it. The world logs each event's site (``info['event_site']``): where its hazard
stands (the stopped vehicle, the last obstacle, the zebra crossing, the stopped vehicle that a
cut-out reveals, the junction's exit on the ego's route for crossing traffic), or where a moving
one is once its script has played (the braking lead when it stops braking, the cut-in vehicle
4 s after it appeared). The goal is the point of the expert's path ``ROUTE_BEYOND_M`` past the
site (projected onto the expert's path after the event began), or the expert's position after
``ROUTE_KEYFRAMES`` keyframes (15.5 s) if that is farther; routes without an event ("none")
end there. So where the expert stops or yields (it brakes behind an obstacle, waits for a
pedestrian, lets crossing traffic pass), the route goes on through the event: a driver that
ignores the hazard runs into it or, if it gets through, is scored like any driver on the whole
route. A draw of the scene whose event did not happen (its layout did not allow it), whose
expert crashed before the goal, did not get past the event's site within the simulation, or
reached the goal too late for the timeout to fit in it, is simulated again under the next
attempt's seed (``simulate_scene``'s retries, which the generator uses for an expert that
crashes; at most ``ROUTE_ATTEMPTS``; the report lists the attempt used).

The same seeded scene is then simulated again with the driver under test (``world.drive_scene``,
as long as the expert's run): at each keyframe the driver gets the keyframe and the route's
command (VAD's rule on the expert's next 3 s from where the expert passed the ego's current
route position, as the generator computes it from the expert's future) and plans 6 waypoints;
between keyframes the ego tracks that plan (``world.track_plan``). Traffic and seeds are the
expert's scene; they react to the driven ego. The scripted event happens where it happened for
the expert, as CARLA's scenarios trigger by location (``world.EventCue``): it begins once the
ego's progress along the route reaches the expert's when its event began (not at the event's
time: a driver faster than the expert would be past the place by then and meet no event), and
its hazard is put as far ahead as for the expert; what it does then reacts to the driven ego
(the lead that brakes is the one ahead of it, a cut-in cuts in ahead of it). So the run's own
event site can differ from the expert's: a run's goal is the route's goal or ``ROUTE_BEYOND_M``
past its own event's site, whichever is farther (``Route.run_goal``; the expert's path goes on
past the route's goal for this), and a run whose event is still to come, or has come and has
not yet played out, does not end as complete.

A run ends when the ego gets within ``ROUTE_END_M`` of its goal (route complete: only reaching
the goal completes a route), at its first collision (highway-env's crashed vehicles brake to a
stop and never drive again, so the route ends there, and what was driven until then counts),
when it is more than ``ROUTE_DEVIATION_M`` from the route (CARLA's route deviation), or after
``TIMEOUT_FACTOR`` times the expert's time to the run's goal (a timeout; the expert's time
includes its waiting at the event; CARLA's route timeouts are generous too).

Metrics per route (every 0.1 s simulation step counts), averaged over the routes:

- route completion: the progress along the route (projection of the ego's footprint centre
  onto the expert's path, never backwards) as a fraction of the run's goal; progress made while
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

The table gives each driver's Driving Score with a 95% confidence interval: a BCa bootstrap of
the mean over the routes (``scipy.stats.bootstrap``, seeded: the same runs give the same
interval). The JSON report keeps every driver's score on every route.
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
ROUTE_COUNT = 30  # routes per evaluation: ROUTE_SCENES three times over
ROUTE_KEYFRAMES = 32  # the scenes' logged keyframes: events begin in their first 14 s; a route is at least 15.5 s
ROUTE_BEYOND_M = 30.0  # the goal lies this far past the event's site along the expert's path
ROUTE_HORIZON_S = 45.0  # a route's scene is simulated this long (the expert's and every driver's run)
ROUTE_ATTEMPTS = 8  # draws of a route's scene tried for one that makes a route (see the module's docstring)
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


def route_specs(count: int = ROUTE_COUNT, seed: int = 0, keyframes: int = ROUTE_KEYFRAMES) -> list[SceneSpec]:
    """The first ``count`` routes' scene specs (ROUTE_SCENES cycled, each with its own seed)."""
    specs = []
    for i in range(count):
        scenario, event = ROUTE_SCENES[i % len(ROUTE_SCENES)]
        scene_seed = int(np.random.default_rng([seed, i, 11]).integers(2**31))
        specs.append(SceneSpec(f"route-{i:02d}", scenario, scene_seed, keyframes, event))
    return specs


# --- routes -------------------------------------------------------------------------------------


class RouteError(ValueError):
    """A scene that makes no route (see the module's docstring)."""


def route_future_keyframes(num_keyframes: int) -> int:
    """How many keyframes a route's scene is simulated past its logged ones: ROUTE_HORIZON_S in
    all, and at least the expert's 3 s of future that the commands read."""
    return max(round(ROUTE_HORIZON_S / (STEPS_PER_KEYFRAME * SIM_DT)) - num_keyframes, EGO_FUTURE_STEPS)


def _project(path: np.ndarray, cumulative: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """The arc length of the point of the polyline ``path`` nearest to ``point``, and the distance."""
    start, step = path[:-1], np.diff(path, axis=0)
    t = np.clip(((point - start) * step).sum(1) / np.maximum((step**2).sum(1), 1e-12), 0.0, 1.0)
    distances = np.linalg.norm(start + t[:, None] * step - point, axis=1)
    best = int(np.argmin(distances))
    return float(cumulative[best] + t[best] * (cumulative[best + 1] - cumulative[best])), float(distances[best])


@dataclass
class Route:
    """A route: the expert's run of its scene and, from it, the path to follow, its goal and the road."""

    spec: SceneSpec
    log: SceneLog  # the expert's run: its road geometry renders the cameras
    # [n, 2] the expert's footprint centre every SIM_DT over its whole run, on past the goal: a
    # run whose event happens farther along (run_goal) is measured along it too.
    path: np.ndarray
    cumulative: np.ndarray  # [n] arc length along the path
    road: object  # shapely geometry: the union of the lane surfaces, grown by ROAD_TOLERANCE_M
    goal_m: float | None = None  # the route's end along the path (None: the path's end)
    event_site_m: float | None = None  # the expert's event site along the path (None: no event site)

    @classmethod
    def from_expert(cls, spec: SceneSpec, log: SceneLog) -> Route:
        """The route of the expert's run ``log``: its goal past the event's site (module
        docstring); RouteError if the run makes no route."""
        import shapely

        if log.event != "none" and not log.event_triggered:
            raise RouteError(f"{spec.name}: the event {log.event} did not happen")
        if log.event != "none" and log.info.get("event_site") is None:
            raise RouteError(f"{spec.name}: the event {log.event} did not play out")
        trace = log.info["ego_trace"]
        path = trace[:, :2]
        cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        lanes = shapely.union_all([shapely.Polygon(p).buffer(0) for p in log.lane_surfaces])
        road = lanes.buffer(ROAD_TOLERANCE_M)
        shapely.prepare(road)
        base = float(cumulative[min((spec.num_keyframes - 1) * STEPS_PER_KEYFRAME, len(trace) - 1)])
        route = cls(spec, log, path, cumulative, road, base, None)
        site = log.info.get("event_site")
        if site is not None:
            route.event_site_m = route.site_along(site, cumulative[min(round(site["time"] / SIM_DT), len(trace) - 1)])
            route.goal_m = route.run_goal(route.event_site_m)
        if route.goal_m > cumulative[-1] - ROUTE_END_M:
            raise RouteError(f"{spec.name}: the expert did not get {ROUTE_BEYOND_M:g} m past the event's site")
        crash = log.info["ego_collision"]
        if crash is not None and crash["time"] <= route.expert_time_s + 1e-6:  # (later ones end no run of the route)
            raise RouteError(f"{spec.name}: the expert crashed at {crash['time']:.1f} s, before the goal")
        simulated = spec.num_keyframes + route_future_keyframes(spec.num_keyframes)
        if route.timeout_keyframes(route.goal_m) > simulated:
            raise RouteError(f"{spec.name}: the expert took {route.expert_time_s:.1f} s, too long for the timeout")
        return route

    @property
    def length(self) -> float:
        """The route's length: from the start to the goal along the expert's path."""
        return float(self.cumulative[-1] if self.goal_m is None else self.goal_m)

    def site_along(self, site: dict, s_from: float) -> float:
        """Where an event's site (``info['event_site']``) lies along the path: its projection onto
        the path from ``s_from`` (the ego's progress when the event began) on, so that a path that
        comes back near itself (a roundabout, a U-turn) is not matched at an earlier pass."""
        first = min(max(int(np.searchsorted(self.cumulative, s_from - 5.0)) - 1, 0), len(self.path) - 2)
        position = np.asarray(site["position"], dtype=np.float64)
        return _project(self.path[first:], self.cumulative[first:], position)[0]

    def run_goal(self, site_m: float | None) -> float:
        """A run's goal: the route's base end or ROUTE_BEYOND_M past the run's event site
        (``site_m`` along the path; None: no site), whichever is farther."""
        base = float(self.cumulative[min((self.spec.num_keyframes - 1) * STEPS_PER_KEYFRAME, len(self.path) - 1)])
        return base if site_m is None else max(base, site_m + ROUTE_BEYOND_M)

    def expert_steps(self, goal_m: float) -> int:
        """The expert's simulation steps from the start to ``goal_m`` along its path (its waiting
        included; its whole run where the goal lies beyond it)."""
        return min(int(np.searchsorted(self.cumulative, goal_m - ROUTE_END_M - 1e-9)), len(self.path) - 1)

    @property
    def expert_time_s(self) -> float:
        """The expert's time from the start to the route's goal."""
        return self.expert_steps(self.length) * SIM_DT

    def timeout_keyframes(self, goal_m: float) -> int:
        """How many keyframes (plans) a run to ``goal_m`` gets: TIMEOUT_FACTOR times the expert's."""
        return math.ceil(TIMEOUT_FACTOR * self.expert_steps(goal_m) / STEPS_PER_KEYFRAME)

    def event_cue(self):
        """The expert's scripted event as a cue for a driven run (``world.EventCue``): due once the
        ego's progress along the route reaches the expert's when its event began, its hazard put
        as far ahead as for the expert. None without a scripted event ("none", or crossing
        traffic: the intersection's own)."""
        from drivemamba.data.world import EVENT_SCRIPTS, EventCue

        site = self.log.info.get("event_site")
        if site is None or self.log.event not in EVENT_SCRIPTS:
            return None
        step = min(round(site["time"] / SIM_DT), len(self.path) - 1)
        return EventCue(_Reached(self, float(self.cumulative[step])), float(site["speed"]))

    def describe(self) -> dict:
        """The route as the report lists it."""
        s = self.spec
        return {
            "name": s.name, "scenario": s.scenario, "event": s.event, "seed": s.seed, "keyframes": s.num_keyframes,
            "attempt": self.log.attempts, "length_m": round(self.length, 2),
            "expert_time_s": round(self.expert_time_s, 2),
            "event_site_m": None if self.event_site_m is None else round(self.event_site_m, 2),
        }  # fmt: skip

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


class _Reached:
    """Whether the ego has reached ``target`` metres along a route (its progress, followed at every
    call, never backwards): an EventCue's ``due``."""

    def __init__(self, route: Route, target: float) -> None:
        self.route, self.target, self.s = route, target, 0.0

    def __call__(self, position: np.ndarray) -> bool:
        s, _ = self.route.locate(position, self.s)
        self.s = max(self.s, s)
        return self.s >= self.target


def prepare_route(spec: SceneSpec, attempts: int = ROUTE_ATTEMPTS) -> Route:
    """Simulate a route's scene with the expert for ROUTE_HORIZON_S; a draw of the scene that
    makes no route is simulated again under the next attempt's seed (``simulate_scene``'s
    retries, as for an expert that crashes), at most ``attempts`` times."""
    errors: list[str] = []

    def makes_route(log: SceneLog) -> bool:
        try:
            Route.from_expert(spec, log)
        except RouteError as error:
            errors.append(str(error))
            return False
        return True

    log = quietly(simulate_scene, spec, attempts, route_future_keyframes(spec.num_keyframes), makes_route)
    if len(errors) >= attempts:
        raise RouteError(f"no route in {attempts} attempts: " + "; ".join(errors))
    return Route.from_expert(spec, log)


# --- scoring ------------------------------------------------------------------------------------


def score_run(route: Route, log: SceneLog) -> dict:
    """The metrics of one run of ``route`` (the expert's own run or a driver's), from the ego's
    pose at every simulation step (``log.info['ego_trace']``), its first collision and where its
    event happened (the run's goal: ``Route.run_goal``)."""
    trace = log.info["ego_trace"]
    on_road = route.on_road(trace[:, :2])
    # The ego's progress along the route at every step (never backwards), up to a deviation.
    progress, s_best, deviated = [0.0], 0.0, None
    for i in range(1, len(trace)):
        s, distance = route.locate(trace[i, :2], s_best)
        if distance > ROUTE_DEVIATION_M:
            deviated = i
            break
        s_best = max(s_best, s)
        progress.append(s_best)
    site = log.info.get("event_site")
    if site is not None and route.goal_m is not None:  # (a route built by hand has a fixed end)
        at_start = progress[min(round(site["time"] / SIM_DT), len(progress) - 1)]
        goal = route.run_goal(route.site_along(site, at_start))
    else:
        goal = route.length
    on_road_progress, off_road_steps = 0.0, 0
    outcome, end = ("deviated", deviated) if deviated is not None else ("timeout", len(trace) - 1)
    for i in range(1, len(progress)):
        on_road_progress += (progress[i] - progress[i - 1]) if on_road[i] else 0.0
        off_road_steps += int(not on_road[i])
        if progress[i] >= goal - ROUTE_END_M:
            outcome, end = "completed", i
            break
    collision = log.info["ego_collision"]
    if collision is not None and collision["time"] > end * SIM_DT + 1e-6:
        collision = None  # after the route ended
    if collision is not None:
        outcome = "collision"
    completion = min(1.0, on_road_progress / max(goal - ROUTE_END_M, 1e-6))
    penalty = PENALTIES[collision["kind"]] if collision else 1.0
    return {
        "route": route.spec.name,
        "scenario": route.spec.scenario,
        "event": route.log.event,
        "event_happened": bool(log.event_triggered),
        "route_length_m": round(goal, 2),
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


CI_LEVEL = 0.95
CI_RESAMPLES = 9999
CI_SEED = 0


def bootstrap_ci(values: Sequence[float], seed: int = CI_SEED) -> tuple[float, float] | None:
    """A 95% confidence interval of the mean of ``values`` (one per route): scipy's BCa bootstrap
    under a seeded generator, so that the same scores give the same interval. None for fewer
    than two routes; where every route scored the same there is nothing to resample (BCa is
    undefined): the interval is that score."""
    from scipy.stats import bootstrap

    data = np.asarray(values, dtype=np.float64)
    if len(data) < 2:
        return None
    if np.ptp(data) == 0.0:
        return float(data[0]), float(data[0])
    low, high = bootstrap((data,), np.mean, confidence_level=CI_LEVEL, n_resamples=CI_RESAMPLES, method="BCa",
                          rng=np.random.default_rng(seed)).confidence_interval  # fmt: skip
    if not (math.isfinite(low) and math.isfinite(high)):  # BCa's acceleration can be undefined for heavy ties
        low, high = bootstrap((data,), np.mean, confidence_level=CI_LEVEL, n_resamples=CI_RESAMPLES,
                              method="percentile", rng=np.random.default_rng(seed)).confidence_interval  # fmt: skip
    return float(low), float(high)


def summarize(runs: Sequence[dict]) -> dict:
    """The averages over the routes (CARLA's Driving Score is the mean of the routes' scores), and
    the Driving Score's bootstrap 95% confidence interval over the routes."""
    n = max(len(runs), 1)
    return {
        "routes": len(runs),
        "route_completion": 100.0 * sum(r["route_completion"] for r in runs) / n,
        "collisions_per_route": sum(sum(r["collisions"].values()) for r in runs) / n,
        "collisions_by_kind": {kind: sum(r["collisions"][kind] for r in runs) for kind in PENALTIES},
        "off_road_s": sum(r["off_road_s"] for r in runs) / n,
        "driving_score": sum(r["driving_score"] for r in runs) / n,
        "driving_score_ci95": bootstrap_ci([r["driving_score"] for r in runs]),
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
    under the route's command. The run's goal moves past its own event's site once the world
    reports it (the events react to the driven ego: it may meet them elsewhere than the expert
    did), and while the event may still happen the run does not end as complete."""

    def __init__(self, route: Route, policy: Policy) -> None:
        self.route, self.policy = route, policy
        self.s = 0.0
        self.progress: list[tuple[float, float]] = []  # (time, progress) at each keyframe
        self.goal = route.length
        self.site_seen = False
        self.history: list[Keyframe] = []
        self.max_keyframes = route.timeout_keyframes(self.goal)
        self.invalid_plans = 0  # plans with NaN or infinite waypoints, replaced by standing still
        policy.start(route)

    def __call__(self, keyframe: Keyframe) -> np.ndarray | None:
        s, distance = self.route.locate(keyframe.ego.position, self.s)
        self.s = max(self.s, s)
        self.progress.append((keyframe.time, self.s))
        site = keyframe.event_site
        if site is not None and not self.site_seen and self.route.goal_m is not None:
            self.site_seen = True
            at_start = max((p for t, p in self.progress if t <= site["time"] + 1e-6), default=0.0)
            self.goal = self.route.run_goal(self.route.site_along(site, at_start))
            self.max_keyframes = self.route.timeout_keyframes(self.goal)
        complete = self.s >= self.goal - ROUTE_END_M and not keyframe.event_pending
        if complete or distance > ROUTE_DEVIATION_M or len(self.history) >= self.max_keyframes:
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
        from drivemamba.core.rig import DEFAULT_HEIGHT, DEFAULT_WIDTH, camera_rig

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

        from drivemamba.core.frame import build_frame, stack_frames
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
        pose = ego_to_world_matrix(keyframe)
        one = build_frame(np.stack(pixels), intrinsics, cam_to_ego, pose, time_delta, status.status, command)
        return stack_frames([one])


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
    from drivemamba.engine.models import load_runtime as server_runtime
    from drivemamba.engine.settings import EngineSettings

    source = {"checkpoint": checkpoint, "onnx": onnx, "variant": variant, "runtime": runtime}
    return server_runtime(EngineSettings(**source, seed=seed, threads=threads))


# --- the evaluation -------------------------------------------------------------------------------


def run_route(route: Route, policy: Policy) -> tuple[SceneLog, RouteDriver]:
    """A policy's run of a route: the world's log of it and the driver that drove it."""
    driver = RouteDriver(route, policy)
    future = route_future_keyframes(route.spec.num_keyframes)  # as long as the expert's run: the same scene
    return quietly(drive_scene, route.spec, route.log.attempts - 1, driver, future, route.event_cue()), driver


def drive(route: Route, policy: Policy | None) -> dict:
    """One route's metrics for a policy (None: the expert, scored on its own run)."""
    if policy is None:
        return score_run(route, route.log) | {"invalid_plans": 0}
    log, driver = run_route(route, policy)
    return score_run(route, log) | {"invalid_plans": driver.invalid_plans}


def evaluate(
    policies: Sequence[Policy | None], specs: Sequence[SceneSpec], progress: bool = True
) -> tuple[dict[str, dict], list[dict]]:
    """Every policy (None: the expert) over every route: per-route metrics and the summary,
    keyed by the policy's name; and the routes as driven (``Route.describe``)."""
    from tqdm import tqdm

    names = ["expert" if p is None else p.name for p in policies]
    results: dict[str, dict] = {name: {"routes": []} for name in names}
    routes = []
    steps = len(specs) * (1 + sum(p is not None for p in policies))
    with tqdm(total=steps, desc="closed loop", unit="route", disable=not progress) as bar:
        for spec in specs:
            bar.set_postfix_str(f"{spec.name} {spec.scenario}/{spec.event}: expert")
            route = prepare_route(spec)
            routes.append(route.describe())
            bar.update(1)
            for name, policy in zip(names, policies, strict=True):
                bar.set_postfix_str(f"{spec.name} {spec.scenario}/{spec.event}: {name}")
                results[name]["routes"].append(drive(route, policy))
                bar.update(policy is not None)
    for entry in results.values():
        entry["summary"] = summarize(entry["routes"])
    return results, routes


def format_table(results: dict[str, dict]) -> str:
    columns = ("route compl. %", "collisions/route", "off-road s", "driving score", "DS 95% CI", "success %")
    width = max(len(name) for name in results) + 2
    lines = [f"{'driver':<{width}}" + "".join(f"{c:>18}" for c in columns)]
    for name, entry in results.items():
        s = entry["summary"]
        ci = s.get("driving_score_ci95")
        cells = [f"{v:>18.2f}" for v in (s["route_completion"], s["collisions_per_route"], s["off_road_s"],
                                          s["driving_score"])]  # fmt: skip
        cells.append(f"{f'[{ci[0]:.2f}, {ci[1]:.2f}]' if ci else '-':>18}")
        cells.append(f"{s['success_rate']:>18.2f}")
        lines.append(f"{name:<{width}}" + "".join(cells))
    n = next(iter(results.values()))["summary"]["routes"] if results else 0
    lines.append(f"({n} routes; collisions: pedestrian x0.50, vehicle x0.60, static x0.65 on the Driving Score; "
                 "the interval: BCa bootstrap over the routes, seeded)")  # fmt: skip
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
    results, routes = evaluate(policies, specs, progress)
    return {
        "settings": settings or {},
        "routes": routes,
        "route_rule": {
            "beyond_event_m": ROUTE_BEYOND_M,
            "min_keyframes": specs[0].num_keyframes if specs else None,
            "horizon_s": ROUTE_HORIZON_S,
            "timeout_factor": TIMEOUT_FACTOR,
        },
        "confidence_interval": {
            "statistic": "mean Driving Score over the routes",
            "method": "BCa bootstrap (scipy.stats.bootstrap)",
            "level": CI_LEVEL,
            "resamples": CI_RESAMPLES,
            "seed": CI_SEED,
        },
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
    parser.add_argument("--routes", type=int, default=ROUTE_COUNT, help="how many routes (cycling the set)")
    parser.add_argument("--route-seed", type=int, default=0, help="seed of the routes' scenes")
    parser.add_argument(
        "--keyframes", type=int, default=ROUTE_KEYFRAMES,
        help="the routes' logged keyframes (0.5 s): their events begin in them; a route is at least this long",
    )  # fmt: skip
    parser.add_argument("--drivers", default=",".join(DRIVERS), help=f"comma-separated, of {', '.join(DRIVERS)}")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads of the model's runtime")
    parser.add_argument("--out", default=None, help="write the report as JSON here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
