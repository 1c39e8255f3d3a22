"""The CANopen master: node files, SDO configuration through canopen, NMT, stock devices, the e-stop's liveness."""

from __future__ import annotations

import shutil
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.adapter import CanPort, Codec, Receiver
from hw.backend import CanBackend
from hw.nodes import DEFAULT_NODES_DIR, load_node, load_nodes
from hw.nodes import main as nodes_main
from hw.sdo import SdoLink
from sim.scenario import scenario_from_dict
from sim.walker_node import SimCanNode
from tests.test_hw_faults import AFTER, BEFORE, CFG, Run
from walker_qp.config import WalkerConfig
from walker_qp.controller import FAULT_BITS, Controller, make_solver
from walker_qp.errors import HardwareError

CODEC = Codec()
SCENARIO = scenario_from_dict({"seed": 5, "duration_s": 4.0, "subject": {"name": "S1"},
                               "segment": [{"kind": "straight", "duration_s": 4.0, "speed_mps": 0.4}]}, "walk")


def nodes_dir(tmp_path: Path, **edits: tuple[str, str]) -> Path:
    """A copy of hw/nodes with ``file=(old, new)`` text replacements."""
    d = tmp_path / "nodes"
    shutil.copytree(DEFAULT_NODES_DIR, d)
    for name, (old, new) in edits.items():
        p = d / f"{name}.toml"
        text = p.read_text()
        assert old in text
        p.write_text(text.replace(old, new))
    return d


def backend(channel: str, nodes: Path | None = None, cfg: WalkerConfig = CFG, **node_kw) -> CanBackend:
    bus_c = can.Bus(interface="virtual", channel=channel)
    bus_n = can.Bus(interface="virtual", channel=channel)
    try:
        configs = load_nodes(CODEC, nodes) if nodes is not None else None
        node = SimCanNode(bus_n, cfg, SCENARIO, codec=CODEC, **node_kw)
    except BaseException:
        bus_c.shutdown()
        bus_n.shutdown()
        raise
    return CanBackend(cfg, bus_c, CODEC, node, nodes=configs)


def walk(b: CanBackend, n: int = 100) -> tuple[Controller, list]:
    ctrl = Controller(CFG, make_solver(CFG))
    cmds = []
    meas = b.reset()
    try:
        for _ in range(n):
            cmd = ctrl.step(meas)
            cmds.append(cmd)
            meas = b.step(cmd)
    finally:
        b.close()
    return ctrl, cmds


# -- node files ---------------------------------------------------------------------------------------
def test_shipped_node_files_write_the_commissioning_table():
    nodes = load_nodes(CODEC)
    assert sorted(nodes) == ["DRIVE1", "DRIVE2", "DRIVE3", "DRIVE4", "FTSENSOR", "OPERATOR"]
    w = {(x.index, x.sub): x.value for x in nodes["DRIVE3"].writes}
    assert w[(0x1017, 0)] == 100 and w[(0x6060, 0)] == 3 and w[(0x1016, 1)] == 0x002000FA and w[(0x6007, 0)] == 3
    assert w[(0x1400, 1)] == 0x203 and w[(0x1800, 1)] == 0x183 and w[(0x1801, 1)] == 0x283  # COB-IDs from the DBC
    assert w[(0x1801, 2)] == 10 and w[(0x1800, 2)] == 1  # transmission types from WQ_SyncDivisor
    order = [(x.index, x.sub, x.value) for x in nodes["DRIVE3"].writes if x.index in (0x1800, 0x1A00)]
    assert order[0] == (0x1800, 1, 0x8000_0183) and order[1] == (0x1A00, 0, 0) and order[-1] == (0x1800, 1, 0x183)
    assert all(n.e2e for n in nodes.values())


def test_node_file_errors_name_the_file_and_the_key(tmp_path: Path):
    d = nodes_dir(tmp_path, drive2=("0x60640020]", "0x60640010]"))
    with pytest.raises(HardwareError, match=r"drive2.toml: tpdo1.mapping holds 32 bits but the DBC's Drive2_TPDO1 needs 48"):
        load_nodes(CODEC, d)
    p = tmp_path / "x.toml"
    for text, msg in [('node = "DRIVE1"\nspeed = 3\n', "unknown key"), ('node = "CONTROLLER"\n', "not a drive"),
                      ('node = "FTSENSOR"\nmode_of_operation = 3\n', "CiA 402 drives only"),
                      ('node = "DRIVE1"\nmode_of_operation = 300\n', "mode_of_operation = 300"),
                      ('node = "DRIVE1"\n[[sdo]]\nindex = 0x1016\nsub = 1\nvalue = -1\nsize = 4\n', r"sdo\[0\].value"),
                      ("node = [[[", "TOMLDecodeError")]:
        p.write_text(text)
        with pytest.raises(HardwareError, match=msg):
            load_node(p, CODEC, 0.25)
    p.write_bytes(b"node = \"DRIVE1\"\n\xff\xfe")
    with pytest.raises(HardwareError, match="UnicodeDecodeError"):
        load_node(p, CODEC, 0.25)
    with pytest.raises(HardwareError, match=r"shorter than can\.heartbeat_timeout_s"):
        load_node(DEFAULT_NODES_DIR / "drive1.toml", CODEC, 0.1)
    (d / "drive2.toml").write_text((d / "drive1.toml").read_text())
    with pytest.raises(HardwareError, match="already configured"):
        load_nodes(CODEC, d)
    with pytest.raises(HardwareError, match="not a directory"):
        load_nodes(CODEC, tmp_path / "nope")


def test_nodes_command_prints_every_write(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    assert nodes_main([]) == 0
    out = capsys.readouterr().out
    assert "0x6060:00 = 0x03" in out and out.count("heartbeat producer time 100 ms") == 6
    assert nodes_main([str(tmp_path / "none")]) == 2 and "not a directory" in capsys.readouterr().err


# -- SDO and NMT through canopen ------------------------------------------------------------------------
def test_canopen_nmt_frames_are_the_dbc_frames(queue_bus_pair):
    a, _ = queue_bus_pair
    port = CanPort(a, CODEC, Receiver(CODEC, [], lambda: 0.0))
    sdo = SdoLink(port)
    for cmd, node in ((0x01, 3), (0x02, 16), (0x82, 33)):
        assert sdo.nmt(cmd, node)
        m = a.sent[-1]
        assert m.arbitration_id == 0 and bytes(m.data) == CODEC.encode("NMT", {"NMT_Command": cmd, "NMT_NodeId": node})
    assert port.sent == 3


def test_start_up_writes_the_configuration_and_the_drives_obey_it():
    b = backend("sdo")
    node = b.node
    ctrl, _ = walk(b, 50)
    assert ctrl.stats.faults == {} and b.report()["sdo_writes"] == 4 * 26 + 17 + 1
    for d in node.drives:
        nid = d.info.node_id
        assert node.sdo.value(nid, 0x6060) == 3 and node.sdo.value(nid, 0x1017) == 100
        assert node.sdo.value(nid, 0x1A00, 2) == 0x60640020 and node.sdo.value(nid, 0x1800, 1) == 0x180 + nid
    assert node.nmt_starts == dict.fromkeys(node.nmt_starts, 1)


def test_a_drive_left_in_another_mode_does_not_enable_and_start_up_says_so(tmp_path: Path):
    d = nodes_dir(tmp_path, drive1=("mode_of_operation = 3", "mode_of_operation = 1"))
    cfg = CFG.__class__(**{**CFG.__dict__, "can": CFG.can.__class__(**{**CFG.can.__dict__, "boot_timeout_s": 0.5})})
    b = backend("mode", d, cfg)
    with pytest.raises(HardwareError, match=r"drive node 1 \(DRIVE1\): switched_on"):
        try:
            b.reset()
        finally:
            b.close()
    assert b.node.drives[0].state == "switched_on"  # it never enabled: mode 1 is not profile velocity
    assert all(dr.nmt == 0x04 and dr.in_effect_mps == 0.0 for dr in b.node.drives)  # halted and NMT-stopped on exit


def test_a_refused_sdo_write_stops_start_up_naming_the_object(tmp_path: Path):
    d = nodes_dir(tmp_path, drive4=("[[sdo]]", "[[sdo]]\nindex = 0x2000\nsub = 0\nvalue = 1\nsize = 1\n\n[[sdo]]"))
    b = backend("abort", d)
    with pytest.raises(HardwareError, match=r"node 4: SDO write 0x2000:00 = 0x1 refused"):
        try:
            b.reset()
        finally:
            b.close()


# -- a stock F/T sensor ---------------------------------------------------------------------------------
def test_a_stock_force_sensor_without_e2e_bytes_works_when_its_node_file_says_so(tmp_path: Path):
    d = nodes_dir(tmp_path, ftsensor=("e2e = true", "e2e = false"))
    b = backend("stock", d, ft_e2e=False)
    ctrl, cmds = walk(b, 200)
    rep = b.report()
    assert ctrl.stats.faults == {} and rep["frames_invalid"] == 0 and rep["e2e_unchecked"] == ["FT_TPDO1", "FT_TPDO2"]
    assert max(abs(c.velocity_base[0]) for c in cmds) > 0.05  # the patient's push arrives: the walker follows
    # the same stock sensor with E2E expected: its 6-byte frames are refused and start-up fails clearly
    cfg = CFG.__class__(**{**CFG.__dict__, "can": CFG.can.__class__(**{**CFG.can.__dict__, "boot_timeout_s": 0.5})})
    strict = backend("stock_strict", None, cfg, ft_e2e=False)
    with pytest.raises(HardwareError, match="F/T sensor node 16: no answer"):
        try:
            strict.reset()
        finally:
            strict.close()
    assert strict.receiver.latest["FT_TPDO1"].invalid > 0


# -- the e-stop -------------------------------------------------------------------------------------------
def virtual(channel: str) -> CanBackend:
    return backend(channel)


def test_a_silent_estop_node_is_a_safe_stop():
    r = Run(virtual("estop_silent"), lambda b: b.node.faults.silent.add("OPERATOR"))
    r.check_safe_stop("estop_silent", CFG.can.heartbeat_timeout_s + 0.1 + 2 * CFG.dt_s, settled_mps=0.1)
    assert "e-stop node 33: no heartbeat" in r.report["fault_details"]["estop_silent"]
    assert "estop" not in r.report["faults_by_kind"]  # its own fault and bit 11 (it used to ride on 'estop')
    assert all(c.fault_bits & FAULT_BITS["estop_silent"] and not c.fault_bits & FAULT_BITS["estop"]
               for c in r.cmds[r.first_stop() + 1:])
    assert r.report["estop_supervised"]


def test_an_estop_pressed_frame_with_a_bad_crc_is_pressed():
    r = Run(virtual("estop_crc"), lambda b: b.node.press(True, corrupt_crc=True))
    r.check_safe_stop("estop_silent", 2 * CFG.dt_s)
    assert "treated as pressed (fail safe)" in r.report["fault_details"]["estop_silent"]
    assert r.report["unsafe_frames"] == 1 and r.report["frames_invalid"] == 1


def test_an_estop_released_frame_with_a_bad_crc_is_only_counted():
    r = Run(virtual("estop_rel"), lambda b: b.node.press(False, corrupt_crc=True))
    assert not any(c.stop for c in r.cmds) and r.report["frames_invalid"] == 1 and r.report["unsafe_frames"] == 0


def test_an_estop_pressed_frame_stops_and_the_walk_before_it_is_normal():
    r = Run(virtual("estop_ok"), lambda b: b.node.press(True))
    r.check_safe_stop("estop", 2 * CFG.dt_s)
    assert "estop_silent" not in r.report["faults_by_kind"]
    assert len(r.cmds) == BEFORE + AFTER and np.isfinite([c.wheel_velocities_mps for c in r.cmds]).all()


_TOML_BITS = st.sampled_from(['node = "DRIVE1"\n', 'node = "FTSENSOR"\n', "e2e = false\n", "e2e = 1\n",
                              "mode_of_operation = 3\n", "mode_of_operation = 1e400\n", "[tpdo1]\n", "[rpdo1]\n",
                              "mapping = [0x60410010, 0x60640020]\n", "mapping = [0]\n", "mapping = 'x'\n", "[[sdo]]\n",
                              "index = 0x1016\n", "sub = 1\n", "value = 4294967296\n", "size = 3\n", "size = 4\n",
                              "value = " + "9" * 400 + "\n", "x = " + "[" * 3000 + "\n", "\x00", "\ufeff"])


@settings(max_examples=100, deadline=None)
@given(parts=st.lists(_TOML_BITS, max_size=12), noise=st.binary(max_size=40))
def test_node_file_loader_takes_any_bytes_and_raises_only_hardware_errors(parts, noise):
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "n.toml"
        p.write_bytes("".join(parts).encode("utf-8", "surrogatepass") + noise)
        try:
            cfg = load_node(p, CODEC, 0.25)
        except HardwareError as e:
            assert str(p) in str(e)
        else:
            assert cfg.info.name in CODEC.nodes and all(0 <= w.value < 1 << (8 * w.size) for w in cfg.writes)


def test_an_unanswered_sdo_request_is_retried_within_the_boot_deadline(queue_bus_pair):
    a, b = queue_bus_pair
    lost = []

    def drop_first_sdo(m: can.Message) -> bool:  # the first request to drive 3 is lost on the way
        if m.arbitration_id == 0x603 and not lost:
            lost.append(m)
            return True
        return False

    a.drop = drop_first_sdo
    backend = CanBackend(CFG, a, CODEC, SimCanNode(b, CFG, SCENARIO, codec=CODEC))
    try:
        backend.reset()
        rep = backend.report()
    finally:
        backend.close()
    assert len(lost) == 1 and rep["sdo_retries"] == 1 and rep["sdo_writes"] == 4 * 26 + 17 + 1
    assert backend.node.nmt_starts["DRIVE3"] == 1 and backend.node.sdo.value(3, 0x6060) == 3
