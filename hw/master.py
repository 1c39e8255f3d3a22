"""The CANopen master: start-up (NMT, SDO configuration, CiA 402 enable, F/T tare) and the stop sequence.

Start-up, as a CiA 302-style master does it (:meth:`Master.start`):

1. NMT *reset communication* to every required node: each answers with its
   boot-up message (a node not yet powered sends its own when it comes up);
2. on every boot-up message from a required node, while the deadline
   ``can.boot_timeout_s`` runs: the node's SDO writes (:mod:`hw.nodes`:
   heartbeat producer time, mode of operation, PDO mapping...) with the
   ``canopen`` SDO client, then NMT *start* -- so drives that boot late, inside
   the boot timeout, come up too; a node that resets during start-up is simply
   configured and started again;
3. optional F/T tare with the drives disabled;
4. the CiA 402 enable sequence (shutdown -> switch on -> enable operation)
   until every drive reports 'operation enabled', every PDO arrives and every
   required heartbeat has been heard.

During the run the master sends nothing but the cycle's frames.  A node that
resets mid-run is a fault (its boot-up message, :mod:`hw.watchdog`): the walker
is brought to rest and the node is left pre-operational -- its SDO
configuration is gone with the reset, and a drive that rebooted on its own
(brown-out, watchdog) is not re-energised under a patient's hands.  It is
configured and started again at the next start, after the operator restarts.

Exit (:meth:`Master.stop`): a ramp from the last command to rest within
``control.decel_mps2``, ``can.stop_cycles`` cycles of zero velocity with the
halt bit, NMT stop to every node, and SYNCs until their heartbeats say
'stopped' (at most two heartbeat periods).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from hw.adapter import NodeInfo
from hw.cia import (
    CW_ENABLE_OPERATION,
    CW_HALT,
    CW_SHUTDOWN,
    NMT_NAMES,
    NMT_OPERATIONAL,
    NMT_RESET_COMM,
    NMT_START,
    NMT_STOP,
    NMT_STOPPED,
    next_controlword,
)
from hw.nodes import NodeConfig
from hw.sdo import SdoLink, SdoTimeoutError
from walker_qp.errors import HardwareError

if TYPE_CHECKING:
    from hw.backend import CanBackend


class Master:
    """NMT master and SDO client of one :class:`hw.backend.CanBackend`.

    Parameters
    ----------
    backend
        The backend whose cycle (RPDOs, status, SYNC, wait) the start-up and stop run on.
    nodes
        The required nodes (drives, F/T sensor, the e-stop when supervised).
    configs
        Node name -> its SDO configuration (nodes without one are only started).
    """

    def __init__(self, backend: CanBackend, nodes: list[NodeInfo], configs: dict[str, NodeConfig]) -> None:
        self.b = backend
        self.nodes = nodes
        self.configs = configs
        self.sdo = SdoLink(backend.port, timeout_s=max(0.05, min(0.3, backend.c.boot_timeout_s / 8)))
        self.hb = {n.name: backend.codec.node_msg(n, "Heartbeat") for n in nodes}
        self.started_boot: dict[str, int] = {}
        self.starts: dict[str, int] = {}
        self.nmt_sent = False
        self.stopped_nodes: list[str] = []
        self.stop_ramp_cycles = 0
        self.sdo_retries = 0
        self.last_sdo_error = ""
        self.waiting_for: list[str] = []  # the enable phase's unmet conditions, last cycle (failure())

    # -- start-up -----------------------------------------------------------------------------------
    def start(self) -> dict[str, Any]:
        """Bring every node up; the start-up figures.

        Raises
        ------
        HardwareError
            A node that does not boot, refuses its SDO configuration, or a drive
            that does not enable within ``can.boot_timeout_s`` (the message names
            each node's state).
        """
        b = self.b
        deadline = time.monotonic() + b.c.boot_timeout_s
        t0 = time.monotonic()
        self.started_boot = {}
        self.waiting_for = []
        self._boot0 = {n.name: b.receiver.latest[self.hb[n.name]].bootups for n in self.nodes}
        self.nmt_sent = True
        for n in self.nodes:
            self.sdo.nmt(NMT_RESET_COMM, n.node_id)
        first_sync = b._syncs
        n_drives = len(b.rpdo1)
        while len(self.started_boot) < len(self.nodes):
            self.waiting_for = [f"{n.name} boot-up" for n in self.nodes if n.name not in self.started_boot]
            if time.monotonic() >= deadline:
                raise HardwareError(self.failure())
            self._serve_bootups()
            b._send_drives([CW_SHUTDOWN] * n_drives, np.zeros(n_drives))
            b._send_status("normal", False, False, 0)
            b._sync_and_wait(b._rx_timeout(startup=True))
        up_s = time.monotonic() - t0
        if b.c.ft_tare_cycles > 0:
            self._tare(deadline)
        while True:
            self._serve_bootups()
            states = [b._drive_state(i) for i in range(n_drives)]
            self.waiting_for = self._unmet(states)
            if not self.waiting_for:
                break
            if time.monotonic() >= deadline:
                raise HardwareError(self.failure())
            b._send_drives([next_controlword(s) for s in states], np.zeros(n_drives))
            b._send_status("normal", False, False, 0)
            b._sync_and_wait(b._rx_timeout(startup=True))
        return {
            "boot_cycles": b._syncs - first_sync,
            "boot_nodes_up_s": round(up_s, 4),
            "sdo_writes": self.sdo.writes,
            "sdo_retries": self.sdo_retries,
            "nmt_starts": dict(self.starts),
        }

    def _unmet(self, states: list[str]) -> list[str]:
        """What the enable phase still waits for (empty: every node is up), each named for the operator."""
        b = self.b
        out = [f"{d.name} {s}" for d, s in zip(b.codec.drives, states, strict=True) if s != "operation_enabled"]
        stale = [n for n in b.required if not b._arrived(n)]
        if stale:
            out.append(f"this cycle's {', '.join(stale)}")
        for name, h in self.hb.items():
            buf = b.receiver.latest[h]
            nmt = (buf.values or {}).get("NMTState")
            if buf.seq == 0:
                out.append(f"{name} heartbeat")
            elif nmt != NMT_OPERATIONAL:
                out.append(f"{name} heartbeat 'operational' (says {NMT_NAMES.get(int(nmt or 0), nmt)})")
        out += [f"{n.name} boot-up" for n in self.nodes if n.name not in self.started_boot]
        return out

    def _serve_bootups(self) -> None:
        """Configure and start every required node whose boot-up message arrived since it was last started."""
        for n in self.nodes:
            boots = self.b.receiver.latest[self.hb[n.name]].bootups
            if boots > self.started_boot.get(n.name, self._boot0[n.name]):
                cfg = self.configs.get(n.name)
                try:
                    for w in cfg.writes if cfg is not None else ():
                        self.sdo.download(n.node_id, w.index, w.sub, w.value, w.size)
                except (
                    SdoTimeoutError
                ) as e:  # no answer (yet): the whole configuration again next cycle, until the deadline
                    self.sdo_retries += 1
                    self.last_sdo_error = str(e)
                    continue
                self.sdo.nmt(NMT_START, n.node_id)
                self.started_boot[n.name] = boots
                self.starts[n.name] = self.starts.get(n.name, 0) + 1

    def _tare(self, deadline: float) -> None:
        """Average ``can.ft_tare_cycles`` F/T readings with the drives held disabled: the new offset."""
        b = self.b
        samples: list[list[float]] = []
        n = len(b.rpdo1)
        while len(samples) < b.c.ft_tare_cycles and time.monotonic() < deadline:
            b._send_drives([CW_SHUTDOWN] * n, np.zeros(n))
            b._send_status("normal", False, False, 0)
            b._sync_and_wait(b._rx_timeout(startup=True))
            if b._fresh([b.ft1, b.ft2]):
                f, t = b.receiver.latest[b.ft1].values, b.receiver.latest[b.ft2].values
                assert f is not None and t is not None
                samples.append([f["Fx"], f["Fy"], f["Fz"], t["Tx"], t["Ty"], t["Tz"]])
        if len(samples) < b.c.ft_tare_cycles:
            raise HardwareError(
                f"F/T tare: only {len(samples)} of {b.c.ft_tare_cycles} readings from the sensor "
                f"(node {b.codec.ft.node_id}) within can.boot_timeout_s"
            )
        b.offset = np.mean(np.asarray(samples), axis=0)
        b.boot["ft_tare"] = b.offset.tolist()

    def failure(self) -> str:
        """The start-up failure sentence: every node's state."""
        b = self.b
        cdc = b.codec
        parts = []
        for i, d in enumerate(cdc.drives):
            hb = b.receiver.latest[self.hb[d.name]]
            booted = "" if d.name in self.started_boot else ", no boot-up message"
            parts.append(
                f"drive node {d.node_id} ({d.name}): {b._drive_state(i)}"
                f"{'' if hb.seq > 0 else ', no heartbeat'}{booted if hb.seq > 0 else ''}"
            )
        ft_seen = b.receiver.latest[b.ft1].values is not None
        parts.append(f"F/T sensor node {cdc.ft.node_id}: {'answering' if ft_seen else 'no answer'}")
        if cdc.estop is not None and cdc.estop.name in self.hb:
            seen = b.receiver.latest[self.hb[cdc.estop.name]].seq > 0
            parts.append(f"e-stop node {cdc.estop.node_id}: {'heartbeat' if seen else 'no heartbeat'}")
        bus = b.port.bus_state()
        err = f"; bus {bus}" if bus != "active" else ""
        if self.last_sdo_error:
            err += f"; {self.sdo_retries} SDO configuration(s) not answered (last: {self.last_sdo_error})"
        if b.port.tx_errors:
            err += f"; {b.port.tx_errors} failed sends ({b.port.last_tx_error})"
        if self.waiting_for:
            err += f"; still waiting for: {'; '.join(self.waiting_for)}"
        if b.pacer is not None and b.pacer.late_cycles:
            err += f"; {b.pacer.late_cycles} of {b.pacer.cycles} SYNCs sent late"
        return (
            f"CAN start-up failed within {b.c.boot_timeout_s:.1f} s on {b.label}{err}: "
            + "; ".join(parts)
            + ". Check power, wiring and termination (120 ohm at both ends), the bitrate and the node ids "
            "(docs/hardware.md)."
        )

    # -- exit ----------------------------------------------------------------------------------------
    def stop(self) -> None:
        """Ramp to rest, halt for ``can.stop_cycles``, NMT stop, confirm by heartbeat."""
        b = self.b
        n = len(b.rpdo1)
        last = b._last_cmd
        w = np.zeros(n) if last is None else np.asarray(last.wheel_velocities_mps, dtype=float)
        if w.shape != (n,) or not np.all(np.isfinite(w)):
            w = np.zeros(n)
        v = np.zeros(3) if last is None else np.asarray(last.velocity_base, dtype=float)
        ref = max(float(np.max(np.abs(w), initial=0.0)), float(np.hypot(v[0], v[1])) if np.all(np.isfinite(v)) else 0.0)
        step = b.cfg.control.decel_mps2 * b.dt_s
        ramp = math.ceil(ref / step) if ref > 0 else 0
        state = last.state if last is not None else "normal"
        bits = last.fault_bits if last is not None else 0
        for k in range(1, ramp + 1):
            b._cycle += 1
            b._send_drives([CW_ENABLE_OPERATION] * n, w * max(0.0, 1.0 - k * step / ref))
            b._send_status(state, False, True, bits)
            b._sync_and_wait()
        for _ in range(b.c.stop_cycles):
            b._cycle += 1
            b._send_drives([CW_HALT] * n, np.zeros(n))
            b._send_status(state, False, True, bits)
            b._sync_and_wait()
        seq = {h: b.receiver.latest[h].seq for h in self.hb.values()}
        for node in self.nodes:
            self.sdo.nmt(NMT_STOP, node.node_id)
        b.port.send("Controller_Heartbeat", {"NMTState": NMT_STOPPED})
        self.stop_ramp_cycles = ramp
        self.stopped_nodes = self._confirm_stopped(seq)

    def _confirm_stopped(self, seq: dict[str, int]) -> list[str]:
        """Keep the SYNC going until every node's heartbeat says 'stopped' (at most two heartbeat periods)."""
        b = self.b
        hb_ms = max(b.codec.specs[h].cycle_time_ms or 100 for h in self.hb.values())
        limit = math.ceil(2.0 * hb_ms / 1000.0 / b.dt_s) + 2
        pending = set(self.hb.values())
        tx0 = b.port.tx_errors
        for _ in range(limit):
            for h in list(pending):
                buf = b.receiver.latest[h]
                if buf.seq > seq[h] and buf.values is not None and int(buf.values["NMTState"]) == NMT_STOPPED:
                    pending.discard(h)
            if not pending or b.port.tx_errors > tx0 + 50:
                break
            b.receiver.expect(list(pending))
            if b.pacer is not None:
                b.pacer.wait()
            b._syncs += 1
            b._vtime = b._syncs * b.dt_s
            b.port.send("SYNC")
            b.receiver.wait(0.002 if not b.realtime else 0.5 * b.dt_s)
        return sorted(set(self.hb.values()) - pending)
