"""Entry point: ``python -m walker_qp.run``.

With no hardware named it runs the default scenario (a walk with a fall) against
the simulated walker, as fast as the machine allows, shows progress, prints a
summary and writes the per-cycle MCAP log.  ``--json`` prints one JSON object
instead of the human summary.  This module is the only one in ``walker_qp``
that reaches into ``sim`` and ``hw`` (lazily, to build the backend).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from walker_qp.config import WalkerConfig, load_config, merge
from walker_qp.controller import Controller, make_solver
from walker_qp.cyclelog import SUMMARY_TOPIC, CycleLogWriter, dumps, read_cycles
from walker_qp.errors import ConfigError, WalkerError
from walker_qp.log import logger
from walker_qp.loop import run_loop, summarize
from walker_qp.runstats import RunStats
from walker_qp.startup import check_safety_zone
from walker_qp.types import WalkerBackend


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m walker_qp.run", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, help="walker TOML config (defaults: thesis values)")
    p.add_argument("--scenario", type=Path, help="scenario TOML (default: the shipped 'default' walk with a fall)")
    p.add_argument("--duration", type=float, help="simulated duration [s] (default: the scenario's)")
    p.add_argument("--rate-hz", type=float, help="control rate, 100-1000 Hz (default: config, 200 Hz)")
    p.add_argument("--solver", help="QP backend (default: config qp.solver)")
    p.add_argument(
        "--trigger",
        choices=("stride_comb", "xcom", "sgc", "safety_zone", "none", "learned"),
        help="fall trigger (default: config)",
    )
    p.add_argument("--seed", type=int, help="noise seed (default: the scenario's)")
    p.add_argument("--realtime", action="store_true", help="pace the loop at the control rate (wall clock)")
    p.add_argument(
        "--can",
        metavar="INTERFACE:CHANNEL",
        help="CAN bus: socketcan:can0, pcan:PCAN_USBBUS1, kvaser:0, slcan:/dev/ttyACM0@115200, virtual:walker0 "
        "(any python-can interface); 'auto[:SECTION]' = python-can's own config (CAN_* env, ~/.canrc); "
        "'none' = in-memory simulator (default: the [can] config, else the simulated walker on a virtual bus)",
    )
    p.add_argument(
        "--backend",
        choices=("can", "memory"),
        default="can",
        help="'can' (default): the walker over CAN (simulated node on a virtual bus unless --can names hardware); "
        "'memory': the in-memory simulator, no bus",
    )
    p.add_argument("--bitrate", type=int, help="CAN bitrate [bit/s] (default: config can.bitrate, 1000000)")
    p.add_argument("--can-opt", action="append", metavar="KEY=VALUE", help="extra python-can bus argument (repeatable)")
    p.add_argument(
        "--can-log",
        type=Path,
        help="CAN traffic log; .log (candump), .asc or .blf by suffix (default: next to the cycle log, <name>.can.log)",
    )
    p.add_argument("--no-can-log", action="store_true", help="do not record the CAN traffic")
    p.add_argument(
        "--sched-fifo",
        type=int,
        metavar="PRIO",
        help="with --realtime: SCHED_FIFO priority 1-99 for the control thread (default: config can.sched_fifo_priority)",
    )
    p.add_argument(
        "--cpu", type=int, help="with --realtime: pin the control thread to this CPU (default: config can.cpu)"
    )
    p.add_argument(
        "--can-nodes",
        type=Path,
        metavar="DIR",
        help="node configuration files written over SDO at start (default: the shipped hw/nodes)",
    )
    p.add_argument(
        "--sim-node",
        action="store_true",
        help="also run the simulated walker node on the named bus (e.g. --can socketcan:vcan0 --sim-node)",
    )
    p.add_argument("--log", type=Path, help="cycle log path (default: runs/walker-<time>.mcap)")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write the ch. 7-8 figures as PNG into DIR")
    p.add_argument("--json", action="store_true", help="print one JSON object with the run's figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


@dataclass
class RunResult:
    """What a run measured (also what ``--json`` prints).

    ``records``: the cycle records, kept in memory only when ``--plot`` needs them; otherwise
    read back from the cycle log on first access (a long run's memory does not grow with it).
    """

    summary: dict[str, Any]
    kept: list[dict[str, Any]] | None = None
    log_path: Path | None = None

    @property
    def records(self) -> list[dict[str, Any]]:
        if self.kept is None:
            self.kept = read_cycles(self.log_path) if self.log_path is not None else []
        return self.kept


def resolve_config(
    args: argparse.Namespace, scenario_overrides: dict[str, Any], scenario_name: str | None = None
) -> WalkerConfig:
    """Config file, then the scenario's overrides, then command-line flags.

    An error in the scenario's ``[controller.*]`` tables names the scenario file and the
    key's full path (``controller.trigger.kind``).
    """
    cfg = load_config(args.config)
    if scenario_overrides:
        try:
            cfg = merge(cfg, scenario_overrides, "controller")
        except ConfigError as e:
            raise ConfigError(f"{scenario_name or 'scenario'}: {e}") from e
    cli: dict[str, Any] = {}
    if args.rate_hz is not None:
        cli.setdefault("control", {})["rate_hz"] = float(args.rate_hz)
    if args.solver:
        cli.setdefault("qp", {})["solver"] = args.solver
    if args.trigger:
        cli.setdefault("trigger", {})["kind"] = args.trigger
    return merge(cfg, cli) if cli else cfg


def check_stability(cfg: WalkerConfig) -> list[str]:
    """Refuse admittance parameters outside the exact stable region (ch. 5 analysis)."""
    try:
        from walker_qp.analysis.stability import check_admittance
    except ImportError:  # analysis package not installed in this build
        return []
    return check_admittance(cfg)


def make_backend(args: argparse.Namespace, cfg: WalkerConfig, scenario: Any) -> WalkerBackend:
    """The walker behind the loop.

    The bus ``--can`` (or the ``[can]`` config) names; with none named, the
    simulated walker node on a ``virtual`` bus (same frames, codec and watchdogs
    as hardware).  ``--backend memory`` or ``--can none``: the in-memory
    simulator, no bus.
    """
    from sim.backend import InMemoryBackend

    can_arg = getattr(args, "can", None)
    try:
        from hw.bus import check_can_flags, parse_options
    except ImportError as e:
        raise WalkerError(f"the CAN layer (hw) is not available: {e}; use --backend memory") from e
    # nonsense CAN flags are refused whatever the backend (exit 2 naming the flag)
    flags = check_can_flags(
        getattr(args, "bitrate", None), getattr(args, "sched_fifo", None), getattr(args, "cpu", None)
    )
    options = parse_options(getattr(args, "can_opt", None))
    if getattr(args, "backend", "can") == "memory" or (can_arg or "").strip().lower() in ("none", "memory"):
        return InMemoryBackend(cfg, scenario, seed=args.seed)
    from hw.connect import make_can_backend
    from sim.walker_node import node_factory, process_factory

    if flags:
        cfg = merge(cfg, flags)
    can_log = None
    if cfg.can.log and not getattr(args, "no_can_log", False):
        can_log = (
            getattr(args, "can_log", None)
            or cfg.can.log_path
            or (
                args.log.with_suffix(".can.log")
                if args.log
                else Path("runs") / f"walker-{time.strftime('%Y%m%d-%H%M%S')}.can.log"
            )
        )
    return make_can_backend(
        can_arg,
        cfg,
        scenario,
        seed=args.seed,
        realtime=bool(args.realtime),
        log_path=can_log,
        bitrate=getattr(args, "bitrate", None),
        options=options,
        node_factory=node_factory(cfg, scenario, args.seed),
        sim_node=True if getattr(args, "sim_node", False) else None,
        nodes_dir=getattr(args, "can_nodes", None),
        process_factory=process_factory(cfg, scenario, args.seed),
    )


def human_summary(s: dict[str, Any]) -> str:
    def f(v: Any, unit: str = "", nd: int = 3) -> str:
        return "-" if v is None else (f"{v:.{nd}f}{unit}" if isinstance(v, float) else f"{v}{unit}")

    lines = [
        f"walker_qp: scenario '{s['scenario']}', {s['cycles']} cycles = {s['sim_duration_s']:.1f} s simulated "
        f"at {s['control_rate_hz']:.0f} Hz in {s['wall_time_s']:.1f} s wall",
        f"  QP ({s['solver']}): solve p50 {s['qp_solve_us_p50']:.1f} us, p99 {s['qp_solve_us_p99']:.1f} us; "
        f"controller step p50 {s['step_us_p50']:.0f} us, p99 {s['step_us_p99']:.0f} us; "
        f"steps longer than the period {s['deadline_misses']}",  # JSON key deadline_misses (not a QP rejection)
        f"  wheel speed: max {s['max_wheel_speed_mps']:.3f} m/s of limit {s['wheel_speed_limit_mps']:.3f} m/s; "
        f"support force peak {s['peak_support_force_n']:.1f} N of {s['slip_force_limit_n']:.0f} N",
        f"  fallbacks {s['fallbacks']}{' ' + str(s['fallback_reasons']) if s['fallback_reasons'] else ''}; "
        f"faults {s['faults'] or 'none'}",
        f"  fall: onset {f(s['fall_onset_s'], ' s', 2)}, trigger '{s['trigger']}' at {f(s['triggered_at_s'], ' s', 2)} "
        f"(latency {f(s['detection_latency_s'], ' s', 3)}), false triggers {s['false_triggers']}",
        f"  support: response time {f(s['response_time_s'], ' s', 2)} (thesis 0.8 s), critical distance "
        f"{f(s['critical_distance_m'], ' m', 3)} (thesis 0.06 m), patient fell: {'YES' if s['patient_fell'] else 'no'}",
        f"  cycle log: {s['log_path']}"
        + (
            ""
            if s.get("log_complete", True)
            else f" INCOMPLETE ({s.get('log_error')}; {s.get('log_lost', 0)} record(s) lost)"
        )
        + (f", {s['log_dropped']} record(s) dropped (disk too slow)" if s.get("log_dropped") else ""),
        f"  ended: {s.get('stopped_by', 'end')}"
        + (f" after {s.get('stop_ramp_cycles', 0)} cycles of stop ramp" if s.get("stopped_early") else ""),
    ]
    return "\n".join(lines)


#: Signals that end a run through the stop sequence (systemd and container runtimes send SIGTERM,
#: a closed terminal SIGHUP, Ctrl-C SIGINT).
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))
#: Longest simulated duration a run accepts [s] (30 days; a number, not a way to mean "forever").
MAX_DURATION_S = 30 * 86400.0


class StopRequest:
    """Set by the first stop signal; the loop polls it each cycle (``run_loop(stop=...)``).

    The handler only records the signal (async-signal-safe in effect: no I/O beyond one
    ``os.write``), so a second signal during the stop sequence is counted, never an abort.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self.count = 0

    def __call__(self) -> bool:
        return self.signum is not None

    def handle(self, signum: int, _frame: object) -> None:
        self.count += 1
        name = signal.Signals(signum).name
        if self.signum is None:
            self.signum = signum
            msg = f"\n{name}: stopping: ramp to rest, halt, NMT stop, then the summary\n"
        else:
            msg = f"\n{name}: already stopping (the stop sequence is bounded and will finish)\n"
        try:
            os.write(2, msg.encode())
        except OSError:
            pass

    @property
    def name(self) -> str | None:
        return None if self.signum is None else signal.Signals(self.signum).name


@contextlib.contextmanager
def stop_signals(req: StopRequest, restore: bool = True) -> Iterator[StopRequest]:
    """Route SIGINT, SIGTERM and SIGHUP to ``req`` for the duration (main thread only).

    ``restore=False`` (the command line) leaves ``req`` installed until the process exits: a
    signal after the stop, while the summary is written or the interpreter shuts down, is
    counted like any other, never the default action that would kill the process and lose
    the summary and the exit code.
    """
    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in STOP_SIGNALS:
            old[sig] = signal.signal(sig, req.handle)
    try:
        yield req
    finally:
        if restore:
            for sig, h in old.items():
                signal.signal(sig, h)


def check_run_args(args: argparse.Namespace) -> None:
    """Command-line values the parser cannot judge: clear errors naming the flag (exit 2)."""
    if args.duration is not None and not (math.isfinite(args.duration) and 0 < args.duration <= MAX_DURATION_S):
        raise WalkerError(
            f"--duration must be a finite number of seconds in (0, {MAX_DURATION_S:.0f}], got {args.duration}"
        )
    if args.rate_hz is not None and not math.isfinite(args.rate_hz):
        raise WalkerError(f"--rate-hz must be finite, got {args.rate_hz}")
    if args.seed is not None and not (0 <= args.seed < 2**63):
        raise WalkerError(f"--seed must be an integer in [0, 2^63), got {args.seed}")
    for flag, path in (("--plot", args.plot), ("--log", args.log)):
        if path is not None and path.exists() and (path.is_dir() != (flag == "--plot")):
            raise WalkerError(f"{flag} {path}: is {'not ' if flag == '--plot' else ''}a directory")
    if args.plot is not None:
        try:  # before the walker moves: a figure folder that cannot be written must not cost the run
            args.plot.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryFile(dir=args.plot):
                pass
        except OSError as e:
            raise WalkerError(f"--plot {args.plot}: cannot write there: {e.strerror or e}") from e


def run(args: argparse.Namespace, stop: StopRequest | None = None) -> RunResult:
    """Run one trial as the command line asks.

    The summary is built, printed by :func:`main` and logged on every path that gets
    past start-up: the end of the duration, a stop signal, and an error in the loop
    (re-raised after the summary is written, with the summary on the exception as
    ``summary``).
    """
    from sim.scenario import load_scenario, shipped

    check_run_args(args)
    scenario = load_scenario(args.scenario) if args.scenario else shipped("default")
    cfg = resolve_config(args, scenario.controller, scenario_name=str(args.scenario) if args.scenario else None)
    for w in check_stability(cfg) + check_safety_zone(cfg):
        logger.warning(w)
    duration = args.duration if args.duration is not None else scenario.total_duration_s
    if not (math.isfinite(duration) and duration > 0):
        raise WalkerError(f"--duration must be > 0, got {duration}")
    n_cycles = round(duration / cfg.dt_s)
    controller = Controller(cfg, make_solver(cfg))
    log_path = args.log or Path("runs") / f"walker-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    # before the backend: an unwritable log is an error before anything moves.  In real time a full log
    # queue drops (the loop never waits for the disk); in simulated time the loop waits (nothing lost).
    log = CycleLogWriter(log_path, rate_hz=cfg.control.rate_hz, realtime=bool(args.realtime))
    try:
        backend = make_backend(args, cfg, scenario)
    except BaseException:
        log.close()
        raise
    stop = stop if stop is not None else StopRequest()
    fall_onset = scenario.fall.onset_s if scenario.fall is not None else None
    stats = RunStats(cfg.dt_s, fall_onset, cfg.tunnel.rest_speed_mps)
    keep = args.plot is not None  # figures need the records; a plain run keeps none (flat memory)
    records: list[dict[str, Any]] = []
    timing: dict[str, Any] = {}
    error: BaseException | None = None
    t0 = time.perf_counter()
    log.write_config(cfg)
    try:
        records, timing = run_loop(
            cfg,
            backend,
            controller,
            n_cycles,
            log,
            realtime=args.realtime,
            progress=not args.no_progress and not args.json,
            keep_records=keep,
            stats=stats,
            stop=stop,
        )
    except Exception as e:  # the backend already ran its stop sequence (run_loop's finally)
        error = e
    summary = _finish(cfg, controller, records, timing, log, log_path, scenario, t0, backend, stats, stop, error)
    if error is not None:
        error.summary = summary  # type: ignore[attr-defined]
        raise error
    if args.plot and records:
        from sim.figures import run_figures

        try:
            summary["figures"] = [str(p) for p in run_figures(records, summary, args.plot, cfg, scenario)]
        except OSError as e:  # the run happened: its summary is printed whatever the figures do
            summary["figures_error"] = f"{args.plot}: {e.strerror or e}"
            logger.error("figures not written: %s", summary["figures_error"])
    return RunResult(summary, records if keep else None, log_path)


def _finish(
    cfg: WalkerConfig,
    controller: Controller,
    records: list[dict[str, Any]],
    timing: dict[str, Any],
    log: CycleLogWriter,
    log_path: Path,
    scenario: Any,
    t0: float,
    backend: Any,
    stats: RunStats,
    stop: StopRequest,
    error: BaseException | None,
) -> dict[str, Any]:
    """Summary of whatever ran, written to the log (then closed); never raises on a log error."""
    if not timing:
        timing = {"deadline_misses": 0, "stopped_early": True, "stop_ramp_cycles": 0}
    extra = getattr(backend, "report", None)
    if callable(extra):
        try:
            timing.update(extra())
        except Exception as e:
            logger.warning("backend report unavailable: %s", e)
    summary = summarize(cfg, controller, records, timing, log_path, scenario, time.perf_counter() - t0, stats)
    summary["stopped_by"] = stop.name or ("error" if error is not None else "end")
    summary["stop_signals"] = stop.count
    if error is not None:
        summary["error"] = f"{type(error).__name__}: {error}"
    summary.update(log.stats())
    if log.error is None:
        # after the loop: wait for room (a full queue in a real-time run used to drop the summary itself,
        # and count it among the cycles' drops)
        log.write(SUMMARY_TOPIC, summary["sim_duration_s"], summary, wait=True)
    log.close()
    summary.update(log.stats())  # the summary itself and the close may have failed to write
    if log.error is not None:
        summary["faults"]["log_write_error"] = 1
    elif log.dropped:
        summary["faults"]["log_dropped"] = log.dropped
    summary["log_complete"] = log.error is None
    return summary


def print_summary(summary: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(dumps(summary))
    else:
        print(human_summary(summary))


@contextlib.contextmanager
def stdout_to_stderr(active: bool) -> Iterator[None]:
    """With ``--json``, stdout (``sys.stdout`` and file descriptor 1) goes to stderr for the run, so
    the one JSON object is the only thing on stdout whatever a library prints (OSQP 1.x prints
    "Polishing not needed" even with verbose off, osqp/osqp#785)."""
    if not active:
        yield
        return
    try:
        saved = os.dup(1)
    except OSError:
        yield
        return
    libc = None
    try:
        import ctypes

        libc = ctypes.CDLL(None)
    except OSError:
        pass
    sys.stdout.flush()
    os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):  # OSQP's printing goes through PySys_WriteStdout
            yield
    finally:
        sys.stdout.flush()
        if libc is not None:
            libc.fflush(None)  # C's buffered output goes out to stderr, not after the JSON
        os.dup2(saved, 1)
        os.close(saved)


def main(argv: list[str] | None = None, restore_signals: bool = True) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    stop = StopRequest()
    # the handlers cover the summary too: a signal while it is written is counted, not fatal
    with stop_signals(stop, restore_signals):
        return _main(args, stop)


def _main(args: argparse.Namespace, stop: StopRequest) -> int:
    result: RunResult | None = None
    failure: BaseException | None = None
    with stdout_to_stderr(args.json):
        try:
            result = run(args, stop)
        except KeyboardInterrupt:  # only before the loop starts (start-up): nothing moved yet
            print("interrupted during start-up: the walker was not started", file=sys.stderr)
            return 130
        except Exception as e:
            failure = e
    if failure is not None:  # stdout is stdout again: the summary of what ran, then the error
        if hasattr(failure, "summary"):
            print_summary(failure.summary, args.json)
        if isinstance(failure, WalkerError):
            print(f"error: {failure}", file=sys.stderr)
            return 2
        raise failure
    assert result is not None
    print_summary(result.summary, args.json)
    if stop.signum is not None:
        print(f"stopped by {stop.name}: the walker was brought to rest", file=sys.stderr)
        return 128 + stop.signum
    return 0


def cli() -> int:
    """The command line (``python -m walker_qp.run``, ``walker-qp``): the stop handlers stay to the end."""
    return main(restore_signals=False)


if __name__ == "__main__":
    sys.exit(cli())
