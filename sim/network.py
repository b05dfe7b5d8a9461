"""The fast simulator's network: seeded per-link delivery between the agents, and each
agent's in-memory :class:`agent.transport.Transport` on it.

Every agent's plans go through :class:`SimNetwork` (delay, uniform jitter, independent loss,
hence reordering; seeded) to every other agent's :class:`SimTransport`, which hands them to
its agent's neighbour table when the agent polls, as the Zenoh transport does. On a network
without loss or jitter every agent hears a plan at the same instant: it is then kept once,
in columns, on the network's :class:`PlanBoard`, and each transport hands its agent the
rows that arrived since it last polled as one batch (what a router's plan batch gives the
Zenoh transport), so a swarm's N plans a period cost N rows, not N (N - 1) messages. The
coordinator's side is reliable: every agent has its mission and the ``start`` command from
the beginning, and hears the coordinator's control once a second (its rate while flying).
"""

from __future__ import annotations

import heapq
import math
import sys
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np

from agent.neighbours import NeighbourPlan, start_obstacle
from agent.planner import PlannerConfig
from agent.transport import NeighbourSink, neighbour_plan_from_wire
from protocol.messages import Command, Mission, Plan, Telemetry
from protocol.scenario import AgentSpec, NetworkSpec

__all__ = ["CONTROL_PERIOD_S", "PlanBoard", "SimNetwork", "SimTransport", "mission_for"]

CONTROL_PERIOD_S = 1.0  # the coordinator's control is heard this often [s]
COLUMNS_FROM = 16  # plans handed over at once from which one batch in columns costs less

M = TypeVar("M")


class PlanBoard:
    """The plans every agent hears at the same instant, each kept once, in columns, in
    delivery order: agent ``r`` reads the rows delivered since it last read, without its own
    (:meth:`offer`); rows every agent has read are dropped once there are ``drop_from`` of
    them and they are most."""

    def __init__(self, n: int, drop_from: int = 1024) -> None:
        self.drop_from = drop_from
        self.plans: list[NeighbourPlan] = []
        self.senders: list[str] = []
        self.status: list[str] = []
        self._cursor = [0] * n  # per agent: the first row it has not read
        self._own: list[list[int]] = [[] for _ in range(n)]  # per agent: the rows it posted
        # since it last read (its own plans, left out of what it reads)
        self._seq = np.zeros(64, dtype=np.int64)
        self._t0 = np.zeros(64)
        self._v_max = np.zeros(64)
        self._ctrl = np.zeros((64, 0, 3))
        self._changes: list[int] = []  # rows whose spline layout is not the row before's

    def __len__(self) -> int:
        return len(self.plans)

    def post(self, sender: int, plan: NeighbourPlan) -> None:
        """Agent ``sender``'s ``plan`` was delivered to every other agent."""
        k = len(self.plans)
        if k and _layout(plan) != _layout(self.plans[-1]):
            self._changes.append(k)
        if plan.ctrl.shape != self._ctrl.shape[1:]:  # the rows before go plan by plan
            self._ctrl = np.zeros((len(self._seq), *plan.ctrl.shape))
        if k == len(self._seq):
            self._seq, self._t0, self._v_max, self._ctrl = (
                _doubled(c) for c in (self._seq, self._t0, self._v_max, self._ctrl))
        self.plans.append(plan)
        self.senders.append(plan.sender)
        self.status.append(sys.intern(plan.status))  # compared by identity when read
        self._own[sender].append(k)  # after its cursor: it has not read past its own yet
        self._seq[k], self._t0[k] = plan.seq, plan.t0
        self._v_max[k] = plan.v_max_mps
        self._ctrl[k] = plan.ctrl

    def offer(self, sink: NeighbourSink, receiver: int) -> int:
        """Hand agent ``receiver``'s ``sink`` the rows it has not read that are not its own:
        as one batch (:meth:`agent.neighbours.NeighbourTable.offer_columns`, on views of the
        columns, or on copies of the rows between its own), or plan by plan, in order, when
        they are fewer than :data:`COLUMNS_FROM` or their layouts differ. Returns how
        many."""
        since, end = self._cursor[receiver], len(self.plans)
        self._cursor[receiver] = end
        own, self._own[receiver] = self._own[receiver], []  # every row of it since: < end
        got = end - since - len(own)
        if 0 < got < COLUMNS_FROM:
            rows = self.plans[since:end]
            if own:
                mine = set(own)
                rows = [p for k, p in enumerate(rows, since) if k not in mine]
            sink.offer_many(rows)
        elif got:
            runs = [(a, b) for a, b in zip([since] + [k + 1 for k in own], own + [end],
                                           strict=True) if b > a]
            if any(since < k < end for k in self._changes):
                sink.offer_many([p for a, b in runs for p in self.plans[a:b]])
            else:
                first = self.plans[runs[0][0]]
                sink.offer_columns(*self._rows(runs), first.degree, first.horizon_s)
        self._drop_read()
        return got

    def _rows(self, runs: list[tuple[int, int]]) -> tuple[
            list[str], np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """The rows of ``runs`` ([a, b) ranges) as columns: senders, seq, t0, ctrl, v_max,
        status (views for one run)."""
        if len(runs) == 1:
            a, b = runs[0]
            return (self.senders[a:b], self._seq[a:b], self._t0[a:b], self._ctrl[a:b],
                    self._v_max[a:b], self.status[a:b])
        senders: list[str] = []
        status: list[str] = []
        for a, b in runs:
            senders += self.senders[a:b]
            status += self.status[a:b]
        seq, t0, ctrl, v_max = (np.concatenate([c[a:b] for a, b in runs])
                                for c in (self._seq, self._t0, self._ctrl, self._v_max))
        return senders, seq, t0, ctrl, v_max, status

    def _drop_read(self) -> None:
        """Drop the rows every agent has read, once they are many (the cursors and the
        rows after move back by as many)."""
        if len(self.plans) < self.drop_from:  # too few rows for any reader to be past them
            return
        k = min(self._cursor)
        if k < self.drop_from or 2 * k < len(self.plans):
            return
        del self.plans[:k], self.senders[:k], self.status[:k]
        left = len(self.plans)
        for c in (self._seq, self._t0, self._v_max, self._ctrl):
            c[:left] = c[k:k + left]
        self._cursor = [c - k for c in self._cursor]
        self._own = [[r - k for r in rows] for rows in self._own]
        self._changes = [c - k for c in self._changes if c > k]


def _doubled(column: np.ndarray) -> np.ndarray:
    out = np.zeros((2 * len(column), *column.shape[1:]), dtype=column.dtype)
    out[: len(column)] = column
    return out


def _layout(plan: NeighbourPlan) -> tuple[int, int, float]:
    return plan.degree, len(plan.ctrl), plan.horizon_s


class SimNetwork(Generic[M]):
    """Per-link message delivery with delay, uniform jitter and independent loss. Times [s]
    on the simulator's virtual clock; receivers are agent indices. Without loss or jitter a
    message to every agent but its sender (:meth:`broadcast`) is one entry, delivered onto
    :attr:`board`."""

    def __init__(self, spec: NetworkSpec, n: int = 0) -> None:
        self.spec = spec
        self._rng = np.random.default_rng(spec.seed)
        self._queue: list[tuple[float, int, int, M]] = []
        self._n = 0
        self.sent = 0
        self.lost = 0
        self.n = n  # agents (indices 0 .. n - 1)
        self.board = PlanBoard(n)
        self._starts: tuple[float, list[NeighbourPlan]] | None = None
        # every receiver gets a message at the same instant (and the RNG draws nothing)
        self.simultaneous = spec.loss <= 0 and spec.jitter_s <= 0

    def send(self, now: float, receivers: list[int], msg: M) -> None:
        """Send ``msg`` at ``now`` to each of ``receivers`` (one loss and delay draw each)."""
        s = self.spec
        for r in receivers:
            self.sent += 1
            if s.loss > 0 and self._rng.random() < s.loss:
                self.lost += 1
                continue
            delay = s.delay_s + (self._rng.uniform(0.0, s.jitter_s) if s.jitter_s > 0 else 0.0)
            self._n += 1
            heapq.heappush(self._queue, (now + delay, self._n, r, msg))

    def start_obstacles(self, ids: list[str], starts: np.ndarray, now: float,
                        layout: PlannerConfig) -> list[NeighbourPlan]:
        """Every agent's live start obstacle at ``now`` [s]
        (:func:`agent.neighbours.start_obstacle`, at ``starts`` (n, 3) [m]), made once per
        instant for all the transports."""
        if self._starts is None or self._starts[0] != now:
            self._starts = (now, [start_obstacle(aid, start, now, alive=True, layout=layout)
                                  for aid, start in zip(ids, starts, strict=True)])
        return self._starts[1]

    def broadcast(self, now: float, sender: int, msg: M) -> None:
        """Send ``msg`` at ``now`` to every agent but ``sender``: as :meth:`send` to each,
        or, on a :attr:`simultaneous` network, as one entry that goes onto :attr:`board`
        when it is due."""
        if not self.simultaneous:
            self.send(now, [r for r in range(self.n) if r != sender], msg)
            return
        self.sent += self.n - 1
        self._n += 1
        heapq.heappush(self._queue, (now + self.spec.delay_s, self._n, -1 - sender, msg))

    def due(self, now: float) -> bool:
        """True if a message is due by ``now``."""
        return bool(self._queue) and self._queue[0][0] <= now + 1e-12

    def deliver(self, now: float) -> list[tuple[int, M]]:
        """Messages due by ``now`` (receiver index, message), in delivery order; those
        broadcast go onto :attr:`board` instead."""
        out = []
        while self._queue and self._queue[0][0] <= now + 1e-12:
            _, _, r, msg = heapq.heappop(self._queue)
            if r < 0:
                self.board.post(-1 - r, msg)  # type: ignore[arg-type]
            else:
                out.append((r, msg))
        return out


def mission_for(agent: AgentSpec, planner: PlannerConfig) -> Mission:
    """The mission the coordinator gives ``agent``: its goal and start [m, world frame], and
    the separation and flight volume its agent plans with (``planner``'s)."""
    return Mission(sender="coordinator", seq=0, stamp_ns=0, goal_m=np.array(agent.goal),
                   start_m=np.array(agent.start), r_min_m=planner.r_min,
                   bounds_min_m=np.array(planner.bounds_min),
                   bounds_max_m=np.array(planner.bounds_max))


class SimTransport:
    """Agent ``index``'s :class:`agent.transport.Transport` on a :class:`SimNetwork` shared by
    the agents ``ids`` (starting at ``starts`` [m], shape (n, 3)), on the virtual ``clock``.

    :meth:`start` offers every other drone's start as a live start obstacle
    (:func:`agent.neighbours.start_obstacle` with ``layout``, as the Zenoh transport does
    from the other drones' missions); :meth:`receive` takes the plans the network delivers
    and :meth:`poll` hands them to the agent's table, in arrival order."""

    def __init__(self, index: int, ids: list[str], starts: np.ndarray,
                 network: SimNetwork[NeighbourPlan], clock: Callable[[], float],
                 mission: Mission, layout: PlannerConfig) -> None:
        self.index = index
        self.agent_id = ids[index]
        self._ids, self._starts, self._layout = ids, starts, layout
        self._others = [j for j in range(len(ids)) if j != index]
        self.network = network
        self.clock = clock
        self.mission = mission
        self.telemetry: Telemetry | None = None  # the last telemetry published
        self._sink: NeighbourSink | None = None
        self._inbox: list[NeighbourPlan] = []
        self._plan_heard = -math.inf  # when the last neighbour plan was taken [s]

    def start(self, sink: NeighbourSink) -> None:
        if self._sink is not None:
            return
        self._sink = sink
        obstacles = self.network.start_obstacles(self._ids, self._starts, self.clock(),
                                                 self._layout)
        sink.offer_many([obstacles[j] for j in self._others])

    def receive(self, plan: NeighbourPlan) -> None:
        """A neighbour's plan arrived (taken at the next :meth:`poll`)."""
        self._inbox.append(plan)

    def poll(self) -> int:
        if self._sink is None:
            return 0
        got = self.network.board.offer(self._sink, self.index)
        inbox = self._inbox
        if inbox:
            self._inbox = []
            self._sink.offer_many(inbox)
            got += len(inbox)
        if got:
            self._plan_heard = self.clock()
        return got

    def publish_plan(self, plan: Plan) -> None:
        self.network.broadcast(self.clock(), self.index, neighbour_plan_from_wire(plan))

    def publish_telemetry(self, telemetry: Telemetry) -> None:
        self.telemetry = telemetry

    def latest_mission(self) -> Mission | None:
        return self.mission

    def latest_command(self) -> Command | None:
        return Command.START

    def invalid_dropped(self) -> int:
        return 0

    def last_heard(self) -> float | None:
        control = math.floor(self.clock() / CONTROL_PERIOD_S) * CONTROL_PERIOD_S
        return max(self._plan_heard, control)

    def close(self) -> None:
        self._inbox = []
