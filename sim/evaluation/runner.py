"""One evaluation trial: the real controller closed loop on a population scenario,
metrics streamed (no records kept), plus the perfect-detection oracle's trigger.
"""

from __future__ import annotations

import math
import time
from typing import Any

from sim.backend import InMemoryBackend
from sim.scenario import Scenario
from sim.trials import trial_config
from walker_qp.config import WalkerConfig
from walker_qp.controller import Controller, make_solver
from walker_qp.loop import run_loop, summarize
from walker_qp.runstats import RunStats

#: ``--trigger`` kinds: the controller's triggers, and ``onset`` -- the perfect-detection oracle.
ONSET = "onset"


class OnsetTrigger:
    """Perfect detection: fires once, in the first cycle at or after the fall onset (truth).

    Stands in for the controller's trigger object (same interface: ``update``,
    ``reset``, ``name``, ``value``, ``fired_axis``); the support law, its limits
    and the state machine are the real ones.
    """

    name = ONSET
    fired_axis = ""

    def __init__(self, onset_s: float | None) -> None:
        self.onset = math.inf if onset_s is None else onset_s
        self.done = False
        self.value = 0.0

    def reset(self) -> None:  # a release re-arms a real trigger; the oracle fires only at the onset
        self.value = 0.0

    def update(self, inputs: Any) -> bool:
        if not self.done and inputs.t_s >= self.onset:  # the metrics' own rule: at or after the onset
            self.done = True
            self.value = 1.0
            return True
        return False


def trial_overrides(trigger: str, rate_hz: float | None) -> dict[str, Any]:
    ov: dict[str, Any] = {"trigger": {"kind": "sgc" if trigger == ONSET else trigger}}
    if rate_hz is not None:
        ov["control"] = {"rate_hz": float(rate_hz)}
    return ov


def run_population_trial(
    scenario: Scenario, trigger: str, rate_hz: float | None = None, base: WalkerConfig | None = None
) -> dict[str, Any]:
    """Run ``scenario`` with ``trigger`` (``sgc``, ``safety_zone``, ``none`` or ``onset``) and
    return its summary row (the run's summary keys, the scenario's tags, the patient's peaks)."""
    t0 = time.perf_counter()
    cfg = trial_config(scenario, trial_overrides(trigger, rate_hz), base)
    controller = Controller(cfg, make_solver(cfg))
    if trigger == ONSET:
        controller.trigger = OnsetTrigger(scenario.fall.onset_s if scenario.fall else None)  # type: ignore[assignment]
    backend = InMemoryBackend(cfg, scenario)
    # streaming statistics (walker_qp.metrics.FallMetrics inside): flat memory, no records kept
    stats = RunStats(cfg.dt_s, scenario.fall.onset_s if scenario.fall else None, cfg.tunnel.rest_speed_mps)
    n = round(scenario.total_duration_s / cfg.dt_s)
    _, timing = run_loop(cfg, backend, controller, n, log=None, keep_records=False, stats=stats)
    s = summarize(cfg, controller, [], timing, None, scenario, time.perf_counter() - t0, stats=stats)
    st = backend.world.patient.state
    keys = (
        "scenario",
        "trigger",
        "control_rate_hz",
        "fall_onset_s",
        "triggered_at_s",
        "detection_latency_s",
        "false_triggers",
        "response_time_s",
        "response_time_est_s",
        "critical_distance_m",
        "critical_distance_est_m",
        "rebound_mps",
        "rebound_est_mps",
        "peak_support_force_n",
        "slip_force_limit_n",
        "max_wheel_speed_mps",
        "wheel_speed_limit_mps",
        "patient_fell",
        "patient_caught",
        "fall_outcome",
        "max_fall_excursion_m",
        "walking_time_s",
        "fallbacks",
        "pose_error_max_m",
        "heading_error_max_deg",
        "walker_path_m",
        "sim_duration_s",
        "wall_time_s",
    )
    row = {k: s[k] for k in keys}
    row["trigger"] = trigger
    row.update(
        {
            "peak_hand_force_n": st.peak_hand_n,
            "hand_force_max_n": scenario.subject.hand_force_max_n,
            "peak_harness_force_n": st.peak_harness_h_n,
            "peak_walker_load_n": st.peak_load_n,
            "max_descent_m": st.max_descent_m,
            "fall_outcome_time_s": st.outcome_time_s if st.outcome_time_s >= 0 else None,
            "tags": dict(scenario.tags),
        }
    )
    return row
