"""Watchdogs over what the receiver saw: ages, heartbeats, drive states, e-stop, bus health.

Evaluated once per cycle by :class:`hw.backend.CanBackend` on the latest-value
buffers of :class:`hw.adapter.Receiver`; pure logic, no bus access, so the tests
drive it directly.  What each check reports (the names are
:data:`walker_qp.controller.FAULT_BITS`; all but ``frame_invalid`` and
``deadline`` make the controller bring the walker to rest):

==================  ===========================================================  ========
fault               condition                                                    latched
==================  ===========================================================  ========
``stale``           a drive's or the F/T sensor's frame is older than              yes
                    ``control.stale_after_s`` (the controller raises it from
                    :attr:`Measurement.age_s`; the watchdog keeps it raised),
                    or the F/T sensor's heartbeat is missing
``drive_silent``    no heartbeat from a drive for ``can.heartbeat_timeout_s``      yes
``drive_fault``     a drive left CiA 402 'operation enabled', reported a fault,    yes
                    sent an EMCY with an error code, or a heartbeat that is not
                    'operational' (it rebooted or was stopped)
``estop``           the operator's e-stop button frame says pressed                yes
``bus_error``       error frames (bus-off, error passive, protocol errors), an     yes
                    interface state other than active, a failed send, or an
                    exception in the receive thread
``frame_invalid``   a frame failed its E2E check (CRC, repeated or out-of-order    no
                    counter) or did not match its DBC layout since the
                    last cycle
``masquerade``      a frame under one of the controller's own identifiers from     yes
                    another sender, or a second sender of a received stream
                    (:mod:`hw.inbox`: more frames than SYNCs, an E2E counter
                    repeated with other content)
``estop_silent``    the supervised e-stop node's heartbeat is missing or not       yes
                    'operational', or an e-stop frame failed its check while
                    saying pressed (fail safe)
==================  ===========================================================  ========

``masquerade`` and ``estop_silent`` have their own stop faults and fault bits
(:data:`walker_qp.controller.STOP_FAULTS`, ``FAULT_BITS`` bits 10 and 11, the DBC's
``FaultBits``); they used to be carried by ``bus_error`` and ``estop``.

Latched faults stay active until the backend is reset (``can.latch_faults``), so
one glitch brings the walker to rest and keeps it there until the operator
restarts; with latching off each fault is reported while its condition holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hw.adapter import Codec, Receiver
from hw.cia import NMT_BOOTUP, NMT_NAMES, NMT_OPERATIONAL, cia402_state
from walker_qp.config import WalkerConfig


@dataclass
class Verdict:
    """One cycle's watchdog result."""

    faults: list[str]
    age_s: float
    oldest: str = ""
    details: dict[str, str] = field(default_factory=dict)


class Watchdog:
    """Per-cycle checks of the controller side's receive buffers.

    Parameters
    ----------
    codec
        The DBC (which frames are measurements, heartbeats, EMCYs).
    cfg
        ``control.stale_after_s``, ``can.heartbeat_timeout_s``, ``can.latch_faults``.
    """

    def __init__(self, codec: Codec, cfg: WalkerConfig, estop_supervised: bool = False) -> None:
        self.codec = codec
        self.max_age_s = cfg.control.stale_after_s
        self.heartbeat_timeout_s = cfg.can.heartbeat_timeout_s
        self.latch = cfg.can.latch_faults
        self.drives = [
            (d, codec.drive_msg(d, "TPDO1"), codec.drive_msg(d, "Heartbeat"), codec.drive_msg(d, "EMCY"))
            for d in codec.drives
        ]
        ft = codec.ft
        self.measurements = [m for _, m, _, _ in self.drives] + [
            codec.node_msg(ft, "TPDO1"),
            codec.node_msg(ft, "TPDO2"),
        ]
        self.ft_heartbeat = codec.node_msg(ft, "Heartbeat")
        self.estop = codec.node_msg(codec.estop, "EMCY") if codec.estop is not None else None
        self.estop_heartbeat = (
            codec.node_msg(codec.estop, "Heartbeat") if codec.estop is not None and estop_supervised else None
        )
        self.reset()

    def reset(self) -> None:
        self.latched: dict[str, str] = {}
        self.armed_at = math.nan
        self._seen: dict[str, int] = {}
        self._invalid = 0
        self._errors = 0
        self._exceptions = 0
        self._tx_errors = 0
        self._foreign = 0
        self._second: dict[str, int] = {}
        self._unsafe: dict[str, int] = {}

    def arm(self, now: float, receiver: Receiver, tx_errors: int = 0) -> None:
        """Start watching (after start-up: heartbeat timers run from here; drives must stay enabled)."""
        self.armed_at = now
        self._seen = {name: buf.seq for name, buf in receiver.latest.items()}
        self._invalid = receiver.invalid
        self._errors = receiver.error_frames
        self._exceptions = receiver.exception_count
        self._tx_errors = tx_errors
        self._foreign = receiver.foreign_own
        self._second = {name: buf.second_sender for name, buf in receiver.latest.items()}
        self._unsafe = {name: buf.unsafe for name, buf in receiver.latest.items()}
        receiver.rebase()

    @property
    def armed(self) -> bool:
        return not math.isnan(self.armed_at)

    def age(self, now: float, receiver: Receiver) -> tuple[float, str]:
        """Age of the oldest measurement frame and its name."""
        oldest, name = 0.0, ""
        for m in self.measurements:
            a = now - receiver.latest[m].stamp
            if not a <= oldest:  # also catches inf / nan (never received)
                oldest, name = a, m
        return oldest, name

    def evaluate(self, now: float, receiver: Receiver, bus_state: str = "active", tx_errors: int = 0) -> Verdict:
        """This cycle's faults, the measurement age and a sentence per fault."""
        active: dict[str, str] = {}
        age, oldest = self.age(now, receiver)
        armed = self.armed
        if armed:
            self._heartbeats(now, receiver, active)
            self._drives(receiver, active)
            self._estop(receiver, active)
            self._masquerade(receiver, active)
        self._bus(receiver, bus_state, tx_errors, active)
        stale_now = not age <= self.max_age_s
        if stale_now:
            active.setdefault("stale", f"{oldest} last arrived {age:.3f} s ago (limit {self.max_age_s:.3f} s)")
        invalid = receiver.invalid - self._invalid
        self._invalid = receiver.invalid
        if self.latch:
            for k, v in active.items():
                self.latched.setdefault(k, v)
            faults = dict(self.latched)
        else:
            faults = dict(active)
        details = dict(faults)
        if stale_now:
            faults.pop("stale", None)  # the controller raises it from age_s (no double count)
        out = list(faults)
        if invalid > 0:
            out.append("frame_invalid")
            details["frame_invalid"] = f"{invalid} frame(s) failed the E2E check or the DBC layout"
        return Verdict(out, age, oldest, details)

    # -- checks --------------------------------------------------------------------------
    def _heartbeats(self, now: float, receiver: Receiver, active: dict[str, str]) -> None:
        for drive, _, hb, _ in self.drives:
            self._heartbeat(now, receiver, hb, f"drive node {drive.node_id} ({drive.name})", "drive_silent", active)
        self._heartbeat(now, receiver, self.ft_heartbeat, f"F/T sensor node {self.codec.ft.node_id}", "stale", active)
        if self.estop_heartbeat is not None:
            self._heartbeat(
                now,
                receiver,
                self.estop_heartbeat,
                f"e-stop node {self.codec.estop.node_id}",  # type: ignore[union-attr]
                "estop_silent",
                active,
            )

    def _heartbeat(
        self, now: float, receiver: Receiver, name: str, who: str, fault: str, active: dict[str, str]
    ) -> None:
        buf = receiver.latest[name]
        last = max(buf.stamp, self.armed_at)
        if now - last > self.heartbeat_timeout_s:
            active.setdefault(
                fault, f"{who}: no heartbeat for {now - last:.3f} s (limit {self.heartbeat_timeout_s:.3f} s)"
            )
        elif buf.seq > self._seen.get(name, 0) and buf.values is not None:
            state = int(buf.values["NMTState"])
            if buf.bootups > 0 and state == NMT_BOOTUP:
                what = (
                    "rebooted (boot-up message): walker brought to rest; the node stays pre-operational and is "
                    "configured and started again at the next start"
                )
            else:
                what = f"heartbeat says NMT state {NMT_NAMES.get(state, hex(state))}"
            if state != NMT_OPERATIONAL:
                kind = {"drive_silent": "drive_fault", "estop_silent": "estop_silent"}.get(fault, "stale")
                active.setdefault(kind, f"{who}: {what}")

    def _drives(self, receiver: Receiver, active: dict[str, str]) -> None:
        for drive, tpdo, _, emcy in self.drives:
            buf = receiver.latest[tpdo]
            if buf.values is not None and buf.seq > self._seen.get(tpdo, 0):
                sw = int(buf.values["Statusword"])
                state = cia402_state(sw)
                if state != "operation_enabled":
                    active.setdefault(
                        "drive_fault",
                        f"drive node {drive.node_id} ({drive.name}) left 'operation "
                        f"enabled': {state} (statusword 0x{sw:04X})",
                    )
            e = receiver.latest[emcy]
            if e.values is not None and e.seq > self._seen.get(emcy, 0) and int(e.values["ErrorCode"]):
                code = int(e.values["ErrorCode"])
                label = self.codec.specs[emcy].message.get_signal_by_name("ErrorCode").choices or {}
                active.setdefault(
                    "drive_fault",
                    f"drive node {drive.node_id} ({drive.name}) EMCY 0x{code:04X} {label.get(code, '')}".rstrip(),
                )

    def _estop(self, receiver: Receiver, active: dict[str, str]) -> None:
        if self.estop is None:
            return
        buf = receiver.latest[self.estop]
        if buf.values is not None and buf.seq > self._seen.get(self.estop, 0) and int(buf.values["EStop_Pressed"]):
            active.setdefault("estop", f"operator e-stop pressed (node {self.codec.estop.node_id})")  # type: ignore[union-attr]
        if buf.unsafe > self._unsafe.get(self.estop, 0):  # fail safe: an e-stop frame we cannot trust reads as pressed
            active.setdefault("estop_silent", f"{buf.unsafe_detail}: treated as pressed (fail safe)")

    def _masquerade(self, receiver: Receiver, active: dict[str, str]) -> None:
        if receiver.foreign_own > self._foreign:
            ids = ", ".join(f"0x{i:03X}" for i in sorted(receiver.foreign_own_ids))
            active.setdefault(
                "masquerade",
                f"{receiver.foreign_own - self._foreign} frame(s) under the controller's own "
                f"identifier(s) {ids} from another sender",
            )
        for name, buf in receiver.latest.items():
            if buf.second_sender > self._second.get(name, 0):
                active.setdefault("masquerade", f"second sender of {buf.second_detail}")

    def _bus(self, receiver: Receiver, bus_state: str, tx_errors: int, active: dict[str, str]) -> None:
        reasons = []
        if receiver.bus_off:
            reasons.append("bus-off")
        if receiver.error_frames > self._errors:
            reasons.append(
                f"{receiver.error_frames - self._errors} error frame(s) (class 0x{receiver.error_classes:03X})"
            )
            self._errors = receiver.error_frames
        if bus_state != "active":
            reasons.append(f"interface state {bus_state}")
        if tx_errors > self._tx_errors:
            reasons.append(f"{tx_errors - self._tx_errors} failed send(s)")
            self._tx_errors = tx_errors
        if receiver.exception_count > self._exceptions:
            reasons.append(f"receive error: {receiver.exceptions[-1]}")
            self._exceptions = receiver.exception_count
        if reasons:
            active.setdefault("bus_error", "; ".join(reasons))
