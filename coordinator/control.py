"""`swarm control start|stop|hold|land`: the dashboard's buttons from a shell.

Publishes one :class:`~protocol.messages.Control` on the swarm's ``control`` key (a few
copies, since a sample may drop), as a ground service the agents take commands from
(:data:`protocol.keys.GROUND_SENDERS`): the user its credentials log in as
(``$SWARM_ZENOH_CONFIG`` or ``--zenoh-config``; ``coordinator`` or ``dashboard``, the users
the router's ACL lets publish there, :mod:`protocol.auth`), or ``--as`` on a router without
credentials. What the agents do: ``start`` flies to the goals, ``stop`` and ``hold`` hold
where they are, ``land`` lands each drone below where it is and keeps it landed (final,
:mod:`agent.ladder`).

``--wait S``: then watch the agents' telemetry for up to S seconds until every agent heard
reports the command's status (``land``: ``landed``; ``stop``/``hold``: ``hold``; ``start``:
anything else), one line per agent; exit 1 if one did not.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Sequence

from protocol import keys
from protocol.auth import credential_user
from protocol.codec import decode_from_key, encode
from protocol.commandline import EXIT_FAILED, EXIT_OK, EXIT_REFUSED, setup_logging
from protocol.commandline import parser as commandline_parser
from protocol.errors import ConfigError, ProtocolError
from protocol.messages import Command, Control, Telemetry
from protocol.sequence import seq_origin
from protocol.session import ZenohConfig, add_zenoh_arguments, open_session, zenoh_config_from_args

__all__ = ["main", "reached", "sender_for"]

_WAIT_STATUS = {Command.LAND: "landed", Command.STOP: "hold", Command.HOLD: "hold"}


def sender_for(zc: ZenohConfig, as_user: str) -> str:
    """The sender id to publish as: the credentials' user, which must be a ground service;
    ``as_user`` without credentials.

    :raises ConfigError: the credentials are another user's."""
    user = credential_user(zc)
    if user is None:
        return as_user
    if user not in keys.GROUND_SENDERS:
        raise ConfigError(f"the credentials log in as {user!r}; only "
                          f"{' or '.join(sorted(keys.GROUND_SENDERS))} may publish control "
                          "(the router's access control)")
    return user


def reached(command: Command, status: str) -> bool:
    """Whether an agent's telemetry ``status`` shows it took ``command``."""
    want = _WAIT_STATUS.get(command)
    return status == want if want is not None else status not in ("hold", "landed")


def _watch(session: object, swarm: str, command: Command, wait_s: float) -> dict[str, str]:
    """Each agent's newest telemetry status, heard within ``wait_s`` [s] of now; returns as
    soon as every agent heard (for at least 1 s) shows ``command`` taken."""
    statuses: dict[str, str] = {}
    lock = threading.Lock()

    def on_sample(sample: object) -> None:
        try:
            msg = decode_from_key(str(sample.key_expr), sample.payload,  # type: ignore[attr-defined]
                                  Telemetry, swarm)
        except ProtocolError:
            return
        if not isinstance(msg, Telemetry):  # decode_from_key guarantees it
            return
        with lock:
            statuses[msg.sender] = msg.status

    sub = session.declare_subscriber(keys.all_telemetry_key(swarm), on_sample)  # type: ignore[attr-defined]
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < wait_s:
            with lock:
                done = bool(statuses) and all(reached(command, s) for s in statuses.values())
            if done and time.monotonic() - t0 >= 1.0:
                break
            time.sleep(0.1)
    finally:
        sub.undeclare()
    with lock:
        return dict(statuses)


def run(command: Command, swarm: str, zc: ZenohConfig, as_user: str, copies: int,
        wait_s: float) -> int:
    sender = sender_for(zc, as_user)
    with open_session(zc) as session:
        seq = seq_origin(time.time())
        for k in range(copies):
            msg = Control(sender=sender, seq=seq + k, stamp_ns=time.time_ns(), command=command)
            session.put(keys.control_key(swarm), encode(msg))
            time.sleep(0.1)
        print(f"swarm control: {command} sent to swarm {swarm} as {sender} ({copies} copies)",
              flush=True)
        if wait_s <= 0:
            return EXIT_OK
        statuses = _watch(session, swarm, command, wait_s)
    for aid in sorted(statuses):
        ok = reached(command, statuses[aid])
        print(f"swarm control: {aid} {statuses[aid]}{'' if ok else ' (not taken)'}", flush=True)
    if not statuses:
        print(f"swarm control: no agent heard within {wait_s:g} s", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK if all(reached(command, s) for s in statuses.values()) else EXIT_FAILED


def main(argv: Sequence[str] | None = None) -> int:
    p = commandline_parser(
        prog="swarm control",
        description="Send the swarm a command as the dashboard's buttons do: start, stop, "
        "hold or land (land is final: each drone lands below where it is).")
    p.add_argument("command", choices=[c.value for c in Command])
    p.add_argument("--swarm-id", default="default", help="swarm id (key prefix swarm/<id>/)")
    p.add_argument("--as", dest="as_user", choices=sorted(keys.GROUND_SENDERS),
                   default=keys.DASHBOARD_ID,
                   help="sender on a router without credentials (with credentials: their user)")
    p.add_argument("--copies", type=int, default=3, help="copies sent, 0.1 s apart (1..10)")
    p.add_argument("--wait", type=float, default=0.0, metavar="S",
                   help="watch the agents' telemetry up to S seconds until each shows the "
                   "command taken (0: do not watch)")
    add_zenoh_arguments(p)
    args = p.parse_args(argv)
    setup_logging(args)
    if not 1 <= args.copies <= 10 or not 0 <= args.wait <= 3600:
        p.error("--copies must be in 1..10 and --wait in 0..3600")
    try:
        keys.validate_id(args.swarm_id, "swarm id")
        return run(Command(args.command), args.swarm_id, zenoh_config_from_args(args),
                   args.as_user, args.copies, args.wait)
    except (ConfigError, ProtocolError) as exc:
        print(f"swarm control: error: {exc}", file=sys.stderr)
        return EXIT_REFUSED


if __name__ == "__main__":
    sys.exit(main())
