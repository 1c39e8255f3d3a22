"""The bus boundary: the one module that builds and parses CAN frames.

Every :class:`can.Message`, every cantools call and every use of the
``canopen`` stack of the product is here; the master (:mod:`hw.master`), the
supervision (:mod:`hw.watchdog`), the backend (:mod:`hw.backend`) and the
simulated walker (:mod:`sim.walker_node`) talk to the bus through a
:class:`CanPort` and see only signal values in SI units.  The DBC
(``hw/walker.dbc``) is the single source of truth for frame ids, layouts,
scaling, ranges, byte order, node ids, transmission rates and which frames are
E2E protected; this module reads all of that from it:

* node roles, CANopen node ids and wheel indices: ``BU_`` attributes
  ``WQ_Role``, ``CANopenNodeId``, ``WQ_WheelIndex``;
* CANopen COB-IDs are checked against ``function code + node id`` on load, so an
  edited DBC with a wrong id fails loudly instead of talking to the wrong drive;
* E2E: messages with ``E2E_Counter``/``E2E_CRC`` signals and a ``WQ_E2EDataID``;
* rates: ``WQ_SyncDivisor`` (sent on every n-th SYNC) and ``GenMsgCycleTime``.

Parts: :class:`Codec` (the DBC with cantools), :class:`Receiver` (the python-can
listener: decode, then :class:`hw.inbox.Inbox` checks and stores) and
:class:`CanPort` (transmit, and the notifier), :class:`FastVirtualBus` (python-can's
in-process ``virtual`` bus with a cheap per-receiver copy) and :class:`SocketPairBus` (a
python-can bus between two processes of this machine: the simulated walker's process in a
``--realtime`` run).  The traffic log is
:mod:`hw.canlog`; the ``canopen`` stack (SDO, NMT) reaches the bus only through
:meth:`CanPort.send_id` (:mod:`hw.sdo`).
"""

from __future__ import annotations

import logging
import math
import queue
import select
import socket
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools
from can.interfaces.virtual import VirtualBus

from hw.canlog import CanLog
from hw.cia import (  # noqa: F401  (re-exported: the adapter was their home)
    CAN_ERR_BUSOFF,
    CIA402_STATES,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_HALT,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    FC_EMCY,
    FC_HEARTBEAT,
    FC_NMT,
    FC_RPDO1,
    FC_SDO_RX,
    FC_SDO_TX,
    FC_SYNC,
    FC_TPDO1,
    FC_TPDO2,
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
    cia402_state,
)
from hw.e2e import E2ESender, protect
from hw.inbox import SYNC_CREDIT_CAP, Inbox, Latest  # noqa: F401  (Latest re-exported)
from walker_qp.errors import HardwareError

logger = logging.getLogger("walker_qp.hw")

DEFAULT_DBC = Path(__file__).with_name("walker.dbc")


@dataclass(frozen=True)
class NodeInfo:
    """One node of the DBC (``BU_``)."""

    name: str
    node_id: int
    role: str
    wheel_index: int = -1


@dataclass
class _Spec:
    """Encode/decode details of one DBC message."""

    message: Any  # cantools.database.can.Message
    name: str
    frame_id: int
    sender: str
    data_id: int = -1
    crc_index: int = -1
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    sync_divisor: int = 0
    cycle_time_ms: int = 0

    @property
    def e2e(self) -> bool:
        return self.data_id >= 0


def _attr(obj: Any, definitions: dict[str, Any], name: str) -> Any:
    """A DBC attribute's value, the definition's default when unset (ENUM -> its label)."""
    attrs = obj.dbc.attributes if obj.dbc is not None else {}
    d = definitions.get(name)
    value = attrs[name].value if name in attrs else (d.default_value if d is not None else None)
    if d is not None and d.type_name == "ENUM" and isinstance(value, int):
        value = d.choices[value]
    if d is not None and d.type_name in ("INT", "HEX") and isinstance(value, str):
        value = int(value)
    return value


class Codec:
    """The DBC read with cantools: every frame's layout, and frame <-> values.

    Parameters
    ----------
    dbc_path
        The DBC (default: the shipped ``hw/walker.dbc``).

    Raises
    ------
    HardwareError
        If the file does not load, lacks a role, or a COB-ID breaks the CANopen
        ``function code + node id`` rule.
    """

    def __init__(self, dbc_path: str | Path | None = None) -> None:
        path = Path(dbc_path) if dbc_path else DEFAULT_DBC
        try:
            db = cantools.database.load_file(str(path))
        except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as e:
            raise HardwareError(f"cannot load the CAN database {path}: {e}") from e
        if not isinstance(db, cantools.database.can.Database):
            raise HardwareError(f"{path}: not a CAN database (DBC)")
        self.db = db
        self.path = path
        defs = self.db.dbc.attribute_definitions if self.db.dbc is not None else {}
        self.nodes: dict[str, NodeInfo] = {}
        for n in self.db.nodes:
            self.nodes[n.name] = NodeInfo(
                n.name,
                int(_attr(n, defs, "CANopenNodeId") or 0),
                str(_attr(n, defs, "WQ_Role") or "none"),
                int(_attr(n, defs, "WQ_WheelIndex") if _attr(n, defs, "WQ_WheelIndex") is not None else -1),
            )
        by_role: dict[str, list[NodeInfo]] = {}
        for info in self.nodes.values():
            by_role.setdefault(info.role, []).append(info)
        for role in ("controller", "drive", "ft_sensor"):
            if role not in by_role:
                raise HardwareError(f"{path}: no node with WQ_Role {role!r}")
        self.controller = by_role["controller"][0]
        self.ft = by_role["ft_sensor"][0]
        self.estop = by_role.get("estop", [None])[0]
        self.drives = sorted(by_role["drive"], key=lambda d: d.wheel_index)
        if [d.wheel_index for d in self.drives] != [0, 1, 2, 3]:
            raise HardwareError(
                f"{path}: drives must carry WQ_WheelIndex 0..3, got {[(d.name, d.wheel_index) for d in self.drives]}"
            )
        self.specs: dict[str, _Spec] = {}
        self.by_id: dict[int, _Spec] = {}
        for m in self.db.messages:
            spec = _Spec(
                m,
                m.name,
                m.frame_id,
                m.senders[0] if m.senders else "",
                sync_divisor=int(_attr(m, defs, "WQ_SyncDivisor") or 0),
                cycle_time_ms=int(m.cycle_time or 0),
            )
            names = {s.name for s in m.signals}
            if {"E2E_Counter", "E2E_CRC"} <= names:
                spec.data_id = int(_attr(m, defs, "WQ_E2EDataID"))
                crc = m.get_signal_by_name("E2E_CRC")
                if spec.data_id < 0 or crc.length != 8 or crc.start % 8:
                    raise HardwareError(f"{path}: {m.name}: E2E needs a WQ_E2EDataID and a byte-aligned 8-bit E2E_CRC")
                spec.crc_index = crc.start // 8
            for s in m.signals:
                lo = s.minimum if s.minimum is not None else -math.inf
                hi = s.maximum if s.maximum is not None else math.inf
                spec.ranges[s.name] = (float(lo), float(hi))
            self.specs[m.name] = spec
            self.by_id[m.frame_id] = spec
        self._check_cob_ids()

    # -- names of the frames by role ------------------------------------------------
    def drive_msg(self, drive: NodeInfo, kind: str) -> str:
        """Message name of a drive's ``TPDO1``, ``TPDO2``, ``RPDO1``, ``EMCY`` or ``Heartbeat``."""
        return self._by_cob(self._fc(kind) + drive.node_id)

    def node_msg(self, node: NodeInfo, kind: str) -> str:
        return self._by_cob(self._fc(kind) + node.node_id)

    @staticmethod
    def _fc(kind: str) -> int:
        return {"TPDO1": FC_TPDO1, "TPDO2": FC_TPDO2, "RPDO1": FC_RPDO1, "EMCY": FC_EMCY, "Heartbeat": FC_HEARTBEAT}[
            kind
        ]

    def _by_cob(self, cob_id: int) -> str:
        spec = self.by_id.get(cob_id)
        if spec is None:
            raise HardwareError(f"{self.path}: no message with COB-ID 0x{cob_id:03X}")
        return spec.name

    def _check_cob_ids(self) -> None:
        """Every message of a node sits at ``function code + node id`` (CiA 301)."""
        for spec in self.specs.values():
            fid = spec.frame_id
            if fid in (FC_NMT, FC_SYNC):
                continue
            node_id = fid & 0x7F
            if (fid & 0x780) in (0x200, 0x300, 0x400, 0x500):  # RPDOs carry the receiving node's id
                owners = {self.nodes[r].node_id for s in spec.message.signals for r in s.receivers if r in self.nodes}
                who = "received by " + ", ".join(sorted({r for s in spec.message.signals for r in s.receivers}))
            else:
                sender = self.nodes.get(spec.sender)
                owners = {sender.node_id} if sender is not None and sender.node_id else set()
                who = f"sent by {spec.sender}"
            if owners and node_id not in owners:
                raise HardwareError(
                    f"{self.path}: {spec.name} (0x{fid:03X}) is {who} (node(s) "
                    f"{sorted(owners)}) but its COB-ID names node {node_id}"
                )

    # -- frames -------------------------------------------------------------------
    def choice(self, name: str, signal: str, label: str) -> int:
        """Raw value of a named choice (e.g. ``choice("NMT", "NMT_Command", "Start")``)."""
        sig = self.specs[name].message.get_signal_by_name(signal)
        for value, named in (sig.choices or {}).items():
            if str(named) == label:
                return int(value)
        raise HardwareError(f"{name}.{signal} has no choice {label!r}")

    def encode(self, name: str, values: dict[str, Any], counter: int | None = None) -> bytes:
        """Payload of ``name``: values saturated to the DBC ranges, E2E counter and CRC added."""
        spec = self.specs[name]
        v = dict(values)
        for sig, (lo, hi) in spec.ranges.items():
            x = v.get(sig)
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                if x != x:  # NaN never leaves: a command or reading that is not a number is a bug upstream
                    raise HardwareError(f"{name}.{sig}: not a number")
                v[sig] = lo if x < lo else hi if x > hi else x
        if spec.e2e:
            v["E2E_Counter"] = 0 if counter is None else counter
            v["E2E_CRC"] = 0
        data = bytearray(spec.message.encode(v, scaling=True, padding=False, strict=False))
        if spec.e2e:
            protect(data, spec.data_id, spec.crc_index)
        return bytes(data)

    def frame(self, name: str, data: bytes) -> can.Message:
        """A classical CAN frame (11-bit id) of message ``name`` with payload ``data``."""
        spec = self.specs[name]
        return can.Message(
            timestamp=time.time(), arbitration_id=spec.frame_id, data=data, is_extended_id=False, is_rx=False
        )

    def decode(self, spec: _Spec, data: bytes | bytearray, allow_truncated: bool = False) -> dict[str, float]:
        """Scaled signal values (choices as numbers); raises on a wrong length.

        ``allow_truncated`` accepts a shorter frame and decodes only the signals
        it holds (a stock drive's TPDO without the E2E bytes).
        """
        return spec.message.decode(bytes(data), decode_choices=False, scaling=True, allow_truncated=allow_truncated)

    def saturated(self, name: str, values: dict[str, float]) -> bool:
        """True when any value of ``values`` lies outside its DBC range."""
        spec = self.specs[name]
        return any(sig in values and not lo <= values[sig] <= hi for sig, (lo, hi) in spec.ranges.items())

    def rate_hz(self, name: str, control_rate_hz: float) -> float:
        """How often ``name`` is sent: every n-th SYNC or every GenMsgCycleTime ms (0 = on event)."""
        spec = self.specs[name]
        if spec.sync_divisor > 0:
            return control_rate_hz / spec.sync_divisor
        if spec.cycle_time_ms > 0:
            return 1000.0 / spec.cycle_time_ms
        return 0.0


class Receiver(Inbox, can.Listener):
    """Notifier listener: decode each frame with the DBC, then check and store it (:class:`hw.inbox.Inbox`).

    Parameters are those of :class:`hw.inbox.Inbox`; ``passthrough`` names
    identifiers another listener on the same notifier handles (SDO responses
    for the ``canopen`` client), which are then not counted ``unknown``.
    """

    def __init__(
        self,
        codec: Codec,
        accept: Iterable[str],
        clock: Callable[[], float],
        max_delta: int = 3,
        check_e2e: Iterable[str] | None = None,
        handlers: dict[str, Callable[[dict[str, float], float], None]] | None = None,
        fail_safe: dict[str, str] | None = None,
        own_ids: Iterable[int] = (),
        passthrough: Iterable[int] = (),
        credit_cap: float = SYNC_CREDIT_CAP,
    ) -> None:
        super().__init__(codec, accept, clock, max_delta, check_e2e, handlers, fail_safe, own_ids, credit_cap)
        self.passthrough = frozenset(passthrough)

    def on_message_received(self, msg: can.Message) -> None:
        stamp = self.clock()
        data = bytes(msg.data)
        fid = msg.arbitration_id
        if self.echo_filter and self.is_echo(fid, data):
            return
        self.received += 1
        if msg.is_error_frame:
            self.error_frames += 1
            self.error_classes |= fid
            if fid & CAN_ERR_BUSOFF:
                self.bus_off = True
            return
        entry = None if msg.is_extended_id or msg.is_remote_frame else self.stream(fid)
        if entry is None:
            if not msg.is_extended_id and fid in self.own_ids:
                self.foreign(fid)
            elif fid not in self.passthrough:
                self.unknown += 1
            return
        spec, buf = entry
        try:
            values = self.codec.decode(spec, data, buf.allow_truncated)
        except Exception:  # wrong length or layout: the frame is not what the DBC says
            self.reject(spec, buf, data)
            return
        self.accept(spec, buf, values, data, stamp)

    def on_error(self, exc: Exception) -> None:
        """The bus raised in the notifier thread (device unplugged, bus-off on some interfaces)."""
        self.count_error(exc)
        time.sleep(0.001)  # a persistently failing recv must not spin the notifier thread at 100 % CPU

    def count_error(self, exc: Exception) -> None:
        """A receive error, counted for the watchdogs (``bus_error``)."""
        self.exception_count += 1
        if len(self.exceptions) < 100:
            self.exceptions.append(f"{type(exc).__name__}: {exc}")


class CanPort:
    """One node's connection to the bus: codec, notifier, receiver, log and transmit.

    Parameters
    ----------
    bus
        An open python-can bus (this port shuts it down on :meth:`close`).
    codec
        The DBC.
    receiver
        Listener for the frames this side consumes.
    log
        Optional traffic log (sees every frame received and sent).
    tx_timeout_s
        ``bus.send`` timeout: a full transmit queue (bus-off) fails fast instead
        of blocking the control loop.
    channel
        Channel name written into the log for sent frames.
    """

    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        receiver: Receiver,
        log: CanLog | None = None,
        tx_timeout_s: float = 0.001,
        channel: str | None = None,
    ) -> None:
        self.bus, self.codec, self.receiver, self.log = bus, codec, receiver, log
        self.tx_timeout_s = tx_timeout_s
        if channel is None:  # the name frames received on this bus carry (virtual: channel_id)
            channel = getattr(bus, "channel_id", None) or getattr(bus, "channel", None)
            channel = channel if isinstance(channel, str) else "can0"
        self.channel = channel.replace(" ", "_")  # candump lines split on spaces
        # udp_multicast hands a sender its own datagrams back: remove them by content
        receiver.echo_filter = type(bus).__name__ == "UdpMulticastBus"
        self.sent = 0
        self.tx_errors = 0
        self.last_tx_error = ""
        self._senders: dict[str, E2ESender] = {n: E2ESender() for n, s in codec.specs.items() if s.e2e}
        self.notifier: can.Notifier | None = None
        self._extra: list[can.Listener] = []
        self.closed = False

    def start(self, poll_s: float = 0.02) -> None:
        """Start receiving (python-can Notifier thread)."""
        listeners: list[Any] = [self.receiver, *self._extra]
        if self.log is not None:
            # its method, not the log: the notifier's stop() stops its listeners, and the notifier is stopped
            # for a real-time walk (stop_notifier) while the log goes on; close() stops the log itself
            listeners.append(self.log.on_message_received)
        self.notifier = can.Notifier(self.bus, listeners, timeout=poll_s)

    def stop_notifier(self) -> None:
        """Stop the notifier thread; :meth:`pump` receives in the caller's thread from then on."""
        if self.notifier is not None:
            self.notifier.stop(timeout=2.0)
            self.notifier = None

    def pump(self, until_s: float, done: Callable[[], bool] | None = None) -> None:
        """Receive and dispatch frames in the calling thread until ``until_s`` (``time.monotonic``) or ``done()``.

        What the notifier thread does (every listener sees every frame on arrival; receive errors
        are counted), in the control thread of a real-time walk: no second thread contends for the
        interpreter lock while the control thread waits for its frames or its deadline (issue #13).
        """
        listeners: list[can.Listener] = [self.receiver, *self._extra]
        if self.log is not None:
            listeners.append(self.log)
        bus = self.bus
        while done is None or not done():
            left = until_s - time.monotonic()
            try:
                msg = bus.recv(left if left > 0.0 else 0.0)
            except Exception as e:  # as in the notifier: counted, the watchdogs decide
                self.receiver.count_error(e)
                if left <= 0.0:
                    return
                time.sleep(min(left, 0.001))  # a failing bus must not spin the control thread
                continue
            if msg is None:  # the time is up (or, at 0, nothing is waiting)
                return
            for listener in listeners:
                try:
                    listener.on_message_received(msg)
                except Exception as e:
                    self.receiver.count_error(e)

    def add_listener(self, listener: can.Listener) -> None:
        """Another listener on this port's notifier (the ``canopen`` network)."""
        self._extra.append(listener)
        if self.notifier is not None:
            self.notifier.add_listener(listener)

    def next_counter(self, name: str) -> int:
        """The E2E counter the next frame of ``name`` will carry (-1: not protected)."""
        sender = self._senders.get(name)
        return sender.counter if sender is not None else -1

    def payload(self, name: str, values: dict[str, Any]) -> bytes:
        """Encoded payload with this port's next E2E counter for ``name``."""
        sender = self._senders.get(name)
        return self.codec.encode(name, values, sender.next() if sender is not None else None)

    def send(self, name: str, values: dict[str, Any] | None = None) -> bool:
        """Encode and transmit ``name``; False (and counted) when the bus refuses."""
        try:
            data = self.payload(name, values or {})
        except HardwareError as e:
            self.tx_errors += 1
            self.last_tx_error = str(e)
            return False
        return self.send_raw(name, data)

    def send_raw(self, name: str, data: bytes) -> bool:
        """Transmit an already encoded payload (the simulated node's fault injection uses this)."""
        return self.send_id(self.codec.specs[name].frame_id, data)

    def send_id(self, frame_id: int, data: bytes) -> bool:
        """Transmit a classical frame by identifier (SDO and NMT from the ``canopen`` stack)."""
        msg = can.Message(
            timestamp=time.time(),
            arbitration_id=frame_id,
            data=data,
            is_extended_id=False,
            is_rx=False,
            channel=self.channel,
        )
        self.receiver.note_sent(frame_id, bytes(data))
        try:
            self.bus.send(msg, timeout=self.tx_timeout_s)
        except (can.CanError, OSError, ValueError) as e:
            self.tx_errors += 1
            self.last_tx_error = f"{type(e).__name__}: {e}"
            return False
        self.sent += 1
        if self.log is not None:
            self.log.on_message_received(msg)
        return True

    def bus_state(self) -> str:
        """``active``, ``passive`` or ``error`` (bus-off) as the interface reports it."""
        try:
            return str(self.bus.state.name).lower()
        except Exception:  # an interface without state support
            return "active"

    def close(self) -> None:
        """Stop the notifier, flush the log, shut the bus down (idempotent)."""
        if self.closed:
            return
        self.closed = True
        try:
            if self.notifier is not None:
                self.notifier.stop(timeout=2.0)
        finally:
            try:
                if self.log is not None:
                    self.log.stop()
            finally:
                self.bus.shutdown()


class FastVirtualBus(VirtualBus):
    """python-can's in-process ``virtual`` bus, with a cheap copy of each frame per receiver.

    :meth:`can.interfaces.virtual.VirtualBus.send` gives every receiver ``copy.deepcopy`` of the
    message: 31 us a frame on this machine (load 8) against 5.5 us for a new
    :class:`can.Message` with the same fields, which is what this ``send`` makes -- the same
    identifier, flags, DLC, payload (copied), timestamp, channel and ``is_rx`` as python-can's.
    On the virtual bus the simulated walker lives in the controller's process, so every frame is
    copied on the interpreter lock the control thread needs: at 1 kHz about 26 frames a cycle,
    ~0.65 ms of the 1 ms period in deep copies alone (issue #13).  Everything else (queues,
    channels, receive, shutdown) is python-can's own.
    """

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=timestamp,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=self.channel_id,
                dlc=msg.dlc,
                data=bytearray(msg.data),
                is_fd=msg.is_fd,
                is_rx=bus_queue is not self.queue,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
            )
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


#: One frame on a :class:`SocketPairBus`: timestamp, identifier, flags, DLC, data length, 8 data bytes.
_WIRE = struct.Struct("<dIBBB8s")
_EXT, _RTR, _ERR = 1, 2, 4
#: Socket buffer of a :class:`SocketPairBus` end [bytes]: ~0.5 s of 1 kHz traffic, so a peer that
#: stalls for a moment does not make sends fail (a peer gone for longer: the watchdogs stop the walker).
SOCKETPAIR_BUFFER = 4 * 1024 * 1024


class SocketPairBus(can.BusABC):
    """A python-can bus over one end of an ``AF_UNIX`` ``SOCK_SEQPACKET`` socket pair.

    Two processes of one machine, one frame per datagram (kernel-ordered, never split, never
    merged), no kernel module (SocketCAN's ``vcan`` is not everywhere) and none of python-can's
    ``udp_multicast`` costs (msgpack, echo of one's own frames).  ``--realtime`` runs with the
    simulated walker put the walker in a process of its own on such a pair (issue #13): the
    controller still sees a python-can bus, the code path of real hardware.

    A peer that closed its end (its process ended or died) makes every receive raise
    :class:`can.CanOperationError` (a receive error: the watchdogs stop the walker); a send
    the socket cannot take now raises it too (counted by :class:`CanPort` as a transmit error).

    Parameters
    ----------
    channel
        The file descriptor of an inherited socket end (``python -m sim.walker_node --can
        socketpair:FD``), when ``sock`` is not given.
    sock
        An open socket end (:meth:`pair`); the bus owns it and closes it on :meth:`shutdown`.
    """

    def __init__(self, channel: Any = None, sock: socket.socket | None = None, **kwargs: Any) -> None:
        if sock is None:
            try:
                sock = socket.socket(fileno=int(channel))
            except (TypeError, ValueError, OSError) as e:
                raise can.CanInitializationError(f"socketpair:{channel}: not an open socket descriptor ({e})") from e
        kwargs.pop("bitrate", None)
        kwargs.pop("receive_own_messages", None)
        self._sock = sock
        self._fd = sock.fileno()
        self.peer_closed = False
        self.channel_id = f"socketpair{self._fd}"
        self.channel_info = f"socketpair fd {self._fd}"
        super().__init__(channel=self.channel_id, **kwargs)

    @classmethod
    def pair(cls) -> tuple[SocketPairBus, socket.socket]:
        """A bus on one end and the other end (for a child process: pass its ``fileno()``)."""
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        for s in (a, b):
            for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
                try:
                    s.setsockopt(socket.SOL_SOCKET, opt, SOCKETPAIR_BUFFER)
                except OSError:
                    pass
        return cls(sock=a), b

    def fileno(self) -> int:
        return self._fd

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        flags = (_EXT if msg.is_extended_id else 0) | (_RTR if msg.is_remote_frame else 0)
        flags |= _ERR if msg.is_error_frame else 0
        data = bytes(msg.data)
        if len(data) > 8:
            raise can.CanOperationError(f"socketpair: {len(data)} data bytes: classical CAN frames only")
        try:
            self._sock.send(
                _WIRE.pack(msg.timestamp, msg.arbitration_id, flags, msg.dlc, len(data), data), socket.MSG_DONTWAIT
            )
        except BlockingIOError as e:
            raise can.CanOperationError("socketpair: the peer is not reading (send buffer full)") from e
        except OSError as e:
            raise can.CanOperationError(f"socketpair: {e.strerror or e}") from e

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.peer_closed:
            if timeout:
                time.sleep(min(timeout, 0.02))  # a dead peer must not spin a receive loop
            raise can.CanOperationError("socketpair: the peer closed its end")
        try:
            raw = self._sock.recv(64, socket.MSG_DONTWAIT)
        except BlockingIOError:
            if timeout is not None and timeout <= 0:
                return None, False
            try:
                ready, _, _ = select.select([self._fd], [], [], timeout)
            except (OSError, ValueError) as e:
                raise can.CanOperationError(f"socketpair: {e}") from e
            if not ready:
                return None, False
            try:
                raw = self._sock.recv(64, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return None, False
            except (ConnectionResetError, BrokenPipeError):
                raw = b""
            except OSError as e:
                raise can.CanOperationError(f"socketpair: {e.strerror or e}") from e
        except (ConnectionResetError, BrokenPipeError):  # closed with frames of ours unread
            raw = b""
        except OSError as e:
            raise can.CanOperationError(f"socketpair: {e.strerror or e}") from e
        if not raw:
            self.peer_closed = True
            raise can.CanOperationError("socketpair: the peer closed its end")
        if len(raw) != _WIRE.size:
            raise can.CanOperationError(f"socketpair: a datagram of {len(raw)} bytes is not a frame")
        stamp, fid, flags, dlc, size, data = _WIRE.unpack(raw)
        msg = can.Message(
            timestamp=stamp,
            arbitration_id=fid,
            is_extended_id=bool(flags & _EXT),
            is_remote_frame=bool(flags & _RTR),
            is_error_frame=bool(flags & _ERR),
            dlc=dlc,
            data=data[: min(size, 8)],
            channel=self.channel_id,
            is_rx=True,
        )
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._sock.close()
        except OSError:
            pass
