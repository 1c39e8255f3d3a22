"""Two checkouts' controllers timed side by side, interleaved in small chunks (issue #13).

``python benchmarks/ab_compare.py OLD_TREE NEW_TREE [--rounds 30] [--chunk 300] [--trial-rounds 10]``

On a shared machine whose speed changes by 1.5-2x from one minute to the next (other jobs, a VM
that alternates between fast and slow states) two benchmark runs one after the other compare the
machine, not the code.  Here one worker process per tree (its own ``PYTHONPATH``) keeps its own
controller and in-memory simulator and runs ``--chunk`` cycles of the 1 kHz default walk when
told to; the driver alternates the two workers, the first of each round alternating too, for
``--rounds`` rounds, so both see the same machine to within a chunk (~0.1 s).  The figures are
medians over every cycle run: the whole ``Controller.step``, the QP step (build + solve, as the
controller records them) and the stages of :meth:`walker_qp.controller.Controller.stage_times_us`.
Then ``--trial-rounds`` rounds of a whole 200 Hz trial (``fall_S1`` in memory) per worker,
alternating, with the simulator's share (``bench_controller._TimedBackend``).  Each worker runs
the benchmark code of *this* checkout against its tree's package; the cycle records of the two
trees are compared too (``u_cmd`` of every cycle, bit for bit), since a speed-up must not change
a number.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from typing import Any

WORKER = r"""
import gc, json, math, sys, time
import numpy as np
sys.path.insert(0, BENCH_DIR)
from sim.backend import InMemoryBackend
from sim.scenario import shipped
from walker_qp.config import load_config, merge
from walker_qp.controller import STAGES, Controller, make_solver

cfg = merge(load_config(), {"control": {"rate_hz": 1000.0}, "qp": {"solve_deadline_us": 1e6}})
sc = shipped("default")
state = {}

def fresh():
    state["ctl"] = Controller(cfg, make_solver(cfg))
    state["be"] = InMemoryBackend(cfg, sc)
    state["meas"] = state["be"].reset()
    state["k"] = 0
    state["bin"] = None

fresh()
limit = round(sc.total_duration_s / cfg.dt_s)
for line in sys.stdin:
    cmd, n = line.split()
    n = int(n)
    if cmd == "cycles":
        out = {"step": [], "qp": [], "stages": {s: [] for s in STAGES}, "u": [], "grid": []}
        gc.disable()
        for _ in range(n):
            if state["k"] >= limit:
                fresh()
            ctl, be = state["ctl"], state["be"]
            # the stride comb's point sample (the learned trigger's grid sample): its grid interval's first cycle
            b = math.floor(float(state["meas"].t_s) / cfg.trigger.comb_grid_s + 1e-9)
            out["grid"].append(b != state.get("bin"))
            state["bin"] = b
            t0 = time.perf_counter()
            c = ctl.step(state["meas"])
            dt = (time.perf_counter() - t0) * 1e6
            r = ctl.record
            out["step"].append(dt)
            out["qp"].append(r.get("qp_build_us", 0.0) + r.get("qp_solve_us", 0.0))
            out["u"].append(r["u_cmd"])
            if not r.get("stop", False):
                for k, v in ctl.stage_times_us().items():
                    out["stages"][k].append(v)
            state["meas"] = be.step(c)
            state["k"] += 1
        gc.enable()
        gc.collect()
    else:  # one whole trial
        from bench_controller import _TimedBackend
        from sim.trials import trial_config
        from walker_qp.loop import run_loop
        tsc = shipped("fall_S1")
        tcfg = trial_config(tsc)
        be = _TimedBackend(InMemoryBackend(tcfg, tsc))
        ctl = Controller(tcfg, make_solver(tcfg))
        cycles = round(tsc.total_duration_s / tcfg.dt_s)
        t0 = time.perf_counter()
        recs, _ = run_loop(tcfg, be, ctl, cycles, log=None, keep_records=True)
        wall = time.perf_counter() - t0
        steps = [r["step_us"] for r in recs]
        out = {"wall_s": wall, "sim_s": be.sim_s, "cycles": cycles, "sim_duration_s": cycles * tcfg.dt_s,
               "step_mean_us": sum(steps) / len(steps), "u": [r["u_cmd"] for r in recs]}
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()
"""


def start(tree: str) -> subprocess.Popen[str]:
    code = WORKER.replace("BENCH_DIR", repr(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ, PYTHONPATH=os.path.abspath(tree))
    return subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=tree
    )


def ask(p: subprocess.Popen[str], cmd: str) -> dict[str, Any]:
    assert p.stdin is not None and p.stdout is not None
    p.stdin.write(cmd + "\n")
    p.stdin.flush()
    line = p.stdout.readline()
    if not line:
        raise RuntimeError("a worker died (see its stderr above)")
    return dict(json.loads(line))


def pct(v: list[float], q: float) -> float:
    s = sorted(v)
    return s[min(len(s) - 1, round(q / 100.0 * (len(s) - 1)))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--chunk", type=int, default=300)
    ap.add_argument("--trial-rounds", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    workers = {"old": start(a.old), "new": start(a.new)}
    acc: dict[str, dict[str, Any]] = {
        t: {"step": [], "qp": [], "stages": {}, "u": [], "grid": [], "trials": [], "trial_u": None} for t in workers
    }
    load0 = os.getloadavg()
    try:
        for r in range(a.rounds):
            for tag in ("old", "new") if r % 2 == 0 else ("new", "old"):
                out = ask(workers[tag], f"cycles {a.chunk}")
                d = acc[tag]
                d["step"] += out["step"]
                d["qp"] += out["qp"]
                d["u"] += out["u"]
                d["grid"] += out["grid"]
                for k, v in out["stages"].items():
                    d["stages"].setdefault(k, []).extend(v)
        for r in range(a.trial_rounds):
            for tag in ("old", "new") if r % 2 == 0 else ("new", "old"):
                out = ask(workers[tag], "trial 0")
                acc[tag]["trial_u"] = out.pop("u")
                acc[tag]["trials"].append(out)
    finally:
        for p in workers.values():
            if p.stdin is not None:
                p.stdin.close()
            p.wait(timeout=60)
    load1 = os.getloadavg()
    res: dict[str, Any] = {"load_start": load0, "load_end": load1, "rounds": a.rounds, "chunk": a.chunk}
    for tag, d in acc.items():
        row: dict[str, Any] = {
            "step_median_us": statistics.median(d["step"]),
            "step_p99_us": pct(d["step"], 99),
            "qp_median_us": statistics.median(d["qp"]),
            "grid_median_us": statistics.median([v for v, g in zip(d["step"], d["grid"], strict=True) if g]),
            "other_median_us": statistics.median([v for v, g in zip(d["step"], d["grid"], strict=True) if not g]),
            "stages_median_us": {k: statistics.median(v) for k, v in d["stages"].items()},
        }
        row["ratio"] = row["step_median_us"] / row["qp_median_us"]
        if d["trials"]:
            best = min(d["trials"], key=lambda t: t["wall_s"])
            walls = sorted(t["wall_s"] for t in d["trials"])
            row["trial_x_realtime_best"] = best["sim_duration_s"] / best["wall_s"]
            row["trial_x_realtime_median"] = best["sim_duration_s"] / statistics.median(walls)
            row["trial_sim_us_best"] = best["sim_s"] / best["cycles"] * 1e6
            row["trial_rest_us_best"] = (best["wall_s"] - best["sim_s"]) / best["cycles"] * 1e6
            row["trial_step_mean_us_best"] = best["step_mean_us"]
        res[tag] = row
    res["same_commands"] = acc["old"]["u"] == acc["new"]["u"] and acc["old"]["trial_u"] == acc["new"]["trial_u"]
    if a.json:
        print(json.dumps(res))
        return 0
    o, n = res["old"], res["new"]
    print(
        f"{a.rounds} rounds x {a.chunk} cycles per tree, interleaved; load {load0[0]:.2f} -> {load1[0]:.2f}; "
        f"commands identical: {res['same_commands']}"
    )

    def line(label: str, x: float, y: float) -> None:
        print(f"  {label:28s} {x:9.1f} {y:9.1f}   new/old {y / x:6.3f}")

    print(f"  {'':28s} {'old':>9s} {'new':>9s}")
    line("step median [us]", o["step_median_us"], n["step_median_us"])
    line("step p99 [us]", o["step_p99_us"], n["step_p99_us"])
    line("grid-sample cycles median", o["grid_median_us"], n["grid_median_us"])
    line("other cycles median", o["other_median_us"], n["other_median_us"])
    line("QP step median [us]", o["qp_median_us"], n["qp_median_us"])
    line("step / QP step", o["ratio"], n["ratio"])
    for k in o["stages_median_us"]:
        line(f"  {k}", o["stages_median_us"][k], n["stages_median_us"][k])
    if "trial_x_realtime_best" in o:
        line("trial x real time (best)", o["trial_x_realtime_best"], n["trial_x_realtime_best"])
        line("trial x real time (median)", o["trial_x_realtime_median"], n["trial_x_realtime_median"])
        line("trial simulator us/cycle", o["trial_sim_us_best"], n["trial_sim_us_best"])
        line("trial step+loop us/cycle", o["trial_rest_us_best"], n["trial_rest_us_best"])
        line("trial step mean us", o["trial_step_mean_us_best"], n["trial_step_mean_us_best"])
    return 0 if res["same_commands"] else 1


if __name__ == "__main__":
    sys.exit(main())
