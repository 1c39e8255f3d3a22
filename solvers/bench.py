"""Benchmark: replay recorded safety-filter QPs through every backend.

``python -m solvers.bench`` loads the recorded set of real cycles shipped in
``solvers/data/near_limit_cycles.npz`` (captured from the simulator by
``python benchmarks/capture_qp_cycles.py``): every cycle of the ``near_limit``
closed-loop trial (subject pushing past the wheel-speed limit, turning so the
casters steer, drifting out of the safety zone so the tunnel and slip rows are
on) and the tunnel-on part of fall trials of a validation population, each QP
exactly as the safety filter's builder wrote it, with its certified exact
optimum (reference model: CLARABEL, then an active-set refinement of the KKT
conditions).  The cycles are replayed in order, per trial, through a fresh
instance of every backend; each solve is timed.  Printed per backend: median,
p99 and max solve time, ratio to the fastest median, the largest error of the
command ``u`` against the reference, how many cycles are off by more than
1e-6 (failures count as off), the share within 1e-6, and how many the safety
filter would reject (failed, past the deadline, or a hard row violated); and
per trial set the condition numbers of the KKT systems before and after the
scaling.

``--json`` prints one JSON object instead.  This module needs numpy and the
solver libraries only: it imports neither ``walker_qp`` nor ``sim``.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import solvers
from solvers.base import Problem, silenced_c_stdout

#: The recorded cycles (``python benchmarks/capture_qp_cycles.py`` writes it).
DATA = Path(__file__).resolve().parent / "data" / "near_limit_cycles.npz"

#: Error threshold of the "cycles off" column (m/s, rad/s on the command).
OFF_THRESHOLD = 1e-6

#: Targets of issue #3 for the real-time default on this 2-core machine; issue #14's share of
#: cycles within 1e-6 for every named solver.
TARGET_MEDIAN_US, TARGET_P99_US, TARGET_ERR, TARGET_SPEEDUP = 20.0, 60.0, 1e-6, 50.0
TARGET_AGREE = 0.999

#: The controller's real-time default (``qp.solver`` in walker_qp's config; a test keeps them equal).
REALTIME_DEFAULT = "daqp"
#: ``qp.solve_deadline_us`` default [us] and ``limits.hard_row_tolerance`` (the filter's checks).
DEADLINE_US, HARD_ROW_TOL = 500.0, 1e-6

#: Trial sets of ``--scenario``: the near-limit trial, the fall trials, or both.
SCENARIOS = ("near_limit", "falls", "all")


@dataclass(frozen=True)
class Spec:
    """One row of the benchmark: a label, a registry name and its options."""

    label: str
    backend: str
    options: dict[str, Any] = field(default_factory=dict)
    #: False for rows kept to show a solver's own defaults (not held to the agreement target)
    tuned: bool = True


def _qpsolvers_settings() -> tuple[dict[str, Any], dict[str, Any]]:
    """qpsolvers solvers' set-once :data:`~solvers.qpsolvers_backend.SETTINGS` and ``tight=True``
    settings (see :mod:`solvers.qpsolvers_backend`)."""
    try:
        from solvers.qpsolvers_backend import SETTINGS, TIGHT
    except ImportError:  # pragma: no cover - qpsolvers not installed
        return {}, {}
    return SETTINGS, TIGHT


def default_specs() -> list[Spec]:
    """Every installed backend, plus the variants worth comparing (quirks as data)."""
    specs = []
    have = set(solvers.available())
    if "daqp" in have:
        specs.append(Spec("daqp", "daqp"))
        specs.append(Spec("daqp (no warm start)", "daqp", {"warm_start": False}))
    if "osqp" in have:
        specs.append(Spec("osqp (warm, eps 1e-7, polish, rho 10)", "osqp"))
        specs.append(
            Spec(
                "osqp (OSQP defaults: eps 1e-3)",
                "osqp",
                {"eps_abs": 1e-3, "eps_rel": 1e-3, "polishing": False, "rho": 0.1},
                tuned=False,
            )
        )
    if "cvxpy" in have:
        specs.append(Spec("cvxpy re-solve (CLARABEL tight)", "cvxpy"))
    settings, tight = _qpsolvers_settings()
    for name in sorted(have):
        if name.startswith("qpsolvers:"):
            solver = name.split(":", 1)[1]
            has_tight = solver in tight
            if solver in settings:  # the solver at its own defaults, then with the settings it needs
                specs.append(Spec(f"{name} (defaults)", name, {"own_defaults": True}, tuned=False))
                specs.append(Spec(f"{name} (set-once settings)", name))
            else:
                specs.append(Spec(f"{name} (defaults)" if has_tight else name, name, tuned=not has_tight))
            if has_tight:
                specs.append(Spec(f"{name} (tight)", name, {"tight": True}))
            if name == "qpsolvers:proxqp":
                specs.append(Spec("qpsolvers:proxqp (no warm start)", name, {"warm_start": False}))
    return specs


@dataclass
class CycleSet:
    """Recorded QPs, in trial order (what :func:`load` returns).

    Attributes
    ----------
    problems
        One :class:`~solvers.base.Problem` per cycle (the builder's arrays, scaled form).
    z_ref
        Certified exact optimum per cycle, ``(n_cycles, 5)``.
    trial
        Trial index per cycle; ``names[trial]`` is its name.
    refined
        Whether the reference's active-set refinement certified the cycle.
    kkt_cond, kkt_cond_unscaled
        Condition number of the KKT matrix at the optimum's active set, scaled QP and
        the same QP before the scaling (slack in newtons, old default weight).
    """

    problems: list[Problem]
    z_ref: np.ndarray
    trial: np.ndarray
    names: list[str]
    refined: np.ndarray
    tunnel_on: np.ndarray
    kkt_cond: np.ndarray
    kkt_cond_unscaled: np.ndarray

    def subset(self, mask: np.ndarray, limit: int | None = None) -> CycleSet:
        idx = np.flatnonzero(mask)[:limit]
        return CycleSet(
            [self.problems[i] for i in idx],
            self.z_ref[idx],
            self.trial[idx],
            self.names,
            self.refined[idx],
            self.tunnel_on[idx],
            self.kkt_cond[idx],
            self.kkt_cond_unscaled[idx],
        )


def load(path: str | Path = DATA) -> CycleSet:
    """The recorded cycles of ``path`` (default: the shipped set)."""
    with np.load(path, allow_pickle=False) as f:
        d = {k: f[k] for k in f.files}  # each f[k] decompresses its member again: read each once
    problems = [
        Problem(d["P"][k], d["q"][k], d["A"][k], d["l"][k], d["u"][k], d["hard_rows"][k])
        for k in range(d["P"].shape[0])
    ]
    return CycleSet(
        problems,
        d["z_ref"],
        d["trial"].astype(int),
        [str(n) for n in d["trial_names"]],
        d["refined"],
        d["tunnel_on"],
        d["kkt_cond"],
        d["kkt_cond_unscaled"],
    )


def select(cs: CycleSet, scenario: str, cycles: int | None = None) -> CycleSet:
    """The cycles of ``scenario`` (one of :data:`SCENARIOS`), the first ``cycles`` of them."""
    near = np.array([cs.names[t] == "near_limit" for t in cs.trial])
    mask = {"near_limit": near, "falls": ~near, "all": np.ones_like(near)}[scenario]
    return cs.subset(mask, cycles)


def replay(cs: CycleSet, spec: Spec, deadline_us: float = DEADLINE_US, tol: float = HARD_ROW_TOL) -> dict[str, Any]:
    """Replay the cycles in order through ``spec``'s backend (a fresh instance per trial).

    Each cycle the recorded arrays are copied into one working problem, as the
    builder overwrites its arrays in place, and ``backend.solve`` is timed.
    """
    n = len(cs.problems)
    wall = np.empty(n)
    solve = np.empty(n)
    iters = np.zeros(n)
    x = np.full((n, 5), np.nan)
    rejected = {"failed": 0, "deadline": 0, "hard row": 0}
    deadline = deadline_us * 1e-6
    pc = time.perf_counter
    backend = None
    work = cs.problems[0].copy() if n else None
    last_trial = -1
    gc_was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        with silenced_c_stdout():
            for k, p in enumerate(cs.problems):
                if cs.trial[k] != last_trial:  # a new trial: a fresh backend, as a new controller would have
                    backend = solvers.get_backend(spec.backend, **spec.options)
                    last_trial = int(cs.trial[k])
                assert work is not None and backend is not None
                for name in ("P", "q", "A", "l", "u", "hard_rows"):
                    getattr(work, name)[...] = getattr(p, name)
                t0 = pc()
                sol = backend.solve(work)
                t1 = pc()
                wall[k], solve[k], iters[k] = t1 - t0, sol.total_time, sol.iterations
                if not sol.found or not np.all(np.isfinite(sol.x)):
                    rejected["failed"] += 1
                    continue
                x[k] = sol.x[:5]
                if sol.total_time > deadline:
                    rejected["deadline"] += 1
                    continue
                if p.hard_violation(sol.x) > tol:
                    rejected["hard row"] += 1
    finally:
        if gc_was:
            gc.enable()
    on = cs.tunnel_on
    err_u = np.abs(x[:, :3] - cs.z_ref[:, :3]).max(axis=1)
    err_s = np.abs(x[:, 3:] - cs.z_ref[:, 3:]).max(axis=1)
    found = np.isfinite(err_u)
    us = wall * 1e6
    off = int(np.sum(~found | (err_u > OFF_THRESHOLD)))
    return {
        "label": spec.label,
        "tuned": spec.tuned,
        "backend": backend.describe() if backend is not None else spec.backend,
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(np.max(us)),
        "solve_median_us": float(np.median(solve) * 1e6),
        "median_us_tunnel_off": float(np.median(us[~on])) if np.any(~on) else None,
        "median_us_tunnel_on": float(np.median(us[on])) if np.any(on) else None,
        "failed_tunnel_on": int(np.sum(~found & on)),
        "iterations_median": float(np.median(iters)),
        "max_err": float(np.max(err_u[found])) if np.any(found) else math.inf,
        "max_slack_err_mps": float(np.max(err_s[found])) if np.any(found) else math.inf,
        "cycles_off": off,
        "agree_fraction": 1.0 - off / max(1, n),
        "failed": int(np.sum(~found)),
        "rejected": int(sum(rejected.values())),
        "rejected_by_reason": rejected,
    }


def _cond_summary(c: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(c)), "p99": float(np.percentile(c, 99)), "max": float(np.max(c))}


def run_set(cs: CycleSet, specs: list[Spec], say: Any = lambda m: None) -> dict[str, Any]:
    """Every spec over one set of cycles, with the set's description."""
    cross = None
    if "daqp" in solvers.available():
        cross = replay(cs, Spec("daqp (primal_tol 1e-12)", "daqp", {"primal_tol": 1e-12}))["max_err"]
    rows = []
    for spec in specs:
        say(f"  {spec.label} ...")
        rows.append(replay(cs, spec))
    fastest = min(r["median_us"] for r in rows)
    for r in rows:
        r["ratio"] = r["median_us"] / fastest
    trials = sorted({cs.names[t] for t in cs.trial})
    hard = [
        bool(
            np.any(p.hard_rows)
            and np.any(
                np.abs(np.minimum(p.u - p.A @ z, p.A @ z - p.l))[p.hard_rows]
                <= 1e-7 * np.maximum(1.0, np.minimum(np.abs(p.u), np.abs(p.l)))[p.hard_rows]
            )
        )
        for p, z in zip(cs.problems, cs.z_ref, strict=True)
    ]
    return {
        "trials": trials,
        "cycles": len(cs.problems),
        "tunnel_on_fraction": float(np.mean(cs.tunnel_on)) if len(cs.problems) else 0.0,
        "hard_active_fraction": float(np.mean(hard)) if hard else 0.0,
        "reference": {
            "model": "walker_qp.analysis.reference_qp (CLARABEL tight + active-set refinement), "
            "recorded in solvers/data",
            "refined_cycles": int(np.sum(cs.refined)),
            "cross_check_daqp_max_err": cross,
        },
        "kkt_condition": {"scaled": _cond_summary(cs.kkt_cond), "before_scaling": _cond_summary(cs.kkt_cond_unscaled)},
        "backends": rows,
    }


def run(
    scenario: str = "all",
    cycles: int | None = None,
    specs: list[Spec] | None = None,
    progress: bool = False,
    data: str | Path = DATA,
) -> dict[str, Any]:
    """The whole benchmark; returns what ``--json`` prints.

    The top-level keys describe the near-limit trial (``scenario``, ``cycles``,
    ``backends``, ``targets``); ``fall_trials`` holds the same for the fall trials.
    """
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if progress else (lambda m: None)
    cs = load(data)
    specs = specs if specs is not None else default_specs()
    parts = ["near_limit", "falls"] if scenario == "all" else [scenario]
    sets = {}
    for part in parts:
        sub = select(cs, part, cycles)
        say(f"{part}: {len(sub.problems)} recorded cycles")
        sets[part] = run_set(sub, specs, say)
    main_part = sets[parts[0]]
    out: dict[str, Any] = {
        "scenario": parts[0],
        **main_part,
        "off_threshold": OFF_THRESHOLD,
        "default": REALTIME_DEFAULT,
        "data": str(data),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "platform": platform.platform(),
            "load_average_1min": _load(),
        },
    }
    if "falls" in sets and parts[0] != "falls":
        out["fall_trials"] = sets["falls"]
    out["targets"] = check_targets(out)
    return out


def _load() -> float | None:
    """1-minute load average (other processes on the machine inflate p99 and max)."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def check_targets(result: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets: the real-time default's (the row whose label is its name) and the
    share of cycles within 1e-6 of every other row, near-limit and fall trials alike."""
    rows = {r["label"]: r for r in result["backends"]}
    d = rows.get(result["default"])
    cvx = next((r for r in result["backends"] if r["label"].startswith("cvxpy")), None)
    if d is None:
        return {"checked": False}
    speedup = cvx["median_us"] / d["median_us"] if cvx else None
    t: dict[str, Any] = {
        "checked": True,
        "backend": d["label"],
        "median_us": d["median_us"],
        "median_ok": d["median_us"] <= TARGET_MEDIAN_US,
        "p99_us": d["p99_us"],
        "p99_ok": d["p99_us"] <= TARGET_P99_US,
        "max_err": d["max_err"],
        "err_ok": d["max_err"] <= TARGET_ERR and d["cycles_off"] == 0,
        "speedup_vs_cvxpy": speedup,
        "speedup_ok": None if speedup is None else speedup >= TARGET_SPEEDUP,
    }
    t["all_ok"] = all(v is not False for k, v in t.items() if k.endswith("_ok"))
    agree: dict[str, dict[str, float]] = {}
    for part in (result, result.get("fall_trials")):
        if part:
            for r in part["backends"]:
                if not r.get("tuned", True):
                    continue
                agree.setdefault(r["label"], {})[part["scenario"] if part is result else "falls"] = r["agree_fraction"]
    t["agreement"] = {k: {**v, "ok": all(f >= TARGET_AGREE for f in v.values())} for k, v in agree.items()}
    return t


def format_set(part: dict[str, Any], title: str, default: str) -> list[str]:
    """One trial set's table."""
    ref, kc = part["reference"], part["kkt_condition"]
    lines = [
        f"{title}: {part['cycles']} recorded cycles ({', '.join(part['trials'])}; hard row active at the optimum in "
        f"{100 * part['hard_active_fraction']:.1f}%, tunnel on in {100 * part['tunnel_on_fraction']:.1f}%)",
        f"reference: {ref['model']}, certified on {ref['refined_cycles']}/{part['cycles']} cycles"
        + (
            f", DAQP (primal_tol 1e-12) cross-check max |du| {ref['cross_check_daqp_max_err']:.1e}"
            if ref.get("cross_check_daqp_max_err") is not None
            else ""
        ),
        f"KKT condition number at the optimum's active set: scaled median {kc['scaled']['median']:.1e}, max "
        f"{kc['scaled']['max']:.1e}; before the scaling median {kc['before_scaling']['median']:.1e}, max "
        f"{kc['before_scaling']['max']:.1e}",
        "",
    ]
    head = (
        f"{'backend':38s} {'median us':>10s} {'p99 us':>9s} {'max us':>9s} {'x fastest':>9s} {'max err':>9s} "
        f"{'off>1e-6':>8s} {'agree %':>8s} {'failed':>6s} {'rejected':>8s}"
    )
    lines += [head, "-" * len(head)]
    for r in part["backends"]:
        err = "-" if not math.isfinite(r["max_err"]) else f"{r['max_err']:.1e}"
        mark = " *" if r["label"] == default else ""
        lines.append(
            f"{r['label'] + mark:38s} {r['median_us']:10.1f} {r['p99_us']:9.1f} {r['max_us']:9.1f} "
            f"{r['ratio']:9.1f} {err:>9s} {r['cycles_off']:8d} {100 * r['agree_fraction']:8.2f} "
            f"{r['failed']:6d} {r['rejected']:8d}"
        )
    return lines


def format_table(result: dict[str, Any]) -> str:
    """The human-readable tables."""
    lines = [f"backend.solve on recorded QPs ({result['data']})", ""]
    lines += format_set(result, f"'{result['scenario']}'", result["default"])
    if result.get("fall_trials"):
        lines += ["", *format_set(result["fall_trials"], "fall trials", result["default"])]
    t = result["targets"]
    if t.get("checked"):

        def ok(b: bool | None) -> str:
            return "n/a" if b is None else ("ok" if b else "MISSED")

        sp = t["speedup_vs_cvxpy"]
        lines += [
            "",
            f"* real-time default '{t['backend']}': median {t['median_us']:.1f} us (target <= "
            f"{TARGET_MEDIAN_US:.0f}: {ok(t['median_ok'])}), p99 {t['p99_us']:.1f} us (<= {TARGET_P99_US:.0f}: "
            f"{ok(t['p99_ok'])}), max err {t['max_err']:.1e} (<= {TARGET_ERR:.0e} every cycle: "
            f"{ok(t['err_ok'])}), "
            + (
                f"{sp:.0f}x faster than the cvxpy re-solve (>= {TARGET_SPEEDUP:.0f}x: {ok(t['speedup_ok'])})"
                if sp is not None
                else "no cvxpy row"
            ),
        ]
        missed = [k for k, v in t["agreement"].items() if not v["ok"]]
        lines.append(
            f"within 1e-6 on >= {100 * TARGET_AGREE:.1f}% of cycles, near-limit and fall trials: "
            + ("every tuned row" if not missed else f"MISSED by {', '.join(missed)}")
            + " (rows at a solver's own defaults are shown, not held to it)"
        )
    m = result["machine"]
    load = m.get("load_average_1min")
    lines.append(
        f"machine: {m['cpus']} CPUs, Python {m['python']}, numpy {m['numpy']}, {m['platform']}"
        + (f", load average {load:.1f}" if load is not None else "")
    )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m solvers.bench", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--scenario",
        default="all",
        choices=SCENARIOS,
        help="recorded trials to replay: near_limit, falls, or all (default: both, two tables)",
    )
    p.add_argument("--cycles", type=int, help="number of cycles per trial set (default: all recorded)")
    p.add_argument("--backends", help="comma-separated registry names (default: every installed backend and variant)")
    p.add_argument("--data", default=str(DATA), help="recorded cycles (.npz; default the shipped set)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--check", action="store_true", help="exit 1 when the real-time default misses a target")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    specs = None
    if args.backends:
        specs = [Spec(n.strip(), n.strip()) for n in args.backends.split(",") if n.strip()]
        missing = [s.backend for s in specs if s.backend not in solvers.available()]
        if missing:
            print(f"not available: {', '.join(missing)}; available: {', '.join(solvers.available())}", file=sys.stderr)
            return 2
    if args.cycles is not None and args.cycles < 1:
        print("--cycles must be >= 1", file=sys.stderr)
        return 2
    if not Path(args.data).is_file():
        print(f"no recorded cycles at {args.data}: run python benchmarks/capture_qp_cycles.py", file=sys.stderr)
        return 2
    result = run(args.scenario, args.cycles, specs, progress=not args.json, data=args.data)
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    if args.check and not result["targets"].get("all_ok", False):
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
