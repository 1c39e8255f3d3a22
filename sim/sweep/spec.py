"""Stage 1, spec: read and validate a sweep spec TOML (errors name the table and the key).

The file is read by the project's one TOML reader, :func:`walker_qp.config.read_toml`; scenarios
are resolved (shipped, files, generated) and every swept parameter is checked against the
:class:`~walker_qp.config.WalkerConfig` schema. Sizes are bounded here, before anything is built:
at most :data:`MAX_GENERATED` generated subjects and :data:`MAX_TRIALS` trials per sweep, so a
typo such as ``generated.n = 100000000`` is a clear error, not a machine out of memory.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.scenario import Scenario, load_scenario, shipped_scenarios
from sim.subjects import SCENARIO_KINDS, generate_scenarios
from sim.sweep.columns import DEFAULT_OBJECTIVES, DEPRECATED_PARAMS, OBJECTIVES, SAMPLE_METHODS
from walker_qp.config import TriggerConfig, WalkerConfig, load_config, read_toml
from walker_qp.errors import ConfigError, WalkerError
from walker_qp.log import logger

#: Most generated subjects/scenarios one spec may ask for (``[scenarios.generated].n``).
MAX_GENERATED = 10_000
#: Most sampled points (``[sample].n``) and most trials (parameter sets x scenarios x repetitions) per sweep.
MAX_SAMPLES = 100_000
MAX_TRIALS = 200_000


class SweepSpecError(ConfigError):
    """A sweep spec is malformed: unknown key, bad value, or a parameter set the config rejects."""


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


def _flatten(
    d: dict[str, Any], prefix: str = "", leaf: Callable[[Any], bool] = lambda v: not isinstance(v, dict)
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
    """The :class:`WalkerConfig` field at a dotted path (``"qp.tunnel_weight"``)."""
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
        raise SweepSpecError('[scenarios].shipped: expected a list of scenario names ("*" globs)')
    stems = {p.stem: p for p in shipped_scenarios()}
    for pat in shipped:
        hits = sorted(s for s in stems if fnmatch.fnmatchcase(s, str(pat)))
        if not hits:
            raise SweepSpecError(
                f"[scenarios].shipped: no shipped scenario matches {pat!r}; have: {', '.join(sorted(stems))}"
            )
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
        if n > MAX_GENERATED:
            raise SweepSpecError(
                f"[scenarios.generated].n: {n} scenarios is more than one sweep may generate "
                f"({MAX_GENERATED}); split the sweep"
            )
        if isinstance(gseed, bool) or not isinstance(gseed, int):
            raise SweepSpecError(f"[scenarios.generated].seed: expected an integer, got {gseed!r}")
        try:
            scenarios += generate_scenarios(
                n, gseed, tuple(gen.get("kinds", SCENARIO_KINDS)), tuple(gen.get("directions", ("right", "left")))
            )
        except ValueError as e:
            raise SweepSpecError(f"[scenarios.generated]: {e}") from e
    if not scenarios:
        raise SweepSpecError("[scenarios]: no scenario named (shipped, files or generated)")
    return [
        adjust_scenario(s, data.get("duration_s"), data.get("fall_onset_s"), data.get("after_onset_s"))
        for s in scenarios
    ]


def adjust_scenario(
    sc: Scenario, duration_s: float | None = None, fall_onset_s: float | None = None, after_onset_s: float | None = None
) -> Scenario:
    """Shorter or shifted trials for quick sweeps (``Scenario`` is frozen: returns a copy)."""
    for name, v in (("duration_s", duration_s), ("fall_onset_s", fall_onset_s), ("after_onset_s", after_onset_s)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise SweepSpecError(f"[scenarios].{name}: expected a positive number, got {v!r}")
    if duration_s is not None:
        sc = dataclasses.replace(sc, duration_s=float(duration_s))
    fall = sc.fall
    if fall is not None:
        if fall_onset_s is not None:
            fall = dataclasses.replace(fall, onset_s=float(fall_onset_s))
            sc = dataclasses.replace(sc, fall=fall)
        if after_onset_s is not None:
            sc = dataclasses.replace(sc, duration_s=round(fall.onset_s + float(after_onset_s), 9))
        if fall.onset_s >= sc.total_duration_s:
            raise SweepSpecError(
                f"scenario {sc.name}: the fall onset {fall.onset_s} s is not before the end of "
                f"the trial ({sc.total_duration_s} s); fix duration_s / after_onset_s"
            )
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
    if n > MAX_SAMPLES:
        raise SweepSpecError(f"[sample].n: {n} points is more than one sweep may sample ({MAX_SAMPLES})")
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
            lo: Any = dist.get("low")
            hi: Any = dist.get("high")
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (lo, hi)) or not lo < hi:
                raise SweepSpecError(f"[sample.params] {key}: need numbers low < high, got {lo!r}, {hi!r}")
            if dist.get("log") and lo <= 0:
                raise SweepSpecError(f"[sample.params] {key}: log sampling needs low > 0")
    return SampleSpec(method, n, params)


def _say_deprecated(grid: dict[str, Any], sample: Any, base: dict[str, Any]) -> None:
    """Log once per spec each deprecated parameter it names (:data:`DEPRECATED_PARAMS`): it still runs,
    converted exactly by each trial (``qp.slack_weight_rho``: docs/qp-and-solvers.md), never silently."""
    named = {*grid, *(sample.params if sample is not None else ()), *_flatten(base)}
    for old, new in DEPRECATED_PARAMS.items():
        if old in named:
            logger.warning(
                "sweep spec names %s (deprecated): each trial converts it exactly and it replaces %s "
                "(see docs/qp-and-solvers.md); name %s in new specs",
                old,
                new,
                new,
            )


def spec_from_dict(data: dict[str, Any], base_dir: Path | str = ".", name: str = "sweep") -> SweepSpec:
    """Validate a parsed spec (errors name the table and key)."""
    base_dir = Path(base_dir)
    _check_keys("spec", data, ("sweep", "scenarios", "base", "grid", "sample", "report"))
    sw = _check_keys(
        "[sweep]",
        data.get("sweep", {}),
        ("name", "output", "repetitions", "seed", "triggers", "config", "deterministic", "description"),
    )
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
        raise SweepSpecError(
            f"parameters both gridded and sampled: {', '.join(sorted(set(sample.params) & set(grid)))}"
        )
    _say_deprecated(grid, sample, base)
    rep = _check_keys("[report]", data.get("report", {}), ("objectives",))
    objectives = tuple(rep.get("objectives", DEFAULT_OBJECTIVES))
    bad = [o for o in objectives if o not in OBJECTIVES]
    if bad or not objectives:
        raise SweepSpecError(f"[report].objectives: {bad or objectives} not among {', '.join(OBJECTIVES)}")
    n_sets = math.prod(len(v) for v in grid.values()) * (sample.n if sample else 1) * len(triggers or [None])
    n_trials = n_sets * len(scenarios) * reps
    if n_trials > MAX_TRIALS:
        raise SweepSpecError(
            f"spec: {n_sets} parameter sets x {len(scenarios)} scenarios x {reps} repetitions = "
            f"{n_trials} trials, more than one sweep may plan ({MAX_TRIALS}); split the sweep"
        )
    return SweepSpec(
        name=name,
        output=output,
        scenarios=scenarios,
        grid=grid,
        sample=sample,
        triggers=triggers,
        repetitions=reps,
        seed=seed,
        base_overrides=base,
        base_config=base_config,
        deterministic=deterministic,
        objectives=objectives,
        description=str(sw.get("description", "")),
        raw=data,
    )


def load_spec(path: str | Path) -> SweepSpec:
    """Load a sweep spec TOML file (errors name the file and the key)."""
    p = Path(path)
    data = read_toml(p, SweepSpecError, "sweep spec")
    try:
        return spec_from_dict(data, p.parent, p.stem)
    except WalkerError as e:
        raise SweepSpecError(f"{p}: {e}") from e
