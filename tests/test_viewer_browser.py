"""The live viewer in a real browser: headless Chromium (Debian's package, driven over the DevTools
protocol by ``bench/viewer.py``'s ``Chromium``) loads the page of a real server (``--variant
test``, a token set) while the Python client streams a generated drive-log folder through it.

It checks that the page lists the streams, draws the chosen stream's last frame with as many
boxes as the answer has detections at or above the page's threshold, follows a new frame and a
moved threshold, and runs without an error (a script or style refused by the page's
Content-Security-Policy is one); the screenshot is kept under the test's tmp_path and copied to
docs/viewer.png (the README's picture)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from drivemamba.bench.viewer import CHROMIUM, Chromium
from drivemamba.clients.client import DriveMambaClient
from drivemamba.data.dataset import DriveLogDataset
from drivemamba.data.drives import drives

TOKEN = "browser-token"
FLAGS = {"--variant": "test", "--seed": "0", "--threads": "1", "--warmup-frames": "1", "--token": TOKEN}
DOCS_SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "viewer.png"


@pytest.fixture(scope="module")
def chromium() -> str:
    """Debian's chromium, installed here if it is missing and we may (root)."""
    if shutil.which(CHROMIUM):
        return CHROMIUM
    if os.geteuid() != 0:
        pytest.skip(f"{CHROMIUM} is missing and installing it needs root: apt-get install chromium")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for command in (["apt-get", "update"], ["apt-get", "install", "-y", "--no-install-recommends", "chromium"]):
        done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
        if done.returncode != 0:
            pytest.skip(f"installing chromium failed ({' '.join(command)}): {done.stderr[-500:]}")
    if not shutil.which(CHROMIUM):
        pytest.skip(f"apt-get installed chromium but there is no {CHROMIUM}")
    return CHROMIUM


def count_at(answer, threshold: float) -> int:
    return sum(1 for d in answer.detections if d.score >= threshold)


def page_state(browser: Chromium) -> dict:
    return browser.evaluate(
        """({
            updates: Number(document.body.dataset.updates),
            streams: [...document.querySelectorAll('#streams tbody tr')].map((r) => r.dataset.streamId),
            count: Number(document.getElementById('streams').dataset.count),
            frame: document.getElementById('detail').dataset.frameIndex,
            stream: document.getElementById('detail').dataset.streamId,
            boxes: Number(document.getElementById('bev').dataset.boxes),
            projected: Number(document.getElementById('cameras').dataset.boxes),
            cameras: document.querySelectorAll('#cameras canvas').length,
            search: location.search,
            status: document.getElementById('status').textContent,
        })"""
    )


def test_the_viewer_shows_live_streams_in_a_browser(chromium, running_server, eval_drive_folder, tmp_path):
    dataset = DriveLogDataset(eval_drive_folder, width=160, height=64)
    scenes = drives(dataset)
    assert len(scenes) >= 2
    with running_server(tmp_path, FLAGS) as (base, _), DriveMambaClient(base, token=TOKEN) as client:
        streams, answers, held_back = {}, {}, {}
        for drive in scenes:  # every scene but its last frame, which comes once the page is open
            stream_id = f"drive-{drive.scene_name}"
            streams[stream_id] = client.stream(stream_id, drive.rig)
            frames = list(drive.frames())
            for frame in frames[:-1]:
                answers[stream_id] = streams[stream_id].send(
                    frame.images, frame.timestamp, frame.ego_to_global, frame.can_bus, frame.command,
                    score_threshold=0.0, top_k=500,
                )  # fmt: skip
            held_back[stream_id] = frames[-1]
        chosen = sorted(streams)[-1]
        scores = sorted(d.score for d in answers[chosen].detections)
        assert scores, "the test model gave no detection to draw"
        threshold = round(scores[len(scores) // 2], 4)  # about half the boxes pass

        with Chromium(chromium) as browser:
            browser.open(f"{base}/?token={TOKEN}&threshold={threshold}&stream={chosen}")
            last_index = str(answers[chosen].frame_index)
            browser.wait_for(f"document.getElementById('detail').dataset.frameIndex === '{last_index}'")
            state = page_state(browser)
            assert state["streams"] == sorted(streams) and state["count"] == len(streams)
            assert state["stream"] == chosen and state["cameras"] == 6
            assert "token" not in state["search"]  # out of the address bar once read
            assert state["boxes"] == count_at(answers[chosen], threshold) > 0
            assert state["status"].startswith("live")

            # a new frame shows up on its own
            frame = held_back[chosen]
            newer = streams[chosen].send(
                frame.images, frame.timestamp, frame.ego_to_global, frame.can_bus, frame.command,
                score_threshold=0.0, top_k=500,
            )  # fmt: skip
            browser.wait_for(f"document.getElementById('detail').dataset.frameIndex === '{newer.frame_index}'", 15)
            assert page_state(browser)["boxes"] == count_at(newer, threshold)

            # the threshold slider redraws the same frame
            browser.evaluate(
                "(() => { const s = document.getElementById('threshold'); s.value = '0.9';"
                " s.dispatchEvent(new Event('input')); })()"
            )
            assert page_state(browser)["boxes"] == count_at(newer, 0.9)
            browser.evaluate(
                f"(() => {{ const s = document.getElementById('threshold'); s.value = '{min(threshold, 1.0)}';"
                " s.dispatchEvent(new Event('input')); })()"
            )
            shot = browser.screenshot(tmp_path / "viewer.png")
            assert page_state(browser)["updates"] >= 2
            assert browser.errors() == []
    assert shot.stat().st_size > 10_000
    shutil.copyfile(shot, DOCS_SCREENSHOT)
