"""Soak: ``python -m sim.soak --hours H --faults random --seed S``.

Hours of simulated walking (straight, turns, side steps, stops, on repeat) through
the same loop, controller, streaming statistics and cycle log as
``python -m walker_qp.run``, on the in-memory backend, with faults injected at
random (seeded) moments:

============================  ==========================================  =====================================
kind                          injected as                                 expected (documented) handling
============================  ==========================================  =====================================
``force_nan``                 F/T wrench NaN                              ``force_invalid``: no push assumed
``force_out_of_range``        F/T wrench 5x ``sensor.max_force_n``        ``force_invalid``: no push assumed
``encoder_nan``               encoder positions NaN                       ``encoder_invalid``: safe stop
``encoder_jump``              one encoder reading jumps 0.5 m (1 cycle)   ``encoder_invalid``: safe stop
``stale``                     measurement age 1 s                         ``stale``: safe stop
``backend_fault``             the backend reports ``bus_error``           ``bus_error``: safe stop
``solver_failure``            the QP backend reports failure              rejected: 2nd solver or fallback
``solver_exception``          the QP backend raises                       rejected: 2nd solver or fallback
``solver_slow``               the QP backend reports a 2x-deadline solve  rejected: 2nd solver or fallback
============================  ==========================================  =====================================

An episode is *handled* when every cycle of it shows the expected fault or
fallback and every command is finite and inside the wheel-speed box (a stop
never decelerates faster than ``control.decel_mps2``); it is *recovered* when
the controller is back to normal control (no fault, QP accepted) within
:data:`RECOVERY_S` after the fault clears.  In memory nothing latches (the CAN
watchdogs do the latching, ``can.latch_faults``), so every episode must recover.

Memory is the process RSS sampled every simulated minute; the soak prints the
first and last minute and fails (exit 1) if it grew by more than ``--max-growth-mb``
(20 MB) or any episode was not handled or not recovered.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from sim.backend import InMemoryBackend
from sim.patient import Segment, Subject
from sim.scenario import Scenario
from sim.trials import OFFLINE
from walker_qp.config import WalkerConfig, load_config, merge
from walker_qp.controller import Controller, make_solver
from walker_qp.cyclelog import CycleLogWriter, dumps
from walker_qp.errors import WalkerError
from walker_qp.loop import run_loop, summarize
from walker_qp.run import stdout_to_stderr
from walker_qp.runstats import RunStats
from walker_qp.types import Command, Measurement

#: fault kind -> (what the cycle record must show, episode length range [cycles])
FAULTS: dict[str, tuple[str, tuple[int, int]]] = {
    "force_nan": ("force_invalid", (1, 40)),
    "force_out_of_range": ("force_invalid", (1, 40)),
    "encoder_nan": ("encoder_invalid", (1, 40)),
    "encoder_jump": ("encoder_invalid", (1, 1)),
    "stale": ("stale", (1, 40)),
    "backend_fault": ("bus_error", (1, 40)),
    "solver_failure": ("fallback", (1, 20)),
    "solver_exception": ("fallback", (1, 20)),
    "solver_slow": ("fallback", (1, 20)),
}
#: A fault episode starts on average once per this many simulated seconds.
MEAN_FAULT_INTERVAL_S = 5.0
#: Time allowed after a fault clears to be back to normal control [s].
RECOVERY_S = 0.5
#: Farthest the soak's patient gets ahead of the walker [m] (FaultyBackend._tether).
TETHER_M = 0.6
#: How long the soak's patient stands after stepping back to the handle [s].
TETHER_PAUSE_S = 3.0
#: One lap of the soak walk: (kind, duration [s], speed, yaw rate, lateral speed); turns cancel out.
LAP = (
    ("straight", 20.0, 0.4, 0.0, 0.0),
    ("turn", 8.0, 0.3, 0.3, 0.0),
    ("straight", 10.0, 0.35, 0.0, 0.0),
    ("stop", 4.0, 0.0, 0.0, 0.0),
    ("side_step", 4.0, 0.0, 0.0, 0.1),
    ("turn", 8.0, 0.3, -0.3, 0.0),
    ("side_step", 4.0, 0.0, 0.0, -0.1),
    ("straight", 6.0, 0.4, 0.0, 0.0),
)


def soak_scenario(hours: float, seed: int) -> Scenario:
    """A walk of ``hours`` made of :data:`LAP` on repeat (no fall: a fall ends a patient's walk)."""
    lap_s = sum(x[1] for x in LAP)
    laps = max(1, math.ceil(hours * 3600.0 / lap_s))
    segs = tuple(Segment(k, d, v, w, lat) for _ in range(laps) for k, d, v, w, lat in LAP)
    return Scenario(f"soak_{hours:g}h", Subject(name="S1"), segs, None, seed, hours * 3600.0)


class FaultPlan:
    """Seeded fault episodes; ``applied`` is the kind acting on the measurement last handed out."""

    def __init__(self, seed: int, dt_s: float, kinds: tuple[str, ...]) -> None:
        self.rng = np.random.default_rng([seed, 0xFA17])
        self.p_start = dt_s / MEAN_FAULT_INTERVAL_S
        self.kinds = kinds
        self.kind = ""
        self.left = 0
        self.applied = ""
        self.injected: dict[str, int] = {k: 0 for k in kinds}

    def next(self) -> str:
        """The fault acting on the next measurement ('' for none)."""
        if self.left == 0 and self.kinds and self.rng.random() < self.p_start:
            self.kind = str(self.rng.choice(self.kinds))
            lo, hi = FAULTS[self.kind][1]
            self.left = int(self.rng.integers(lo, hi + 1))
            self.injected[self.kind] += 1
        if self.left > 0:
            self.left -= 1
            self.applied = self.kind
        else:
            self.applied = ""
        return self.applied


class FaultyBackend(InMemoryBackend):
    """The in-memory walker with the plan's sensor and backend faults applied to its measurements."""

    def __init__(self, cfg: WalkerConfig, scenario: Scenario, plan: FaultPlan) -> None:
        super().__init__(cfg, scenario)
        self.plan = plan
        self.max_force = cfg.sensor.max_force_n
        self.tethered = 0  # cycles the patient stood waiting for the walker
        self.tethers = 0  # times she stepped back to the handle
        self._pause_left = 0
        self._pause_at = np.zeros(2)

    def reset(self) -> Measurement:
        self.plan.applied = ""
        return super().reset()

    def _tether(self) -> None:
        """A patient holding the handle does not walk away from a held walker.

        The scripted path of :mod:`sim.patient` is open loop; in a soak a fault stop or a
        tunnel hold would let it run metres ahead and the handle force pass any plausibility
        limit, a state no real patient produces.  Here, once the torso is :data:`TETHER_M`
        ahead, the patient steps back to the handle and stands for :data:`TETHER_PAUSE_S`
        (so a hold can release: at rest with a normal force), then walks on.
        """
        st = self.world.patient.state
        if st.falling:
            return
        here = self.world.plant.pose[:2]
        if self._pause_left > 0:
            self._pause_left -= 1
            st.path_position_m = self._pause_at.copy()
            st.path_twist = np.zeros(3)
            self.tethered += 1
            return
        if float(np.hypot(*(st.torso_m - here))) > TETHER_M:
            self._pause_at = np.array(here, dtype=float)
            self._pause_left = round(TETHER_PAUSE_S / self.dt_s)
            st.path_position_m = self._pause_at.copy()
            st.torso_m = self._pause_at.copy()
            st.torso_velocity_mps = np.zeros(2)
            st.path_twist = np.zeros(3)
            self.tethers += 1

    def step(self, command: Command) -> Measurement:
        self._tether()
        m = super().step(command)
        kind = self.plan.next()
        if kind == "force_nan":
            m.wrench_base = np.full(3, np.nan)
        elif kind == "force_out_of_range":
            m.wrench_base = np.array([5.0 * self.max_force, 0.0, 0.0])
        elif kind == "encoder_nan":
            m.wheel_positions_m = np.full(4, np.nan)
        elif kind == "encoder_jump":
            m.wheel_positions_m = np.asarray(m.wheel_positions_m, dtype=float) + np.array([0.5, 0.0, 0.0, 0.0])
        elif kind == "stale":
            m.age_s = 1.0
        elif kind == "backend_fault":
            m.faults = (*m.faults, "bus_error")
        return m


class FaultySolver:
    """The QP backend with the plan's solver faults (statuses and messages start with 'injected',
    which :mod:`walker_qp.replay` honours)."""

    def __init__(self, inner: Any, plan: FaultPlan, deadline_us: float) -> None:
        self.inner, self.plan, self.name = inner, plan, inner.name
        self.slow_s = 2.0 * deadline_us * 1e-6

    def solve(self, problem: Any) -> Any:
        sol = self.inner.solve(problem)  # always solved: the warm start follows the same sequence
        kind = self.plan.applied
        if kind == "solver_failure":
            return dataclasses.replace(sol, found=False, status="injected failure")
        if kind == "solver_exception":
            raise RuntimeError("injected solver exception")
        if kind == "solver_slow":
            return dataclasses.replace(sol, solve_time=self.slow_s)
        return sol

    def reset(self) -> None:
        self.inner.reset()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def rss_mb() -> float:
    """Resident set size of this process [MB]."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        import psutil

        return psutil.Process().memory_info().rss / 1e6


class SoakStats(RunStats):
    """Run statistics plus the fault-episode checks and the RSS per simulated minute."""

    def __init__(self, cfg: WalkerConfig, plan: FaultPlan) -> None:
        super().__init__(cfg.dt_s, None, cfg.tunnel.rest_speed_mps)
        self.plan, self.cfg = plan, cfg
        self.per_minute = round(60.0 / cfg.dt_s)
        self.recovery_cycles = math.ceil(RECOVERY_S / cfg.dt_s)
        self.rss: list[float] = []
        self.handled: dict[str, int] = {k: 0 for k in plan.kinds}
        self.recovered: dict[str, int] = {k: 0 for k in plan.kinds}
        self.failures: list[str] = []
        self.unhandled_examples: list[dict[str, Any]] = []
        self._episode = ""  # kind of the episode being watched
        self._ok = True
        self._since_clear = -1
        self._prev_u = np.zeros(3)
        self.unsafe_commands = 0
        self.unsafe_examples: list[dict[str, Any]] = []

    def add(self, r: dict[str, Any]) -> None:
        super().add(r)
        if self.records % self.per_minute == 1:
            self.rss.append(rss_mb())
        kind = self.plan.applied  # the fault on this record's measurement (stats see it before the next step)
        u = np.asarray(r.get("u_cmd", [0.0, 0.0, 0.0]), dtype=float)
        w = r.get("wheel_cmd_mps")
        lim = self.cfg.limits.wheel_speed_max_mps
        if not np.all(np.isfinite(u)) or (w is not None and max(abs(x) for x in w) > lim):
            self.unsafe_commands += 1
            if len(self.unsafe_examples) < 5:
                self.unsafe_examples.append(
                    {
                        "t_s": r.get("t_s"),
                        "u_cmd": r.get("u_cmd"),
                        "wheel_cmd_mps": w,
                        "faults": r.get("faults"),
                        "qp_source": r.get("qp_source"),
                        "stop": r.get("stop"),
                        "state": r.get("state"),
                    }
                )
        if kind:
            if kind != self._episode:
                self._close_episode()
                self._episode, self._ok, self._since_clear = kind, True, -1
            if not self._shows(kind, r, u):
                if self._ok and len(self.unhandled_examples) < 5:
                    self.unhandled_examples.append(
                        {
                            "kind": kind,
                            "t_s": r.get("t_s"),
                            "faults": r.get("faults"),
                            "stop": r.get("stop"),
                            "u_cmd": r.get("u_cmd"),
                            "u_prev": self._prev_u.tolist(),
                        }
                    )
                self._ok = False
        elif self._episode:
            if self._since_clear < 0:
                self._since_clear = 0
                if self._ok:
                    self.handled[self._episode] += 1
                else:
                    self.failures.append(f"{self._episode} at t={r.get('t_s'):.3f} s: not handled as documented")
            self._since_clear += 1
            if not r.get("faults") and r.get("qp_source") == "qp" and not r.get("stop"):
                self.recovered[self._episode] += 1
                self._episode = ""
            elif self._since_clear > self.recovery_cycles:
                self.failures.append(f"{self._episode} at t={r.get('t_s'):.3f} s: not recovered in {RECOVERY_S} s")
                self._episode = ""
        self._prev_u = u

    def _close_episode(self) -> None:
        """A new episode right after another: the previous one is judged handled, its recovery unobserved."""
        if self._episode and self._since_clear < 0:
            if self._ok:
                self.handled[self._episode] += 1
                self.recovered[self._episode] += 1  # the next fault began before normal control could show
            else:
                self.failures.append(f"{self._episode}: not handled as documented")

    def _shows(self, kind: str, r: dict[str, Any], u: np.ndarray) -> bool:
        want = FAULTS[kind][0]
        if want == "fallback":  # the primary's answer rejected: the second solver's or the fallback command
            return r.get("qp_source") in ("fallback", "secondary") or bool(r.get("stop"))
        if want not in (r.get("faults") or []):
            return False
        if r.get("stop"):  # a safe stop never decelerates faster than the bound
            dv = float(np.hypot(*(u[:2] - self._prev_u[:2])))
            return dv <= self.cfg.control.decel_mps2 * self.cfg.dt_s * (1 + 1e-9) + 1e-12
        return True


def soak(
    hours: float,
    seed: int,
    faults: str = "random",
    rate_hz: float | None = None,
    log_path: Path | None = None,
    config: Path | None = None,
    max_growth_mb: float = 20.0,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the soak and return its figures (see the module docstring)."""
    if not (math.isfinite(hours) and 0 < hours <= 24 * 30):
        raise WalkerError(f"--hours must be in (0, 720], got {hours}")
    if not 0 <= seed < 2**63:
        raise WalkerError(f"--seed must be in [0, 2^63), got {seed}")
    cfg = merge(load_config(config), OFFLINE)  # judged on the simulated clock: solver_slow injects the deadline misses
    if rate_hz is not None:
        cfg = merge(cfg, {"control": {"rate_hz": float(rate_hz)}})
    kinds = tuple(FAULTS) if faults == "random" else ()
    plan = FaultPlan(seed, cfg.dt_s, kinds)
    scenario = soak_scenario(hours, seed)
    solver = FaultySolver(make_solver(cfg), plan, cfg.qp.solve_deadline_us)
    controller = Controller(cfg, solver)  # type: ignore[arg-type]
    backend = FaultyBackend(cfg, scenario, plan)
    stats = SoakStats(cfg, plan)
    n = round(hours * 3600.0 / cfg.dt_s)
    tmp = None
    if log_path is None:
        tmp = tempfile.TemporaryDirectory(prefix="soak-")
        log_path = Path(tmp.name) / "soak.mcap"
    t0 = time.perf_counter()
    log = CycleLogWriter(log_path, rate_hz=cfg.control.rate_hz, realtime=False)  # simulated time: no record lost
    log.write_config(cfg)
    try:
        _, timing = run_loop(cfg, backend, controller, n, log, keep_records=False, stats=stats, progress=progress)
    finally:
        log.close()
    summary = summarize(cfg, controller, [], timing, log_path, scenario, time.perf_counter() - t0, stats)
    stats._close_episode()
    if stats._episode and stats._since_clear >= 0:
        stats.failures.append(f"{stats._episode}: the run ended before it recovered")
    growth = (stats.rss[-1] - stats.rss[0]) if stats.rss else 0.0
    out = {
        "hours": hours,
        "seed": seed,
        "cycles": summary["cycles"],
        "control_rate_hz": cfg.control.rate_hz,
        "wall_time_s": round(summary["wall_time_s"], 1),
        "faults_injected": sum(plan.injected.values()),
        "faults_handled": sum(stats.handled.values()),
        "faults_recovered": sum(stats.recovered.values()),
        "by_kind": {
            k: {"injected": plan.injected[k], "handled": stats.handled[k], "recovered": stats.recovered[k]}
            for k in kinds
        },
        "unsafe_examples": stats.unsafe_examples,
        "unhandled_examples": stats.unhandled_examples,
        "unsafe_commands": stats.unsafe_commands,
        "failures": stats.failures[:20],
        "rss_first_minute_mb": round(stats.rss[0], 1) if stats.rss else None,
        "rss_last_minute_mb": round(stats.rss[-1], 1) if stats.rss else None,
        "rss_growth_mb": round(growth, 1),
        "rss_minutes": len(stats.rss),
        "rss_per_minute_mb": [round(x, 1) for x in stats.rss],
        "log_path": None if tmp else str(log_path),
        **log.stats(),
        "controller_faults": summary["faults"],
        "stop_steps": dict(controller.stop_step.counts),
        "fallbacks": summary["fallbacks"],
        "false_triggers": summary["false_triggers"],
        "tethered_cycles": backend.tethered,
        "tethers": backend.tethers,
        "step_us_p50": summary["step_us_p50"],
        "step_us_p99": summary["step_us_p99"],
    }
    out["ok"] = (
        not stats.failures
        and stats.unsafe_commands == 0
        and growth <= max_growth_mb
        and out["faults_injected"] == out["faults_handled"]
        and log.error is None
        and log.dropped == 0
    )
    if tmp is not None:
        tmp.cleanup()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--hours", type=float, default=1.0, help="simulated hours (default 1)")
    p.add_argument("--faults", choices=("random", "none"), default="random", help="inject faults (default random)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault schedule and the noise")
    p.add_argument("--rate-hz", type=float, help="control rate (default: config)")
    p.add_argument("--config", type=Path, help="walker TOML config")
    p.add_argument("--log", type=Path, help="keep the cycle log here (default: a temporary file, removed)")
    p.add_argument("--max-growth-mb", type=float, default=20.0, help="RSS growth allowed, last vs first minute")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        with stdout_to_stderr(a.json):
            r = soak(
                a.hours,
                a.seed,
                a.faults,
                a.rate_hz,
                a.log,
                a.config,
                a.max_growth_mb,
                progress=not a.no_progress and not a.json,
            )
    except WalkerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(dumps(r))
    else:
        print(
            f"soak {r['hours']:g} h simulated ({r['cycles']} cycles at {r['control_rate_hz']:.0f} Hz) in "
            f"{r['wall_time_s']:.0f} s wall, seed {r['seed']}"
        )
        print(
            f"  faults injected {r['faults_injected']}, handled {r['faults_handled']}, recovered "
            f"{r['faults_recovered']}; unsafe commands {r['unsafe_commands']}"
        )
        for k, v in r["by_kind"].items():
            print(f"    {k:20s} injected {v['injected']:5d}  handled {v['handled']:5d}  recovered {v['recovered']:5d}")
        print(
            f"  RSS first minute {r['rss_first_minute_mb']} MB, last minute {r['rss_last_minute_mb']} MB "
            f"(growth {r['rss_growth_mb']} MB over {r['rss_minutes']} minutes)"
        )
        print(
            f"  false triggers {r['false_triggers']} (no fall in a soak), fallbacks {r['fallbacks']}, "
            f"patient stepped back to the walker {r['tethers']} times ({r['tethered_cycles']} cycles standing)"
        )
        st = r["stop_steps"]
        print(
            f"  stop cycles: {st['ramp']} plain ramp, {st['projected']} re-directed into the wheel box at "
            f"the deceleration bound, {st['box_first']} where no command could keep both (wheel box kept)"
        )
        print(f"  cycle log: {r['log_messages_written']} messages, dropped {r['log_dropped']}, error {r['log_error']}")
        for f in r["failures"]:
            print(f"  FAILED: {f}")
        print("  OK" if r["ok"] else "  NOT OK")
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
