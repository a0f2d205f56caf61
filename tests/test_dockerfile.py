"""The Dockerfile against the Makefile and pyproject.toml, so that the image's install cannot drift
from the one the README describes (Docker is not run here: these read the files)."""

from __future__ import annotations

import ast
import importlib.metadata
import json
import re
import shlex
import tomllib
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
SERVE_EXTRAS = {"server"}  # what `make serve` installs, and the image
PIP_OPTIONS_WITH_VALUES = {"-i", "--index-url", "--extra-index-url", "-f", "--find-links", "-c", "--constraint"}


def logical_lines(text: str) -> list[str]:
    """Lines with their backslash continuations joined and comments dropped."""
    text = re.sub(r"\\\n", " ", text)
    return [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]


def makefile_variables(text: str) -> dict[str, str]:
    return {m[1]: m[2].strip() for m in re.finditer(r"^([A-Z_]+)\s*[:?]?=\s*(.*)$", text, re.MULTILINE)}


def pip_installs(lines: list[str], variables: dict[str, str], pattern: str) -> list[list[str]]:
    """The arguments of every ``pip install`` in ``lines``, with ``pattern``-style variables filled in."""
    installs = []
    for line in lines:
        for command in re.split(r"&&|;", line):
            filled = re.sub(pattern, lambda m: variables[m[1]], command)
            words = shlex.split(filled)
            if "pip" in words and "install" in words:
                args, kept = iter(words[words.index("install") + 1 :]), []
                for arg in args:
                    if arg in PIP_OPTIONS_WITH_VALUES:
                        next(args)
                    elif not arg.startswith("-") and arg != "pip":  # pip: "install --upgrade pip"
                        kept.append(arg)
                installs.append(kept)
    return installs


def split_install(args: list[list[str]]) -> tuple[dict[str, Requirement], list[set[str]]]:
    """Requirements by name, and the extras of each install of the project itself, in order."""
    requirements, extras = {}, []
    for arg in (a for install in args for a in install):
        project = re.fullmatch(r"(?:\.|drivemamba|/\S+/drivemamba-\S*\.whl)(?:\[(.*)\])?", arg)
        if project:
            extras.append({e.strip() for e in (project[1] or "").split(",") if e.strip()})
            continue
        requirement = Requirement(arg)
        requirements[requirement.name.lower()] = requirement
    return requirements, extras


def makefile_install() -> tuple[dict[str, Requirement], list[set[str]]]:
    text = (ROOT / "Makefile").read_text()
    variables = makefile_variables(text)
    recipe = [line for line in logical_lines(text) if "pip install" in line]
    args = pip_installs(recipe, variables, r"\$\(([A-Z_]+)\)")
    return split_install(args)


def dockerfile() -> tuple[list[str], dict[str, Requirement], list[set[str]]]:
    lines = logical_lines((ROOT / "Dockerfile").read_text())
    args = dict(re.fullmatch(r"ARG (\w+)=(\S+)", line).groups() for line in lines if line.startswith("ARG "))
    runs = [line for line in lines if line.startswith("RUN ")]
    requirements, extras = split_install(pip_installs(runs, args, r"\$\{(\w+)\}"))
    return lines, requirements, extras


def test_the_image_installs_what_the_makefile_installs():
    make_requirements, make_extras = makefile_install()
    _, docker_requirements, docker_extras = dockerfile()
    assert {"torch", "torchvision"} <= set(make_requirements)
    for name, requirement in make_requirements.items():  # torch, torchvision and anything added later
        assert name in docker_requirements, f"the Makefile installs {requirement}, the Dockerfile does not"
        assert docker_requirements[name].specifier == requirement.specifier, (name, docker_requirements[name])
    assert SERVE_EXTRAS in make_extras, "make serve installs the server extra"
    assert docker_extras and docker_extras[-1] == SERVE_EXTRAS, "the image installs the server extra only"


def test_the_image_pins_numpy_as_the_project_does():
    _, docker_requirements, _ = dockerfile()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    served = project["dependencies"] + extras["server"] + extras["model"]  # what the image's install declares
    declared = {Requirement(r).name.lower(): Requirement(r) for r in served}
    numpy = docker_requirements["numpy"]
    (pin,) = [s.version for s in numpy.specifier if s.operator == "=="]
    assert pin == importlib.metadata.version("numpy"), "the image's numpy is not the tested environment's"
    assert declared["numpy"].specifier.contains(pin)
    ml_dtypes = docker_requirements["ml_dtypes"]
    assert set(ml_dtypes.specifier) <= set(declared["ml_dtypes"].specifier)  # the declared cap (0.6+ needs numpy 2)
    for name in ("torch", "torchvision"):
        (version,) = [s.version for s in docker_requirements[name].specifier]
        assert declared[name].specifier.contains(version), f"pyproject.toml does not admit {name} {version}"


def test_the_image_serves_the_embedded_model_as_a_non_root_user_with_a_health_check():
    lines, _, _ = dockerfile()
    stages = [line.split()[1] for line in lines if line.startswith("FROM ")]
    assert stages and all(stage == "python:3.11-slim" for stage in stages)
    users = [line.split()[1] for line in lines if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    assert any(line.split()[1:] == ["8000", "8001"] for line in lines if line.startswith("EXPOSE "))
    env = " ".join(line for line in lines if line.startswith("ENV "))
    assert "DRIVEMAMBA_HOST=0.0.0.0" in env
    (health,) = [line for line in lines if line.startswith("HEALTHCHECK ")]
    command = json.loads(health[health.index("CMD") + 3 :])
    assert command[:2] == ["python", "-c"] and "/healthz" in command[2]
    ast.parse(command[2])  # valid Python
    (cmd,) = [line for line in lines if line.startswith("CMD ")]
    serve = json.loads(cmd[3:])
    assert serve[:2] == ["drivemamba", "serve"]
    assert not {"--onnx", "--checkpoint", "--variant"} & set(serve), "the default CMD serves the embedded model"


def test_the_build_context_keeps_what_pip_install_needs():
    ignored = set(logical_lines((ROOT / ".dockerignore").read_text()))
    for needed in ("pyproject.toml", "README.md", "model", "server"):  # README: the project's readme field
        assert needed not in ignored
    assert {".git", ".venv"} <= ignored
