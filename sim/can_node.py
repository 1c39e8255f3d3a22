"""The simulated walker as a CAN bus node: four CiA 402 drives and the F/T sensor.

:class:`SimCanNode` listens to the controller's frames on any python-can bus
and answers with the frames the hardware would send, every one encoded by
:mod:`hw.adapter` from the DBC:

* NMT: boot-up message on start, ``Start`` / ``Stop`` / ``Enter pre-operational``
  / ``Reset``; PDOs only in 'operational', heartbeats in every state.
* Drives (CiA 402 profile velocity mode): the controlword state machine
  (shutdown -> switch on -> enable operation, quick stop, halt, fault reset);
  a heartbeat consumer on the controller: silent for ``can.heartbeat_timeout_s``
  -> quick stop and EMCY 0x8130, as a drive configured per the README does;
  RPDOs are synchronous -- a command received during a period is actuated at
  the next SYNC, as transmission type 0-240 prescribes; at each SYNC the drive
  samples its encoder and sends TPDO1 (statusword, position) and, every n-th
  SYNC (DBC ``WQ_SyncDivisor``), TPDO2 (velocity).
* F/T sensor: raw forces and torques in the sensor frame, plus a bias, at each
  SYNC, saturated to the DBC range (with the ``FT_Saturated`` flag).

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
frames held back and released in bursts, a drive that trips into fault.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from hw.adapter import (
    CW_FAULT_RESET,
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
    CanPort,
    Codec,
    NodeInfo,
    Receiver,
)
from hw.realtime import Pacer
from sim.backend import SimWorld
from sim.scenario import Scenario
from walker_qp.config import WalkerConfig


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


@dataclass
class _Drive:
    info: NodeInfo
    tpdo1: str
    tpdo2: str
    rpdo1: str
    emcy: str
    heartbeat: str
    nmt: int = NMT_PREOPERATIONAL
    state: str = "switch_on_disabled"
    controlword: int = 0
    target_mps: float = 0.0
    in_effect_mps: float = 0.0
    last_cw: int = 0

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
        elif cw & 0x8F == 0x0F:  # enable operation
            if s in ("switched_on", "quick_stop_active"):
                s = "operation_enabled"
            elif s == "ready_to_switch_on":
                s = "switched_on"  # one transition per SYNC
        self.state, self.last_cw = s, cw
        halted = bool(cw & 0x0100)
        self.in_effect_mps = self.target_mps if s == "operation_enabled" and not halted else 0.0


class SimCanNode:
    """The simulated walker's drives and F/T sensor on one bus.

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
    """

    def __init__(self, bus: can.BusABC, cfg: WalkerConfig, scenario: Scenario, seed: int | None = None,
                 codec: Codec | None = None, mode: str = "sync", ft_bias: tuple[float, ...] | None = None) -> None:
        if mode not in ("sync", "free"):
            raise ValueError(f"mode must be 'sync' or 'free', got {mode!r}")
        self.cfg, self.mode = cfg, mode
        self.codec = codec or Codec(cfg.can.dbc_path or None)
        self.world = SimWorld(cfg, scenario, seed)
        self.dt_s = cfg.dt_s
        self.faults = NodeFaults()
        self.ft_bias = np.zeros(6) if ft_bias is None else np.asarray(ft_bias, dtype=float)
        c = self.codec
        self.drives = [_Drive(d, c.drive_msg(d, "TPDO1"), c.drive_msg(d, "TPDO2"), c.drive_msg(d, "RPDO1"),
                              c.drive_msg(d, "EMCY"), c.drive_msg(d, "Heartbeat")) for d in c.drives]
        self.ft = c.ft
        self.ft_msgs = (c.node_msg(c.ft, "TPDO1"), c.node_msg(c.ft, "TPDO2"), c.node_msg(c.ft, "Heartbeat"))
        self.ft_nmt = NMT_PREOPERATIONAL
        self._node_of = {d.info.name: d for d in self.drives}
        self._sender = {name: spec.sender for name, spec in c.specs.items()}
        ctrl = c.controller.name
        accept = [name for name, spec in c.specs.items() if spec.sender == ctrl]
        handlers: dict[str, Callable[[dict[str, float], float], None]] = {
            "SYNC": self._on_sync, "NMT": self._on_nmt, c.node_msg(c.controller, "Heartbeat"): self._on_master_heartbeat}
        for d in self.drives:
            handlers[d.rpdo1] = self._rpdo_handler(d)
        self.receiver = Receiver(c, accept, time.monotonic, cfg.can.e2e_max_delta_counter, handlers=handlers)
        self.port = CanPort(bus, c, self.receiver, tx_timeout_s=cfg.can.tx_timeout_s)
        hb_ms = c.specs[self.drives[0].heartbeat].cycle_time_ms or 100
        self.heartbeat_period_s = hb_ms / 1000.0
        self._hb_every = max(1, round(self.heartbeat_period_s / self.dt_s))
        self._tpdo2_every = max(1, c.specs[self.drives[0].tpdo2].sync_divisor or 1)
        self.lock = threading.RLock()
        self._rng = np.random.default_rng(12345 if seed is None else seed + 7919)
        self._frozen: dict[str, bytes] = {}
        self._count: dict[str, int] = {}
        self._held: dict[str, list[bytes]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.syncs = 0
        self.started = False
        self._fresh = False
        self.closed = False
        self._running = False
        self.master_timeout_s = cfg.can.heartbeat_timeout_s  # the drives' heartbeat consumer time (0x1016)
        self._master_seen = math.nan

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Power on: start listening, send the boot-up messages, start the world thread (free mode)."""
        if self._running:
            return
        self._running = True
        self.port.start()
        with self.lock:
            self._boot()
        if self.mode == "free":
            self._thread = threading.Thread(target=self._run_free, name="walker_qp-sim-node", daemon=True)
            self._thread.start()

    def reset(self) -> None:
        """Power-cycle: the world back to its start, every node boots again."""
        with self.lock:
            self.world.reset()
            self.started = self._fresh = False
            self.syncs = 0
            self._master_seen = math.nan
            self._boot()

    def _boot(self) -> None:
        for d in self.drives:
            d.nmt, d.state, d.controlword, d.target_mps, d.in_effect_mps, d.last_cw = (
                NMT_PREOPERATIONAL, "switch_on_disabled", 0, 0.0, 0.0, 0)
        self.ft_nmt = NMT_PREOPERATIONAL
        for d in self.drives:
            self._emit(d.heartbeat, {"NMTState": NMT_BOOTUP})
        self._emit(self.ft_msgs[2], {"NMTState": NMT_BOOTUP})

    def stop(self) -> None:
        """Power off: stop the world thread and the notifier, shut the bus down (idempotent)."""
        if self.closed:
            return
        self.closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.port.close()

    def truth(self) -> dict[str, Any]:
        with self.lock:
            return self.world.truth()

    # -- frames in ---------------------------------------------------------------------------
    def _rpdo_handler(self, d: _Drive) -> Callable[[dict[str, float], float], None]:
        def on_rpdo(values: dict[str, float], _stamp: float) -> None:
            if d.nmt == NMT_OPERATIONAL and d.info.name not in self.faults.silent:
                d.controlword, d.target_mps = int(values["Controlword"]), float(values["TargetVelocity"])
        return on_rpdo

    def _on_nmt(self, values: dict[str, float], _stamp: float) -> None:
        cmd, target = int(values["NMT_Command"]), int(values["NMT_NodeId"])
        with self.lock:
            for d in self.drives:
                if target in (0, d.info.node_id):
                    d.nmt = self._nmt_next(d.nmt, cmd, d.heartbeat)
                    if d.nmt != NMT_OPERATIONAL:  # CiA 402 0x6007: communication loss -> stop the motor
                        d.in_effect_mps = d.target_mps = 0.0
                        if cmd in (NMT_RESET_NODE, NMT_RESET_COMM):
                            d.state, d.controlword, d.last_cw = "switch_on_disabled", 0, 0
            if target in (0, self.ft.node_id):
                self.ft_nmt = self._nmt_next(self.ft_nmt, cmd, self.ft_msgs[2])

    def _nmt_next(self, state: int, cmd: int, heartbeat: str) -> int:
        if cmd == NMT_START:
            return NMT_OPERATIONAL
        if cmd == NMT_STOP:
            return NMT_STOPPED
        if cmd == NMT_PREOP:
            return NMT_PREOPERATIONAL
        if cmd in (NMT_RESET_NODE, NMT_RESET_COMM):
            self._emit(heartbeat, {"NMTState": NMT_BOOTUP})
            return NMT_PREOPERATIONAL
        return state

    def _now(self) -> float:
        """The node's clock: SYNC count in sync mode, wall clock when free-running."""
        return self.syncs * self.dt_s if self.mode == "sync" else time.monotonic()

    def _on_master_heartbeat(self, _values: dict[str, float], _stamp: float) -> None:
        with self.lock:
            self._master_seen = self._now()

    def _check_master(self) -> None:
        """CiA 301 heartbeat consumer on the controller: silent too long -> quick stop (0x6007) and an EMCY."""
        if math.isnan(self._master_seen) or self._now() - self._master_seen <= self.master_timeout_s:
            return
        for d in self.drives:
            if d.state == "operation_enabled":
                d.state, d.in_effect_mps, d.target_mps = "quick_stop_active", 0.0, 0.0
                self._emit(d.emcy, {"ErrorCode": 0x8130, "ErrorRegister": 0x11, "ManufacturerError": 0})

    def _on_sync(self, _values: dict[str, float], _stamp: float) -> None:
        with self.lock:
            self.syncs += 1
            k = self.syncs
            self._check_master()
            for name in list(self.faults.trip):
                d = self._node_of.get(name)
                if d is not None and d.state != "fault":
                    d.state, d.in_effect_mps = "fault", 0.0
                    self._emit(d.emcy, {"ErrorCode": 0x8611, "ErrorRegister": 0x01, "ManufacturerError": 0})
            if self.started:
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
                if d.nmt != NMT_OPERATIONAL:
                    continue
                i = d.info.wheel_index
                self._emit(d.tpdo1, {"Statusword": STATUSWORD.get(d.state, 0), "PositionActual": float(positions[i])})
                if k % self._tpdo2_every == 0:
                    self._emit(d.tpdo2, {"VelocityActual": float(speeds[i])})
            if self.ft_nmt == NMT_OPERATIONAL:
                self._send_ft(wrench, hands_off)
            for d in self.drives:
                if d.info.name in self.faults.silent:
                    d.in_effect_mps = 0.0
                elif d.nmt == NMT_OPERATIONAL:
                    d.actuate()
            if not self.started and all(d.state == "operation_enabled" for d in self.drives):
                self.started = self._fresh = True
            if self.mode == "sync" and k % self._hb_every == 0:
                self._heartbeats()
            self._release_held(k)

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
        self._emit(f_name, {**fv, "FT_Saturated": int(sat), "FT_Fault": 0})
        self._emit(t_name, tv)

    def _heartbeats(self) -> None:
        for d in self.drives:
            self._emit(d.heartbeat, {"NMTState": d.nmt})
        self._emit(self.ft_msgs[2], {"NMTState": self.ft_nmt})

    # -- frames out, through the fault injection -----------------------------------------------
    def _emit(self, name: str, values: dict[str, Any]) -> None:
        f = self.faults
        if self._sender.get(name) in f.silent:
            return
        data = bytearray(self.port.payload(name, values))
        if name in f.frozen:
            data = bytearray(self._frozen.setdefault(name, bytes(data)))
        left = f.corrupt.get(name, 0)
        if left:
            spec = self.codec.specs[name]
            data[spec.crc_index if spec.e2e else 0] ^= 0x5A
            f.corrupt[name] = left - 1 if left > 0 else -1
        every = f.drop_every.get(name, 0)
        if every:
            n = self._count[name] = self._count.get(name, 0) + 1
            if n % every == 0:
                return
        if f.hold_cycles.get(name, 0) > 0:
            self._held.setdefault(name, []).append(bytes(data))
            return
        self.port.send_raw(name, bytes(data))

    def _release_held(self, k: int) -> None:
        for name, frames in self._held.items():
            n = self.faults.hold_cycles.get(name, 0)
            if frames and (n <= 0 or k % n == 0):
                for data in frames:
                    self.port.send_raw(name, data)
                frames.clear()

    # -- free-running world ----------------------------------------------------------------------
    def _run_free(self) -> None:
        h = 1.0 / self.cfg.can.sim_rate_hz
        pacer = Pacer(h)
        t_hb = pacer.start() + self.heartbeat_period_s
        while not self._stop.is_set():
            pacer.wait()
            with self.lock:
                self._check_master()
                if self.started:
                    self.world.advance(self._wheel_cmd(), h)
                if time.monotonic() >= t_hb:
                    t_hb += self.heartbeat_period_s
                    self._heartbeats()


def node_factory(cfg: WalkerConfig, scenario: Scenario, seed: int | None = None,
                 ft_bias: tuple[float, ...] | None = None) -> Callable[[can.BusABC, Codec, str], SimCanNode]:
    """A ``factory(bus, codec, mode)`` for :func:`hw.backend.make_can_backend`."""

    def build(bus: can.BusABC, codec: Codec, mode: str) -> SimCanNode:
        return SimCanNode(bus, cfg, scenario, seed, codec=codec, mode=mode, ft_bias=ft_bias)

    return build
