"""Agent id claiming: identical agent processes (``docker compose up --scale agent=8``, one
image on every companion computer) each take a distinct id of the scenario, without a
hand-written id per process.

Protocol (liveliness tokens only; no coordinator needed):

1. Ask the router for the live agent tokens ``swarm/<s>/alive/agent/*`` and the live claim
   tokens ``swarm/<s>/claims/<id>/<nonce>``; pick the lowest id of the scenario (in scenario
   order) that is in neither.
2. Declare the claim token ``swarm/<s>/claims/<id>/<nonce>`` (random 64-bit nonce) and watch
   the claims on that id. After :data:`SETTLE_S` ask again: a claim on the same id with
   another nonce means two processes picked it at once: every process that sees the conflict
   withdraws and retries after a random back-off. (On one router, of two simultaneous
   claimers at least the later one sees the other, so at most one keeps the id.)
3. Keep the claim token as long as the agent runs: it disappears with the process (a killed
   process closes its link), so the id becomes free again for a replacement.

When every id is taken, the claimer waits (a hot spare) until an id becomes free.

``swarm agent --id auto --scenario S ...`` claims its id this way inside its own session and
holds the claim for its lifetime (the agent service of deploy/docker-compose.yml).
``python -m protocol.claim [agent arguments without --id]`` does the same as a wrapper: it
claims an id and runs ``python -m agent --id <claimed> <agent arguments>`` as its child,
holding the claim while the child runs, forwarding SIGINT/SIGTERM and returning the child's
exit code.
"""

from __future__ import annotations

import argparse
import contextlib
import random
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from protocol import keys
from protocol.errors import SwarmError
from protocol.session import ZenohConfig, open_session
from protocol.signals import stop_on_signals

__all__ = ["SETTLE_S", "Claim", "claim_agent_id", "claims_key", "free_ids", "main"]

#: time [s] a fresh claim is left to propagate before it is checked for a conflict
SETTLE_S = 0.5
_QUERY_TIMEOUT_S = 3.0


claims_key = keys.claims_key


def _live(session: zenoh.Session, key: str) -> list[str]:
    """Keys of the live liveliness tokens matching ``key`` (as the router knows them)."""
    out: list[str] = []
    for reply in session.liveliness().get(key, timeout=_QUERY_TIMEOUT_S):
        ok = reply.ok
        if ok is not None:
            out.append(str(ok.key_expr))
    return out


def _taken(session: zenoh.Session, swarm: str) -> tuple[set[str], dict[str, set[str]]]:
    """(ids with a live agent token, {id: nonces of live claims})."""
    agents = {k.rsplit("/", 1)[1] for k in _live(session, keys.all_alive_key(swarm, "agent"))}
    claims: dict[str, set[str]] = {}
    for k in _live(session, claims_key(swarm)):
        parts = k.split("/")
        claims.setdefault(parts[-2], set()).add(parts[-1])
    return agents, claims


def free_ids(candidates: Sequence[str], agents: set[str], claims: dict[str, set[str]]) -> list[str]:
    """The candidates (in order) that have neither a live agent nor a live claim."""
    return [a for a in candidates if a not in agents and not claims.get(a)]


@dataclass
class Claim:
    """A held claim: ``agent_id`` stays ours until :meth:`release` (or the process ends)."""

    agent_id: str
    nonce: str
    token: Any

    def release(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self.token.undeclare()


def claim_agent_id(
    session: zenoh.Session,
    swarm: str,
    candidates: Sequence[str],
    *,
    timeout_s: float | None = None,
    stop: threading.Event | None = None,
    rng: random.Random | None = None,
) -> Claim:
    """Claim the lowest free id of ``candidates`` (see the module docstring).

    :param timeout_s: give up after this long [s] (``None``: wait for a free id forever).
    :raises SwarmError: no id could be claimed within ``timeout_s``, or ``stop`` was set.
    """
    if not candidates:
        raise SwarmError("id claiming: the scenario has no agents")
    rng = rng or random.Random()
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    stop = stop or threading.Event()
    changed = threading.Event()
    # any change of agent or claim tokens wakes a waiting spare
    watchers = [session.liveliness().declare_subscriber(k, lambda _s: changed.set())
                for k in (keys.all_alive_key(swarm, "agent"), claims_key(swarm))]
    try:
        while True:
            if stop.is_set():
                raise SwarmError("id claiming: interrupted")
            if deadline is not None and time.monotonic() > deadline:
                raise SwarmError(f"id claiming: no free agent id among {list(candidates)} "
                                 f"within {timeout_s:.0f} s")
            changed.clear()
            agents, claims = _taken(session, swarm)
            free = free_ids(candidates, agents, claims)
            if not free:
                changed.wait(1.0)  # a spare: retry when a token vanishes (or every second)
                continue
            aid = free[0]
            nonce = f"{rng.getrandbits(64):016x}"
            token = session.liveliness().declare_token(claims_key(swarm, aid, nonce))
            stop.wait(SETTLE_S)
            agents, claims = _taken(session, swarm)
            others = claims.get(aid, set()) - {nonce}
            if aid not in agents and not others:
                return Claim(aid, nonce, token)
            with contextlib.suppress(zenoh.ZError):
                token.undeclare()
            stop.wait(rng.uniform(0.05, 1.0))  # random back-off breaks the tie
    finally:
        for w in watchers:
            with contextlib.suppress(zenoh.ZError):
                w.undeclare()


# --------------------------------------------------------------------------- runner


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m protocol.claim",
        description="Claim the lowest free agent id of the scenario (liveliness tokens), then "
        "run `python -m agent --id <id> ARGS...` holding the claim. ARGS are the agent's "
        "own arguments without --id; --scenario is required.", add_help=True)
    p.add_argument("--scenario", required=True)
    p.add_argument("--swarm-id", default="default")
    p.add_argument("--zenoh-mode", choices=["client", "peer"], default="client")
    p.add_argument("--zenoh-connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-listen", default=None)
    p.add_argument("--claim-timeout", type=float, default=None,
                   help="give up after this long [s] (default: wait for a free id forever)")
    return p


@contextlib.contextmanager
def _signals(stop: threading.Event, child: list[subprocess.Popen[bytes]]) -> Iterator[None]:
    def forward(signum: int) -> None:
        for c in child:
            with contextlib.suppress(ProcessLookupError):
                c.send_signal(signum)

    with stop_on_signals(stop, forward):
        yield


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args, _ = _parser().parse_known_args(argv)
    if "--id" in argv or any(a.startswith("--id=") for a in argv):
        print("python -m protocol.claim: error: --id is claimed, do not pass it",
              file=sys.stderr, flush=True)
        return 2
    from protocol.scenario import resolve_scenario

    claimer_flags = {"--claim-timeout"}
    agent_argv: list[str] = []
    it = iter(argv)
    for a in it:
        if a in claimer_flags:
            next(it, None)
        elif not a.startswith("--claim-timeout="):
            agent_argv.append(a)
    stop = threading.Event()
    child: list[subprocess.Popen[bytes]] = []
    try:
        candidates = [a.id for a in resolve_scenario(args.scenario).agents]
        zc = ZenohConfig.from_cli(args.zenoh_mode, args.zenoh_listen, args.zenoh_connect)
        with _signals(stop, child), open_session(zc) as session:
            claim = claim_agent_id(session, args.swarm_id, candidates,
                                   timeout_s=args.claim_timeout, stop=stop)
            print(f"claimed agent id {claim.agent_id} (swarm {args.swarm_id}, "
                  f"{len(candidates)} ids in {args.scenario})", flush=True)
            try:
                child.append(subprocess.Popen(
                    [sys.executable, "-m", "agent", "--id", claim.agent_id, *agent_argv]))
                if stop.is_set():
                    child[0].terminate()
                return child[0].wait()
            finally:
                if child and child[0].poll() is None:
                    child[0].kill()
                    child[0].wait()
                claim.release()
    except SwarmError as exc:
        print(f"python -m protocol.claim: error: {exc}", file=sys.stderr, flush=True)
        return 130 if stop.is_set() else 2


if __name__ == "__main__":
    sys.exit(main())
