"""The wheel holds the product and its data only: every product package, the dashboard's
static files, the licence, and none of bench/, tests/ or docs/; and from an installed wheel
`swarm bench` says where the bench runs; and (slow) a fresh venv installs the wheel the way
deploy/companion/README.md says, runs its commands from outside the checkout, and flies.

The wheel is built offline, with this environment's setuptools (``--no-build-isolation``),
from a copy of the checkout, so the build leaves nothing in the checkout."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
import urllib.request
import zipfile
from pathlib import Path

import pytest
from emulate_helpers import free_udp_ports

from coordinator.cli import build_parser
from coordinator.swarm import ROOT, free_port

PRODUCT = ("agent", "agent/vehicles", "coordinator", "sim", "dashboard", "protocol", "faults")
SETUPTOOLS_MIN = (77,)  # PEP 639 license metadata (license-files)
LEFT_OUT = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__",
                                  ".mypy_cache", ".pytest_cache", ".ruff_cache", ".hypothesis",
                                  "runs", "test-output")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The wheel built from a copy of the checkout, and the build's output."""
    version = importlib.metadata.version("setuptools")
    if tuple(int(p) for p in version.split(".")[:1]) < SETUPTOOLS_MIN:
        pytest.fail(f"setuptools {version} cannot build this project (needs >= 77): "
                    "run `make venv`")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=LEFT_OUT)
    out = tmp / "dist"
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps",
                           "--no-build-isolation", "--no-index", "-v", "-w", str(out)],
                          capture_output=True, text=True, timeout=240, cwd=tmp)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    (built,) = out.glob("bvc_swarm-*.whl")
    return built, proc.stdout + proc.stderr


def _names(path: Path) -> list[str]:
    with zipfile.ZipFile(path) as z:
        return z.namelist()


def test_the_wheel_holds_every_product_module_and_the_dashboard_files(
        wheel: tuple[Path, str]) -> None:
    names = set(_names(wheel[0]))
    for package in PRODUCT:
        modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / package).glob("*.py")}
        assert f"{package}/__init__.py" in modules
        assert modules <= names, sorted(modules - names)
    static = {p.relative_to(ROOT).as_posix() for p in (ROOT / "dashboard/static").iterdir()}
    assert static and static <= names, sorted(static - names)
    assert "would be ignored" not in wheel[1]  # static/ ships as data, not as a package


def test_the_wheel_holds_the_licence_and_nothing_of_the_checkout_besides(
        wheel: tuple[Path, str]) -> None:
    names = _names(wheel[0])
    with zipfile.ZipFile(wheel[0]) as z:
        (info,) = {n.split("/")[0] for n in names if ".dist-info/" in n}
        assert z.read(f"{info}/licenses/LICENSE") == (ROOT / "LICENSE").read_bytes()
        metadata = z.read(f"{info}/METADATA").decode()
    assert "License-Expression: Apache-2.0" in metadata.splitlines()
    tops = {n.split("/")[0] for n in names}
    assert tops == {info, *(p.split("/")[0] for p in PRODUCT)}
    assert not [n for n in names if n.split("/")[0] in ("bench", "tests", "docs")]


def test_swarm_bench_from_the_installed_wheel_says_where_the_bench_runs(
        wheel: tuple[Path, str], tmp_path: Path) -> None:
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel[0]) as z:
        z.extractall(site)  # a pure-Python wheel installs by unpacking
    env = {**os.environ, "PYTHONPATH": str(site)}
    proc = subprocess.run(
        [sys.executable, "-c", "import sys, coordinator.cli as c; "
         f"assert c.__file__.startswith({str(site)!r}), c.__file__; "
         "sys.exit(c.main(['bench', '--quick']))"],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert proc.stderr.splitlines() == [
        "swarm bench: the bench runs from a source checkout (`make bench`), not from an "
        "installed package"]


# --------------------------------------------------------------------------- a fresh install

README = ROOT / "deploy" / "companion" / "README.md"
VENV_IN_README = "/opt/swarm/venv"


def readme_venv_commands() -> list[tuple[list[str], str]]:
    """The companion README's install commands that use the venv (``sudo`` dropped), each
    with what its comment says it prints (``""``: nothing said)."""
    out = []
    for line in README.read_text().splitlines():
        command, _, said = line.removeprefix("sudo ").partition("#")
        if command.startswith(VENV_IN_README + "/bin/"):
            out.append((shlex.split(command), said.strip()))
    return out


def readme_commands() -> set[str]:
    """The ``swarm`` subcommands the companion README names."""
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return set(re.findall(r"\bswarm ([a-z]+)", README.read_text())) & set(sub.choices)


def run_installed(words: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    """``words`` run outside the checkout, with no path to it: only the venv's install."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(words, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_a_fresh_venv_installs_the_wheel_and_flies_as_the_companion_readme_says(
        wheel: tuple[Path, str], tmp_path: Path) -> None:
    """What deploy/companion/README.md's section 1 copies and runs, in a new Python 3.11 venv
    with the wheel from `make dist`'s build: pip installs it with the pins, `swarm --version`
    names the project's version, every `swarm` command the README names answers its --help,
    the dashboard serves its page and static files, and `swarm up paper-4 --vehicle mavsdk`
    flies."""
    companion = tmp_path / "companion"  # what the README's scp puts on the companion
    companion.mkdir()
    shutil.copy(wheel[0], companion)
    shutil.copy(ROOT / "constraints.txt", companion)
    venv = companion / "venv"
    python = shutil.which("python3.11") or sys.executable
    made = run_installed([python, "-m", "venv", str(venv)], companion, 120)
    assert made.returncode == 0, made.stderr
    commands = readme_venv_commands()
    assert [w[:2] for w, _ in commands] == [[f"{VENV_IN_README}/bin/pip", "install"],
                                           [f"{VENV_IN_README}/bin/swarm", "--version"]]
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    for words, said in commands:
        words = [str(venv) + w[len(VENV_IN_README):] if w.startswith(VENV_IN_README) else w
                 for w in words]
        words = [str(wheel[0].name) if w == "bvc_swarm-*.whl" else w for w in words]
        proc = run_installed(words, companion, 1200)
        assert proc.returncode == 0, (words, proc.stdout[-2000:], proc.stderr[-3000:])
        if said:
            assert proc.stdout.strip() == said.replace("<version>", version), proc.stdout
    swarm = str(venv / "bin" / "swarm")
    named = readme_commands()
    assert {"agent", "control", "coordinator", "credentials", "relay", "router", "up"} <= named
    for sub in sorted(named):
        proc = run_installed([swarm, sub, "--help"], companion, 60)
        assert proc.returncode == 0 and proc.stdout.startswith(f"usage: swarm {sub}"), proc
    check_installed_dashboard(swarm, companion)
    proc = run_installed([swarm, "up", "paper-4", "--vehicle", "mavsdk", "--mavlink-base-port",
                          str(free_udp_ports(4)), "--quiet", "--no-record", "--json",
                          "report.json", "--logs", "logs", "--swarm-id", "installed"],
                         companion, 240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((companion / "report.json").read_text())
    assert report["success"] and report["arrived"] == 4 and report["violations"] == 0


def check_installed_dashboard(swarm: str, cwd: Path) -> None:
    """The installed dashboard serves its page and every static file of the checkout's."""
    port = free_port()
    proc = subprocess.Popen([swarm, "dashboard", "--port", str(port), "--token-file",
                             str(cwd / "dashboard.token")], cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                page = urllib.request.urlopen(base + "/", timeout=5).read().decode()
                break
            except OSError:
                assert time.monotonic() < deadline and proc.poll() is None, "no dashboard"
                time.sleep(0.3)
        assert '<table id="agents">' in page
        for path in (ROOT / "dashboard" / "static").iterdir():
            served = urllib.request.urlopen(f"{base}/static/{path.name}", timeout=5).read()
            assert served == path.read_bytes(), path.name
    finally:
        proc.terminate()
        proc.wait(timeout=30)
