"""Benchmark: per-cycle time of the whole controller step, stage by stage, beside the QP
step alone, the filterpy reference estimator and a cvxpy re-solve, measured side by side
in one run.

``python benchmarks/bench_controller.py [--rate-hz 1000] [--cycles 12000] [--json]``

The default scenario (a walk with a turn and a fall, so the tunnel and slip rows
are exercised) runs closed loop on the in-memory simulator at the given rate.
Every cycle's ``Controller.step`` is timed (the whole pipeline: validation,
odometry, both Kalman filters, trigger, admittance, QP build + solve, hard-limit
guard, inverse kinematics, the cycle record) with its per-stage breakdown
(:meth:`Controller.stage_times_us`), and the QP step (``QPBuilder.build`` +
backend solve) inside it: the step / QP-step ratio of medians is the figure to
read on a shared machine.

Side by side in the same loop, a second controller with the thesis's filterpy
Kalman filters (``kalman="filterpy"``, the reference the hot path's gain-schedule
bank reproduces) steps on the very same measurements, alternating which goes
first, so both see the same load; its commands are compared, not sent.  A sample
of the QPs is then re-solved from scratch with cvxpy (CLARABEL).

A 200 Hz in-memory trial (``sim.trials.run_trial``, fall_S1) is timed as well:
simulated seconds per wall second on one core, and the simulator's share of a cycle.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import sys
import time
from typing import Any

import numpy as np

import solvers
from sim.backend import InMemoryBackend
from sim.scenario import shipped
from walker_qp.config import load_config, merge
from walker_qp.controller import STAGES, Controller, make_solver
from walker_qp.types import Command, Measurement, WalkerBackend


def stats(us: list[float]) -> dict[str, float]:
    a = np.asarray(us)
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "max_us": float(a.max())}


def timed_step(ctl: Controller, meas: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    cmd = ctl.step(meas)
    return cmd, (time.perf_counter() - t0) * 1e6


def run(rate_hz: float, cycles: int, cvxpy_every: int, reference: bool = True) -> dict[str, Any]:
    sc = shipped("default")
    cfg = merge(load_config(), {"control": {"rate_hz": rate_hz}, "qp": {"solve_deadline_us": 1e6}})
    ctl = Controller(cfg, make_solver(cfg))
    ref = Controller(cfg, make_solver(cfg), kalman="filterpy") if reference else None
    be = InMemoryBackend(cfg, sc)
    meas = be.reset()
    step_us, qp_us, ref_us, sampled = [], [], [], []
    # which cycles take the stride comb's point sample (the learned trigger's feature row): the first of
    # each comb_grid_s interval, by the comb's own rule (stride_comb.StrideComb: floor(t / grid + 1e-9))
    grid_s, grid_cycle, last_bin = cfg.trigger.comb_grid_s, [], None
    gc_runs = [0]

    def count_collections(phase: str, info: dict[str, Any]) -> None:
        gc_runs[0] += phase == "start"

    gc.callbacks.append(count_collections)
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    max_du = 0.0
    gc.disable()
    try:
        for k in range(cycles):
            if ref is not None and k % 2:  # alternate the order: neither always runs on a warm cache
                ref_cmd, dt_ref = timed_step(ref, meas)
                cmd, dt = timed_step(ctl, meas)
            else:
                cmd, dt = timed_step(ctl, meas)
                ref_cmd, dt_ref = timed_step(ref, meas) if ref is not None else (None, 0.0)
            step_us.append(dt)
            b = math.floor(float(meas.t_s) / grid_s + 1e-9)
            grid_cycle.append(b != last_bin)
            last_bin = b
            rec = ctl.record
            qp_us.append(rec.get("qp_build_us", 0.0) + rec.get("qp_solve_us", 0.0))
            if not rec.get("stop", False):
                for name, v in ctl.stage_times_us().items():
                    stages[name].append(v)
            if ref_cmd is not None:
                ref_us.append(dt_ref)
                max_du = max(max_du, float(np.max(np.abs(ref_cmd.velocity_base - cmd.velocity_base))))
            if k % cvxpy_every == 0 and ctl.filter.last_problem is not None:
                sampled.append((k, ctl.filter.last_problem.copy()))
            meas = be.step(cmd)
            if k % 1000 == 999:
                gc.collect(0)
    finally:
        gc.enable()
        gc.callbacks.remove(count_collections)
    cvx = solvers.get_backend("cvxpy")
    cvx_us = []
    for _k, pr in sampled:
        t0 = time.perf_counter()
        cvx.solve(pr)
        cvx_us.append((time.perf_counter() - t0) * 1e6)
    qp_sampled = [qp_us[k] for k, _ in sampled]
    period_us = 1e6 / rate_hz
    out: dict[str, Any] = {
        "rate_hz": rate_hz,
        "cycles": cycles,
        "solver": ctl.solver.name,
        "loadavg": os.getloadavg(),
        "step": stats(step_us),
        # the tail's origin: the grid-sample cycles (one in comb_grid_s / dt) against the others
        "step_grid_cycles": stats([v for v, g in zip(step_us, grid_cycle, strict=True) if g]),
        "step_other_cycles": stats([v for v, g in zip(step_us, grid_cycle, strict=True) if not g]),
        # collector runs inside the measured loop: the loop's own policy (walker_qp.loop.run_loop: none
        # inside the loop, a generation-0 collection every 1000 cycles) -- counted, not assumed
        "gc_collections": gc_runs[0],
        "comb_grid_s": grid_s,
        "qp_step": stats(qp_us),
        "step_over_qp_median_ratio": float(np.median(step_us) / np.median(qp_us)),
        "stages_median_us": {name: float(np.median(v)) for name, v in stages.items()},
        "cvxpy_resolve": stats(cvx_us),
        "cvxpy_samples": len(cvx_us),
        "cvxpy_over_qp_median_ratio": float(np.median(cvx_us) / np.median(qp_sampled)),
        "steps_over_period": int(np.sum(np.asarray(step_us) > period_us)),
        "tunnel_cycles": int(ctl.stats.triggers),
        "fallbacks": ctl.stats.fallbacks,
        "kalman_schedule_steps": int(getattr(ctl.estimator, "schedule_steps", 0)),
    }
    if ref is not None:
        out["filterpy_step"] = stats(ref_us)
        out["filterpy_over_step_median_ratio"] = float(np.median(ref_us) / np.median(step_us))
        out["filterpy_max_command_diff"] = max_du
    out["targets"] = {
        "step_median_le_50us": out["step"]["median_us"] <= 50.0,
        "step_p99_le_150us": out["step"]["p99_us"] <= 150.0,
        "step_over_qp_le_3": out["step_over_qp_median_ratio"] <= 3.0,
        "qp_median_le_60us": out["qp_step"]["median_us"] <= 60.0,
    }
    return out


def guard_side_by_side(cycles: int = 12000, repeats: int = 5) -> dict[str, Any]:
    """The hard-row guard two ways on the same recorded cycles, interleaved (same load).

    ``general``: what the filter did before issue #13's speed-up -- ``Problem.hard_halfspaces``
    (masking and stacking), ``halfspace_violation`` of the solution and ``enforce_hard_limits`` of
    its twist; ``preallocated``: the filter's :class:`HardRows` (same numbers, bit for bit:
    ``tests/test_hard_rows.py``).  Per cycle [us], the median over cycles of the best of ``repeats``.
    """
    from solvers.base import halfspace_violation
    from walker_qp.safety_filter import enforce_hard_limits

    sc = shipped("default")
    cfg = merge(load_config(), {"control": {"rate_hz": 1000.0}, "qp": {"solve_deadline_us": 1e6}})
    ctl = Controller(cfg, make_solver(cfg))
    be = InMemoryBackend(cfg, sc)
    meas = be.reset()
    recorded = []
    for k in range(cycles):
        cmd = ctl.step(meas)
        pr = ctl.filter.last_problem
        if k % 20 == 0 and pr is not None:
            recorded.append((pr.copy(), ctl.solver.solve(pr).x.copy(), ctl.odometry.frame.t.copy()))
        meas = be.step(cmd)
    b = ctl.filter.builder
    own = b.problem
    w_max = b.w_max
    clock = time.perf_counter
    general, prealloc, tunnel_on = [], [], 0
    for pr, x, t in recorded:
        own.A[:], own.l[:], own.u[:] = pr.A, pr.l, pr.u
        assert own.hard_rows is not None and pr.hard_rows is not None
        own.hard_rows[:] = pr.hard_rows
        tunnel_on += bool(pr.hard_rows[6])
        u = np.array(x[:3])
        best_g = best_p = math.inf
        for _ in range(repeats):
            t0 = clock()
            hard = own.hard_halfspaces()
            halfspace_violation(*hard, x)
            enforce_hard_limits(u, t, w_max, halfspaces=hard)
            t1 = clock()
            b.hard.update(own)
            b.hard.violation(x)
            b.hard.enforce(u)
            t2 = clock()
            best_g, best_p = min(best_g, t1 - t0), min(best_p, t2 - t1)
        general.append(best_g * 1e6)
        prealloc.append(best_p * 1e6)
    g_med, p_med = float(np.median(general)), float(np.median(prealloc))
    return {
        "cycles": len(recorded),
        "tunnel_cycles": tunnel_on,
        "general_us": g_med,
        "preallocated_us": p_med,
        "speedup": g_med / p_med,
    }


class _TimedBackend(WalkerBackend):
    """The in-memory backend with its own calls timed (the simulator's share of a trial's cycle)."""

    def __init__(self, inner: InMemoryBackend) -> None:
        self.inner, self.dt_s, self.sim_s = inner, inner.dt_s, 0.0

    def reset(self) -> Measurement:
        return self.inner.reset()

    def step(self, command: Command) -> Measurement:
        t0 = time.perf_counter()
        m = self.inner.step(command)
        self.sim_s += time.perf_counter() - t0
        return m

    def truth(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        tr = self.inner.truth()
        self.sim_s += time.perf_counter() - t0
        return tr

    def close(self) -> None:
        self.inner.close()


def trial_speed(scenario: str = "fall_S1", repeats: int = 3) -> dict[str, Any]:
    """A 200 Hz in-memory trial: simulated s per wall s (best of ``repeats``, after a warm-up).

    ``sim_us_per_cycle``: the simulator's share (plant, patient, sensors, truth: the backend's
    ``step`` and ``truth``), timed in a second run of the same trial through the same loop;
    ``rest_us_per_cycle`` is the controller step and the loop's own bookkeeping, and
    ``step_mean_us`` / ``step_median_us`` the controller step alone in that run (its records'
    ``step_us``): the rest minus the step mean is the loop's bookkeeping.  At 200 Hz the step's
    mean is above the 1 kHz median: the stride comb's grid is 10 ms at every rate, so a grid
    sample falls on every second cycle (every tenth at 1 kHz).
    """
    from sim.trials import run_trial, trial_config
    from walker_qp.loop import run_loop

    sc = shipped(scenario)
    run_trial(sc)  # warm-up: imports, gain schedule, solver set-up
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = run_trial(sc)
        walls.append(time.perf_counter() - t0)
    sim_s = float(res.summary["sim_duration_s"])
    cycles = int(res.summary["cycles"])
    shares = []
    for _ in range(repeats):
        cfg = trial_config(sc)
        be = _TimedBackend(InMemoryBackend(cfg, sc))
        ctl = Controller(cfg, make_solver(cfg))
        t0 = time.perf_counter()
        recs, _ = run_loop(cfg, be, ctl, cycles, log=None, keep_records=True)
        steps = np.array([r["step_us"] for r in recs])
        shares.append((be.sim_s, time.perf_counter() - t0, float(steps.mean()), float(np.median(steps))))
    sim_part, loop_wall, step_mean, step_median = min(shares, key=lambda p: p[1])
    return {
        "scenario": scenario,
        "sim_s": sim_s,
        "wall_s": min(walls),
        "x_realtime": sim_s / min(walls),
        "cycles": cycles,
        "sim_us_per_cycle": sim_part / cycles * 1e6,
        "rest_us_per_cycle": (loop_wall - sim_part) / cycles * 1e6,
        "step_mean_us": step_mean,
        "step_median_us": step_median,
        "loadavg": os.getloadavg(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--cycles", type=int, default=12000)
    p.add_argument("--cvxpy-every", type=int, default=40, help="re-solve every Nth QP with cvxpy")
    p.add_argument("--no-reference", action="store_true", help="skip the filterpy controller side by side")
    p.add_argument("--no-trial", action="store_true", help="skip the 200 Hz trial timing")
    p.add_argument("--no-parts", action="store_true", help="skip the guard/trigger side-by-side timings")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    r = run(args.rate_hz, args.cycles, args.cvxpy_every, reference=not args.no_reference)
    if not args.no_trial:
        r["trial"] = trial_speed()
    if not args.no_parts:
        r["guard"] = guard_side_by_side()
    if args.json:
        print(json.dumps(r))
        return 0
    print(
        f"controller benchmark: {r['cycles']} cycles at {r['rate_hz']:.0f} Hz, solver {r['solver']}, "
        f"load average {r['loadavg'][0]:.2f} {r['loadavg'][1]:.2f} {r['loadavg'][2]:.2f}"
    )
    rows = [("step", "whole controller step"), ("qp_step", "QP step (build + solve)")]
    if "filterpy_step" in r:
        rows.append(("filterpy_step", "same step, filterpy Kalman filters"))
    rows.append(("cvxpy_resolve", f"cvxpy re-solve ({r['cvxpy_samples']} of the same QPs)"))
    for key, label in rows:
        s = r[key]
        print(f"  {label:44s} median {s['median_us']:8.1f} us  p99 {s['p99_us']:8.1f} us  max {s['max_us']:9.1f} us")
    print(f"  step / QP step, median ratio (same run): {r['step_over_qp_median_ratio']:.2f}x")
    if "filterpy_step" in r:
        print(
            f"  filterpy-estimator step / step, median ratio (same run, same measurements): "
            f"{r['filterpy_over_step_median_ratio']:.2f}x; max |command difference| "
            f"{r['filterpy_max_command_diff']:.1e}"
        )
    print(f"  cvxpy / QP step, median ratio (same run): {r['cvxpy_over_qp_median_ratio']:.0f}x")
    st = r["stages_median_us"]
    print(
        "  per-stage medians [us]: "
        + ", ".join(f"{k} {v:.1f}" for k, v in st.items())
        + f"  (sum {sum(st.values()):.1f})"
    )
    g, o = r["step_grid_cycles"], r["step_other_cycles"]
    print(
        f"  the tail: grid-sample cycles (the trigger's point sample, one in {round(r['comb_grid_s'] * r['rate_hz'])}) median "
        f"{g['median_us']:.1f} / p99 {g['p99_us']:.1f} us, the other cycles median {o['median_us']:.1f} / p99 "
        f"{o['p99_us']:.1f} us; collector runs during the loop: {r['gc_collections']} (between steps, none inside one)"
    )
    print(f"  steps longer than the period: {r['steps_over_period']}; targets: {r['targets']}")
    if "guard" in r:
        gd = r["guard"]
        print(
            f"  hard-row guard on {gd['cycles']} recorded cycles ({gd['tunnel_cycles']} with the tunnel), interleaved: "
            f"general functions {gd['general_us']:.1f} us, preallocated HardRows {gd['preallocated_us']:.1f} us "
            f"= {gd['speedup']:.1f}x"
        )
    if "trial" in r:
        t = r["trial"]
        print(
            f"  trial {t['scenario']} at 200 Hz in memory: {t['sim_s']:.2f} s simulated in {t['wall_s']:.3f} s "
            f"wall = {t['x_realtime']:.1f}x real time (one core); per cycle: simulator {t['sim_us_per_cycle']:.1f} us "
            f"(plant, patient, sensors, truth), controller step + loop {t['rest_us_per_cycle']:.1f} us "
            f"(the step alone: mean {t['step_mean_us']:.1f}, median {t['step_median_us']:.1f} us); "
            f"load average {t['loadavg'][0]:.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
