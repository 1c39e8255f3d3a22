"""The walker on a CAN bus: :class:`CanBackend` (the cycle: RPDOs, status, SYNC, measurement, report).

One control cycle on the bus (CANopen synchronous PDOs)::

    controller ──RPDO1 x4 (controlword, target velocity), Controller_Status──▶ drives
      (--realtime: sleep to the absolute deadline)
    controller ──SYNC──▶ drives actuate the RPDOs, sample; drives ──TPDO1 x4──▶
                         F/T sensor samples;             sensor ──FT_TPDO1/2──▶
    controller waits for this cycle's frames (``can.rx_timeout_s``; with
    --realtime at most half a period), checks the watchdogs -> Measurement

Start-up and exit are the CANopen master's (:mod:`hw.master`: NMT reset
communication, SDO configuration on each boot-up message, NMT start, F/T tare,
CiA 402 enable; ramp, halt, NMT stop); the watchdogs (:mod:`hw.watchdog`) are
armed when the walk starts.  Exit (:meth:`CanBackend.close`) runs on every
path: end of the run, Ctrl-C, an exception in the loop.

Without hardware the same code runs against :class:`sim.walker_node.SimCanNode`
on a ``virtual`` bus (or any other bus with ``--sim-node``), or against
``python -m sim.walker_node`` in a process of its own; the node is built by the
caller (``hw`` does not import ``sim``).
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

import can
import numpy as np

from hw.adapter import CanPort, Codec, Receiver, logger
from hw.bus import BusLoad
from hw.canlog import CanLog
from hw.cia import CW_ENABLE_OPERATION, FC_SDO_RX, FC_SDO_TX, NMT_OPERATIONAL, cia402_state
from hw.inbox import sync_credit_cap
from hw.master import Master
from hw.nodes import NodeConfig, load_nodes
from hw.realtime import Pacer, demote_helpers, restore
from hw.watchdog import Watchdog
from walker_qp.config import WalkerConfig
from walker_qp.controller import FAULT_BITS
from walker_qp.errors import HardwareError
from walker_qp.types import Command, Measurement, WalkerBackend

#: CiA 301 EMCY error code of the controller's e-stop frame per fault (DBC ``VAL_`` names).
EMCY_CODE = {
    "bus_error": "CanErrorPassive",
    "drive_silent": "HeartbeatError",
    "stale": "Communication",
    "frame_invalid": "ProtocolError",
    "encoder_invalid": "Sensor",
    "force_invalid": "Sensor",
    "drive_fault": "DeviceHardware",
    "estop": "ExternalError",
    "deadline": "Software",
    "qp_fallback": "Software",
    "internal_error": "InternalSoftware",
    "masquerade": "Communication",
    "estop_silent": "HeartbeatError",
    "stop_decel_exceeded": "Software",
    "frame_late": "Communication",
}


class SimNode(Protocol):
    """What the backend needs from a simulated node (:class:`sim.walker_node.SimCanNode`)."""

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def reset(self) -> None: ...
    def truth(self) -> dict[str, Any] | None: ...


#: Longest wait for an in-process simulated node's answer to a SYNC [s]: a bound for a stalled
#: machine, not a timing assumption (the wait ends as soon as the node has answered).
SIM_ANSWER_TIMEOUT_S = 2.0
#: Longest wait, once that node has answered, for the frames it sent to be received [s] (they are on
#: the bus already; only a broken receive path, which the watchdogs report, makes this wait run out).
SIM_DELIVERY_TIMEOUT_S = 0.5


class CanBackend(WalkerBackend):
    """The walker (real or simulated) behind a CAN bus.

    Parameters
    ----------
    cfg
        Configuration (``cfg.can`` for the bus, ``control.stale_after_s`` for ages).
    bus
        The controller's open bus (closed by :meth:`close`).
    codec
        The DBC (default ``cfg.can.dbc_path``).
    node
        The simulated walker, already built on its own bus (None on hardware).
    realtime
        Pace SYNCs by absolute deadlines; stamp arrivals with the monotonic clock.
        Otherwise the cycle clock is virtual (one period per SYNC) and the run is
        as fast as the frames come back.
    log_path
        CAN traffic log (None: no log).
    label, load, realtime_report
        For :meth:`report`.
    channel
        Channel name for sent frames in the log (default: the bus's).
    quiet
        No lines on stderr.
    nodes
        SDO configuration per node (default: the shipped ``hw/nodes``); it also
        says which streams carry E2E and whether the e-stop is supervised.
    """

    def __init__(
        self,
        cfg: WalkerConfig,
        bus: can.BusABC,
        codec: Codec | None = None,
        node: SimNode | None = None,
        realtime: bool = False,
        log_path: str | Path | None = None,
        label: str = "",
        load: BusLoad | None = None,
        realtime_report: dict[str, str] | None = None,
        quiet: bool = True,
        channel: str | None = None,
        nodes: dict[str, NodeConfig] | None = None,
    ) -> None:
        self.cfg = cfg
        self.dt_s = cfg.dt_s
        c = self.c = cfg.can
        self.codec = codec or Codec(c.dbc_path or None)
        self.realtime = realtime
        self.paces_itself = realtime  # run_loop leaves the pacing to the SYNC schedule here
        self.label = label or str(getattr(bus, "channel_info", "can"))
        self.load = load
        self.realtime_report = realtime_report or {}
        self.quiet = quiet
        self._vtime = 0.0
        self.clock: Callable[[], float] = time.monotonic if realtime else self._virtual_clock
        cdc = self.codec
        self.nodes = load_nodes(cdc, None, c.heartbeat_timeout_s) if nodes is None else nodes
        ctrl = cdc.controller.name
        accept = [n for n, s in cdc.specs.items() if s.sender != ctrl]
        own = [s.frame_id for s in cdc.specs.values() if s.sender == ctrl]
        required_nodes = [*cdc.drives, cdc.ft]
        self.estop_supervised = cdc.estop is not None and cdc.estop.name in self.nodes
        if self.estop_supervised:
            required_nodes.append(cdc.estop)  # type: ignore[arg-type]
        own += [FC_SDO_RX + n.node_id for n in required_nodes]  # we are the only SDO client
        self.tpdo1 = [cdc.drive_msg(d, "TPDO1") for d in cdc.drives]
        self.tpdo2 = [cdc.drive_msg(d, "TPDO2") for d in cdc.drives]
        self.rpdo1 = [cdc.drive_msg(d, "RPDO1") for d in cdc.drives]
        self.heartbeats = [cdc.node_msg(n, "Heartbeat") for n in required_nodes]
        self.ft1, self.ft2 = cdc.node_msg(cdc.ft, "TPDO1"), cdc.node_msg(cdc.ft, "TPDO2")
        self.required = [*self.tpdo1, self.ft1, self.ft2]
        unchecked = set() if c.drive_e2e else set(self.tpdo1 + self.tpdo2)
        for name, nc in self.nodes.items():  # a stock device (e2e = false in its node file) sends no E2E bytes
            if not nc.e2e:
                unchecked |= {m for m, s in cdc.specs.items() if s.sender == name}
        self.unchecked_e2e = sorted(n for n in unchecked if cdc.specs[n].e2e)
        fail_safe = {cdc.node_msg(cdc.estop, "EMCY"): "EStop_Pressed"} if cdc.estop is not None else {}
        self.receiver = Receiver(
            cdc,
            accept,
            lambda: self.clock(),
            c.e2e_max_delta_counter,
            check_e2e=[n for n in accept if n not in unchecked],
            fail_safe=fail_safe,
            own_ids=own,
            passthrough=[FC_SDO_TX + n.node_id for n in required_nodes],
            credit_cap=sync_credit_cap(cfg.control.stale_after_s, self.dt_s),
        )
        self.log: CanLog | None = None
        self.bus = bus
        self.node = node
        if node is not None:
            self.truth = node.truth
        try:
            self.log = CanLog(log_path) if log_path else None
            self.port = CanPort(bus, cdc, self.receiver, self.log, c.tx_timeout_s, channel)
            self.port.start()
            if node is not None:
                node.start()
        except BaseException:
            self._release()
            raise
        if realtime:
            demote_helpers()  # the notifier and the log writers below the control thread (hw.realtime)
        self.master = Master(self, required_nodes, self.nodes)
        self.watchdog = Watchdog(cdc, cfg, self.estop_supervised)
        self.pacer = Pacer(self.dt_s, c.late_after_s) if realtime else None
        self.offset = np.array(
            [
                c.ft_offset_fx_n,
                c.ft_offset_fy_n,
                c.ft_offset_fz_n,
                c.ft_offset_tx_nm,
                c.ft_offset_ty_nm,
                c.ft_offset_tz_nm,
            ]
        )
        self._mount = (math.cos(c.ft_mount_yaw_rad), math.sin(c.ft_mount_yaw_rad))
        self._closed = False
        self._started = False
        self._pump = False  # a real-time walk receives in the control thread (CanPort.pump), not the notifier
        self._resets = 0
        self._syncs = 0
        self._init_run()

    # -- clocks -------------------------------------------------------------------------------
    def _virtual_clock(self) -> float:
        return self._vtime

    def _init_run(self) -> None:
        self._cycle = 0
        self._t0_sync = self._syncs  # the cycle clock runs on across resets: frames in flight stay old
        self._t0_wall = 0.0
        self._sync_wall = 0.0
        self._late_now = False
        self._late_frames: list[str] = []  # this cycle's frames that missed the wait (the previous value is used)
        self.frames_late = 0
        self.faults_by_kind: dict[str, int] = {}
        self.fault_details: dict[str, str] = {}
        self._last_cmd: Command | None = None
        self._estop_bits = -1
        self._hb_next = -math.inf
        self._chronic: dict[str, int] = {}
        self._chronic_seq: dict[str, int] = {}  # a chronic frame's receive count when last missed
        self.nonfinite_commands = 0
        self.boot: dict[str, Any] = {}

    # -- one exchange on the bus -------------------------------------------------------------------
    def _send_drives(self, controlwords: list[int], wheels_mps: np.ndarray | list[float]) -> None:
        for name, cw, w in zip(self.rpdo1, controlwords, wheels_mps, strict=True):
            self.port.send(name, {"Controlword": cw, "TargetVelocity": float(w)})

    def _send_status(self, state: str, triggered: bool, stop: bool, fault_bits: int) -> None:
        labels = self.codec.specs["Controller_Status"].message.get_signal_by_name("State").choices or {}
        known = {str(v) for v in labels.values()}
        self.port.send(
            "Controller_Status",
            {
                "State": state if state in known else "unknown",
                "Triggered": int(triggered),
                "Stop": int(stop),
                "FaultBits": int(fault_bits) & 0xFFFF,
                "Cycle": self._cycle & 0xFFFF,
            },
        )
        now = self.clock()
        if now >= self._hb_next:
            self._hb_next = now + 0.1
            self.port.send("Controller_Heartbeat", {"NMTState": NMT_OPERATIONAL})

    def _sync_and_wait(self, timeout_s: float | None = None) -> bool:
        """SYNC (at the deadline with --realtime), then wait for this cycle's frames.

        A frame missing three cycles in a row is no longer waited for (a silent
        node must not slow every cycle by the timeout); it is waited for again
        as soon as one arrives, whenever it arrives (:meth:`_chronic_now`).
        """
        self._late_now = False
        if self._pump and not math.isnan(self.pacer.next_deadline_s):  # type: ignore[union-attr]
            self.port.pump(self.pacer.next_deadline_s)  # type: ignore[union-attr]  # frames on arrival until the deadline
        if self.pacer is not None:
            self._late_now = self.pacer.wait() > self.c.late_after_s
        expected = [n for n in self.required if not self._chronic_now(n)]
        self.receiver.expect(expected)
        self.receiver.on_sync()
        self._syncs += 1
        self._vtime = self._syncs * self.dt_s
        self._sync_wall = time.monotonic()
        # the walk's cycles only: start-up keeps its own short waits (boot-up, SDO and NMT run on the wall clock)
        answer = self._answer_seq() if timeout_s is None else None
        if not self.port.send("SYNC"):
            answer = None  # no SYNC went out: no answer to wait for
        if timeout_s is None:
            timeout_s = self._rx_timeout()
        if answer is not None and expected:
            # in-process simulated walker (SYNC-driven): wait on its answer, not on a guessed timeout, so a
            # loaded machine never makes a frame late; what it withheld (an injected fault) is missing at once
            sent = self.node.answered(answer, SIM_ANSWER_TIMEOUT_S)  # type: ignore[union-attr]
            if sent is not None:
                self.receiver.withdraw(set(expected) - sent)
                timeout_s = max(timeout_s, SIM_DELIVERY_TIMEOUT_S)  # what it sent is already on the bus
        if self._pump and expected:
            self.port.pump(time.monotonic() + timeout_s, self.receiver.complete)
            timeout_s = 0.0
        missing = self.receiver.wait(timeout_s) if expected else set()
        if (missing or not expected) and self.pacer is None:
            # nothing (or not everything) answers: keep at most one SYNC per period so a node that is still booting,
            # or a process on the other end, is not flooded with thousands of SYNCs it must answer later
            rest = self._sync_wall + self.dt_s - time.monotonic()
            if rest > 0:
                time.sleep(rest)
        self.frames_late += len(missing)
        self._late_frames = sorted(missing)
        for n in self.required:
            if n in missing:
                self._chronic[n] = self._chronic.get(n, 0) + 1
                self._chronic_seq[n] = self.receiver.latest[n].seq
            elif self._arrived(n):
                self._chronic.pop(n, None)
        return not missing

    def _chronic_now(self, name: str) -> bool:
        """``name`` has been missing three cycles in a row and no frame of it arrived since.

        A frame that arrived after its cycle's wait (late, not missing) ends it: before, only a
        frame inside the wait did, and a chronic frame is not waited for, so once every required
        frame had been late three times in a row (a burst of load at 1 kHz) none was waited for
        again and the 1 kHz start-up failed with every node answering (issue #13).
        """
        if self._chronic.get(name, 0) < 3:
            return False
        if self.receiver.latest[name].seq != self._chronic_seq.get(name):
            self._chronic.pop(name, None)
            return False
        return True

    def _answer_seq(self) -> int | None:
        """The simulated node's answer count before this SYNC, when it answers SYNCs in this process."""
        node = self.node
        if node is None or self.realtime or getattr(node, "mode", "") != "sync" or not hasattr(node, "answered"):
            return None
        return int(node.answer_seq)  # type: ignore[attr-defined]

    def _rx_timeout(self, startup: bool = False) -> float:
        """How long to wait for a cycle's frames: ``can.rx_timeout_s``, at most half a period with --realtime."""
        t = self.c.rx_timeout_s
        if startup:
            t = min(t, max(self.c.boot_timeout_s / 20, 0.005))
        return min(t, 0.5 * self.dt_s) if self.realtime else t

    def _arrived(self, name: str) -> bool:
        """A frame of ``name`` arrived since the last SYNC."""
        stamp = self.receiver.latest[name].stamp
        return stamp >= (self._sync_wall if self.realtime else self._vtime - 1e-12)

    # -- start-up --------------------------------------------------------------------------------
    def reset(self) -> Measurement:
        """The master's start-up (:meth:`hw.master.Master.start`); the first measurement at t = 0.

        Raises
        ------
        HardwareError
            When a node does not boot, refuses its configuration, or a drive does
            not enable within ``can.boot_timeout_s`` (the message names each node's state).
        """
        if self._closed:
            raise HardwareError("the CAN backend is closed")
        if self._pump:  # a second start: the master's SDO client needs the notifier again
            self._pump = False
            self.port.start()
        if self._resets and self.node is not None:
            self.node.reset()
        self._resets += 1
        self._init_run()
        self.watchdog.reset()
        self.receiver.clear()
        if self.pacer is not None:
            self.pacer = Pacer(self.dt_s, self.c.late_after_s)
            self.pacer.start()
        self.boot.update(self.master.start())
        self._started = True
        if self.pacer is not None:  # the run's timing figures start with the walk, on a grid of its own:
            # its first SYNC one period after the first measurement is handed over, so the first step has
            # a whole period (on the start-up's grid it had what the last start-up cycle's wait left)
            self.pacer.lateness_s.clear()
            self.pacer.cycles = self.pacer.late_cycles = self.pacer.skipped = 0
            # the walk receives in the control thread: no notifier thread contends for the interpreter lock
            # (start-up's SDO client and the exit's confirmations keep the notifier: close() restarts it)
            self.port.stop_notifier()
            self._pump = True
            self.pacer.start()
        self.frames_late = 0  # start-up answers are not late: the nodes were still coming up
        self._late_frames = []
        self._chronic.clear()
        self._t0_sync = self._syncs
        self._t0_wall = self._sync_wall
        self.watchdog.arm(self.clock(), self.receiver, self.port.tx_errors)
        return self._measurement()

    def _fresh(self, names: list[str]) -> bool:
        return all(self._arrived(n) for n in names)

    def _drive_state(self, i: int) -> str:
        v = self.receiver.latest[self.tpdo1[i]].values
        return "no_answer" if v is None else cia402_state(int(v["Statusword"]))

    # -- the cycle ----------------------------------------------------------------------------------
    def step(self, command: Command) -> Measurement:
        """Send the command, SYNC, and return the next measurement.  Never raises on bus trouble."""
        if self._closed:
            raise HardwareError("the CAN backend is closed")
        self._cycle += 1
        w = np.asarray(command.wheel_velocities_mps, dtype=float)
        if w.shape != (len(self.rpdo1),) or not np.all(np.isfinite(w)):
            self.nonfinite_commands += 1
            w = np.zeros(len(self.rpdo1))
        self._last_cmd = command
        self._send_drives([CW_ENABLE_OPERATION] * len(self.rpdo1), w)
        self._send_status(command.state, command.triggered, command.stop, command.fault_bits)
        self._estop_frame(command)
        self._sync_and_wait()
        return self._measurement()

    def _estop_frame(self, command: Command) -> None:
        """Controller_EStop (EMCY) when a fault stop starts, its faults change, or it ends."""
        bits = int(command.fault_bits) if command.stop else 0
        if bits == self._estop_bits or (self._estop_bits < 0 and not command.stop):
            return
        self._estop_bits = bits
        if command.stop:
            names = [f for f, b in FAULT_BITS.items() if bits & b]
            label = next((EMCY_CODE[f] for f in names if f in EMCY_CODE), "Generic")
            code = self.codec.choice("Controller_EStop", "ErrorCode", label)
            self.port.send(
                "Controller_EStop",
                {
                    "ErrorCode": code,
                    "ErrorRegister": 0x11 if code >> 12 == 8 else 0x01,
                    "EStop_Active": 1,
                    "FaultBits": bits & 0xFFFF,
                },
            )
        else:
            self.port.send("Controller_EStop", {"ErrorCode": 0, "ErrorRegister": 0, "EStop_Active": 0, "FaultBits": 0})

    def _measurement(self) -> Measurement:
        now = self.clock()
        v = self.watchdog.evaluate(now, self.receiver, self.port.bus_state(), self.port.tx_errors)
        faults = list(v.faults)
        if self._late_now:
            faults.append("deadline")
            v.details.setdefault("deadline", "SYNC sent late")
        if self._late_frames:  # counted, not a stop: the value is one cycle old; `stale` stops at stale_after_s
            faults.append("frame_late")
            v.details.setdefault(
                "frame_late",
                f"{', '.join(self._late_frames)} not arrived within the cycle's wait "
                f"({self._rx_timeout() * 1e3:.1f} ms after the SYNC): the previous value used",
            )
        kinds = set(faults) | ({"stale"} if v.age_s > self.cfg.control.stale_after_s else set())
        for f in kinds:
            self.faults_by_kind[f] = self.faults_by_kind.get(f, 0) + 1
        if self.log is not None and not self.log.complete and "can_log" not in self.fault_details:
            v.details["can_log"] = (
                f"CAN log {self.log.path} failed ({self.log.error}): CAN logging stopped, the run "
                "goes on; the log is incomplete"
            )
            self.faults_by_kind["can_log"] = 1
        for f, text in v.details.items():
            if f not in self.fault_details:
                self.fault_details[f] = text
                if not self.quiet and f != "frame_invalid":
                    print(f"CAN fault {f}: {text}", file=sys.stderr)
        pos = np.full(len(self.tpdo1), np.nan)
        for i, name in enumerate(self.tpdo1):
            vals = self.receiver.latest[name].values
            if vals is not None:
                pos[i] = vals["PositionActual"]
        wrench = self._wrench()
        if self.realtime:
            t_s = self._sync_wall - self._t0_wall
        else:
            t_s = (self._syncs - self._t0_sync) * self.dt_s
        return Measurement(t_s, pos, wrench, float(v.age_s), tuple(faults))

    def _wrench(self) -> np.ndarray:
        """Handle wrench ``(F_x, F_y, M_z)`` in the base frame: raw minus offset, rotated by the mount."""
        f, t = self.receiver.latest[self.ft1].values, self.receiver.latest[self.ft2].values
        if f is None or t is None or f.get("FT_Saturated") or f.get("FT_Fault"):
            return np.full(3, np.nan)  # the controller raises force_invalid and assumes no push
        o = self.offset
        fx, fy, tz = f["Fx"] - o[0], f["Fy"] - o[1], t["Tz"] - o[5]
        c, s = self._mount
        return np.array([c * fx - s * fy, s * fx + c * fy, tz])

    # -- exit -------------------------------------------------------------------------------------
    def close(self) -> None:
        """Ramp to rest, halt for ``can.stop_cycles``, NMT stop, then release everything (idempotent, never raises)."""
        if self._closed:
            return
        self._closed = True
        with _sigint_deferred():
            if self._pump:  # the stop sequence waits on the notifier (NMT stop confirmations)
                self._pump = False
                try:
                    self.port.start()
                    demote_helpers()
                except Exception as e:
                    logger.warning("CAN receive thread not restarted for the stop: %s", e)
            try:
                if self._started or self.master.nmt_sent:  # also after a failed start: some drives may be enabled
                    self.master.stop()
            except Exception as e:  # bus gone: the drives' own heartbeat consumer stops them
                logger.warning("CAN stop sequence incomplete: %s", e)
            finally:
                try:
                    self._release()
                except Exception as e:
                    logger.warning("CAN shutdown: %s", e)
                if not self.quiet:
                    r = self.report()
                    log = r["can_log_path"]
                    if self.log is not None and not self.log.complete:
                        log = f"{log} INCOMPLETE ({self.log.error}; {self.log.lost} frame(s) not recorded)"
                    print(
                        f"CAN {self.label}: sent {r['frames_sent']}, received {r['frames_received']}, dropped "
                        f"{r['frames_dropped']}, invalid {r['frames_invalid']}, late {r['frames_late']}, late cycles "
                        f"{r['late_cycles']}, faults {r['faults_by_kind'] or 'none'}; log {log}",
                        file=sys.stderr,
                    )

    def _release(self) -> None:
        try:
            if self.node is not None:
                self.node.stop()
        finally:
            port = getattr(self, "port", None)
            if port is not None:
                port.close()
            else:
                if self.log is not None:
                    self.log.stop()
                self.bus.shutdown()
            if self.realtime:
                restore()

    # -- figures ---------------------------------------------------------------------------------------
    def report(self) -> dict[str, Any]:
        """Bus load, frame counts, faults and timing for the run summary / ``--json``."""
        r = self.receiver
        out: dict[str, Any] = {
            "can_bus": self.label,
            "can_bitrate": self.load.bitrate if self.load else None,
            "bus_load": self.load.load if self.load else None,
            "bus_load_nominal": self.load.nominal if self.load else None,
            "bus_frames_per_cycle": self.load.frames_per_cycle if self.load else None,
            "bus_load_warning": bool(self.load.overloaded) if self.load else False,
            "frames_sent": self.port.sent,
            "frames_received": r.received,
            "frames_dropped": r.lost,
            "frames_invalid": r.invalid,
            "frames_late": self.frames_late,
            "frames_unknown": r.unknown,
            "error_frames": r.error_frames,
            "tx_errors": self.port.tx_errors,
            "faults_by_kind": dict(self.faults_by_kind),
            "fault_details": dict(self.fault_details),
            "late_cycles": self.pacer.late_cycles if self.pacer is not None else 0,
            "realtime": self.realtime,
            "can_log_path": str(self.log.path) if self.log is not None else None,
            "sim_node": self.node is not None,
            "ft_offset": self.offset.tolist(),
        }
        if self.master.stopped_nodes or self._closed:
            out["nodes_confirmed_stopped"] = len(self.master.stopped_nodes)
        out["nodes_required"] = len(self.heartbeats)
        out["estop_supervised"] = self.estop_supervised
        out["e2e_unchecked"] = self.unchecked_e2e
        out.update(self.receiver.evidence())
        if self.log is not None:
            out.update(self.log.report())
            if not self.log.complete:
                out["faults_by_kind"].setdefault("can_log", 1)
                out["fault_details"].setdefault(
                    "can_log",
                    f"CAN log {self.log.path} failed ({self.log.error}); {self.log.lost} frame(s) not recorded",
                )
        if self.pacer is not None:
            out.update({f"sync_{k}": v for k, v in self.pacer.stats().items() if k != "late_cycles"})
        if self.realtime_report:
            out["realtime_setup"] = dict(self.realtime_report)
        out.update(self.boot)
        return out


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold a Ctrl-C during the stop sequence (bounded: ramp + stop cycles), re-raise it after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    hit: list[bool] = []
    try:
        old = signal.signal(signal.SIGINT, lambda *_: hit.append(True))
    except ValueError:
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        if hit:
            raise KeyboardInterrupt
