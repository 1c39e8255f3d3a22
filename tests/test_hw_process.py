"""The controller and the simulated walker in two processes on python-can's udp_multicast bus (loopback only).

Bus timing and process boundaries are real here: a late boot, a node that resets
mid-run, masquerading senders, and a short --realtime run.  Each test starts
``python -m sim.walker_node`` (which stops by itself: after the controller's NMT
stop, or ``--max-s``), runs ``python -m walker_qp.run`` in this process, and
reads the node's JSON summary.  TTL 0 (the default for udp_multicast in
hw.bus) keeps every datagram on this machine; each test has its own port.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from walker_qp import run as run_mod
from walker_qp.config import WalkerConfig
from walker_qp.cyclelog import read_cycles

ROOT = Path(__file__).resolve().parent.parent
GROUP = "239.74.163.2"
CFG = WalkerConfig()
_PORTS = iter(range(41000 + (os.getpid() * 37) % 9000, 65000))


class NodeProcess:
    """``python -m sim.walker_node`` on a fresh udp port, killed if it outlives the test."""

    def __init__(self, *args: str, max_s: float = 40.0) -> None:
        self.port = next(_PORTS)
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen([sys.executable, "-m", "sim.walker_node", "--can", f"udp_multicast:{GROUP}",
                                      "--can-opt", f"port={self.port}", "--max-s", str(max_s), *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], 30.0)  # bounded: the node opens its bus, or dies
        if not ready:
            self.kill()
            raise AssertionError("walker node not ready within 30 s")
        line = self.proc.stdout.readline()
        assert '"ready": true' in line, (line, self.proc.stderr.read() if self.proc.poll() is not None else "")

    def can_args(self) -> list[str]:
        return ["--can", f"udp_multicast:{GROUP}", "--can-opt", f"port={self.port}"]

    def summary(self, timeout_s: float = 15.0) -> dict[str, Any]:
        try:
            out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
            raise AssertionError(f"walker node did not stop by itself: {err[-2000:]}") from None
        assert self.proc.returncode == 0, err[-2000:]
        return json.loads(out.strip().splitlines()[-1])

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


def two_process_run(tmp_path: Path, node_args: list[str], *run_args: str, duration: float = 2.0
                    ) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any]]:
    node = NodeProcess(*node_args)
    try:
        args = run_mod.build_parser().parse_args([*node.can_args(), "--duration", str(duration), "--no-progress",
                                                  "--log", str(tmp_path / "w.mcap"), "--no-can-log", *run_args])
        result = run_mod.run(args)
        return result.summary, read_cycles(tmp_path / "w.mcap"), node.summary()
    finally:
        node.kill()


def first_stop(records: list[dict[str, Any]]) -> int:
    return next(k for k, r in enumerate(records) if r.get("stop"))


def check_rest(records: list[dict[str, Any]], k: int) -> None:
    """Stopped from cycle k on, within the deceleration bound, at rest at the end."""
    assert all(r.get("stop") for r in records[k:])
    u = np.array([r["u_cmd"] for r in records[k - 1:]])
    assert np.max(np.hypot(*np.diff(u[:, :2], axis=0).T)) <= CFG.control.decel_mps2 * CFG.dt_s * (1 + 1e-6)
    assert np.hypot(*u[-1, :2]) < 1e-9


def test_drives_booting_late_inside_the_boot_timeout_come_up(tmp_path: Path):
    s, records, node = two_process_run(tmp_path, ["--boot-delay", "0.5"], duration=1.0)
    # a frame late across two processes on a loaded machine is counted (frame_late), not a fault of the start-up
    assert set(s["faults_by_kind"]) <= {"frame_late"} and s["cycles"] == 200 and not any(r.get("stop") for r in records)
    assert 0.5 <= s["boot_nodes_up_s"] < CFG.can.boot_timeout_s  # the boot-up messages came 0.5 s after our NMT
    assert s["sdo_writes"] == 4 * 26 + 17 + 1  # hw/nodes: every drive, the sensor and the e-stop configured
    assert node["nmt_starts"] == dict.fromkeys(node["nmt_starts"], 1) and len(node["nmt_starts"]) == 6
    assert node["sdo_configured"] == dict.fromkeys(node["sdo_configured"], 100)  # 0x1017 written: 100 ms heartbeats
    assert set(node["final_nmt"].values()) == {0x04}  # NMT stop at the end reached every node
    assert s["echoes_removed"] > 0 and s["frames_unknown"] == 0


def test_a_drive_resetting_mid_run_stops_the_walker_and_is_not_restarted(tmp_path: Path):
    s, records, node = two_process_run(tmp_path, ["--reset-at", "DRIVE2@1.0"], duration=2.5)
    k = first_stop(records)
    assert abs(k * CFG.dt_s - 1.0) <= 4 * CFG.dt_s, (k, s["fault_details"])  # its boot-up message, then stale PDOs
    assert "drive_fault" in s["faults_by_kind"] and "rebooted (boot-up message)" in s["fault_details"]["drive_fault"]
    assert "DRIVE2" in s["fault_details"]["drive_fault"]
    check_rest(records, k)
    assert node["reboots"]["DRIVE2"] == 1 and node["nmt_starts"]["DRIVE2"] == 1  # policy: not re-started mid-run
    assert node["final_nmt"]["DRIVE2"] == 0x04 and node["sdo_configured"]["DRIVE2"] == 0  # its configuration is gone


@pytest.mark.parametrize(("attack", "detail"), [
    ("ft_copy", "second sender of FT_TPDO1 (0x190)"),
    ("rpdo", "under the controller's own identifier(s) 0x201"),
])
def test_masquerading_sender_is_a_fault_that_stops_the_walker(tmp_path: Path, attack: str, detail: str):
    s, records, node = two_process_run(tmp_path, ["--attack", f"{attack}@1.0"], duration=2.0)
    assert node["attack_frames"] > 10
    k = first_stop(records)
    # the node's "1.0 s of walking" is its own SYNC count, which may lead ours by a cycle (seen: stop at 0.995 s)
    assert 1.0 - 2 * CFG.dt_s <= k * CFG.dt_s <= 1.0 + 4 * CFG.dt_s, (k, s["fault_details"])
    assert "masquerade" in s["faults_by_kind"] and "bus_error" not in s["faults_by_kind"]  # its own fault now
    assert detail in s["fault_details"]["masquerade"]
    assert all("masquerade" in r["faults"] and "bus_error" not in r["faults"] for r in records[k + 1:])  # bit 10
    check_rest(records, k)
    forged = [r for r in records[:k] if abs(r.get("wrench_base", [0.0])[0]) > 55.0]
    assert len(forged) <= 1  # the forged 60 N push drove at most one cycle: its evidence comes with the next frame


def test_realtime_two_process_run(tmp_path: Path):
    s, _, node = two_process_run(tmp_path, ["--mode", "free"], "--realtime", duration=2.0)
    assert s["realtime"] and s["cycles"] == 400 and node["walk_s"] >= 2.0
    assert "masquerade" not in s["faults_by_kind"] and s["frames_invalid"] == 0
    assert s["sync_cycles"] >= 400 and s["sync_jitter_us_p99"] >= s["sync_jitter_us_p50"] >= 0.0
    assert 1.9 < s["wall_time_s"] < 6.0  # paced by the wall clock


@pytest.mark.parametrize(("argv", "message"), [
    (["--attack", "nope@1"], "--attack 'nope': ft_copy or rpdo"),
    (["--reset-at", "DRIVE1"], "expected NAME@SECONDS"),
])
def test_walker_node_refuses_nonsense_with_exit_2(argv: list[str], message: str):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "sim.walker_node", "--can", "virtual:x", *argv], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
