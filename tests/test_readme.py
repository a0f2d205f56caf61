"""The README as a user's guide: at most 200 lines, links that lead somewhere, and a Python client
example that runs as written (from the repository root) against a real server process."""

from __future__ import annotations

import contextlib
import io
import itertools
import re
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_ADDRESS = "http://127.0.0.1:8000"  # where the example expects `make serve`


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, re.S | re.M)


def run_example(code: str, base: str) -> tuple[dict, str]:
    """Exec the example with only the server's address changed: its namespace and what it printed."""
    namespace: dict = {"__name__": "readme_example"}
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code.replace(README_ADDRESS, base), str(README), "exec"), namespace)
    return namespace, printed.getvalue()


def test_the_readme_is_at_most_200_lines():
    lines = README.read_text().splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines"


def test_the_readme_links_lead_to_files_that_exist():
    links = re.findall(r"\]\(([^)#\s]+)", README.read_text())
    assert links, "the README links to docs/"
    missing = [link for link in links if "://" not in link and not (ROOT / link).exists()]
    assert not missing, missing


def test_the_readme_python_example_runs_as_written_against_a_real_server(tmp_path, running_server, monkeypatch):
    (code,) = python_blocks(README.read_text())
    assert README_ADDRESS in code
    monkeypatch.chdir(ROOT)  # the example reads docs/example/ from the repository root
    # the real server process (python -m drivemamba.server, as drivemamba serve) on the embedded
    # default model, as `make serve` runs it, on free ports
    with running_server(tmp_path, {"--warmup-frames": "1"}) as (base, _):
        model = httpx.get(f"{base}/v1/model", timeout=30).json()
        first, printed = run_example(code, base)
        again, _ = run_example(code, base)  # re-registering the stream lets it run again

    for namespace in (first, again):
        result = namespace["result"]
        assert result.stream_id == "veh-1" and result.frame_index == 0
        assert result.memory.reset and result.memory.reason == "new"
        assert 1 <= len(result.detections) <= 2  # top_k=2, score_threshold=0
        for det in result.detections:
            assert det.label in model["detection_classes"]
            assert 0 <= det.score <= 1 and len(det.center) == 3
        plan = result.plan
        assert plan.command == "straight" and plan.step_s == 0.5 and len(plan.trajectory) == 6
        xs = [x for x, _ in plan.trajectory]
        # the ego drives straight at 25 m/s (meta.json's CAN bus): forward, and 1 s out lies near 25 m
        assert all(b > a for a, b in itertools.pairwise(xs)) and 15 < xs[1] < 35
        assert all(abs(y) < 5 for _, y in plan.trajectory)
    lines = printed.splitlines()
    assert lines[0].startswith("memory reset: True plan: [[")
    assert len(lines) == 1 + len(first["result"].detections)
    assert lines[1].split()[0] == first["result"].detections[0].label
