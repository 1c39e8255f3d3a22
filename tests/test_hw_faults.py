"""Every documented bus fault gives its fault name and a safe stop -- never an exception out of the loop."""

from __future__ import annotations

import math
from collections.abc import Callable

import can
import numpy as np
import pytest

from hw.adapter import CAN_ERR_BUSOFF, CanPort, Codec, Receiver
from hw.backend import CanBackend
from hw.watchdog import Watchdog
from sim.scenario import scenario_from_dict
from sim.walker_node import SimCanNode
from walker_qp.config import WalkerConfig, merge
from walker_qp.controller import FAULT_BITS, STOP_FAULTS, Controller, make_solver
from walker_qp.types import Command

CFG = merge(WalkerConfig(), {"qp": {"solve_deadline_us": 1e6}, "can": {"rx_timeout_s": 0.5}})
SCENARIO = scenario_from_dict({"seed": 5, "duration_s": 4.0, "subject": {"name": "S1"},
                               "segment": [{"kind": "straight", "duration_s": 4.0, "speed_mps": 0.4}]}, "walk")
CODEC = Codec()
BEFORE, AFTER = 200, 200  # fault at 1.0 s of walking; 1.0 s to come to rest


class Run:
    """One closed loop with a fault injected at cycle ``BEFORE``."""

    def __init__(self, backend: CanBackend, inject: Callable[[CanBackend], None], cfg: WalkerConfig = CFG) -> None:
        self.backend, self.node = backend, backend.node
        ctrl = Controller(cfg, make_solver(cfg))
        self.cmds, self.meas, self.speed = [], [], []
        meas = backend.reset()
        try:
            for k in range(BEFORE + AFTER):
                if k == BEFORE:
                    inject(backend)
                cmd = ctrl.step(meas)
                self.cmds.append(cmd)
                self.meas.append(meas)
                self.speed.append(float(np.hypot(*backend.truth()["walker_velocity_world"])))
                meas = backend.step(cmd)
        finally:
            backend.close()
        self.ctrl = ctrl
        self.report = backend.report()

    def first_stop(self) -> int:
        return next(k for k, c in enumerate(self.cmds) if c.stop)

    def check_safe_stop(self, fault: str, within_s: float, settled_mps: float = 0.05) -> None:
        """``fault`` reported, stop within ``within_s`` and held, decelerating within the bound, at rest at the end."""
        assert not any(c.stop for c in self.cmds[:BEFORE])
        assert self.speed[BEFORE] > 0.1  # it was walking
        k = self.first_stop()
        assert BEFORE <= k <= BEFORE + within_s / CFG.dt_s + 1, (k, self.report["fault_details"])
        assert all(c.stop for c in self.cmds[k:])  # latched: it stays at rest
        assert fault in self.ctrl.stats.faults and fault in self.report["faults_by_kind"]
        assert all(c.fault_bits & FAULT_BITS[fault] for c in self.cmds[k + 1:])
        u = np.array([c.velocity_base for c in self.cmds[k - 1:]])
        step = np.hypot(*np.diff(u[:, :2], axis=0).T)
        assert np.max(step) <= CFG.control.decel_mps2 * CFG.dt_s * (1 + 1e-6)  # deceleration bound
        assert np.all(np.abs([c.wheel_velocities_mps for c in self.cmds]) <= CFG.limits.wheel_speed_max_mps)
        assert np.hypot(*u[-1, :2]) < 1e-9 and max(self.speed[-20:]) < settled_mps  # eq 5.6 is underdamped


def virtual(channel: str, cfg: WalkerConfig = CFG) -> CanBackend:
    bus_c = can.Bus(interface="virtual", channel=channel)
    bus_n = can.Bus(interface="virtual", channel=channel)
    return CanBackend(cfg, bus_c, CODEC, SimCanNode(bus_n, cfg, SCENARIO, codec=CODEC))


def test_fault_names_are_controller_fault_bits():
    for f in ("stale", "drive_silent", "drive_fault", "estop", "bus_error", "masquerade", "estop_silent"):
        assert f in STOP_FAULTS and f in FAULT_BITS
    # bits 0-9 kept their places when masquerade (10) and estop_silent (11) got their own (issue #12)
    assert [FAULT_BITS[f].bit_length() - 1 for f in ("force_invalid", "estop", "masquerade", "estop_silent")] == [
        0, 9, 10, 11]
    assert len(set(FAULT_BITS.values())) == len(FAULT_BITS)
    assert "frame_invalid" in FAULT_BITS and "frame_invalid" not in STOP_FAULTS


def test_all_frames_of_the_sensor_dropped_is_stale():
    r = Run(virtual("drop"), lambda b: b.node.faults.drop_every.update({"FT_TPDO1": 1}))
    r.check_safe_stop("stale", CFG.control.stale_after_s + 2 * CFG.dt_s)
    assert r.report["frames_late"] > 0


def test_occasional_dropped_frames_are_counted_not_a_stop():
    r = Run(virtual("drop3"), lambda b: b.node.faults.drop_every.update({"Drive2_TPDO1": 3}))
    assert not any(c.stop for c in r.cmds)
    dropped = r.node._count["Drive2_TPDO1"] // 3
    assert dropped - 1 <= r.report["frames_dropped"] <= dropped  # E2E counter gaps (the last drop may have no successor)
    assert r.report["frames_late"] >= AFTER / 3 - 2 and r.report["frames_invalid"] == 0


def test_a_frame_one_cycle_late_is_a_counted_fault_not_a_stop():
    """A frame that misses its cycle's wait: the previous value is used (one cycle old), counted ``frame_late``."""
    r = Run(virtual("late1"), lambda b: b.node.faults.hold_cycles.update({"FT_TPDO2": 2}))  # every other cycle
    assert not any(c.stop for c in r.cmds)
    late = [k for k, m in enumerate(r.meas) if "frame_late" in m.faults]
    assert all(k >= BEFORE for k in late)  # none before the injection: the wait is on the node's answer
    assert AFTER / 2 - 2 <= len(late) <= AFTER / 2 + 1  # one cycle in two
    assert r.ctrl.stats.faults["frame_late"] == len(late)
    assert len(late) <= r.report["faults_by_kind"]["frame_late"] <= len(late) + 1  # + the measurement after the last step
    assert all(r.cmds[k].fault_bits & FAULT_BITS["frame_late"] for k in late)  # bit 13 of Controller_Status
    assert "FT_TPDO2 not arrived within the cycle's wait" in r.report["fault_details"]["frame_late"]
    assert r.report["frames_late"] >= len(late) and r.report["frames_invalid"] == 0  # (+ the exit ramp's cycles)


def test_late_frames_beyond_the_age_limit_are_stale():
    r = Run(virtual("late"), lambda b: b.node.faults.hold_cycles.update({"FT_TPDO2": 20}))  # 100 ms bursts
    r.check_safe_stop("stale", CFG.control.stale_after_s + 2 * CFG.dt_s)
    assert r.report["frames_late"] > 0 and r.report["frames_invalid"] == 0


def test_frozen_sensor_repeats_its_counter_and_goes_stale():
    r = Run(virtual("frozen"), lambda b: b.node.faults.frozen.add("FT_TPDO1"))
    r.check_safe_stop("stale", CFG.control.stale_after_s + 2 * CFG.dt_s)
    assert "frame_invalid" in r.ctrl.stats.faults and r.report["frames_invalid"] >= AFTER - 2
    assert r.backend.receiver.latest["FT_TPDO1"].e2e.counts["repeated"] >= AFTER - 2


def test_wrong_checksum_is_dropped_counted_and_goes_stale():
    r = Run(virtual("crc"), lambda b: b.node.faults.corrupt.update({"Drive2_TPDO1": -1}))
    r.check_safe_stop("stale", CFG.control.stale_after_s + 2 * CFG.dt_s)
    assert r.report["frames_invalid"] >= AFTER - 2 and "frame_invalid" in r.report["faults_by_kind"]


def test_one_wrong_checksum_is_one_invalid_frame_and_no_stop():
    r = Run(virtual("crc1"), lambda b: b.node.faults.corrupt.update({"FT_TPDO1": 1}))
    assert not any(c.stop for c in r.cmds)
    assert r.report["frames_invalid"] == 1 and r.ctrl.stats.faults == {"frame_invalid": 1}


def test_silent_drive_is_drive_silent():
    r = Run(virtual("silent"), lambda b: b.node.faults.silent.add("DRIVE3"))
    r.check_safe_stop("stale", CFG.control.stale_after_s + 2 * CFG.dt_s)  # its position goes stale first
    assert "drive_silent" in r.ctrl.stats.faults and "DRIVE3" in r.report["fault_details"]["drive_silent"]
    k = next(i for i, m in enumerate(r.meas) if "drive_silent" in m.faults)
    assert (k - BEFORE) * CFG.dt_s == pytest.approx(CFG.can.heartbeat_timeout_s, abs=0.11)  # heartbeat period 0.1 s


def test_drive_tripping_into_fault_is_drive_fault():
    r = Run(virtual("trip"), lambda b: b.node.faults.trip.add("DRIVE1"))
    r.check_safe_stop("drive_fault", 3 * CFG.dt_s)
    assert "0x8611" in r.report["fault_details"]["drive_fault"] or "fault" in r.report["fault_details"]["drive_fault"]


def test_lost_controller_heartbeat_quick_stops_the_drives(queue_bus_pair):
    a, b = queue_bus_pair
    backend = CanBackend(CFG, a, CODEC, SimCanNode(b, CFG, SCENARIO, codec=CODEC))
    r = Run(backend, lambda _: setattr(a, "drop", lambda m: m.arbitration_id == 0x720))
    # the drives stop on their own (quick stop, not the controller's ramp): the plant rings for ~2 s afterwards
    r.check_safe_stop("drive_fault", CFG.can.heartbeat_timeout_s + 0.1 + 3 * CFG.dt_s, settled_mps=0.1)
    assert "quick_stop_active" in r.report["fault_details"]["drive_fault"] or "0x8130" in r.report["fault_details"]["drive_fault"]


def _other_node(channel: str) -> CanPort:
    bus = can.Bus(interface="virtual", channel=channel)
    return CanPort(bus, CODEC, Receiver(CODEC, [], lambda: 0.0))


def test_bus_off_error_frame_is_bus_error():
    other = _other_node("busoff")
    try:
        r = Run(virtual("busoff"), lambda _: other.bus.send(
            can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8))))
    finally:
        other.close()
    r.check_safe_stop("bus_error", 2 * CFG.dt_s)
    assert "bus-off" in r.report["fault_details"]["bus_error"] and r.report["error_frames"] == 1


def test_operator_estop_frame_is_estop():
    other = _other_node("estop")
    try:
        r = Run(virtual("estop"), lambda _: other.send("Operator_EStop", {"ErrorCode": 0x9000, "ErrorRegister": 1,
                                                                           "EStop_Pressed": 1}))
    finally:
        other.close()
    r.check_safe_stop("estop", 2 * CFG.dt_s)
    sent = r.backend.port.sent
    assert sent > 0 and r.backend._estop_bits & FAULT_BITS["estop"]


def test_failing_sends_and_error_state_are_bus_error_and_never_raise(queue_bus_pair):
    a, b = queue_bus_pair
    backend = CanBackend(CFG, a, CODEC, SimCanNode(b, CFG, SCENARIO, codec=CODEC))

    def bus_off(_):
        a.fail_send = can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available")
        a.bus_state = can.BusState.ERROR

    ctrl = Controller(CFG, make_solver(CFG))
    meas = backend.reset()
    cmds = []
    try:
        for k in range(120):
            if k == 60:
                bus_off(None)
            cmd = ctrl.step(meas)
            cmds.append(cmd)
            meas = backend.step(cmd)
    finally:
        backend.close()  # the stop sequence cannot send: it must still return and release everything
    assert "bus_error" in ctrl.stats.faults and all(c.stop for c in cmds[61:])
    rep = backend.report()
    assert rep["tx_errors"] > 0 and "interface state error" in rep["fault_details"]["bus_error"]
    assert backend.port.closed and backend.node.closed


def test_receive_errors_are_bus_error(queue_bus_pair):
    a, b = queue_bus_pair
    backend = CanBackend(CFG, a, CODEC, SimCanNode(b, CFG, SCENARIO, codec=CODEC))
    r = Run(backend, lambda _: setattr(a, "fail_recv", can.CanOperationError("device unplugged")))
    assert "bus_error" in r.ctrl.stats.faults and "device unplugged" in r.report["fault_details"]["bus_error"]
    assert r.cmds[-1].stop


def test_watchdog_without_latching_reports_only_while_the_condition_holds():
    cfg = merge(CFG, {"can": {"latch_faults": False}})
    rx = Receiver(CODEC, [n for n, s in CODEC.specs.items() if s.sender != "CONTROLLER"], lambda: 0.0)
    wd = Watchdog(CODEC, cfg)
    v = wd.evaluate(0.0, rx)
    assert v.age_s == math.inf and v.faults == [] and "stale" in v.details  # the controller raises stale from age
    wd.arm(0.0, rx)
    assert "drive_silent" in wd.evaluate(1.0, rx).faults
    for name in wd.measurements + [h for _, _, h, _ in wd.drives] + [wd.ft_heartbeat]:
        rx.latest[name].stamp = 1.0
    v = wd.evaluate(1.0, rx)
    assert v.faults == [] and v.age_s == 0.0
    wd_latched = Watchdog(CODEC, CFG)
    wd_latched.arm(0.0, rx)
    wd_latched.evaluate(5.0, rx)
    assert set(wd_latched.evaluate(1.0, rx).faults) >= {"drive_silent", "stale"}


def test_a_frame_that_stopped_being_waited_for_is_waited_for_again_once_one_arrives_late():
    """A frame missing three cycles in a row is no longer waited for; one arriving *after* its cycle's
    wait (late, as at 1 kHz under load) must end that.  Before, only an arrival inside a wait did -- but a
    frame no longer waited for has no wait, so once every required frame had been late three times the
    1 kHz start-up never saw a cycle with all of them and failed with every node answering (issue #13)."""
    b = virtual("chronic")
    expected: list[set[str]] = []
    real_expect = b.receiver.expect
    b.receiver.expect = lambda names: (expected.append(set(names)), real_expect(names))[1]  # type: ignore[method-assign]
    name = "Drive1_TPDO1"
    try:
        b.reset()
        b.node.faults.drop_every[name] = 1  # every frame of it lost: missing each cycle
        idle = Command(0.0, np.zeros(4), np.zeros(3))
        for _ in range(5):
            b.step(idle)
        assert all(name in e for e in expected[-5:-2]) and name not in expected[-1]  # no longer waited for
        buf = b.receiver.latest[name]
        buf.seq += 1  # one arrives between this cycle's wait and the next SYNC (too late for its cycle)
        buf.stamp = b.clock()
        b.step(idle)
        assert name in expected[-1]  # waited for again
    finally:
        b.close()
