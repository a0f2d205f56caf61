"""The package as users install it: the wheel's contents, the console script, the CLI."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUBPACKAGES = ["model", "export", "server", "clients", "data", "train", "eval", "bench"]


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
