"""A flight recording (the ``run.mcap`` of :mod:`coordinator.recorder`) as the dashboard
replays it: the messages the live dashboard subscribes to, in the order they were recorded,
and the closest approach of the drones over time from the recorded ground truth.

:func:`load` reads the file once, whole (a paper-8 flight is well under a megabyte): the
plans, states, telemetry, missions, truth, run status and report, each with its log time
(when the recorder received it) and its Zenoh key (``swarm/<s>`` and the topic), the bytes
unchanged, to be decoded and checked on their way into the store as live samples are
(:class:`dashboard.bridge.StoreFeed`); the replay spans them (from the first to the last
of them, the recorder's own messages aside). The swarm id is the one the file's ``scenario``
metadata names (else ``default``).

:class:`Approach` holds, per truth sample, the smallest distance over all pairs of drones
and the pair: the figure now, the smallest so far, and the closest approach of the whole
recording. Times [s] count from the recording's first message.
"""

from __future__ import annotations

import bisect
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol import keys
from protocol.codec import decode_from_key
from protocol.errors import ProtocolError, SwarmError
from protocol.messages import Truth
from protocol.separation import min_pair_distance

__all__ = ["Approach", "RecordingError", "ReplayData", "load"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: the recorded topics the dashboard replays (the live bridge's subscriptions)
REPLAYED = re.compile(r"^/(agent/[A-Za-z0-9_-]{1,32}/(plan|state|telemetry)|"
                      r"mission/[A-Za-z0-9_-]{1,32}|alive/[A-Za-z0-9_-]{1,32}/[A-Za-z0-9_-]{1,32}|"
                      r"truth|status|report)$")
TRUTH_TOPIC = "/truth"


class RecordingError(SwarmError):
    """A file the dashboard cannot replay; the text names the file and why."""


@dataclass(frozen=True)
class Message:
    """One recorded sample: its log time [ns, recorder's wall clock], key and bytes (a
    sample as :class:`dashboard.bridge.StoreFeed` takes one)."""

    log_ns: int
    key_expr: str
    payload: bytes
    kind: str  # the topic's first part: agent, mission, alive, truth, status or report


class Approach:
    """The closest pair of drones at each truth sample (of two or more drones).

    :param t_s: sample times [s from the recording's start], ascending, shape (T,).
    :param d_m: smallest distance over all pairs at each sample [m], shape (T,).
    :param pairs: the pair of each sample (ids, sorted).
    """

    def __init__(self, t_s: np.ndarray, d_m: np.ndarray, pairs: list[tuple[str, str]]) -> None:
        self.t_s = np.asarray(t_s, dtype=float)
        self.d_m = np.asarray(d_m, dtype=float)
        self.pairs = list(pairs)
        self._times = self.t_s.tolist()
        # index of the smallest distance among samples 0..k (the first of equal ones)
        best = np.zeros(len(self.d_m), dtype=int)
        for k in range(1, len(self.d_m)):
            best[k] = k if self.d_m[k] < self.d_m[best[k - 1]] else best[k - 1]
        self._best = best

    def _figure(self, k: int) -> dict[str, Any]:
        return {"distance_m": round(float(self.d_m[k]), 4), "pair": list(self.pairs[k]),
                "t_s": float(self.t_s[k])}

    def _last(self, t_s: float) -> int:
        """The index of the last sample at or before ``t_s``; -1: none."""
        return bisect.bisect_right(self._times, t_s + 1e-9) - 1

    def now(self, t_s: float) -> dict[str, Any] | None:
        """The newest sample's figure at ``t_s`` [s]: distance [m], pair, its time [s]."""
        k = self._last(t_s)
        return None if k < 0 else self._figure(k)

    def so_far(self, t_s: float) -> dict[str, Any] | None:
        """The smallest distance of the samples up to ``t_s``, its pair and time."""
        k = self._last(t_s)
        return None if k < 0 else self._figure(int(self._best[k]))

    def closest(self) -> dict[str, Any] | None:
        """The closest approach of the whole recording."""
        return None if not len(self.d_m) else self._figure(int(self._best[-1]))


def closest_pair(positions: np.ndarray, ids: tuple[str, ...]) -> tuple[float, tuple[str, str]]:
    """The smallest distance [m] between two rows of ``positions`` (n, 3), and their ids
    (sorted); ``inf`` and empty ids for fewer than two."""
    dist, i, j = min_pair_distance(positions)
    if i < 0:
        return dist, ("", "")
    a, b = sorted((ids[i], ids[j]))
    return dist, (a, b)


@dataclass
class ReplayData:
    """What :func:`load` takes from a file: the replayed messages by log time, the span
    [ns], the swarm id and the truth's closest approaches."""

    path: Path
    swarm: str
    start_ns: int
    end_ns: int
    messages: list[Message]
    approach: Approach
    invalid_truth: int = 0  # truth samples that did not decode (left out of the figures)

    def __post_init__(self) -> None:
        self.times = [m.log_ns for m in self.messages]
        by_key: dict[str, list[int]] = {}
        for i, m in enumerate(self.messages):
            by_key.setdefault(m.key_expr, []).append(i)
        self._by_key = by_key

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def newest_at(self, t_ns: int) -> list[int]:
        """The index of each key's newest message logged at or before ``t_ns``, in log
        order."""
        out = []
        for idx in self._by_key.values():
            k = bisect.bisect_right(idx, t_ns, key=lambda i: self.times[i]) - 1
            if k >= 0:
                out.append(idx[k])
        return sorted(out)


def _read(path: Path) -> tuple[str, list[Message], tuple[int, int]]:
    """The swarm id, the replayed messages (log order) and their span [ns]."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (no MCAP magic at its start)")
        f.seek(0)
        reader = make_reader(f)
        swarm = "default"
        for meta in reader.iter_metadata():
            if meta.name == "scenario" and keys.is_valid_id(meta.metadata.get("swarm", "")):
                swarm = meta.metadata["swarm"]
        prefix = keys.swarm_prefix(swarm)
        out: list[Message] = []
        for _schema, channel, msg in reader.iter_messages(log_time_order=True):
            if REPLAYED.match(channel.topic):
                out.append(Message(msg.log_time, prefix + channel.topic, bytes(msg.data),
                                   channel.topic.split("/")[1]))
    return swarm, out, (out[0].log_ns, out[-1].log_ns) if out else (0, 0)


def _approach(messages: list[Message], swarm: str,
              start_ns: int) -> tuple[Approach, int, int, str]:
    """The closest pairs of the truth samples among ``messages`` (those of two or more
    drones), how many decoded, how many did not, and why the first did not."""
    t, d, pairs, valid, invalid, why = [], [], [], 0, 0, ""
    for m in messages:
        if m.kind != "truth":
            continue
        try:
            truth = decode_from_key(m.key_expr, m.payload, Truth, swarm)
            assert isinstance(truth, Truth)
        except ProtocolError as exc:
            invalid += 1
            why = why or str(exc)
            continue
        valid += 1
        dist, pair = closest_pair(np.asarray(truth.positions_m), truth.ids)
        if np.isfinite(dist):
            t.append((m.log_ns - start_ns) / 1e9)
            d.append(dist)
            pairs.append(pair)
    return Approach(np.asarray(t), np.asarray(d), pairs), valid, invalid, why


def load(path: str | Path) -> ReplayData:
    """Read the recording at ``path``.

    :raises RecordingError: the file cannot be read, is not MCAP, is truncated or damaged,
        or holds no ground truth that decodes (its text names the file).
    """
    p = Path(path)
    try:
        swarm, messages, (start, end) = _read(p)
    except RecordingError:
        raise
    except OSError as exc:
        raise RecordingError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except Exception as exc:  # mcap's (and its decompressor's) errors for a damaged file
        raise RecordingError(f"{p}: a truncated or damaged MCAP file "
                             f"({type(exc).__name__}: {exc})") from None
    approach, valid, invalid, why = _approach(messages, swarm, start)
    if not valid:
        raise RecordingError(
            f"{p}: no ground truth on {TRUTH_TOPIC} (a recording of swarm up with its sim): "
            "nothing to replay"
            + (f"; {invalid} truth samples did not decode: {why}" if invalid else ""))
    return ReplayData(p, swarm, start, end, messages, approach, invalid)
