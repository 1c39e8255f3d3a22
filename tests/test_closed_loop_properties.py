"""Closed-loop safety properties over the whole scenario space (hypothesis).

``test_safety_properties`` proves the controller's output safe for any single cycle's
input.  Here the whole system runs closed loop -- simulated patient, plant, sensors and
the default controller -- on scenarios drawn across ``sim/scenario.py: LIMITS`` (any
subject the schema admits, any path, a fall in any direction at any moment, or none),
and every cycle's command that left the controller must be finite, inside the wheel-speed
box at that cycle's caster angles (recomputed from the command, no tolerance), and its
support force within the 80 N slip limit.  The controller may stop, fall back or count
faults (an extreme patient overloads the force sensor); it may not crash or command an
unsafe velocity.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim.scenario import LIMITS, scenario_from_dict
from sim.trials import run_trial
from walker_qp.config import WalkerConfig
from walker_qp.kinematics import Kinematics

CFG = WalkerConfig()
KIN = Kinematics(CFG.geometry)
W_MAX = CFG.limits.wheel_speed_max_mps
F_MAX = CFG.limits.slip_force_max_n
#: Subject fields drawn from their whole admissible range (the rest stay at the subject's default).
SUBJECT_KEYS = tuple(k.split(".", 1)[1] for k in LIMITS if k.startswith("subject."))


def _subject_value(key: str, lo: float, hi: float) -> st.SearchStrategy[float]:
    lo_open = LIMITS[f"subject.{key}"][2]
    if key == "body_weight_support":
        hi = 0.95  # 1 is excluded by the schema (nothing left to fall)
    span = st.floats(lo, hi, allow_nan=False, exclude_min=lo_open)
    # the wide ranges (stiffness up to 1e6) are drawn log-uniformly as well, so small values appear
    if lo > 0 and hi / lo > 1e3:
        span = st.one_of(span, st.floats(math.log10(lo), math.log10(hi)).map(lambda e: 10.0**e))
    return st.one_of(st.sampled_from([lo, hi] if not lo_open else [hi]), span)


@st.composite
def scenarios(draw: st.DrawFn) -> dict[str, Any]:
    subject = {}
    for key in draw(st.lists(st.sampled_from(SUBJECT_KEYS), max_size=10, unique=True)):
        lo, hi, _ = LIMITS[f"subject.{key}"]
        assert lo is not None and hi is not None
        subject[key] = draw(_subject_value(key, lo, hi))
    segments = []
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["straight", "turn", "side_step", "stop"]))
        seg: dict[str, Any] = {"kind": kind, "duration_s": draw(st.floats(0.3, 1.5))}
        if kind in ("straight", "turn"):
            seg["speed_mps"] = draw(st.floats(-2.0, 2.0))
        if kind == "turn":
            seg["yaw_rate_rad_s"] = draw(st.floats(-3.0, 3.0))
        if kind == "side_step":
            seg["lateral_speed_mps"] = draw(st.floats(-1.0, 1.0))
        segments.append(seg)
    total = sum(s["duration_s"] for s in segments)
    data: dict[str, Any] = {"name": "drawn", "seed": draw(st.integers(0, 2**31)), "subject": subject}
    data["segment"] = segments
    if draw(st.booleans()):
        data["fall"] = {
            "onset_s": draw(st.floats(0.0, total)),
            "direction": draw(st.sampled_from(["left", "right", "forward", "backward"])),
        }
    return data


def _check_run(data: dict[str, Any], rate_hz: float) -> None:
    res = run_trial(scenario_from_dict(data), overrides={"control": {"rate_hz": rate_hz}})
    assert res.records, "no cycle ran"
    for r in res.records:
        u = np.asarray(r["u_cmd"], dtype=float)
        assert np.all(np.isfinite(u)), r["t_s"]
        wheels = KIN.wheel_matrix(np.asarray(r["alphas_rad"], dtype=float)) @ u
        assert np.max(np.abs(wheels)) <= W_MAX, (r["t_s"], wheels)
        assert max(abs(w) for w in r["wheel_cmd_mps"]) <= W_MAX
        f = r["support_force_n"]
        assert math.hypot(f[0], f[1]) <= F_MAX, (r["t_s"], f)
    assert res.summary["max_wheel_speed_mps"] <= W_MAX
    assert res.summary["peak_support_force_n"] <= F_MAX


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_any_admissible_scenario_keeps_the_command_safe(data: dict[str, Any]) -> None:
    _check_run(data, CFG.control.rate_hz)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios(), st.sampled_from([100.0, 1000.0]))
def test_any_admissible_scenario_keeps_the_command_safe_at_the_rate_bounds(data: dict[str, Any], rate: float) -> None:
    _check_run(data, rate)
