"""Closed-loop evaluation: routes, the plan-tracking ego, the metrics, the drivers and the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivemamba.data import nuscenes_format as nf
from drivemamba.data.world import SIM_DT, STEPS_PER_KEYFRAME, SceneLog, SceneSpec, drive_scene, quietly, track_plan
from drivemamba.eval import closed_loop as cl


class Replay:
    """Plans the expert's path ahead at the expert's own timing (from where the expert passed
    the ego's current route position): the controller's check."""

    name = "replay"

    def start(self, route):
        self.route, self.s = route, 0.0

    def plan(self, keyframe, command, history):
        route, trace = self.route, self.route.log.info["ego_trace"]
        self.s, _ = route.locate(keyframe.ego.position, self.s)
        step = min(int(np.searchsorted(route.cumulative, self.s)), len(route.cumulative) - 1)
        later = np.minimum(step + 5 * np.arange(1, 7), len(trace) - 1)
        return nf.world_to_ego_xy(trace[later, :2], keyframe.ego.position, keyframe.ego.yaw)


class StandStill:
    name = "stand still"

    def start(self, route):
        pass

    def plan(self, keyframe, command, history):
        return np.zeros((6, 2))


class SteerLeft:
    """Keeps its speed on an arc that turns 30 degrees left over the plan: off the road soon."""

    name = "steer left"

    def start(self, route):
        pass

    def plan(self, keyframe, command, history):
        speed = max(float(keyframe.ego.can_bus[0]), 5.0)
        yaws = np.radians(5.0) * np.arange(1, 7)
        steps = speed * 0.5 * np.stack([np.cos(yaws), np.sin(yaws)], axis=1)
        return np.cumsum(steps, axis=0)


@pytest.fixture(scope="module")
def route():
    # merge: the cheapest scene to simulate; no event, so the route is 20 keyframes (9.5 s) of the expert's drive.
    return cl.prepare_route(SceneSpec("r", "merge", 3, 20, "none"))


@pytest.fixture(scope="module")
def obstacle_route():
    """Merge, a barrier closing the ego's lane ~11 s in; the expert changes lanes past it. At
    30 m/s the constant-velocity ego is far ahead of the expert. (The scene's first draw makes
    no route, its expert does not get past the barrier in time: prepare_route simulates the
    next attempt.)"""
    return cl.prepare_route(SceneSpec("merge-obstacle", "merge", 10, cl.ROUTE_KEYFRAMES, "obstacle"))


def test_track_plan_steers_towards_the_plan_and_holds_its_speed():
    straight = np.array([[0.0, 0.0]] + [[5.0 * k, 0.0] for k in range(1, 7)])  # 10 m/s ahead
    steering, acceleration = track_plan(straight, 0.0, np.zeros(2), 0.0, 10.0, 4.8)
    assert steering == pytest.approx(0.0, abs=1e-9) and acceleration == pytest.approx(0.0, abs=1e-6)
    left = np.array([[0.0, 0.0]] + [[5.0 * k, 0.3 * k**2] for k in range(1, 7)])  # curving towards +y
    steering, _ = track_plan(left, 0.0, np.zeros(2), 0.0, 10.0, 4.8)
    assert steering > 0.02
    steering, acceleration = track_plan(np.zeros((7, 2)), 0.0, np.zeros(2), 0.0, 10.0, 4.8)
    assert steering == 0.0 and acceleration < -5.0  # a plan to stand still brakes hard
    faster = straight * 2  # 20 m/s: accelerate, within the limit
    assert 0 < track_plan(faster, 0.0, np.zeros(2), 0.0, 10.0, 4.8)[1] <= 4.0


def test_the_expert_and_a_driver_tracking_its_path_complete_the_route_without_infraction(route):
    expert = cl.drive(route, None)
    assert expert["outcome"] == "completed" and expert["success"]
    assert expert["route_completion"] == 1.0 and expert["driving_score"] == 100.0 and expert["off_road_s"] == 0.0
    replay = cl.drive(route, Replay())  # the same path, through the driver hook and the controller
    assert replay["outcome"] == "completed" and replay["success"], replay
    assert replay["collision"] is None and replay["off_road_s"] == 0.0
    assert replay["driving_score"] == 100.0


def test_standing_still_gets_low_route_completion(route):
    result = cl.drive(route, StandStill())
    assert result["outcome"] == "timeout" and not result["success"]
    assert result["route_completion"] < 0.35
    assert result["driving_score"] < 35.0


def test_steering_off_the_road_costs_off_road_time_and_score(route):
    result = cl.drive(route, SteerLeft())
    assert result["off_road_s"] > 0.5
    assert result["route_completion"] < 0.8 and not result["success"]
    assert result["driving_score"] < cl.drive(route, None)["driving_score"] - 20


def test_a_plan_that_is_not_finite_stands_the_ego_still(route):
    class Broken(StandStill):
        def plan(self, keyframe, command, history):
            return np.full((6, 2), np.nan)

    result = cl.drive(route, Broken())
    assert result["invalid_plans"] > 0 and result["outcome"] == "timeout"
    assert result["route_completion"] == pytest.approx(cl.drive(route, StandStill())["route_completion"])


def test_driving_is_deterministic(route):
    a = cl.drive(route, cl.ConstantVelocityPolicy())
    b = cl.drive(route, cl.ConstantVelocityPolicy())
    assert a == b


def test_scores_follow_the_leaderboard_rules():
    """A straight 100 m route on a 4 m wide road; the ego leaves the road for 20 m, then
    rear-ends a vehicle 5 m before the end."""
    import shapely

    path = np.stack([np.linspace(0, 100, 101), np.zeros(101)], axis=1)
    spec = SceneSpec("s", "highway", 0, 6, "none")
    road = shapely.box(-10, -2, 110, 2)
    x = np.arange(0, 95.5, 0.5)  # 5 m/s for 19 s
    y = np.where((x > 40) & (x <= 60), 5.0, 0.0)
    trace = np.stack([x, y, np.zeros_like(x)], axis=1)
    info = {"ego_trace": trace, "ego_collision": {"time": (len(x) - 1) * SIM_DT, "kind": "vehicle",
                                                  "class": "car", "track_id": 3}}  # fmt: skip
    log = SceneLog("s", "highway", 0, "none", False, None, [], 6, [], [], info=info)
    route = cl.Route(spec, log, path, np.linspace(0, 100, 101), road)
    result = cl.score_run(route, log)
    off_road_steps = int(((x > 40) & (x <= 60)).sum())
    assert result["off_road_s"] == pytest.approx(off_road_steps * SIM_DT)
    # 95 m of progress, the 20 m driven off the road not counted.
    assert result["route_completion"] == pytest.approx((95 - 20) / (100 - cl.ROUTE_END_M), abs=1e-6)
    assert result["outcome"] == "collision" and result["collisions"]["vehicle"] == 1
    assert result["driving_score"] == pytest.approx(100 * result["route_completion"] * 0.60)
    assert not result["success"]
    summary = cl.summarize([result, result | {"collision": None, "collisions": dict.fromkeys(cl.PENALTIES, 0)}])
    assert summary["collisions_per_route"] == 0.5


def test_a_route_goes_on_past_its_event_and_ignoring_it_does_not_score_100(obstacle_route):
    route = obstacle_route
    assert route.log.event_triggered and route.event_site_m is not None
    assert route.length == pytest.approx(route.event_site_m + cl.ROUTE_BEYOND_M)  # past the 15.5 s point
    assert route.length > route.run_goal(None) + 10.0
    expert = cl.drive(route, None)
    assert expert["outcome"] == "completed" and expert["driving_score"] == 100.0 and expert["event_happened"]

    log, _ = cl.run_route(route, cl.ConstantVelocityPolicy())
    result = cl.score_run(route, log)
    assert result["event_happened"] and result["driving_score"] < 100.0 and not result["success"]
    assert result["outcome"] == "collision" and result["collision"]["kind"] == "static"  # the barrier
    # The barrier went up where it did for the expert, when the faster ego got there: before the
    # event's drawn time, at which it would have been past the place.
    site, expert_site = log.info["event_site"], route.log.info["event_site"]
    assert site["time"] < route.log.event_time
    assert np.linalg.norm(np.subtract(site["position"], expert_site["position"])) < 5.0

    # The rule before: the route ended at the expert's 15.5 s position and the event came at its
    # time. The same driver scored 100 on the same scene.
    end = (route.spec.num_keyframes - 1) * STEPS_PER_KEYFRAME
    old = cl.Route(route.spec, route.log, route.path[: end + 1], route.cumulative[: end + 1], route.road)
    future = cl.route_future_keyframes(route.spec.num_keyframes)
    old_log = quietly(drive_scene, route.spec, route.log.attempts - 1, cl.RouteDriver(old, cl.ConstantVelocityPolicy()),
                      future)  # fmt: skip
    assert cl.score_run(old, old_log)["driving_score"] == 100.0


class ClockReplay:
    """Plans the expert's own trajectory by the clock (where it was 0.5 s, 1 s, ... after the
    keyframe's time): drives as the expert drove, through the driver hook and the controller."""

    name = "clock replay"

    def start(self, route):
        self.trace = route.log.info["ego_trace"]

    def plan(self, keyframe, command, history):
        step = round(keyframe.time / SIM_DT) + STEPS_PER_KEYFRAME * np.arange(1, 7)
        return nf.world_to_ego_xy(self.trace[np.minimum(step, len(self.trace) - 1), :2], keyframe.ego.position,
                                  keyframe.ego.yaw)  # fmt: skip


def test_driving_as_the_expert_drove_completes_the_obstacle_route(obstacle_route):
    result = cl.drive(obstacle_route, ClockReplay())
    assert result["outcome"] == "completed" and result["event_happened"], result
    assert result["driving_score"] == 100.0


def test_the_driving_score_interval_is_a_seeded_bootstrap_over_routes():
    scores = [0.0, 100.0, 60.0, 100.0, 35.0, 0.0, 100.0, 80.0]
    low, high = cl.bootstrap_ci(scores)
    assert low < np.mean(scores) < high and 0.0 <= low and high <= 100.0
    assert cl.bootstrap_ci(scores) == (low, high)  # seeded
    wide = cl.bootstrap_ci(scores[:4])
    assert wide[1] - wide[0] > high - low  # fewer routes, a wider interval
    assert cl.bootstrap_ci([100.0] * 5) == (100.0, 100.0) and cl.bootstrap_ci([42.0]) is None
    runs = [{"route_completion": s / 100, "collisions": dict.fromkeys(cl.PENALTIES, 0), "off_road_s": 0.0,
             "driving_score": s, "success": s == 100.0} for s in scores]  # fmt: skip
    summary = cl.summarize(runs)
    assert summary["driving_score_ci95"] == (low, high)
    table = cl.format_table({"a driver": {"summary": summary}})
    assert "DS 95% CI" in table and f"[{low:.2f}, {high:.2f}]" in table


def test_the_default_route_set_has_30_routes_over_every_scene():
    import argparse

    parser = argparse.ArgumentParser()
    cl.add_arguments(parser)
    assert parser.parse_args([]).routes == cl.ROUTE_COUNT >= 30
    specs = cl.route_specs()
    assert len(specs) == cl.ROUTE_COUNT and {(s.scenario, s.event) for s in specs} == set(cl.ROUTE_SCENES)


def test_route_seeds_are_not_the_generators_scene_seeds():
    from drivemamba.data.generate import GenerateOptions, scene_spec

    training = {scene_spec(GenerateOptions(seed=data_seed), i).seed for data_seed in range(3) for i in range(1000)}
    for seed in range(3):
        routes = {s.seed for s in cl.route_specs(30, seed)}
        assert len(routes) == 30 and not routes & training
    specs = cl.route_specs(12)
    assert [(s.scenario, s.event) for s in specs[:10]] == list(cl.ROUTE_SCENES)
    assert specs[10].scenario == cl.ROUTE_SCENES[0][0] and specs[10].seed != specs[0].seed


def test_the_model_drives_a_route_through_the_cli(tmp_path, capsys):
    from drivemamba.cli import main

    out = tmp_path / "closed_loop.json"
    flags = "--variant test --seed 0 --routes 1 --keyframes 4 --drivers expert,constant-velocity,model --threads 1"
    argv = ["eval", "closed-loop", *flags.split(), "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    table = capsys.readouterr().out
    assert "expert" in table and "constant velocity" in table and "model (test-random-0)" in table
    report = json.loads(out.read_text())
    assert set(report["drivers"]) == {"expert", "constant velocity", "model (test-random-0)"}
    model = report["drivers"]["model (test-random-0)"]
    assert model["summary"]["routes"] == 1 and len(model["routes"]) == 1
    run = model["routes"][0]
    assert {"route", "scenario", "event", "route_completion", "collisions", "driving_score", "outcome"} <= set(run)
    assert (run["route"], run["scenario"], run["event"]) == ("route-00", "merge", "obstacle")
    assert 0.0 <= run["route_completion"] <= 1.0 and 0.0 <= run["driving_score"] <= 100.0
    assert report["routes"][0]["length_m"] > report["routes"][0]["event_site_m"] and "DS 95% CI" in table
    assert run["outcome"] in ("completed", "collision", "deviated", "timeout")
    assert report["drivers"]["expert"]["summary"]["driving_score"] == 100.0
    assert math.isfinite(run["duration_s"]) and run["duration_s"] > 0
