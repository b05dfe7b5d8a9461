"""A scorecard case flown with deploy/docker-compose.yml's own commands (``compose-*``).

The case's testbed is the one of :mod:`faults.case` (host ``router``, host ``sim``, one host
per agent, the plan monitor on the sim host); only the processes differ. Their commands and
environments are the compose services', read through ``docker-compose config`` with the
credentials ``swarm credentials --compose`` writes and the ``compose.agents.yml`` override
it makes (:mod:`faults.compose`), with the container addresses mapped to the testbed's:

- host ``router``: the ``router`` service (the upstream zenohd image with its mounted
  ``router.json5``, run by ``swarm router`` with that config) and the ``relay`` service
  (``swarm relay``), ``relay:7449`` -> ``<router ip>:7449``;
- host ``sim``: the ``sim`` service (its vehicle link ``sim:7450`` -> ``<sim ip>:7450``)
  and the ``coordinator`` service (its report volume is the case's report folder);
- host ``aK``: the ``agent-aK`` service.

The fault's loss goes on every agent's port, the sim host's address spared when the
agents reach their drones over its vehicle link (``--vehicle-connect``), as in every
case with an onboard vehicle link.
"""

from __future__ import annotations

import signal
from typing import Any

from faults.case import _Case
from faults.compose import Localizer, compose_config
from faults.errors import FaultsError
from faults.harness import child_env
from faults.netns import ManagedProcess
from protocol import auth

__all__ = ["RELAY_PORT", "VEHICLE_PORT", "ComposeCase"]

RELAY_PORT = 7449  # the relay service's port (deploy/docker-compose.yml)
VEHICLE_PORT = 7450  # the sim service's vehicle link port


class ComposeCase(_Case):
    """The processes of one ``compose-*`` case (all stopped by the testbed)."""

    def _credentials(self, ids: list[str]) -> auth.Bundle:
        """``swarm credentials SCENARIO --compose`` into the testbed's folder, then the
        compose services of that bundle (:attr:`services`, :attr:`loc`)."""
        if self.spec.delay_ms or self.spec.rogue or self.spec.action or \
                self.spec.transport != "tcp":
            raise FaultsError(f"{self.spec.name}: a compose case takes loss only")
        folder = self.tb.tmpdir() / f"compose-{self.swarm_id}"
        if auth.main([self.scenario, "--out", str(folder), "--swarm-id", self.swarm_id,
                      "--compose"]) != 0:
            raise FaultsError(f"swarm credentials {self.scenario} --compose failed")
        cfg = compose_config({"SWARM_SCENARIO": self.scenario, "SWARM_ID": self.swarm_id,
                              "SWARM_SECRETS": str(folder)},
                             (folder / "compose.agents.yml",))
        self.services: dict[str, Any] = cfg["services"]
        missing = {"router", "relay", "sim", "coordinator",
                   *(f"agent-{a}" for a in self.ids)} - set(self.services)
        if missing:
            raise FaultsError(f"deploy/docker-compose.yml: no service {sorted(missing)}")
        router_ip, sim_ip = self.tb.host("router").ip, self.tb.host("sim").ip
        self.loc = Localizer({"router:7447": f"{router_ip}:7447",
                              "relay:7449": f"{router_ip}:{RELAY_PORT}",
                              "sim:7450": f"{sim_ip}:{VEHICLE_PORT}"},
                             {"reports": self.report_path.parent}, self.tb.tmpdir())
        agent = self.services[f"agent-{self.ids[0]}"]["command"]
        self.vehicle_link = "onboard" if "--vehicle-connect" in agent else "radio"
        self.plan_datagrams = "--plan-relay" in agent
        return auth.Bundle(folder)

    def _service(self, host: str, name: str) -> ManagedProcess:
        """Compose service ``name`` as a process in testbed host ``host``."""
        svc = self.services[name]
        return self.tb.host(host).popen(self.loc.argv(name, svc), name=name,
                                        env=self.loc.env(name, svc), cwd=self.tb.tmpdir())

    def _start_router(self) -> ManagedProcess:
        svc = self.services["router"]
        proc = self.tb.host("router").popen(self.loc.router_argv(svc), name="router:router",
                                            env=child_env(), cwd=self.tb.tmpdir())
        proc.wait_for_line("router listening on", timeout=20)
        return proc

    def _start_agent(self, a: str) -> ManagedProcess:
        return self._service(a, f"agent-{a}")

    def start(self, timeout_s: float) -> None:
        self.router = self._start_router()
        self.relay = self._service("router", "relay")
        self.relay.wait_for_line("plan relay on", timeout=20)
        sim = self.sim = self._service("sim", "sim")
        self.monitor = self._start_monitor()
        sim.wait_for_line("sim ready", timeout=60)
        self.monitor.wait_for_line("monitor ready", timeout=60)
        self.coord = self._service("sim", "coordinator")
        self.coord.wait_for_line("coordinator ready", timeout=60)
        for a in self.ids:  # after the sim: their vehicle link is its
            self.agents[a] = self._start_agent(a)
        self.coord.wait_for_line("run started", timeout=timeout_s)

    def finish(self, timeout_s: float) -> tuple[dict[str, list[float]], dict[str, int]]:
        """As :meth:`_Case.finish`, then stop the relay and keep its counters."""
        out = super().finish(timeout_s)
        if self.relay is not None:
            start = self.relay.line_count()
            self.relay.send_signal(signal.SIGTERM, group=False)
            try:
                line = self.relay.wait_for_line(
                    lambda x: x.startswith("plan relay stopped"), timeout=10, start=start)
                self.relay_stats = {k: int(v) for k, v in
                                    (kv.split("=") for kv in line.split()[3:])}
            except (FaultsError, ValueError) as exc:
                self.log(f"    (plan relay: {exc})")
        return out

