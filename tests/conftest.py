"""Shared test fixtures.

* ``no_can_leaks`` (autouse): every python-can bus a test opens is shut down, no
  notifier / walker_qp helper thread outlives the test, and no child process either
  (the simulated walker's own process, issue #13).
* ``QueueBus``: a queue-backed fake python-can bus whose two ends can drop
  frames in transit, refuse to send (bus-off), fail on receive and report any
  interface state -- the faults a ``virtual`` bus cannot show.
"""

from __future__ import annotations

import collections
import copy
import os
import queue
import threading
import time
import weakref
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest


def _helper_threads() -> dict[int, threading.Thread]:
    return {t.ident or 0: t for t in threading.enumerate()
            if t.name.startswith("Notifier for bus") or t.name.startswith("walker_qp")}


def _live_children() -> dict[int, str]:
    """This process's child processes that are not yet reaped zombies: pid -> command line."""
    out: dict[int, str] = {}
    try:
        tasks = os.listdir(f"/proc/{os.getpid()}/task")
    except OSError:  # not Linux: nothing to check
        return out
    for tid in tasks:
        try:
            with open(f"/proc/{os.getpid()}/task/{tid}/children") as f:
                pids = [int(p) for p in f.read().split()]
        except OSError:
            continue
        for pid in pids:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    state = f.read().rsplit(")", 1)[1].split()[0]
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    cmd = f.read().replace(b"\0", b" ").decode(errors="replace")[:200]
            except (OSError, IndexError):
                continue
            if state != "Z":
                out[pid] = cmd
    return out


@pytest.fixture(autouse=True)
def no_can_leaks(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Fail a test that leaves a python-can bus open or a bus thread running."""
    created: weakref.WeakSet[can.BusABC] = weakref.WeakSet()
    original = can.BusABC.__init__

    def tracking_init(self: can.BusABC, *args: Any, **kwargs: Any) -> None:
        created.add(self)
        original(self, *args, **kwargs)

    monkeypatch.setattr(can.BusABC, "__init__", tracking_init)
    before = set(_helper_threads())
    children_before = set(_live_children())
    yield
    still_open = [b for b in list(created) if not getattr(b, "_is_shutdown", True)]
    for b in list(still_open):
        try:
            b.shutdown()
        except AttributeError:
            # its constructor raised after BusABC.__init__ (e.g. udp_multicast on a bad address): the
            # object was never handed to our code, so it cannot be our leak (python-can's shutdown
            # then trips on the attributes the constructor never set)
            still_open.remove(b)
    deadline = time.monotonic() + 2.0
    leaked = {}
    while time.monotonic() < deadline:
        leaked = {i: t for i, t in _helper_threads().items() if i not in before and t.is_alive()}
        if not leaked:
            break
        next(iter(leaked.values())).join(0.05)
    children: dict[int, str] = {}
    while True:
        children = {p: c for p, c in _live_children().items() if p not in children_before}
        if not children or time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    assert not still_open, f"python-can bus(es) left open: {[b.channel_info for b in still_open]}"
    assert not leaked, f"threads left running: {[t.name for t in leaked.values()]}"
    assert not children, f"child process(es) left running: {children}"


class QueueBus(can.BusABC):
    """Queue-backed fake bus; :meth:`pair` gives two connected ends.

    Attributes
    ----------
    drop
        Predicate: a frame it accepts is lost in transit (still counted as sent here).
    fail_send
        Exception raised by :meth:`send` (bus-off: ``can.CanOperationError``).
    fail_recv
        Exception raised by the next receive calls (device unplugged).
    bus_state
        What :attr:`state` reports.
    """

    def __init__(self, channel: str = "fake", **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_id = channel
        self.channel_info = f"QueueBus {channel}"
        self.rx: queue.Queue[can.Message] = queue.Queue()
        self.peers: list[QueueBus] = []
        self.sent: collections.deque[can.Message] = collections.deque(maxlen=100_000)
        self.drop: Callable[[can.Message], bool] | None = None
        self.fail_send: Exception | None = None
        self.fail_recv: Exception | None = None
        self.bus_state = can.BusState.ACTIVE

    @classmethod
    def pair(cls, channel: str = "fake") -> tuple[QueueBus, QueueBus]:
        a, b = cls(channel), cls(channel)
        a.peers.append(b)
        b.peers.append(a)
        return a, b

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail_send is not None:
            raise self.fail_send
        m = copy.copy(msg)
        m.timestamp, m.channel, m.is_rx = time.time(), self.channel_id, True
        self.sent.append(m)
        if self.drop is not None and self.drop(m):
            return
        for p in self.peers:
            p.rx.put(m)

    def inject(self, msg: can.Message) -> None:
        """Deliver ``msg`` to this end as if another node had sent it."""
        self.rx.put(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.fail_recv is not None:
            raise self.fail_recv
        try:
            return self.rx.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    @property
    def state(self) -> can.BusState:
        return self.bus_state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.bus_state = new_state


@pytest.fixture
def queue_bus_pair() -> Iterator[tuple[QueueBus, QueueBus]]:
    a, b = QueueBus.pair()
    yield a, b
    a.shutdown()
    b.shutdown()
