"""Opening the CAN bus from the command line or the config, and the bus load it must carry.

``--can INTERFACE:CHANNEL`` names any python-can interface (``socketcan:can0``,
``pcan:PCAN_USBBUS1``, ``kvaser:0``, ``slcan:/dev/ttyACM0@115200``,
``virtual:walker0``...); the bitrate comes from ``[can] bitrate`` (or
``--bitrate``).  ``--can auto`` (or ``auto:SECTION``) hands everything to
python-can's own configuration: the ``CAN_INTERFACE`` / ``CAN_CHANNEL`` /
``CAN_BITRATE`` / ``CAN_CONFIG`` environment variables and the ``[default]`` (or
``[SECTION]``) table of ``~/.canrc`` / ``can.ini``.  With no bus named anywhere,
the simulated walker is used on a ``virtual`` bus: a python-can config file
never makes the default run drive real hardware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import can

from hw.adapter import Codec, FastVirtualBus, SocketPairBus
from walker_qp.config import CanConfig
from walker_qp.errors import HardwareError

#: Channel of the simulated walker's virtual bus when no hardware is named.
SIM_CHANNEL = "walker_qp_sim"

#: ``--can`` values that select the in-memory simulator (no bus at all).
NO_BUS = ("none", "memory")

#: Interfaces of our own (:mod:`hw.adapter`), besides python-can's: ``socketpair:FD`` is the
#: inherited end of the socket pair a simulated walker process is given (``python -m sim.walker_node``).
OWN_INTERFACES = ("socketpair",)

#: A bus load above this fraction of the bitrate is warned about.
LOAD_WARN = 0.70


@dataclass(frozen=True)
class BusSpec:
    """Which bus to open.

    ``interface`` None means python-can's configuration decides (``--can auto``).
    """

    interface: str | None
    channel: str | None
    bitrate: int | None
    context: str | None = None
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def label(self) -> str:
        if self.interface is None:
            return f"python-can config [{self.context or 'default'}]"
        return f"{self.interface}:{self.channel}" if self.channel else self.interface

    @property
    def simulated(self) -> bool:
        """A bus no hardware can be on (only the simulated node answers there)."""
        return self.interface == "virtual"


def _value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_options(pairs: list[str] | None) -> tuple[tuple[str, Any], ...]:
    """``KEY=VALUE`` strings (``--can-opt``) as python-can keyword arguments."""
    out = []
    for p in pairs or []:
        key, sep, val = p.partition("=")
        if not sep or not key:
            raise HardwareError(f"--can-opt {p!r}: expected KEY=VALUE (a python-can bus argument)")
        out.append((key.strip(), _value(val.strip())))
    return tuple(out)


def resolve_bus(
    text: str | None, cfg: CanConfig, bitrate: int | None = None, options: tuple[tuple[str, Any], ...] = ()
) -> BusSpec | None:
    """The bus ``--can`` (or, when it is absent, the ``[can]`` config) names.

    Returns None for ``--can none`` / ``--can memory`` (the in-memory simulator).

    Raises
    ------
    HardwareError
        For an interface python-can does not know (the message lists the known ones).
    """
    rate = bitrate if bitrate is not None else cfg.bitrate
    if text is None:
        if not cfg.interface:
            return BusSpec("virtual", SIM_CHANNEL, rate, options=options)
        text = f"{cfg.interface}:{cfg.channel}" if cfg.channel else cfg.interface
    text = text.strip()
    if text.lower() in NO_BUS:
        return None
    interface, _, channel = text.partition(":")
    interface = interface.strip().lower()
    if interface == "auto":
        return BusSpec(None, None, bitrate, context=channel or None, options=options)
    if interface not in can.VALID_INTERFACES and interface not in OWN_INTERFACES:
        raise HardwareError(
            f"--can {text!r}: unknown python-can interface {interface!r}; known: "
            f"{', '.join(sorted(can.VALID_INTERFACES))} (or 'auto' for python-can's config, "
            f"'none' for the in-memory simulator)"
        )
    if not channel and interface == cfg.interface.lower():
        channel = cfg.channel
    return BusSpec(interface, channel or None, rate, options=options)


def check_can_flags(
    bitrate: int | None = None, sched_fifo: int | None = None, cpu: int | None = None
) -> dict[str, Any]:
    """The ``[can]`` overrides the command line asks for, each checked against its config range.

    Returns the ``{"can": {...}}`` table to merge.

    Raises
    ------
    HardwareError
        Naming the flag, its value and the accepted range (exit 2 at the entry point).
    """
    import dataclasses

    ranges = {f.name: f.metadata for f in dataclasses.fields(CanConfig)}
    out: dict[str, Any] = {}
    for flag, key, value in (
        ("--bitrate", "bitrate", bitrate),
        ("--sched-fifo", "sched_fifo_priority", sched_fifo),
        ("--cpu", "cpu", cpu),
    ):
        if value is None:
            continue
        md = ranges[key]
        lo, hi, unit = md.get("lo"), md.get("hi"), md.get("unit", "")
        if (
            isinstance(value, bool)
            or not isinstance(value, int)
            or (lo is not None and value < lo)
            or (hi is not None and value > hi)
        ):
            raise HardwareError(
                f"{flag} {value!r}: must be an integer in [{lo}, {hi}]{f' {unit}' if unit != '-' else ''} "
                f"(config can.{key})"
            )
        out[key] = value
    return {"can": out} if out else {}


def bus_bitrate(spec: BusSpec, cfg: CanConfig) -> int:
    """The bitrate the bus runs at (python-can's config for ``auto``), for the load figure."""
    if spec.bitrate:
        return int(spec.bitrate)
    try:
        got = can.util.load_config(context=spec.context).get("bitrate")
    except Exception:
        got = None
    return int(got) if got else int(cfg.bitrate)


def open_bus(spec: BusSpec) -> can.BusABC:
    """Open ``spec`` with python-can; errors say what to check.

    Raises
    ------
    HardwareError
        When the interface is missing or the channel does not open.
    """
    kwargs: dict[str, Any] = dict(spec.options)
    if spec.interface is not None:
        kwargs["interface"] = spec.interface
        if spec.channel is not None:
            kwargs["channel"] = spec.channel
    if spec.bitrate is not None:
        kwargs["bitrate"] = int(spec.bitrate)
    if spec.context is not None:
        kwargs["context"] = spec.context
    if spec.interface == "udp_multicast":
        kwargs.setdefault("hop_limit", 0)  # TTL 0: the datagrams never leave this machine (simulated walker only)
        kwargs.setdefault("fd", False)  # classical CAN frames, as on the walker
    else:
        kwargs.setdefault("receive_own_messages", False)
    try:
        if spec.interface == "socketpair":
            return SocketPairBus(channel=spec.channel)
        if spec.interface == "virtual" and spec.context is None:
            kwargs.pop("interface")
            return FastVirtualBus(**kwargs)
        return can.Bus(**kwargs)
    except can.CanInterfaceNotImplementedError as e:
        raise HardwareError(
            f"CAN interface {spec.label} is not available here: {e} (is its driver / python-can extra "
            f"installed? e.g. pip install 'python-can[{spec.interface}]')"
        ) from e
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as e:
        hint = ""
        if spec.interface == "socketcan":
            ch = spec.channel or "can0"
            hint = (
                f"; is {ch} up? sudo ip link set {ch} up type can bitrate {spec.bitrate or 1000000} "
                f"(check with: ip -details link show {ch})"
            )
        raise HardwareError(f"cannot open CAN bus {spec.label}: {type(e).__name__}: {e}{hint}") from e


def frame_bits(dlc: int, worst_case: bool = True) -> int:
    """Bits on the wire of one classical CAN frame with an 11-bit id and ``dlc`` data bytes.

    ``47 + 8 n`` bits including the 3-bit interframe space; the worst-case bit
    stuffing adds ``floor((34 + 8 n - 1) / 4)`` (Davis et al., 2007).
    """
    base = 47 + 8 * dlc
    return base + ((34 + 8 * dlc - 1) // 4 if worst_case else 0)


@dataclass
class BusLoad:
    """Load the control rate implies (worst-case stuffing) and without stuffing."""

    bitrate: int
    control_rate_hz: float
    frames_per_s: float
    bits_per_s: float
    nominal_bits_per_s: float
    per_message: dict[str, float] = field(default_factory=dict)

    @property
    def load(self) -> float:
        return self.bits_per_s / self.bitrate

    @property
    def nominal(self) -> float:
        return self.nominal_bits_per_s / self.bitrate

    @property
    def frames_per_cycle(self) -> float:
        return self.frames_per_s / self.control_rate_hz

    @property
    def overloaded(self) -> bool:
        return self.load > LOAD_WARN

    def describe(self, label: str) -> str:
        text = (
            f"CAN {label} at {self.bitrate / 1000:.0f} kbit/s: {self.frames_per_cycle:.1f} frames/cycle at "
            f"{self.control_rate_hz:.0f} Hz = {self.frames_per_s:.0f} frames/s, bus load {100 * self.load:.1f} % "
            f"(worst-case bit stuffing; {100 * self.nominal:.1f} % without)"
        )
        if self.overloaded:
            text += (
                f" -- WARNING: above {100 * LOAD_WARN:.0f} % of the bitrate: frames will be late or lost; lower "
                "the control rate or raise the bitrate"
            )
        return text


def bus_load(codec: Codec, control_rate_hz: float, bitrate: int) -> BusLoad:
    """Bus load from the DBC's transmission rates (``WQ_SyncDivisor``, ``GenMsgCycleTime``)."""
    frames = bits = nominal = 0.0
    per: dict[str, float] = {}
    for name, spec in codec.specs.items():
        rate = codec.rate_hz(name, control_rate_hz)
        if rate <= 0.0 or not math.isfinite(rate):
            continue
        dlc = spec.message.length
        frames += rate
        b = rate * frame_bits(dlc)
        bits += b
        nominal += rate * frame_bits(dlc, worst_case=False)
        per[name] = b / bitrate
    return BusLoad(int(bitrate), float(control_rate_hz), frames, bits, nominal, per)
