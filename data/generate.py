"""Generating a drive-log folder: scenes simulated, rendered and written in nuScenes format.

This module owns the generation job behind ``drivemamba data generate``: which scene gets
which scenario and seed, rendering its keyframes, turning a ``SceneLog`` into nuScenes table
rows and extra files (``nuscenes_format`` gives the layout), resuming an interrupted run, and
the final assembly of the tables.

Determinism and resuming: scene i depends only on (seed, i) and the options (scenario mix,
keyframes, resolution), never on how many scenes are asked for or on earlier scenes. Each
finished scene leaves ``_work/<scene>.json`` (its table rows and extras) after its images are
written, so a rerun skips finished scenes and redoes an unfinished one from scratch; the
options are stored in ``_work/options.json`` and a rerun with other options is refused.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from drivemamba.core.rig import DEFAULT_HEIGHT, DEFAULT_WIDTH, Camera, camera_rig
from drivemamba.core.vocabulary import CAMERAS, CAN_BUS_FIELDS, COMMANDS, MAP_RANGE
from drivemamba.data import nuscenes_format as nf
from drivemamba.data.world import (
    EGO_FUTURE_STEPS,
    EVENTS,
    FUTURE_KEYFRAMES,
    OBJECT_CLASSES,
    SCENARIOS,
    SceneLog,
    SceneSpec,
    quietly,
    simulate_scene,
)

WORK_DIR = "_work"
MAP_FILENAME = "maps/drivemamba_blank.png"
BASE_TIMESTAMP_US = 1_600_000_000_000_000
EXTRA_FILES = ("can_bus", "command", "ego_future", "agent_future", "map_vectors", "depth")


@dataclass(frozen=True)
class GenerateOptions:
    """Everything that decides a generated folder's content (besides the scene count)."""

    seed: int = 0
    num_keyframes: int = 20
    scenarios: tuple[str, ...] = tuple(SCENARIOS)
    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    val_every: int = 5  # every val_every-th scene (the last of each group) is synth_val
    jpeg_quality: int = 90
    version: str = nf.VERSION


def scene_spec(options: GenerateOptions, index: int) -> SceneSpec:
    """Scene ``index``'s spec: scenarios cycle through the mix in a seed-shuffled order."""
    order = np.random.default_rng([options.seed, 1]).permutation(len(options.scenarios))
    scenario = options.scenarios[int(order[index % len(order)])]
    seed = int(np.random.default_rng([options.seed, index, 2]).integers(2**31))
    return SceneSpec(name=f"scene-{index:04d}", scenario=scenario, seed=seed, num_keyframes=options.num_keyframes)


def scene_split(options: GenerateOptions, index: int) -> str:
    return nf.SPLIT_NAMES[1] if index % options.val_every == options.val_every - 1 else nf.SPLIT_NAMES[0]


def generate(
    out: str | os.PathLike,
    num_scenes: int,
    options: GenerateOptions = GenerateOptions(),
    progress: Callable[[int], None] | None = None,
    workers: int = 1,
) -> dict:
    """Generate (or finish generating) ``num_scenes`` scenes under ``out``. ``progress`` is
    called with the number of keyframes done since the last call. With ``workers`` > 1 the
    scenes are built in that many processes (the output is the same: each scene depends on
    its index only). Returns the summary (scene count, samples, event counts per split)."""
    out = Path(out)
    work = out / WORK_DIR
    work.mkdir(parents=True, exist_ok=True)
    _check_options(work, options)
    _write_map_mask(out)
    pending = [i for i in range(num_scenes) if not _fragment_path(out, i).exists()]
    if progress:
        progress((num_scenes - len(pending)) * options.num_keyframes)
    if workers > 1 and len(pending) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn, not fork: the parent may hold OpenMP / BLAS thread pools that a fork would copy mid-state.
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = [pool.submit(_build_and_store, out, index, options) for index in pending]
            for future in as_completed(futures):
                future.result()
                if progress:
                    progress(options.num_keyframes)
    else:
        for index in pending:
            _build_and_store(out, index, options, progress)
    return assemble(out, num_scenes, options)


def _fragment_path(out: Path, index: int) -> Path:
    return out / WORK_DIR / f"scene-{index:04d}.json"


def _build_and_store(
    out: Path, index: int, options: GenerateOptions, progress: Callable[[int], None] | None = None
) -> None:
    """Build scene ``index`` and store its fragment last, atomically: a scene without its
    fragment counts as not done and is built again."""
    fragment = build_scene(out, index, options, camera_rig(options.width, options.height), progress)
    path = _fragment_path(out, index)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(fragment))
    os.replace(tmp, path)


def _check_options(work: Path, options: GenerateOptions) -> None:
    path = work / "options.json"
    current = json.loads(json.dumps(asdict(options)))
    if path.exists():
        stored = json.loads(path.read_text())
        if stored != current:
            raise ValueError(f"{path} holds other options ({stored}); use a new --out folder or the same options")
    else:
        path.write_text(json.dumps(current, indent=1))


def _write_map_mask(out: Path) -> None:
    import cv2

    path = out / MAP_FILENAME
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        cv2.imwrite(str(path), np.zeros((8, 8), np.uint8))


def build_scene(
    out: Path,
    index: int,
    options: GenerateOptions,
    cameras: list[Camera],
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Simulate scene ``index``, write its images and depth maps, and return its table rows
    and extras (the fragment that ``assemble`` merges)."""
    import cv2

    from drivemamba.data.render import render_keyframe, scene_lighting

    spec = scene_spec(options, index)
    log = quietly(simulate_scene, spec)
    lighting = scene_lighting(np.random.default_rng([spec.seed, 3]))
    key = (options.seed, spec.name)
    scene_token = nf.token(*key, "scene")
    log_token = nf.token(*key, "log")
    start_us = BASE_TIMESTAMP_US + index * 100_000_000
    channels = [*CAMERAS, nf.LIDAR_NAME]

    tables: dict[str, list[dict]] = {name: [] for name in nf.TABLE_NAMES}
    extras: dict[str, dict] = {name: {} for name in EXTRA_FILES}
    calib_tokens = {}
    for camera in cameras:
        calib_tokens[camera.name] = nf.token(*key, "calib", camera.name)
        tables["calibrated_sensor"].append(
            {
                "token": calib_tokens[camera.name],
                "sensor_token": nf.token("sensor", camera.name),
                "translation": camera.cam_to_ego[:3, 3].tolist(),
                "rotation": nf.rotation_quaternion(camera.cam_to_ego[:3, :3]),
                "camera_intrinsic": camera.intrinsics.tolist(),
            }
        )
    calib_tokens[nf.LIDAR_NAME] = nf.token(*key, "calib", nf.LIDAR_NAME)
    tables["calibrated_sensor"].append(
        {
            "token": calib_tokens[nf.LIDAR_NAME],
            "sensor_token": nf.token("sensor", nf.LIDAR_NAME),
            "translation": [0.0, 0.0, nf.LIDAR_HEIGHT_M],
            "rotation": [1.0, 0.0, 0.0, 0.0],
            "camera_intrinsic": [],
        }
    )
    tables["log"].append(
        {
            "token": log_token,
            "logfile": spec.name,
            "vehicle": "drivemamba-ego",
            "date_captured": "2020-09-13",
            "location": f"synthetic-{spec.scenario}",
        }
    )

    n = log.num_logged
    sample_tokens = [nf.token(*key, "sample", i) for i in range(n)]
    timestamps = [start_us + round(log.keyframes[i].time * 1e6) for i in range(n)]
    sd_tokens = {ch: [nf.token(*key, "sd", ch, i) for i in range(n)] for ch in channels}
    annotations_by_track: dict[int, list[tuple[int, str]]] = {}
    annotation_rows: dict[str, dict] = {}
    track_class: dict[int, str] = {}

    for i in range(n):
        frame = log.keyframes[i]
        render_rng = np.random.default_rng([spec.seed, 4, i])
        images, visible, covered = render_keyframe(log, frame, cameras, lighting, render_rng)
        pose = {
            "rotation": nf.yaw_quaternion(frame.ego.yaw),
            "translation": [*frame.ego.position.tolist(), 0.0],
        }
        tables["sample"].append(
            {
                "token": sample_tokens[i],
                "timestamp": timestamps[i],
                "scene_token": scene_token,
                "prev": sample_tokens[i - 1] if i > 0 else "",
                "next": sample_tokens[i + 1] if i + 1 < n else "",
            }
        )
        for c, channel in enumerate(channels):
            stem = f"{spec.name}__{channel}__{timestamps[i]}"
            ego_pose_token = nf.token(*key, "ego_pose", channel, i)
            tables["ego_pose"].append({"token": ego_pose_token, "timestamp": timestamps[i], **pose})
            if channel == nf.LIDAR_NAME:
                filename, width, height, fileformat = f"samples/{channel}/{stem}.pcd.bin", 0, 0, "pcd"
                (out / filename).parent.mkdir(parents=True, exist_ok=True)
                (out / filename).write_bytes(b"")
            else:
                filename, width, height, fileformat = (
                    f"samples/{channel}/{stem}.jpg",
                    cameras[c].width,
                    cameras[c].height,
                    "jpg",
                )
                depth_name = f"depth/{channel}/{stem}.png"
                for path in (out / filename, out / depth_name):
                    path.parent.mkdir(parents=True, exist_ok=True)
                ok, jpeg = cv2.imencode(
                    ".jpg", images[c].rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, options.jpeg_quality]
                )
                assert ok
                (out / filename).write_bytes(jpeg.tobytes())
                depth = np.clip(np.round(images[c].depth * nf.DEPTH_SCALE), 0, 65535).astype(np.uint16)
                cv2.imwrite(str(out / depth_name), depth)
                extras["depth"][sd_tokens[channel][i]] = depth_name
            tables["sample_data"].append(
                {
                    "token": sd_tokens[channel][i],
                    "sample_token": sample_tokens[i],
                    "ego_pose_token": ego_pose_token,
                    "calibrated_sensor_token": calib_tokens[channel],
                    "timestamp": timestamps[i],
                    "fileformat": fileformat,
                    "is_key_frame": True,
                    "height": height,
                    "width": width,
                    "filename": filename,
                    "prev": sd_tokens[channel][i - 1] if i > 0 else "",
                    "next": sd_tokens[channel][i + 1] if i + 1 < n else "",
                }
            )

        # Annotations: objects within the radius; their futures in this sample's ego frame.
        for a, agent in enumerate(frame.agents):
            if np.linalg.norm(agent.center[:2] - frame.ego.position) > nf.ANNOTATION_RADIUS_M:
                continue
            spec_cls = OBJECT_CLASSES[agent.cls]
            attribute = spec_cls.attribute_moving if agent.moving else spec_cls.attribute_stopped
            ann_token = nf.token(*key, "ann", agent.track_id, i)
            annotation_rows[ann_token] = {
                "token": ann_token,
                "sample_token": sample_tokens[i],
                "instance_token": nf.token(*key, "instance", agent.track_id),
                "visibility_token": nf.visibility_token(visible[a] / covered[a] if covered[a] else 0.0),
                "attribute_tokens": [nf.token("attribute", attribute)] if attribute else [],
                "translation": agent.center.tolist(),
                "size": agent.size.tolist(),
                "rotation": nf.yaw_quaternion(agent.yaw),
                "prev": "",
                "next": "",
                "num_lidar_pts": int(visible[a]),
                "num_radar_pts": 0,
            }
            annotations_by_track.setdefault(agent.track_id, []).append((i, ann_token))
            track_class[agent.track_id] = agent.cls
            extras["agent_future"][ann_token] = _agent_future(log, i, agent.track_id)

        # The ego: CAN bus, future, command; the map around it.
        future, valid = _ego_future(log, i)
        extras["can_bus"][sample_tokens[i]] = np.round(frame.ego.can_bus, 5).tolist()
        extras["ego_future"][sample_tokens[i]] = {
            "trajectory": np.round(future, 4).tolist(),
            "valid": valid.tolist(),
        }
        extras["command"][sample_tokens[i]] = nf.driving_command(future, valid)
        lines = [
            (line.kind, nf.world_to_ego_xy(line.points, frame.ego.position, frame.ego.yaw)) for line in log.map_lines
        ]
        extras["map_vectors"][sample_tokens[i]] = nf.clip_map_lines(lines)
        if progress:
            progress(1)

    for track_id, anns in annotations_by_track.items():
        for j, (_, ann_token) in enumerate(anns):
            row = annotation_rows[ann_token]
            row["prev"] = anns[j - 1][1] if j > 0 else ""
            row["next"] = anns[j + 1][1] if j + 1 < len(anns) else ""
        tables["instance"].append(
            {
                "token": nf.token(*key, "instance", track_id),
                "category_token": nf.token("category", OBJECT_CLASSES[track_class[track_id]].category),
                "nbr_annotations": len(anns),
                "first_annotation_token": anns[0][1],
                "last_annotation_token": anns[-1][1],
            }
        )
    tables["sample_annotation"] = list(annotation_rows.values())
    tables["scene"].append(
        {
            "token": scene_token,
            "log_token": log_token,
            "nbr_samples": n,
            "name": spec.name,
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
            "description": f"scenario={spec.scenario}, event={log.event}, happened={log.event_triggered}",
        }
    )
    event = {
        "scenario": spec.scenario,
        "event": log.event,
        "happened": log.event_triggered,
        "event_time_s": log.event_time,
        "attempts": log.attempts,
        "seed": spec.seed,
        "split": scene_split(options, index),
    }
    return {
        "name": spec.name,
        "split": event["split"],
        "event": event,
        "tables": tables,
        "extras": extras,
        "log_token": log_token,
    }


def _ego_future(log: SceneLog, i: int) -> tuple[np.ndarray, np.ndarray]:
    """The ego's next EGO_FUTURE_STEPS keyframe positions in keyframe i's ego frame."""
    frame = log.keyframes[i]
    future = np.zeros((EGO_FUTURE_STEPS, 2))
    valid = np.zeros(EGO_FUTURE_STEPS, bool)
    for k in range(EGO_FUTURE_STEPS):
        if i + k + 1 < len(log.keyframes):
            future[k] = nf.world_to_ego_xy(log.keyframes[i + k + 1].ego.position, frame.ego.position, frame.ego.yaw)
            valid[k] = True
    return future, valid


def _agent_future(log: SceneLog, i: int, track_id: int) -> dict:
    """A track's next FUTURE_KEYFRAMES positions in keyframe i's ego frame, with validity."""
    frame = log.keyframes[i]
    future = np.zeros((FUTURE_KEYFRAMES, 2))
    valid = np.zeros(FUTURE_KEYFRAMES, bool)
    for k in range(FUTURE_KEYFRAMES):
        j = i + k + 1
        if j >= len(log.keyframes):
            break
        match = next((a for a in log.keyframes[j].agents if a.track_id == track_id), None)
        if match is not None:
            future[k] = nf.world_to_ego_xy(match.center[:2], frame.ego.position, frame.ego.yaw)
            valid[k] = True
    return {"trajectory": np.round(future, 4).tolist(), "valid": valid.tolist()}


def assemble(out: Path, num_scenes: int, options: GenerateOptions) -> dict:
    """Merge the finished scenes' fragments into the tables, splits and extra files."""
    fragments = [json.loads((out / WORK_DIR / f"scene-{i:04d}.json").read_text()) for i in range(num_scenes)]
    tables = nf.static_tables([f["log_token"] for f in fragments], list(CAMERAS), MAP_FILENAME)
    for name in nf.TABLE_NAMES:
        tables.setdefault(name, [])
    extras: dict[str, dict] = {name: {} for name in EXTRA_FILES}
    splits: dict[str, list[str]] = {name: [] for name in nf.SPLIT_NAMES}
    events = {}
    for fragment in fragments:
        for name, rows in fragment["tables"].items():
            tables[name].extend(rows)
        for name, values in fragment["extras"].items():
            extras[name].update(values)
        splits[fragment["split"]].append(fragment["name"])
        events[fragment["name"]] = fragment["event"]
    version_dir = out / options.version
    version_dir.mkdir(parents=True, exist_ok=True)
    for name in nf.TABLE_NAMES:
        _write_json(version_dir / f"{name}.json", tables[name])
    _write_json(version_dir / "splits.json", splits)
    _write_json(version_dir / "events.json", events)
    _write_json(version_dir / "can_bus.json", {"fields": list(CAN_BUS_FIELDS), "samples": extras["can_bus"]})
    _write_json(version_dir / "command.json", {"names": list(COMMANDS), "samples": extras["command"]})
    _write_json(version_dir / "ego_future.json", {"step_s": 0.5, "samples": extras["ego_future"]})
    _write_json(version_dir / "agent_future.json", {"step_s": 0.5, "annotations": extras["agent_future"]})
    map_range = {"x": MAP_RANGE[:2], "y": MAP_RANGE[2:]}
    _write_json(version_dir / "map_vectors.json", {"range": map_range, "samples": extras["map_vectors"]})
    _write_json(version_dir / "depth.json", {"scale": 1.0 / nf.DEPTH_SCALE, "files": extras["depth"]})
    return summarize(events, num_samples=len(tables["sample"]), num_annotations=len(tables["sample_annotation"]))


def _write_json(path: Path, value: object) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=0 if isinstance(value, list) else None))
    os.replace(tmp, path)


def summarize(events: dict[str, dict], num_samples: int, num_annotations: int) -> dict:
    """Scene, sample and annotation counts, and how often each event happened per split."""
    counts = {split: Counter() for split in nf.SPLIT_NAMES}
    scenarios = {split: Counter() for split in nf.SPLIT_NAMES}
    for event in events.values():
        if event["happened"]:
            counts[event["split"]][event["event"]] += 1
        else:
            counts[event["split"]]["none"] += 1
        scenarios[event["split"]][event["scenario"]] += 1
    return {
        "scenes": len(events),
        "samples": num_samples,
        "annotations": num_annotations,
        "events": {split: {e: counts[split][e] for e in EVENTS} for split in nf.SPLIT_NAMES},
        "scenarios": {split: dict(scenarios[split]) for split in nf.SPLIT_NAMES},
    }


def format_summary(summary: dict) -> str:
    """The event table of a summary, one row per split."""
    width = max(len(e) for e in EVENTS) + 2
    rows = [f"{'split':<12}" + "".join(f"{e:>{width}}" for e in EVENTS)]
    for split, counts in summary["events"].items():
        rows.append(f"{split:<12}" + "".join(f"{counts[e]:>{width}}" for e in EVENTS))
    return "\n".join(rows)


def parse_scenarios(text: str) -> tuple[str, ...]:
    names = tuple(s.strip().replace("-", "_") for s in text.split(",") if s.strip())
    unknown = [s for s in names if s not in SCENARIOS]
    if unknown:
        raise ValueError(f"unknown scenarios {unknown}; known: {', '.join(SCENARIOS)}")
    return names
