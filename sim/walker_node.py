"""The simulated walker as CAN bus nodes: four CiA 402 drives, the F/T sensor and the operator e-stop.

:class:`SimCanNode` listens to the controller's frames on any python-can bus
and answers with the frames the hardware would send, every one encoded by
:mod:`hw.adapter` from the DBC.  In the default run it lives in the
controller's process on a ``virtual`` bus; ``python -m sim.walker_node --can
IFACE:CHAN`` runs it in a process of its own, as the real walker is (e.g.
``udp_multicast``, which works between processes on one machine; see main()).

* NMT: boot-up message on power-on, ``Start`` / ``Stop`` / ``Enter
  pre-operational`` / ``Reset node`` / ``Reset communication`` (each answered
  with a boot-up message); PDOs only in 'operational', heartbeats in every
  state at the producer time the master wrote to 0x1017 (0, none, until then).
* SDO servers (the ``canopen`` package's, :class:`hw.sdo.SdoServers`): the
  master's configuration is stored and obeyed -- 0x1017 heartbeat producer
  time, 0x1016:01 heartbeat consumer, 0x6060 mode of operation (a drive enables
  only in profile velocity mode, 3), PDO COB-ID valid bits; a reset forgets it.
* Late boot and resets: nodes can power on late (``power_on``) and reboot
  mid-run (``reboot``).
* Drives (CiA 402 profile velocity mode): the controlword state machine
  (shutdown -> switch on -> enable operation, quick stop, halt, fault reset);
  a heartbeat consumer on the controller: silent for ``can.heartbeat_timeout_s``
  -> quick stop and EMCY 0x8130, as a drive configured per the README does;
  RPDOs are synchronous -- a command received during a period is actuated at
  the next SYNC, as transmission type 0-240 prescribes; at each SYNC the drive
  samples its encoder and sends TPDO1 (statusword, position) and, every n-th
  SYNC (DBC ``WQ_SyncDivisor``), TPDO2 (velocity).
* F/T sensor: raw forces and torques in the sensor frame, plus a bias, at each
  SYNC, saturated to the DBC range (with the ``FT_Saturated`` flag); with
  ``ft_e2e=False`` a stock sensor: 6-byte TPDOs without counter, CRC or flags.
* Operator e-stop (node 33): heartbeat, and ``press()`` sends the pressed frame.

Two clocks, one world (:class:`sim.backend.SimWorld`):

``mode="sync"`` (default)
    Deterministic: each SYNC advances the world by one control period with the
    commands actuated at the previous SYNC, then samples.  The world starts
    when all drives are enabled, and its first sample is taken at t = 0, so the
    run reproduces the in-memory simulator with one period of actuation delay
    (the delay synchronous PDOs add on the real bus).
``mode="free"``
    The world runs in its own thread at ``can.sim_rate_hz`` on the wall clock;
    SYNCs only sample and actuate (``--realtime`` runs).

Faults for tests and demonstrations (:class:`NodeFaults`): a silent node, a
frozen frame (same bytes, stuck counter), a corrupted CRC, dropped frames,
frames held back and released in bursts, a drive that trips into fault; and an
attacker on its own bus (:class:`Attacker`): a second F/T sender copying the
genuine counter + 1 with a forged push, frames under the controller's RPDO id.
"""

from __future__ import annotations

import argparse
import gc
import json
import marshal
import math
import os
import pickle
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from hw.adapter import CanPort, Codec, NodeInfo, Receiver
from hw.cia import (
    CW_FAULT_RESET,
    FC_SDO_RX,
    NMT_BOOTUP,
    NMT_OPERATIONAL,
    NMT_PREOP,
    NMT_PREOPERATIONAL,
    NMT_RESET_COMM,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    NMT_STOPPED,
    STATUSWORD,
)
from hw.realtime import Pacer
from hw.sdo import SdoServers
from sim.backend import SimWorld
from sim.scenario import Scenario
from walker_qp.config import WalkerConfig
from walker_qp.errors import HardwareError


@dataclass
class NodeFaults:
    """Faults the simulated hardware can show (set any time; thread-safe enough for tests).

    Attributes
    ----------
    silent
        Node names (``DRIVE3``, ``FTSENSOR``) that send nothing and ignore commands (power lost).
    frozen
        Message names whose frame is repeated byte for byte (stuck sender: the E2E counter repeats).
    corrupt
        Message name -> number of next frames sent with a wrong CRC (-1: all).
    drop_every
        Message name -> drop every k-th frame (1: all).
    hold_cycles
        Message name -> hold the frames back and release them in a burst every n SYNCs (late frames).
    trip
        Drive names that trip into CiA 402 'fault' (with an EMCY) at the next SYNC.
    """

    silent: set[str] = field(default_factory=set)
    frozen: set[str] = field(default_factory=set)
    corrupt: dict[str, int] = field(default_factory=dict)
    drop_every: dict[str, int] = field(default_factory=dict)
    hold_cycles: dict[str, int] = field(default_factory=dict)
    trip: set[str] = field(default_factory=set)


#: Profile velocity mode (0x6060 = 3): the only mode in which the simulated drives enable.
PROFILE_VELOCITY = 3


def _pdo_objects(comm: int, mapping: int, cob: int, ttype: int, entries: list[int]) -> list[tuple[int, int, int, int]]:
    out = [(comm, 1, 4, cob), (comm, 2, 1, ttype), (mapping, 0, 1, len(entries))]
    return out + [(mapping, i + 1, 4, entries[i] if i < len(entries) else 0) for i in range(8)]


@dataclass
class _Node:
    """NMT side of one simulated CANopen node."""

    info: NodeInfo
    heartbeat: str
    nmt: int = NMT_PREOPERATIONAL
    powered: bool = True
    hb_next: float = 0.0


@dataclass
class _Drive(_Node):
    tpdo1: str = ""
    tpdo2: str = ""
    rpdo1: str = ""
    emcy: str = ""
    state: str = "switch_on_disabled"
    controlword: int = 0
    target_mps: float = 0.0
    in_effect_mps: float = 0.0
    last_cw: int = 0
    mode: int = 0

    def actuate(self) -> None:
        """CiA 402 state machine on the latched controlword (at SYNC), then the velocity in effect."""
        cw, s = self.controlword, self.state
        if s == "fault":
            if cw & CW_FAULT_RESET and not self.last_cw & CW_FAULT_RESET:
                s = "switch_on_disabled"
        elif cw & 0x02 == 0:  # disable voltage
            s = "switch_on_disabled"
        elif cw & 0x04 == 0:  # quick stop
            s = "quick_stop_active" if s == "operation_enabled" else "switch_on_disabled"
        elif cw & 0x8F == 0x06:  # shutdown
            s = "ready_to_switch_on"
        elif cw & 0x8F == 0x07:  # switch on (or disable operation)
            if s in ("ready_to_switch_on", "operation_enabled"):
                s = "switched_on"
        elif cw & 0x8F == 0x0F:  # enable operation (only in profile velocity mode, as the master configured)
            if s in ("switched_on", "quick_stop_active") and self.mode == PROFILE_VELOCITY:
                s = "operation_enabled"
            elif s == "ready_to_switch_on":
                s = "switched_on"  # one transition per SYNC
        self.state, self.last_cw = s, cw
        halted = bool(cw & 0x0100)
        self.in_effect_mps = self.target_mps if s == "operation_enabled" and not halted else 0.0


class Attacker:
    """A second sender on its own bus: what the masquerade tests inject.

    ``ft_copy``: after every genuine ``FT_TPDO1`` a forged one with the genuine
    counter + 1 (a valid CRC) and a push of ``push_n`` newtons; ``rpdo``: a
    ``Drive1_RPDO1`` under the controller's own identifier at every SYNC, with
    ``velocity_mps``.
    """

    def __init__(self, bus: can.BusABC, codec: Codec, push_n: float = 60.0, velocity_mps: float = 0.9) -> None:
        self.codec = codec
        self.port = CanPort(bus, codec, Receiver(codec, [], time.monotonic))
        self.push_n, self.velocity_mps = push_n, velocity_mps
        self.kind = ""
        self.sent = 0

    def after_ft(self, counter: int, values: dict[str, Any]) -> None:
        if self.kind == "ft_copy":
            forged = {**values, "Fx": values["Fx"] + self.push_n}
            if self.port.send_raw("FT_TPDO1", self.codec.encode("FT_TPDO1", forged, (counter + 1) % 15)):
                self.sent += 1

    def at_sync(self) -> None:
        if self.kind == "rpdo" and self.port.send(
            "Drive1_RPDO1", {"Controlword": 0x0F, "TargetVelocity": self.velocity_mps}
        ):
            self.sent += 1

    def close(self) -> None:
        self.port.close()


class SimCanNode:
    """The simulated walker's drives, F/T sensor and e-stop box on one bus.

    Parameters
    ----------
    bus
        The node's own bus instance (for ``virtual``: another instance on the
        controller's channel).  The node shuts it down on :meth:`stop`.
    cfg, scenario, seed
        As :class:`sim.backend.SimWorld`.
    codec
        The DBC (default ``cfg.can.dbc_path`` / the shipped one).
    mode
        ``"sync"`` (deterministic, SYNC-driven) or ``"free"`` (own thread, wall clock).
    ft_bias
        Raw F/T offset ``(Fx, Fy, Fz [N], Tx, Ty, Tz [N m])`` the sensor adds (what a tare removes).
    ft_e2e
        False: a stock F/T sensor (6-byte TPDOs, no E2E counter, CRC or status flags).
    powered
        False: every node stays off (silent) until :meth:`power_on` (late boot).
    """

    def __init__(
        self,
        bus: can.BusABC,
        cfg: WalkerConfig,
        scenario: Scenario,
        seed: int | None = None,
        codec: Codec | None = None,
        mode: str = "sync",
        ft_bias: tuple[float, ...] | None = None,
        ft_e2e: bool = True,
        powered: bool = True,
    ) -> None:
        if mode not in ("sync", "free"):
            raise ValueError(f"mode must be 'sync' or 'free', got {mode!r}")
        self.cfg, self.mode = cfg, mode
        self.codec = codec or Codec(cfg.can.dbc_path or None)
        self.world = SimWorld(cfg, scenario, seed)
        self.dt_s = cfg.dt_s
        self.faults = NodeFaults()
        self.ft_bias = np.zeros(6) if ft_bias is None else np.asarray(ft_bias, dtype=float)
        self.ft_e2e = ft_e2e
        c = self.codec
        self.drives = [
            _Drive(
                d,
                c.drive_msg(d, "Heartbeat"),
                tpdo1=c.drive_msg(d, "TPDO1"),
                tpdo2=c.drive_msg(d, "TPDO2"),
                rpdo1=c.drive_msg(d, "RPDO1"),
                emcy=c.drive_msg(d, "EMCY"),
            )
            for d in c.drives
        ]
        self.ft = _Node(c.ft, c.node_msg(c.ft, "Heartbeat"))
        self.ft_msgs = (c.node_msg(c.ft, "TPDO1"), c.node_msg(c.ft, "TPDO2"), self.ft.heartbeat)
        self.estop = _Node(c.estop, c.node_msg(c.estop, "Heartbeat")) if c.estop is not None else None
        self.nodes: list[_Node] = [*self.drives, self.ft, *([self.estop] if self.estop is not None else [])]
        self._node_of = {n.info.name: n for n in self.nodes}
        self._sender = {name: spec.sender for name, spec in c.specs.items()}
        ctrl = c.controller.name
        accept = [name for name, spec in c.specs.items() if spec.sender == ctrl]
        handlers: dict[str, Callable[[dict[str, float], float], None]] = {
            "SYNC": self._on_sync,
            "NMT": self._on_nmt,
            c.node_msg(c.controller, "Heartbeat"): self._on_master_heartbeat,
        }
        for d in self.drives:
            handlers[d.rpdo1] = self._rpdo_handler(d)
        self.receiver = Receiver(
            c,
            accept,
            time.monotonic,
            cfg.can.e2e_max_delta_counter,
            handlers=handlers,
            passthrough=[FC_SDO_RX + n.info.node_id for n in self.nodes],
        )
        self.port = CanPort(bus, c, self.receiver, tx_timeout_s=cfg.can.tx_timeout_s)
        self.sdo = SdoServers(self.port, {n.info.node_id: self._objects(n) for n in self.nodes})
        self._tpdo2_every = max(1, c.specs[self.drives[0].tpdo2].sync_divisor or 1)
        self.lock = threading.RLock()
        # the SYNC handshake of an in-process run (hw.backend waits on it instead of guessing a timeout):
        # answer_seq counts the SYNCs answered, answered_names is what the last one sent
        self._answered = threading.Condition(self.lock)
        self.answer_seq = 0
        self.answered_names: frozenset[str] = frozenset()
        self._sent_now: set[str] | None = None
        #: called (under the node's lock) after each SYNC is answered: the node process sends its truth
        self.after_sync: Callable[[], None] | None = None
        self._rng = np.random.default_rng(12345 if seed is None else seed + 7919)
        self._frozen: dict[str, bytes] = {}
        self._count: dict[str, int] = {}
        self._held: dict[str, list[bytes]] = {}
        self._held_since: dict[str, int] = {}  # the SYNC of each held stream's first held frame
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.syncs = 0
        self.walk_syncs = 0
        self.started = False
        self._fresh = False
        self.closed = False
        self._running = False
        self._master_seen = math.nan
        self.attacker: Attacker | None = None
        self.nmt_starts: dict[str, int] = {n.info.name: 0 for n in self.nodes}
        self.reboots: dict[str, int] = {n.info.name: 0 for n in self.nodes}
        if not powered:
            for n in self.nodes:
                n.powered = False

    def _objects(self, n: _Node) -> list[tuple[int, int, int, int]]:
        """The node's object dictionary (unsigned; defaults as a device fresh from power-on)."""
        c, nid = self.codec, n.info.node_id
        objs = [(0x1017, 0, 2, 0)]
        if isinstance(n, _Drive):
            objs += [(0x1016, 1, 4, 0), (0x6060, 0, 1, 0), (0x6007, 0, 2, 1)]
            objs += _pdo_objects(0x1400, 0x1600, 0x200 + nid, 1, [0x60400010, 0x60FF0020, 0x00050008, 0x00050008])
            objs += _pdo_objects(0x1800, 0x1A00, 0x180 + nid, 1, [0x60410010, 0x60640020])
            objs += _pdo_objects(0x1801, 0x1A01, 0x280 + nid, 10, [0x606C0020])
        elif n.info.role == "ft_sensor":
            objs += _pdo_objects(
                0x1800, 0x1A00, c.specs[self.ft_msgs[0]].frame_id, 1, [0x60000110, 0x60000210, 0x60000310]
            )
            objs += _pdo_objects(
                0x1801, 0x1A01, c.specs[self.ft_msgs[1]].frame_id, 1, [0x60000410, 0x60000510, 0x60000610]
            )
        return objs

    def _od(self, n: _Node, index: int, sub: int = 0) -> int:
        return self.sdo.value(n.info.node_id, index, sub)

    def _tpdo_valid(self, n: _Node, comm: int) -> bool:
        return not self._od(n, comm, 1) & 0x8000_0000

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Power on: start listening, send the boot-up messages, start the world thread (free mode)."""
        if self._running:
            return
        self._running = True
        self.port.start()
        with self.lock:
            for n in self.nodes:
                if n.powered:
                    self._boot(n)
        if self.mode == "free":
            self._thread = threading.Thread(target=self._run_free, name="walker_qp-sim-node", daemon=True)
            self._thread.start()

    def reset(self) -> None:
        """Power-cycle: the world back to its start, every node boots again."""
        with self.lock:
            self.world.reset()
            self.started = self._fresh = False
            self.syncs = self.walk_syncs = 0
            self._master_seen = math.nan
            for n in self.nodes:
                if n.powered:
                    self._boot(n)

    def power_on(self, names: list[str] | None = None) -> None:
        """Late boot: the named nodes (default all) power on and send their boot-up messages."""
        with self.lock:
            for n in self.nodes:
                if (names is None or n.info.name in names) and not n.powered:
                    n.powered = True
                    self._boot(n)

    def reboot(self, name: str) -> None:
        """A node resets on its own (brown-out, watchdog): configuration lost, boot-up message, pre-operational."""
        with self.lock:
            n = self._node_of[name]
            self.reboots[name] += 1
            self._boot(n)

    def _boot(self, n: _Node) -> None:
        self.sdo.forget(n.info.node_id)
        n.nmt = NMT_PREOPERATIONAL
        if isinstance(n, _Drive):
            n.state, n.controlword, n.target_mps, n.in_effect_mps, n.last_cw, n.mode = (
                "switch_on_disabled",
                0,
                0.0,
                0.0,
                0,
                0,
            )
        self._emit(n.heartbeat, {"NMTState": NMT_BOOTUP})
        n.hb_next = self._now()

    def stop(self) -> None:
        """Power off: stop the world thread and the notifier, shut the bus down (idempotent)."""
        if self.closed:
            return
        self.closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        try:
            self.port.close()
        finally:
            if self.attacker is not None:
                self.attacker.close()

    def truth(self) -> dict[str, Any]:
        with self.lock:
            return self.world.truth()

    def walk_time_s(self) -> float:
        """Time since every drive was enabled (the walk's clock on this side)."""
        return self.walk_syncs * self.dt_s

    # -- frames in ---------------------------------------------------------------------------
    def _rpdo_handler(self, d: _Drive) -> Callable[[dict[str, float], float], None]:
        def on_rpdo(values: dict[str, float], _stamp: float) -> None:
            if d.powered and d.nmt == NMT_OPERATIONAL and d.info.name not in self.faults.silent:
                d.controlword, d.target_mps = int(values["Controlword"]), float(values["TargetVelocity"])

        return on_rpdo

    def _on_nmt(self, values: dict[str, float], _stamp: float) -> None:
        cmd, target = int(values["NMT_Command"]), int(values["NMT_NodeId"])
        with self.lock:
            for n in self.nodes:
                if target not in (0, n.info.node_id) or not n.powered or n.info.name in self.faults.silent:
                    continue
                if cmd in (NMT_RESET_NODE, NMT_RESET_COMM):
                    self._boot(n)
                    continue
                if cmd == NMT_START:
                    self.nmt_starts[n.info.name] += 1
                    if isinstance(n, _Drive):
                        n.mode = self._od(n, 0x6060)
                n.nmt = {NMT_START: NMT_OPERATIONAL, NMT_STOP: NMT_STOPPED, NMT_PREOP: NMT_PREOPERATIONAL}.get(
                    cmd, n.nmt
                )
                if isinstance(n, _Drive) and n.nmt != NMT_OPERATIONAL:  # CiA 402 0x6007: communication loss -> stop
                    n.in_effect_mps = n.target_mps = 0.0

    def _now(self) -> float:
        """The node's clock: SYNC count in sync mode, wall clock when free-running."""
        return self.syncs * self.dt_s if self.mode == "sync" else time.monotonic()

    def _on_master_heartbeat(self, _values: dict[str, float], _stamp: float) -> None:
        with self.lock:
            self._master_seen = self._now()

    def _check_master(self) -> None:
        """CiA 301 heartbeat consumer (0x1016:01) on the controller: silent too long -> quick stop and an EMCY."""
        if math.isnan(self._master_seen):
            return
        for d in self.drives:
            timeout_s = (self._od(d, 0x1016, 1) & 0xFFFF) / 1000.0
            if timeout_s <= 0 or self._now() - self._master_seen <= timeout_s:
                continue
            if d.state == "operation_enabled":
                d.state, d.in_effect_mps, d.target_mps = "quick_stop_active", 0.0, 0.0
                self._emit(d.emcy, {"ErrorCode": 0x8130, "ErrorRegister": 0x11, "ManufacturerError": 0})

    def _on_sync(self, _values: dict[str, float], _stamp: float) -> None:
        with self.lock:
            self._sent_now = set()
            try:
                self._answer_sync()
            finally:
                self.answered_names = frozenset(self._sent_now)
                self._sent_now = None
                self.answer_seq += 1
                self._answered.notify_all()
                if self.after_sync is not None:
                    self.after_sync()

    def answered(self, seq: int, timeout_s: float) -> frozenset[str] | None:
        """Wait until a SYNC after the ``seq``-th has been answered: the frames that answer sent (None: timeout)."""
        with self._answered:
            if self._answered.wait_for(lambda: self.answer_seq > seq, timeout_s):
                return self.answered_names
        return None

    def _answer_sync(self) -> None:
        with self.lock:
            self.syncs += 1
            k = self.syncs
            self._check_master()
            for name in list(self.faults.trip):
                d = self._node_of.get(name)
                if isinstance(d, _Drive) and d.state != "fault":
                    d.state, d.in_effect_mps = "fault", 0.0
                    self._emit(d.emcy, {"ErrorCode": 0x8611, "ErrorRegister": 0x01, "ManufacturerError": 0})
            if self.started:
                self.walk_syncs += 1
                if self.mode == "sync":
                    if self._fresh:
                        self._fresh = False
                    else:
                        self.world.advance(self._wheel_cmd(), self.dt_s)
                meas = self.world.measure()
                positions, wrench = meas.wheel_positions_m, meas.wrench_base
                hands_off = False
            else:
                positions, wrench, hands_off = self.world.plant.wheel_positions_m.copy(), np.zeros(3), True
            speeds = self.world.plant.wheel_speeds_mps
            for d in self.drives:
                if d.nmt != NMT_OPERATIONAL or not d.powered:
                    continue
                i = d.info.wheel_index
                if self._tpdo_valid(d, 0x1800):
                    self._emit(
                        d.tpdo1, {"Statusword": STATUSWORD.get(d.state, 0), "PositionActual": float(positions[i])}
                    )
                if k % self._tpdo2_every == 0 and self._tpdo_valid(d, 0x1801):
                    self._emit(d.tpdo2, {"VelocityActual": float(speeds[i])})
            if self.ft.nmt == NMT_OPERATIONAL and self.ft.powered:
                self._send_ft(wrench, hands_off)
            for d in self.drives:
                if d.info.name in self.faults.silent or not d.powered:
                    d.in_effect_mps = 0.0
                elif d.nmt == NMT_OPERATIONAL:
                    d.actuate()
            if not self.started and all(d.state == "operation_enabled" for d in self.drives):
                self.started = self._fresh = True
            if self.mode == "sync":
                self._heartbeats()
            self._release_held(k)
            if self.attacker is not None:
                self.attacker.at_sync()

    def _wheel_cmd(self) -> np.ndarray:
        cmd = np.zeros(4)
        for d in self.drives:
            cmd[d.info.wheel_index] = d.in_effect_mps
        return cmd

    def _send_ft(self, wrench_base: np.ndarray, hands_off: bool) -> None:
        """Raw sensor-frame reading: base wrench rotated into the sensor, plus the bias."""
        yaw = self.cfg.can.ft_mount_yaw_rad
        c, s = math.cos(yaw), math.sin(yaw)
        fx, fy, tz = (float(v) for v in wrench_base)
        raw = np.array([c * fx + s * fy, -s * fx + c * fy, 0.0, 0.0, 0.0, tz]) + self.ft_bias
        if hands_off:  # before the walk: only the sensor's noise on its bias (what a tare averages)
            sc = self.cfg.sensor
            sig = np.array([sc.ft_force_accuracy_n] * 3 + [sc.ft_torque_accuracy_nm] * 3) / 3.0
            raw = raw + self._rng.normal(0.0, 1.0, 6) * sig
        f_name, t_name, _ = self.ft_msgs
        fv = {"Fx": raw[0], "Fy": raw[1], "Fz": raw[2]}
        tv = {"Tx": raw[3], "Ty": raw[4], "Tz": raw[5]}
        sat = self.codec.saturated(f_name, fv) or self.codec.saturated(t_name, tv)
        counter = self.port.next_counter(f_name)
        f_values = {**fv, "FT_Saturated": int(sat), "FT_Fault": 0}
        if self._tpdo_valid(self.ft, 0x1800):
            self._emit(f_name, f_values)
        if self._tpdo_valid(self.ft, 0x1801):
            self._emit(t_name, tv)
        if self.attacker is not None:
            self.attacker.after_ft(counter, f_values)

    def _heartbeats(self) -> None:
        """Every powered node's heartbeat at its producer time 0x1017 (0: none)."""
        now = self._now()
        for n in self.nodes:
            period_s = self._od(n, 0x1017) / 1000.0
            if not n.powered or period_s <= 0.0:
                continue
            if now + 1e-9 >= n.hb_next:
                n.hb_next = max(n.hb_next + period_s, now - period_s)
                self._emit(n.heartbeat, {"NMTState": n.nmt})

    def press(self, pressed: bool = True, corrupt_crc: bool = False) -> None:
        """The operator's e-stop button: its frame (optionally with a bad CRC)."""
        if self.estop is None:
            return
        name = self.codec.node_msg(self.estop.info, "EMCY")
        data = bytearray(
            self.port.payload(
                name,
                {"ErrorCode": 0x9000 if pressed else 0, "ErrorRegister": int(pressed), "EStop_Pressed": int(pressed)},
            )
        )
        if corrupt_crc:
            data[self.codec.specs[name].crc_index] ^= 0x5A
        self._tx(name, bytes(data))

    # -- frames out, through the fault injection -----------------------------------------------
    def _emit(self, name: str, values: dict[str, Any]) -> None:
        f = self.faults
        sender = self._sender.get(name)
        if sender in f.silent or (sender in self._node_of and not self._node_of[sender].powered):
            return
        data = bytearray(self.port.payload(name, values))
        if name in f.frozen:
            data = bytearray(self._frozen.setdefault(name, bytes(data)))
        left = f.corrupt.get(name, 0)
        if left:
            spec = self.codec.specs[name]
            data[spec.crc_index if spec.e2e else 0] ^= 0x5A
            f.corrupt[name] = left - 1 if left > 0 else -1
        if not self.ft_e2e and name in self.ft_msgs[:2]:  # a stock sensor: the mapped payload only
            data = data[: self.codec.specs[name].message.get_signal_by_name("E2E_Counter").start // 8]
        every = f.drop_every.get(name, 0)
        if every:
            n = self._count[name] = self._count.get(name, 0) + 1
            if n % every == 0:
                return
        if f.hold_cycles.get(name, 0) > 0:
            self._held.setdefault(name, []).append(bytes(data))
            self._held_since.setdefault(name, self.syncs)
            return
        self._tx(name, bytes(data))

    def _tx(self, name: str, data: bytes) -> None:
        """Send a frame as the node (the SYNC handshake notes what each answer contained)."""
        if self.port.send_raw(name, data) and self._sent_now is not None:
            self._sent_now.add(name)

    def _release_held(self, k: int) -> None:
        """Release each held stream in a burst of ``n`` frames, counted from its first held frame (so the
        phase of the bursts does not depend on how many SYNCs the start-up took)."""
        for name, frames in self._held.items():
            n = self.faults.hold_cycles.get(name, 0)
            if frames and (n <= 0 or k - self._held_since.get(name, k) >= n - 1):
                for data in frames:
                    self._tx(name, data)
                frames.clear()
                self._held_since.pop(name, None)

    # -- free-running world ----------------------------------------------------------------------
    def _run_free(self) -> None:
        h = 1.0 / self.cfg.can.sim_rate_hz
        pacer = Pacer(h)
        pacer.start()
        while not self._stop.is_set():
            pacer.wait()
            with self.lock:
                self._check_master()
                if self.started:
                    self.world.advance(self._wheel_cmd(), h)
                self._heartbeats()


def node_factory(
    cfg: WalkerConfig, scenario: Scenario, seed: int | None = None, ft_bias: tuple[float, ...] | None = None
) -> Callable[[can.BusABC, Codec, str], SimCanNode]:
    """A ``factory(bus, codec, mode)`` for :func:`hw.connect.make_can_backend`."""

    def build(bus: can.BusABC, codec: Codec, mode: str) -> SimCanNode:
        return SimCanNode(bus, cfg, scenario, seed, codec=codec, mode=mode, ft_bias=ft_bias)

    return build


#: Longest wait for the simulated walker process to be on the bus [s] (its imports take ~0.6 s idle).
START_TIMEOUT_S = 20.0


class SimNodeProcess:
    """The simulated walker in a process of its own, on the other end of the controller's socket pair.

    What ``--realtime`` runs with no hardware named (issue #13): in the controller's process the
    node's plant, patient and frames shared one interpreter lock with the control thread, and the
    1 kHz loop could not keep its deadlines.  The child is ``python -m sim.walker_node --can
    socketpair:FD --mode free``, given the controller's configuration, scenario and seed (pickled
    on its stdin).  A second socket pair (the control channel) carries the node's ground truth
    after every SYNC it answers (for the cycle log and the fall metrics, as the in-process node's
    :meth:`SimCanNode.truth`) and ``reset`` the other way; closing it ends the child.

    The child ends when the control channel closes (:meth:`stop`, or this process dies: the kernel
    closes its ends), and its bus end then reads end-of-file on this side: a receive error, which
    the watchdogs turn into a safe stop if the walk is still on.

    Parameters
    ----------
    peer
        The node's end of the bus socket pair (:meth:`hw.adapter.SocketPairBus.pair`); handed to
        the child and closed here.
    cfg, scenario, seed, ft_bias
        As :class:`SimCanNode`.
    fifo_priority, cpu
        Real-time settings for the child (``SCHED_FIFO`` priority, CPU; 0 / -1: none).
    """

    mode = "free"

    def __init__(
        self,
        peer: socket.socket,
        cfg: WalkerConfig,
        scenario: Scenario,
        seed: int | None = None,
        ft_bias: tuple[float, ...] | None = None,
        fifo_priority: int = 0,
        cpu: int = -1,
    ) -> None:
        self._truth: dict[str, Any] | None = None
        self._ready = False
        self.closed = False
        self.summary: dict[str, Any] = {}
        self.exit_code: int | None = None
        ctl, child_ctl = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._ctl = ctl
        root = str(Path(__file__).resolve().parent.parent)
        cmd = [
            sys.executable,
            "-c",
            "import sys; sys.path.insert(0, sys.argv.pop(1)); import sim.walker_node as m; sys.exit(m.main())",
            root,
            "--can",
            f"socketpair:{peer.fileno()}",
            "--control-fd",
            str(child_ctl.fileno()),
            "--setup-stdin",
            "--mode",
            "free",
            "--idle-s",
            "0",
            "--max-s",
            "86400",
        ]
        if fifo_priority > 0:
            cmd += ["--sched-fifo", str(fifo_priority)]
        if cpu >= 0:
            cmd += ["--cpu", str(cpu)]
        try:
            self.proc = subprocess.Popen(
                cmd,
                env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},  # its products are small (hw.realtime)
                pass_fds=(peer.fileno(), child_ctl.fileno()),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                close_fds=True,
                start_new_session=True,  # a Ctrl-C is the controller's to handle (its stop needs the node)
            )
        except BaseException:
            ctl.close()
            raise
        finally:
            child_ctl.close()
            peer.close()
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write(pickle.dumps((cfg, scenario, seed, ft_bias)))
            self.proc.stdin.close()
        except (OSError, ValueError):
            pass  # the child is already gone: the master reports the silent nodes
        self.proc.stdin = None  # closed: communicate() must not flush it

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Wait until the child's walker is on the bus (its ``ready`` line), so the master's boot
        timeout starts with nodes that can answer, not with a child still importing.

        Raises
        ------
        HardwareError
            When the child ends or is not ready within ``timeout_s`` (it is stopped first).
        """
        if self._ready:
            return
        out = self.proc.stdout
        assert out is not None
        deadline = time.monotonic() + timeout_s
        line = b""
        while time.monotonic() < deadline:
            ready, _, _ = select.select([out], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                break
            line = out.readline()
            if not line or b'"ready"' in line:
                break
        if b'"ready"' in line:
            self._ready = True
            return
        try:  # its stdout closed: it is ending (its exit code may take a moment to be seen)
            code = self.proc.wait(timeout=5.0) if not line else self.proc.poll()
        except subprocess.TimeoutExpired:
            code = None
        self.stop(timeout_s=0.5)
        raise HardwareError(
            "the simulated walker process "
            + (
                f"ended with exit code {code} before it was ready"
                if code is not None
                else f"was not ready within {timeout_s:.0f} s"
            )
            + " (its error is above, on stderr)"
        )

    def reset(self) -> None:
        """Power-cycle the child's walker (world back to its start, every node boots again)."""
        try:
            self._ctl.send(b"reset", socket.MSG_DONTWAIT)
        except OSError:
            pass

    def truth(self) -> dict[str, Any] | None:
        """The child's ground truth at the last SYNC it answered (None before the first)."""
        latest = None
        while True:
            try:
                raw = self._ctl.recv(65536, socket.MSG_DONTWAIT)
            except OSError:  # nothing new (BlockingIOError), or the channel is gone
                break
            if not raw:
                break
            latest = raw
        if latest is not None:
            try:
                self._truth = marshal.loads(latest)
            except (ValueError, EOFError, TypeError):
                pass
        return self._truth

    def stop(self, timeout_s: float = 3.0) -> None:
        """End the child (close the control channel; terminate, then kill, if it lingers); idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            self._ctl.close()
        finally:
            try:
                out, _ = self.proc.communicate(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    out, _ = self.proc.communicate(timeout=1.0)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    out, _ = self.proc.communicate()
            self.exit_code = self.proc.returncode
            for line in reversed((out or b"").decode(errors="replace").splitlines()):
                if line.startswith("{") and '"ready"' not in line:
                    try:
                        self.summary = json.loads(line)
                    except ValueError:
                        pass
                    break


def process_factory(
    cfg: WalkerConfig,
    scenario: Scenario,
    seed: int | None = None,
    ft_bias: tuple[float, ...] | None = None,
) -> Callable[[socket.socket, int, int], SimNodeProcess]:
    """A ``factory(peer, fifo_priority, cpu)`` for :func:`hw.connect.make_can_backend`'s node process."""

    def build(peer: socket.socket, fifo_priority: int, cpu: int) -> SimNodeProcess:
        return SimNodeProcess(peer, cfg, scenario, seed, ft_bias, fifo_priority, cpu)

    return build


# -- the simulated walker in a process of its own ------------------------------------------------------
def _at(text: str, what: str) -> tuple[str, float]:
    """``NAME@SECONDS`` (seconds of walking)."""
    name, sep, t = text.partition("@")
    try:
        t_s = float(t)
    except ValueError:
        t_s = math.nan
    if not sep or not name or not math.isfinite(t_s) or t_s < 0:
        print(f"error: {what} {text!r}: expected NAME@SECONDS (seconds of walking, >= 0)", file=sys.stderr)
        raise SystemExit(2)
    return name, t_s


def _truth_sender(node: SimCanNode, ctl: socket.socket) -> Callable[[], None]:
    """After each SYNC answer: the world's truth to the controller (dropped when it is not reading)."""

    def send() -> None:
        try:
            ctl.send(marshal.dumps(node.world.truth()), socket.MSG_DONTWAIT)
        except (OSError, ValueError):
            pass

    return send


def _control(node: SimCanNode, ctl: socket.socket) -> bool:
    """Serve the control channel; False once the controller closed it."""
    while True:
        try:
            msg = ctl.recv(64, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return True
        except OSError:
            return False
        if not msg:
            return False
        if msg == b"reset":
            node.reset()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim.walker_node",
        description="the simulated walker (4 CiA 402 drives, F/T sensor, e-stop) as a CAN node in its own process",
    )
    p.add_argument(
        "--can",
        required=True,
        metavar="INTERFACE:CHANNEL",
        help="python-can bus, e.g. udp_multicast:239.74.163.2 (processes on one machine; loopback only "
        "unless --can-opt hop_limit=N), socketcan:vcan0",
    )
    p.add_argument("--can-opt", action="append", metavar="KEY=VALUE", help="extra python-can bus argument (port=...)")
    p.add_argument("--config", type=Path, help="walker TOML config (control rate, sensors, plant)")
    p.add_argument("--scenario", type=Path, help="scenario TOML (default: the shipped 'default')")
    p.add_argument("--seed", type=int, help="noise seed (default: the scenario's)")
    p.add_argument(
        "--mode",
        choices=("sync", "free"),
        default="sync",
        help="'sync': the world advances one period per SYNC (deterministic); 'free': on the wall clock "
        "(use with the controller's --realtime)",
    )
    p.add_argument(
        "--boot-delay",
        type=float,
        default=0.0,
        metavar="S",
        help="every node powers on S seconds after the first frame from the controller (late boot)",
    )
    p.add_argument(
        "--reset-at",
        action="append",
        default=[],
        metavar="NODE@S",
        help="NODE (e.g. DRIVE2) resets on its own after S seconds of walking",
    )
    p.add_argument(
        "--attack",
        action="append",
        default=[],
        metavar="KIND@S",
        help="from S seconds of walking a second sender: ft_copy (F/T frames with the genuine counter + 1 "
        "and a 60 N push) or rpdo (Drive1_RPDO1 under the controller's id)",
    )
    p.add_argument(
        "--silent-at", action="append", default=[], metavar="NODE@S", help="NODE goes silent after S s of walking"
    )
    p.add_argument("--stock-ft", action="store_true", help="a stock F/T sensor: no E2E bytes in its TPDOs")
    p.add_argument(
        "--setup-stdin",
        action="store_true",
        help="read the pickled (config, scenario, seed, ft_bias) on stdin (the controller's own child; not for users)",
    )
    p.add_argument(
        "--control-fd",
        type=int,
        default=-1,
        metavar="FD",
        help="control channel (a socket end) from the controller: truth out, 'reset' in; its close ends the node",
    )
    p.add_argument("--sched-fifo", type=int, default=0, metavar="P", help="SCHED_FIFO priority for the node (0: none)")
    p.add_argument("--cpu", type=int, default=-1, metavar="N", help="pin the node to this CPU (-1: no pinning)")
    p.add_argument("--max-s", type=float, default=120.0, help="exit after this many seconds whatever happens")
    p.add_argument(
        "--idle-s",
        type=float,
        default=0.5,
        help="exit this long after every drive was NMT-stopped following a walk (0: never)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the simulated walker until the controller stops it, a signal, or ``--max-s``; print one JSON line."""
    from hw.bus import open_bus, parse_options, resolve_bus
    from sim.scenario import load_scenario, shipped
    from walker_qp.config import load_config, merge
    from walker_qp.errors import WalkerError

    args = build_parser().parse_args(argv)
    resets = [_at(t, "--reset-at") for t in args.reset_at]
    attacks = [_at(t, "--attack") for t in args.attack]
    silents = [_at(t, "--silent-at") for t in args.silent_at]
    for kind, _ in attacks:
        if kind not in ("ft_copy", "rpdo"):
            print(f"error: --attack {kind!r}: ft_copy or rpdo", file=sys.stderr)
            return 2
    if not (
        math.isfinite(args.boot_delay)
        and 0 <= args.boot_delay <= 60
        and math.isfinite(args.max_s)
        and 0 < args.max_s <= 86400
    ):
        print("error: --boot-delay must be in [0, 60] s and --max-s in (0, 86400] s", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.set())
    node = None
    ctl = None
    ft_bias = None
    try:
        if args.control_fd >= 0:
            ctl = socket.socket(fileno=args.control_fd)
        if args.sched_fifo or args.cpu >= 0:  # before any thread starts: the node's threads inherit it
            from hw.realtime import configure_realtime

            configure_realtime(args.sched_fifo, args.cpu)
        if args.setup_stdin:  # the controller's own child: its configuration, not a file's
            cfg, scenario, seed, ft_bias = pickle.load(sys.stdin.buffer)
            args.seed = seed
        else:
            scenario = load_scenario(args.scenario) if args.scenario else shipped("default")
            cfg = load_config(args.config)
            if scenario.controller:
                cfg = merge(cfg, scenario.controller)
        options = parse_options(args.can_opt)
        spec = resolve_bus(args.can, cfg.can, None, options)
        if spec is None:
            raise WalkerError(f"--can {args.can!r}: the walker node needs a bus")
        codec = Codec(cfg.can.dbc_path or None)
        for name, _ in [*resets, *silents]:
            if name not in codec.nodes or name == codec.controller.name:
                raise WalkerError(
                    f"unknown node {name!r}; known: {', '.join(n for n in codec.nodes if n != codec.controller.name)}"
                )
        bus = open_bus(spec)
        try:
            node = SimCanNode(
                bus,
                cfg,
                scenario,
                args.seed,
                codec=codec,
                mode=args.mode,
                ft_e2e=not args.stock_ft,
                powered=args.boot_delay <= 0,
                ft_bias=ft_bias,
            )
        except BaseException:
            bus.shutdown()
            raise
        if ctl is not None:
            node.after_sync = _truth_sender(node, ctl)
        if attacks:
            node.attacker = Attacker(open_bus(spec), codec)
        node.start()
        # the objects of the set-up (imports, the world) out of the collector's scans: a full collection over
        # them stalled the node's SYNC answers for ~1 ms about once a second (late frames at 1 kHz, issue #13)
        gc.collect()
        gc.freeze()
        if args.sched_fifo > 1:  # the receive thread (SYNC answers) above the world thread and this one
            from hw.realtime import demote_helpers

            rx = next((t for t in threading.enumerate() if t.name.startswith("Notifier for bus")), None)
            if rx is not None:
                demote_helpers(rx)
    except WalkerError as e:
        print(f"error: {e}", file=sys.stderr)
        if node is not None:
            node.stop()
        return 2
    t0 = time.monotonic()
    print(json.dumps({"ready": True, "can": spec.label}), flush=True)
    walked = stopped_at = heard = None
    try:
        while not stop.wait(0.002):
            now = time.monotonic()
            if now - t0 > args.max_s:
                break
            if ctl is not None and not _control(node, ctl):
                break  # the controller closed the channel (or died): power off
            if heard is None and node.receiver.received > 0:
                heard = now  # the controller is up: the late boot counts from here
            if not node.drives[0].powered and heard is not None and now - heard >= args.boot_delay:
                node.power_on()
            if node.started:
                walked = True
                t_walk = node.walk_time_s()
                for name, t in list(resets):
                    if t_walk >= t:
                        node.reboot(name)
                        resets.remove((name, t))
                for name, t in list(silents):
                    if t_walk >= t:
                        node.faults.silent.add(name)
                        silents.remove((name, t))
                for kind, t in list(attacks):
                    if t_walk >= t and node.attacker is not None:
                        node.attacker.kind = kind
                        attacks.remove((kind, t))
            if walked and args.idle_s > 0 and all(d.nmt == NMT_STOPPED for d in node.drives):
                stopped_at = stopped_at or now
                if now - stopped_at >= args.idle_s:
                    break
    finally:
        node.stop()
        if ctl is not None:
            ctl.close()
    print(
        json.dumps(
            {
                "nmt_starts": node.nmt_starts,
                "reboots": node.reboots,
                "syncs": node.syncs,
                "walk_s": round(node.walk_time_s(), 4),
                "rx_errors": node.receiver.exceptions[:5],
                "handler_errors": node.receiver.handler_errors,
                "attack_frames": node.attacker.sent if node.attacker else 0,
                "final_nmt": {n.info.name: n.nmt for n in node.nodes},
                "sdo_configured": {n.info.name: node.sdo.value(n.info.node_id, 0x1017) for n in node.nodes},
            }
        ),
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
