"""Sweep throughput and scaling (issue #7).

Prints

* trial throughput: simulated seconds per wall second per core, from trials run one
  after another in this process (the cost of one closed-loop trial of the real
  controller on the in-memory simulator);
* the sweep's scaling from 1 to N local worker processes (default 1 and 2): wall time,
  trials per second, speed-up and parallel efficiency, the same sweep each time in
  a fresh output folder (pool start-up included), and the utilisation (time inside
  trials / (wall x workers): what start-up, consolidation and stragglers cost);
* optionally the same on a Dask cluster (``--scheduler tcp://HOST:PORT``);
* start-up (issue #13): wall time from launching ``python -m walker_qp.run`` to its first
  control cycle (the run's ``first_cycle_unix_s``), in memory and on the default virtual CAN
  bus, and what the heavy imports on that path cost on their own (``--startup-only`` prints
  just this).

::

    python benchmarks/bench_sweep.py                  # 5 fall subjects x 2 rho, 200 Hz, full trials
    python benchmarks/bench_sweep.py --quick          # 100 Hz, 5 s trials
    python benchmarks/bench_sweep.py --workers 1 2 4 --json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from sim import sweep as sw

ROOT = Path(__file__).resolve().parents[1]

#: Imports on the start-up path, each timed alone in a fresh interpreter.
IMPORTS = {
    "python itself": "pass",
    "walker_qp.controller (numpy, scipy, solvers: daqp, osqp)": "import walker_qp.controller",
    "solvers (with cvxpy if imported eagerly)": "import solvers",
    "cvxpy": "import cvxpy",
    "python-control (the run's stability check; imports matplotlib)": "import control",
    "walker_qp.run": "import walker_qp.run",
}


def _spin(n: int) -> float:
    """A fixed pure-Python CPU-bound loop; returns its wall time (the machine's per-core speed)."""
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i % 7
    return time.perf_counter() - t0


def machine_parallelism(workers: int = 2, n: int = 4_000_000) -> dict[str, float]:
    """What ``workers`` processes of pure Python get out of this machine right now.

    The same loop alone, then ``workers`` copies at once (one process each): the
    speed-up ``workers x t_alone / t_together`` is the ceiling of any process-pool
    sweep on this machine at this load (1 = the cores are not there to be had).
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(workers) as pool:
        pool.map(_spin, [1000] * workers)  # workers up
        alone = pool.apply(_spin, (n,))
        together = max(pool.map(_spin, [n] * workers))
    return {"workers": workers, "alone_s": alone, "together_s": together, "speedup_ceiling": workers * alone / together}


def _wall(cmd: list[str], env: dict[str, str], cwd: Path = ROOT) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True, cwd=cwd)
    return time.perf_counter() - t0


def startup(repeats: int = 3, root: Path = ROOT) -> dict[str, Any]:
    """Launch-to-first-cycle of ``python -m walker_qp.run`` (median of ``repeats``) and import costs.

    ``root``: the source tree to launch (another checkout, e.g. the commit before a change, for a
    before/after measured in the same run: see ``--baseline``).
    """
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    out: dict[str, Any] = {"tree": str(root), "first_cycle_s": {}, "imports_s": {}}
    with tempfile.TemporaryDirectory(prefix="bench_startup_") as tmp:
        for label, extra in (("memory", ["--backend", "memory"]), ("virtual CAN (default)", [])):
            walls = []
            for i in range(repeats):
                cmd = [
                    sys.executable,
                    "-m",
                    "walker_qp.run",
                    *extra,
                    "--duration",
                    "0.05",
                    "--json",
                    "--no-progress",
                    "--log",
                    str(Path(tmp) / f"s{i}.mcap"),
                    "--no-can-log",
                ]
                t0 = time.time()
                res = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True, cwd=root)
                line = next(ln for ln in res.stdout.splitlines() if ln.startswith("{"))
                walls.append(json.loads(line)["first_cycle_unix_s"] - t0)
            out["first_cycle_s"][label] = sorted(walls)[len(walls) // 2]
    for label, stmt in IMPORTS.items():
        walls = sorted(_wall([sys.executable, "-c", stmt], env, root) for _ in range(repeats))
        out["imports_s"][label] = walls[len(walls) // 2]
    return out


def startup_compare(baseline: Path, rounds: int = 3) -> dict[str, Any]:
    """:func:`startup` of this tree and of ``baseline``, alternating round by round (same load)."""
    runs: dict[str, list[dict[str, Any]]] = {"this": [], "baseline": []}
    for _ in range(rounds):
        runs["this"].append(startup(1))
        runs["baseline"].append(startup(1, baseline))
    out: dict[str, Any] = {}
    for key, rs in runs.items():
        med = {
            part: {k: sorted(r[part][k] for r in rs)[len(rs) // 2] for k in rs[0][part]}
            for part in ("first_cycle_s", "imports_s")
        }
        out[key] = {"tree": rs[0]["tree"], **med}
    return out


def print_startup(st: dict[str, Any]) -> None:
    print(
        "start-up, launch to first control cycle (median of runs): "
        + ", ".join(f"{k} {v:.2f} s" for k, v in st["first_cycle_s"].items())
        + " (target < 1 s)"
    )
    print("  imports alone, fresh interpreter each: " + "; ".join(f"{k} {v:.2f} s" for k, v in st["imports_s"].items()))


def bench_spec(rate_hz: float, quick: bool, values: list[float], out: Path) -> sw.SweepSpec:
    scen: dict[str, Any] = {"shipped": ["fall_S*"]}
    if quick:
        scen.update(fall_onset_s=3.0, after_onset_s=2.0)
    return sw.spec_from_dict(
        {
            "sweep": {"name": "bench", "output": str(out)},
            "scenarios": scen,
            "base": {"control": {"rate_hz": rate_hz}},
            "grid": {"qp.slack_weight_rho": values},
        }
    )


def trial_throughput(spec: sw.SweepSpec, n: int) -> dict[str, float]:
    """Serial trials in this process (after one warm-up trial)."""
    tasks = sw.plan_sweep(spec).tasks
    sw.execute_trial(tasks[0])
    sim_s = wall = 0.0
    for t in (tasks * (1 + n // len(tasks)))[:n]:
        t0 = time.perf_counter()
        row = sw.execute_trial(t)
        wall += time.perf_counter() - t0
        sim_s += row.get("sim_duration_s") or 0.0
    return {
        "trials": n,
        "sim_s": sim_s,
        "wall_s": wall,
        "sim_s_per_wall_s_per_core": sim_s / wall,
        "wall_s_per_trial": wall / n,
    }


def sweep_wall(spec: sw.SweepSpec, executor: Any, workers: int | None, out: Path) -> dict[str, Any]:
    t0 = time.perf_counter()
    res = sw.run_sweep(spec, output=out, executor=executor, workers=workers, progress=False, figures=False)
    wall = time.perf_counter() - t0
    rows = res.trials
    sim_s = float(rows["sim_duration_s"].sum())
    busy = float(rows["trial_wall_s"].sum())
    return {
        "executor": res.executor,
        "workers": res.workers,
        "trials": res.n_run,
        "failed": res.n_failed,
        "wall_s": wall,
        "run_wall_s": res.wall_s,
        "sim_s": sim_s,
        "trials_per_s": res.n_run / wall,
        "sim_s_per_wall_s": sim_s / wall,
        "sim_s_per_wall_s_per_core": sim_s / wall / res.workers,
        "trial_cpu_s": busy,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="pool sizes to compare (default 1 2)")
    p.add_argument("--rate-hz", type=float, default=200.0)
    p.add_argument("--quick", action="store_true", help="100 Hz and 5 s trials")
    p.add_argument("--values", type=float, nargs="+", default=[1e-3, 1.0], help="rho values (x 5 subjects)")
    p.add_argument("--serial-trials", type=int, default=4, help="trials for the per-core throughput")
    p.add_argument("--scheduler", help="also run on this Dask scheduler (tcp://HOST:PORT)")
    p.add_argument("--startup-only", action="store_true", help="only the start-up measurement")
    p.add_argument(
        "--baseline",
        type=Path,
        metavar="TREE",
        help="with --startup-only: also measure the start-up of this other checkout, alternating with this one",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.startup_only:
        load0 = os.getloadavg()
        if args.baseline is not None:
            both = startup_compare(args.baseline.resolve())
            both["loadavg"] = [load0, os.getloadavg()]
            if args.json:
                print(json.dumps(both, indent=1))
            else:
                print(f"load average {load0[0]:.1f} before / {os.getloadavg()[0]:.1f} after; rounds alternate trees")
                for key in ("this", "baseline"):
                    print(f"[{key}: {both[key]['tree']}]")
                    print_startup(both[key])
            return 0
        st = startup()
        st["loadavg"] = os.getloadavg()
        if args.json:
            print(json.dumps(st, indent=1))
        else:
            print(f"load average {st['loadavg'][0]:.1f}")
            print_startup(st)
        return 0
    rate = 100.0 if args.quick else args.rate_hz
    out: dict[str, Any] = {
        "cpus": os.cpu_count(),
        "loadavg_before": os.getloadavg(),
        "rate_hz": rate,
        "quick": args.quick,
    }
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        tmpd = Path(tmp)
        spec = bench_spec(rate, args.quick, args.values, tmpd / "x")
        out["trial"] = trial_throughput(spec, args.serial_trials)
        out["scaling"] = []
        for w in args.workers:
            out["scaling"].append(sweep_wall(spec, "process", w, tmpd / f"w{w}"))
        if args.scheduler:
            ex = sw.make_executor("dask", scheduler=args.scheduler)
            try:
                out["dask"] = sweep_wall(spec, ex, None, tmpd / "dask")
            finally:
                ex.close()
    out["startup"] = startup()
    out["machine"] = machine_parallelism(max(args.workers))
    base = out["scaling"][0]
    for s in out["scaling"]:
        s["speedup"] = base["wall_s"] / s["wall_s"]
        s["efficiency"] = s["speedup"] / (s["workers"] / base["workers"])
        s["utilisation"] = s["trial_cpu_s"] / (s["wall_s"] * s["workers"])
        s["trial_wall_s_mean"] = s["trial_cpu_s"] / max(s["trials"], 1)
    out["loadavg_after"] = os.getloadavg()
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    t = out["trial"]
    n_trials = out["scaling"][0]["trials"]
    print(
        f"bench_sweep: {out['cpus']} CPUs, load average {out['loadavg_before'][0]:.1f} before / "
        f"{out['loadavg_after'][0]:.1f} after; control at {rate:.0f} Hz, {n_trials} trials per sweep "
        f"({'5 s quick trials' if args.quick else 'full shipped fall trials'})"
    )
    print(
        f"trial throughput (serial, this process): {t['sim_s_per_wall_s_per_core']:.2f} simulated s per wall s "
        f"per core ({t['wall_s_per_trial']:.2f} s wall per trial of {t['sim_s'] / t['trials']:.1f} s)"
    )
    print("sweep scaling (process pool, fresh output folder each):")
    print("  workers  wall [s]  trials/s  sim s/s  sim s/s/core  speed-up  efficiency  utilisation  s/trial")
    for s in out["scaling"]:
        print(
            f"  {s['workers']:>7}  {s['wall_s']:8.1f}  {s['trials_per_s']:8.2f}  {s['sim_s_per_wall_s']:7.1f}  "
            f"{s['sim_s_per_wall_s_per_core']:12.2f}  {s['speedup']:8.2f}  {s['efficiency']:10.2f}  "
            f"{s['utilisation']:11.2f}  {s['trial_wall_s_mean']:7.2f}"
        )
    print(
        "  (s/trial: mean wall time inside one trial; it growing with the pool size means the workers "
        "compete for cores -- other load on the machine -- rather than lose time outside trials)"
    )
    m = out["machine"]
    print(
        f"  machine now: {m['workers']} copies of a pure-Python loop at once run {m['speedup_ceiling']:.2f}x "
        f"one alone ({m['alone_s']:.2f} s alone, {m['together_s']:.2f} s together): the ceiling of any "
        f"{m['workers']}-worker speed-up at this load"
    )
    print_startup(out["startup"])
    if "dask" in out:
        d = out["dask"]
        print(
            f"dask ({d['workers']} threads): {d['wall_s']:.1f} s wall, {d['sim_s_per_wall_s']:.1f} sim s/s, "
            f"{d['sim_s_per_wall_s_per_core']:.2f} per core"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
