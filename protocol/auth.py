"""Who may do what on the swarm's router: per-swarm credentials and the access control list.

Every process joins the router with its own user name and password (zenoh's ``usrpwd``
authentication), and the router's ACL lets each user publish only its own keys
(:data:`protocol.keys` table):

==========================  ===========================================================
user                        may publish (put/delete) and hold liveliness tokens on
==========================  ===========================================================
``agent-<id>`` (one each)   ``agent/<id>/{plan,setpoint,trajectory,telemetry,inputs}`` (and
                            ``agent/<id>/state`` when its vehicle is a real one that it
                            relays), ``alive/agent/<id>``, ``claims/<id>/*``
``sim``                     ``agent/*/state``, ``truth``, ``alive/sim/*``
``coordinator``             ``mission/*``, ``control``, ``status``, ``report``,
                            ``alive/coordinator/*``
``dashboard``               ``mission/*``, ``control``, ``alive/dashboard/*``
``observer``                nothing (it only watches: ``swarm up`` itself, tools, tests)
``recorder``                nothing (it records every message of the swarm: ``run.mcap``)
``edge`` (if asked for)     everything of the swarm: a second router linked to the first
                            (``router-edge.json5``), which holds the same ACL for its own
                            clients and knows the first one by its zenoh id
==========================  ===========================================================

Every user may subscribe to and query the swarm's keys (``swarm/<s>/**``), but an agent
receives no other agent's personal plan batch (``plans/near/<other>``); anything else is
denied. A client without valid credentials cannot open a session at all. A denied put is
dropped at the router without an error to its sender. The router's own session (the plan
batches of ``swarm router --plan-batches on``) is not a client and needs no rule.

The sim's vehicle link (``swarm sim --vehicle-listen``: a drone's onboard link, which the
agents reach with ``--vehicle-connect``) is a second router, the sim's own session, with its
own ACL (:func:`vehicle_access_control`) over the same users: each ``agent-<id>`` may publish
only ``agent/<id>/{trajectory,setpoint}`` there, and no client may publish a state (the sim
publishes the states from the router's own session). The sim finds its config file
(``router-vehicle.json5``) through :data:`VEHICLE_CONFIG_ENV`; an agent logs in with its own
client file, as on the swarm's router.

The plan datagram path (:mod:`protocol.datagram`) has no router session; its datagrams carry
an HMAC-SHA256 tag made with the sender's own member key, derived from the swarm's relay key
(:attr:`Credentials.plan_key`, which only the relay holds; :mod:`protocol.plan_keys`): the
relay checks that a datagram comes from the member it names and is on that member's own key,
and tags it for each receiver with that receiver's key. A process finds its files through
the environment, never its command line: ``SWARM_ZENOH_CONFIG``
(:data:`protocol.session.CONFIG_ENV`) names its client config file (with its user and
password) and :data:`PLAN_KEY_ENV` its plan key file.

:func:`write_bundle` writes what a swarm needs (``swarm credentials SCENARIO --out DIR``;
``swarm up`` makes one per run in its log folder): the router's config with the ACL, the
vehicle link's router config, the credentials dictionary, one client config and one plan
member key per user, and the relay key, each readable by its owner only (0600).
"""

from __future__ import annotations

import json
import os
import secrets
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol import keys
from protocol.codec import MAX_PAYLOAD_BYTES
from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging
from protocol.errors import ConfigError, ProtocolError, SwarmError
from protocol.plan_keys import PLAN_KEY_BYTES, PLAN_KEY_ENV, member_key_text
from protocol.session import CONFIG_ENV, ZenohConfig

__all__ = [
    "CREDENTIALS_ENV",
    "EDGE",
    "OBSERVER",
    "PLAN_KEY_ENV",
    "RECORDER",
    "SERVICE_USERS",
    "VEHICLE_CONFIG_ENV",
    "Bundle",
    "Credentials",
    "TlsFiles",
    "access_control",
    "agent_user",
    "client_config",
    "credential_agent_id",
    "credential_user",
    "has_access_control",
    "main",
    "publisher",
    "router_config",
    "vehicle_access_control",
    "vehicle_link_config",
    "vehicle_router_config",
    "write_bundle",
    "write_compose_agents",
    "write_private",
]

#: the config file of the sim's vehicle link router (``swarm sim --vehicle-listen``)
VEHICLE_CONFIG_ENV = "SWARM_VEHICLE_CONFIG"
#: a bundle folder for the processes this one starts (the dashboard's runs: ``swarm up
#: --router``, whose children each log in with their own file from it)
CREDENTIALS_ENV = "SWARM_CREDENTIALS_DIR"
OBSERVER = "observer"
RECORDER = "recorder"  # coordinator.recorder: reads everything, publishes nothing
EDGE = "edge"  # a second router linked to the first (router-edge.json5)
SERVICE_USERS = ("sim", "coordinator", "dashboard", OBSERVER, RECORDER)
_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]
_DELIVER = ["put", "delete", "reply", "liveliness_token", "declare_subscriber",
            "declare_liveliness_subscriber", "liveliness_query", "query"]
_AGENT_TOPICS = ("plan", "setpoint", "trajectory", "telemetry", "inputs")
_VEHICLE_TOPICS = ("trajectory", "setpoint")  # an agent's commands to its drone
_ROUTER_LINK = [*_DELIVER, "declare_queryable"]  # what two linked routers exchange


def agent_user(agent_id: str) -> str:
    """The user name of agent ``agent_id``: ``agent-<id>`` (never one of the services')."""
    return f"agent-{keys.validate_id(agent_id, 'agent id')}"


@dataclass(frozen=True)
class TlsFiles:
    """Where the certificates are on the machines that use a bundle (PEM files made with
    openssl, deploy/README.md): the CA that signed the router's certificate, and the
    router's certificate and key (on the router's machine only)."""

    ca: str
    router_cert: str
    router_key: str


@dataclass(frozen=True)
class Credentials:
    """One swarm's users and secrets.

    :ivar swarm: the swarm id the ACL is written for.
    :ivar agents: the agent ids, each its own user (:func:`agent_user`).
    :ivar passwords: user -> password (random, 32 url-safe characters).
    :ivar plan_key: the relay key of the plan datagram path, from which each user's member
        key is derived (:mod:`protocol.plan_keys`).
    :ivar vehicle_state: agents that publish their own drone's state (a real vehicle
        relayed by the agent instead of the sim's).
    """

    swarm: str
    agents: tuple[str, ...]
    passwords: dict[str, str]
    plan_key: bytes
    vehicle_state: frozenset[str] = frozenset()
    router_zid: str = ""  # the first router's zenoh id, by which an edge router knows it

    @classmethod
    def generate(cls, swarm: str, agents: Iterable[str],
                 vehicle_state: Iterable[str] = (), edge: bool = False) -> Credentials:
        """Fresh random passwords and plan key for ``agents`` of ``swarm``; ``edge``: also a
        user :data:`EDGE` for a second router that links to this one (it forwards what its
        own ACL let its clients publish).

        :raises ProtocolError: an invalid id.
        :raises ConfigError: no agents, a repeated id, or ``vehicle_state`` not among them.
        """
        ids = tuple(keys.validate_id(a, "agent id") for a in agents)
        if not ids or len(set(ids)) != len(ids):
            raise ConfigError(f"credentials: expected distinct agent ids, got {list(ids)}")
        relayed = frozenset(vehicle_state)
        if not relayed <= set(ids):
            raise ConfigError(f"credentials: vehicle-state ids {sorted(relayed - set(ids))} "
                              "are not agents of the swarm")
        users = [*SERVICE_USERS, *([EDGE] if edge else []), *(agent_user(a) for a in ids)]
        return cls(keys.validate_id(swarm, "swarm id"), ids,
                   {u: secrets.token_urlsafe(24) for u in users},
                   secrets.token_bytes(PLAN_KEY_BYTES), relayed,
                   "1" + secrets.token_hex(15))

    @property
    def users(self) -> list[str]:
        return list(self.passwords)

    def dictionary(self) -> str:
        """The router's credentials file: one ``user:password`` line per user."""
        return "".join(f"{u}:{p}\n" for u, p in self.passwords.items())


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow",
            "key_exprs": key_exprs}


def _grant(acl: dict[str, Any], name: str, users: Sequence[str], publish: list[str],
           tokens: list[str]) -> None:
    """Let ``users`` (subject ``name``) put/delete on ``publish`` and hold ``tokens``."""
    rules = []
    if publish:
        acl["rules"].append(_rule(f"{name}-publish", ["put", "delete"], "ingress", publish))
        rules.append(f"{name}-publish")
    if tokens:
        acl["rules"].append(_rule(f"{name}-tokens", ["liveliness_token"], "ingress", tokens))
        rules.append(f"{name}-tokens")
    acl["subjects"].append({"id": name, "usernames": list(users)})
    if rules:
        acl["policies"].append({"id": name, "rules": rules, "subjects": [name]})


def _swarm_acl(prefix: str) -> dict[str, Any]:
    """An ``access_control`` section that denies all but reading ``prefix/**``; each
    :func:`_grant` adds what one user may publish, :func:`_admit_members` lets every
    subject read."""
    return {
        "enabled": True, "default_permission": "deny",
        "rules": [_rule("members-read", _READ, "ingress", [f"{prefix}/**"]),
                  _rule("members-receive", _DELIVER, "egress", [f"{prefix}/**"]),
                  # the router's plan batcher (protocol.batch) subscribes to every swarm's
                  # plans at once; its declaration must reach the agents, or their
                  # publishers, seeing no subscriber, never send a plan to the router
                  _rule("batcher-interest", ["declare_subscriber"], "egress",
                        [keys.EVERY_SWARM_PLANS])],
        "subjects": [], "policies": [],
    }


def _admit_members(acl: dict[str, Any]) -> dict[str, Any]:
    acl["policies"].insert(0, {"id": "members", "rules": ["members-read", "members-receive",
                                                          "batcher-interest"],
                               "subjects": [s["id"] for s in acl["subjects"]]})
    return acl


def access_control(creds: Credentials, edge: bool = False) -> dict[str, Any]:
    """The router's ``access_control`` section for ``creds`` (module table); ``edge``: of
    the second router, which also lets the first one (known by its zenoh id) exchange
    everything of the swarm with it."""
    p = keys.swarm_prefix(creds.swarm)
    acl = _swarm_acl(p)
    _grant(acl, "sim", ["sim"], [f"{p}/agent/*/state", f"{p}/truth"], [f"{p}/alive/sim/*"])
    _grant(acl, "coordinator", ["coordinator"],
           [f"{p}/mission/*", f"{p}/control", f"{p}/status", f"{p}/report"],
           [f"{p}/alive/coordinator/*"])
    _grant(acl, "dashboard", ["dashboard"], [f"{p}/mission/*", f"{p}/control"],
           [f"{p}/alive/dashboard/*"])
    _grant(acl, OBSERVER, [OBSERVER], [], [])
    _grant(acl, RECORDER, [RECORDER], [], [])
    if EDGE in creds.passwords and not edge:
        acl["rules"].append(_rule("edge-link", _ROUTER_LINK, "ingress", [f"{p}/**"]))
        acl["subjects"].append({"id": EDGE, "usernames": [EDGE]})
        acl["policies"].append({"id": EDGE, "rules": ["edge-link"], "subjects": [EDGE]})
    if edge:
        acl["rules"] += [_rule(f"upstream-{f}", _ROUTER_LINK, f, [f"{p}/**"])
                         for f in ("ingress", "egress")]
        acl["subjects"].append({"id": "upstream", "zids": [creds.router_zid]})
        acl["policies"].append({"id": "upstream", "rules": ["upstream-ingress",
                                                            "upstream-egress"],
                                "subjects": ["upstream"]})
    for aid in creds.agents:
        topics = [*_AGENT_TOPICS, *(["state"] if aid in creds.vehicle_state else [])]
        _grant(acl, agent_user(aid), [agent_user(aid)],
               [f"{p}/agent/{aid}/{t}" for t in topics],
               [f"{p}/alive/agent/{aid}", f"{p}/claims/{aid}/*"])
        _deny_others_near(acl, creds, aid)
    return _admit_members(acl)


def _deny_others_near(acl: dict[str, Any], creds: Credentials, aid: str) -> None:
    """Agent ``aid`` receives no other agent's personal plan batch
    (``plans/near/<other>``, :mod:`protocol.batch`): a deny rule, which wins over the
    members' read rules (nobody but the router's batcher publishes there: no rule grants
    it)."""
    others = [keys.near_batch_key(creds.swarm, o) for o in creds.agents if o != aid]
    if not others:
        return
    user = agent_user(aid)
    rule = {**_rule(f"{user}-others-near", ["put", "delete"], "egress", others),
            "permission": "deny"}
    acl["rules"].append(rule)
    policy = next((q for q in acl["policies"] if q["id"] == user), None)
    if policy is None:
        acl["policies"].append({"id": user, "rules": [rule["id"]], "subjects": [user]})
    else:
        policy["rules"].append(rule["id"])


def vehicle_access_control(creds: Credentials) -> dict[str, Any]:
    """The ``access_control`` section of the sim's vehicle link router: the sim and the
    agents may read the swarm's keys, each ``agent-<id>`` may publish only its own drone's
    commands (``agent/<id>/{trajectory,setpoint}``), and no client may publish anything
    else (the states come from the router's own session, the sim's; the other users may
    log in but neither read nor publish)."""
    p = keys.swarm_prefix(creds.swarm)
    acl = _swarm_acl(p)
    _grant(acl, "sim", ["sim"], [], [])
    for aid in creds.agents:
        _grant(acl, agent_user(aid), [agent_user(aid)],
               [f"{p}/agent/{aid}/{t}" for t in _VEHICLE_TOPICS], [])
    return _admit_members(acl)


def has_access_control(conf: Any) -> bool:
    """Whether zenoh config ``conf`` (a ``zenoh.Config``) enables access control."""
    try:
        return json.loads(conf.get_json("access_control/enabled") or "false") is True
    except ValueError:
        return False


def publisher(key: str) -> str:
    """The user the ACL lets publish on concrete key ``key`` (module table; for an agent's
    state the sim, which a relaying agent may be too).

    :raises ProtocolError: not a swarm key, or a key nobody publishes on (``plans``: the
        router's own; ``claim``: reserved).
    """
    parsed = keys.parse_key(key)
    if parsed.kind == "agent" and parsed.topic != "state":
        return agent_user(str(parsed.agent_id))
    by_kind = {"agent": "sim", "truth": "sim", "mission": "coordinator",
               "control": "coordinator", "status": "coordinator", "report": "coordinator"}
    if parsed.kind not in by_kind:
        raise ProtocolError(f"no client publishes on {key!r}")
    return by_kind[parsed.kind]


def credential_user(conf: Any) -> str | None:
    """The user the credentials of ``conf`` (a :class:`protocol.session.ZenohConfig`) log
    in as, else None (no credentials)."""
    try:
        user = json.loads(conf.to_zenoh().get_json("transport/auth/usrpwd/user"))
    except ValueError:
        return None
    return user if isinstance(user, str) and user else None


def credential_agent_id(conf: Any) -> str | None:
    """The agent id the credentials of ``conf`` (a :class:`protocol.session.ZenohConfig`)
    log in as (user ``agent-<id>``), else None: ``--id auto`` then claims that id only, since
    the router's ACL gives it no other (a claim token it drops is still visible to its own
    session, so the claim could not tell)."""
    user = credential_user(conf)
    if user is not None and user.startswith("agent-") and keys.is_valid_id(user[6:]):
        return user[6:]
    return None


ROUTER_MAX_MESSAGE_BYTES = MAX_PAYLOAD_BYTES + 4096
"""The largest message a router takes from a link [bytes]: the codec's payload limit plus
room for the key and zenoh's headers. A router drops a larger one where it arrives (the link
stays up), so an oversize publication never takes a receiver's bandwidth."""

MESSAGE_LIMIT_KEY = "transport/link/rx/max_message_size"
"""Where a zenoh config holds :data:`ROUTER_MAX_MESSAGE_BYTES`."""


def _rx_limit() -> dict[str, Any]:
    return {"rx": {"max_message_size": ROUTER_MAX_MESSAGE_BYTES}}


def router_config(creds: Credentials, dictionary_file: str, listen: Sequence[str],
                  connect: Sequence[str] = (), tls: TlsFiles | None = None,
                  connect_user: str | None = None) -> dict[str, Any]:
    """A router's zenoh config (JSON-able): listen only on ``listen``, check every client
    against ``dictionary_file``, the ACL of :func:`access_control`; with ``tls`` its
    certificate. ``connect``: other routers it links to (an edge router to the ground
    router), as ``connect_user`` (whose password it then holds)."""
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect), "timeout_ms": -1},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": dictionary_file}},
                      "link": _rx_limit()},
        "access_control": access_control(creds, edge=connect_user is not None),
        "adminspace": {"enabled": True, "permissions": {"read": True, "write": False}},
    }
    if EDGE in creds.passwords and connect_user is None:
        conf["id"] = creds.router_zid
    if connect_user is not None:
        conf["transport"]["auth"]["usrpwd"].update(
            user=connect_user, password=creds.passwords[connect_user])
    if tls is not None:
        conf["transport"]["link"]["tls"] = {
            "root_ca_certificate": tls.ca, "listen_certificate": tls.router_cert,
            "listen_private_key": tls.router_key, "verify_name_on_connect": True}
    return conf


def vehicle_router_config(creds: Credentials, dictionary_file: str,
                          listen: Sequence[str] = ()) -> dict[str, Any]:
    """The zenoh config of the sim's vehicle link router (JSON-able): clients checked
    against ``dictionary_file``, the ACL of :func:`vehicle_access_control`, no scouting, no
    links to other routers. ``listen``: its endpoints (the sim's ``--vehicle-listen`` sets
    them)."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": dictionary_file}},
                      "link": _rx_limit()},
        "access_control": vehicle_access_control(creds),
    }


def vehicle_link_config(listen: Sequence[str], config_file: str | None = None) -> Any:
    """The ``zenoh.Config`` of the sim's vehicle link router on ``listen``: the router config
    file ``config_file``, else the one ``$SWARM_VEHICLE_CONFIG`` names.

    :raises ConfigError: no file, an unreadable one, or one without access control.
    """
    path = config_file or os.environ.get(VEHICLE_CONFIG_ENV) or None
    if path is None:
        raise ConfigError(f"--vehicle-listen needs the vehicle link's access control: set "
                          f"{VEHICLE_CONFIG_ENV} to its router config (router-vehicle.json5 "
                          "of swarm credentials)")
    conf = ZenohConfig(mode="router", listen=list(listen), config_file=path).to_zenoh()
    if not has_access_control(conf):
        raise ConfigError(f"{path}: no access control: the vehicle link would take any "
                          "client's commands (use router-vehicle.json5 of swarm credentials)")
    return conf


def client_config(creds: Credentials, user: str, connect: Sequence[str],
                  tls: TlsFiles | None = None) -> dict[str, Any]:
    """The zenoh config of a client that logs in as ``user`` (JSON-able). The services'
    flags (``--zenoh-connect``...) are written over it; zenoh's own tools take it as is.

    :raises ConfigError: ``user`` has no password in ``creds``.
    """
    if user not in creds.passwords:
        raise ConfigError(f"credentials: no user {user!r} (users: {', '.join(creds.users)})")
    conf: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": creds.passwords[user]}}},
    }
    if tls is not None:
        conf["transport"]["link"] = {"tls": {"root_ca_certificate": tls.ca,
                                             "verify_name_on_connect": True}}
    return conf


def write_private(path: Path, text: str) -> Path:
    """Write ``text`` to ``path``, readable and writable by its owner only (0600), also
    when the file existed with wider permissions."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode())
    finally:
        os.close(fd)
    return path


@dataclass(frozen=True)
class Bundle:
    """A folder of credentials files (:func:`write_bundle`, ``swarm credentials``)."""

    folder: Path

    @property
    def router(self) -> Path:
        return self.folder / "router.json5"

    @property
    def dictionary(self) -> Path:
        return self.folder / "credentials.txt"

    @property
    def plan_key(self) -> Path:
        """The relay key file: the plan relay's alone."""
        return self.folder / "plan.key"

    def member_plan_key(self, user: str) -> Path:
        """``user``'s own plan key file (``plan-<user>.key``)."""
        return self.folder / f"plan-{keys.validate_id(user, 'user')}.key"

    @property
    def vehicle_router(self) -> Path:
        """The sim's vehicle link router config (``--vehicle-listen``)."""
        return self.folder / "router-vehicle.json5"

    def client(self, user: str) -> Path:
        """The client config file of ``user``.

        :raises ConfigError: the folder has none.
        """
        path = self.folder / f"client-{keys.validate_id(user, 'user')}.json5"
        if not path.is_file():
            raise ConfigError(f"credentials: no client file for user {user!r} in {self.folder}")
        return path

    def env(self, user: str) -> dict[str, str]:
        """The environment that makes a service log in as ``user`` and tag its datagrams
        with its own key; the sim's also names its vehicle link router config."""
        env = {CONFIG_ENV: str(self.client(user)),
               PLAN_KEY_ENV: str(self.member_plan_key(user))}
        if user == "sim" and self.vehicle_router.is_file():
            env[VEHICLE_CONFIG_ENV] = str(self.vehicle_router)
        return env


def write_bundle(creds: Credentials, folder: str | Path, listen: Sequence[str],
                 connect: Sequence[str], install_dir: str | None = None,
                 tls: TlsFiles | None = None, edge_listen: Sequence[str] = ()) -> Bundle:
    """Write ``creds`` as files into ``folder`` (made 0700): ``router.json5`` (listening on
    ``listen``), ``router-vehicle.json5`` (the sim's vehicle link), ``credentials.txt``,
    ``plan.key`` (the relay key), and ``client-<user>.json5`` (connecting to ``connect``)
    and ``plan-<user>.key`` for every user, all 0600; with an :data:`EDGE` user also
    ``router-edge.json5``, a second router listening on ``edge_listen`` that links to the
    first one at ``connect`` and enforces the same ACL. ``install_dir``: where the files
    will be on the machines that use them (the routers' configs name their dictionary
    there); default ``folder`` itself."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    bundle = Bundle(out)
    where = Path(install_dir) if install_dir else out.resolve()
    write_private(bundle.dictionary, creds.dictionary())
    write_private(bundle.plan_key, creds.plan_key.hex() + "\n")
    router = router_config(creds, str(where / bundle.dictionary.name), listen, tls=tls)
    write_private(bundle.router, json.dumps(router, indent=2) + "\n")
    vehicle = vehicle_router_config(creds, str(where / bundle.dictionary.name))
    write_private(bundle.vehicle_router, json.dumps(vehicle, indent=2) + "\n")
    if EDGE in creds.passwords:
        edge = router_config(creds, str(where / bundle.dictionary.name), edge_listen,
                             connect, tls, connect_user=EDGE)
        write_private(out / "router-edge.json5", json.dumps(edge, indent=2) + "\n")
    for user in creds.users:
        conf = client_config(creds, user, connect, tls)
        write_private(out / f"client-{user}.json5", json.dumps(conf, indent=2) + "\n")
        write_private(bundle.member_plan_key(user), member_key_text(user, creds.plan_key))
    return bundle


COMPOSE_METRICS_PORT = 9464  # SWARM_METRICS_PORT of the compose `metrics` profile


def write_compose_agents(creds: Credentials, bundle: Bundle, scenario: str) -> Path:
    """``compose.agents.yml`` in the bundle: an override of deploy/docker-compose.yml with
    one agent service per id (``agent-<id>``, ``--id <id>``, the plan relay and the sim's
    vehicle link as the template has them), each mounting only its own client file and plan
    key, in place of the id-claiming replicas (scaled to 0), which would all need
    every agent's credentials. (JSON is YAML.)"""
    services: dict[str, Any] = {"agent": {"deploy": {"replicas": 0}}}
    for aid in creds.agents:
        user = agent_user(aid)
        services[user] = {
            "extends": {"service": "agent"},
            "command": ["agent", "--id", aid, "--scenario", scenario, "--swarm-id",
                        creds.swarm, "--zenoh-mode", "client", "--zenoh-connect",
                        "tcp/router:7447", "--lease", "2", "--vehicle-connect",
                        "tcp/sim:7450", "--plan-relay", "relay:7449"],
            "deploy": {"replicas": 1},
            "depends_on": {s: {"condition": "service_healthy"}
                           for s in ("router", "relay", "sim")},
            "volumes": [f"{bundle.client(user).resolve()}:/run/swarm/zenoh.json5:ro",
                        f"{bundle.member_plan_key(user).resolve()}:/run/swarm/plan.key:ro"],
        }
    # the Prometheus targets of the `metrics` profile (deploy/metrics/prometheus.yml)
    targets = [{"targets": [f"{agent_user(a)}:{COMPOSE_METRICS_PORT}" for a in creds.agents],
                "labels": {"job": "agent"}}]
    sd = bundle.folder / "prometheus-agents.json"  # no secret in it; Prometheus reads it
    sd.write_text(json.dumps(targets, indent=2) + "\n")
    sd.chmod(0o644)
    path = bundle.folder / "compose.agents.yml"
    return write_private(path, json.dumps({"services": services}, indent=2) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm credentials SCENARIO --out DIR``: write a swarm's credentials bundle."""
    p = commandline_parser(
        prog="swarm credentials",
        description="Write a swarm's Zenoh credentials and access control: router.json5 (the "
        "router's config with the ACL), router-vehicle.json5 (the sim's vehicle link, swarm sim "
        "--vehicle-listen, through SWARM_VEHICLE_CONFIG), credentials.txt (its user:password "
        "dictionary), one "
        "client-<user>.json5 per process (agent-<id> per agent, sim, coordinator, dashboard, "
        "observer), plan.key (the plan relay's key) and one plan-<user>.key per process (its "
        "own plan datagram key), each 0600. Give a process its files through "
        "SWARM_ZENOH_CONFIG and SWARM_PLAN_KEY_FILE "
        "(deploy/README.md).")
    p.add_argument("scenario", help="preset, antipodal:N, random:N:SEED or .toml: its agent ids")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write (made 0700)")
    p.add_argument("--swarm-id", default="default")
    p.add_argument("--listen", default="tcp/0.0.0.0:7447", metavar="ENDPOINTS",
                   help="the router's endpoints, comma-separated (default tcp/0.0.0.0:7447; "
                   "tls/...:7447 with --tls-dir)")
    p.add_argument("--connect", default="tcp/router:7447", metavar="ENDPOINTS",
                   help="the router endpoint(s) written in the client files")
    p.add_argument("--install-dir", metavar="DIR",
                   help="where the files will be on the router's machine (default: --out)")
    p.add_argument("--tls-dir", metavar="DIR", help="folder of ca.pem, router-cert.pem and "
                   "router-key.pem on the machines (deploy/README.md, 'TLS'): the configs "
                   "then use them")
    p.add_argument("--edge", metavar="ENDPOINTS", help="also a second router listening "
                   "there (router-edge.json5) that links to the first at --connect")
    p.add_argument("--compose", action="store_true", help="for deploy/docker-compose.yml: "
                   "files as the containers see them (/etc/zenoh/swarm), plus "
                   "compose.agents.yml with one agent service per id")
    p.add_argument("--vehicle-state", default="", metavar="IDS",
                   help="agents (comma-separated, or 'all') that publish their own drone's "
                   "state (real vehicles relayed by their agent)")
    args = p.parse_args(argv)
    setup_logging(args)
    from protocol.scenario import resolve_scenario
    from protocol.session import parse_endpoints

    try:
        ids = [a.id for a in resolve_scenario(args.scenario).agents]
        relayed = ids if args.vehicle_state == "all" else \
            [a for a in args.vehicle_state.split(",") if a]
        tls = None if args.tls_dir is None else TlsFiles(
            *(str(Path(args.tls_dir) / n) for n in ("ca.pem", "router-cert.pem",
                                                     "router-key.pem")))
        creds = Credentials.generate(args.swarm_id, ids, relayed, edge=bool(args.edge))
        install = "/etc/zenoh/swarm" if args.compose else args.install_dir
        bundle = write_bundle(creds, args.out, parse_endpoints(args.listen, "--listen"),
                              parse_endpoints(args.connect, "--connect"), install, tls,
                              parse_endpoints(args.edge, "--edge"))
        if args.compose:
            write_compose_agents(creds, bundle, args.scenario)
    except (SwarmError, OSError) as exc:
        print(f"swarm credentials: error: {exc}", file=sys.stderr)
        return 2
    print(f"credentials for swarm {creds.swarm} ({len(ids)} agents, {len(creds.users)} users) "
          f"written to {bundle.folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
