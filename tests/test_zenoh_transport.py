"""The agent's Zenoh transport: liveliness and start obstacles across its two threads."""

import threading
import time
from types import SimpleNamespace

import numpy as np
import zenoh

from agent.neighbours import NeighbourTable
from agent.zenoh_transport import ZenohTransport
from protocol import keys
from protocol.session import ZenohConfig, open_session

SAMPLES = np.arange(16) * 0.2


class _SlowTable(NeighbourTable):
    """A table whose start-obstacle offers wait until ``release`` is set: the control
    thread paused between choosing "alive" and offering, where a death can slip in."""

    def __init__(self) -> None:
        super().__init__("me")
        self.release = threading.Event()
        self.entered = threading.Event()

    def offer(self, plan):  # type: ignore[override]
        if plan.seq < 0:
            self.entered.set()
            self.release.wait(5.0)
        return super().offer(plan)


def test_a_death_during_a_start_offer_leaves_a_dead_obstacle_not_a_live_one():
    """Thread A (the control loop) polls a0's mission while a0 is alive and offers its
    start as a live, growing obstacle; thread B (zenoh) delivers a0's death meanwhile.
    The death must win (the table remembers a loss that came before anything of its
    agent): a0 ends up a fixed (non-cooperative) obstacle, never a live one."""
    with open_session(ZenohConfig(mode="peer")) as session:
        tr = ZenohTransport(session, "sw", "me")
        table = _SlowTable()
        tr._sink = table
        alive_key = keys.alive_key("sw", keys.Role.AGENT, "a0")
        tr._on_alive(SimpleNamespace(key_expr=alive_key, kind=zenoh.SampleKind.PUT))
        assert "a0" in tr.peers
        tr._starts["a0"] = np.array([1.0, 0.0, 1.0])
        offering = threading.Thread(target=tr._offer_start, args=("a0",))
        offering.start()
        assert table.entered.wait(5.0)
        dying = threading.Thread(target=tr._on_alive, args=(SimpleNamespace(
            key_expr=alive_key, kind=zenoh.SampleKind.DELETE),))
        dying.start()
        time.sleep(0.1)  # the death lands first; the offer in flight comes after it
        table.release.set()
        offering.join(5.0)
        dying.join(5.0)
        assert not offering.is_alive() and not dying.is_alive()
        assert "a0" not in tr.peers
        (pred,) = table.predictions(time.time() + 10.0, SAMPLES)
        assert pred.id == "a0" and not pred.cooperative
        assert np.allclose(pred.positions, [1.0, 0.0, 1.0])
