"""The fall-evaluation instrument (issue 10): honest ch. 8 metrics, the harnessed
patient, the physics oracle, the population, the Wilson interval."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.evaluation.oracle import ideal_walker_trial, onset_to_impact_s
from sim.evaluation.runner import run_population_trial
from sim.patient import Fall, Patient, Segment, Subject
from sim.scenario import Scenario, load_scenario, shipped, write_scenario
from sim.subjects import (
    MOMENTS,
    POPULATION_RANGES,
    SESSION_KINDS,
    VALIDATION_SEEDS,
    generate_population,
)
from walker_qp.metrics import FallMetrics, fall_metrics, wilson_interval

REST = 0.03


def _rec(t: float, x: float, v: float, state: str, event: str = "") -> dict:
    return {"t_s": t, "event": event, "state": state, "est_position": [x, 0.0, 0.0], "est_velocity": [v, 0.0, 0.0],
            "support_force_n": [0.0, 0.0],
            "truth": {"walker_pose": [x, 0.0, 0.0], "walker_velocity_world": [v, 0.0], "fallen": False}}


def rebounding_platform(dt: float = 0.005) -> list[dict]:
    """Trigger at 1 s; the platform reverses and dips below rest at 1.2 s, rebounds to 0.21 m/s,
    and is at rest for good from 2.6 s; the tunnel releases at 4 s."""
    recs, x = [], 0.0
    for k in range(int(5.0 / dt)):
        t = k * dt
        if t < 1.0:
            v = 0.3
        elif t < 1.2:
            v = 0.3 * (1.2 - t) / 0.2
        elif t < 1.3:
            v = 0.01
        elif t < 2.6:
            v = 0.21 * math.sin(math.pi * (t - 1.3) / 1.3)
        else:
            v = 0.0
        x += v * dt
        state = "normal" if t < 1.0 or t >= 4.0 else "supporting"
        recs.append(_rec(t, x, v, state, "trigger" if abs(t - 1.0) < dt / 2 else ""))
    return recs


def test_response_time_waits_until_the_platform_stays_at_rest():
    recs = rebounding_platform()
    m = fall_metrics(recs, 0.9, REST)
    # the old "first cycle below rest" would give 0.2 s; at rest *and staying there 0.5 s* starts at 2.6 s
    assert m["triggered_at_s"] == pytest.approx(1.0)
    assert m["detection_latency_s"] == pytest.approx(0.1)
    t_rest = 2.6 - 1.3 * math.asin(REST / 0.21) / math.pi  # the rebound's tail drops below rest here, for good
    assert m["response_time_s"] == pytest.approx(t_rest - 1.0, abs=0.006)
    assert m["rebound_mps"] == pytest.approx(0.21, abs=1e-3)
    # critical distance over the whole support phase, from the anchor (the position at the trigger)
    x = [r["truth"]["walker_pose"][0] for r in recs]
    i0 = next(i for i, r in enumerate(recs) if r["event"] == "trigger")
    i1 = next(i for i, r in enumerate(recs) if r["t_s"] >= 4.0 - 1e-9)
    assert m["critical_distance_m"] == pytest.approx(max(x[i0:i1]) - x[i0], abs=1e-9)
    assert m["critical_distance_m"] > 0.1  # well past the early-stop distance (~0.03 m at 1.2 s)
    # streaming accumulator == the list function, on truth and estimate alike
    acc = FallMetrics(0.9, REST)
    for r in recs:
        acc.update(r)
    assert acc.result() == m
    assert m["response_time_est_s"] == m["response_time_s"]


def test_response_time_is_none_when_rest_does_not_last():
    recs = rebounding_platform()
    cut = [r for r in recs if r["t_s"] < 2.9]  # trial ends 0.3 s into the final rest
    assert fall_metrics(cut, 0.9, REST)["response_time_s"] is None


def test_wilson_interval_matches_newcombe_1998():
    """Newcombe, Stat. Med. 17 (1998) 857, table I, method 3 (Wilson score)."""
    for (k, n), (lo, hi) in {(81, 263): (0.2553, 0.3662), (15, 148): (0.0624, 0.1605), (0, 20): (0.0, 0.1611),
                             (1, 29): (0.0061, 0.1718)}.items():
        got = wilson_interval(k, n)
        assert got == pytest.approx((lo, hi), abs=6e-5), (k, n)


def test_patient_gives_way_to_a_held_walker():
    """A walker that never moves: the hands never push past the patient's bound, the patient
    pauses and relaxes (force falls below the 25 N release force), then tries again."""
    sub = Subject(hand_force_max_n=80.0)
    pat = Patient(sub, [Segment("straight", 20.0, 0.5)])
    pat.reset(np.zeros(2), 0.0)
    h, forces, paused = 1e-3, [], []
    for k in range(int(12.0 / h)):
        pat.step_xy((k + 1) * h, h, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        forces.append(math.hypot(pat.state.fx, pat.state.fy))
        paused.append(pat.state.pause_s > 0)
    forces_a = np.array(forces)
    assert forces_a.max() <= 80.0 + 1e-9
    assert forces_a.max() > 75.0  # it did push against the walker
    assert any(paused)
    # at the end of each pause the arms are relaxed: the release rule can see a calm user
    ends = [i for i in range(1, len(paused)) if paused[i - 1] and not paused[i]]
    assert ends and all(forces[i - 1] < 25.0 for i in ends)


def test_held_walker_in_the_loop_push_stays_bounded_and_calms():
    """Closed loop: the tunnel is forced on at 2 s during a brisk walk without a fall.  The
    patient's push stays bounded (no F/T plausibility fault -- a spring pushed without limit
    passed 500 N and was zeroed as invalid), and while the walker is held the patient gives
    way: the measured force falls below the release force, a real calm the release rule can
    see (whether it then releases is the state machine's business, issue 11)."""
    from sim.backend import InMemoryBackend
    from sim.evaluation.runner import OnsetTrigger
    from sim.trials import trial_config
    from walker_qp.controller import Controller, make_solver
    from walker_qp.loop import run_loop

    sub = Subject(speed_mps=0.8, hand_force_max_n=90.0)
    sc = Scenario("held", sub, (Segment("straight", 14.0, 0.8),), None, seed=3, duration_s=8.0)
    cfg = trial_config(sc)
    ctl = Controller(cfg, make_solver(cfg))
    ctl.trigger = OnsetTrigger(2.0)  # type: ignore[assignment]
    be = InMemoryBackend(cfg, sc)
    held_forces: list[float] = []
    all_forces: list[float] = []

    def watch(r: dict) -> None:
        f = math.hypot(*r["wrench_base"][:2])
        all_forces.append(f)
        if r.get("state") == "holding":
            held_forces.append(f)

    run_loop(cfg, be, ctl, round(sc.total_duration_s / cfg.dt_s), keep_records=False, on_record=watch)
    assert be.world.patient.state.peak_hand_n <= 90.0 + 1e-9
    assert max(all_forces) < 90.0 + 5.0  # the F/T reading: the bounded push plus sensor noise
    assert "force_invalid" not in ctl.stats.faults
    assert ctl.stats.triggers == 1
    assert held_forces and min(held_forces) < cfg.tunnel.release_force_n


@pytest.fixture(scope="module")
def validation_falls() -> list[Scenario]:
    falls, _ = generate_population(60, VALIDATION_SEEDS[1], nofall_min=0.0)
    return falls


def test_physics_oracle_catches_at_least_98_percent(validation_falls):
    outcomes = [ideal_walker_trial(sc).outcome for sc in validation_falls]
    caught = sum(o == "caught" for o in outcomes)
    assert caught >= math.ceil(0.98 * len(outcomes)), outcomes
    # and the oracle discriminates: a walker that follows the falling torso lets (nearly) all fall
    followed = [ideal_walker_trial(sc, lock=False).outcome for sc in validation_falls[:30]]
    assert sum(o == "fell" for o in followed) >= 27, followed


def test_unsupported_falls_take_the_literature_descent_time(validation_falls):
    """Onset -> impact with no harness and no walker: 583 +- 255 ms for real falls of older
    adults (video-captured, Choi et al., J Biomech 2015)."""
    times = [onset_to_impact_s(sc) for sc in validation_falls]
    assert all(t is not None for t in times)
    t = np.array(times, dtype=float)
    assert 0.583 - 0.255 < float(np.median(t)) < 0.583 + 0.255
    assert t.min() > 0.2 and t.max() < 1.5


def test_population_covers_the_ranges_and_moments():
    falls, sessions = generate_population(200, VALIDATION_SEEDS[2], nofall_min=60.0)
    assert len(falls) == 200
    for k, (lo, hi) in POPULATION_RANGES.items():
        vals = [getattr(sc.subject, k) for sc in falls]
        assert lo <= min(vals) and max(vals) <= hi
        assert max(vals) - min(vals) > 0.8 * (hi - lo), k  # spread over the range
    assert {sc.tags["moment"] for sc in falls} == set(MOMENTS)
    assert {sc.fall.direction for sc in falls if sc.fall} == {"left", "right", "forward", "backward"}
    walking = sum(s.duration_s for sc in sessions for s in sc.segments if s.kind != "stop")
    assert walking >= 3600.0
    assert {sc.tags["session"] for sc in sessions} == set(SESSION_KINDS)
    for sc in falls:  # onset inside the trial, after the start
        assert sc.fall is not None and 0.0 < sc.fall.onset_s < sc.total_duration_s
    again, _ = generate_population(200, VALIDATION_SEEDS[2], nofall_min=0.0)
    assert again == falls  # deterministic given the seed


def test_failed_trial_file_reruns(tmp_path):
    falls, _ = generate_population(1, VALIDATION_SEEDS[0], nofall_min=0.0)
    sc = falls[0]
    p = write_scenario(Scenario(sc.name, sc.subject, sc.segments, sc.fall, sc.seed, sc.duration_s,
                                {"trigger": {"kind": "none"}}, sc.tags), tmp_path / "f.toml", "why")
    back = load_scenario(p)
    assert back.subject == sc.subject and back.fall == sc.fall and back.tags == sc.tags
    assert back.controller == {"trigger": {"kind": "none"}}


def test_onset_phase_sweep_on_a_shipped_subject():
    """Moving only the onset of fall_S1 through one stride in tenths: the physics oracle and the
    perfect-detection oracle (the real support law with its 80 N and wheel limits) catch every
    phase and bring the walker to rest for good within 2.5 s; a trigger that fires promptly
    catches too.  The SGC's own figures over the phases are printed: the shipped single onset is
    one sample of ten (validation population figures in docs/fall-prevention.md)."""
    base = shipped("fall_S1")
    assert base.fall is not None
    stride = base.subject.stride_time_s
    rows: dict[str, list[dict]] = {"onset": [], "sgc": []}
    for i in range(10):
        onset = round(base.fall.onset_s + i * stride / 10, 3)
        fall = Fall(onset, base.fall.direction)
        sc = Scenario(f"S1_phase{i}", base.subject, base.segments, fall, base.seed, round(onset + 4.0, 3))
        assert ideal_walker_trial(sc).outcome == "caught"
        for trg in rows:
            rows[trg].append(run_population_trial(sc, trg))
    dt = 1.0 / rows["onset"][0]["control_rate_hz"]
    for r in rows["onset"]:
        assert r["patient_caught"], r
        assert r["detection_latency_s"] is not None and 0.0 <= r["detection_latency_s"] <= dt + 1e-9
        assert r["peak_support_force_n"] <= r["slip_force_limit_n"] + 1e-9
        assert r["response_time_s"] is not None and 0.0 <= r["response_time_s"] < 2.5, r  # at rest, and staying
        # the walker goes on until its stop ends under the torso (tunnel.stop_under_torso): at most
        # v (max_coast_s + shaped stop) = 0.4 m/s x 0.54 s = 0.22 m for this 0.4 m/s subject
        assert r["critical_distance_m"] is not None and r["critical_distance_m"] < 0.25, r
    for r in rows["sgc"]:
        if r["detection_latency_s"] is not None and r["detection_latency_s"] < 0.1:
            assert r["patient_caught"], r
    sgc_caught = sum(r["patient_caught"] for r in rows["sgc"])
    sgc_detected = sum(r["triggered_at_s"] is not None for r in rows["sgc"])
    print(f"\nfall_S1 onset sweep: SGC detected {sgc_detected}/10, caught {sgc_caught}/10; perfect detection 10/10")


CONTRACT_KEYS = (
    "trials", "fall_trials", "nofall_walking_min", "oracle_caught_fraction", "onset_trigger_caught_fraction",
    "sensitivity", "caught_fraction", "false_triggers_per_hour", "detection_latency_s_p50",
    "detection_latency_s_p95", "response_time_s_mean", "response_time_s_p95", "critical_distance_m_mean",
    "critical_distance_m_p95", "rebound_mps_max", "by_direction", "by_moment", "failed_trials",
)  # fmt: skip


def test_population_report_keys_resume_and_failed_files(tmp_path):
    """The --json contract of issue 10 on a tiny validation population; the rows file resumes
    (nothing re-run) and reproduces the report; failed trials are written as scenario files."""
    from sim.evaluation.population import evaluate_population, reports, write_failed

    rows = tmp_path / "rows.jsonl"
    res = evaluate_population(2, VALIDATION_SEEDS[0], ("sgc",), None, 1, 0.3, rows_path=rows)
    (rep,) = reports(res)
    write_failed(res, tmp_path / "out", [rep])
    for k in CONTRACT_KEYS:
        assert k in rep, k
    for k in ("oracle_caught_fraction", "onset_trigger_caught_fraction", "sensitivity", "caught_fraction",
              "false_triggers_per_hour"):
        lo, hi = rep[f"{k}_ci95"]
        assert lo <= rep[k] <= hi, k
    assert rep["fall_trials"] == 2 and rep["trials"] == 2 + rep["nofall_trials"]
    assert rep["nofall_walking_min"] > 0.3
    # the sessions ask for the minutes; a held patient stands, so what was walked is at most that
    assert rep["nofall_planned_walking_min"] >= 0.3
    assert rep["nofall_walking_min"] <= rep["nofall_planned_walking_min"] + 0.01
    for f in rep["failed_trials"]:
        assert load_scenario(f).controller == {"trigger": {"kind": "sgc"}}
    lines = rows.read_text().splitlines()
    again = evaluate_population(2, VALIDATION_SEEDS[0], ("sgc",), None, 1, 0.3, rows_path=rows, run=False)
    assert rows.read_text().splitlines() == lines
    (rep2,) = reports(again)
    assert {k: rep2[k] for k in CONTRACT_KEYS if k != "failed_trials"} == {
        k: rep[k] for k in CONTRACT_KEYS if k != "failed_trials"
    }
