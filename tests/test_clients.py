"""The Python client against a real server process on 127.0.0.1 (the test variant)."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import pytest

from drivemamba.clients import AsyncDriveMambaClient, DriveMambaClient, ServerError
from drivemamba.engine.models import load_runtime
from drivemamba.model.drivemamba import example_frame
from drivemamba.server.settings import ServerSettings


@pytest.fixture(scope="module")
def server(tmp_path_factory, running_server):
    flags = {"--variant": "test", "--seed": "0", "--threads": "1", "--token": "t0k", "--warmup-frames": "1"}
    with running_server(tmp_path_factory.mktemp("server"), flags) as (base, _):
        yield base


def png(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    assert ok
    return data.tobytes()


def frames(cfg, n: int) -> list[dict]:
    out = []
    for k in range(n):
        f = {name: t.numpy() for name, t in example_frame(cfg, 1, seed=k).items()}
        f["ego_to_global"] = example_frame(cfg, 1, seed=0)["ego_to_global"].numpy()
        f["ego_to_global"][:, :3, 3] += 3.0 * k * f["ego_to_global"][:, :3, 0]
        out.append(f)
    return out


def images(cfg, frame: dict) -> dict[str, bytes]:
    return {name: png(frame["images"][0, i].transpose(1, 2, 0)) for i, name in enumerate(cfg.cameras)}


def cameras(cfg, frame: dict) -> dict:
    return {name: (frame["intrinsics"][0, i], frame["cam_to_ego"][0, i]) for i, name in enumerate(cfg.cameras)}


def test_a_stream_through_the_client_gets_what_the_runtime_gives(server):
    runtime = load_runtime(ServerSettings(variant="test", seed=0))
    cfg = runtime.config
    drive = frames(cfg, 3)
    state = runtime.initial_state(1)
    with DriveMambaClient(server, token="t0k") as client:
        assert client.ready()
        stream = client.stream("veh-1", cameras(cfg, drive[0]))
        for k, frame in enumerate(drive):
            frame["time_delta"] = np.array([0.5 if k else 0.0], np.float32)
            result = stream.send(images(cfg, frame), 100.0 + 0.5 * k, frame["ego_to_global"][0], frame["can_bus"][0])
            expected, state = runtime.step(frame, state)
            np.testing.assert_allclose(result.plan.trajectory, expected["plan_commanded"][0], atol=1e-4)
            assert result.frame_index == k
        assert stream.resets == [0]  # a new stream starts from empty memory, then carries it
        with pytest.raises(ValueError, match="timestamps must increase"):
            stream.send(images(cfg, drive[0]), 100.0, drive[0]["ego_to_global"][0])
        assert stream.frames == 3


def test_server_errors_are_typed_and_change_nothing(server):
    cfg = load_runtime(ServerSettings(variant="test", seed=0)).config
    frame = frames(cfg, 1)[0]
    with DriveMambaClient(server, token="t0k") as client:
        client.register("veh-2", cameras(cfg, frame))
        partial = dict(list(images(cfg, frame).items())[:5])  # a camera missing
        with pytest.raises(ServerError) as error:
            client.post_frame("veh-2", partial, 1.0, frame["ego_to_global"][0])
        assert error.value.status == 422
        result = client.post_frame("veh-2", images(cfg, frame), 1.0, frame["ego_to_global"][0])
        assert result.frame_index == 0  # the refused frame left the stream as it was
    with DriveMambaClient(server, token="wrong") as client, pytest.raises(ServerError) as error:
        client.model()
    assert error.value.status == 401


def test_the_async_client_posts_frames(server):
    cfg = load_runtime(ServerSettings(variant="test", seed=0)).config
    frame = frames(cfg, 1)[0]

    async def run():
        async with AsyncDriveMambaClient(server, token="t0k") as client:
            await client.register("veh-3", cameras(cfg, frame))
            return await client.post_frame("veh-3", images(cfg, frame), 5.0, frame["ego_to_global"][0], top_k=3)

    result = asyncio.run(run())
    assert result.stream_id == "veh-3" and result.memory.reset and len(result.detections) <= 3


@pytest.mark.parametrize("flag", ["--no-progress", "--quiet"])
def test_loadtest_takes_no_progress_as_the_other_commands_do(server, capsys, flag):
    from drivemamba.cli import main

    argv = ["loadtest", "--server", server, "--token", "t0k", "--concurrency", "1", "--duration", "0.5"]
    assert main([*argv, "--warmup", "0", "--min-requests", "1", flag]) == 0
    captured = capsys.readouterr()
    assert "%|" not in captured.err and "level" not in captured.err  # no tqdm bar
    assert captured.out.strip()  # the table
