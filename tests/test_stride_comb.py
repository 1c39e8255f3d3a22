"""The stride-comb fall trigger (walker_qp/stride_comb.py, issue 11): its filter on synthetic gait,
then the issue's closed-loop tests on the simulated patient.

Closed-loop tests (issue 11) and what the thesis SGC (``trigger.kind = "sgc"``) did on the same
trials at 100 Hz when they were written:

* onset-phase sweep on the shipped five subjects, three phases of a stride each: the SGC detects
  9 of 15 and false-triggers before the onset in 6 (S3, S5); the stride comb detects 10 of 15 with
  no early trigger -- "every onset detected" is not met by either (strict xfail below);
* a side-step series with 1 s pauses and a strongly one-sided gait: the SGC fires 2 and 1 times,
  the stride comb none since its prediction gain (2 and 1 before);
* the same decision at 100 and 1000 Hz on a set of trials: met on the shipped falls used here;
* a forward fall caught: the SGC is lateral only and detects no forward fall (0 of the five shipped
  ones, docs/fall-prevention.md); the stride comb detects forward_fall_S1 within 0.3 s and the
  patient is caught.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sim.evaluation.runner import run_population_trial
from sim.patient import Fall, Segment, sway_shape
from sim.scenario import Scenario, shipped
from tests.gait import synthetic_gait
from walker_qp.config import TriggerConfig
from walker_qp.stride_comb import StrideCombTrigger, amdf_period, prediction_gain, stride_comb, stride_comb_floats
from walker_qp.triggers import TriggerInputs, make_trigger

CFG = TriggerConfig(kind="stride_comb")


def run(trig: StrideCombTrigger, inputs: list[TriggerInputs]) -> tuple[np.ndarray, list[tuple[float, str]]]:
    """Feed ``inputs``; the grid residuals ``(t, r_fwd, r_lat, judging)`` and the detections."""
    rows, fired, last = [], [], -1
    for inp in inputs:
        if trig.update(inp):
            fired.append((inp.t_s, trig.fired_axis))
        if trig.count != last:
            last = trig.count
            rows.append((inp.t_s, *trig.residual, float(trig.judging)))
    return np.array(rows), fired


def test_make_trigger_builds_the_stride_comb():
    assert isinstance(make_trigger(CFG, 0.005), StrideCombTrigger)


def test_comb_is_zero_on_a_stride_periodic_signal_and_the_step_on_a_step():
    """The comb of eq ``[v(t)-v(t-H)] - [v(t-T)-v(t-T-H)]``: 0 for a period-T signal of any shape,
    the full step for a velocity step newer than H."""
    n, T, H = 400, 87, 15
    k = np.arange(n)
    v = np.stack([np.sin(2 * np.pi * k / T) ** 3, np.cos(2 * np.pi * k / T) + 0.3 * np.sin(4 * np.pi * k / T)], 1)
    assert np.abs(stride_comb(v, H, float(T))).max() < 1e-12
    v2 = v.copy()
    v2[-5:, 1] += 0.2
    assert stride_comb(v2, H, float(T))[1] == pytest.approx(0.2, abs=1e-12)


def test_amdf_finds_the_stride_of_a_skewed_one_sided_sway():
    """The period is the lag at which the sway best predicts itself: within 1 % for skewed,
    hemiparetic-asymmetric sway shapes (one max and one min per stride, section 7.4)."""
    g = 0.01
    for stride, skew, asym in ((0.95, 0.0, 0.0), (1.37, 0.3, 0.5), (2.0, 0.25, -0.5)):
        t = np.arange(600) * g
        vy = np.gradient(np.array([sway_shape((s / stride) % 1.0, skew, asym) for s in t]), g)
        lag = amdf_period(vy, 60, 220, 100)
        assert lag is not None and lag * g == pytest.approx(stride, rel=0.01)
    assert amdf_period(np.zeros(600), 60, 220, 100) is None  # standing: no stride to find


def _amdf_sums_per_lag(lateral: np.ndarray, lo: int, hi: int, window: int) -> np.ndarray:
    """The period search's sums of squares as the per-lag loop made them before issue #13."""
    n = lateral.shape[0]
    x = lateral[n - window :]
    return np.array(
        [float(np.dot(d, d)) for d in (x - lateral[n - window - ell : n - ell] for ell in range(lo, hi + 1))]
    )


def test_amdf_all_lags_at_once_are_the_per_lag_sums_bit_for_bit():
    """``amdf_period`` computes every lag's sum of squares in one ``np.vecdot`` (issue #13): each is
    numpy's dot product of one row, the BLAS sum the per-lag ``np.dot`` made, so the lag and its
    parabola refinement are the same float, bit for bit, on noisy sway, on a short history (the lag
    range clipped) and with or without the trigger's preallocated buffer."""
    from walker_qp.stride_comb import amdf_work_size

    rng = np.random.default_rng(13)
    lo, hi, window = 60, 220, 100
    work = np.empty(amdf_work_size(lo, hi, window))
    checked = 0
    for n in (339, 339, 339, 250, 170):
        t = np.arange(n) * 0.01
        vy = 0.1 * np.sin(2.0 * np.pi * t / rng.uniform(0.7, 2.0)) + rng.normal(0.0, rng.uniform(1e-4, 3e-2), n)
        top = min(hi, n - window - 1)
        sums = _amdf_sums_per_lag(vy, lo, top, window)
        for buf in (work, None):
            lag = amdf_period(vy, lo, hi, window, buf)
            if buf is not None:
                assert buf[: top - lo + 1].tobytes() == sums.tobytes()  # every lag's sum, bit for bit
            best = float(sums.min())
            if best <= 0.0 or float(sums.max()) <= 1.2 * best:  # no sway to find
                assert lag is None
                continue
            k = int(np.flatnonzero(sums <= 1.2 * best)[0])
            while k + 1 < sums.size and sums[k + 1] < sums[k]:
                k += 1
            ref = float(lo + k)
            if 0 < k < sums.size - 1:
                den = sums[k - 1] - 2.0 * sums[k] + sums[k + 1]
                if den > 0.0:
                    ref += float(0.5 * (sums[k - 1] - sums[k + 1]) / den)
            assert type(lag) is float and lag == ref  # a Python float, the same one
            checked += 1
    assert checked >= 8


def test_steady_skewed_gait_stays_quiet_and_a_velocity_step_fires_at_once():
    """Strongly one-sided, skewed sway of 5 cm at 0.6 m/s: the residual stays below 5 mm/s once
    judging; a 0.3 m/s lateral velocity step (a stumble) fires "left" within 0.2 s."""
    res, fired = run(StrideCombTrigger(CFG, 0.005), synthetic_gait(200.0, 12.0))
    assert fired == []  # the start from standing included
    steady = (res[:, 3] > 0) & (res[:, 0] > 5.0)
    assert steady.any() and np.abs(res[steady, 1:3]).max() < 0.005
    _, fired = run(StrideCombTrigger(CFG, 0.005), synthetic_gait(200.0, 12.0, step_at_s=9.0, step_mps=0.3))
    assert fired and fired[0][1] == "left" and 9.0 < fired[0][0] <= 9.2


def test_prediction_gain_is_the_share_of_the_last_stride_the_gait_followed():
    """The least-squares coefficient, clipped to [0, 1]: a repeated stride 1, half its size 0.5, the
    opposite of it or standing 0, a growing gait still 1 (never more than the stride predicts)."""
    y = np.sin(np.linspace(0.0, 3.0, 50))
    for now, g in ((y, 1.0), (0.5 * y, 0.5), (-y, 0.0), (0.0 * y, 0.0), (2.0 * y, 1.0)):
        assert prediction_gain(float(now @ y), float(y @ y)) == pytest.approx(g, abs=1e-12)
    assert prediction_gain(0.0, 0.0) == 1.0  # nothing one stride back: nothing to scale


def test_a_stop_is_not_a_residual_and_a_fall_from_standing_still_fires():
    """Walking stops at 6 s (speed and sway die out with 0.6 s): the plain comb, which subtracts the
    last stride's sway from a torso that no longer sways, would reach 0.2 m/s laterally, beyond the
    0.15 m/s threshold; the gained comb stays below three quarters of it and does not fire (forward, the stop's
    own deceleration, 0.13 m/s within H from 0.6 m/s, is real and stays).  A 0.3 m/s lateral velocity step at
    9.5 s, the patient standing, fires "left" within 0.2 s."""
    trig = StrideCombTrigger(CFG, 0.005)
    plain, gained, fired, last = [], [], [], -1
    for inp in synthetic_gait(200.0, 9.0, stop_at_s=6.0):
        if trig.update(inp):
            fired.append((inp.t_s, trig.fired_axis))
        if trig.count != last and inp.t_s > 6.0:
            last = trig.count
            h = trig.hist[: min(trig.count, trig.n_hist)]
            plain.append(abs(stride_comb(h, trig.lag_h, trig.period_s / trig.grid_s)[1]))
            gained.append(abs(trig.residual[1]))
    assert fired == []
    assert max(plain) > 0.2 and max(gained) < 0.75 * CFG.comb_lateral_mps, (max(plain), max(gained))
    _, fired = run(
        StrideCombTrigger(CFG, 0.005), synthetic_gait(200.0, 11.0, step_at_s=9.5, step_mps=0.3, stop_at_s=6.0)
    )
    assert fired and fired[0][1] == "left" and 9.5 < fired[0][0] <= 9.7, fired


def test_the_detector_runs_on_its_own_grid_at_every_rate():
    """100, 200, 500 and 1000 Hz: the same grid samples and residuals to 0.01 m/s, the same decision
    at the same grid time (the detector averages each 10 ms interval, then filters on that grid)."""
    traces = {}
    for rate in (100.0, 200.0, 500.0, 1000.0):
        res, fired = run(StrideCombTrigger(CFG, 1.0 / rate), synthetic_gait(rate, 10.0, step_at_s=8.0, step_mps=0.3))
        traces[rate] = (res, fired)
        assert fired and fired[0][1] == "left"
    t_ref = traces[100.0][1][0][0]
    for rate, (_res, fired) in traces.items():
        assert abs(fired[0][0] - t_ref) <= 0.01 + 1e-9, rate
    # the residuals at a common grid time: the readings' mean over an interval differs only by the
    # sampling of the curve within it (the grid residual is a property of time, not of the rate)
    a, b = traces[200.0][0], traces[1000.0][0]
    common = np.intersect1d(np.round(a[:, 0], 6), np.round(b[:, 0], 6))
    ia = np.isin(np.round(a[:, 0], 6), common)
    ib = np.isin(np.round(b[:, 0], 6), common)
    assert np.abs(a[ia, 1:3] - b[ib, 1:3]).max() < 0.01  # 7 % of the 0.15 m/s thresholds, at the step


def test_invalid_readings_are_no_evidence():
    """NaN readings (force invalid) are left out of the grid mean: no trigger, no crash."""
    trig = StrideCombTrigger(CFG, 0.005)
    inputs = synthetic_gait(200.0, 8.0)
    for k, inp in enumerate(inputs):
        if k % 3 == 0:
            inp = replace(inp, torso_reading_m=np.full(2, np.nan))
        assert trig.update(inp) is False


# -- closed loop on the simulated patient (issue 11's tests) --------------------------------------


@pytest.fixture(scope="module", params=["learned", "stride_comb"])
def trigger(request: pytest.FixtureRequest) -> str:
    """The default (learned, since session 6) and the stride comb it is built on: issue 11's tests on both."""
    return str(request.param)


def _phase_sweep() -> list[Scenario]:
    """The shipped five falls, the onset moved through one stride in thirds (15 trials)."""
    out = []
    for i in range(1, 6):
        base = shipped(f"fall_S{i}")
        assert base.fall is not None
        for k in range(3):
            onset = round(base.fall.onset_s + k * base.subject.stride_time_s / 3, 3)
            out.append(
                Scenario(
                    f"S{i}_phase{k}",
                    base.subject,
                    base.segments,
                    Fall(onset, base.fall.direction),
                    base.seed,
                    round(onset + 2.0, 3),
                )  # detection is decided within 2 s of the onset
            )
    return out


def _detected(row: dict) -> bool:
    """The evaluator's rule: a trigger at or after the onset and before the patient fell."""
    lat, out_t = row["detection_latency_s"], row["fall_outcome_time_s"]
    if lat is None:
        return False
    return not row["patient_fell"] or row["fall_onset_s"] + lat <= out_t


@pytest.fixture(scope="module")
def sweep_rows(trigger: str) -> list[dict]:
    return [run_population_trial(sc, trigger, 100.0) for sc in _phase_sweep()]


def test_onset_phase_sweep_no_trigger_comes_early_and_most_are_detected(sweep_rows):
    """No trigger before any onset, and at least 10 of the 15 onsets detected (the thesis SGC on the
    same 15 at 100 Hz: 9 detected, six trials false-triggered before the onset)."""
    assert all(r["false_triggers"] == 0 for r in sweep_rows)
    detected = [r for r in sweep_rows if _detected(r)]
    assert len(detected) >= 10, [r["scenario"] for r in sweep_rows if not _detected(r)]


#: Known misses of the prompt-detection test, by trigger (strict xfail: it says so when they are fixed).  The
#: learned default passes since session 8 (Page's test on its log-odds: 12 of 15 within 0.15 s, 0.08-0.163 s;
#: with the 12-sample persistence 1 of 15, 0.15-0.22 s and one 0.46 s).
PROMPT_KNOWN: dict[str, str] = {}


def test_onset_phase_sweep_detections_are_prompt(sweep_rows, trigger, request):
    """What the stride comb does on the sweep, asserted: 7 of the detected onsets within 0.15 s.
    Before the prediction gain 12 were "detected": S1 and S5 phase 1 only 1.27 and 1.37 s after the
    onset, to the left for falls to the right, by the stale prediction itself (the torso had come to
    rest in the harness and the comb subtracted its last sway: the mechanism of the side-step series'
    false triggers), and 8 within 0.15 s: S4 phase 2, whose fall reverses the sway, now after 0.153 s
    instead of 0.113 s (the gain sees the reversal as a gait that stopped following its stride)."""
    if trigger in PROMPT_KNOWN:
        request.applymarker(pytest.mark.xfail(strict=True, reason=PROMPT_KNOWN[trigger]))
    detected = [r for r in sweep_rows if _detected(r)]
    assert sum(r["detection_latency_s"] <= 0.15 for r in detected) >= 7, [
        round(r["detection_latency_s"], 3) for r in detected
    ]


#: Known misses of issue 11's every-onset test, by trigger (strict xfail).
EVERY_ONSET_KNOWN = {
    "stride_comb": "issue 11 target not met: the stride comb misses S1 and S5 phase 1, S2 phase 2, S4 phases 0-1 "
    "(10/15)",
}


def test_onset_phase_sweep_every_onset_detected(sweep_rows, trigger, request):
    """Issue 11: every onset of the shipped subjects detected (SGC: 9/15; stride comb: 10/15; the
    session-6 learned model 13/15, missing S1 and S5 phase 1; the session-7 model 15/15)."""
    if trigger in EVERY_ONSET_KNOWN:
        request.applymarker(pytest.mark.xfail(strict=True, reason=EVERY_ONSET_KNOWN[trigger]))
    missed = [r["scenario"] for r in sweep_rows if not _detected(r)]
    assert missed == []


def _side_step_series() -> Scenario:
    s4 = shipped("fall_S4").subject
    segs = [Segment("straight", 3.0, s4.speed_mps)]
    for k in range(4):
        segs += [Segment("stop", 1.0), Segment("side_step", 3.0, lateral_speed_mps=0.12 if k % 2 == 0 else -0.12)]
    segs += [Segment("stop", 1.0), Segment("straight", 3.0, s4.speed_mps)]
    return Scenario("side_step_series", s4, tuple(segs), None, 7, sum(x.duration_s for x in segs) + 1.0)


def _one_sided() -> Scenario:
    sub = replace(shipped("fall_S1").subject, sway_asymmetry=0.5, sway_skew=0.3, sway_amplitude_m=0.05)
    segs = (
        Segment("straight", 12.0, sub.speed_mps),
        Segment("turn", 5.0, 0.8 * sub.speed_mps, 0.4),
        Segment("straight", 6.0, sub.speed_mps),
    )
    return Scenario("one_sided", sub, segs, None, 8, 24.0)


def test_side_step_series_and_one_sided_gait_do_not_trigger(trigger):
    """Issue 11: a side-step series with 1 s pauses and a strongly one-sided gait (asymmetry 0.5,
    skew 0.3, 5 cm sway, a turn): no trigger.  Before the prediction gain the stride comb fired twice
    and once here (the SGC too): after a pause and at the end of walking it subtracted the last
    stride's sway from a torso that had stopped swaying."""
    rows = [run_population_trial(sc, trigger, 100.0) for sc in (_side_step_series(), _one_sided())]
    assert [r["false_triggers"] for r in rows] == [0, 0]


def test_forward_fall_caught(trigger):
    """Issue 11: a forward fall caught -- shipped forward_fall_S1 detected within 0.3 s and the patient
    caught (the thesis SGC is lateral only: it detects no forward fall)."""
    r = run_population_trial(shipped("forward_fall_S1"), trigger, 100.0)
    assert r["false_triggers"] == 0 and _detected(r) and r["detection_latency_s"] <= 0.3, r
    assert r["patient_caught"], r


def test_same_decision_at_100_and_1000_hz(trigger):
    """Issue 11: the same decision at 100 and 1000 Hz on a set of trials (two shipped falls, to one
    second after the onset): detected at both rates, no false trigger, trigger times within 0.05 s
    (the detector's 10 ms grid; the readings' noise, averaged over ten samples at 1000 Hz, differs).
    On validation seed 9001 the decisions of 100 and 200 Hz agreed in 101 of 113 trials
    (docs/fall-prevention.md): the issue's >= 99 % is not met."""
    for name in ("fall_S1", "fall_S5"):
        base = shipped(name)
        assert base.fall is not None
        sc = Scenario(name, base.subject, base.segments, base.fall, base.seed, round(base.fall.onset_s + 1.0, 3))
        rows = [run_population_trial(sc, trigger, rate) for rate in (100.0, 1000.0)]
        assert [r["false_triggers"] for r in rows] == [0, 0], name
        assert all(_detected(r) for r in rows), name
        assert abs(rows[0]["triggered_at_s"] - rows[1]["triggered_at_s"]) <= 0.05, name


def test_tuning_replay_names_the_moment_of_a_false_trigger():
    """sim/tune_trigger.py's breakdown of the tuning false triggers: the path segment at the trigger
    and the one before it (the transitions the comb confuses with a fall)."""
    from sim.tune_trigger import segment_at

    rec = {"segments": [("straight", 3.0), ("stop", 1.0), ("side_step", 3.0)]}
    assert segment_at(rec, 1.0) == "->straight"
    assert segment_at(rec, 3.5) == "straight>stop"
    assert segment_at(rec, 4.0) == "stop>side_step"
    assert segment_at(rec, 9.0) == "side_step>end"


def test_the_two_column_comb_is_the_general_form_bit_for_bit():
    """:func:`stride_comb_floats` on the trigger's two columns (written out per column) against its general
    form (a third column makes it take that path; each column is computed alone), on whole and
    fractional stride lags, with and without the gain."""
    rng = np.random.default_rng(41)
    v3 = rng.normal(0.0, 0.3, (339, 3))
    for k in range(3000):
        n = int(rng.integers(180, 340))
        lag_t = float(rng.integers(60, 150)) if k % 4 == 0 else float(rng.uniform(60.0, 150.0))
        g = (1.0, 1.0, 1.0) if k % 2 else tuple(rng.uniform(0.0, 1.0, 3).tolist())
        general = stride_comb_floats(v3[:n], 15, lag_t, g)
        assert stride_comb_floats(np.ascontiguousarray(v3[:n, :2]), 15, lag_t, g[:2]) == general[:2], k
