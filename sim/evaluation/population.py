"""Population evaluation: every fall trial and no-fall session of a generated
population, with the physics oracle, the perfect-detection oracle and each trigger,
in parallel processes; then the chapter-8 report per trigger.

Definitions (``docs/fall-prevention.md``, "Population evaluation"):

* **detected**: a trigger at or after the onset and before the patient fell;
  **sensitivity** = detected / fall trials;
* **caught** (:mod:`sim.patient`): the torso came to rest in a stable equilibrium
  with the harness in the loop; ``caught_fraction`` = caught / fall trials, and
  ``caught_of_onset_caught_fraction`` = caught among the trials the
  perfect-detection oracle catches;
* **false triggers per hour**: triggers before the onset of a fall trial or in a
  no-fall session, per hour of walking (both kinds of trial; walking = the
  patient's intended path moves: standing pauses excluded);
* rates carry a Wilson 95 % interval (``<key>_ci95``), the false-trigger rate an
  exact Poisson one.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.evaluation.oracle import ideal_walker_trial
from sim.evaluation.runner import ONSET, run_population_trial
from sim.scenario import Scenario, write_scenario
from sim.subjects import generate_population, planned_walking_s
from walker_qp.metrics import poisson_rate_interval, wilson_interval

TRIGGERS = ("learned", "stride_comb", "xcom", "sgc", "safety_zone", "none")
BREAKDOWNS = ("direction", "moment", "speed_band", "bws_band")


@dataclass(frozen=True)
class Job:
    """One unit of work for a worker process: every run of one scenario.

    A fall trial: the physics oracle, the perfect-detection oracle and each trigger;
    a no-fall session: each trigger.  A unit is all or nothing, so an interrupted run
    leaves a consistent subset (``--rows`` resumes it).
    """

    scenario: Scenario
    triggers: tuple[str, ...]
    rate_hz: float | None = None


def _run(job: Job) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    sc = job.scenario
    if sc.fall is not None:
        r = ideal_walker_trial(sc)
        out.append(
            {
                "scenario": sc.name,
                "kind": "oracle",
                "outcome": r.outcome,
                "max_excursion_m": r.max_excursion_m,
                "peak_harness_force_n": r.peak_harness_force_n,
            }
        )
    for trg in job.triggers:
        row = run_population_trial(sc, trg, job.rate_hz)
        row["kind"] = "trial"
        out.append(row)
    return out


def _key(job: Job) -> str:
    return f"{job.scenario.name}|{job.rate_hz}|{','.join(job.triggers)}"


def run_jobs(
    jobs: Sequence[Job],
    workers: int,
    progress: Callable[[int, int], None] | None = None,
    rows_path: Path | None = None,
    run: bool = True,
) -> list[dict[str, Any]]:
    """Run ``jobs`` on a process pool (``workers`` <= 1: in this process); the rows of every job.

    With ``rows_path`` every finished job's rows are appended there at once (JSON lines) and
    jobs already in the file are not run again (resume); ``run=False`` only reads it.  Jobs
    run in a seeded random order, so an unfinished run is a random subset of the population.
    """
    done: dict[str, list[dict[str, Any]]] = {}
    if rows_path is not None and rows_path.exists():
        for line in rows_path.read_text(encoding="utf-8").splitlines():
            if line.strip():
                rec = json.loads(line)
                done[rec["job"]] = rec["rows"]
    todo = [j for j in jobs if _key(j) not in done]
    if run and todo:
        order = np.random.default_rng(0x5EED).permutation(len(todo))
        todo = [todo[i] for i in order]
        sink = rows_path.open("a", encoding="utf-8") if rows_path is not None else None
        try:

            def finish(job: Job, rows: list[dict[str, Any]]) -> None:
                done[_key(job)] = rows
                if sink is not None:
                    sink.write(json.dumps({"job": _key(job), "rows": rows}) + "\n")
                    sink.flush()
                if progress:
                    progress(len(done), len(jobs))

            if workers <= 1:
                for j in todo:
                    finish(j, _run(j))
            else:
                with ProcessPoolExecutor(workers) as ex:
                    futures = {ex.submit(_run, j): j for j in todo}
                    for fut in as_completed(futures):
                        finish(futures[fut], fut.result())
        finally:
            if sink is not None:
                sink.close()
    return [r for j in jobs if _key(j) in done for r in done[_key(j)]]


def _pct(vals: Sequence[float], q: float) -> float | None:
    return float(np.percentile(vals, q)) if len(vals) else None


def _mean(vals: Sequence[float]) -> float | None:
    return float(np.mean(vals)) if len(vals) else None


def _present(rows: Sequence[dict[str, Any]], key: str) -> list[float]:
    """``row[key]`` of the rows that have it (a simulated run's truth-based keys; None on hardware)."""
    return [r[key] for r in rows if r.get(key) is not None]


def _rate(key: str, k: int, n: int) -> dict[str, Any]:
    lo, hi = wilson_interval(k, n)
    return {key: (k / n if n else None), f"{key}_ci95": [lo, hi], f"{key}_n": [k, n]}


def detected(row: dict[str, Any]) -> bool:
    """A trigger at or after the onset, before the patient fell."""
    t = row.get("triggered_at_s")
    if t is None:
        return False
    fell_at = row.get("fall_outcome_time_s") if row.get("patient_fell") else None
    return fell_at is None or t <= fell_at


def _group(rows: list[dict[str, Any]], oracle: dict[str, str], onset: dict[str, str]) -> dict[str, Any]:
    n = len(rows)
    out: dict[str, Any] = {"fall_trials": n}
    out.update(_rate("sensitivity", sum(detected(r) for r in rows), n))
    out.update(_rate("caught_fraction", sum(bool(r["patient_caught"]) for r in rows), n))
    out.update(_rate("oracle_caught_fraction", sum(oracle.get(r["scenario"]) == "caught" for r in rows), n))
    if onset:
        out.update(_rate("onset_trigger_caught_fraction", sum(onset.get(r["scenario"]) == "caught" for r in rows), n))
    return out


def summarize_trigger(
    trigger: str,
    falls: list[dict[str, Any]],
    nofalls: list[dict[str, Any]],
    oracle: dict[str, str],
    onset: dict[str, str],
) -> dict[str, Any]:
    """The report of one trigger over the population (the ``--json`` object)."""
    n = len(falls)
    det = [r for r in falls if detected(r)]
    lat = [r["detection_latency_s"] for r in det]
    supported = [r for r in falls if r["triggered_at_s"] is not None]
    resp = [r["response_time_s"] for r in supported if r["response_time_s"] is not None]
    crit = [r["critical_distance_m"] for r in supported if r["critical_distance_m"] is not None]
    rebound = [r["rebound_mps"] for r in supported if r["rebound_mps"] is not None]
    walk_nofall = sum(r["walking_time_s"] for r in nofalls)
    walk_pre = sum(r["walking_time_s"] for r in falls)
    ft = sum(r["false_triggers"] for r in nofalls) + sum(r["false_triggers"] for r in falls)
    hours = (walk_nofall + walk_pre) / 3600.0
    ft_lo, ft_hi = poisson_rate_interval(ft, hours)
    onset_caught = [r for r in falls if onset.get(r["scenario"]) == "caught"]
    everyone = falls + nofalls
    out: dict[str, Any] = {
        "trigger": trigger,
        "control_rate_hz": (falls or nofalls or [{"control_rate_hz": None}])[0]["control_rate_hz"],
        "trials": n + len(nofalls),
        "fall_trials": n,
        "nofall_trials": len(nofalls),
        "nofall_walking_min": walk_nofall / 60.0,
        "walking_min_total": (walk_nofall + walk_pre) / 60.0,
        "uncatchable_trials": sorted(r["scenario"] for r in falls if oracle.get(r["scenario"]) != "caught"),
    }
    out.update(_rate("oracle_caught_fraction", sum(oracle.get(r["scenario"]) == "caught" for r in falls), n))
    out.update(_rate("onset_trigger_caught_fraction", len(onset_caught), n))
    out.update(_rate("sensitivity", len(det), n))
    out.update(_rate("caught_fraction", sum(bool(r["patient_caught"]) for r in falls), n))
    out.update(
        _rate(
            "caught_of_onset_caught_fraction", sum(bool(r["patient_caught"]) for r in onset_caught), len(onset_caught)
        )
    )
    out.update(_rate("fell_fraction", sum(bool(r["patient_fell"]) for r in falls), n))
    out.update(
        {
            "false_triggers": ft,
            "false_triggers_per_hour": ft / hours if hours > 0 else None,
            "false_triggers_per_hour_ci95": [ft_lo, ft_hi],
            "nofall_sessions_with_false_trigger": sorted(r["scenario"] for r in nofalls if r["false_triggers"] > 0),
            "detection_latency_s_p50": _pct(lat, 50),
            "detection_latency_s_p95": _pct(lat, 95),
            "response_time_s_mean": _mean(resp),
            "response_time_s_p95": _pct(resp, 95),
            "response_time_never_at_rest": len(supported) - len(resp),
            "critical_distance_m_mean": _mean(crit),
            "critical_distance_m_p95": _pct(crit, 95),
            "rebound_mps_max": max(rebound) if rebound else None,
            "peak_support_force_n_max": max((r["peak_support_force_n"] for r in falls + nofalls), default=0.0),
            "max_wheel_speed_mps": max((r["max_wheel_speed_mps"] for r in falls + nofalls), default=0.0),
            # the pose estimate against the truth over whole trials (what the triggers read; issue 11)
            "pose_error_m_max": max(_present(everyone, "pose_error_max_m"), default=None),
            "pose_error_m_p95": _pct(_present(everyone, "pose_error_max_m"), 95),
            # the worst error of a trial over that trial's whole path (>= 1 m): the odometry's drift per metre
            "pose_error_per_path_max": max(
                (
                    r["pose_error_max_m"] / max(1.0, r["walker_path_m"])
                    for r in everyone
                    if r.get("pose_error_max_m") is not None and r.get("walker_path_m") is not None
                ),
                default=None,
            ),
            "heading_error_deg_max": max(_present(everyone, "heading_error_max_deg"), default=None),
            "heading_error_deg_p95": _pct(_present(everyone, "heading_error_max_deg"), 95),
            "peak_hand_force_n_max": max((r["peak_hand_force_n"] for r in falls + nofalls), default=0.0),
            # hands + rope on the walker frame; above the 80 N slip force real wheels would slide (not simulated)
            "walker_load_over_slip_trials": sum(
                r.get("peak_walker_load_n", 0.0) > r.get("slip_force_limit_n", 80.0) for r in falls
            ),
        }
    )
    for b in BREAKDOWNS:
        groups: dict[str, list[dict[str, Any]]] = {}
        for r in falls:
            groups.setdefault(str(r["tags"].get(b, "?")), []).append(r)
        out[f"by_{b}"] = {g: _group(rs, oracle, onset) for g, rs in sorted(groups.items())}
    return out


@dataclass
class PopulationResult:
    """Everything one evaluation produced."""

    falls: list[Scenario]
    sessions: list[Scenario]
    oracle: dict[str, str]
    onset_rows: list[dict[str, Any]]
    rows: dict[str, tuple[list[dict[str, Any]], list[dict[str, Any]]]]  # trigger -> (falls, nofalls)
    wall_s: float
    workers: int
    cpu_s: float
    planned: dict[str, int]


def evaluate_population(
    n_falls: int,
    seed: int,
    triggers: Iterable[str] = TRIGGERS,
    rate_hz: float | None = None,
    workers: int = 2,
    nofall_min: float = 60.0,
    progress: Callable[[int, int], None] | None = None,
    rows_path: Path | None = None,
    run: bool = True,
) -> PopulationResult:
    """Generate the population of ``seed`` and run every job (oracles once, each trigger).

    ``rows_path``/``run``: see :func:`run_jobs` (stream, resume, or report from what finished).
    Trials not finished are left out of the report (the counts say how many ran).
    """
    t0, c0 = time.perf_counter(), _cpu_s()
    falls, sessions = generate_population(n_falls, seed, nofall_min)
    triggers = list(triggers)
    jobs = [Job(sc, (ONSET, *triggers), rate_hz) for sc in falls]
    # with the tunnel off nothing can trigger: no false trigger to count, the session is not run
    session_triggers = tuple(t for t in triggers if t != "none")
    if session_triggers:
        jobs += [Job(sc, session_triggers, rate_hz) for sc in sessions]
    res = run_jobs(jobs, workers, progress, rows_path, run)
    planned = {"fall_trials": len(falls), "nofall_sessions": len(sessions)}
    ran = {r["scenario"] for r in res}
    falls = [sc for sc in falls if sc.name in ran]
    sessions = [sc for sc in sessions if sc.name in ran or not session_triggers]
    oracle = {r["scenario"]: r["outcome"] for r in res if r["kind"] == "oracle"}
    trials = [r for r in res if r["kind"] == "trial"]
    onset_rows = [r for r in trials if r["trigger"] == ONSET]
    rows: dict[str, tuple[list[dict[str, Any]], list[dict[str, Any]]]] = {}
    for trg in triggers:
        rs = [r for r in trials if r["trigger"] == trg]
        fr = [r for r in rs if r["fall_onset_s"] is not None]
        nr = [r for r in rs if r["fall_onset_s"] is None]
        if trg == "none":
            nr = [_untriggered(sc) for sc in sessions]
        rows[trg] = (fr, nr)
    return PopulationResult(
        falls, sessions, oracle, onset_rows, rows, time.perf_counter() - t0, workers, _cpu_s() - c0, planned
    )


def _untriggered(sc: Scenario) -> dict[str, Any]:
    """A no-fall session with the tunnel off: it cannot trigger; its walking time, from the path."""
    return {
        "scenario": sc.name,
        "false_triggers": 0,
        "walking_time_s": planned_walking_s(sc),
        "peak_support_force_n": 0.0,
        "max_wheel_speed_mps": 0.0,
        "peak_hand_force_n": 0.0,
        "control_rate_hz": None,
        "tags": sc.tags,
    }


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def reports(res: PopulationResult) -> list[dict[str, Any]]:
    """One ``--json`` object per trigger."""
    onset = {r["scenario"]: r["fall_outcome"] or "" for r in res.onset_rows}
    out = []
    for trg, (fr, nr) in res.rows.items():
        rep = summarize_trigger(trg, fr, nr, res.oracle, onset)
        # the exposure the sessions ask for; a held patient stands, so the measured one is smaller
        ran = {r["scenario"] for r in nr}
        rep["nofall_planned_walking_min"] = sum(planned_walking_s(sc) for sc in res.sessions if sc.name in ran) / 60.0
        rep["population"] = {
            "fall_trials": len(res.falls),
            "nofall_sessions": len(res.sessions),
            "planned": res.planned,
        }
        rep["run_wall_s"], rep["run_cpu_s"], rep["workers"] = res.wall_s, res.cpu_s, res.workers
        out.append(rep)
    return out


def write_failed(res: PopulationResult, out_dir: Path, reps: list[dict[str, Any]]) -> None:
    """Write each failed trial as a scenario file under ``out_dir/<trigger>/`` and list it in ``reps``.

    Failed: a fall trial the trigger's run did not catch, a no-fall session that
    false-triggered, and (under ``uncatchable/``) every fall the physics oracle
    cannot catch.  ``python -m walker_qp.run --scenario FILE`` reruns one (the
    file carries the trigger in ``[controller.trigger]``).
    """
    by_name = {sc.name: sc for sc in res.falls + res.sessions}
    for rep in reps:
        trg = rep["trigger"]
        fr, nr = res.rows[trg]
        names = [r["scenario"] for r in fr if not r["patient_caught"]] + [
            r["scenario"] for r in nr if r["false_triggers"] > 0
        ]
        files = []
        for name in names:
            sc = by_name[name]
            sc2 = Scenario(
                sc.name, sc.subject, sc.segments, sc.fall, sc.seed, sc.duration_s, {"trigger": {"kind": trg}}, sc.tags
            )
            why = "not caught" if sc.fall is not None else "false trigger"
            files.append(
                str(
                    write_scenario(
                        sc2,
                        out_dir / trg / f"{name}.toml",
                        f"failed ({why}) with trigger '{trg}'; rerun: python -m walker_qp.run --scenario <this file>",
                    )
                )
            )
        rep["failed_trials"] = files
    for name in sorted(n for n, o in res.oracle.items() if o != "caught"):
        write_scenario(
            by_name[name],
            out_dir / "uncatchable" / f"{name}.toml",
            "the physics oracle (ideal walker locked at the onset) cannot catch this fall",
        )


def text_report(reps: list[dict[str, Any]]) -> str:
    """The table a clinician-researcher reads."""

    def pc(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f} %"

    def ci(rep: dict[str, Any], k: str) -> str:
        lo, hi = rep[f"{k}_ci95"]
        return f"{pc(rep[k])} [{100 * lo:.1f}-{100 * hi:.1f}]"

    def f(v: float | None, nd: int = 2) -> str:
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"

    r0 = reps[0]
    planned = r0["population"].get("planned", {})
    lines = [
        f"population: {r0['fall_trials']} of {planned.get('fall_trials', '?')} fall trials, "
        f"{r0['population']['nofall_sessions']} of {planned.get('nofall_sessions', '?')} no-fall sessions "
        f"({r0['nofall_walking_min']:.1f} min walking), {r0['control_rate_hz']} Hz; run {r0['run_wall_s']:.0f} s "
        f"wall, {r0['run_cpu_s']:.0f} s CPU on {r0['workers']} workers",
        f"physics oracle caught {ci(r0, 'oracle_caught_fraction')}; perfect detection (real limits) caught "
        f"{ci(r0, 'onset_trigger_caught_fraction')}; uncatchable: {len(r0['uncatchable_trials'])}",
        "",
    ]
    hdr = (
        f"{'trigger':12s} {'sensitivity':>20s} {'caught (all)':>20s} {'caught/onset-caught':>20s} "
        f"{'false/h':>16s} {'lat p50/p95 s':>14s} {'resp mean/p95 s':>16s} {'crit mean/p95 m':>16s} {'rebound':>8s}"
    )
    lines.append(hdr)
    for r in reps:
        lines.append(
            f"{r['trigger']:12s} {ci(r, 'sensitivity'):>20s} {ci(r, 'caught_fraction'):>20s} "
            f"{ci(r, 'caught_of_onset_caught_fraction'):>20s} "
            f"{f(r['false_triggers_per_hour'], 1):>6s} [{f(r['false_triggers_per_hour_ci95'][0], 1)}-"
            f"{f(r['false_triggers_per_hour_ci95'][1], 1)}] "
            f"{f(r['detection_latency_s_p50'])}/{f(r['detection_latency_s_p95']):>8s} "
            f"{f(r['response_time_s_mean'])}/{f(r['response_time_s_p95']):>10s} "
            f"{f(r['critical_distance_m_mean'], 3)}/{f(r['critical_distance_m_p95'], 3):>9s} "
            f"{f(r['rebound_mps_max']):>8s}"
        )
    lines.append("\npose estimate against the truth, worst of each trial (max / p95 over trials):")
    for r in reps:
        lines.append(
            f"  {r['trigger']:12s} position {f(r.get('pose_error_m_max'), 3)} / {f(r.get('pose_error_m_p95'), 3)} m "
            f"(at most {pc(r.get('pose_error_per_path_max'))} of the trial's path), "
            f"heading {f(r.get('heading_error_deg_max'), 1)} / {f(r.get('heading_error_deg_p95'), 1)} deg"
        )
    for b in BREAKDOWNS:
        lines.append(f"\nby {b}: caught (sensitivity) per trigger; physics oracle, perfect detection")
        for g in reps[0][f"by_{b}"]:
            cells = []
            for r in reps:
                gr = r[f"by_{b}"].get(g)
                cells.append(f"{r['trigger']} {pc(gr['caught_fraction'])} ({pc(gr['sensitivity'])})" if gr else "-")
            g0 = reps[0][f"by_{b}"][g]
            lines.append(
                f"  {g:14s} n={g0['fall_trials']:4d}  "
                + "  ".join(cells)
                + f"  | oracle {pc(g0['oracle_caught_fraction'])}, onset {pc(g0['onset_trigger_caught_fraction'])}"
            )
    return "\n".join(lines)
