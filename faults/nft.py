"""Network faults on the switch of a :class:`~faults.netns.Testbed`: loss, partitions, bandwidth.

Every rule sits in the switch namespace, on the bridge, in the testbed's own table
``table bridge <testbed id>``, chain ``faults`` (hook ``forward``). A rule matches a host's
bridge port: ``oifname "p-a1"`` is traffic *towards* host a1, ``iifname "p-a1"`` traffic
*from* it. A dropped frame is lost on the wire, as in a real network: the sender's
``send()`` succeeds, TCP retransmits, UDP datagrams vanish. (A rule in a host's own OUTPUT
hook would instead make ``send()`` fail with EPERM, which no real network does.)

Bandwidth limits are ``tc tbf`` qdiscs on the switch: towards a host on the egress of its
port; from a host on an ``ifb`` device its port's ingress is redirected to (``u32`` +
``mirred``), so the limit also acts on the wire and not in the sender's own stack.

Each call returns a :class:`Fault` handle; :func:`heal` removes one handle or all of them.
The table is deleted with the testbed.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import dataclass, field

from faults import FaultsError
from faults.netns import Testbed

__all__ = [
    "DIRECTIONS",
    "Fault",
    "bandwidth",
    "dropped",
    "heal",
    "loss",
    "partition",
]

#: ``"to"``: frames the switch sends towards the host; ``"from"``: frames the host sends;
#: ``"both"``: either.
DIRECTIONS = ("to", "from", "both")
_RATE_RE = re.compile(r"^\d+(\.\d+)?(bit|kbit|mbit|gbit|bps|kbps|mbps|gbps)$")
_SIZE_RE = re.compile(r"^\d+(\.\d+)?(b|kb|mb|k|m|bit|kbit|mbit)?$")
_TIME_RE = re.compile(r"^\d+(\.\d+)?(s|ms|us)$")
_HANDLE_RE = re.compile(r"# handle (\d+)")


@dataclass
class Fault:
    """A fault that is active until :func:`heal` removes it.

    :ivar kind: ``"loss"``, ``"partition"`` or ``"bandwidth"``.
    :ivar hosts: host names it acts on.
    :ivar detail: parameters (percent, direction, rate...).
    :ivar rule_handles: nft rule handles in the testbed's ``faults`` chain.
    :ivar tc_devices: switch devices that got a qdisc (root qdisc / ingress / ifb) from it.
    """

    kind: str
    hosts: list[str]
    detail: dict[str, object]
    rule_handles: list[int] = field(default_factory=list)
    tc_devices: list[tuple[str, str]] = field(default_factory=list)  # (what, device)
    active: bool = True

    def __str__(self) -> str:
        return f"{self.kind}({', '.join(self.hosts)}; {self.detail})"


def _hosts(testbed: Testbed, hosts: str | Iterable[str]) -> list[str]:
    names = [hosts] if isinstance(hosts, str) else list(hosts)
    if not names:
        raise FaultsError("no hosts given")
    for n in names:
        testbed.host(n)  # raises for unknown names
    return names


def _port_set(testbed: Testbed, names: list[str]) -> str:
    return "{ " + ", ".join(f'"{testbed.host(n).port}"' for n in names) + " }"


def _check_direction(direction: str) -> None:
    if direction not in DIRECTIONS:
        raise FaultsError(f"direction {direction!r}: expected one of {', '.join(DIRECTIONS)}")


def _exempt_match(exempt: Iterable[str]) -> str:
    """nft match (with a trailing space) for frames neither from nor to ``exempt``; ``""``
    for none. Raises FaultsError for anything but IPv4 addresses."""
    ips = sorted(set(exempt))
    for ip in ips:
        parts = ip.split(".")
        if len(parts) != 4 or not all(p.isdigit() and 0 <= int(p) <= 255 for p in parts):
            raise FaultsError(f"exempt: {ip!r} is not an IPv4 address")
    if not ips:
        return ""
    s = "{ " + ", ".join(ips) + " }"
    return f"ip saddr != {s} ip daddr != {s} "


def _add_rules(testbed: Testbed, rules: list[str]) -> list[int]:
    testbed.ensure_nft_table()
    script = "".join(f"add rule bridge {testbed.table} faults {r}\n" for r in rules)
    res = testbed.switch(["nft", "--echo", "--handle", "-f", "-"], input_text=script)
    handles = [int(h) for h in _HANDLE_RE.findall(res.stdout)]
    if len(handles) != len(rules):
        # cannot tell which rule is which: remove what we got and fail
        for h in handles:
            _delete_rule(testbed, h)
        raise FaultsError(f"nft did not echo {len(rules)} rule handles: {res.stdout!r}")
    return handles


def _delete_rule(testbed: Testbed, handle: int) -> None:
    testbed.switch(
        ["nft", "delete", "rule", "bridge", testbed.table, "faults", "handle", str(handle)],
        check=False,
    )


def _register(testbed: Testbed, fault: Fault) -> Fault:
    testbed.faults.append(fault)
    return fault


def loss(
    testbed: Testbed,
    hosts: str | Iterable[str],
    percent: float,
    direction: str = "both",
    *,
    ip_only: bool = True,
    exempt: Iterable[str] = (),
) -> Fault:
    """Drop ``percent`` % of the frames to/from ``hosts`` at random (independently per frame).

    :param percent: loss probability [%], 0..100, resolution 0.01 %.
    :param direction: ``"to"`` the hosts, ``"from"`` them, or ``"both"`` (a TCP segment and
        its ACK can then both be lost).
    :param ip_only: only IPv4 frames (default), so ARP keeps working and the loss applies
        to the traffic under test only.
    :param exempt: IPv4 addresses whose traffic with the hosts is spared: a separate, ideal
        link (the scorecard's onboard vehicle link between each agent and the sim host).
    """
    names = _hosts(testbed, hosts)
    _check_direction(direction)
    if isinstance(percent, bool) or not 0 <= percent <= 100:
        raise FaultsError(f"loss percent {percent!r} outside 0..100")
    ports = _port_set(testbed, names)
    spared = _exempt_match(exempt)
    match_ip = "ether type ip " if ip_only or spared else ""
    match_ip += spared
    threshold = round(percent * 100)
    chance = f"numgen random mod 10000 < {threshold} " if threshold < 10000 else ""
    stmt = f"{match_ip}{chance}counter drop"
    rules = []
    if direction in ("to", "both"):
        rules.append(f"oifname {ports} {stmt}")
    if direction in ("from", "both"):
        rules.append(f"iifname {ports} {stmt}")
    fault = Fault("loss", names, {"percent": percent, "direction": direction,
                                  "exempt": sorted(set(exempt))})
    fault.rule_handles = _add_rules(testbed, rules)
    return _register(testbed, fault)


def partition(
    testbed: Testbed,
    hosts: str | Iterable[str],
    *,
    keep_internal: bool = False,
    exempt: Iterable[str] = (),
) -> Fault:
    """Cut ``hosts`` off the network: drop every frame to or from their ports (ARP included).

    :param keep_internal: the listed hosts still reach one another; only traffic between
        them and the rest of the testbed is dropped (a split into two islands).
    :param exempt: IPv4 addresses whose traffic with the hosts is spared (see :func:`loss`);
        then only IPv4 frames are dropped, so ARP keeps the spared link working.
    """
    names = _hosts(testbed, hosts)
    ports = _port_set(testbed, names)
    spared = _exempt_match(exempt)
    what = f"ether type ip {spared}" if spared else ""
    if keep_internal:
        rules = [
            f"iifname {ports} oifname != {ports} {what}counter drop",
            f"iifname != {ports} oifname {ports} {what}counter drop",
        ]
    else:
        rules = [f"iifname {ports} {what}counter drop", f"oifname {ports} {what}counter drop"]
    fault = Fault("partition", names, {"keep_internal": keep_internal,
                                       "exempt": sorted(set(exempt))})
    fault.rule_handles = _add_rules(testbed, rules)
    return _register(testbed, fault)


def bandwidth(
    testbed: Testbed,
    host: str,
    rate: str = "1mbit",
    burst: str = "32kbit",
    latency: str = "50ms",
    direction: str = "to",
) -> Fault:
    """Limit the link of ``host`` with a token bucket (``tc tbf``) on the switch.

    :param rate: tc rate, e.g. ``"1mbit"`` (10^6 bit/s) or ``"100kbps"`` (bytes/s).
    :param burst: bucket size (tc size, e.g. ``"32kbit"``); must hold at least one MTU frame.
    :param latency: longest a frame may wait in the bucket's queue before being dropped.
    :param direction: ``"to"`` the host (egress of its switch port), ``"from"`` it (its
        port's ingress redirected to an ifb device), or ``"both"``.
    """
    (name,) = _hosts(testbed, host)
    _check_direction(direction)
    if not _RATE_RE.match(rate):
        raise FaultsError(f"bandwidth rate {rate!r}: expected e.g. 1mbit, 500kbit, 100kbps")
    if not _SIZE_RE.match(burst):
        raise FaultsError(f"bandwidth burst {burst!r}: expected e.g. 32kbit, 4kb")
    if not _TIME_RE.match(latency):
        raise FaultsError(f"bandwidth latency {latency!r}: expected e.g. 50ms")
    for other in testbed.faults:
        if other.active and other.kind == "bandwidth" and name in other.hosts:
            d = other.detail["direction"]
            if d == "both" or direction == "both" or d == direction:
                raise FaultsError(f"host {name} already has a bandwidth limit {other}; heal it")
    port = testbed.host(name).port
    tbf = ["tbf", "rate", rate, "burst", burst, "latency", latency]
    fault = Fault("bandwidth", [name],
                  {"rate": rate, "burst": burst, "latency": latency, "direction": direction})
    try:
        if direction in ("to", "both"):
            testbed.switch(["tc", "qdisc", "add", "dev", port, "root", *tbf])
            fault.tc_devices.append(("root", port))
        if direction in ("from", "both"):
            ifb = f"i-{name}"
            testbed.switch(["ip", "link", "add", ifb, "type", "ifb"])
            fault.tc_devices.append(("ifb", ifb))
            testbed.switch(["ip", "link", "set", ifb, "up"])
            testbed.switch(["tc", "qdisc", "add", "dev", ifb, "root", *tbf])
            testbed.switch(["tc", "qdisc", "add", "dev", port, "handle", "ffff:", "ingress"])
            fault.tc_devices.append(("ingress", port))
            testbed.switch(["tc", "filter", "add", "dev", port, "parent", "ffff:",
                            "protocol", "all", "u32", "match", "u32", "0", "0",
                            "action", "mirred", "egress", "redirect", "dev", ifb])
    except FaultsError:
        _remove_tc(testbed, fault)
        raise
    return _register(testbed, fault)


def _remove_tc(testbed: Testbed, fault: Fault) -> None:
    for what, dev in reversed(fault.tc_devices):
        if what == "root":
            testbed.switch(["tc", "qdisc", "del", "dev", dev, "root"], check=False)
        elif what == "ingress":
            testbed.switch(["tc", "qdisc", "del", "dev", dev, "ingress"], check=False)
        elif what == "ifb":
            testbed.switch(["ip", "link", "del", dev], check=False)
    fault.tc_devices.clear()


def heal(testbed: Testbed, fault: Fault | str | None = "all") -> list[Fault]:
    """Remove one fault (its handle) or every active one (``"all"`` / ``None``).

    :returns: the faults removed (already healed handles are skipped).
    :raises FaultsError: ``fault`` is a string other than ``"all"``.
    """
    if fault is None or fault == "all":
        targets = [f for f in testbed.faults if f.active]
    elif isinstance(fault, Fault):
        targets = [fault] if fault.active else []
    else:
        raise FaultsError(f"heal: expected a Fault handle or 'all', got {fault!r}")
    for f in targets:
        for h in f.rule_handles:
            _delete_rule(testbed, h)
        _remove_tc(testbed, f)
        f.active = False
        if f in testbed.faults:
            testbed.faults.remove(f)
    return targets


def dropped(testbed: Testbed, fault: Fault) -> int:
    """Frames dropped so far by the nft rules of ``fault`` (their counters)."""
    if not fault.rule_handles:
        return 0
    res = testbed.switch(["nft", "-j", "list", "chain", "bridge", testbed.table, "faults"])
    total = 0
    wanted = set(fault.rule_handles)
    for item in json.loads(res.stdout).get("nftables", []):
        rule = item.get("rule")
        if not rule or rule.get("handle") not in wanted:
            continue
        for expr in rule.get("expr", []):
            counter = expr.get("counter") if isinstance(expr, dict) else None
            if isinstance(counter, dict):
                total += int(counter.get("packets", 0))
    return total
