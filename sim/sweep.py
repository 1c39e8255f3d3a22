"""Simulation sweeps over constraint weights, tunnel and trigger parameters (issue #7).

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
    "qp.slack_weight_rho" = [0.1, 1.0, 10.0]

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

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import hashlib
import json
import logging
import math
import os
import socket
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.scenario import Scenario, load_scenario, shipped_scenarios
from sim.subjects import SCENARIO_KINDS, generate_scenarios
from sim.trials import run_trial, trial_config
from walker_qp.config import TriggerConfig, WalkerConfig, load_config, read_toml
from walker_qp.errors import ConfigError, WalkerError

logger = logging.getLogger("sim.sweep")

#: Bump when the row layout or the trial identity changes (old trial files are then not reused).
SCHEMA_VERSION = 1

#: Parameters every row carries (their effective value), swept or not: the issue's rho, W, K, b, delta,
#: EMA time constant, polygon size and trigger, and the control rate.
KEY_PARAMS: tuple[str, ...] = (
    "trigger.kind",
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
    "qp.slack_weight_rho": "ρ",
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
    "qp_solve_us_p50", "qp_solve_us_p99", "step_us_p50", "step_us_p99", "deadline_misses", "jitter_us_p99",
    "trial_wall_s", "sim_s_per_wall_s", "worker", "log_warnings", "log_first_warning", "traceback",
)

#: Summary keys not copied into a row (per-run bookkeeping of ``walker_qp.run``).
_DROP_SUMMARY = ("scenario", "log_path", "wall_time_s")

IDENTITY_COLUMNS: tuple[str, ...] = (
    "trial_id", "status", "error", "param_set_index", "param_set_id", "param_set", "scenario_index", "scenario",
    "subject", "scenario_kind", "fall_direction", "repetition", "seed", "walking_time_s",
)

SAMPLE_METHODS = ("lhs", "random")
DEFAULT_OBJECTIVES = ("critical_distance_m", "peak_support_force_n", "response_time_s")


class SweepSpecError(ConfigError):
    """A sweep spec is malformed: unknown key, bad value, or a parameter set the config rejects."""


# --------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class SampleSpec:
    """Random or Latin-hypercube sampling of continuous/discrete parameters."""

    method: str
    n: int
    params: dict[str, dict[str, Any]]


@dataclass
class SweepSpec:
    """A parsed, validated sweep spec (see the module docstring for the TOML)."""

    name: str
    output: Path
    scenarios: list[Scenario]
    grid: dict[str, list[Any]] = field(default_factory=dict)
    sample: SampleSpec | None = None
    triggers: list[str] | None = None
    repetitions: int = 1
    seed: int = 0
    base_overrides: dict[str, Any] = field(default_factory=dict)
    base_config: WalkerConfig | None = None
    deterministic: bool = True
    objectives: tuple[str, ...] = DEFAULT_OBJECTIVES
    description: str = ""
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def swept(self) -> list[str]:
        """Dotted names of the swept parameters, in spec order (trigger last)."""
        names = list(self.grid) + ([] if self.sample is None else [k for k in self.sample.params if k not in self.grid])
        if self.triggers is not None and "trigger.kind" not in names:
            names.append("trigger.kind")
        return names


def _check_keys(where: str, data: Any, known: Iterable[str]) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise SweepSpecError(f"{where}: expected a table, got {data!r}")
    known = set(known)
    unknown = sorted(set(data) - known)
    if unknown:
        raise SweepSpecError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return data


def _flatten(d: dict[str, Any], prefix: str = "", leaf: Callable[[Any], bool] = lambda v: not isinstance(v, dict)
             ) -> dict[str, Any]:
    """``{"qp": {"w": 1}}`` and ``{"qp.w": 1}`` both -> ``{"qp.w": 1}`` (stops at ``leaf`` values)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if leaf(v):
            out[key] = v
        else:
            out.update(_flatten(v, key, leaf))
    return out


def nest(flat: dict[str, Any]) -> dict[str, Any]:
    """``{"qp.w": 1}`` -> ``{"qp": {"w": 1}}`` (the shape ``config.merge`` takes)."""
    out: dict[str, Any] = {}
    for key, v in flat.items():
        parts = key.split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return out


def _deep_merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def config_field(path: str) -> dataclasses.Field:
    """The :class:`WalkerConfig` field at a dotted path (``"qp.slack_weight_rho"``)."""
    obj: Any = WalkerConfig()
    parts = path.split(".")
    for i, p in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(obj)}
        if p not in fields:
            where = ".".join(parts[:i]) or "top level"
            raise SweepSpecError(f"parameter {path!r}: no {p!r} at {where}; known: {', '.join(sorted(fields))}")
        f = fields[p]
        value = getattr(obj, p)
        if i == len(parts) - 1:
            if dataclasses.is_dataclass(value):
                raise SweepSpecError(f"parameter {path!r} is a table, name one of its keys")
            return f
        if not dataclasses.is_dataclass(value):
            raise SweepSpecError(f"parameter {path!r}: {'.'.join(parts[: i + 1])} is not a table")
        obj = value
    raise SweepSpecError(f"parameter {path!r}: empty name")


def _is_int_field(f: dataclasses.Field) -> bool:
    return isinstance(f.default, int) and not isinstance(f.default, bool)


def _resolve_scenario_sources(data: dict[str, Any], base_dir: Path) -> list[Scenario]:
    _check_keys("[scenarios]", data, ("shipped", "files", "generated", "duration_s", "fall_onset_s", "after_onset_s"))
    scenarios: list[Scenario] = []
    shipped = data.get("shipped", [])
    if isinstance(shipped, str):
        shipped = [shipped]
    if not isinstance(shipped, list):
        raise SweepSpecError("[scenarios].shipped: expected a list of scenario names (\"*\" globs)")
    stems = {p.stem: p for p in shipped_scenarios()}
    for pat in shipped:
        hits = sorted(s for s in stems if fnmatch.fnmatchcase(s, str(pat)))
        if not hits:
            raise SweepSpecError(f"[scenarios].shipped: no shipped scenario matches {pat!r}; have: {', '.join(sorted(stems))}")
        scenarios += [load_scenario(stems[h]) for h in hits]
    files = data.get("files", [])
    if isinstance(files, str):
        files = [files]
    if not isinstance(files, list):
        raise SweepSpecError("[scenarios].files: expected a list of paths")
    for pat in files:
        p = Path(str(pat))
        p = p if p.is_absolute() else base_dir / p
        matches = sorted(p.parent.glob(p.name)) if any(c in p.name for c in "*?[") else [p]
        if not matches:
            raise SweepSpecError(f"[scenarios].files: nothing matches {pat!r} (relative to {base_dir})")
        scenarios += [load_scenario(m) for m in matches]
    gen = data.get("generated")
    if gen is not None:
        _check_keys("[scenarios.generated]", gen, ("n", "seed", "kinds", "directions"))
        n, gseed = gen.get("n"), gen.get("seed", 0)
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise SweepSpecError(f"[scenarios.generated].n: expected an integer >= 1, got {n!r}")
        if isinstance(gseed, bool) or not isinstance(gseed, int):
            raise SweepSpecError(f"[scenarios.generated].seed: expected an integer, got {gseed!r}")
        try:
            scenarios += generate_scenarios(n, gseed, tuple(gen.get("kinds", SCENARIO_KINDS)),
                                            tuple(gen.get("directions", ("right", "left"))))
        except ValueError as e:
            raise SweepSpecError(f"[scenarios.generated]: {e}") from e
    if not scenarios:
        raise SweepSpecError("[scenarios]: no scenario named (shipped, files or generated)")
    return [adjust_scenario(s, data.get("duration_s"), data.get("fall_onset_s"), data.get("after_onset_s"))
            for s in scenarios]


def adjust_scenario(sc: Scenario, duration_s: float | None = None, fall_onset_s: float | None = None,
                    after_onset_s: float | None = None) -> Scenario:
    """Shorter or shifted trials for quick sweeps (``Scenario`` is frozen: returns a copy)."""
    for name, v in (("duration_s", duration_s), ("fall_onset_s", fall_onset_s), ("after_onset_s", after_onset_s)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise SweepSpecError(f"[scenarios].{name}: expected a positive number, got {v!r}")
    if duration_s is not None:
        sc = dataclasses.replace(sc, duration_s=float(duration_s))
    if sc.fall is not None:
        if fall_onset_s is not None:
            sc = dataclasses.replace(sc, fall=dataclasses.replace(sc.fall, onset_s=float(fall_onset_s)))
        if after_onset_s is not None:
            sc = dataclasses.replace(sc, duration_s=round(sc.fall.onset_s + float(after_onset_s), 9))
        if sc.fall.onset_s >= sc.total_duration_s:
            raise SweepSpecError(f"scenario {sc.name}: the fall onset {sc.fall.onset_s} s is not before the end of "
                                 f"the trial ({sc.total_duration_s} s); fix duration_s / after_onset_s")
    return sc


def walking_time_s(sc: Scenario) -> float:
    """Time the patient walks before any fall [s] (the exposure of the false-trigger rate)."""
    end = sc.total_duration_s if sc.fall is None else min(sc.total_duration_s, sc.fall.onset_s)
    t = walk = 0.0
    for seg in sc.segments:
        if seg.speed_mps or seg.lateral_speed_mps or seg.yaw_rate_rad_s:
            walk += max(0.0, min(t + seg.duration_s, end) - t)
        t += seg.duration_s
    return walk


def _parse_sample(data: dict[str, Any]) -> SampleSpec:
    _check_keys("[sample]", data, ("method", "n", "params"))
    method = data.get("method", "lhs")
    if method not in SAMPLE_METHODS:
        raise SweepSpecError(f"[sample].method: {method!r} is not one of {', '.join(SAMPLE_METHODS)}")
    n = data.get("n")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise SweepSpecError(f"[sample].n: expected an integer >= 1, got {n!r}")
    raw = data.get("params", {})
    if not isinstance(raw, dict) or not raw:
        raise SweepSpecError("[sample.params]: name at least one parameter")
    params = _flatten(raw, leaf=lambda v: not isinstance(v, dict) or bool({"low", "high", "choices"} & set(v)))
    for key, dist in params.items():
        config_field(key)
        if not isinstance(dist, dict):
            raise SweepSpecError(f"[sample.params] {key}: expected {{low, high[, log]}} or {{choices}}, got {dist!r}")
        if "choices" in dist:
            _check_keys(f"[sample.params] {key}", dist, ("choices",))
            if not isinstance(dist["choices"], list) or not dist["choices"]:
                raise SweepSpecError(f"[sample.params] {key}.choices: expected a non-empty list")
        else:
            _check_keys(f"[sample.params] {key}", dist, ("low", "high", "log"))
            lo, hi = dist.get("low"), dist.get("high")
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (lo, hi)) or not lo < hi:
                raise SweepSpecError(f"[sample.params] {key}: need numbers low < high, got {lo!r}, {hi!r}")
            if dist.get("log") and lo <= 0:
                raise SweepSpecError(f"[sample.params] {key}: log sampling needs low > 0")
    return SampleSpec(method, n, params)


def spec_from_dict(data: dict[str, Any], base_dir: Path | str = ".", name: str = "sweep") -> SweepSpec:
    """Validate a parsed spec (errors name the table and key)."""
    base_dir = Path(base_dir)
    _check_keys("spec", data, ("sweep", "scenarios", "base", "grid", "sample", "report"))
    sw = _check_keys("[sweep]", data.get("sweep", {}),
                     ("name", "output", "repetitions", "seed", "triggers", "config", "deterministic", "description"))
    name = str(sw.get("name", name))
    reps, seed = sw.get("repetitions", 1), sw.get("seed", 0)
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise SweepSpecError(f"[sweep].repetitions: expected an integer >= 1, got {reps!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise SweepSpecError(f"[sweep].seed: expected an integer, got {seed!r}")
    triggers = sw.get("triggers")
    if triggers is not None:
        if isinstance(triggers, str):
            triggers = [triggers]
        choices = dataclasses.fields(TriggerConfig)[0].metadata["choices"]
        if not isinstance(triggers, list) or not triggers or any(t not in choices for t in triggers):
            raise SweepSpecError(f"[sweep].triggers: expected a list of {', '.join(choices)}; got {triggers!r}")
    deterministic = sw.get("deterministic", True)
    if not isinstance(deterministic, bool):
        raise SweepSpecError("[sweep].deterministic: expected true/false")
    base_config = None
    if "config" in sw:
        cp = Path(str(sw["config"]))
        base_config = load_config(cp if cp.is_absolute() else base_dir / cp)
    output = Path(str(sw.get("output", Path("runs") / "sweeps" / name)))
    if "scenarios" not in data:
        raise SweepSpecError("spec: a [scenarios] table is required (shipped, files or generated)")
    scenarios = _resolve_scenario_sources(data["scenarios"], base_dir)
    base = data.get("base", {})
    if not isinstance(base, dict):
        raise SweepSpecError("[base]: expected a table of WalkerConfig overrides")
    grid_raw = data.get("grid", {})
    if not isinstance(grid_raw, dict):
        raise SweepSpecError("[grid]: expected a table of parameter = [values]")
    grid = _flatten(grid_raw)
    for key, values in grid.items():
        config_field(key)
        if not isinstance(values, list) or not values:
            raise SweepSpecError(f"[grid] {key}: expected a non-empty list of values, got {values!r}")
        if len({json.dumps(v) for v in values}) != len(values):
            raise SweepSpecError(f"[grid] {key}: repeated values in {values!r}")
    sample = _parse_sample(data["sample"]) if "sample" in data else None
    if triggers is not None and ("trigger.kind" in grid or (sample and "trigger.kind" in sample.params)):
        raise SweepSpecError("[sweep].triggers and a swept trigger.kind: name the triggers once")
    if sample is not None and set(sample.params) & set(grid):
        raise SweepSpecError(f"parameters both gridded and sampled: {', '.join(sorted(set(sample.params) & set(grid)))}")
    rep = _check_keys("[report]", data.get("report", {}), ("objectives",))
    objectives = tuple(rep.get("objectives", DEFAULT_OBJECTIVES))
    from sim.sweep_report import OBJECTIVES

    bad = [o for o in objectives if o not in OBJECTIVES]
    if bad or not objectives:
        raise SweepSpecError(f"[report].objectives: {bad or objectives} not among {', '.join(OBJECTIVES)}")
    return SweepSpec(name=name, output=output, scenarios=scenarios, grid=grid, sample=sample, triggers=triggers,
                     repetitions=reps, seed=seed, base_overrides=base, base_config=base_config,
                     deterministic=deterministic, objectives=objectives, description=str(sw.get("description", "")),
                     raw=data)


def load_spec(path: str | Path) -> SweepSpec:
    """Load a sweep spec TOML file (errors name the file and the key)."""
    p = Path(path)
    data = read_toml(p, SweepSpecError, "sweep spec")
    try:
        return spec_from_dict(data, p.parent, p.stem)
    except WalkerError as e:
        raise SweepSpecError(f"{p}: {e}") from e


# --------------------------------------------------------------------------- plan


def _sig(v: Any) -> Any:
    """Round sampled floats to 6 significant digits (readable labels, stable ids)."""
    return float(f"{v:.6g}") if isinstance(v, float) else v


def sample_points(sample: SampleSpec, seed: int) -> list[dict[str, Any]]:
    """``sample.n`` points: Latin hypercube (one per stratum and dimension) or uniform random."""
    keys = list(sample.params)
    rng = np.random.default_rng([seed, 0x5A3])
    if sample.method == "lhs":
        from scipy.stats import qmc

        u = qmc.LatinHypercube(d=len(keys), rng=rng).random(sample.n)
    else:
        u = rng.random((sample.n, len(keys)))
    points = []
    for row in u:
        pt: dict[str, Any] = {}
        for key, x in zip(keys, row, strict=True):
            dist = sample.params[key]
            if "choices" in dist:
                pt[key] = dist["choices"][min(int(x * len(dist["choices"])), len(dist["choices"]) - 1)]
                continue
            lo, hi = float(dist["low"]), float(dist["high"])
            v = math.exp(math.log(lo) + x * (math.log(hi) - math.log(lo))) if dist.get("log") else lo + x * (hi - lo)
            pt[key] = round(v) if _is_int_field(config_field(key)) else _sig(v)
        points.append(pt)
    return points


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def short_name(key: str) -> str:
    return ALIASES.get(key, key.rsplit(".", 1)[-1])


def _hash(obj: Any, n: int = 16) -> str:
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()[:n]


@dataclass(frozen=True)
class ParamSet:
    """One point of the parameter space (swept parameters only, flat dotted keys)."""

    index: int
    id: str
    params: dict[str, Any]

    @property
    def label(self) -> str:
        return ", ".join(f"{short_name(k)}={_fmt(v)}" for k, v in self.params.items()) or "base"


def param_sets(spec: SweepSpec) -> list[ParamSet]:
    """Grid (full factorial, spec order) x sampled points x triggers."""
    combos: list[dict[str, Any]] = [{}]
    for key, values in spec.grid.items():
        combos = [{**c, key: v} for c in combos for v in values]
    if spec.sample is not None:
        pts = sample_points(spec.sample, spec.seed)
        combos = [{**c, **p} for c in combos for p in pts]
    if spec.triggers is not None:
        combos = [{**c, "trigger.kind": t} for c in combos for t in spec.triggers]
    out, seen = [], set()
    for c in combos:
        pid = _hash(c, 12)
        if pid in seen:  # duplicate sampled points (choices-only sampling)
            continue
        seen.add(pid)
        out.append(ParamSet(len(out), pid, c))
    return out


def repetition_seed(sc: Scenario, repetition: int, sweep_seed: int) -> int:
    """Noise seed of one repetition: the scenario's own seed first, then derived ones.

    Depends on the scenario and repetition only, not on the parameters, so every
    parameter set sees the same noise (paired comparisons).
    """
    if repetition == 0:
        return sc.seed
    h = hashlib.sha256(f"{sweep_seed}:{sc.name}:{sc.seed}:{repetition}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


@dataclass(frozen=True)
class TrialTask:
    """Everything a worker needs for one trial (picklable; no paths, no open files)."""

    trial_id: str
    param_set: ParamSet
    scenario: Scenario
    scenario_index: int
    repetition: int
    seed: int
    overrides: dict[str, Any]
    base: WalkerConfig | None
    effective: dict[str, Any]
    walking_time_s: float


@dataclass
class SweepPlan:
    spec: SweepSpec
    param_sets: list[ParamSet]
    tasks: list[TrialTask]


def _effective(cfg: WalkerConfig, keys: Iterable[str]) -> dict[str, Any]:
    out = {}
    for key in keys:
        v: Any = cfg
        for p in key.split("."):
            v = getattr(v, p)
        out[key] = v
    return out


def plan_sweep(spec: SweepSpec) -> SweepPlan:
    """Every trial of the sweep, each parameter set validated against the config first.

    Raises
    ------
    SweepSpecError
        On the first (parameter set, scenario) the config rejects, naming both.
    """
    sets = param_sets(spec)
    # deterministic: no wall-clock solve deadline (sim.trials.trial_config lifts it too); otherwise the
    # real-time deadline of the base config, as on the walker (results then depend on machine load)
    deadline = 1e6 if spec.deterministic else (spec.base_config or WalkerConfig()).qp.solve_deadline_us
    base_over = _deep_merge({"qp": {"solve_deadline_us": deadline}}, dict(spec.base_overrides))
    keys = list(dict.fromkeys([*KEY_PARAMS, *spec.swept]))
    tasks = []
    for ps in sets:
        overrides = _deep_merge(base_over, nest(ps.params))
        for si, sc in enumerate(spec.scenarios):
            try:
                cfg = trial_config(sc, overrides, spec.base_config)
            except ConfigError as e:
                raise SweepSpecError(f"parameter set {ps.label!r} on scenario {sc.name}: {e}") from e
            cfg_dict = dataclasses.asdict(cfg)
            sc_dict = dataclasses.asdict(sc)
            eff = _effective(cfg, keys)
            walk = walking_time_s(sc)
            for r in range(spec.repetitions):
                seed = repetition_seed(sc, r, spec.seed)
                tid = _hash({"v": SCHEMA_VERSION, "config": cfg_dict, "scenario": sc_dict, "seed": seed})
                tasks.append(TrialTask(tid, ps, sc, si, r, seed, overrides, spec.base_config, eff, walk))
    return SweepPlan(spec, sets, tasks)


# --------------------------------------------------------------------------- one trial (runs on the worker)


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _base_row(task: TrialTask) -> dict[str, Any]:
    sc = task.scenario
    row: dict[str, Any] = {
        "trial_id": task.trial_id,
        "status": "ok",
        "error": None,
        "param_set_index": task.param_set.index,
        "param_set_id": task.param_set.id,
        "param_set": task.param_set.label,
        "scenario_index": task.scenario_index,
        "scenario": sc.name,
        "subject": sc.subject.name,
        "scenario_kind": "fall" if sc.fall is not None else "nofall",
        "fall_direction": None if sc.fall is None else sc.fall.direction,
        "repetition": task.repetition,
        "seed": task.seed,
        "walking_time_s": task.walking_time_s,
    }
    row.update(task.param_set.params)
    row.update({k: v for k, v in task.effective.items() if k not in row})
    return row


class Lost(str):
    """An executor-level failure (worker process died, cluster lost the task, interrupt):
    not the trial's fault, so the trial is recorded with status ``lost`` and re-run on resume."""


def failed_row(task: TrialTask, error: BaseException | str, tb: str = "", status: str = "failed") -> dict[str, Any]:
    """The row of a trial that raised (``failed``) or whose worker was lost (``lost``)."""
    row = _base_row(task)
    row["status"] = status
    row["error"] = error if isinstance(error, str) else "".join(traceback.format_exception_only(error)).strip()
    row["traceback"] = tb[-4000:] if tb else None
    return row


def execute_trial(task: TrialTask) -> dict[str, Any]:
    """Run one trial and return its row; never raises for a trial that fails (status ``failed``)."""
    t0 = time.perf_counter()
    collect = _Collect()
    hooked = [logging.getLogger(n) for n in ("walker_qp", "sim", "solvers", "hw")]
    saved = [(lg, lg.propagate) for lg in hooked]
    for lg in hooked:
        lg.addHandler(collect)
        lg.propagate = False
    try:
        res = run_trial(task.scenario, task.overrides, seed=task.seed, base=task.base, keep_records=False)
    except Exception as e:
        row = failed_row(task, e, traceback.format_exc())
        row["trial_wall_s"] = time.perf_counter() - t0
        row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
        return row
    finally:
        for lg, prop in saved:
            lg.removeHandler(collect)
            lg.propagate = prop
    wall = time.perf_counter() - t0
    row = _base_row(task)
    for k, v in res.summary.items():
        if k in _DROP_SUMMARY:
            continue
        row[k] = json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v
    row["seed"] = task.seed
    s = res.summary
    row["detected"] = s.get("fall_onset_s") is not None and s.get("triggered_at_s") is not None
    row["slip_margin_n"] = s["slip_force_limit_n"] - s["peak_support_force_n"]
    row["wheel_speed_margin_mps"] = s["wheel_speed_limit_mps"] - s["max_wheel_speed_mps"]
    row["trial_wall_s"] = wall
    row["sim_s_per_wall_s"] = s["sim_duration_s"] / wall if wall > 0 else None
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    row["log_warnings"] = len(collect.messages)
    row["log_first_warning"] = collect.messages[0] if collect.messages else None
    return row


# --------------------------------------------------------------------------- executors


_LOST_MSG = "worker process died (this trial or one running beside it); re-run on resume"


def _ignore_sigint() -> None:
    """Workers leave Ctrl-C to the driver (which records nothing for the trials in flight)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


class SerialExecutor:
    """In this process, one trial after another (debugging, tests, profiling)."""

    name = "serial"
    workers = 1

    def imap(self, fn: Callable[[TrialTask], dict], tasks: Sequence[TrialTask]) -> Iterator[tuple[TrialTask, Any]]:
        for t in tasks:
            try:
                yield t, fn(t)
            except Exception as e:
                yield t, e

    def close(self, cancel: bool = False) -> None:
        pass


class ProcessExecutor:
    """Local worker processes (``concurrent.futures``, spawn start: no inherited threads or state).

    At most ``4 x workers`` trials are in flight; a worker that dies (segfault,
    OOM kill) fails the trials that were running and the pool is rebuilt.
    """

    name = "process"
    max_rebuilds = 3

    def __init__(self, workers: int | None = None) -> None:
        self.workers = max(1, workers or os.cpu_count() or 1)
        self._pool = self._new_pool()

    def _new_pool(self) -> Any:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_ignore_sigint)

    def imap(self, fn: Callable[[TrialTask], dict], tasks: Sequence[TrialTask]) -> Iterator[tuple[TrialTask, Any]]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        queue = list(tasks)[::-1]
        pending: dict[Any, TrialTask] = {}
        rebuilds = 0
        window = 4 * self.workers
        while queue or pending:
            while queue and len(pending) < window:
                t = queue.pop()
                pending[self._pool.submit(fn, t)] = t
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            broken = False
            for f in done:
                t = pending.pop(f)
                try:
                    yield t, f.result()
                except BrokenProcessPool:
                    broken = True
                    yield t, Lost(_LOST_MSG)
                except Exception as e:
                    yield t, Lost(f"executor: {type(e).__name__}: {e}")
            if broken:
                for t in list(pending.values()):
                    yield t, Lost(_LOST_MSG)
                pending.clear()
                rebuilds += 1
                self._pool.shutdown(wait=False, cancel_futures=True)
                if rebuilds > self.max_rebuilds:
                    for t in reversed(queue):
                        yield t, Lost("not run: the worker pool broke repeatedly")
                    queue.clear()
                else:
                    self._pool = self._new_pool()

    def close(self, cancel: bool = False) -> None:
        if cancel:  # interrupted: do not wait for the running trials
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.terminate()
        self._pool.shutdown(wait=not cancel, cancel_futures=cancel)


class DaskExecutor:
    """An existing Dask distributed cluster (``Client(address)`` or a given ``Client``).

    Workers need this package installed (same version); run them with one thread
    per process (``dask worker --nthreads 1 --nworkers N``): a trial holds the GIL.
    """

    name = "dask"

    def __init__(self, client_or_address: Any) -> None:
        from distributed import Client

        if isinstance(client_or_address, Client):
            self.client, self._own = client_or_address, False
        else:
            try:
                self.client, self._own = Client(client_or_address, timeout="30s"), True
            except (OSError, TimeoutError, ValueError) as e:
                raise WalkerError(f"cannot reach the Dask scheduler at {client_or_address}: {e}") from e
        self.address = self.client.scheduler.address
        self._futures: list[Any] = []

    @property
    def workers(self) -> int:
        return max(1, sum(self.client.nthreads().values()))

    def imap(self, fn: Callable[[TrialTask], dict], tasks: Sequence[TrialTask]) -> Iterator[tuple[TrialTask, Any]]:
        from distributed import as_completed

        futs = {}
        for t in tasks:
            f = self.client.submit(fn, t, key=f"walker-trial-{t.trial_id}", pure=False, retries=0)
            futs[f.key] = (f, t)
        self._futures = [f for f, _ in futs.values()]
        for f in as_completed(self._futures):
            _, t = futs[f.key]
            try:
                yield t, f.result()
            except Exception as e:
                yield t, Lost(f"dask: {type(e).__name__}: {e}")
            f.release()

    def close(self, cancel: bool = False) -> None:
        if cancel and self._futures:
            self.client.cancel(self._futures)
        if self._own:
            self.client.close()


class RayExecutor:
    """A Ray cluster (``ray.init(address)``); only if ``ray`` is installed (not a dependency)."""

    name = "ray"

    def __init__(self, address: str | None = None) -> None:
        try:
            import ray
        except ImportError as e:
            raise WalkerError("--ray needs the 'ray' package (pip install ray); it is not a dependency") from e
        self._ray = ray
        ray.init(address=address or None, ignore_reinit_error=True, log_to_driver=False)
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._refs: list[Any] = []

    def imap(self, fn: Callable[[TrialTask], dict], tasks: Sequence[TrialTask]) -> Iterator[tuple[TrialTask, Any]]:
        ray = self._ray
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        refs = {remote.remote(t): t for t in tasks}
        self._refs = list(refs)
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                t = refs.pop(ref)
                try:
                    yield t, ray.get(ref)
                except Exception as e:
                    yield t, Lost(f"ray: {type(e).__name__}: {e}")

    def close(self, cancel: bool = False) -> None:
        if cancel:
            for ref in self._refs:
                self._ray.cancel(ref, force=True)


def make_executor(kind: str = "process", workers: int | None = None, scheduler: Any = None,
                  ray_address: str | None = None) -> Any:
    """``process`` (default), ``serial``, ``dask`` (needs ``scheduler``) or ``ray``."""
    if kind == "serial":
        return SerialExecutor()
    if kind == "process":
        return ProcessExecutor(workers)
    if kind == "dask":
        if scheduler is None:
            raise WalkerError("the dask executor needs --scheduler tcp://HOST:PORT (or a Client)")
        return DaskExecutor(scheduler)
    if kind == "ray":
        return RayExecutor(ray_address)
    raise WalkerError(f"unknown executor {kind!r}: process, serial, dask or ray")


# --------------------------------------------------------------------------- storage and driver


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, sort_keys=False, default=_json_default, allow_nan=True), encoding="utf-8")
    os.replace(tmp, path)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def read_trial_rows(trials_dir: Path, ids: Iterable[str] | None = None) -> dict[str, dict[str, Any]]:
    """Finished trials on disk (a corrupt file counts as not finished)."""
    out: dict[str, dict[str, Any]] = {}
    paths = (trials_dir / f"{i}.json" for i in ids) if ids is not None else trials_dir.glob("*.json")
    for p in paths:
        try:
            row = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            continue
        except (OSError, ValueError):
            logger.warning("ignoring unreadable trial file %s (it will be re-run)", p)
            continue
        if isinstance(row, dict) and row.get("trial_id") == p.stem:
            out[p.stem] = row
    return out


@dataclass
class SweepResult:
    """What a sweep produced (the tables are also on disk under ``output``)."""

    output: Path
    n_trials: int
    n_run: int
    n_failed: int
    wall_s: float
    trials: Any  # pandas.DataFrame
    param_sets: Any  # pandas.DataFrame
    report: str
    figures: list[Path]
    executor: str
    workers: int
    interrupted: bool = False


def _manifest(plan: SweepPlan, output: Path, run_info: dict[str, Any] | None) -> None:
    path = output / "sweep.json"
    runs: list[dict[str, Any]] = []
    if path.exists():
        try:
            runs = json.loads(path.read_text(encoding="utf-8")).get("runs", [])
        except (OSError, ValueError):
            runs = []
    if run_info is not None:
        runs.append(run_info)
    spec = plan.spec
    _write_json_atomic(path, {
        "schema_version": SCHEMA_VERSION,
        "name": spec.name,
        "description": spec.description,
        "spec": spec.raw,
        "swept": spec.swept,
        "objectives": list(spec.objectives),
        "repetitions": spec.repetitions,
        "scenarios": [s.name for s in spec.scenarios],
        "param_sets": [{"index": p.index, "id": p.id, "label": p.label, "params": p.params} for p in plan.param_sets],
        "n_trials": len(plan.tasks),
        "runs": runs,
    })


def run_sweep(spec: SweepSpec | str | Path, output: str | Path | None = None, executor: Any = None,
              workers: int | None = None, retry_failed: bool = False, max_trials: int | None = None,
              progress: bool = True, figures: bool = True) -> SweepResult:
    """Plan, run what is not on disk yet, and consolidate tables, report and figures.

    Parameters
    ----------
    spec
        A :class:`SweepSpec` or the path of a spec TOML file.
    output
        Output folder (default: the spec's).
    executor
        An executor (:func:`make_executor`), ``"serial"``/``"process"``, or None for a process pool.
    workers
        Process-pool size (default: all cores).
    retry_failed
        Re-run trials recorded as failed.
    max_trials
        Run at most this many of the missing trials now (the rest on the next call).
    """
    from sim.sweep_report import consolidate

    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    out = Path(output) if output is not None else spec.output
    plan = plan_sweep(spec)
    trials_dir = out / "trials"
    trials_dir.mkdir(parents=True, exist_ok=True)
    _manifest(plan, out, None)
    done = read_trial_rows(trials_dir, [t.trial_id for t in plan.tasks])
    rerun = {"lost", "failed"} if retry_failed else {"lost"}
    todo = [t for t in plan.tasks if t.trial_id not in done or done[t.trial_id].get("status") in rerun]
    # one trial id may appear twice (identical scenarios): run it once
    todo = list({t.trial_id: t for t in todo}.values())
    if max_trials is not None:
        todo = todo[:max(0, max_trials)]
    n_planned = len({t.trial_id for t in plan.tasks})
    t0 = time.perf_counter()
    n_failed_now = 0
    interrupted = False
    ex_name, ex_workers = "none", 0
    sim_s = 0.0
    if todo:
        own = not hasattr(executor, "imap")
        ex = make_executor(executor or "process", workers) if own else executor
        ex_name, ex_workers = ex.name, ex.workers
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_planned, initial=n_planned - len(todo), unit="trial", desc=spec.name,
                       file=sys.stderr, dynamic_ncols=True, smoothing=0.1)
        try:
            for task, res in ex.imap(execute_trial, todo):
                if isinstance(res, dict):
                    row = res
                else:
                    row = failed_row(task, res, status="lost" if isinstance(res, Lost) else "failed")
                _write_json_atomic(trials_dir / f"{task.trial_id}.json", row)
                if row["status"] != "ok":
                    n_failed_now += 1
                    logger.warning("trial %s (%s, %s, rep %d) failed: %s", task.trial_id, task.param_set.label,
                                   task.scenario.name, task.repetition, row["error"])
                else:
                    sim_s += float(row.get("sim_duration_s") or 0.0)
                if bar is not None:
                    bar.update(1)
                    wall = time.perf_counter() - t0
                    bar.set_postfix(failed=n_failed_now, sim_s_per_s=f"{sim_s / wall:.1f}" if wall > 0 else "-",
                                    refresh=False)
        except KeyboardInterrupt:
            interrupted = True
            ex.close(cancel=True)
        else:
            if own:
                ex.close()
        finally:
            if bar is not None:
                bar.close()
    wall = time.perf_counter() - t0
    n_run = len(read_trial_rows(trials_dir, [t.trial_id for t in todo])) if todo else 0
    _manifest(plan, out, {"started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(time.time() - wall)),
                          "executor": ex_name, "workers": ex_workers, "trials_run": n_run, "failed": n_failed_now,
                          "wall_s": round(wall, 3), "sim_s": round(sim_s, 3), "interrupted": interrupted})
    if interrupted:
        raise KeyboardInterrupt(f"sweep interrupted: {n_run} of {len(todo)} trials of this run are on disk "
                                f"under {trials_dir}; run the same command again to resume")
    trials, sets, report, figs = consolidate(plan, out, figures=figures)
    n_failed = int((trials["status"] != "ok").sum()) if len(trials) else 0
    return SweepResult(out, n_planned, n_run, n_failed, wall, trials, sets, report, figs, ex_name, ex_workers)


# --------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim.sweep", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Spec schema: see docs/sweeps.md (or the sim.sweep module docstring).")
    p.add_argument("spec", type=Path, help="sweep spec TOML file")
    p.add_argument("-o", "--output", type=Path, help="output folder (default: the spec's [sweep].output)")
    ex = p.add_mutually_exclusive_group()
    ex.add_argument("-w", "--workers", type=int, help="local worker processes (default: all cores)")
    ex.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask distributed scheduler")
    ex.add_argument("--ray", nargs="?", const="auto", metavar="ADDRESS", help="run on Ray (needs ray installed)")
    ex.add_argument("--serial", action="store_true", help="run in this process, one trial at a time")
    p.add_argument("--retry-failed", action="store_true", help="re-run trials recorded as failed")
    p.add_argument("--max-trials", type=int, help="run at most N missing trials now, resume the rest later")
    p.add_argument("--dry-run", action="store_true", help="validate the spec and print the plan")
    p.add_argument("--no-figures", action="store_true", help="tables and report only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        spec = load_spec(args.spec)
        if args.dry_run:
            plan = plan_sweep(spec)
            out = args.output or spec.output
            done = read_trial_rows(out / "trials", [t.trial_id for t in plan.tasks])
            print(f"{spec.name}: {len(plan.param_sets)} parameter sets x {len(spec.scenarios)} scenarios x "
                  f"{spec.repetitions} repetitions = {len(plan.tasks)} trials; {len(done)} on disk under {out}")
            for ps in plan.param_sets:
                print(f"  [{ps.index}] {ps.id}  {ps.label}")
            return 0
        if args.serial:
            executor: Any = "serial"
        elif args.scheduler:
            executor = make_executor("dask", scheduler=args.scheduler)
        elif args.ray:
            executor = make_executor("ray", ray_address=None if args.ray == "auto" else args.ray)
        else:
            executor = "process"
        res = run_sweep(spec, args.output, executor, args.workers, args.retry_failed, args.max_trials,
                        progress=not args.no_progress, figures=not args.no_figures)
        if hasattr(executor, "close"):
            executor.close()
    except WalkerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        print(f"\n{e or 'interrupted'}", file=sys.stderr)
        return 130
    print(res.report)
    print(f"{res.n_run} trials run now ({res.executor}, {res.workers} workers, {res.wall_s:.1f} s wall), "
          f"{res.n_trials} in the sweep, {res.n_failed} failed; tables, report and figures in {res.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
