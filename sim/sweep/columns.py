"""The sweep's names: row columns, key parameters, objectives and their labels (no logic, no imports).

Every stage reads its column names here, so the spec, the planner, the trial rows, the tables and
the figures agree on one list.
"""

from __future__ import annotations

#: Bump when the row layout or the trial identity changes (old trial files are then not reused).
#: 2: rows carry ``qp.tunnel_weight`` (issue 14).
SCHEMA_VERSION = 2

#: Parameters every row carries (their effective value), swept or not: the dimensionless tunnel weight
#: rho, the deprecated newton weight rho_N (0 = unset; when > 0 it replaces rho, converted exactly:
#: docs/qp-and-solvers.md), W, K, b, delta, EMA time constant, polygon size and trigger, and the
#: control rate.
KEY_PARAMS: tuple[str, ...] = (
    "trigger.kind",
    "qp.tunnel_weight",
    "qp.slack_weight_rho",
    "qp.weight_xy",
    "tunnel.stiffness_n_m",
    "tunnel.damping_ns_m",
    "trigger.sgc_delta_m2_s2",
    "trigger.sgc_step_time_s",
    "limits.polygon_sides",
    "control.rate_hz",
)

#: Short names for labels and figures.
ALIASES: dict[str, str] = {
    "qp.tunnel_weight": "ρ",
    "qp.slack_weight_rho": "ρ_N",
    "qp.weight_xy": "W",
    "tunnel.stiffness_n_m": "K",
    "tunnel.damping_ns_m": "b",
    "trigger.sgc_delta_m2_s2": "δ",
    "trigger.sgc_step_time_s": "τ_EMA",
    "limits.polygon_sides": "N_poly",
    "trigger.kind": "trigger",
}

#: Columns that depend on the machine, its load or the source tree, not on the trial (timing, where it ran,
#: rate-limited log counts, traceback text): the only columns allowed to differ between executors and runs.
VOLATILE_COLUMNS: tuple[str, ...] = (
    "qp_solve_us_p50",
    "qp_solve_us_p99",
    "step_us_p50",
    "step_us_p99",
    "deadline_misses",
    "jitter_us_p99",
    "trial_wall_s",
    "sim_s_per_wall_s",
    "worker",
    "log_warnings",
    "log_first_warning",
    "traceback",
)

#: Summary keys not copied into a row (per-run bookkeeping of ``walker_qp.run``).
DROP_SUMMARY = ("scenario", "log_path", "wall_time_s")

IDENTITY_COLUMNS: tuple[str, ...] = (
    "trial_id",
    "status",
    "error",
    "param_set_index",
    "param_set_id",
    "param_set",
    "scenario_index",
    "scenario",
    "subject",
    "scenario_kind",
    "fall_direction",
    "repetition",
    "seed",
    "walking_time_s",
)

#: Deprecated parameters a spec may still name -> the key to name instead.  Such a spec runs (each
#: trial's QP builder converts the value exactly and logs it); the spec parser says so once.
DEPRECATED_PARAMS: dict[str, str] = {"qp.slack_weight_rho": "qp.tunnel_weight"}

SAMPLE_METHODS = ("lhs", "random")
DEFAULT_OBJECTIVES = ("critical_distance_m", "peak_support_force_n", "response_time_s")


#: Objective name -> aggregated column (all minimised).
OBJECTIVES: dict[str, str] = {
    "critical_distance_m": "critical_distance_m_mean",
    "response_time_s": "response_time_s_mean",
    "peak_support_force_n": "peak_support_force_n_mean",
    "detection_latency_s": "detection_latency_s_mean",
    "max_slack": "max_slack_mean",
    "max_fall_excursion_m": "max_fall_excursion_m_mean",
    "false_triggers_per_min": "false_triggers_per_min",
    "critical_distance_m_max": "critical_distance_m_max",
    "response_time_s_max": "response_time_s_max",
    "peak_support_force_n_max": "peak_support_force_n_max",
    "detection_latency_s_max": "detection_latency_s_max",
}

#: Metric -> which fall trials its statistics run over ("detected" or "fall").
STAT_METRICS: dict[str, str] = {
    "detection_latency_s": "detected",
    "response_time_s": "detected",
    "critical_distance_m": "detected",
    "peak_support_force_n": "detected",
    "max_slack": "detected",
    "max_fall_excursion_m": "fall",
}

UNITS: dict[str, tuple[str, float]] = {  # display unit and scale
    "critical_distance_m": ("cm", 100.0),
    "response_time_s": ("s", 1.0),
    "peak_support_force_n": ("N", 1.0),
    "detection_latency_s": ("s", 1.0),
    "max_slack": ("N", 1.0),
    "max_fall_excursion_m": ("cm", 100.0),
    "false_triggers_per_min": ("1/min", 1.0),
}

LABELS: dict[str, str] = {
    "critical_distance_m": "critical distance",
    "response_time_s": "response time",
    "peak_support_force_n": "peak support force",
    "detection_latency_s": "detection latency",
    "max_slack": "max tunnel slack",
    "max_fall_excursion_m": "fall excursion",
    "false_triggers_per_min": "false triggers / min walking",
}


def fmt_value(v: object) -> str:
    """A parameter value for a label (``1`` / ``0.1`` / ``sgc``)."""
    return f"{v:g}" if isinstance(v, float) else str(v)


def short_name(key: str) -> str:
    """The short symbol of a dotted parameter name (``qp.tunnel_weight`` -> ``ρ``)."""
    return ALIASES.get(key, key.rsplit(".", 1)[-1])
