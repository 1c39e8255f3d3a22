"""The simulated walker in a process of its own on a socket pair (``--realtime`` with no hardware, issue #13).

The bus (:class:`hw.adapter.SocketPairBus`) delivers what python-can's virtual bus delivers; a
real-time run puts the node in a child process; a child that dies or stalls mid-walk is a counted
fault and a safe stop, never a crash or a hang, and leaves no process, bus or thread behind (the
autouse ``no_can_leaks`` fixture checks processes too).
"""

from __future__ import annotations

import json
import os
import signal
import socket
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from hw.adapter import FastVirtualBus, SocketPairBus
from hw.bus import open_bus, resolve_bus
from hw.connect import make_can_backend
from sim import walker_node
from sim.scenario import shipped
from walker_qp import run as run_mod
from walker_qp.config import CanConfig, WalkerConfig, merge
from walker_qp.controller import Controller, make_solver
from walker_qp.cyclelog import read_cycles
from walker_qp.errors import HardwareError

#: Real-time run at 200 Hz; no QP deadline (machine load must not decide a fallback here).
CFG = merge(WalkerConfig(), {"qp": {"solve_deadline_us": 1e6}})
FRAMES = [
    can.Message(arbitration_id=0x181, data=bytes([1, 2, 3, 4, 5, 6, 7, 8]), is_extended_id=False),
    can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDEF, data=b"\xff\x00\x7f", is_extended_id=True),
    can.Message(arbitration_id=0x123, dlc=4, is_remote_frame=True, is_extended_id=False),
    can.Message(arbitration_id=0x40, dlc=8, data=bytes(8), is_error_frame=True, is_extended_id=False),
]


def fields(m: can.Message) -> tuple[Any, ...]:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.dlc, bytes(m.data))


def test_socket_pair_delivers_what_the_virtual_bus_delivers():
    a, b_sock = SocketPairBus.pair()
    b = SocketPairBus(sock=b_sock)
    va, vb = FastVirtualBus(channel="sp_equiv"), FastVirtualBus(channel="sp_equiv")
    try:
        for m in FRAMES:
            a.send(m)
            va.send(m)
        got = [b.recv(1.0) for _ in FRAMES]
        ref = [vb.recv(1.0) for _ in FRAMES]
        assert all(g is not None for g in got) and all(r is not None for r in ref)
        assert [fields(g) for g in got] == [fields(r) for r in ref] == [fields(m) for m in FRAMES]  # type: ignore[arg-type]
        assert all(g.is_rx for g in got)  # type: ignore[union-attr]
        assert b.recv(0.0) is None and b.recv(0.01) is None  # nothing else on the wire
        b.send(FRAMES[0])  # both directions
        back = a.recv(1.0)
        assert back is not None and fields(back) == fields(FRAMES[0])
    finally:
        for bus in (a, b, va, vb):
            bus.shutdown()


def test_an_inherited_socket_end_opens_as_socketpair_fd():
    a, b_sock = SocketPairBus.pair()
    spec = resolve_bus(f"socketpair:{b_sock.fileno()}", CanConfig())
    assert spec is not None and spec.interface == "socketpair"
    b = open_bus(spec)
    try:
        assert isinstance(b, SocketPairBus)
        a.send(FRAMES[0])
        m = b.recv(1.0)
        assert m is not None and fields(m) == fields(FRAMES[0])
    finally:
        a.shutdown()
        b.shutdown()
    with pytest.raises(HardwareError, match="socketpair"):
        open_bus(resolve_bus("socketpair:notanfd", CanConfig()))  # type: ignore[arg-type]


def test_a_closed_peer_is_a_receive_error_and_a_full_socket_a_send_error():
    a, b_sock = SocketPairBus.pair()
    try:
        sent = 0
        with pytest.raises(can.CanOperationError, match="not reading"):
            for _ in range(1_000_000):  # the peer never reads: the send buffer fills, the send refuses (no block)
                a.send(FRAMES[0])
                sent += 1
        assert sent > 500  # ~0.5 s of 1 kHz traffic fits before a send fails
        b_sock.close()
        with pytest.raises(can.CanOperationError, match="peer closed"):
            a.recv(0.5)
        with pytest.raises(can.CanOperationError, match="peer closed"):
            a.recv(0.01)  # and stays so
        with pytest.raises(can.CanOperationError):
            a.send(FRAMES[0])
        with pytest.raises(can.CanOperationError, match="classical"):
            a.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))
    finally:
        a.shutdown()


def _backend(tmp_path: Path, cfg: WalkerConfig = CFG) -> Any:
    scenario = shipped("default")
    return make_can_backend(
        None,
        cfg,
        realtime=True,
        log_path=tmp_path / "n.can.log",
        quiet=True,
        node_factory=walker_node.node_factory(cfg, scenario),
        process_factory=walker_node.process_factory(cfg, scenario),
    )


def _walk(tmp_path: Path, n_cycles: int, at_cycle: int, do: Any) -> tuple[Any, list[Any], dict]:
    """A real-time closed loop with the node in its own process; ``do(node)`` at ``at_cycle``."""
    backend = _backend(tmp_path)
    node = backend.node
    assert isinstance(node, walker_node.SimNodeProcess)
    ctrl = Controller(CFG, make_solver(CFG))
    cmds = []
    meas = backend.reset()
    try:
        for k in range(n_cycles):
            if k == at_cycle:
                do(node)
            cmd = ctrl.step(meas)
            cmds.append(cmd)
            backend.truth()
            meas = backend.step(cmd)
    finally:
        backend.close()
    return backend, cmds, backend.report()


def test_a_realtime_run_puts_the_simulated_walker_in_its_own_process(tmp_path: Path):
    args = run_mod.build_parser().parse_args(
        ["--realtime", "--duration", "1.0", "--no-progress", "--log", str(tmp_path / "w.mcap"), "--no-can-log"]
    )
    s = run_mod.run(args).summary
    assert s["sim_node"] and "own process" in s["can_bus"]
    assert s["cycles"] == 200 and s["nodes_confirmed_stopped"] == 6 == s["nodes_required"]
    assert s["frames_invalid"] == 0 and s["second_sender_frames"] == 0 and s["foreign_own_frames"] == 0
    recs = read_cycles(tmp_path / "w.mcap")
    truth = [r["truth"] for r in recs if r.get("truth") is not None]
    assert len(truth) >= 190  # the child's ground truth reaches the cycle log every cycle
    xs = [t["walker_pose"][0] for t in truth]
    assert xs[-1] - xs[0] > 0.02  # and it is the walk: the walker moved forward in the child's world (5 cm in 1 s)
    assert max(abs(float(v)) for r in recs for v in r["wheel_cmd_mps"]) <= CFG.limits.wheel_speed_max_mps + 1e-9


def test_a_realtime_run_logs_every_frame_of_the_walk(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    log = tmp_path / "w.can.log"
    argv = ["--realtime", "--duration", "0.5", "--no-progress", "--json", "--log", str(tmp_path / "w.mcap")]
    assert run_mod.main([*argv, "--can-log", str(log)]) == 0
    s = json.loads(capsys.readouterr().out)
    frames = list(can.LogReader(str(log)))  # the walk's frames too (the notifier stopped for it stopped the log)
    assert s["can_log_frames_lost"] == 0 and len(frames) == s["frames_sent"] + s["frames_received"]
    assert sum(1 for f in frames if f.arbitration_id == 0x080) >= s["cycles"]  # a SYNC per cycle


def test_the_in_process_node_stays_for_simulated_time_runs(tmp_path: Path):
    scenario = shipped("default")
    backend = make_can_backend(
        None,
        CFG,
        quiet=True,
        node_factory=walker_node.node_factory(CFG, scenario),
        process_factory=walker_node.process_factory(CFG, scenario),
    )
    try:
        assert isinstance(backend.node, walker_node.SimCanNode) and backend.node.mode == "sync"
    finally:
        backend.close()


def _check_safe_stop(cmds: list[Any], at_cycle: int, within_cycles: int) -> None:
    """Stopped within ``within_cycles`` of ``at_cycle``, latched, at ``control.decel_mps2``, at rest at the end."""
    k = next(i for i, c in enumerate(cmds) if c.stop)
    assert k <= at_cycle + within_cycles
    assert all(c.stop for c in cmds[k:])
    u = np.array([c.velocity_base for c in cmds[max(k - 1, 0) :]])
    assert np.max(np.hypot(*np.diff(u[:, :2], axis=0).T)) <= CFG.control.decel_mps2 * CFG.dt_s * (1 + 1e-6)
    assert np.all(np.abs([c.wheel_velocities_mps for c in cmds]) <= CFG.limits.wheel_speed_max_mps)
    assert np.hypot(*u[-1, :2]) < 1e-9


#: The kill: 0.3 s into the walk at 200 Hz; the stop: within ``stale_after_s`` (50 ms) plus a margin for load.
AT, WITHIN = 60, 30


def test_a_node_process_that_dies_is_a_bus_error_and_a_safe_stop(tmp_path: Path):
    backend, cmds, r = _walk(tmp_path, 200, AT, lambda n: os.kill(n.proc.pid, signal.SIGKILL))
    assert backend.node.proc.returncode == -signal.SIGKILL  # reaped by close(): no zombie, no leak
    assert "bus_error" in r["faults_by_kind"] and "peer closed" in r["fault_details"]["bus_error"]
    assert "stale" in r["faults_by_kind"]
    _check_safe_stop(cmds, AT, WITHIN)
    assert r["nodes_confirmed_stopped"] == 0  # nobody left to confirm: said, not assumed


def test_a_node_process_that_stalls_is_stale_and_a_safe_stop_and_is_ended(tmp_path: Path):
    backend, cmds, r = _walk(tmp_path, 200, AT, lambda n: os.kill(n.proc.pid, signal.SIGSTOP))
    assert "stale" in r["faults_by_kind"] and "bus_error" not in r["faults_by_kind"]
    _check_safe_stop(cmds, AT, WITHIN)
    assert r["nodes_confirmed_stopped"] == 0
    assert backend.node.proc.returncode is not None  # a stopped child is killed at close, not waited for forever


def test_a_node_process_that_fails_before_it_is_ready_is_a_hardware_error(tmp_path: Path):
    peer_bus, peer = SocketPairBus.pair()
    try:
        with pytest.raises(HardwareError, match="simulated walker process ended with exit code"):
            node = walker_node.SimNodeProcess(peer, CFG, None, None)  # type: ignore[arg-type]  # no scenario
            node.start(timeout_s=20.0)
    finally:
        peer_bus.shutdown()


def test_the_node_process_end_of_the_control_channel_ends_it():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    a.close()
    assert walker_node._control(None, b) is False  # type: ignore[arg-type]
    b.close()
