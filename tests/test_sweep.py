"""Sweeps (issue #7): spec validation, sampling, generated subjects, trial identity,
resume, failed trials, aggregates and Pareto front (fast, with a stand-in trial), and
the CI sweep on the real controller: tables and figures, resume with nothing to do,
and the same table from a local Dask cluster as from the process pool.

Metric values are not asserted (the fall-detection tuning is still moving):
structure, resume, determinism and the definitions of the aggregates are.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("pyarrow")

import sim  # noqa: E402
from sim import subjects  # noqa: E402
from sim import sweep as sw  # noqa: E402
from sim.scenario import shipped  # noqa: E402
from sim.sweep import execute as sw_execute  # noqa: E402
from sim.sweep.report import aggregate, pareto_front, trials_table  # noqa: E402
from sim.trials import TrialResult, trial_config  # noqa: E402
from walker_qp.config import WalkerConfig  # noqa: E402

CI_SPEC = Path(sim.__file__).parent / "sweeps" / "ci_small.toml"
EXAMPLE_SPEC = Path(sim.__file__).parent / "sweeps" / "example_rho.toml"
ROOT = Path(__file__).resolve().parents[1]
CH8_METRICS = ("fall_onset_s", "triggered_at_s", "detection_latency_s", "false_triggers", "response_time_s",
               "critical_distance_m", "peak_support_force_n", "max_slack", "patient_fell", "max_fall_excursion_m",
               "max_wheel_speed_mps", "wheel_speed_limit_mps", "slip_force_limit_n", "fallbacks",
               "time_in_fallback_s", "cycles", "sim_duration_s", "trigger", "seed")
AGG_COLUMNS = ("sensitivity", "specificity", "false_triggers_per_min", "critical_distance_m_mean",
               "critical_distance_m_std", "peak_support_force_n_mean", "response_time_s_mean",
               "worst_slip_margin_n", "worst_wheel_speed_margin_mps", "feasible", "pareto", "rank")


# --------------------------------------------------------------------------- a stand-in trial (no simulation)


def fake_run_trial(scenario: Any, overrides: dict | None = None, seed: int | None = None, base: Any = None,
                   keep_records: bool = True) -> TrialResult:
    """Deterministic made-up ch. 8 summary; raises for rho == 13 (a trial that fails)."""
    cfg = trial_config(scenario, overrides, base)
    rho, kind = cfg.qp.slack_weight_rho, cfg.trigger.kind
    if rho == 13.0:
        raise RuntimeError("boom")
    rng = np.random.default_rng([int(seed or 0), int(rho * 1000)])
    onset = scenario.fall.onset_s if scenario.fall else None
    detected = onset is not None and (kind == "safety_zone" or rng.random() < 0.8)
    fired = onset + 0.05 + 0.2 * rng.random() if detected else None
    summary = {
        "scenario": scenario.name, "cycles": 100, "sim_duration_s": scenario.total_duration_s,
        "fall_onset_s": onset, "triggered_at_s": fired,
        "detection_latency_s": None if fired is None else fired - onset,
        "false_triggers": int(rng.random() < 0.3), "response_time_s": None if fired is None else 0.5 + rng.random(),
        "critical_distance_m": None if fired is None else 0.01 * rho ** 0.5 + 0.02 * rng.random(),
        "peak_support_force_n": 80.0 / (1.0 + rho) if fired else 0.0, "max_slack": 1.0 / rho,
        "patient_fell": fired is None and onset is not None, "max_fall_excursion_m": 0.1,
        "max_wheel_speed_mps": 0.5, "wheel_speed_limit_mps": 1.0, "slip_force_limit_n": 80.0,
        "fallbacks": 0, "time_in_fallback_s": 0.0, "trigger": kind, "fallback_reasons": {},
        "qp_solve_us_p50": rng.random(), "wall_time_s": 0.0, "log_path": None,
    }
    return TrialResult(scenario, cfg, summary, [])


def fake_spec(tmp_path: Path, **over: Any) -> sw.SweepSpec:
    data = {
        "sweep": {"name": "fake", "output": str(tmp_path / "out"), "repetitions": 2,
                  "triggers": ["sgc", "safety_zone"]},
        "scenarios": {"shipped": ["fall_S1", "fall_S2", "nofall_walk_straight_S1"]},
        "grid": {"qp.slack_weight_rho": [1.0, 4.0, 13.0]},
    }
    data.update(over)
    return sw.spec_from_dict(data, tmp_path, "fake")


@pytest.fixture
def fake_trials(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sw_execute, "run_trial", fake_run_trial)


# --------------------------------------------------------------------------- spec


def test_spec_errors_name_the_key_before_anything_runs(tmp_path: Path):
    base = {"sweep": {"output": str(tmp_path / "o")}, "scenarios": {"shipped": ["fall_S1"]}}
    with pytest.raises(sw.SweepSpecError, match="repetitionz"):
        sw.spec_from_dict({**base, "sweep": {"repetitionz": 2}})
    with pytest.raises(sw.SweepSpecError, match="slack_weight"):
        sw.spec_from_dict({**base, "grid": {"qp.slack_weight": [1.0]}})
    with pytest.raises(sw.SweepSpecError, match="no shipped scenario"):
        sw.spec_from_dict({**base, "scenarios": {"shipped": ["fall_S9"]}})
    with pytest.raises(sw.SweepSpecError, match="triggers"):
        sw.spec_from_dict({**base, "sweep": {"triggers": ["sgc", "psychic"]}})
    with pytest.raises(sw.SweepSpecError, match="low < high"):
        sw.spec_from_dict({**base, "sample": {"n": 3, "params": {"qp.weight_xy": {"low": 2.0, "high": 1.0}}}})
    with pytest.raises(sw.SweepSpecError, match="not before the end"):
        sw.spec_from_dict({**base, "scenarios": {"shipped": ["fall_S1"], "duration_s": 5.0}})
    # a value the config rejects: caught when planning, before any trial or output folder
    spec = sw.spec_from_dict({**base, "grid": {"qp.slack_weight_rho": [1.0, -1.0]}})
    with pytest.raises(sw.SweepSpecError, match=r"ρ_N=-1.*slack_weight_rho"):
        sw.run_sweep(spec, progress=False)
    assert not (tmp_path / "o").exists()


def test_rows_carry_the_dimensionless_rho_and_an_old_key_spec_is_logged(tmp_path: Path,
                                                                        caplog: pytest.LogCaptureFixture):
    """qp.tunnel_weight (rho) is a key column of every row, labelled ρ; a spec naming the deprecated
    qp.slack_weight_rho [1/N^2] still plans (labelled ρ_N, each trial converts it) and says so once."""
    import logging

    assert "qp.tunnel_weight" in sw.KEY_PARAMS and sw.short_name("qp.tunnel_weight") == "ρ"
    assert sw.short_name("qp.slack_weight_rho") == "ρ_N"
    base = {"sweep": {"output": str(tmp_path / "o")}, "scenarios": {"shipped": ["fall_S1"]}}
    with caplog.at_level(logging.WARNING, logger="walker_qp"):
        new = sw.spec_from_dict({**base, "grid": {"qp.tunnel_weight": [1.0, 100.0]}})
    assert not caplog.records
    plan = sw.plan_sweep(new)
    assert [t.effective["qp.tunnel_weight"] for t in plan.tasks] == [1.0, 100.0]
    assert [t.param_set.label for t in plan.tasks] == ["ρ=1", "ρ=100"]
    with caplog.at_level(logging.WARNING, logger="walker_qp"):
        old = sw.spec_from_dict({**base, "grid": {"qp": {"slack_weight_rho": [1e-6]}}})
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and "qp.slack_weight_rho" in msgs[0] and "qp.tunnel_weight" in msgs[0], msgs
    task = sw.plan_sweep(old).tasks[0]
    assert task.effective["qp.slack_weight_rho"] == 1e-6 and task.param_set.label == "ρ_N=1e-06"


def test_cli_dry_run_and_bad_spec(tmp_path: Path):
    r = subprocess.run([sys.executable, "-m", "sim.sweep", str(CI_SPEC), "--dry-run", "-o", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "9 parameter sets x 5 scenarios x 1 repetitions = 45 trials" in r.stdout

def test_cli_bad_spec_exits_2_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    bad = tmp_path / "bad.toml"
    bad.write_text('[scenarios]\nshipped = ["fall_S1"]\n[grid]\n"tunnel.stiffness" = [1.0]\n')
    assert sw.main([str(bad)]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "bad.toml" in err and "stiffness" in err


def test_grid_sample_and_trigger_cross_product(tmp_path: Path):
    spec = sw.spec_from_dict({
        "sweep": {"triggers": ["sgc", "safety_zone"], "seed": 3},
        "scenarios": {"shipped": ["fall_S1"]},
        "grid": {"qp": {"slack_weight_rho": [0.1, 1.0]}, "tunnel.stiffness_n_m": [600.0, 800.0, 1000.0]},
        "sample": {"method": "lhs", "n": 4, "params": {"tunnel.damping_ns_m": {"low": 300.0, "high": 1500.0}}},
    })
    sets = sw.param_sets(spec)
    assert len(sets) == 2 * 3 * 4 * 2
    assert spec.swept == ["qp.slack_weight_rho", "tunnel.stiffness_n_m", "tunnel.damping_ns_m", "trigger.kind"]
    assert len({p.id for p in sets}) == len(sets)
    assert all(set(p.params) == set(spec.swept) for p in sets)
    assert sw.param_sets(spec) == sets  # the same plan every time


def test_latin_hypercube_and_random_sampling():
    params = {"qp.weight_xy": {"low": 0.1, "high": 10.0, "log": True},
              "tunnel.damping_ns_m": {"low": 300.0, "high": 1500.0},
              "limits.polygon_sides": {"low": 6, "high": 32},
              "trigger.kind": {"choices": ["sgc", "safety_zone"]}}
    n = 10
    pts = sw.sample_points(sw.SampleSpec("lhs", n, params), seed=1)
    assert pts == sw.sample_points(sw.SampleSpec("lhs", n, params), seed=1)
    assert pts != sw.sample_points(sw.SampleSpec("lhs", n, params), seed=2)
    # one point per stratum in every dimension
    u_b = sorted((p["tunnel.damping_ns_m"] - 300.0) / 1200.0 for p in pts)
    assert [math.floor(u * n) for u in u_b] == list(range(n))
    u_w = sorted(math.log(p["qp.weight_xy"] / 0.1) / math.log(100.0) for p in pts)
    assert [math.floor(u * n) for u in u_w] == list(range(n))
    assert all(isinstance(p["limits.polygon_sides"], int) and 6 <= p["limits.polygon_sides"] <= 32 for p in pts)
    assert {p["trigger.kind"] for p in pts} == {"sgc", "safety_zone"}
    rnd = sw.sample_points(sw.SampleSpec("random", 50, params), seed=1)
    assert all(0.1 <= p["qp.weight_xy"] <= 10.0 and 300.0 <= p["tunnel.damping_ns_m"] <= 1500.0 for p in rnd)


def test_generated_subjects_stay_within_the_shipped_five():
    five = [shipped(f"fall_S{i}").subject for i in range(1, 6)]
    assert set(subjects.RANGES) == set(subjects.VARIED)
    for k, (lo, hi) in subjects.RANGES.items():
        assert min(getattr(s, k) for s in five) == pytest.approx(lo)
        assert max(getattr(s, k) for s in five) == pytest.approx(hi)
    for k, v in subjects.COMMON.items():  # what the five share, a generated subject keeps
        assert all(getattr(s, k) == v for s in subjects.generate_subjects(3, seed=1))
    gen = subjects.generate_subjects(40, seed=7)
    assert gen == subjects.generate_subjects(40, seed=7) and gen != subjects.generate_subjects(40, seed=8)
    for k, (lo, hi) in subjects.ranges_of(gen).items():
        assert subjects.RANGES[k][0] <= lo < hi <= subjects.RANGES[k][1]
    scs = subjects.generate_scenarios(12, seed=7)
    assert len(scs) == 24 and len({s.name for s in scs}) == 24
    falls = [s for s in scs if s.fall is not None]
    assert len(falls) == 12 and {s.fall.direction for s in falls} == {"left", "right"}
    for s in falls:
        walked = s.fall.onset_s * s.subject.speed_mps
        assert subjects.FALL_DISTANCE_M[0] - 0.01 <= walked <= subjects.FALL_DISTANCE_M[1] + 0.01
        assert s.total_duration_s == pytest.approx(s.fall.onset_s + subjects.AFTER_FALL_S)
    assert {s.name.split("_G")[0] for s in scs if s.fall is None} == {f"nofall_{k}" for k in subjects.NOFALL_KINDS}
    spec = sw.spec_from_dict({"scenarios": {"generated": {"n": 3, "seed": 7, "kinds": ["nofall"]}}})
    assert [s.name for s in spec.scenarios] == [s.name for s in scs if s.fall is None][:3]


def test_trial_ids_and_seeds(tmp_path: Path):
    spec = fake_spec(tmp_path, sweep={"repetitions": 3, "seed": 5})
    plan = sw.plan_sweep(spec)
    assert len(plan.tasks) == 3 * 3 * 3 == len({t.trial_id for t in plan.tasks})
    seeds: dict[tuple[int, int], set[int]] = {}
    for t in plan.tasks:
        seeds.setdefault((t.scenario_index, t.repetition), set()).add(t.seed)
        if t.repetition == 0:
            assert t.seed == t.scenario.seed  # repetition 0 reproduces the scenario file
    # common random numbers: the seed depends on scenario and repetition only
    assert all(len(s) == 1 for s in seeds.values())
    assert len({next(iter(s)) for s in seeds.values()}) == len(seeds)
    # growing the grid keeps the ids of the trials already planned (resume after extending a sweep)
    bigger = sw.plan_sweep(fake_spec(tmp_path, sweep={"repetitions": 3, "seed": 5},
                                     grid={"qp.slack_weight_rho": [1.0, 4.0, 13.0, 20.0]}))
    assert {t.trial_id for t in plan.tasks} < {t.trial_id for t in bigger.tasks}
    # deterministic mode switches the wall-clock deadline off; deterministic = false keeps the real-time one
    assert all(t.overrides["qp"]["solve_deadline_us"] == 1e6 for t in plan.tasks)
    rt = sw.plan_sweep(fake_spec(tmp_path, sweep={"deterministic": False}))
    assert {t.overrides["qp"]["solve_deadline_us"] for t in rt.tasks} == {WalkerConfig().qp.solve_deadline_us}


# --------------------------------------------------------------------------- resume, failures, aggregates


def test_failed_trials_are_recorded_and_the_sweep_goes_on(tmp_path: Path, fake_trials: None):
    spec = fake_spec(tmp_path, sweep={"output": str(tmp_path / "out"), "triggers": ["sgc", "safety_zone"]})
    res = sw.run_sweep(spec, executor="serial", progress=False, figures=False)
    # 3 rho x 2 triggers x 3 scenarios x 1 rep; rho = 13 raises in every trial
    assert res.n_trials == 18 and res.n_run == 18 and res.n_failed == 6
    t = res.trials
    failed = t[t["status"] == "failed"]
    assert (failed["qp.slack_weight_rho"] == 13.0).all() and (failed["error"] == "RuntimeError: boom").all()
    assert failed["traceback"].str.contains("fake_run_trial").all()
    assert t.loc[t["status"] == "ok", "critical_distance_m"].notna().any()
    assert "Failed trials (6" in res.report
    sets = res.param_sets.set_index("param_set")
    assert not sets.loc["ρ_N=13, trigger=sgc", "feasible"] and "3 failed" in sets.loc["ρ_N=13, trigger=sgc", "violations"]
    # a re-run does not repeat failed trials ...
    again = sw.run_sweep(spec, executor="serial", progress=False, figures=False)
    assert again.n_run == 0
    # ... unless asked to
    retry = sw.run_sweep(spec, executor="serial", progress=False, retry_failed=True, figures=False)
    assert retry.n_run == 6 and retry.n_failed == 6


def test_interrupted_sweep_resumes_where_it_stopped(tmp_path: Path, fake_trials: None):
    spec = fake_spec(tmp_path, grid={"qp.slack_weight_rho": [1.0, 4.0]})
    out = spec.output
    first = sw.run_sweep(spec, executor="serial", progress=False, max_trials=5, figures=False)
    assert first.n_run == 5 and len(first.trials) == 5 and "INCOMPLETE" in first.report
    files = {p.name: p.stat().st_mtime_ns for p in (out / "trials").glob("*.json")}
    assert len(files) == 5
    # a trial file torn by a crash, and a trial whose worker was lost: both run again
    torn = sorted(files)[0]
    (out / "trials" / torn).write_text('{"trial_id": "')
    lost = sorted(files)[1]
    row = json.loads((out / "trials" / lost).read_text())
    row["status"] = "lost"
    (out / "trials" / lost).write_text(json.dumps(row))
    (out / "trials" / ".junk.json.123.tmp").write_text("half")
    time.sleep(0.01)
    second = sw.run_sweep(spec, executor="serial", progress=False, figures=False)
    assert second.n_run == 24 - 5 + 2 and len(second.trials) == 24 and "INCOMPLETE" not in second.report
    kept = sorted(set(files) - {torn, lost})
    assert all((out / "trials" / k).stat().st_mtime_ns == files[k] for k in kept)
    assert (second.trials["status"] == "ok").all()
    third = sw.run_sweep(spec, executor="serial", progress=False, figures=False)
    assert third.n_run == 0
    manifest = json.loads((out / "sweep.json").read_text())
    assert [r["trials_run"] for r in manifest["runs"]] == [5, 21, 0]


def test_aggregate_definitions(tmp_path: Path, fake_trials: None):
    spec = fake_spec(tmp_path, grid={"qp.slack_weight_rho": [1.0, 4.0]}, sweep={
        "output": str(tmp_path / "out"), "repetitions": 3, "triggers": ["sgc", "safety_zone"]})
    res = sw.run_sweep(spec, executor="serial", progress=False, figures=False)
    t, sets = res.trials, res.param_sets
    assert set(AGG_COLUMNS) <= set(sets.columns) and len(sets) == 4
    for _, s in sets.iterrows():
        g = t[t["param_set_id"] == s["param_set_id"]]
        fall = g[g["scenario_kind"] == "fall"]
        assert s["sensitivity"] == pytest.approx(fall["triggered_at_s"].notna().mean())
        assert s["specificity"] == pytest.approx((g["false_triggers"] == 0).mean())
        walk_min = g["walking_time_s"].sum() / 60.0
        assert s["false_triggers_per_min"] == pytest.approx(g["false_triggers"].sum() / walk_min)
        det = fall[fall["triggered_at_s"].notna()]
        assert s["critical_distance_m_mean"] == pytest.approx(det["critical_distance_m"].mean())
        assert s["worst_slip_margin_n"] == pytest.approx((80.0 - g["peak_support_force_n"]).min())
        assert s["feasible"] == (s["violations"] == "")
    # walking time: no-fall trial = its walking segments, fall trial = up to the onset
    nf = t[t["scenario_kind"] == "nofall"]["walking_time_s"]
    assert (nf == 20.0).all()
    f1 = t[t["scenario"] == "fall_S1"]["walking_time_s"]
    assert (f1 == shipped("fall_S1").fall.onset_s).all()
    assert sorted(sets["rank"].tolist()) == [1, 2, 3, 4]


def test_pareto_front_minimises_every_objective():
    sets = pd.DataFrame({"a": [1.0, 2.0, 3.0, 1.0, np.nan, 0.5], "b": [3.0, 2.0, 1.0, 3.5, 0.0, 9.0]})
    eligible = np.array([True, True, True, True, True, False])
    front = pareto_front(sets, ["a", "b"], eligible)
    assert front.tolist() == [True, True, True, False, False, False]


def test_figures_and_trigger_comparison_on_a_fake_sweep(tmp_path: Path, fake_trials: None):
    spec = fake_spec(tmp_path, grid={"qp.slack_weight_rho": [1.0, 4.0], "tunnel.stiffness_n_m": [600.0, 900.0]})
    res = sw.run_sweep(spec, executor="serial", progress=False)
    names = sorted(p.name for p in res.figures)
    assert names == ["pareto.png", "sgc_vs_safety_zone.png", "vs_qp_slack_weight_rho.png",
                     "vs_tunnel_stiffness_n_m.png"]
    assert all(p.stat().st_size > 10_000 for p in res.figures)
    assert "Triggers on the same trials" in res.report and "Pareto front" in res.report


# --------------------------------------------------------------------------- the CI sweep on the real controller


@pytest.fixture(scope="module")
def ci_sweep(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``python -m sim.sweep sim/sweeps/ci_small.toml`` on a 2-process pool (in-process main)."""
    out = tmp_path_factory.mktemp("ci") / "ci_small"
    t0 = time.perf_counter()
    assert sw.main([str(CI_SPEC), "-o", str(out), "--workers", "2", "--no-progress"]) == 0
    return {"out": out, "wall_s": time.perf_counter() - t0}


def test_ci_sweep_writes_tables_report_and_figures(ci_sweep: dict[str, Any]):
    out = ci_sweep["out"]
    print(f"ci_small sweep: {ci_sweep['wall_s']:.1f} s wall on 2 processes")
    for name in ("trials.parquet", "trials.csv", "param_sets.parquet", "param_sets.csv", "report.txt",
                 "sweep.json", "figures/pareto.png", "figures/vs_qp_slack_weight_rho.png",
                 "figures/sgc_vs_safety_zone.png"):
        assert (out / name).is_file(), name
    t = pd.read_parquet(out / "trials.parquet")
    assert len(t) == 45 == len(list((out / "trials").glob("*.json")))
    assert set(sw.KEY_PARAMS) <= set(t.columns) and set(CH8_METRICS) <= set(t.columns)
    assert t["trial_id"].is_unique and (t["status"].isin(["ok", "failed"])).all()
    assert t.groupby("param_set_id").size().eq(5).all()
    assert set(t["trigger.kind"]) == {"sgc", "safety_zone", "none"}
    assert sorted(t["qp.slack_weight_rho"].unique()) == [1e-6, 1e-3, 1.0]
    assert (t["qp.tunnel_weight"] == WalkerConfig().qp.tunnel_weight).all()  # the configured rho, shown
    ok = t[t["status"] == "ok"]
    assert len(ok) >= 30  # sgc and safety zone run; 'none' is recorded, failed or not
    assert (ok["control.rate_hz"] == 100.0).all() and np.allclose(ok["sim_duration_s"], 5.0)
    assert (ok["max_wheel_speed_mps"] <= ok["wheel_speed_limit_mps"] + 1e-9).all()
    assert (ok["peak_support_force_n"] <= ok["slip_force_limit_n"] + 1e-6).all()
    assert (ok["fallbacks"] == 0).all()  # no wall-clock deadline in a sweep
    csv = pd.read_csv(out / "trials.csv")
    assert list(csv.columns) == list(t.columns) and len(csv) == 45
    sets = pd.read_parquet(out / "param_sets.parquet")
    assert len(sets) == 9 and set(AGG_COLUMNS) <= set(sets.columns)
    assert sets["pareto"].any() and sorted(sets["rank"]) == list(range(1, 10))
    report = (out / "report.txt").read_text()
    assert "Pareto front" in report and "Triggers on the same trials" in report


def test_ci_sweep_rerun_has_nothing_to_do(ci_sweep: dict[str, Any], capsys: pytest.CaptureFixture[str]):
    out = ci_sweep["out"]
    before = {p.name: p.stat().st_mtime_ns for p in (out / "trials").glob("*.json")}
    t0 = time.perf_counter()
    assert sw.main([str(CI_SPEC), "-o", str(out), "--workers", "2", "--no-progress", "--no-figures"]) == 0
    assert "0 trials run now" in capsys.readouterr().out
    assert time.perf_counter() - t0 < 20.0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "trials").glob("*.json")} == before


def test_dask_cluster_gives_the_same_table(ci_sweep: dict[str, Any], tmp_path: Path):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        ex = sw.DaskExecutor(client)
        assert ex.workers == 2
        res = sw.run_sweep(CI_SPEC, output=out, executor=ex, progress=False, figures=False)
    assert res.executor == "dask" and res.n_run == 45
    pool = pd.read_parquet(ci_sweep["out"] / "trials.parquet")
    dask = pd.read_parquet(out / "trials.parquet")
    assert dask["worker"].nunique() >= 1
    drop = [c for c in sw.VOLATILE_COLUMNS if c in pool.columns]
    pd.testing.assert_frame_equal(pool.drop(columns=drop), dask.drop(columns=drop))
    pd.testing.assert_frame_equal(pd.read_parquet(ci_sweep["out"] / "param_sets.parquet"),
                                  pd.read_parquet(out / "param_sets.parquet"))


def test_trials_table_is_in_plan_order_whatever_the_completion_order(tmp_path: Path, fake_trials: None):
    spec = fake_spec(tmp_path, grid={"qp.slack_weight_rho": [1.0, 4.0]})
    plan = sw.plan_sweep(spec)
    rows = {t.trial_id: sw.execute_trial(t) for t in reversed(plan.tasks)}
    table = trials_table(plan, rows)
    assert table["trial_id"].tolist() == [t.trial_id for t in plan.tasks]
    assert len(aggregate(table, plan)) == len(plan.param_sets)
