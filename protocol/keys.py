"""Zenoh key expressions of the swarm, all under ``swarm/<swarm_id>/``.

===============================================  =============  ===========================
key                                              payload        published by
===============================================  =============  ===========================
``swarm/<s>/agent/<id>/plan``                    ``Plan``       agent (stream)
``swarm/<s>/agent/<id>/state``                   ``State``      sim / vehicle adapter
``swarm/<s>/agent/<id>/setpoint``                ``Setpoint``   agent
``swarm/<s>/agent/<id>/trajectory``              ``Plan``       agent (its vehicle link)
``swarm/<s>/agent/<id>/telemetry``               ``Telemetry``  agent
``swarm/<s>/agent/<id>/inputs``                  planner input  agent (``--publish-inputs``)
``swarm/<s>/mission/<id>``                       ``Mission``    coordinator
``swarm/<s>/control``                            ``Control``    coordinator
``swarm/<s>/truth``                              ``Truth``      simulator (ground truth)
``swarm/<s>/plans``                              plan batch     router (``--plan-batches on``)
``swarm/<s>/plans/near/<id>``                    plan batch     router (``--plan-batches near``):
                                                                the plans that can
                                                                constrain agent ``<id>``
``swarm/<s>/status``                             ``RunStatus``  coordinator
``swarm/<s>/report``                             (JSON report)  coordinator
``swarm/<s>/claim``                              (none)         nobody: reserved
``swarm/<s>/claims/<id>/<nonce>``                liveliness     agent claiming ``<id>``
``swarm/<s>/alive/<role>/<id>``                  liveliness     every process
===============================================  =============  ===========================

Ids (swarm ids, agent ids, roles) match ``[A-Za-z0-9_-]{1,32}``; anything else raises
:class:`~protocol.errors.ProtocolError`. Ids therefore never contain ``/``, ``*``, ``$``
or ``?``, so a valid id can never widen a key expression into a wildcard.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum

from protocol.errors import ProtocolError

__all__ = [
    "ID_PATTERN",
    "AgentTopic",
    "ParsedKey",
    "Role",
    "agent_id_from_key",
    "alive_key",
    "all_alive_key",
    "all_missions_key",
    "all_plans_key",
    "all_setpoints_key",
    "all_states_key",
    "all_telemetry_key",
    "all_trajectories_key",
    "claim_key",
    "claims_key",
    "control_key",
    "inputs_key",
    "is_valid_id",
    "mission_key",
    "near_batch_key",
    "parse_key",
    "plan_batch_key",
    "plan_key",
    "report_key",
    "setpoint_key",
    "state_key",
    "status_key",
    "swarm_prefix",
    "telemetry_key",
    "trajectory_key",
    "truth_key",
    "validate_id",
]

ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,32}")
"""Pattern every swarm id, agent id and role must match in full."""

ROOT = "swarm"


class AgentTopic(StrEnum):
    """Per-agent topics under ``swarm/<s>/agent/<id>/``."""

    PLAN = "plan"
    STATE = "state"
    SETPOINT = "setpoint"
    TRAJECTORY = "trajectory"
    TELEMETRY = "telemetry"
    INPUTS = "inputs"  # protocol.plan_inputs: what the planner was given, for replanning


EVERY_SWARM_PLANS = "swarm/*/agent/*/plan"
"""Every agent's plan key of every swarm: what the router's plan batcher
(:class:`protocol.batch.PlanBatcher`) subscribes to."""

COORDINATOR_ID = "coordinator"
"""The sender id of the coordinator's messages (Mission, Control, RunStatus)."""

DASHBOARD_ID = "dashboard"
"""The sender id of the dashboard's messages (Mission with a goal set on the page, Control
from its buttons)."""

GROUND_SENDERS = frozenset((COORDINATOR_ID, DASHBOARD_ID))
"""Who agents take a :class:`~protocol.messages.Mission` or a
:class:`~protocol.messages.Control` from: the two ground services, the only users the
router's access control lets publish on ``mission/*`` and ``control``
(:mod:`protocol.auth`). The coordinator adopts a goal the dashboard sets and sends it on as
its own."""


class Role(StrEnum):
    """Process roles used in liveliness keys ``swarm/<s>/alive/<role>/<id>``."""

    AGENT = "agent"
    SIM = "sim"
    COORDINATOR = "coordinator"
    DASHBOARD = "dashboard"
    ROUTER = "router"


def is_valid_id(value: object) -> bool:
    """True if ``value`` is a ``str`` matching :data:`ID_PATTERN` in full."""
    return isinstance(value, str) and ID_PATTERN.fullmatch(value) is not None


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` as a plain ``str`` if it is a valid id.

    :param value: candidate id.
    :param what: name used in the error message (``"agent id"``, ``"swarm id"``...).
    :raises ProtocolError: ``value`` is not a string matching ``[A-Za-z0-9_-]{1,32}``.
    """
    if not is_valid_id(value):
        raise ProtocolError(f"invalid {what} {value!r}: must match [A-Za-z0-9_-]{{1,32}}")
    return str(value)


def swarm_prefix(swarm: str) -> str:
    """``swarm/<swarm>``: the prefix every key of one swarm starts with."""
    return f"{ROOT}/{validate_id(swarm, 'swarm id')}"


def _agent_key(swarm: str, agent_id: str, topic: AgentTopic) -> str:
    return f"{swarm_prefix(swarm)}/agent/{validate_id(agent_id, 'agent id')}/{topic}"


def plan_key(swarm: str, agent_id: str) -> str:
    """``swarm/<s>/agent/<id>/plan``: the agent's current B-spline plan."""
    return _agent_key(swarm, agent_id, AgentTopic.PLAN)


def state_key(swarm: str, agent_id: str) -> str:
    """``swarm/<s>/agent/<id>/state``: measured vehicle state."""
    return _agent_key(swarm, agent_id, AgentTopic.STATE)


def setpoint_key(swarm: str, agent_id: str) -> str:
    """``swarm/<s>/agent/<id>/setpoint``: position/velocity/acceleration setpoint."""
    return _agent_key(swarm, agent_id, AgentTopic.SETPOINT)


def trajectory_key(swarm: str, agent_id: str) -> str:
    """``swarm/<s>/agent/<id>/trajectory``: the spline the agent's (simulated) vehicle should
    track, as a ``Plan``; the vehicle samples it itself instead of taking 50 Hz setpoints."""
    return _agent_key(swarm, agent_id, AgentTopic.TRAJECTORY)


def telemetry_key(swarm: str, agent_id: str) -> str:
    """``swarm/<s>/agent/<id>/telemetry``: planner health figures."""
    return _agent_key(swarm, agent_id, AgentTopic.TELEMETRY)


def inputs_key(swarm: str, agent_id: str) -> str:
    """``swarm/<s>/agent/<id>/inputs``: each planner call's inputs (:mod:`protocol.plan_inputs`)."""
    return _agent_key(swarm, agent_id, AgentTopic.INPUTS)


def mission_key(swarm: str, agent_id: str) -> str:
    """``swarm/<s>/mission/<id>``: the mission assigned to one agent."""
    return f"{swarm_prefix(swarm)}/mission/{validate_id(agent_id, 'agent id')}"


def control_key(swarm: str) -> str:
    """``swarm/<s>/control``: start/stop/land/hold commands for the whole swarm."""
    return f"{swarm_prefix(swarm)}/control"


def truth_key(swarm: str) -> str:
    """``swarm/<s>/truth``: simulator ground truth."""
    return f"{swarm_prefix(swarm)}/truth"


def status_key(swarm: str) -> str:
    """``swarm/<s>/status``: coordinator run status."""
    return f"{swarm_prefix(swarm)}/status"


def report_key(swarm: str) -> str:
    """``swarm/<s>/report``: the coordinator's end-of-run report."""
    return f"{swarm_prefix(swarm)}/report"


def claim_key(swarm: str) -> str:
    """``swarm/<s>/claim``: a reserved swarm-wide key that no process declares (agent ids
    are claimed with :func:`claims_key` liveliness tokens)."""
    return f"{swarm_prefix(swarm)}/claim"


def claims_key(swarm: str, agent_id: str = "*", nonce: str = "*") -> str:
    """``swarm/<s>/claims/<id>/<nonce>``: liveliness token of a process holding agent id
    ``<id>`` (``--id auto``, :mod:`protocol.claim`); ``*`` wildcards by default. ``nonce``
    is 16 hex digits."""
    aid = agent_id if agent_id == "*" else validate_id(agent_id, "agent id")
    if nonce != "*" and re.fullmatch(r"[0-9a-f]{16}", nonce) is None:
        raise ProtocolError(f"invalid claim nonce {nonce!r}: must be 16 hex digits")
    return f"{swarm_prefix(swarm)}/claims/{aid}/{nonce}"


def plan_batch_key(swarm: str) -> str:
    """``swarm/<s>/plans``: the router's batches of every agent's plans (protocol.batch)."""
    return f"{swarm_prefix(swarm)}/plans"


def near_batch_key(swarm: str, agent_id: str) -> str:
    """``swarm/<s>/plans/near/<id>``: the router's personal batches for agent ``<id>``: the
    plans that can constrain it and the ids of the senders far from it (protocol.batch)."""
    return f"{plan_batch_key(swarm)}/near/{validate_id(agent_id, 'agent id')}"


def all_plans_key(swarm: str) -> str:
    """``swarm/<s>/agent/*/plan``: subscribe to every agent's plan."""
    return f"{swarm_prefix(swarm)}/agent/*/{AgentTopic.PLAN}"


def all_states_key(swarm: str) -> str:
    """``swarm/<s>/agent/*/state``."""
    return f"{swarm_prefix(swarm)}/agent/*/{AgentTopic.STATE}"


def all_setpoints_key(swarm: str) -> str:
    """``swarm/<s>/agent/*/setpoint``."""
    return f"{swarm_prefix(swarm)}/agent/*/{AgentTopic.SETPOINT}"


def all_trajectories_key(swarm: str) -> str:
    """``swarm/<s>/agent/*/trajectory``."""
    return f"{swarm_prefix(swarm)}/agent/*/{AgentTopic.TRAJECTORY}"


def all_telemetry_key(swarm: str) -> str:
    """``swarm/<s>/agent/*/telemetry``."""
    return f"{swarm_prefix(swarm)}/agent/*/{AgentTopic.TELEMETRY}"


def all_missions_key(swarm: str) -> str:
    """``swarm/<s>/mission/*``."""
    return f"{swarm_prefix(swarm)}/mission/*"


def alive_key(swarm: str, role: str, node_id: str) -> str:
    """``swarm/<s>/alive/<role>/<id>``: liveliness token key of one process."""
    return (
        f"{swarm_prefix(swarm)}/alive/{validate_id(role, 'role')}/{validate_id(node_id, 'node id')}"
    )


def all_alive_key(swarm: str, role: str | None = None) -> str:
    """Liveliness wildcard: ``swarm/<s>/alive/<role>/*`` or, without role, ``.../alive/*/*``."""
    if role is None:
        return f"{swarm_prefix(swarm)}/alive/*/*"
    return f"{swarm_prefix(swarm)}/alive/{validate_id(role, 'role')}/*"


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A concrete swarm key split into its parts.

    :ivar swarm: swarm id.
    :ivar kind: ``"agent"``, ``"mission"``, ``"alive"``, ``"claims"`` (topic: the nonce),
        ``"plans"`` (topic ``"near"`` with the agent id: a personal batch) or a swarm-wide topic
        (``"control"``, ``"truth"``, ``"status"``, ``"report"``, ``"claim"``).
    :ivar agent_id: the agent / node id in the key, or ``None`` for swarm-wide topics.
    :ivar topic: for ``kind == "agent"`` the :class:`AgentTopic`; for ``"alive"`` the role.
    """

    swarm: str
    kind: str
    agent_id: str | None = None
    topic: str | None = None


_SWARM_TOPICS = frozenset({"control", "truth", "status", "report", "claim", "plans"})
_AGENT_TOPICS = frozenset(t.value for t in AgentTopic)


def parse_key(key: object) -> ParsedKey:
    """Split a concrete (wildcard-free) swarm key.

    :param key: a ``str`` or ``zenoh.KeyExpr`` (anything whose ``str()`` is the key).
    :raises ProtocolError: the key is not one of the keys in the module table, or
        contains an invalid id.
    """
    text = key if type(key) is str else str(key)
    parsed = _parsed.get(text)
    if parsed is None:
        parsed = _parse(text)
        if len(_parsed) >= 4096:  # bounded, whatever keys arrive: start over
            _parsed.clear()
        _parsed[text] = parsed
    return parsed


# Valid keys seen recently: every agent parses the same few keys hundreds of times a second.
# Only valid keys are kept (an invalid one raises each time); ParsedKey is immutable.
_parsed: dict[str, ParsedKey] = {}


def _parse(text: str) -> ParsedKey:
    parts = text.split("/")
    if len(parts) < 3 or parts[0] != ROOT or not is_valid_id(parts[1]):
        raise ProtocolError(f"not a swarm key: {text!r}")
    swarm, kind, rest = parts[1], parts[2], parts[3:]
    if kind == "agent" and len(rest) == 2 and rest[1] in _AGENT_TOPICS:
        return ParsedKey(swarm, kind, validate_id(rest[0], "agent id"), rest[1])
    if kind == "mission" and len(rest) == 1:
        return ParsedKey(swarm, kind, validate_id(rest[0], "agent id"))
    if kind == "plans" and len(rest) == 2 and rest[0] == "near":
        return ParsedKey(swarm, kind, validate_id(rest[1], "agent id"), "near")
    if kind == "claims" and len(rest) == 2 and re.fullmatch(r"[0-9a-f]{16}", rest[1]):
        return ParsedKey(swarm, kind, validate_id(rest[0], "agent id"), rest[1])
    if kind == "alive" and len(rest) == 2:
        role = validate_id(rest[0], "role")
        return ParsedKey(swarm, kind, validate_id(rest[1], "node id"), role)
    if kind in _SWARM_TOPICS and not rest:
        return ParsedKey(swarm, kind)
    raise ProtocolError(f"unknown swarm key: {text!r}")


def agent_id_from_key(key: object, swarm: str | None = None) -> str:
    """The agent (or node) id carried by a received key.

    Works for ``swarm/<s>/agent/<id>/<topic>``, ``swarm/<s>/mission/<id>`` and
    ``swarm/<s>/alive/<role>/<id>``.

    :param key: the received key expression (``str`` or ``zenoh.KeyExpr``).
    :param swarm: if given, the key must belong to this swarm.
    :raises ProtocolError: malformed key, invalid id, swarm mismatch, or a swarm-wide
        key that carries no id.
    """
    parsed = parse_key(key)
    if swarm is not None and parsed.swarm != swarm:
        raise ProtocolError(f"key {str(key)!r} belongs to swarm {parsed.swarm!r}, not {swarm!r}")
    if parsed.agent_id is None:
        raise ProtocolError(f"key {str(key)!r} carries no agent id")
    return parsed.agent_id
