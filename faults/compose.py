"""deploy/docker-compose.yml's services as local processes, without a Docker engine.

:func:`compose_config` reads the compose file through ``docker-compose config``, which
interpolates ``SWARM_SCENARIO`` and friends and resolves ``extends`` exactly as ``docker
compose up`` would (with the ``compose.agents.yml`` that ``swarm credentials --compose``
writes as an override). A :class:`Localizer` turns one service into the argv and
environment of a process on this machine or in a testbed host: the image's entrypoint
(``swarm``) and ``python`` become this interpreter, container addresses (``router:7447``,
``relay:7449``, ``sim:7450``, a service's own ``0.0.0.0:PORT``) become the addresses given,
and mounted paths become the files they mount (a mounted config that names other mounted
paths is copied with their local paths). The upstream zenohd image (the ``router``
service) is not a Python service: its config is run by ``swarm router`` instead
(:meth:`Localizer.router_argv`).

``tests/test_deploy.py`` flies paper-4 with these commands on loopback, and the
scorecard's ``compose-*`` rows (:mod:`faults.case`) fly them in network namespaces.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from faults.errors import FaultsError
from faults.harness import ROOT, child_env
from protocol.auth import write_private

__all__ = [
    "COMPOSE",
    "DEPLOY",
    "NO_COMPOSE",
    "ROUTER_CONFIG",
    "Localizer",
    "compose_bin",
    "compose_config",
    "image_entrypoint",
    "swarm_argv",
]

DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
NO_COMPOSE = "docker-compose is not installed (apt-get install docker-compose; .ci/run does)"
ROUTER_CONFIG = "/etc/zenoh/swarm/router.json5"  # the router container's config (-c)


def compose_bin() -> str | None:
    """The ``docker-compose`` executable, or None."""
    return shutil.which("docker-compose")


def _yaml_to_data(text: str, compose: str) -> Any:
    """Parse YAML: PyYAML if this interpreter has it, else the interpreter docker-compose
    runs on (docker-compose is a Python program that depends on PyYAML)."""
    try:
        import yaml  # type: ignore[import-untyped]

        return yaml.safe_load(text)
    except ImportError:
        pass
    first = Path(compose).read_text(errors="replace").splitlines()[0]
    interp = first[2:].strip().split() if first.startswith("#!") else ["python3"]
    res = subprocess.run(
        [*interp, "-c", "import json, sys, yaml; json.dump(yaml.safe_load(sys.stdin), sys.stdout)"],
        input=text, capture_output=True, text=True, timeout=30, check=True)
    return json.loads(res.stdout)


def compose_config(env: Mapping[str, str] | None = None,
                   overrides: Sequence[Path] = ()) -> dict[str, Any]:
    """``docker-compose config`` of deploy/docker-compose.yml (and ``overrides``, e.g. the
    generated compose.agents.yml), interpolated with ``env`` over this environment without
    its ``SWARM_*`` and ``COMPOSE_*`` variables.

    :raises FaultsError: no docker-compose, no compose file, or it does not validate.
    """
    exe = compose_bin()
    if exe is None:
        raise FaultsError(NO_COMPOSE)
    if not COMPOSE.is_file():
        raise FaultsError(f"no {COMPOSE} (the compose services run from a source checkout)")
    full = {k: v for k, v in os.environ.items() if not k.startswith(("SWARM_", "COMPOSE_"))}
    full.update(env or {})
    files = [a for f in (COMPOSE, *overrides) for a in ("-f", str(f))]
    res = subprocess.run([exe, *files, "config"], capture_output=True, text=True,
                         timeout=60, env=full, cwd=ROOT)
    if res.returncode != 0:
        raise FaultsError(f"docker-compose config: {res.stderr.strip()[-1000:]}")
    data = _yaml_to_data(res.stdout, exe)
    if not isinstance(data, dict):
        raise FaultsError("docker-compose config: not a mapping")
    return data


def image_entrypoint() -> list[str]:
    """The ENTRYPOINT of deploy/Dockerfile (exec form).

    :raises FaultsError: it has none.
    """
    m = re.search(r"^ENTRYPOINT\s+(\[.*\])\s*$", (DEPLOY / "Dockerfile").read_text(), re.M)
    if m is None:
        raise FaultsError("deploy/Dockerfile has no exec-form ENTRYPOINT")
    return list(json.loads(m.group(1)))


def swarm_argv() -> list[str]:
    """This venv's ``swarm`` console script, else ``python -m coordinator.cli``."""
    exe = Path(sys.executable).with_name("swarm")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "coordinator.cli"]


class Localizer:
    """Maps compose services onto this machine or a testbed host.

    :param addresses: container ``name:port`` -> local ``ip:port``
        (``{"router:7447": "10.213.5.10:7447", ...}``); a service's own ``0.0.0.0:PORT``
        and ``127.0.0.1:PORT`` become its entry ``<service>:PORT``.
    :param volumes: named volume -> local folder.
    :param workdir: where localized copies of mounted config files go.
    """

    def __init__(self, addresses: Mapping[str, str], volumes: Mapping[str, Path],
                 workdir: Path) -> None:
        self.addresses = dict(addresses)
        self.volumes = dict(volumes)
        self.workdir = workdir

    def own_ip(self, name: str) -> str:
        """The local IP of service ``name`` (its first address; 127.0.0.1 without one)."""
        for key, local in self.addresses.items():
            if key.split(":")[0] == name:
                return local.rsplit(":", 1)[0]
        return "127.0.0.1"

    def mounts(self, svc: dict[str, Any]) -> dict[str, Path]:
        """Container path -> local path of every volume of ``svc``."""
        out: dict[str, Path] = {}
        for v in svc.get("volumes") or []:
            if isinstance(v, str):
                src, target = v.split(":")[:2]
                kind = "bind" if src.startswith(("/", ".")) else "volume"
            else:
                src, target, kind = v.get("source", ""), v["target"], v.get("type", "volume")
            if kind == "volume":
                out[target] = self.volumes[src]
            else:
                out[target] = (DEPLOY / src).resolve() if not src.startswith("/") else Path(src)
        return out

    def local_file(self, name: str, svc: dict[str, Any], target: str) -> Path:
        """The local file for container path ``target`` of ``svc``: a mounted ``.json5``
        config is copied into :attr:`workdir` with the container paths in it replaced by
        their local ones (a router config names its credentials dictionary)."""
        mounts = sorted(self.mounts(svc).items(), key=lambda kv: -len(kv[0]))
        for t, host in mounts:
            if target == t or target.startswith(t + "/"):
                src = host / target[len(t):].lstrip("/") if target != t else host
                break
        else:
            raise FaultsError(f"service {name}: {target} is not mounted")
        if src.suffix != ".json5":
            return src
        text = src.read_text()
        for t, host in mounts:
            text = text.replace(t, str(host))
        return write_private(self.workdir / f"{name}-{src.name}", text)

    def _text(self, s: str, name: str, svc: dict[str, Any]) -> str:
        for key, local in self.addresses.items():
            s = s.replace(key, local)
            host, port = key.split(":")
            if host == name:
                s = s.replace(f"0.0.0.0:{port}", local).replace(f"127.0.0.1:{port}", local)
                if s == port:
                    s = local.rsplit(":", 1)[1]
        s = s.replace("0.0.0.0", self.own_ip(name))
        for target in sorted(self.mounts(svc), key=len, reverse=True):
            if target in s:
                s = s.replace(target, str(self.local_file(name, svc, target)))
        return s

    def argv(self, name: str, svc: dict[str, Any]) -> list[str]:
        """The service's entrypoint and command as a local argv."""
        entry = svc.get("entrypoint") or image_entrypoint()
        return self._exe([self._text(a, name, svc)
                          for a in [*entry, *(svc.get("command") or [])]])

    def router_argv(self, svc: dict[str, Any]) -> list[str]:
        """The upstream router image's ``-c CONFIG`` as ``swarm router --config <local
        copy> --listen tcp/<router:7447's address>``."""
        cmd = list(svc.get("command") or [])
        if cmd[:1] != ["-c"] or len(cmd) < 2:
            raise FaultsError(f"router service: expected ['-c', CONFIG], got {cmd}")
        conf = self.local_file("router", svc, cmd[1])
        return [*swarm_argv(), "router", "--config", str(conf), "--listen",
                f"tcp/{self.addresses['router:7447']}"]

    def env(self, name: str, svc: dict[str, Any]) -> dict[str, str]:
        """The service's environment, localized, over :func:`faults.harness.child_env`."""
        environment = svc.get("environment") or {}
        if isinstance(environment, list):
            environment = dict(e.split("=", 1) for e in environment)
        return child_env({k: self._text(str(v or ""), name, svc)
                          for k, v in environment.items()})

    def healthcheck(self, name: str, svc: dict[str, Any]) -> list[str]:
        """The service's health check command as a local argv."""
        test = list(svc["healthcheck"]["test"])
        if test[0] not in ("CMD", "CMD-SHELL"):
            raise FaultsError(f"service {name}: health check {test[0]!r}")
        return self._exe([self._text(a, name, svc) for a in test[1:]])

    @staticmethod
    def _exe(argv: list[str]) -> list[str]:
        if argv[0] == "swarm":
            return [*swarm_argv(), *argv[1:]]
        if argv[0] == "python":
            return [sys.executable, *argv[1:]]
        return argv
