"""What arrived on the bus and whether to believe it: latest-value buffers, E2E checks, masquerade evidence.

Pure logic over decoded values and payload bytes (no python-can, no cantools):
:class:`hw.adapter.Receiver` decodes each frame with the DBC and hands it here,
so the checks can be driven with bytes in tests and fuzzed.

Per received message stream a :class:`Latest` buffer keeps the last accepted
values stamped on arrival, and the evidence the supervision
(:mod:`hw.watchdog`) turns into faults:

* **E2E** (:mod:`hw.e2e`): wrong CRC, repeated or out-of-order counter -> the
  frame is dropped and counted (``invalid``).
* **A second sender of a received identifier** (masquerade), two independent
  signs:

  - a SYNC-driven PDO is sent once per SYNC (every n-th for transmission type
    n) by its one producer, so the frames of a stream can never outnumber the
    SYNCs sent: each SYNC credits ``1/n`` frame (capped at
    :data:`SYNC_CREDIT_CAP`, what a genuine producer may still owe after lost
    or held-back frames), each frame takes one; more than
    :data:`SYNC_CREDIT_SLACK` frames beyond the credit is a second sender.
    Works without E2E (a stock device).
  - with E2E, a counter that repeats with *different* content: a frozen sender
    repeats the same bytes, a forger copying the counter (+1) makes the
    genuine frame arrive as a repeat of the forged one with other values.

* **Frames under the controller's own transmit identifiers**: the bus never
  returns a node's own frames (receive_own_messages off; on udp_multicast the
  echo is removed by content, :meth:`Inbox.is_echo`), so any such frame comes
  from another sender.
* **Fail-safe streams** (the operator e-stop): a frame that fails its check
  but says "pressed", or cannot be read at all, is counted as ``unsafe``: the
  watchdog treats it as pressed.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from hw.e2e import E2EReceiver

if TYPE_CHECKING:  # the adapter subclasses Inbox; only its types are needed here
    from hw.adapter import Codec, _Spec

logger = logging.getLogger("walker_qp.hw")

#: Frames a genuine SYNC-driven producer may still owe (lost, late or held-back frames released in a burst),
#: at least; :func:`sync_credit_cap` raises it to the SYNCs of the staleness window at fast rates.
SYNC_CREDIT_CAP = 25.0
#: Frames beyond the SYNC credit before a second sender is declared (a frame of the previous SYNC arriving late).
SYNC_CREDIT_SLACK = 2.0
#: Own frames remembered for echo removal (udp_multicast delivers a sender's own datagrams back to it).
ECHO_MEMORY = 4096


@dataclass
class Latest:
    """Latest-value buffer of one received message stream, and the evidence against it."""

    values: dict[str, float] | None = None
    stamp: float = -math.inf
    seq: int = 0
    e2e: E2EReceiver | None = None
    invalid: int = 0
    allow_truncated: bool = False
    raw: bytes = b""
    per_sync: float = 0.0
    credit: float = 0.0
    second_sender: int = 0
    second_detail: str = ""
    unsafe: int = 0
    unsafe_detail: str = ""
    bootups: int = 0


def sync_credit_cap(stale_after_s: float, dt_s: float) -> float:
    """Frames a genuine SYNC-driven producer may owe: the SYNCs of the staleness window, at least :data:`SYNC_CREDIT_CAP`.

    A producer whose frames stay away longer than ``stale_after_s`` [s] is a ``stale`` stop
    anyway; within that window it may answer every SYNC it owes in one burst when it
    catches up.  At 1 kHz a 27 ms stall of the simulated node's process was taken for a
    second sender with the fixed cap of 25 (issue #13 note).

    Parameters
    ----------
    stale_after_s
        Age beyond which a measurement is stale (``control.stale_after_s``) [s].
    dt_s
        Control period: one SYNC each [s].
    """
    return max(SYNC_CREDIT_CAP, float(math.ceil(stale_after_s / dt_s - 1e-9)) + 1.0)


class Inbox:
    """Receive buffers of one node (the controller or the simulated walker).

    Parameters
    ----------
    codec
        The DBC.
    accept
        Message names this side listens to (others are counted as ``unknown``).
    clock
        Arrival stamp source (monotonic seconds, or the backend's cycle clock).
    max_delta
        E2E ``MaxDeltaCounter``.
    check_e2e
        Names whose E2E protection is checked (default: every protected one);
        the others are accepted without their E2E bytes (a stock device).
    handlers
        ``name -> callback(values, stamp)`` run after a frame is accepted.
    fail_safe
        ``name -> signal``: a frame of ``name`` that fails its check while its
        ``signal`` is set (or that cannot be decoded) is counted ``unsafe``.
    own_ids
        Identifiers this side transmits: received, they come from another sender.
    credit_cap
        Frames a SYNC-driven producer may owe (:func:`sync_credit_cap`).
    """

    def __init__(
        self,
        codec: Codec,
        accept: Iterable[str],
        clock: Callable[[], float],
        max_delta: int = 3,
        check_e2e: Iterable[str] | None = None,
        handlers: dict[str, Callable[[dict[str, float], float], None]] | None = None,
        fail_safe: dict[str, str] | None = None,
        own_ids: Iterable[int] = (),
        credit_cap: float = SYNC_CREDIT_CAP,
    ) -> None:
        self.codec = codec
        self.credit_cap = credit_cap
        self.clock = clock
        self.handlers = handlers or {}
        self.fail_safe = dict(fail_safe or {})
        names = list(accept)
        checked = set(names if check_e2e is None else check_e2e)
        self.latest: dict[str, Latest] = {}
        self._by_id: dict[int, tuple[_Spec, Latest]] = {}
        for name in names:
            spec = codec.specs[name]
            e2e = E2EReceiver(spec.data_id, spec.crc_index, max_delta) if spec.e2e and name in checked else None
            buf = Latest(
                e2e=e2e,
                allow_truncated=spec.e2e and e2e is None,
                per_sync=1.0 / spec.sync_divisor if spec.sync_divisor > 0 else 0.0,
            )
            self.latest[name] = buf
            self._by_id[spec.frame_id] = (spec, buf)
        self._synced = [b for b in self.latest.values() if b.per_sync > 0.0]
        self.own_ids = frozenset(own_ids) - set(self._by_id)
        self.received = 0
        self.invalid = 0
        self.unknown = 0
        self.echoes = 0
        self.foreign_own = 0
        self.foreign_own_ids: set[int] = set()
        self.error_frames = 0
        self.error_classes = 0
        self.bus_off = False
        self.exceptions: list[str] = []
        self.exception_count = 0
        self.handler_errors = 0
        self.echo_filter = False
        self._echo: Counter[tuple[int, bytes]] = Counter()
        self._pending: set[int] = set()
        self._withdrawn: set[int] = set()  # expected, but their sender said they are not coming (withdraw)
        self._event = threading.Event()
        self._lock = threading.Lock()

    # -- frames in (called by the listener after decoding) -------------------------------------
    def stream(self, frame_id: int) -> tuple[_Spec, Latest] | None:
        """The accepted stream of ``frame_id`` (None: not one this side listens to)."""
        return self._by_id.get(frame_id)

    def _heard(self, frame_id: int) -> None:
        """A frame of ``frame_id`` was processed: :meth:`wait` no longer waits for it."""
        if self._pending:
            with self._lock:
                self._pending.discard(frame_id)
                if not self._pending:
                    self._event.set()

    def foreign(self, frame_id: int) -> None:
        """A frame under one of our own identifiers arrived: another sender (masquerade)."""
        self.foreign_own += 1
        self.foreign_own_ids.add(frame_id)

    def accept(self, spec: _Spec, buf: Latest, values: dict[str, float], data: bytes, stamp: float) -> bool:
        """Check one decoded frame (E2E, second sender) and store it; False when it is dropped."""
        self._spend(spec, buf)
        if buf.e2e is not None:
            status = buf.e2e.check(data, int(values.get("E2E_Counter", -1)))
            if not E2EReceiver.accepted(status):
                if status == "repeated" and data != buf.raw:
                    buf.second_sender += 1
                    buf.second_detail = (
                        f"{spec.name} (0x{spec.frame_id:03X}): E2E counter "
                        f"{int(values.get('E2E_Counter', -1))} repeated with other content"
                    )
                signal = self.fail_safe.get(spec.name)
                if signal is not None and values.get(signal):
                    self._unsafe(
                        buf,
                        f"{spec.name} (0x{spec.frame_id:03X}) failed its E2E check ({status}) "
                        f"and says {signal} = {int(values[signal])}",
                    )
                self._invalid(buf)
                self._heard(spec.frame_id)  # it came, and failed: nothing better will come this cycle
                return False
        buf.values, buf.stamp, buf.raw = values, stamp, data
        buf.seq += 1
        if values.get("NMTState", -1) == 0:  # CiA 301 boot-up message: the node (re)started
            buf.bootups += 1
        self._heard(spec.frame_id)
        handler = self.handlers.get(spec.name)
        if handler is not None:
            try:
                handler(values, stamp)
            except Exception as e:  # a node bug must not kill the notifier thread
                self.handler_errors += 1
                logger.exception("handler for %s failed: %s", spec.name, e)
        return True

    def reject(self, spec: _Spec, buf: Latest, data: bytes) -> None:
        """A frame that does not match its DBC layout (length): dropped and counted."""
        self._spend(spec, buf)
        if spec.name in self.fail_safe:
            self._unsafe(buf, f"{spec.name} (0x{spec.frame_id:03X}) cannot be read ({len(data)} bytes)")
        self._invalid(buf)
        self._heard(spec.frame_id)

    def _invalid(self, buf: Latest) -> None:
        buf.invalid += 1
        self.invalid += 1

    @staticmethod
    def _unsafe(buf: Latest, detail: str) -> None:
        buf.unsafe += 1
        buf.unsafe_detail = detail

    def _spend(self, spec: _Spec, buf: Latest) -> None:
        """One frame of a SYNC-driven stream: more than the SYNCs allow is a second sender."""
        if buf.per_sync <= 0.0:
            return
        with self._lock:
            buf.credit -= 1.0
            if buf.credit < -SYNC_CREDIT_SLACK:
                buf.credit = 0.0
                buf.second_sender += 1
                buf.second_detail = (
                    f"{spec.name} (0x{spec.frame_id:03X}): more frames than SYNCs (a synchronous PDO has one producer)"
                )

    # -- the controller's side of the exchange ---------------------------------------------------
    def on_sync(self) -> None:
        """A SYNC is about to go out: each SYNC-driven stream may send its next frame."""
        with self._lock:
            for b in self._synced:
                b.credit = min(self.credit_cap, b.credit + b.per_sync)

    def rebase(self) -> None:
        """Forget the credit start-up accumulated (SYNCs to nodes that were not yet operational)."""
        with self._lock:
            for b in self._synced:
                b.credit = min(b.credit, 1.0)

    def note_sent(self, frame_id: int, data: bytes) -> None:
        """Remember an own frame so its echo (udp_multicast) is not taken for another sender."""
        if self.echo_filter:
            with self._lock:
                if len(self._echo) > ECHO_MEMORY:
                    self._echo.clear()
                self._echo[(frame_id, data)] += 1

    def is_echo(self, frame_id: int, data: bytes) -> bool:
        if not self.echo_filter:
            return False
        key = (frame_id, data)
        with self._lock:
            n = self._echo.get(key, 0)
            if n <= 0:
                return False
            if n == 1:
                del self._echo[key]
            else:
                self._echo[key] = n - 1
        self.echoes += 1
        return True

    def expect(self, names: Iterable[str]) -> None:
        """Arm :meth:`wait` for one frame of each of ``names`` (call before sending the SYNC)."""
        with self._lock:
            self._pending = {self.codec.specs[n].frame_id for n in names}
            self._withdrawn = set()
            self._event.clear()

    def withdraw(self, names: Iterable[str]) -> None:
        """Stop waiting for ``names`` (their sender said they are not coming this cycle); they stay missing."""
        with self._lock:
            ids = {self.codec.specs[n].frame_id for n in names} & self._pending
            self._withdrawn |= ids
            self._pending -= ids
            if not self._pending:
                self._event.set()

    def complete(self) -> bool:
        """Every frame :meth:`expect` armed for has arrived (or was withdrawn)."""
        return not self._pending

    def wait(self, timeout_s: float) -> set[str]:
        """Wait until every expected frame has arrived or ``timeout_s`` passed; the names still missing."""
        self._event.wait(timeout_s)
        with self._lock:
            missing, self._pending = self._pending | self._withdrawn, set()
            self._withdrawn = set()
        return {self.codec.by_id[i].name for i in missing}

    def clear(self) -> None:
        """Forget every value and counter state (a new start)."""
        for buf in self.latest.values():
            buf.values, buf.stamp, buf.raw, buf.credit = None, -math.inf, b"", 0.0
            if buf.e2e is not None:
                buf.e2e.reset()

    @property
    def lost(self) -> int:
        """Frames the E2E counters say were lost on the way."""
        return sum(b.e2e.lost for b in self.latest.values() if b.e2e is not None)

    def evidence(self) -> dict[str, Any]:
        """Masquerade and fail-safe counts for the report."""
        return {
            "foreign_own_frames": self.foreign_own,
            "second_sender_frames": sum(b.second_sender for b in self.latest.values()),
            "unsafe_frames": sum(b.unsafe for b in self.latest.values()),
            "echoes_removed": self.echoes,
        }
