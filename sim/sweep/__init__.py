"""Simulation sweeps over constraint weights, tunnel and trigger parameters (issue #7).

The package's files follow the stages of a sweep, each importing only the ones before it:
:mod:`~sim.sweep.columns` (names) → :mod:`~sim.sweep.spec` (read and validate the TOML) →
:mod:`~sim.sweep.plan` (parameter sets, seeds, trial ids) → :mod:`~sim.sweep.execute` (one trial;
serial, process, Dask and Ray executors) → :mod:`~sim.sweep.store` (trial files, manifest,
resume) → :mod:`~sim.sweep.report` / :mod:`~sim.sweep.figures` (tables, ranking, Pareto front,
PNGs) → :mod:`~sim.sweep.run` (the driver) → :mod:`~sim.sweep.cli` (``python -m sim.sweep``).

``python -m sim.sweep SPEC.toml`` runs every (parameter set x scenario x noise
seed) as one closed-loop trial of the real controller (:func:`sim.trials.run_trial`:
the config merge, controller, ``run_loop`` and ``summarize`` of
``python -m walker_qp.run``, without the bus), in parallel on local processes
(default), on a Dask distributed cluster (``--scheduler tcp://HOST:PORT``) or on
Ray (``--ray``, if installed).  Spec schema (all tables optional but one of
``[scenarios]``'s sources)::

    [sweep]
    name = "example"              # default: the spec file's stem
    output = "runs/sweeps/example"   # default runs/sweeps/<name>, relative to the current directory
    repetitions = 1               # noise seeds per (parameter set, scenario); rep 0 = the scenario's seed
    seed = 0                      # seeds random / Latin-hypercube sampling and the repetitions' seeds
    triggers = ["sgc", "safety_zone"]   # trigger.kind values compared (crossed with the parameters)
    config = "walker.toml"        # base WalkerConfig file (relative to the spec)
    deterministic = true          # no wall-clock QP deadline in the sweep (see below); false: the real-time one

    [scenarios]
    shipped = ["fall_S*"]         # stems of sim/scenarios files; "*" globs
    files = ["my/*.toml"]         # scenario files, relative to the spec
    generated = { n = 20, seed = 1, kinds = ["fall", "nofall"], directions = ["right", "left"] }
    duration_s = 8.0              # every trial's simulated duration
    fall_onset_s = 5.0            # move every fall's onset here
    after_onset_s = 3.0           # fall trials end this long after the onset

    [base]                        # WalkerConfig overrides for every trial
    control.rate_hz = 100

    [grid]                        # full factorial; keys are dotted WalkerConfig paths
    "qp.tunnel_weight" = [1.0, 10.0, 100.0]   # rho, dimensionless (the old qp.slack_weight_rho still runs)

    [sample]                      # random or Latin-hypercube points, crossed with the grid
    method = "lhs"                # "lhs" | "random"
    n = 16
    [sample.params]
    "tunnel.damping_ns_m" = { low = 300.0, high = 1500.0 }
    "qp.weight_xy" = { low = 0.1, high = 10.0, log = true }
    "limits.polygon_sides" = { choices = [8, 16, 32] }

    [report]
    objectives = ["critical_distance_m", "peak_support_force_n", "response_time_s"]

Output folder: ``trials/<trial_id>.json`` (one file per finished trial, written
atomically as it completes: an interrupted sweep resumes with the missing ones),
``trials.parquet`` / ``trials.csv`` (tidy: one row per trial), ``param_sets.parquet``
/ ``.csv`` (aggregated per parameter set), ``report.txt`` (ranking and Pareto
front), ``figures/*.png`` and ``sweep.json`` (the plan and the run history).

Determinism: a trial's id is the hash of its fully merged config, its scenario
and its noise seed; the seed depends on the scenario and repetition only (common
random numbers across parameter sets), so the same trial gives the same row on
any executor.  The safety filter's solve deadline is wall-clock dependent (a slow
solve on a loaded machine falls back), so with ``deterministic = true`` (default)
the sweep sets ``qp.solve_deadline_us`` to its maximum; the timing columns
(:data:`VOLATILE_COLUMNS`) are the only ones that differ between runs.
"""

from sim.sweep.cli import build_parser, main
from sim.sweep.columns import (
    ALIASES,
    DEFAULT_OBJECTIVES,
    IDENTITY_COLUMNS,
    KEY_PARAMS,
    OBJECTIVES,
    SCHEMA_VERSION,
    VOLATILE_COLUMNS,
    short_name,
)
from sim.sweep.execute import (
    DaskExecutor,
    Lost,
    ProcessExecutor,
    RayExecutor,
    SerialExecutor,
    execute_trial,
    failed_row,
    make_executor,
)
from sim.sweep.plan import ParamSet, SweepPlan, TrialTask, param_sets, plan_sweep, repetition_seed, sample_points
from sim.sweep.run import run_sweep
from sim.sweep.spec import (
    MAX_GENERATED,
    MAX_SAMPLES,
    MAX_TRIALS,
    SampleSpec,
    SweepSpec,
    SweepSpecError,
    adjust_scenario,
    config_field,
    load_spec,
    nest,
    spec_from_dict,
    walking_time_s,
)
from sim.sweep.store import SweepOutputError, SweepResult, read_trial_rows

__all__ = [
    "ALIASES",
    "DEFAULT_OBJECTIVES",
    "IDENTITY_COLUMNS",
    "KEY_PARAMS",
    "MAX_GENERATED",
    "MAX_SAMPLES",
    "MAX_TRIALS",
    "OBJECTIVES",
    "SCHEMA_VERSION",
    "VOLATILE_COLUMNS",
    "DaskExecutor",
    "Lost",
    "ParamSet",
    "ProcessExecutor",
    "RayExecutor",
    "SampleSpec",
    "SerialExecutor",
    "SweepOutputError",
    "SweepPlan",
    "SweepResult",
    "SweepSpec",
    "SweepSpecError",
    "TrialTask",
    "adjust_scenario",
    "build_parser",
    "config_field",
    "execute_trial",
    "failed_row",
    "load_spec",
    "main",
    "make_executor",
    "nest",
    "param_sets",
    "plan_sweep",
    "read_trial_rows",
    "repetition_seed",
    "run_sweep",
    "sample_points",
    "short_name",
    "spec_from_dict",
    "walking_time_s",
]
