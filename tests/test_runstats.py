"""Streaming run statistics agree with the record-based definitions (issue #12, flat memory)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.trials import run_trial
from walker_qp import metrics
from walker_qp.runstats import Histogram, RunStats


def test_streaming_fall_block_equals_metrics_fall_metrics():
    """Same records, same numbers: with the fall onset, and judged as if there were no fall (false triggers)."""
    res = run_trial("sim/scenarios/fall_S2.toml")
    rest = res.config.tunnel.rest_speed_mps
    for onset in (res.scenario.fall.onset_s, None, 0.5 * res.scenario.fall.onset_s):
        stats = RunStats(res.config.dt_s, onset, rest)
        for r in res.records:
            stats.add(r)
        want = metrics.fall_metrics(res.records, onset, rest)
        got = stats.fall.result()
        assert stats.summary()["max_wheel_speed_mps"] == metrics.peak_wheel_speed_mps(res.records)
        assert set(got) == set(want)
        for k, v in want.items():
            assert got[k] == (pytest.approx(v, rel=1e-12, abs=1e-12) if isinstance(v, float) else v), (onset, k)
    assert got["triggered_at_s"] is not None and got["response_time_s"] is not None


def test_histogram_percentiles_within_one_bin():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.lognormal(3.0, 0.6, 20000), rng.uniform(200, 2000, 300)])
    h = Histogram()
    for v in x:
        h.add(float(v))
    for q in (50, 90, 99, 99.9):
        assert h.percentile(q) == pytest.approx(np.percentile(x, q), rel=0.011), q
    assert Histogram().percentile(50) == 0.0


def test_run_stats_memory_is_fixed():
    """The accumulators hold no per-cycle state: 100x more records, the same size."""
    import pickle

    def size(n: int) -> int:
        s = RunStats(0.005, None, 0.03)
        for k in range(n):
            s.add({"t_s": k * 0.005, "qp_solve_us": 10.0 + k % 7, "step_us": 50.0 + k % 11,
                   "wheel_cmd_mps": [0.1, -0.2, 0.1, 0.0], "qp_source": "qp", "event": "trigger" if k == 5 else "",
                   "est_position": [0.0, 0.0, 0.0], "est_velocity": [0.0, 0.0, 0.0]})
        s.fall = None  # the metrics module's own accumulator (once it exists) is theirs to size
        return len(pickle.dumps(s))

    assert abs(size(20000) - size(200)) < 64  # a few bytes for larger counters


def _pose_stats(pairs: list[tuple[list[float], list[float] | None]]) -> dict:
    s = RunStats(0.01, None, 0.03)
    for k, (est, true) in enumerate(pairs):
        r = {"t_s": 0.01 * k, "est_position": est, "est_velocity": [0.0, 0.0, 0.0]}
        if true is not None:
            r["truth"] = {"walker_pose": true}
        s.add(r)
    return s.summary()


def test_pose_error_against_the_truth_is_the_worst_instant_with_the_heading_wrapped():
    """Issue 11's estimator bounds over a population come from these keys: the worst position error
    [m], the worst heading error [deg] wrapped to (-180, 180] (359 deg against 1 deg is 2 deg, not
    358), and the true path [m]; a NaN estimate is an infinite error; no truth (hardware): None."""
    two_pi = 2.0 * np.pi
    got = _pose_stats([
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([1.03, 0.04, np.radians(359.0)], [1.0, 0.0, np.radians(1.0)]),  # 5 cm, 2 deg across the wrap
        ([2.0, 0.01, two_pi * 3 + 0.01], [2.0, 0.0, 0.0]),  # 1 cm, 0.57 deg, three turns on
    ])
    assert got["pose_error_max_m"] == pytest.approx(0.05, abs=1e-12)
    assert got["heading_error_max_deg"] == pytest.approx(2.0, abs=1e-9)
    assert got["walker_path_m"] == pytest.approx(2.0, abs=1e-12)
    bad = _pose_stats([([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]), ([float("nan"), 0.0, 0.0], [0.1, 0.0, 0.0])])
    assert bad["pose_error_max_m"] == float("inf") and bad["heading_error_max_deg"] == 0.0
    none = _pose_stats([([0.0, 0.0, 0.0], None)])
    assert none["pose_error_max_m"] is None and none["heading_error_max_deg"] is None and none["walker_path_m"] is None
