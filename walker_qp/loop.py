"""The one explicit control loop (measure -> step -> log -> actuate) and its run summary.

Shared by ``python -m walker_qp.run``, the simulator's trials, sweeps and the
benchmarks, so the loop lives in the core and the entry point only wires it.
"""

from __future__ import annotations

import gc
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from walker_qp.config import WalkerConfig
from walker_qp.controller import Controller
from walker_qp.cyclelog import CYCLE_TOPIC, CycleLogWriter
from walker_qp.runstats import Histogram, RunStats
from walker_qp.types import Measurement, WalkerBackend

__all__ = ["STOP_REQUESTED", "run_loop", "stop_ramp_cycles", "summarize"]


#: Fault the loop adds to every measurement once a stop is requested (signal, operator): the
#: controller's safe stop ramps the walker to rest (a STOP_FAULT) and the cycle log shows why.
STOP_REQUESTED = "stop_requested"
#: Hard cap on the requested-stop ramp [s], whatever the config: after it the backend's own stop
#: (halt, NMT stop) takes over.  Config bounds make the ramp itself shorter (``stop_ramp_cycles``).
MAX_STOP_RAMP_S = 10.0


def stop_ramp_cycles(cfg: WalkerConfig) -> int:
    """Longest requested-stop ramp [cycles]: from 4x the wheel-speed limit at ``control.decel_mps2``
    (covers any twist the wheel box admits, yaw included), capped at :data:`MAX_STOP_RAMP_S`."""
    ramp_s = 4.0 * cfg.limits.wheel_speed_max_mps / cfg.control.decel_mps2
    return math.ceil(min(ramp_s, MAX_STOP_RAMP_S) / cfg.dt_s) + 2


_F64 = np.dtype(np.float64)


def _floats(v: Any) -> list[Any]:
    """``np.asarray(v, dtype=float).tolist()`` (a float64 array's ``tolist`` without the conversion call)."""
    if type(v) is np.ndarray and v.dtype is _F64:
        return v.tolist()
    return np.asarray(v, dtype=float).tolist()


def raw_measurement(meas: Measurement) -> dict[str, Any]:
    """What the controller was given this cycle, as logged for :mod:`walker_qp.replay`."""
    return {
        "t_s": float(meas.t_s),
        "wheel_positions_m": _floats(meas.wheel_positions_m),
        "wrench_base": _floats(meas.wrench_base),
        "age_s": float(meas.age_s),
        "faults": list(meas.faults),
    }


def run_loop(
    cfg: WalkerConfig,
    backend: WalkerBackend,
    controller: Controller,
    n_cycles: int,
    log: CycleLogWriter | None = None,
    realtime: bool = False,
    progress: bool = False,
    keep_records: bool = True,
    stats: RunStats | None = None,
    stop: Callable[[], bool] | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The one explicit control loop: measure -> step -> log -> actuate.

    Parameters
    ----------
    log
        Cycle log (records are queued to its writer thread; the loop never waits on it).
    keep_records
        Keep every cycle record in memory (for figures and tests; a long run should not).
    stats
        Streaming statistics fed every record (:class:`walker_qp.runstats.RunStats`, whose
        fall block is the streaming :class:`walker_qp.metrics.FallMetrics`).
    on_record
        Called with every cycle record (a test's or an evaluation's own streaming observer).
    stop
        Polled every cycle; once it returns True the loop ramps the walker to rest through the
        controller's safe stop (at most :func:`stop_ramp_cycles` cycles) and ends early.  The
        backend's ``close`` (halt, NMT stop) always runs after, also on an exception.

    Returns
    -------
    (records, timing)
        ``timing``: deadline misses (steps longer than the period), jitter, ``stop_ramp_cycles`` /
        ``stopped_early``, and ``first_cycle_unix_s`` (wall clock at the start of the first
        control cycle: start-up is measured against it by the benchmarks).
    """
    period = cfg.dt_s
    truth = getattr(backend, "truth", None)
    records: list[dict[str, Any]] = []
    misses = 0
    lateness = Histogram() if realtime else None
    ramp_left = -1  # cycles of requested-stop ramp left (-1: no stop requested)
    ramp_done = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_cycles, unit="cycle", desc="walk", file=sys.stderr, mininterval=0.5)
    first_cycle_unix_s = None
    gc_was = gc.isenabled()
    gc.disable()  # no collector pauses inside the loop; collected between chunks below
    timing: dict[str, Any] = {"deadline_misses": 0, "stopped_early": False, "stop_ramp_cycles": 0}
    try:
        meas = backend.reset()
        controller.warm_up()  # after the backend's start-up, before the first cycle (Controller.warm_up)
        first_cycle_unix_s = time.time()
        t_next = time.perf_counter() + period
        k = 0
        while k < n_cycles or ramp_left > 0:
            if ramp_left < 0 and stop is not None and stop():
                ramp_left = stop_ramp_cycles(cfg)
                timing["stopped_early"] = True
            if ramp_left >= 0:
                meas.faults = (*meas.faults, STOP_REQUESTED)
            t0 = time.perf_counter()
            cmd = controller.step(meas)
            t1 = time.perf_counter()
            if t1 - t0 > period:
                misses += 1
            rec = controller.record
            rec["cycle"] = k
            rec["wall_time_s"] = time.time()  # when it happened (incident analysis; never used in a decision)
            rec["meas"] = raw_measurement(meas)
            if truth is not None:
                rec["truth"] = truth()
            if log is not None:
                log.write(CYCLE_TOPIC, float(rec.get("t_s", k * period)), rec)
            if stats is not None:
                stats.add(rec)
            if on_record is not None:
                on_record(rec)
            if keep_records:
                records.append(rec)
            meas = backend.step(cmd)
            if ramp_left >= 0:
                ramp_done += 1
                ramp_left -= 1
                if not np.any(cmd.velocity_base):  # at rest: the ramp is over
                    ramp_left = 0
                if ramp_left == 0:
                    k += 1
                    break
            if realtime and not getattr(backend, "paces_itself", False):  # a CAN backend paces by its SYNC deadlines
                now = time.perf_counter()
                if now < t_next:
                    time.sleep(t_next - now)
                assert lateness is not None
                lateness.add(max(0.0, time.perf_counter() - t_next) * 1e6)
                t_next += period
            if k % 1000 == 999:
                gc.collect(0)
                if bar is not None:
                    bar.update(1000)
            k += 1
        if bar is not None:
            bar.update(max(0, min(k, n_cycles) - bar.n))
    finally:
        if gc_was:
            gc.enable()
        if bar is not None:
            bar.close()
        timing["deadline_misses"] = misses
        timing["first_cycle_unix_s"] = first_cycle_unix_s
        timing["stop_ramp_cycles"] = ramp_done
        if lateness is not None and lateness.n:
            timing["jitter_us_p99"] = lateness.percentile(99)
        try:
            backend.close()
        except KeyboardInterrupt:  # a Ctrl-C held by the backend's stop sequence: it is already stopping
            timing["stopped_early"] = True
    return records, timing


def summarize(
    cfg: WalkerConfig,
    controller: Controller,
    records: list[dict[str, Any]],
    timing: dict[str, Any],
    log_path: Path | None,
    scenario: Any,
    wall_s: float,
    stats: RunStats | None = None,
) -> dict[str, Any]:
    """The run summary (the ``--json`` keys).

    From the streaming ``stats`` when given (a run that keeps no records, fed by
    ``run_loop(stats=...)``), else computed over ``records``.  The ch. 8 fall block is
    :class:`walker_qp.metrics.FallMetrics` (definitions in :mod:`walker_qp.metrics`).
    """
    fall_onset = scenario.fall.onset_s if getattr(scenario, "fall", None) is not None else None
    if stats is None:
        stats = RunStats(cfg.dt_s, fall_onset, cfg.tunnel.rest_speed_mps)
        for r in records:
            stats.add(r)
    s = controller.stats
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "cycles": s.cycles,
        "sim_duration_s": s.cycles * cfg.dt_s,
        "wall_time_s": wall_s,
        "control_rate_hz": cfg.control.rate_hz,
        "solver": controller.solver.name,
        "wheel_speed_limit_mps": cfg.limits.wheel_speed_max_mps,
        "fallbacks": s.fallbacks,
        "fallback_reasons": dict(s.fallback_reasons),
        "faults": dict(s.faults),
        "stop_cycles": s.stop_cycles,
        "log_path": str(log_path) if log_path else None,
        "trigger": cfg.trigger.kind,
        "slip_force_limit_n": cfg.limits.slip_force_max_n,
    }
    summary.update(stats.summary())
    summary.update(timing)
    summary.update(stats.fall.result())
    return summary
