"""The package as users install it: the wheel's contents, the console script, the CLI."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUBPACKAGES = ["core", "model", "export", "engine", "server", "clients", "data", "train", "eval", "bench"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    build = tmp_path_factory.mktemp("build")
    # A copy of the tracked tree, so that the build does not write into the checkout.
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    for name in files:
        if (ROOT / name).is_file():
            (build / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, build / name)
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(build)],
        check=True,
    )
    (path,) = out.glob("drivemamba-*.whl")
    return path


def test_wheel_has_one_top_level_package_and_no_tests(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"drivemamba"}
    assert all(f"drivemamba/{p}/__init__.py" in names for p in SUBPACKAGES)
    assert "drivemamba/model/csrc/selective_scan.c" in names  # the native kernel builds on first use
    # the embedded default model
    assert {"drivemamba/model/default_model/model.safetensors", "drivemamba/model/default_model/config.json"} <= set(
        names
    )
    assert not any(n.startswith("drivemamba/tests") for n in names)


def test_installed_wheel_imports_and_builds_the_native_kernel(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)], check=True
    )
    script = (
        "import drivemamba.model.ssm as s, drivemamba.export, drivemamba.server, drivemamba.clients; "
        "print(s.__file__); print(s.available_backends())"
    )
    env = dict(os.environ, PYTHONPATH=str(target), DRIVEMAMBA_CACHE_DIR=str(tmp_path / "cache"))
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, check=True
    ).stdout.splitlines()
    assert out[0].startswith(str(target))
    if shutil.which(os.environ.get("CC", "cc")):
        assert "native" in out[1]


def _cli(*args: str) -> subprocess.CompletedProcess:
    script = Path(sys.executable).with_name("drivemamba")
    return subprocess.run([str(script), *args], capture_output=True, text=True, check=True)


def test_console_script_help_and_version():
    from drivemamba import __version__

    assert "bench" in _cli("--help").stdout
    out = _cli("version").stdout
    assert f"drivemamba {__version__}" in out and "selective-scan backends: reference, chunked" in out


def test_bench_scan_runs_a_small_table():
    out = _cli("bench", "scan", "--lengths", "64", "--d", "8", "--n", "4", "--repeats", "1").stdout
    for backend in ("reference", "chunked"):
        assert backend in out
    assert "x reference" in out


CLIENT_MODULES = (
    "drivemamba.clients",
    "drivemamba.clients.client",
    "drivemamba.clients.replay",
    "drivemamba.clients.loadtest",
)


def test_the_client_imports_no_torch():
    # in a fresh interpreter: this one has torch loaded already
    script = (
        "import sys, importlib; "
        f"[importlib.import_module(m) for m in {CLIENT_MODULES!r}]; "
        "import drivemamba.core.schemas, drivemamba.data.dataset, drivemamba.eval.evaluate; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'torchvision')))"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_client_extra_installs_without_torch_and_replays_and_loadtests(
    wheel, tmp_path, eval_drive_folder, running_server
):
    """pip install "drivemamba[client]" into a fresh virtual environment (its dependencies from
    the package index, as a user gets them), then a replay and a load test against a real server."""
    venv = tmp_path / "client-venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python, cli = venv / "bin" / "python", venv / "bin" / "drivemamba"
    subprocess.run([str(python), "-m", "pip", "install", "-q", f"{wheel}[client]"], check=True)
    has = "import importlib.util as u; print([m for m in ('torch', 'fastapi', 'highway_env') if u.find_spec(m)])"
    assert subprocess.run([str(python), "-c", has], capture_output=True, text=True, check=True).stdout.strip() == "[]"
    help_text = subprocess.run([str(cli), "--help"], capture_output=True, text=True, check=True).stdout
    offered = {line.split()[0] for line in help_text.splitlines() if line.startswith("    ") and line.split()}
    assert {"replay", "loadtest"} <= offered and "serve" not in offered  # the server's libraries are not here

    with running_server(tmp_path, {"--variant": "test"}) as (url, _):
        replay = subprocess.run(
            [str(cli), "replay", "--server", url, "--data", str(eval_drive_folder), "--out", str(tmp_path / "replay"),
             "--streams", "2", "--no-progress"],
            capture_output=True, text=True,
        )  # fmt: skip
        assert replay.returncode == 0, replay.stdout + replay.stderr
        results = json.loads((tmp_path / "replay" / "results.json").read_text())
        assert len(results["results"]) == 16  # every frame of the folder's 4 scenes answered
        assert "metrics" in json.loads((tmp_path / "replay" / "metrics.json").read_text())
        load = subprocess.run(
            [str(cli), "loadtest", "--server", url, "--concurrency", "2", "--duration", "2", "--warmup", "0",
             "--max-trials", "1", "--json", str(tmp_path / "load.json"), "--quiet"],
            capture_output=True, text=True,
        )  # fmt: skip
        assert load.returncode == 0, load.stdout + load.stderr
        levels = json.loads((tmp_path / "load.json").read_text())
        assert levels["levels"] and all(lv["frames"] > 0 and lv["errors"] == {} for lv in levels["levels"])


def _python(version: str) -> str | None:
    """An interpreter of that version on this machine (on the PATH, or one pyenv installed)."""
    pyenv = sorted(Path.home().glob(f".pyenv/versions/{version}*/bin/python{version}"))
    for found in [shutil.which(f"python{version}"), *map(str, pyenv)]:
        if found and subprocess.run([found, "--version"], capture_output=True).returncode == 0:
            return found
    return None


@pytest.mark.skipif(_python("3.13") is None, reason="no Python 3.13 on this machine")
def test_the_core_installs_and_imports_on_python_3_13_with_numpy_2(wheel, tmp_path):
    """The base install (no extras) is the torch-free core; away from nuscenes-devkit's numpy pin
    it takes numpy 2 on Python 3.13."""
    venv = tmp_path / "py313"
    subprocess.run([_python("3.13"), "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", str(wheel)], check=True)
    script = (
        "import numpy, drivemamba.core.config as c, drivemamba.core.contract as k, drivemamba.core.schemas as s; "
        "cfg = c.DriveMambaConfig.variant('nano'); "
        "print(numpy.__version__.split('.')[0], [x.name for x in k.frame_spec(cfg)][0], "
        "s.FrameMeta.model_validate({'timestamp': 1.0, 'ego_to_global': numpy.eye(4).tolist()}).command_index())"
    )
    out = subprocess.run([str(python), "-c", script], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["2", "images", "2"]
