"""The DBC and the frame codec: layouts, full-range round trips, E2E, bus load, bus naming."""

from __future__ import annotations

import ast
import math
import re
from pathlib import Path

import can
import pytest
from crccheck.crc import Crc8SaeJ1850
from hypothesis import given, settings
from hypothesis import strategies as st

from hw import e2e
from hw.adapter import DEFAULT_DBC, STATUSWORD, Codec, Receiver, cia402_state
from hw.bus import LOAD_WARN, SIM_CHANNEL, bus_load, frame_bits, parse_options, resolve_bus
from hw.inbox import SYNC_CREDIT_CAP, sync_credit_cap
from walker_qp.config import CanConfig, WalkerConfig
from walker_qp.controller import FAULT_BITS
from walker_qp.errors import HardwareError

CODEC = Codec()
NAMES = sorted(CODEC.specs)


def test_dbc_roles_node_ids_and_cob_ids():
    c = CODEC
    assert [d.node_id for d in c.drives] == [1, 2, 3, 4]
    assert [d.wheel_index for d in c.drives] == [0, 1, 2, 3]
    assert c.ft.node_id == 16 and c.controller.node_id == 32
    for d in c.drives:  # CANopen predefined connection set: function code + node id
        assert c.specs[c.drive_msg(d, "TPDO1")].frame_id == 0x180 + d.node_id
        assert c.specs[c.drive_msg(d, "RPDO1")].frame_id == 0x200 + d.node_id
        assert c.specs[c.drive_msg(d, "TPDO2")].frame_id == 0x280 + d.node_id
        assert c.specs[c.drive_msg(d, "Heartbeat")].frame_id == 0x700 + d.node_id
        assert c.specs[c.drive_msg(d, "EMCY")].frame_id == 0x080 + d.node_id
    assert c.specs["SYNC"].frame_id == 0x80 and c.specs["SYNC"].message.length == 0
    assert c.specs["NMT"].frame_id == 0
    protected = {n for n, s in c.specs.items() if s.e2e}
    assert {"Drive1_RPDO1", "Drive1_TPDO1", "FT_TPDO1", "FT_TPDO2", "Controller_Status", "Controller_EStop"} <= protected
    assert "SYNC" not in protected and "NMT" not in protected  # CiA 301 frames stay standard


def test_dbc_fault_bits_comment_matches_the_controller():
    sig = CODEC.specs["Controller_Status"].message.get_signal_by_name("FaultBits")
    listed = dict((name, 1 << int(bit)) for bit, name in re.findall(r"(\d+) (\w+)", sig.comment))
    assert listed == FAULT_BITS


def test_wrong_cob_id_is_refused(tmp_path: Path):
    bad = tmp_path / "bad.dbc"
    bad.write_text(DEFAULT_DBC.read_text().replace(" 387", " 389"))  # Drive3_TPDO1 at 0x185 = node 5
    with pytest.raises(HardwareError, match="COB-ID"):
        Codec(bad)
    with pytest.raises(HardwareError, match="cannot load"):
        Codec(tmp_path / "missing.dbc")


def _signal_values(message, draw):
    """Values over each signal's full DBC range (drawn as raw integers, so every step is reachable)."""
    values = {}
    for s in message.signals:
        if s.name in ("E2E_Counter", "E2E_CRC"):
            continue
        raw_lo = -(1 << (s.length - 1)) if s.is_signed else 0
        raw_hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        lo = math.ceil((s.minimum - s.offset) / s.scale - 1e-9) if s.minimum is not None else raw_lo
        hi = math.floor((s.maximum - s.offset) / s.scale + 1e-9) if s.maximum is not None else raw_hi
        raw = draw(st.integers(max(lo, raw_lo), min(hi, raw_hi)))
        values[s.name] = raw * s.scale + s.offset
    return values


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=60, deadline=None)
@given(data=st.data(), counter=st.integers(0, 14))
def test_every_message_round_trips_over_its_full_range(name, data, counter):
    spec = CODEC.specs[name]
    values = _signal_values(spec.message, data.draw)
    payload = CODEC.encode(name, values, counter)
    assert len(payload) == spec.message.length
    frame = CODEC.frame(name, payload)
    assert frame.arbitration_id == spec.frame_id and not frame.is_extended_id
    back = CODEC.decode(spec, frame.data)
    for sig, v in values.items():
        step = spec.message.get_signal_by_name(sig).scale
        assert back[sig] == pytest.approx(v, abs=step / 2 + 1e-12), sig
    if spec.e2e:
        assert back["E2E_Counter"] == counter
        assert e2e.E2EReceiver(spec.data_id, spec.crc_index).check(payload, counter) == "initial"


def test_encode_saturates_to_the_dbc_range_and_refuses_nan():
    p = CODEC.encode("FT_TPDO1", {"Fx": 1e4, "Fy": -1e4, "Fz": 0.0, "FT_Saturated": 1, "FT_Fault": 0}, 0)
    v = CODEC.decode(CODEC.specs["FT_TPDO1"], p)
    assert v["Fx"] == pytest.approx(655.34) and v["Fy"] == pytest.approx(-655.36)
    assert CODEC.saturated("FT_TPDO1", {"Fx": 700.0}) and not CODEC.saturated("FT_TPDO1", {"Fx": 70.0})
    cmd = CODEC.decode(CODEC.specs["Drive1_RPDO1"], CODEC.encode("Drive1_RPDO1", {"Controlword": 15, "TargetVelocity": 99}, 1))
    assert cmd["TargetVelocity"] == pytest.approx(10.0)
    with pytest.raises(HardwareError, match="not a number"):
        CODEC.encode("Drive1_RPDO1", {"Controlword": 15, "TargetVelocity": math.nan}, 0)


def test_choice_names_come_from_the_dbc():
    assert CODEC.choice("NMT", "NMT_Command", "Start") == 1
    assert CODEC.choice("Controller_EStop", "ErrorCode", "HeartbeatError") == 0x8130
    with pytest.raises(HardwareError):
        CODEC.choice("NMT", "NMT_Command", "Explode")


def test_cia402_states_round_trip():
    for state, sw in STATUSWORD.items():
        assert cia402_state(sw) == state


# -- E2E ---------------------------------------------------------------------------------------
@given(st.binary(max_size=16))
def test_crc8_matches_crccheck_sae_j1850(data):
    assert e2e.crc8_sae_j1850(data) == Crc8SaeJ1850.calc(data)
    assert e2e.crc8_sae_j1850(b"123456789") == 0x4B


@settings(max_examples=200)
@given(counter=st.integers(0, 14), pos=st.integers(0, 63), value=st.floats(-9.0, 9.0))
def test_any_single_bit_error_is_caught(counter, pos, value):
    spec = CODEC.specs["Drive3_RPDO1"]
    payload = bytearray(CODEC.encode("Drive3_RPDO1", {"Controlword": 15, "TargetVelocity": value}, counter))
    payload[pos // 8] ^= 1 << (pos % 8)
    rx = e2e.E2EReceiver(spec.data_id, spec.crc_index)
    got = CODEC.decode(spec, payload)
    assert rx.check(payload, int(got["E2E_Counter"])) in ("wrong_crc", "wrong_sequence")


def test_a_frame_under_another_id_fails_its_crc():
    payload = CODEC.encode("Drive1_TPDO1", {"Statusword": 0x237, "PositionActual": 1.0}, 3)
    other = CODEC.specs["Drive2_TPDO1"]
    assert e2e.E2EReceiver(other.data_id, other.crc_index).check(payload, 3) == "wrong_crc"


def test_receiver_counter_states():
    spec = CODEC.specs["FT_TPDO2"]
    rx = e2e.E2EReceiver(spec.data_id, spec.crc_index, max_delta=3)

    def frame(c):
        return CODEC.encode("FT_TPDO2", {"Tx": 0.0, "Ty": 0.0, "Tz": 0.1}, c)

    seq = [(5, "initial"), (6, "ok"), (6, "repeated"), (8, "ok_some_lost"), (14, "wrong_sequence"), (0, "ok"),
           (1, "ok")]
    for c, status in seq:
        assert rx.check(frame(c), c) == status, (c, status)
    assert rx.lost == 1
    assert rx.check(frame(2)[:-1] + b"\x00", 2) == "wrong_crc"
    assert rx.check(frame(2), 15) == "wrong_sequence"  # 15 is never sent in profile 1
    s = e2e.E2ESender()
    assert [s.next() for _ in range(17)] == [*range(15), 0, 1]


def test_listener_drops_and_counts_invalid_frames():
    got = []
    rx = Receiver(CODEC, ["FT_TPDO1", "Drive1_TPDO1"], clock=lambda: 1.0, handlers={"FT_TPDO1": lambda v, t: got.append(v)})

    def msg(name, payload):
        return can.Message(arbitration_id=CODEC.specs[name].frame_id, data=payload, is_extended_id=False)

    good = CODEC.encode("FT_TPDO1", {"Fx": 1.0, "Fy": 2.0, "Fz": 3.0, "FT_Saturated": 0, "FT_Fault": 0}, 0)
    rx.on_message_received(msg("FT_TPDO1", good))
    rx.on_message_received(msg("FT_TPDO1", good))  # frozen: same counter again
    bad = bytearray(CODEC.encode("FT_TPDO1", {"Fx": 9.0, "Fy": 2.0, "Fz": 3.0, "FT_Saturated": 0, "FT_Fault": 0}, 1))
    bad[7] ^= 0xFF
    rx.on_message_received(msg("FT_TPDO1", bytes(bad)))
    rx.on_message_received(msg("Drive1_TPDO1", b"\x01\x02"))  # wrong length for the DBC
    rx.on_message_received(can.Message(arbitration_id=0x123, data=b"", is_extended_id=False))
    rx.on_message_received(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
    assert rx.latest["FT_TPDO1"].values["Fx"] == pytest.approx(1.0) and rx.latest["FT_TPDO1"].seq == 1
    assert rx.invalid == 3 and rx.unknown == 1 and rx.error_frames == 1 and rx.bus_off
    assert rx.received == 6 and len(got) == 1


# -- bus load and bus naming ---------------------------------------------------------------------------
def test_frame_bits_and_bus_load_at_the_control_rates():
    assert frame_bits(8) == 135 and frame_bits(8, worst_case=False) == 111 and frame_bits(0) == 55
    loads = {hz: bus_load(CODEC, hz, 1_000_000) for hz in (200, 500, 1000)}
    assert loads[200].frames_per_cycle == pytest.approx(12.4 + 7 * 10 / 200)  # 12 + TPDO2/10 + 7 heartbeats
    assert 0.30 < loads[200].load < 0.34 and not loads[200].overloaded
    assert loads[500].load > LOAD_WARN and loads[500].overloaded
    assert loads[1000].load > 1.0
    assert loads[200].load == pytest.approx(2 * bus_load(CODEC, 200, 2_000_000).load)
    assert "WARNING" in loads[500].describe("x") and "WARNING" not in loads[200].describe("x")


def test_bus_from_argument_or_config():
    cfg = CanConfig()
    assert resolve_bus(None, cfg).interface == "virtual" and resolve_bus(None, cfg).channel == SIM_CHANNEL
    assert resolve_bus("none", cfg) is None and resolve_bus("memory", cfg) is None
    s = resolve_bus("socketcan:can0", cfg)
    assert (s.interface, s.channel, s.bitrate) == ("socketcan", "can0", 1_000_000)
    s = resolve_bus("slcan:/dev/ttyACM0@115200", cfg, bitrate=500_000)
    assert (s.channel, s.bitrate) == ("/dev/ttyACM0@115200", 500_000)
    s = resolve_bus("auto:walker", cfg)
    assert s.interface is None and s.context == "walker" and s.bitrate is None  # python-can's config decides
    toml = CanConfig(interface="pcan", channel="PCAN_USBBUS1", bitrate=500_000)
    s = resolve_bus(None, toml)
    assert (s.interface, s.channel, s.bitrate) == ("pcan", "PCAN_USBBUS1", 500_000)
    assert resolve_bus("pcan", toml).channel == "PCAN_USBBUS1"
    with pytest.raises(HardwareError, match="unknown python-can interface 'socketcann'"):
        resolve_bus("socketcann:can0", cfg)
    assert parse_options(["fd=false", "tty_baudrate=115200", "x=a"]) == (("fd", False), ("tty_baudrate", 115200), ("x", "a"))
    with pytest.raises(HardwareError):
        parse_options(["novalue"])


def test_config_table_for_the_bus_is_validated():
    from walker_qp.config import ConfigError, merge

    cfg = merge(WalkerConfig(), {"can": {"interface": "socketcan", "channel": "can0", "bitrate": 500000}})
    assert cfg.can.bitrate == 500000
    with pytest.raises(ConfigError, match=r"can\.bitrate"):
        merge(WalkerConfig(), {"can": {"bitrate": 5_000_000}})


def test_hw_imports_no_sim():
    """Rooms: hw may use walker_qp; the simulated node is handed in by the caller."""
    for path in Path(DEFAULT_DBC).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            assert all(m.split(".")[0] != "sim" for m in mods), path


def test_only_the_adapter_builds_frames_or_calls_cantools():
    root = Path(DEFAULT_DBC).parent.parent
    for path in [*root.glob("hw/*.py"), *root.glob("sim/*.py"), *root.glob("walker_qp/*.py")]:
        if path.name == "adapter.py":
            continue
        text = path.read_text()
        assert "can.Message(" not in text and "import cantools" not in text, path


def test_stock_drive_tpdo_without_e2e_bytes_is_accepted_when_configured():
    """``can.drive_e2e = false``: a CiA 402 drive's TPDO1 holds only statusword + position (6 bytes)."""
    rx = Receiver(CODEC, ["Drive1_TPDO1", "FT_TPDO1"], clock=lambda: 2.0, check_e2e=["FT_TPDO1"])
    stock = (0x0237).to_bytes(2, "little") + (12345).to_bytes(4, "little", signed=True)
    rx.on_message_received(can.Message(arbitration_id=0x181, data=stock, is_extended_id=False))
    assert rx.latest["Drive1_TPDO1"].values["PositionActual"] == pytest.approx(1.2345) and rx.invalid == 0
    strict = Receiver(CODEC, ["Drive1_TPDO1"], clock=lambda: 2.0)
    strict.on_message_received(can.Message(arbitration_id=0x181, data=stock, is_extended_id=False))
    assert strict.invalid == 1 and strict.latest["Drive1_TPDO1"].values is None


# -- second-sender evidence (hw/inbox.py) -------------------------------------------------------------------
def _tpdo(position: float, counter: int) -> can.Message:
    return can.Message(arbitration_id=0x181, is_extended_id=False,
                       data=CODEC.encode("Drive1_TPDO1", {"Statusword": 0x237, "PositionActual": position}, counter))


def test_bursts_and_late_frames_are_not_a_second_sender_but_a_doubled_stream_is():
    rx = Receiver(CODEC, ["Drive1_TPDO1"], lambda: 0.0)
    buf = rx.latest["Drive1_TPDO1"]
    k = 0
    for _ in range(20):  # 20 SYNCs whose frames are held back, then released in one burst (hold_cycles)
        rx.on_sync()
    for _ in range(20):
        rx.on_message_received(_tpdo(0.001 * k, k % 15))
        k += 1
    rx.on_sync()  # then every frame a cycle late: the frame of SYNC n arrives after SYNC n + 1
    for _ in range(50):
        rx.on_sync()
        rx.on_message_received(_tpdo(0.001 * k, k % 15))
        k += 1
    rx.on_message_received(_tpdo(0.001 * k, k % 15))
    assert buf.second_sender == 0 and buf.seq == 71
    stock = Receiver(CODEC, ["Drive1_TPDO1"], lambda: 0.0, check_e2e=[])  # no E2E: only the SYNC count can tell
    for i in range(6):
        stock.on_sync()
        stock.on_message_received(_tpdo(0.001 * i, i % 15))
        stock.on_message_received(_tpdo(0.5, 0))  # a second producer of 0x181
    assert stock.latest["Drive1_TPDO1"].second_sender >= 1


def test_a_genuine_producer_may_owe_the_syncs_of_the_staleness_window_not_more():
    # 1 kHz, stale after 50 ms: a node that catches up after a 40 ms stall answers 40 SYNCs at once
    # (seen: a false masquerade stop at 27 with the fixed cap of 25); a doubled stream is still one
    cap = sync_credit_cap(0.05, 0.001)
    assert cap == 51.0 and sync_credit_cap(0.05, 0.005) == SYNC_CREDIT_CAP  # 200 Hz: the floor of 25
    for credit_cap, second in ((cap, False), (SYNC_CREDIT_CAP, True)):
        rx = Receiver(CODEC, ["Drive1_TPDO1"], lambda: 0.0, credit_cap=credit_cap)
        for _ in range(40):
            rx.on_sync()
        for k in range(40):
            rx.on_message_received(_tpdo(0.001 * k, k % 15))
        assert (rx.latest["Drive1_TPDO1"].second_sender > 0) is second
    stock = Receiver(CODEC, ["Drive1_TPDO1"], lambda: 0.0, check_e2e=[], credit_cap=cap)
    n = 0
    while stock.latest["Drive1_TPDO1"].second_sender == 0:
        stock.on_sync()
        stock.on_message_received(_tpdo(0.001 * n, n % 15))
        stock.on_message_received(_tpdo(0.5, 0))  # a second producer of 0x181
        n += 1
    assert n == 3  # the doubled stream spends the credit at once: found at the third SYNC


def test_a_repeated_counter_is_a_second_sender_only_with_other_content():
    rx = Receiver(CODEC, ["Drive1_TPDO1"], lambda: 0.0)
    for c in (0, 1, 1, 1):  # frozen sender: the same bytes again -> repeated, dropped, not masquerade
        rx.on_sync()
        rx.on_message_received(_tpdo(0.01, c) if c == 1 else _tpdo(0.0, c))
    assert rx.latest["Drive1_TPDO1"].second_sender == 0 and rx.invalid == 2
    rx.on_sync()
    rx.on_message_received(_tpdo(0.3, 2))  # a forger's counter + 1 ...
    rx.on_message_received(_tpdo(0.02, 2))  # ... and the genuine frame arrives as its repeat with other content
    assert rx.latest["Drive1_TPDO1"].second_sender == 1 and "repeated with other content" in rx.latest["Drive1_TPDO1"].second_detail


def test_frames_under_own_identifiers_and_udp_echoes():
    own = [CODEC.specs[n].frame_id for n in ("SYNC", "Drive1_RPDO1")]
    rx = Receiver(CODEC, ["Drive1_TPDO1"], lambda: 0.0, own_ids=own)
    rx.echo_filter = True
    rpdo = CODEC.encode("Drive1_RPDO1", {"Controlword": 0x0F, "TargetVelocity": 0.2}, 0)
    rx.note_sent(0x201, rpdo)
    rx.on_message_received(can.Message(arbitration_id=0x201, data=rpdo, is_extended_id=False))  # our own echo
    assert rx.echoes == 1 and rx.foreign_own == 0 and rx.received == 0
    forged = CODEC.encode("Drive1_RPDO1", {"Controlword": 0x0F, "TargetVelocity": 0.9}, 1)
    rx.on_message_received(can.Message(arbitration_id=0x201, data=forged, is_extended_id=False))
    assert rx.foreign_own == 1 and rx.foreign_own_ids == {0x201} and rx.unknown == 0


def test_the_fast_virtual_bus_delivers_what_python_cans_virtual_bus_delivers():
    """hw.bus.FastVirtualBus (a cheap copy per receiver instead of a deep copy, issue #13) hands every
    receiver the same frames, field by field, as python-can's own VirtualBus, and a copy of the payload."""
    from can.interfaces.virtual import VirtualBus

    from hw.bus import BusSpec, FastVirtualBus, open_bus

    fast = open_bus(BusSpec("virtual", "fastcopy", None, None, ()))
    assert isinstance(fast, FastVirtualBus)
    ref = can.Bus(interface="virtual", channel="fastcopy", receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel="fastcopy")
    frames = [
        can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True),
        can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
        can.Message(arbitration_id=0x20000004, is_error_frame=True, data=bytes(8)),
        can.Message(arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, is_extended_id=False),
    ]
    fields = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc", "data",
              "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")
    try:
        for msg in frames:
            ref.send(msg)
            want = rx.recv(1.0)
            fast.send(msg)
            payload = bytearray(msg.data)
            msg.data[:] = bytes(len(msg.data))  # the sender reuses its buffer: the receiver keeps its copy
            got = rx.recv(1.0)
            assert got is not None and want is not None
            assert {f: getattr(got, f) for f in fields} == {f: getattr(want, f) for f in fields}
            assert got.data == payload and got.data is not msg.data
            assert abs(got.timestamp - want.timestamp) < 1.0
        assert rx.recv(0.0) is None  # nothing extra
        own = []  # what the fast bus received: the reference bus's frames only, never its own
        while (m := fast.recv(0.0)) is not None:
            own.append(m)
        assert len(own) == len(frames)
    finally:
        for b in (fast, ref, rx):
            b.shutdown()
    assert isinstance(fast, VirtualBus)
