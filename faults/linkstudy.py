"""How a Zenoh link between two clients and a router holds up under random loss.

``python -m faults.linkstudy [--transport tcp quic udp] [--loss 50] [--direction both]
[--seconds 30] [--lease-ms 2000] [--kernel-tcp radio|stock]``

Per transport: a testbed with hosts ``router``, ``a`` and ``b``; ``b`` subscribes, ``a``
declares a liveliness token and a best-effort publisher (every declaration made before the
fault, so only the flight itself is under loss), then the loss goes on a's and b's switch
ports and ``a`` publishes a 300-byte message at 5 Hz (a plan's rate and size) for
``--seconds``. Printed per transport: messages delivered of those sent, the longest gap
between deliveries, and how often b saw a's liveliness token vanish during the flight (a
session closed on the way).

Transports: ``tcp`` (``tcp/<router>:7447``), ``quic`` (``udp/<router>:7448?rel=1``, QUIC
streams) and ``udp`` (``udp/<router>:7449``, zenoh over raw best-effort UDP). This is the
measurement behind docs/faults.md, finding 3 ("50 % loss breaks the links themselves").
Needs root, ip and nft, like ``swarm faults``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

from faults import FaultsError, nft
from faults.harness import child_env
from faults.netns import Testbed, missing_requirements

TRANSPORTS = ("tcp", "quic", "udp")

# One process of the study: ``router EPS SECONDS``, ``pub EP SECONDS LEASE_MS`` or
# ``sub EP SECONDS LEASE_MS``; the publisher and subscriber print one JSON line at the end.
NODE = r"""
import json, sys, time, zenoh
from protocol.session import ZenohConfig, open_session
role, ep, dur = sys.argv[1], sys.argv[2], float(sys.argv[3])
if role == "router":
    cfg = ZenohConfig(mode="router", listen=ep.split(","))
else:
    cfg = ZenohConfig(mode="client", connect=[ep], lease_s=float(sys.argv[4]) / 1000)
with open_session(cfg) as s:
    if role == "router":
        print("ready", flush=True)
        time.sleep(dur)
    elif role == "pub":
        tok = s.liveliness().declare_token("study/alive/a")
        pub = s.declare_publisher("study/plan", reliability=zenoh.Reliability.BEST_EFFORT,
                                  congestion_control=zenoh.CongestionControl.DROP)
        time.sleep(1.0)  # declarations settle before the fault
        print("ready", flush=True)
        sys.stdin.readline()  # the fault is on
        n, end = 0, time.time() + dur
        while time.time() < end:
            pub.put(json.dumps({"t": time.time()}).ljust(300))
            n += 1
            time.sleep(0.2)
        print(json.dumps({"sent": n}), flush=True)
        sys.stdin.readline()  # the subscriber has reported: only now may the token go
    else:
        got, gone = [], [0]
        def on_plan(sample):
            got.append(json.loads(sample.payload.to_bytes())["t"])
        def on_alive(sample):
            if sample.kind == zenoh.SampleKind.DELETE:
                gone[0] += 1
        subs = [s.declare_subscriber("study/plan", on_plan),
                s.liveliness().declare_subscriber("study/alive/**", on_alive, history=True)]
        print("ready", flush=True)
        sys.stdin.readline()  # the publisher is done
        time.sleep(1.0)
        gaps = [b - a for a, b in zip(got, got[1:])]
        print(json.dumps({"got": len(got), "max_gap_s": max(gaps, default=None),
                          "token_lost": gone[0]}), flush=True)
        for d in subs:
            d.undeclare()
"""


def _last_json(lines: list[str]) -> dict:
    for line in reversed(lines):
        if line.startswith("{"):
            return json.loads(line)
    return {}


def _tell(proc) -> None:
    """One line on the child's stdin: the go-ahead it waits for."""
    stdin = proc.popen.stdin
    if stdin is None:
        raise FaultsError(f"{proc.name}: no stdin pipe")
    stdin.write("go\n")
    stdin.flush()


def run_one(transport: str, loss: float, direction: str, seconds: float, lease_ms: int,
            kernel_tcp: str = "radio") -> dict:
    """One transport under one loss; returns the row."""
    with Testbed(["router", "a", "b"]) as tb:
        if kernel_tcp == "radio":
            for h in tb.hosts.values():
                h.tune_tcp_for_radio()
        ip = tb.host("router").ip
        eps = {"tcp": f"tcp/{ip}:7447", "quic": f"udp/{ip}:7448?rel=1",
               "udp": f"udp/{ip}:7449"}
        py = sys.executable
        router = tb.host("router").popen([py, "-c", NODE, "router", ",".join(eps.values()),
                                          str(seconds + 60)], name="router", env=child_env())
        router.wait_for_line("ready", timeout=30)
        args = [eps[transport], str(seconds), str(lease_ms)]
        sub = tb.host("b").popen([py, "-c", NODE, "sub", *args], name="sub", env=child_env(),
                                 stdin=-1)
        sub.wait_for_line("ready", timeout=30)
        pub = tb.host("a").popen([py, "-c", NODE, "pub", *args], name="pub", env=child_env(),
                                 stdin=-1)
        pub.wait_for_line("ready", timeout=30)
        fault = nft.loss(tb, ["a", "b"], loss, direction) if loss > 0 else None
        _tell(pub)
        pub.wait_for_line('{"sent"', timeout=seconds + 30)
        _tell(sub)
        sub.wait_for_line('{"got"', timeout=30)
        _tell(pub)
        if fault is not None:
            nft.heal(tb, fault)
        sent, seen = _last_json(pub.lines()), _last_json(sub.lines())
    return {"transport": transport, "loss_pct": loss, "direction": direction,
            "lease_ms": lease_ms, "kernel_tcp": kernel_tcp, "sent": sent.get("sent"),
            "delivered": seen.get("got"), "max_gap_s": seen.get("max_gap_s"),
            "token_lost": seen.get("token_lost")}


def format_rows(rows: list[dict]) -> str:
    out = ["| transport | loss | direction | lease [ms] | delivered | max gap [s] | "
           "token lost |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        gap = "-" if r["max_gap_s"] is None else f"{r['max_gap_s']:.2f}"
        out.append(f"| {r['transport']} | {r['loss_pct']:g} % | {r['direction']} | "
                   f"{r['lease_ms']} | {r['delivered']}/{r['sent']} | {gap} | "
                   f"{r['token_lost']} |")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m faults.linkstudy",
                                description=__doc__.splitlines()[0])
    p.add_argument("--transport", nargs="+", choices=TRANSPORTS, default=list(TRANSPORTS))
    p.add_argument("--loss", type=float, default=50.0, help="loss [%%] (default 50)")
    p.add_argument("--direction", choices=("both", "to", "from"), default="both",
                   help="towards the two clients, from them, or both (default)")
    p.add_argument("--seconds", type=float, default=30.0, help="publishing time (30)")
    p.add_argument("--lease-ms", type=int, default=2000, help="the clients' lease (2000)")
    p.add_argument("--kernel-tcp", choices=("radio", "stock"), default="radio")
    args = p.parse_args(argv)
    why = missing_requirements()
    if why is not None:
        print(f"linkstudy: {why}", file=sys.stderr)
        return 2
    if not 0 <= args.loss <= 100 or args.seconds <= 0 or args.lease_ms <= 0:
        print("linkstudy: --loss 0..100, --seconds and --lease-ms > 0", file=sys.stderr)
        return 2
    rows = []
    for t in args.transport:
        print(f"{t}: {args.loss:g} % loss ({args.direction}) for {args.seconds:g} s ...",
              flush=True)
        t0 = time.time()
        try:
            rows.append(run_one(t, args.loss, args.direction, args.seconds, args.lease_ms,
                                args.kernel_tcp))
        except FaultsError as exc:
            print(f"linkstudy: {t}: {exc}", file=sys.stderr)
            return 1
        r = rows[-1]
        print(f"{t}: {r['delivered']}/{r['sent']} delivered ({time.time() - t0:.0f} s)",
              flush=True)
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
