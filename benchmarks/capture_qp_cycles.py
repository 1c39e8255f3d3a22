"""Record real safety-filter QPs from closed-loop trials as a benchmark data set.

``python benchmarks/capture_qp_cycles.py`` runs, in closed loop with the
default controller (DAQP, deadline lifted as in every offline trial):

* the shipped ``near_limit`` trial (a hard row active in most cycles), every cycle;
* fall trials of the validation population nobody tuned on (``sim.subjects.VALIDATION_SEEDS``,
  9001-9003, the population ``python -m sim.evaluate --population`` reports): per seed the first
  :data:`FALLS_PER_SEED` fall trials whose tunnel switches on, each :data:`FALL_WINDOW` cycles
  from 20 cycles before the tunnel is on at the fall (its first switch-on, or the onset when the
  tunnel was already on), which keeps the file under 2 MB;

and writes ``solvers/data/near_limit_cycles.npz``: per cycle the QP exactly as
the builder wrote it (``P, q, A, l, u, hard_rows``, scaled form), its exact
optimum from the reference model (:mod:`walker_qp.analysis.reference_qp`,
certified by its active-set refinement, converted to the scaled variables), the
filter's raw inputs (so ``walker_qp`` tests can rebuild each QP; the wheel
matrix ``T(alpha)`` is not repeated: it is the QP's first four rows), the tunnel-law
gains ``c`` and the trial's whole configuration as JSON.  ``python -m
solvers.bench`` replays it without importing ``walker_qp`` or ``sim``; anyone can
time their own solver on it (``numpy.load``, one QP per row).

Also stored, for the documentation of the scaling: the condition number of
each cycle's KKT matrix at the optimum's active set in the scaled QP, and in
the same QP unscaled back to newtons with the old default weight
(``slack_weight_rho = 1 1/N^2``), which is what the QP looked like before.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sim.backend import InMemoryBackend
from sim.scenario import Scenario, shipped
from sim.subjects import VALIDATION_SEEDS, generate_population
from sim.trials import trial_config
from walker_qp.analysis.reference_qp import ReferenceQP
from walker_qp.controller import Controller
from walker_qp.loop import run_loop
from walker_qp.safety_filter import QPBuilder, TunnelInputs

OUT = Path(__file__).resolve().parent.parent / "solvers" / "data" / "near_limit_cycles.npz"
#: Fall-trial cycles kept per trial, from 20 cycles before the tunnel is on at the fall.
FALL_WINDOW = 200
#: Fall trials kept per validation seed (the first ones, in the population's order, whose tunnel
#: switches on), and how many of the population's trials are looked at for them.
FALLS_PER_SEED, FALLS_SCANNED = 2, 12


def record(sc: Scenario) -> tuple[Any, list[dict[str, Any]]]:
    """Run ``sc`` closed loop; every cycle's filter inputs, built QP and tunnel gains."""
    cfg = trial_config(sc)
    ctl = Controller(cfg)
    sf = ctl.filter
    inner = sf.filter
    rows: list[dict[str, Any]] = []

    def recording(u_ref: Any, u_prev: Any, t: Any, tunnel: Any, candidate: Any = None) -> Any:
        res = inner(u_ref, u_prev, t, tunnel, candidate)
        rows.append(
            {
                "u_ref": np.array(u_ref, dtype=float),
                "u_prev": np.array(u_prev, dtype=float),
                "t": np.array(t, dtype=float),
                "tunnel": copy.deepcopy(tunnel),
                "problem": res_problem(sf),
                "c": sf.builder.tunnel_c.copy(),
            }
        )
        return res

    sf.filter = recording  # type: ignore[method-assign]
    n = round(sc.total_duration_s / cfg.dt_s)
    run_loop(cfg, InMemoryBackend(cfg, sc), ctl, n, keep_records=False)
    return cfg, rows


def res_problem(sf: Any) -> Any:
    """A copy of the QP the filter just built (it overwrites its arrays next cycle)."""
    assert sf.last_problem is not None
    return sf.last_problem.copy()


def window(rows: list[dict[str, Any]], limit: int, onset_cycle: int = 0) -> list[dict[str, Any]]:
    """``limit`` cycles from 20 before the tunnel is on at the fall: its first switch-on at or after
    ``onset_cycle`` (or ``onset_cycle`` itself when the tunnel is on then); empty if never on."""
    on = [k for k, r in enumerate(rows) if r["tunnel"] is not None and r["tunnel"].ramp > 0.0]
    if not on:
        return []
    first = next((k for k in on if k >= onset_cycle), on[0])
    start = max(0, first - 20)
    return rows[start : start + limit]


def kkt_cond(P: np.ndarray, A: np.ndarray, l: np.ndarray, u: np.ndarray, z: np.ndarray) -> float:
    """Condition number of ``[[P, A_w'], [A_w, 0]]`` for the rows ``A_w`` active at ``z``.

    Active: equalities and inequalities within 1e-7 (relative to ``max(1, |bound|)``) of a
    bound; kept only while linearly independent (what an active-set solver factorises).
    """
    ax = A @ z
    tol = 1e-7 * np.maximum(1.0, np.minimum(np.abs(l), np.abs(u)))
    act = np.flatnonzero((np.abs(ax - u) <= tol) | (np.abs(ax - l) <= tol))
    keep: list[int] = []
    for i in act:
        rows = A[np.array([*keep, int(i)], dtype=int)]
        if np.linalg.matrix_rank(rows, tol=1e-10 * max(1.0, float(np.max(np.abs(rows))))) == len(keep) + 1:
            keep.append(int(i))
    aw = A[keep]
    m = len(keep)
    kkt = np.block([[P, aw.T], [aw, np.zeros((m, m))]])
    return float(np.linalg.cond(kkt))


def unscaled(
    P: np.ndarray,
    A: np.ndarray,
    l: np.ndarray,
    u: np.ndarray,
    z: np.ndarray,
    c: np.ndarray,
    row_norm: np.ndarray,
    tunnel_on: bool,
) -> tuple[np.ndarray, ...]:
    """The same QP before the scaling: slack in newtons (``s = c sigma``), tunnel rows times ``c``,
    slip rows times their gain, and the old default weight ``rho_N = 1 1/N^2`` on ``s``."""
    if not tunnel_on:
        P0 = P.copy()
        P0[3, 3] = P0[4, 4] = 1.0
        return P0, A, l, u, z
    S = np.diag([1.0, 1.0, 1.0, 1.0 / c[0], 1.0 / c[1]])  # sigma = s / c
    rs = np.r_[np.ones(4), c, row_norm]
    A0 = (A @ S) * rs[:, None]
    P0 = S @ P @ S
    P0[3, 3] = P0[4, 4] = 1.0
    big = np.abs(l) >= 1e20
    l0 = np.where(big, l, l * rs)
    u0 = np.where(np.abs(u) >= 1e20, u, u * rs)
    return P0, A0, l0, u0, np.linalg.solve(S, z)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--fall-window", type=int, default=FALL_WINDOW)
    p.add_argument("--falls-per-seed", type=int, default=FALLS_PER_SEED)
    args = p.parse_args(argv)
    trials: list[tuple[str, Any, list[dict[str, Any]]]] = []
    t0 = time.perf_counter()
    cfg, rows = record(shipped("near_limit"))
    trials.append(("near_limit", cfg, rows))
    for seed in VALIDATION_SEEDS:
        falls, _ = generate_population(FALLS_SCANNED, seed, nofall_min=0.0)
        kept = 0
        for sc in falls:
            if kept == args.falls_per_seed:
                break
            cfg, rows = record(sc)
            assert sc.fall is not None
            win = window(rows, args.fall_window, round(sc.fall.onset_s / cfg.dt_s))
            if win:  # a fall the trigger never caught switches no tunnel on: no tunnel cycles
                trials.append((f"{sc.name} (validation seed {seed})", cfg, win))
                kept += 1
    print(f"recorded {sum(len(r) for *_, r in trials)} cycles in {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    cols: dict[str, list[Any]] = {
        k: []
        for k in (
            "trial",
            "P",
            "q",
            "A",
            "l",
            "u",
            "hard_rows",
            "z_ref",
            "refined",
            "c",
            "u_ref",
            "u_prev",
            "tunnel_on",
            "tunnel",
            "kkt_cond",
            "kkt_cond_unscaled",
        )
    }
    names, configs = [], []
    for ti, (name, cfg, rows) in enumerate(trials):
        names.append(name)
        configs.append(json.dumps(dataclasses.asdict(cfg)))
        ref = ReferenceQP(cfg)
        builder = QPBuilder(cfg)
        for r in rows:
            tun: TunnelInputs | None = r["tunnel"]
            pr = r["problem"]
            sol = ref.solve(r["u_ref"], r["u_prev"], r["t"], tun)
            on = sol.tunnel_on
            c = r["c"]
            z = np.r_[sol.u, sol.s / c if on else np.zeros(2)]
            builder.build(r["u_ref"], r["u_prev"], r["t"], tun)  # for the slip rows' gains
            cols["trial"].append(ti)
            for k in ("P", "q", "A", "l", "u", "hard_rows"):
                cols[k].append(getattr(pr, k))
            cols["z_ref"].append(z)
            cols["refined"].append(sol.refined)
            cols["c"].append(c)
            cols["u_ref"].append(r["u_ref"])
            cols["u_prev"].append(r["u_prev"])
            cols["tunnel_on"].append(tun is not None)
            cols["tunnel"].append(
                np.zeros(14)
                if tun is None
                else np.r_[
                    tun.ramp,
                    tun.heading_rad,
                    tun.position_m,
                    tun.velocity_mps,
                    tun.anchor_m,
                    tun.force_n,
                    tun.stiffness_n_m,
                    tun.damping_ns_m,
                ]
            )
            cols["kkt_cond"].append(kkt_cond(pr.P, pr.A, pr.l, pr.u, z))
            cols["kkt_cond_unscaled"].append(
                kkt_cond(*unscaled(pr.P, pr.A, pr.l, pr.u, z, c, builder.poly_row_norm, on))
            )
        print(f"  {name}: {len(rows)} cycles", file=sys.stderr)
    data = {k: np.array(v) for k, v in cols.items()}
    data["trial"] = data["trial"].astype(np.int16)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        args.out,
        trial_names=np.array(names),
        configs=np.array(configs),
        tunnel_fields=np.array(
            [
                "ramp",
                "heading_rad",
                "position_x",
                "position_y",
                "velocity_x",
                "velocity_y",
                "anchor_x",
                "anchor_y",
                "force_x",
                "force_y",
                "stiffness_x",
                "stiffness_y",
                "damping_x",
                "damping_y",
            ]
        ),
        **data,  # type: ignore[arg-type]  # numpy's stub types **kwds as the allow_pickle flag
    )
    print(
        f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB, {len(data['trial'])} cycles, "
        f"{int(np.sum(data['refined']))} certified)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
