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
    from drivemamba.core.vocabulary import CAN_BUS_FIELDS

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
    # The event's site (where the closed loop's routes end past it): ahead of the ego when the
    # event began, and for a standing hazard, that hazard.
    site = log.info["event_site"]
    assert log.event_time <= site["time"] < log.event_time + 3.0
    before = log.keyframes[int(site["time"] / KEYFRAME_DT)]
    x, y = world_to_ego_xy(np.asarray(site["position"]), before.ego.position, before.ego.yaw)
    assert 0 < x < 250 and abs(y) < 8
    standing = {"stopped_vehicle": ("car", "truck", "bus"), "cut_out": ("car", "truck"),
                "obstacle": ("traffic_cone", "barrier")}.get(event, ())  # fmt: skip
    if standing:
        hazards = [a.center[:2] for a in log.keyframes[-1].agents if a.cls in standing and not a.moving]
        assert min(np.linalg.norm(np.subtract(hazards, site["position"]), axis=1)) < 1e-6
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


def _fingerprint(log) -> str:
    """A hash of everything a scene log holds (keyframes, boxes, the ego's trace, its collision,
    road geometry, map lines), floats rounded to 1e-6 so that the last bit of a libm does not count."""
    import hashlib
    import json

    digest = hashlib.sha256()

    def add(values) -> None:
        digest.update((np.round(np.asarray(values, dtype=np.float64), 6) + 0.0).tobytes())

    digest.update(f"{log.event}|{log.event_triggered}|{log.event_time}|{log.attempts}|{len(log.keyframes)}".encode())
    for k in log.keyframes:
        add([k.time, *k.ego.position, k.ego.yaw, *k.ego.can_bus])
        for a in k.agents:
            digest.update(f"{a.track_id}{a.cls}{a.moving}".encode())
            add([*a.center, *a.size, a.yaw, *a.velocity])
    add(log.info["ego_trace"])
    digest.update(json.dumps(log.info["ego_collision"], sort_keys=True).encode())
    digest.update(str(log.info["roadside_objects"]).encode())
    for polygon in log.lane_surfaces:
        add(polygon)
    for line in log.map_lines:
        digest.update(f"{line.kind}{line.style}".encode())
        add(line.points)
    return digest.hexdigest()[:16]


# (scenario, event, seed) -> fingerprint of simulate_scene(SceneSpec(.., 12 keyframes, event)): every
# scenario and every event, lead_brake with a lead already there (u_turn) and with one merged in
# (highway), an event drawn from the seed (merge, None).
PINNED_SCENES = {
    ("highway", "lead_brake", 11): "cecbf10046e27e21",
    ("u_turn", "lead_brake", 4): "1183252c9a193d84",
    ("highway", "stopped_vehicle", 11): "02e107eaa35ae70a",
    ("highway", "obstacle", 11): "8d7b6162d642c0ac",
    ("highway", "cut_in", 11): "c85857859f882ca3",
    ("highway", "cut_out", 11): "bf3b788179e431f4",
    ("two_way", "pedestrian_crossing", 11): "7a76fd1cbcafa435",
    ("intersection", "crossing_traffic", 5): "697394b0560fcb00",
    ("merge", "obstacle", 3): "fca9b9265733c99c",
    ("roundabout", "pedestrian_crossing", 8): "96ba9c21356666f9",
    ("exit", "stopped_vehicle", 6): "8411768de69ad0cd",
    ("merge", None, 9): "8ea85c4adf79fa8e",
}


def test_generated_scenes_are_as_before_the_event_scripts_became_functions():
    """A regression pin, not a check of correctness: the fingerprints were computed by the code
    before the scripted events moved out of one closure into a function each (``EVENT_SCRIPTS``);
    the exact float bytes of these 12 scenes, 11 more and a planned-ego drive of each were
    compared then and found identical. A change that alters any random draw or its order (or a
    new highway-env) moves them: generated data would then differ from earlier folders'."""
    from drivemamba.data.world import drive_scene, quietly

    scenes = {key: SceneSpec("fp", key[0], key[2], 12, key[1]) for key in PINNED_SCENES}
    got = {key: _fingerprint(quietly(simulate_scene, spec)) for key, spec in scenes.items()}
    assert got == PINNED_SCENES

    def keep_speed(keyframe):  # a driver in place of the expert: the event reacts to it
        return np.stack([float(keyframe.ego.can_bus[0]) * 0.5 * np.arange(1, 7), np.zeros(6)], axis=1)

    spec = SceneSpec("fp", "two_way", 11, 12, "pedestrian_crossing")
    assert _fingerprint(quietly(drive_scene, spec, 0, keep_speed)) == "abddfac6fadcfa85"


def test_an_unknown_event_is_refused():
    with pytest.raises(ValueError, match="unknown event"):
        simulate_scene(SceneSpec("x", "merge", 0, 4, "meteor"))


def test_events_log_their_site_and_scenes_run_as_long_as_asked():
    """The site of a scripted event: where its hazard stands (here a stopped vehicle), known from
    the moment it begins, carried by the keyframes from then on; a pending event says so."""
    from drivemamba.data.world import EVENT_SCRIPTS, EVENTS, FUTURE_KEYFRAMES, quietly

    assert set(EVENT_SCRIPTS) == {e for e in EVENTS if e not in ("none", "crossing_traffic")}
    log = quietly(simulate_scene, SceneSpec("s", "highway", 11, 12, "stopped_vehicle"), 6, FUTURE_KEYFRAMES + 6)
    assert len(log.keyframes) == 12 + FUTURE_KEYFRAMES + 6
    site = log.info["event_site"]
    assert site is not None and log.event_time <= site["time"] < log.event_time + 3.0
    stopped = [a for a in log.keyframes[-1].agents if not a.moving and a.cls in ("car", "truck", "bus")]
    assert min(np.linalg.norm(a.center[:2] - site["position"]) for a in stopped) < 1e-6
    for k in log.keyframes:  # a keyframe is taken before that step's event: the site comes after it
        assert (k.event_site == site) == (k.time > site["time"]) and (k.event_site is None) == (k.time <= site["time"])
        assert k.event_pending == (k.time <= site["time"])
