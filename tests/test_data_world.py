"""The synthetic world: frames, classes and sizes, the expert ego, events, determinism."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from drivemamba.data.nuscenes_format import driving_command, world_to_ego_xy
from drivemamba.data.world import (
    KEYFRAME_DT,
    OBJECT_CLASSES,
    SceneSpec,
    simulate_scene,
    to_world_xy,
    to_world_yaw,
)


@pytest.fixture(scope="module")
def logs():
    specs = {
        "highway": SceneSpec("h", "highway", 3, 16, "none"),
        "two_way": SceneSpec("t", "two_way", 3, 16, "none"),
        "intersection": SceneSpec("i", "intersection", 5, 20, "crossing_traffic"),
    }
    return {key: simulate_scene(spec) for key, spec in specs.items()}


def test_every_scenario_event_is_a_known_event():
    from drivemamba.data.world import EVENTS, SCENARIO_EVENTS, SCENARIOS

    assert set(SCENARIO_EVENTS) == set(SCENARIOS)
    assert {e for events in SCENARIO_EVENTS.values() for e in events} == set(EVENTS)


def test_screen_axes_become_a_right_handed_z_up_frame():
    # highway-env's y points down the screen and its heading turns clockwise on screen.
    assert np.allclose(to_world_xy(np.array([3.0, 4.0])), [3.0, -4.0])
    assert math.isclose(to_world_yaw(math.pi / 2), -math.pi / 2)  # screen-down = world -Y
    assert math.isclose(to_world_yaw(0.3), -0.3)


def test_motion_agrees_with_yaw_and_speed(logs):
    for log in logs.values():
        frames = log.keyframes
        for a, b in itertools.pairwise(frames):
            step = b.ego.position - a.ego.position
            distance = np.linalg.norm(step)
            if distance > 1.0:
                mean_yaw = math.atan2(
                    math.sin(a.ego.yaw) + math.sin(b.ego.yaw), math.cos(a.ego.yaw) + math.cos(b.ego.yaw)
                )
                assert step @ [math.cos(mean_yaw), math.sin(mean_yaw)] > 0.95 * distance
            mean_speed = (a.ego.can_bus[0] + b.ego.can_bus[0]) / 2
            assert distance == pytest.approx(mean_speed * KEYFRAME_DT, rel=0.1, abs=0.3)
            for agent in a.agents:
                speed = np.linalg.norm(agent.velocity)
                if speed > 1.0:  # velocity points along the box's yaw
                    assert agent.velocity @ [math.cos(agent.yaw), math.sin(agent.yaw)] > 0.95 * speed


def test_can_bus_agrees_with_the_motion(logs):
    from drivemamba.data.world import CAN_BUS_FIELDS
    from drivemamba.model.config import CAN_BUS_FIELDS as MODEL_FIELDS

    assert CAN_BUS_FIELDS == MODEL_FIELDS
    field = {name: i for i, name in enumerate(CAN_BUS_FIELDS)}
    log = logs["intersection"]  # a left turn
    can = np.array([k.ego.can_bus for k in log.keyframes])
    yaws = np.unwrap([k.ego.yaw for k in log.keyframes])
    assert yaws[-1] - yaws[0] > 1.0
    assert (can[:-1, field["yaw_rate"]] * KEYFRAME_DT).sum() == pytest.approx(yaws[-1] - yaws[0], rel=0.05)
    turning = np.abs(can[:, field["yaw_rate"]]) > 0.1
    assert turning.any()
    assert np.all(np.sign(can[turning, field["accel_y"]]) == np.sign(can[turning, field["yaw_rate"]]))  # centripetal
    assert np.all(np.sign(can[turning, field["steering"]]) == np.sign(can[turning, field["yaw_rate"]]))
    assert np.allclose(np.hypot(can[:, field["velocity_x"]], can[:, field["velocity_y"]]), can[:, field["speed"]])


def test_traffic_drives_on_the_right(logs):
    """Right-hand traffic: oncoming vehicles pass on the ego's left (positive y)."""
    oncoming = 0
    for frame in logs["two_way"].keyframes:
        for agent in frame.agents:
            relative = math.atan2(math.sin(agent.yaw - frame.ego.yaw), math.cos(agent.yaw - frame.ego.yaw))
            x, y = world_to_ego_xy(agent.center[:2], frame.ego.position, frame.ego.yaw)
            if abs(relative) > 2.8 and abs(x) < 60:
                oncoming += 1
                assert y > 1.0
    assert oncoming > 0


def test_objects_have_class_sizes(logs):
    seen = set()
    for log in logs.values():
        for frame in log.keyframes:
            for agent in frame.agents:
                spec = OBJECT_CLASSES[agent.cls]
                assert np.all(np.abs(agent.size / np.array(spec.mean_wlh) - 1) <= 2 * spec.spread + 1e-9)
                assert agent.center[2] == pytest.approx(agent.size[2] / 2)
                seen.add(agent.cls)
    assert {"car", "truck", "bus"} <= seen


def test_roadside_cones_and_barriers_stand_off_the_lanes():
    from shapely.geometry import Point, Polygon

    log = simulate_scene(SceneSpec("r", "highway", 0, 6, "none"))
    static = [a for a in log.keyframes[0].agents if a.cls in ("traffic_cone", "barrier")]
    assert log.info["roadside_objects"] == len(static) > 0
    lanes = [Polygon(p) for p in log.lane_surfaces]
    for agent in static:
        assert not any(lane.buffer(0.4).contains(Point(agent.center[:2])) for lane in lanes)
        assert min(lane.distance(Point(agent.center[:2])) for lane in lanes) < 3.0  # but beside the road
    # Traffic passes them at speed.
    assert min(k.ego.can_bus[0] for k in log.keyframes) > 15.0


def test_people_walk_beside_the_road_not_on_it():
    from shapely.geometry import Point, Polygon

    log = simulate_scene(SceneSpec("w", "u_turn", 2, 8, "none"))
    lanes = [Polygon(p) for p in log.lane_surfaces]
    walking = [a for k in log.keyframes for a in k.agents if a.cls == "pedestrian"]
    assert walking and all(a.moving for a in walking)
    for agent in walking:
        assert not any(lane.contains(Point(agent.center[:2])) for lane in lanes)
        assert 0.9 < np.linalg.norm(agent.velocity) < 1.7


@pytest.mark.parametrize(
    "scenario,event",
    [
        ("highway", "lead_brake"),
        ("highway", "stopped_vehicle"),
        ("highway", "obstacle"),
        ("highway", "cut_in"),
        ("highway", "cut_out"),
        ("two_way", "pedestrian_crossing"),
    ],
)
def test_events_happen_and_the_expert_copes(scenario, event):
    log = simulate_scene(SceneSpec("e", scenario, 11, 20, event))
    assert log.event == event and log.event_triggered
    assert not log.info["ego_crashed"]
    times = np.array([k.time for k in log.keyframes])
    after = times >= log.event_time
    speeds = np.array([k.ego.can_bus[0] for k in log.keyframes])
    if event == "lead_brake":
        # A vehicle ahead in the ego's lane sheds > 4 m/s within a second of some keyframe.
        braked = False
        for i in range(len(log.keyframes) - 2):
            a, b = log.keyframes[i], log.keyframes[i + 2]
            later = {x.track_id: np.linalg.norm(x.velocity) for x in b.agents}
            for x in a.agents:
                ahead_x, ahead_y = world_to_ego_xy(x.center[:2], a.ego.position, a.ego.yaw)
                if 0 < ahead_x < 80 and abs(ahead_y) < 2.5 and x.track_id in later:
                    braked |= np.linalg.norm(x.velocity) - later[x.track_id] > 4.0
        assert braked
    if event in ("stopped_vehicle", "obstacle", "cut_out"):
        # Something stands still ahead in the ego's way.
        frame = log.keyframes[int(np.flatnonzero(after)[0]) + 1]
        ahead = [world_to_ego_xy(a.center[:2], frame.ego.position, frame.ego.yaw) for a in frame.agents if not a.moving]
        assert any(20 < x < 150 and abs(y) < 2.5 for x, y in ahead)
    if event == "pedestrian_crossing":
        # A zebra is painted and mapped, and a pedestrian crosses it from right to left ahead.
        assert any(line.kind == "ped_crossing" for line in log.map_lines)
        sides = [
            world_to_ego_xy(a.center[:2], k.ego.position, k.ego.yaw)
            for k in log.keyframes
            for a in k.agents
            if a.cls == "pedestrian"
        ]
        ahead = [(x, y) for x, y in sides if x > 3.0]
        assert min(y for _, y in ahead) < -2.0 and max(y for _, y in ahead) > 2.0
    if event == "cut_out":
        # The vehicle just ahead of the ego when the event starts passes the stopped vehicle
        # ahead of it in the next lane: it swerved out, revealing it.
        k = log.keyframes[int(np.flatnonzero(after)[0]) + 1]
        in_lane = [(world_to_ego_xy(a.center[:2], k.ego.position, k.ego.yaw), a) for a in k.agents]
        in_lane = [(x, a) for (x, y), a in in_lane if x > 0 and abs(y) < 1.5]
        lead = min((x, a.track_id) for x, a in in_lane if a.moving)[1]
        stopped = min((x, a.track_id) for x, a in in_lane if not a.moving)[1]
        passed = False
        for k in log.keyframes:
            agents = {a.track_id: a for a in k.agents}
            if lead in agents and stopped in agents:
                x, y = world_to_ego_xy(agents[lead].center[:2], agents[stopped].center[:2], agents[stopped].yaw)
                passed |= x > 5.0 and abs(y) > 2.5
        assert passed
    if event in ("stopped_vehicle", "obstacle", "cut_in", "cut_out", "lead_brake", "pedestrian_crossing"):
        # The expert reacts: it brakes, or it leaves its lane.
        lateral = [
            abs(world_to_ego_xy(k.ego.position, log.keyframes[0].ego.position, log.keyframes[0].ego.yaw)[1])
            for k in log.keyframes
        ]
        assert speeds[after].min() < speeds[after][0] - 2.0 or max(lateral) > 2.0


def test_simulation_is_deterministic():
    a = simulate_scene(SceneSpec("d", "merge", 9, 6, "lead_brake"))
    b = simulate_scene(SceneSpec("d", "merge", 9, 6, "lead_brake"))
    for x, y in zip(a.keyframes, b.keyframes, strict=True):
        assert np.array_equal(x.ego.position, y.ego.position) and np.array_equal(x.ego.can_bus, y.ego.can_bus)
        assert [(g.track_id, *g.center) for g in x.agents] == [(g.track_id, *g.center) for g in y.agents]
    c = simulate_scene(SceneSpec("d", "merge", 10, 6, "lead_brake"))
    assert not all(
        np.array_equal(x.ego.position, y.ego.position) for x, y in zip(a.keyframes, c.keyframes, strict=True)
    )


def test_command_follows_vads_rule(logs):
    valid = np.ones(6, bool)
    straight = np.stack([np.arange(1, 7) * 5.0, np.zeros(6)], axis=-1)
    assert driving_command(straight, valid) == 2
    assert driving_command(straight + np.array([0, 2.5]), valid) == 1  # left is +y
    assert driving_command(straight - np.array([0, 2.5]), valid) == 0
    assert driving_command(straight - np.array([0, 1.9]), valid) == 2
    bent = straight.copy()
    bent[5, 1] = -3.0
    assert driving_command(bent, np.array([1, 1, 1, 1, 1, 0], bool)) == 2  # the last *valid* waypoint
    # The intersection scene's ego turns left: its command says so while it turns.
    log = logs["intersection"]
    commands = []
    for i in range(log.num_logged):
        frame = log.keyframes[i]
        future = np.array(
            [world_to_ego_xy(log.keyframes[i + k].ego.position, frame.ego.position, frame.ego.yaw) for k in range(1, 7)]
        )
        commands.append(driving_command(future, valid))
    total_turn = math.atan2(
        math.sin(log.keyframes[-1].ego.yaw - log.keyframes[0].ego.yaw),
        math.cos(log.keyframes[-1].ego.yaw - log.keyframes[0].ego.yaw),
    )
    expected = 1 if total_turn > 1.0 else 0 if total_turn < -1.0 else 2
    assert expected in commands
    if expected != 2:
        assert (1 - expected) not in commands  # never the opposite turn
