"""The live viewer under load: does the page keep up, and what does it cost the server?

``python -m drivemamba.bench.viewer`` starts a server (``--variant test`` by default), registers
``--streams`` streams (32) and keeps one frame of each in flight (``clients.loadtest``'s fleet),
for two windows of ``--duration`` seconds each: first with no page open (the baseline), then
with the viewer open in headless Chromium. It prints and writes (``--out FILE``, JSON):

- the page: how many times it updated in the window (the goal: at least once a second, on
  average: it polls every second, and a poll that a busy server answers late delays the next,
  which the longest gap between two updates, printed beside it, shows);
- the server: what the viewer costs it (the goal: at most 5% of its time). The page's requests
  in the loaded window are counted by route (``drivemamba_request_seconds``); each kind's CPU
  cost is then measured on its own (``--repeats`` requests in a row against the same 32 streams,
  no other load, the server's ``process_cpu_seconds_total`` read around them), and the data
  plane's per-frame bookkeeping is timed in process; their sum over the window is the viewer's
  CPU, given as a share of the server's CPU in that window. The routes' wall time (waits on a
  busy event loop included) and the frames/s with and without the page are printed beside it.

This module also owns ``Chromium``: a headless Chromium driven over the DevTools protocol on a
pipe (``--remote-debugging-pipe``: no port, no websocket library), which the viewer's browser
test uses too. It needs Debian's ``chromium`` package (``apt-get install chromium``).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import fcntl
import itertools
import json
import os
import queue
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--remote-debugging-pipe",
)
VIEWER_ROUTES = ("/", "/v1/viewer/streams", "/v1/streams/{stream_id}/last", "/v1/streams/{stream_id}/last/{camera}")


class BrowserError(RuntimeError):
    """The browser answered a command with an error, or went away."""


class Chromium:
    """Headless Chromium over the DevTools protocol on a pipe, one page (tab) at a time.

    ``with Chromium() as browser: browser.open(url); browser.wait_for("expr"); browser.screenshot(path)``.
    Events of the page (console messages, uncaught exceptions) are kept in ``events``.
    """

    def __init__(
        self, executable: str = CHROMIUM, width: int = 1600, height: int = 1000, timeout_s: float = 30
    ) -> None:
        self.timeout_s = timeout_s
        self.width, self.height = width, height
        self.profile = tempfile.TemporaryDirectory(prefix="drivemamba-chromium-")
        # our ends and the browser's; the browser reads commands on fd 3 and writes answers on fd 4
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        keep = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (to_browser_r, from_browser_w)]
        os.close(to_browser_r)
        os.close(from_browser_w)
        flags = [*CHROMIUM_FLAGS, f"--user-data-dir={self.profile.name}", f"--window-size={width},{height}"]
        self.log = tempfile.TemporaryFile()
        self.process = subprocess.Popen(
            ["/bin/bash", "-c", f'exec "$0" "$@" 3<&{keep[0]} 4>&{keep[1]}', executable, *flags, "about:blank"],
            pass_fds=keep,
            stdin=subprocess.DEVNULL,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        for fd in keep:
            os.close(fd)
        self._ids = iter(range(1, 1 << 62))
        self._answers: dict[int, queue.Queue] = {}
        self._lock = threading.Lock()
        self.events: list[dict] = []
        self.session: str | None = None
        self._reader = threading.Thread(target=self._read, name="chromium-cdp", daemon=True)
        self._reader.start()
        self.version = self.send("Browser.getVersion", session=False)["product"]

    # --- the protocol -------------------------------------------------------------------------

    def _read(self) -> None:
        buffer = b""
        with os.fdopen(self._from_browser, "rb", buffering=0) as pipe:
            while chunk := pipe.read(1 << 16):
                buffer += chunk
                *messages, buffer = buffer.split(b"\0")
                for raw in messages:
                    message = json.loads(raw)
                    if "id" in message:
                        with self._lock:
                            waiting = self._answers.pop(message["id"], None)
                        if waiting is not None:
                            waiting.put(message)
                    else:
                        self.events.append(message)
        with self._lock:
            for waiting in self._answers.values():
                waiting.put({"error": {"message": "the browser closed the pipe"}})
            self._answers.clear()

    def send(self, method: str, params: dict | None = None, session: bool = True) -> dict:
        """One command (to the open page's session unless ``session`` is false) and its result."""
        if self.process.poll() is not None:
            raise BrowserError(f"chromium exited with {self.process.returncode}: {self.output()[-2000:]}")
        ident = next(self._ids)
        message: dict[str, Any] = {"id": ident, "method": method, "params": params or {}}
        if session and self.session:
            message["sessionId"] = self.session
        waiting: queue.Queue = queue.Queue()
        with self._lock:
            self._answers[ident] = waiting
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        try:
            answer = waiting.get(timeout=self.timeout_s)
        except queue.Empty:
            raise BrowserError(f"chromium did not answer {method} in {self.timeout_s} s") from None
        if "error" in answer:
            raise BrowserError(f"{method}: {answer['error'].get('message')}")
        return answer.get("result", {})

    # --- the page -----------------------------------------------------------------------------

    def open(self, url: str) -> None:
        """A new tab showing ``url`` (the viewport is the browser's size)."""
        target = self.send("Target.createTarget", {"url": "about:blank"}, session=False)["targetId"]
        self.session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True}, session=False)[
            "sessionId"
        ]
        for domain in ("Page", "Runtime", "Log"):
            self.send(f"{domain}.enable")
        self.send(
            "Emulation.setDeviceMetricsOverride",
            {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False},
        )
        self.send("Page.navigate", {"url": url})

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (awaited if it is a promise)."""
        result = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in result:
            raise BrowserError(f"{expression!r} threw: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float = 30, every_s: float = 0.1) -> Any:
        """Poll ``expression`` until it is truthy; its value."""
        deadline = time.monotonic() + timeout_s
        while True:
            with contextlib.suppress(BrowserError):  # e.g. while the page is still navigating
                value = self.evaluate(expression)
                if value:
                    return value
            if time.monotonic() > deadline:
                raise BrowserError(f"{expression!r} was still falsy after {timeout_s} s; page errors: {self.errors()}")
            time.sleep(every_s)

    def screenshot(self, path: str | Path) -> Path:
        """A PNG of the whole page."""
        data = self.send("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True})["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path

    def errors(self) -> list[str]:
        """The page's uncaught exceptions and console errors (a refused Content-Security-Policy among them)."""
        found = []
        for event in list(self.events):
            params = event.get("params", {})
            if event.get("method") == "Runtime.exceptionThrown":
                details = params.get("exceptionDetails", {})
                found.append(details.get("exception", {}).get("description") or details.get("text", "exception"))
            elif event.get("method") == "Log.entryAdded":
                entry = params.get("entry", {})
                # a failed request the page handles (a frame replaced while its images loaded) is no error of its own
                if entry.get("level") == "error" and entry.get("source") != "network":
                    found.append(entry.get("text", ""))
            elif event.get("method") == "Runtime.consoleAPICalled" and params.get("type") == "error":
                found.append(" ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", [])))
        return found

    def output(self) -> str:
        self.log.seek(0)
        return self.log.read().decode(errors="replace")

    def close(self) -> None:
        with contextlib.suppress(BrowserError, OSError):
            if self.process.poll() is None:
                self.timeout_s = 5
                self.send("Browser.close", session=False)
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        with contextlib.suppress(OSError):
            os.close(self._to_browser)
        self.log.close()
        self.profile.cleanup()

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- the measurement ------------------------------------------------------------------------------


def metric_sums(text: str) -> dict[str, float]:
    """From a /metrics page: the viewer routes' request seconds and counts (in all and by route),
    the CPU seconds and the frames answered."""
    sums: dict[str, float] = {"viewer_s": 0.0, "frames": 0.0, "cpu_s": 0.0}
    for line in text.splitlines():
        kind = next((k for k in ("_sum{", "_count{") if line.startswith("drivemamba_request_seconds" + k)), None)
        if kind is not None:
            route = re.search(r'route="([^"]*)"', line)
            if route and route.group(1) in VIEWER_ROUTES:
                value = float(line.rsplit(" ", 1)[1])
                name = f"{route.group(1)} {kind.strip('_{')}"
                sums[name] = sums.get(name, 0.0) + value
                if kind == "_sum{":
                    sums["viewer_s"] += value
        elif line.startswith("drivemamba_frame_seconds_count{"):
            sums["frames"] += float(line.rsplit(" ", 1)[1])
        elif line.startswith("process_cpu_seconds_total "):
            sums["cpu_s"] = float(line.rsplit(" ", 1)[1])
    return sums


@contextlib.contextmanager
def serving(flags: dict[str, str]) -> Iterator[str]:
    """``python -m drivemamba.server`` on a free port (``bench.server.serve``), once it is ready:
    its URL."""
    from drivemamba.bench.server import serve, wait_ready

    with tempfile.TemporaryDirectory(prefix="drivemamba-bench-viewer-") as folder:
        log = Path(folder) / "server.log"
        with serve(flags, log) as (url, process):
            wait_ready(url, process, log)
            yield url


async def _load_window(url: str, streams: int, duration_s: float, seed: int, page: Chromium | None) -> dict:
    """Keep one frame of each stream in flight for ``duration_s``; the server's figures, and the
    page's updates when ``page`` is open."""
    import httpx

    from drivemamba.clients.client import AsyncDriveMambaClient
    from drivemamba.clients.loadtest import make_drivers, rig_for, run_level, synthetic_images

    async with AsyncDriveMambaClient(url, timeout=120, retries=0) as client:
        info = await client.model()
        frames = synthetic_images(info["cameras"], info["image_width"], info["image_height"], 4, seed)
        drivers = make_drivers(streams, info["can_bus_dim"], seed, prefix="viewer")
        for driver in drivers:
            await client.register(driver.stream_id, rig_for(info["cameras"], info["image_width"], info["image_height"]))
        await run_level(client, drivers, frames, streams, 2.0, 0.0)  # every stream has a last frame
        updates: list[tuple[float, int]] = []
        stop = asyncio.Event()

        async def watch() -> None:
            while not stop.is_set():
                count = await asyncio.to_thread(page.evaluate, "Number(document.body.dataset.updates)")
                updates.append((time.monotonic(), int(count)))
                await asyncio.sleep(0.05)

        watcher = asyncio.create_task(watch()) if page is not None else None
        before = metric_sums(httpx.get(f"{url}/metrics").text)
        started = time.monotonic()
        level = await run_level(client, drivers, frames, streams, duration_s, 0.0)
        wall = time.monotonic() - started
        after = metric_sums(httpx.get(f"{url}/metrics").text)
        stop.set()
        if watcher is not None:
            await watcher
        for driver in drivers:
            await client.delete(driver.stream_id)
    result = {
        "wall_s": round(wall, 3),
        "frames_per_s": round(level.fps, 3),
        "frame_errors": level.error_count,
        "viewer_route_s": round(after["viewer_s"] - before["viewer_s"], 4),
        "viewer_share": round((after["viewer_s"] - before["viewer_s"]) / wall, 5),
        "cpu_share": round((after["cpu_s"] - before["cpu_s"]) / wall, 4),
        "viewer_routes": {
            route: {
                "requests": int(after.get(f"{route} count", 0) - before.get(f"{route} count", 0)),
                "seconds": round(after.get(f"{route} sum", 0) - before.get(f"{route} sum", 0), 4),
            }
            for route in VIEWER_ROUTES
        },
    }
    if page is not None:
        changes = [t for (t, n), (_, m) in zip(updates[1:], updates, strict=False) if n != m]
        gaps = [b - a for a, b in itertools.pairwise(changes)]
        result["page_updates"] = len(changes)
        result["page_updates_per_s"] = round(len(changes) / wall, 3)
        result["page_longest_gap_s"] = round(max(gaps), 3) if gaps else None
        result["page_errors"] = page.errors()
    return result


async def _request_costs(url: str, streams: int, seed: int, repeats: int) -> dict[str, float]:
    """The server's CPU seconds per viewer request (HTTP, middleware and handler together), with
    ``streams`` streams that have a last frame and no other load: each kind of request
    ``repeats`` times in a row, the server's ``process_cpu_seconds_total`` read around them."""
    import httpx

    from drivemamba.clients.client import AsyncDriveMambaClient
    from drivemamba.clients.loadtest import make_drivers, rig_for, send_frame, synthetic_images

    async with AsyncDriveMambaClient(url, timeout=120, retries=0) as client:
        info = await client.model()
        cameras, width, height = info["cameras"], info["image_width"], info["image_height"]
        frames = synthetic_images(cameras, width, height, 1, seed)
        drivers = make_drivers(streams, info["can_bus_dim"], seed, prefix="cost")
        for driver in drivers:
            await client.register(driver.stream_id, rig_for(cameras, width, height))
            await send_frame(client, driver, frames[0], {})
        first = drivers[0].stream_id
        async with httpx.AsyncClient(base_url=url, timeout=60) as http:
            key = (await http.get(f"/v1/streams/{first}/last")).json()["key"]
            etag = f'"{key}"'
            requests = {
                "/v1/viewer/streams": ("/v1/viewer/streams", {}),
                "/v1/streams/{stream_id}/last (304)": (f"/v1/streams/{first}/last", {"If-None-Match": etag}),
                "/v1/streams/{stream_id}/last (200)": (f"/v1/streams/{first}/last", {}),
                "/v1/streams/{stream_id}/last/{camera}": (f"/v1/streams/{first}/last/{cameras[0]}?key={key}", {}),
            }
            costs = {}
            for name, (path, headers) in requests.items():
                before = metric_sums((await http.get("/metrics")).text)["cpu_s"]
                for _ in range(repeats):
                    assert (await http.get(path, headers=headers)).status_code in (200, 304)
                after = metric_sums((await http.get("/metrics")).text)["cpu_s"]
                costs[name] = round((after - before) / repeats, 6)
        for driver in drivers:
            await client.delete(driver.stream_id)
    return costs


def _record_cost(repeats: int = 20_000) -> float:
    """CPU seconds per frame of the data plane's viewer bookkeeping (``record_step`` + ``record_answer``)."""
    import numpy as np

    from drivemamba.engine.viewer_cache import ViewerCache

    cache = ViewerCache([f"CAM_{i}" for i in range(6)])
    k, t, pose = np.tile(np.eye(3), (6, 1, 1)), np.tile(np.eye(4), (6, 1, 1)), np.eye(4)
    answer = {"detections": [{}] * 50}
    images = {f"CAM_{i}": b"jpeg" for i in range(6)}
    started = time.process_time()
    for index in range(repeats):
        cache.record_step("s", index, float(index), pose, k, t, None, 1.0)
        cache.record_answer("s", index, answer, images, 2.0)
    return (time.process_time() - started) / repeats


def estimate_share(window: dict, costs: dict[str, float], record_s: float) -> dict:
    """The viewer's CPU seconds per second of the loaded window, from its requests' rates (what
    the page asked for; the page itself was loaded before the window) and their costs, and its
    share of the server's CPU in that window."""
    routes = window["viewer_routes"]
    wall = window["wall_s"]
    ok_last = routes["/v1/streams/{stream_id}/last"]["requests"]
    per_s = (
        routes["/v1/viewer/streams"]["requests"] * costs["/v1/viewer/streams"]
        + ok_last * costs["/v1/streams/{stream_id}/last (200)"]
        + routes["/v1/streams/{stream_id}/last/{camera}"]["requests"] * costs["/v1/streams/{stream_id}/last/{camera}"]
    ) / wall + window["frames_per_s"] * record_s
    return {
        "viewer_cpu_s_per_s": round(per_s, 5),
        "share_of_server_cpu": round(per_s / window["cpu_share"], 5) if window["cpu_share"] else None,
    }


def run(variant: str, streams: int, duration_s: float, seed: int, threads: int | None, repeats: int) -> dict:
    flags = {"--variant": variant, "--max-streams": str(max(64, streams))}
    if threads:
        flags["--threads"] = str(threads)
    with serving(flags) as url:
        baseline = asyncio.run(_load_window(url, streams, duration_s, seed, None))
        with Chromium() as browser:
            browser.open(f"{url}/")
            browser.wait_for("Number(document.body.dataset.updates) > 0")
            with_page = asyncio.run(_load_window(url, streams, duration_s, seed + 1, browser))
            version = browser.version
        costs = asyncio.run(_request_costs(url, streams, seed + 2, repeats))
    record_s = _record_cost()
    return {
        "variant": variant,
        "streams": streams,
        "chromium": version,
        "without_page": baseline,
        "with_page": with_page,
        "cpu_s_per_request": costs,
        "cpu_s_per_frame_recorded": round(record_s, 8),
        "estimate": estimate_share(with_page, costs, record_s),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivemamba.bench.viewer", description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", default="test", help="model variant with random weights (default test)")
    parser.add_argument("--streams", type=int, default=32, help="live streams (default 32)")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of each window (default 20)")
    parser.add_argument("--repeats", type=int, default=200, help="requests of each kind to cost (default 200)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="the server's intra-op threads")
    parser.add_argument("--out", default=None, help="write the figures to this JSON file")
    args = parser.parse_args(argv)
    if not shutil.which(CHROMIUM):
        print(f"{CHROMIUM} is missing: apt-get install chromium", file=sys.stderr)
        return 2
    report = run(args.variant, args.streams, args.duration, args.seed, args.threads, args.repeats)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    page, base, estimate = report["with_page"], report["without_page"], report["estimate"]
    share = estimate["share_of_server_cpu"]
    ok = page["page_updates_per_s"] >= 0.95 and share is not None and share <= 0.05
    print(
        f"page: {page['page_updates']} updates in {page['wall_s']:.0f} s, longest gap {page['page_longest_gap_s']} s; "
        f"server: the viewer took {1000 * estimate['viewer_cpu_s_per_s']:.1f} ms of CPU a second, "
        f"{100 * (share or 0):.2f}% of its CPU ({100 * page['viewer_share']:.2f}% of the window in the viewer's "
        f"routes, waits included); frames/s {base['frames_per_s']:.1f} without the page, "
        f"{page['frames_per_s']:.1f} with it: " + ("within the goals" if ok else "OUTSIDE the goals")
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
