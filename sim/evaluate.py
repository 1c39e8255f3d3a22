"""Fall-prevention evaluation (thesis ch. 7-8): ``python -m sim.evaluate``.

Without ``--population``: the shipped trials -- the five fall subjects with the
SGC, the same falls with the tunnel off, the no-fall trials with the SGC and the
safety zone, and the forward falls -- with the ch. 8 metrics beside the thesis's
figures (``--json`` prints the rows).

With ``--population N --seed S``: a generated population (:func:`sim.subjects.generate_population`:
N fall trials and at least 60 min of no-fall walking), the physics oracle, the
perfect-detection oracle and each trigger, reported per trigger (``--json``: one
object per trigger; ``--out DIR``: failed trials as scenario files, the
breakdown figure and the JSON).  Tune only on the tuning seeds
(:data:`sim.subjects.TUNING_SEEDS`); report from the validation seeds.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from sim.scenario import shipped_scenarios
from sim.trials import run_trial

THESIS_RESPONSE_TIME_S = 0.8  # section 8.1
THESIS_CRITICAL_DISTANCE_M = 0.06  # section 8.2

#: (group, scenario prefix, config overrides)
GROUPS: tuple[tuple[str, str, dict[str, Any] | None], ...] = (
    ("falls, SGC", "fall_", None),
    ("falls, tunnel off", "fall_", {"trigger": {"kind": "none"}}),
    ("falls, safety zone", "fall_", {"trigger": {"kind": "safety_zone"}}),
    ("no fall, SGC", "nofall_", None),
    ("no fall, safety zone", "nofall_", {"trigger": {"kind": "safety_zone"}}),
    ("forward falls, SGC (lateral only)", "forward_fall_", None),
    ("forward falls, SGC + forward axis", "forward_fall_", {"trigger": {"sgc_forward": True}}),
    ("no fall, SGC + forward axis", "nofall_", {"trigger": {"sgc_forward": True}}),
)

KEYS = (
    "trigger",
    "fall_onset_s",
    "triggered_at_s",
    "detection_latency_s",
    "false_triggers",
    "response_time_s",
    "critical_distance_m",
    "peak_support_force_n",
    "slip_force_limit_n",
    "max_wheel_speed_mps",
    "wheel_speed_limit_mps",
    "max_slack",
    "patient_fell",
    "max_fall_excursion_m",
    "fallbacks",
    "patient_caught",
    "rebound_mps",
    "fall_outcome",
)


def _one(job: tuple[str, str, dict[str, Any] | None]) -> dict[str, Any]:
    group, path, overrides = job
    s = run_trial(path, overrides, keep_records=False).summary
    return {"group": group, "scenario": s["scenario"], **{k: s[k] for k in KEYS}}


def evaluate(
    groups: tuple[tuple[str, str, dict[str, Any] | None], ...] = GROUPS, workers: int = 2
) -> list[dict[str, Any]]:
    """Run every trial of every group (in parallel processes) and return one row per trial."""
    jobs = [(g, str(p), o) for g, prefix, o in groups for p in shipped_scenarios(prefix)]
    if workers <= 1:
        return [_one(j) for j in jobs]
    with ProcessPoolExecutor(workers) as ex:
        return list(ex.map(_one, jobs))


def _mean(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.mean(v)) if v else None


def report(rows: list[dict[str, Any]]) -> str:
    """The table a researcher reads: per group, detection, false triggers, response, distance, falls."""

    def f(v: Any, nd: int = 3) -> str:
        return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))

    lines = []
    for group in dict.fromkeys(r["group"] for r in rows):
        rs = [r for r in rows if r["group"] == group]
        lines.append(f"\n{group}")
        lines.append(
            f"  {'trial':28s} {'latency s':>9s} {'false':>5s} {'resp s':>7s} {'crit m':>7s} "
            f"{'F_sup pk N':>10s} {'w max':>6s} {'fell':>5s}"
        )
        for r in rs:
            lines.append(
                f"  {r['scenario']:28s} {f(r['detection_latency_s']):>9s} {r['false_triggers']:>5d} "
                f"{f(r['response_time_s'], 2):>7s} {f(r['critical_distance_m']):>7s} "
                f"{r['peak_support_force_n']:>10.1f} {r['max_wheel_speed_mps']:>6.3f} "
                f"{'YES' if r['patient_fell'] else 'no':>5s}"
            )
        falls = [r for r in rs if r["fall_onset_s"] is not None]
        detected = sum(r["detection_latency_s"] is not None for r in falls)
        lines.append(
            f"  -> detected {detected}/{len(falls)} falls, false triggers {sum(r['false_triggers'] for r in rs)}, "
            f"patients fell {sum(r['patient_fell'] for r in rs)}/{len(rs)}; mean response "
            f"{f(_mean([r['response_time_s'] for r in rs]), 2)} s (thesis {THESIS_RESPONSE_TIME_S} s), mean "
            f"critical distance {f(_mean([r['critical_distance_m'] for r in rs]))} m "
            f"(thesis {THESIS_CRITICAL_DISTANCE_M} m)"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print the rows (population: one object per trigger) as JSON")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (alias of --jobs)")
    p.add_argument("--jobs", type=int, default=None, help="parallel processes (default 2)")
    p.add_argument(
        "--population",
        type=int,
        default=None,
        metavar="N",
        help="evaluate N generated fall trials (and the no-fall sessions) instead of the shipped trials",
    )
    p.add_argument("--seed", type=int, default=None, help="population seed (default: the first validation seed)")
    p.add_argument("--rate-hz", type=float, default=None, help="control rate (default: config, 200 Hz)")
    p.add_argument(
        "--trigger",
        default="all",
        choices=("all", "stride_comb", "xcom", "sgc", "safety_zone", "none", "learned"),
        help="trigger to evaluate (default: all three side by side)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write failed trials (scenario files), the breakdown figure and report.json here",
    )
    p.add_argument("--nofall-min", type=float, default=60.0, help="minutes of no-fall walking (default 60)")
    p.add_argument(
        "--rows",
        type=Path,
        default=None,
        help="append every finished trial's rows to this JSON-lines "
        "file and skip the trials already in it (resume an interrupted run)",
    )
    p.add_argument(
        "--report-only", action="store_true", help="with --rows: report the trials already in the file, run nothing"
    )
    args = p.parse_args(argv)
    workers = args.jobs or args.workers or 2
    if args.population is None:
        rows = evaluate(workers=workers)
        print(json.dumps(rows) if args.json else report(rows))
        return 0
    return population_main(args, workers)


def population_main(args: argparse.Namespace, workers: int) -> int:
    from sim.evaluation.population import TRIGGERS, evaluate_population, reports, text_report, write_failed
    from sim.subjects import VALIDATION_SEEDS

    seed = VALIDATION_SEEDS[0] if args.seed is None else args.seed
    triggers = TRIGGERS if args.trigger == "all" else (args.trigger,)
    bar = None
    if not args.json and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(unit="trial", desc="population", file=sys.stderr)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.n = done
            bar.refresh()

    if args.report_only and args.rows is None:
        print("python -m sim.evaluate: --report-only needs --rows FILE", file=sys.stderr)
        return 2
    res = evaluate_population(
        args.population,
        seed,
        triggers,
        args.rate_hz,
        workers,
        args.nofall_min,
        progress,
        args.rows,
        not args.report_only,
    )
    if bar is not None:
        bar.close()
    reps = reports(res)
    for r in reps:
        r["seed"] = seed
    if args.out is not None:
        from sim.figures import population_breakdown

        write_failed(res, args.out, reps)
        population_breakdown(reps, args.out / "population_breakdown.png")
        (args.out / "report.json").write_text(json.dumps(reps, indent=1), encoding="utf-8")
    else:
        for r in reps:
            r["failed_trials"] = [row["scenario"] for row in res.rows[r["trigger"]][0] if not row["patient_caught"]] + [
                row["scenario"] for row in res.rows[r["trigger"]][1] if row["false_triggers"] > 0
            ]
    if args.json:
        for r in reps:
            print(json.dumps(r))
    else:
        print(text_report(reps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
