"""Opening the walker's bus from the command line or the config: :func:`make_can_backend`.

Resolves the bus (:mod:`hw.bus`), loads the DBC and the node files, prints the
bus load, applies the real-time settings, opens the controller's bus and, on a
bus no hardware can be on (``virtual``) or with ``--sim-node``, builds the
simulated walker on a bus of its own through the caller's factory (``hw`` does
not import ``sim``).
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from hw.adapter import Codec, SocketPairBus, logger
from hw.backend import CanBackend, SimNode
from hw.bus import BusSpec, bus_bitrate, bus_load, open_bus, resolve_bus
from hw.nodes import load_nodes
from hw.realtime import configure_realtime, restore
from walker_qp.config import WalkerConfig
from walker_qp.errors import HardwareError

#: Builds the simulated node on its own bus: ``factory(bus, codec, mode)``.
NodeFactory = Callable[[can.BusABC, Codec, str], SimNode]
#: Starts the simulated node in a process of its own on the given socket end:
#: ``factory(peer, fifo_priority, cpu)``.
ProcessFactory = Callable[[socket.socket, int, int], SimNode]


def make_can_backend(
    can_arg: str | None,
    cfg: WalkerConfig,
    scenario: Any = None,
    seed: int | None = None,
    *,
    realtime: bool = False,
    log_path: str | Path | None = None,
    bitrate: int | None = None,
    options: tuple[tuple[str, Any], ...] = (),
    node_factory: NodeFactory | None = None,
    sim_node: bool | None = None,
    quiet: bool = False,
    nodes_dir: str | Path | None = None,
    process_factory: ProcessFactory | None = None,
) -> CanBackend:
    """Open the bus ``--can`` (or ``[can]``) names and build the backend; print the bus load.

    Parameters
    ----------
    can_arg
        ``INTERFACE:CHANNEL``, ``auto[:SECTION]`` or None (the config's bus, else
        the simulated walker on a virtual bus).
    cfg
        Configuration.
    scenario, seed
        Passed to ``node_factory`` through its closure by the caller (kept for the
        historical signature).
    realtime
        Absolute-deadline SYNCs, SCHED_FIFO / CPU pinning as ``[can]`` asks.
    log_path
        CAN traffic log path (None: none).
    bitrate, options
        Override the config's bitrate; extra python-can bus arguments.
    node_factory
        Builds the simulated node on its own bus.
    sim_node
        Run the simulated node (default: only on a ``virtual`` bus, where no
        hardware can answer).
    quiet
        No bus-load and summary lines on stderr.
    nodes_dir
        Node configuration files (default: the shipped ``hw/nodes``).
    process_factory
        With ``realtime`` on the simulated walker's ``virtual`` bus (no hardware named, no
        ``--sim-node``): the node runs in a process of its own on a :class:`hw.adapter.SocketPairBus`
        instead of in this one, so it does not share this interpreter's lock with the control thread
        (issue #13).  Simulated-time runs keep the in-process, SYNC-driven node (deterministic).
    """
    spec = resolve_bus(can_arg, cfg.can, bitrate, options)
    if spec is None:
        raise HardwareError("--can none selects the in-memory simulator, not a CAN backend")
    want_node = spec.simulated if sim_node is None else sim_node
    if want_node and node_factory is None:
        raise HardwareError(f"{spec.label}: nothing answers on a virtual bus without the simulated walker node")
    codec = Codec(cfg.can.dbc_path or None)
    nodes = load_nodes(codec, nodes_dir, cfg.can.heartbeat_timeout_s)
    rate = bus_bitrate(spec, cfg.can)
    load = bus_load(codec, cfg.control.rate_hz, rate)
    if not quiet:
        print(load.describe(spec.label), file=sys.stderr)
    elif load.overloaded:
        logger.warning(load.describe(spec.label))
    node = None
    bus: can.BusABC
    own_process = bool(realtime and want_node and spec.simulated and sim_node is None and process_factory is not None)
    label = spec.label
    if own_process:  # started before the real-time setup: the child must not inherit this thread's
        assert process_factory is not None  # SCHED_FIFO and CPU while it imports (it sets its own)
        bus, peer = SocketPairBus.pair()
        label = f"{spec.label} (simulated walker in its own process, socketpair)"
        try:
            node = process_factory(peer, _node_priority(cfg.can.sched_fifo_priority), _node_cpu(cfg.can.cpu))
        except BaseException:
            peer.close()
            bus.shutdown()
            raise
    rt: dict[str, str] = {}
    if realtime:
        rt = configure_realtime(cfg.can.sched_fifo_priority, cfg.can.cpu)
        for key, text in rt.items():
            if not quiet:
                print(f"realtime {key}: {text}", file=sys.stderr)
    if not own_process:
        bus = open_bus(spec)
    try:
        if want_node and not own_process:
            assert node_factory is not None
            node_bus = open_bus(BusSpec(spec.interface, spec.channel, spec.bitrate, spec.context, spec.options))
            try:
                node = node_factory(node_bus, codec, "free" if realtime else "sync")
            except BaseException:
                node_bus.shutdown()
                raise
    except BaseException:
        if node is not None:
            node.stop()
        bus.shutdown()
        if realtime:
            restore()
        raise
    try:
        return CanBackend(
            cfg,
            bus,
            codec,
            node,
            realtime=realtime,
            log_path=log_path,
            label=label,
            load=load,
            realtime_report=rt,
            quiet=quiet,
            channel=spec.channel,
            nodes=nodes,
        )
    except BaseException:
        if node is not None:
            node.stop()  # idempotent: the backend may have stopped it already
        if realtime:
            restore()
        raise


def _node_priority(control_priority: int) -> int:
    """The simulated node process's SCHED_FIFO priority: below the control thread's (0: none)."""
    return max(1, control_priority - 10) if control_priority > 0 else 0


def _node_cpu(control_cpu: int) -> int:
    """The simulated node process's CPU: another one than the pinned control thread's (-1: none)."""
    if control_cpu < 0 or not hasattr(os, "sched_getaffinity"):
        return -1
    others = sorted(c for c in os.sched_getaffinity(0) | {control_cpu} if c != control_cpu)
    return others[0] if others else -1
