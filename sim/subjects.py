"""Generated subjects: N simulated patients drawn with a seed within the ranges of
the shipped five (``sim/scenarios/fall_S1..S5``), and their fall and no-fall trials.

The shipped five are the thesis-like subjects (fig 7.6, 8.2).  :data:`RANGES`
holds, for every varied attribute (mass, pendulum length, body-weight support,
speed, stride time, sway amplitude, skew, asymmetry), its (min, max) over those
five files -- read from them, so the generated population follows any retuning
of the shipped subjects.  A generated subject draws every attribute uniformly
inside them; the attributes not varied keep the shipped subjects' value (they
are the same in all five) or the :class:`~sim.patient.Subject` default.

Fall trials mirror the shipped ``fall_S*`` (straight walk, fall after a distance
within :data:`FALL_DISTANCE_M`, :data:`AFTER_FALL_S` simulated after the onset);
no-fall trials cycle through the shipped no-fall paths (straight, turns, slalom,
side steps, stop-start), with the path speeds scaled to the subject's own speed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from sim.patient import Fall, Segment, Subject
from sim.scenario import FALL_DIRECTIONS, Scenario, shipped

#: The Subject attributes a generated subject varies.
VARIED = ("mass_kg", "pendulum_length_m", "body_weight_support", "speed_mps", "stride_time_s",
          "sway_amplitude_m", "sway_skew", "sway_asymmetry")
SHIPPED_FIVE = tuple(f"fall_S{i}" for i in range(1, 6))


def _shipped_five() -> list[Scenario]:
    return [shipped(n) for n in SHIPPED_FIVE]


def _ranges(scs: Sequence[Scenario]) -> dict[str, tuple[float, float]]:
    return {k: (float(min(getattr(s.subject, k) for s in scs)), float(max(getattr(s.subject, k) for s in scs)))
            for k in VARIED}


def _common(scs: Sequence[Scenario]) -> dict[str, object]:
    """Attributes (not varied) that all five share: a generated subject keeps them."""
    out: dict[str, object] = {}
    for f in dataclasses.fields(Subject):
        if f.name in VARIED or f.name == "name":
            continue
        vals = {getattr(s.subject, f.name) for s in scs}
        if len(vals) == 1:
            out[f.name] = vals.pop()
    return out


_FIVE = _shipped_five()
#: (low, high) of each varied Subject attribute over the shipped five subjects.
RANGES: dict[str, tuple[float, float]] = _ranges(_FIVE)
#: Shared attributes of the shipped five (collapse, stumble, fall limit, interaction, ...).
COMMON: dict[str, object] = _common(_FIVE)
#: Distance walked before the fall onset in the shipped fall trials [m].
FALL_DISTANCE_M: tuple[float, float] = (
    round(min(s.fall.onset_s * s.subject.speed_mps for s in _FIVE if s.fall), 3),
    round(max(s.fall.onset_s * s.subject.speed_mps for s in _FIVE if s.fall), 3))
#: Time simulated after the fall onset, as in the shipped fall trials [s].
AFTER_FALL_S: float = round(max(s.total_duration_s - s.fall.onset_s for s in _FIVE if s.fall), 3)

NOFALL_KINDS = ("walk_straight", "turn_left", "turn_right", "slalom", "side_steps", "stop_start")
SCENARIO_KINDS = ("fall", "nofall")


def generate_subjects(n: int, seed: int = 0, prefix: str = "G") -> list[Subject]:
    """``n`` subjects drawn uniformly within :data:`RANGES` (deterministic given ``seed``).

    Names are ``{prefix}{seed}-{i}`` so subjects of different seeds never collide.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng([seed, 0x5B])
    subjects = []
    for i in range(n):
        attrs = {k: float(round(rng.uniform(lo, hi), 4)) for k, (lo, hi) in RANGES.items()}
        subjects.append(Subject(name=f"{prefix}{seed}-{i + 1}", **COMMON, **attrs))  # type: ignore[arg-type]
    return subjects


def _nofall_segments(kind: str, v: float) -> tuple[Segment, ...]:
    """The shipped no-fall paths (``sim/scenarios/nofall_*``) at the subject's speed ``v``."""
    s = Segment
    if kind == "walk_straight":
        return (s("straight", 20.0, v),)
    if kind in ("turn_left", "turn_right"):
        w = 0.35 if kind == "turn_left" else -0.35
        return (s("straight", 4.0, v), s("turn", 6.0, 0.85 * v, w), s("straight", 6.0, v))
    if kind == "slalom":
        return (s("straight", 3.0, v), s("turn", 4.0, 0.88 * v, 0.4), s("turn", 4.0, 0.88 * v, -0.4),
                s("turn", 4.0, 0.88 * v, 0.4), s("straight", 3.0, v))
    if kind == "side_steps":
        return (s("straight", 4.0, v), s("stop", 2.0), s("side_step", 3.0, lateral_speed_mps=0.12), s("stop", 2.0),
                s("side_step", 3.0, lateral_speed_mps=-0.12), s("stop", 2.0), s("straight", 4.0, v))
    if kind == "stop_start":
        return (s("straight", 5.0, v), s("stop", 3.0), s("straight", 5.0, v), s("stop", 3.0), s("straight", 4.0, v))
    raise ValueError(f"no-fall kind {kind!r} is not one of {', '.join(NOFALL_KINDS)}")


def fall_scenario(subject: Subject, seed: int, direction: str, distance_m: float,
                  after_fall_s: float = AFTER_FALL_S) -> Scenario:
    """Straight walk at the subject's speed, fall after ``distance_m`` (like ``fall_S*``)."""
    if direction not in FALL_DIRECTIONS:
        raise ValueError(f"direction {direction!r} is not one of {', '.join(FALL_DIRECTIONS)}")
    onset = round(distance_m / subject.speed_mps, 2)
    duration = round(onset + after_fall_s, 2)
    return Scenario(name=f"fall_{direction}_{subject.name}", subject=subject,
                    segments=(Segment("straight", duration, subject.speed_mps),),
                    fall=Fall(onset, direction), seed=seed, duration_s=duration)


def nofall_scenario(subject: Subject, seed: int, kind: str) -> Scenario:
    """One of the shipped no-fall paths walked by ``subject`` (specificity trials)."""
    return Scenario(name=f"nofall_{kind}_{subject.name}", subject=subject,
                    segments=_nofall_segments(kind, subject.speed_mps), seed=seed)


def generate_scenarios(n: int, seed: int = 0, kinds: Sequence[str] = SCENARIO_KINDS,
                       directions: Sequence[str] = ("right", "left")) -> list[Scenario]:
    """Fall and/or no-fall trials of ``n`` generated subjects (one of each kind per subject).

    Fall directions and no-fall paths cycle over the subjects (``directions``;
    add ``"forward"`` for forward falls); the fall distance is drawn within
    :data:`FALL_DISTANCE_M`.  Each scenario's noise seed is derived from
    ``seed`` and its index, so the set is reproducible from ``(n, seed)``.
    """
    bad = sorted(set(kinds) - set(SCENARIO_KINDS))
    if bad or not kinds:
        raise ValueError(f"kinds must be a non-empty subset of {', '.join(SCENARIO_KINDS)}; got {list(kinds)}")
    if not directions or sorted(set(directions) - set(FALL_DIRECTIONS)):
        raise ValueError(f"directions must be a non-empty subset of {', '.join(FALL_DIRECTIONS)}")
    rng = np.random.default_rng([seed, 0xFA11])
    out: list[Scenario] = []
    for i, sub in enumerate(generate_subjects(n, seed)):
        distance = float(rng.uniform(*FALL_DISTANCE_M))
        noise_seed = 1000 * (seed % 1_000_000) + 10 * i
        if "fall" in kinds:
            out.append(fall_scenario(sub, noise_seed + 1, directions[i % len(directions)], distance))
        if "nofall" in kinds:
            out.append(nofall_scenario(sub, noise_seed + 2, NOFALL_KINDS[i % len(NOFALL_KINDS)]))
    return out


def subject_table(subjects: Sequence[Subject]) -> list[dict[str, float | str]]:
    """Rows of the varied attributes (for reports)."""
    return [{"name": s.name, **{k: getattr(s, k) for k in RANGES}} for s in subjects]


def ranges_of(subjects: Sequence[Subject]) -> dict[str, tuple[float, float]]:
    """Observed (min, max) of each varied attribute."""
    return {k: (min(getattr(s, k) for s in subjects), max(getattr(s, k) for s in subjects)) for k in RANGES}


__all__ = ["AFTER_FALL_S", "COMMON", "FALL_DISTANCE_M", "NOFALL_KINDS", "RANGES", "SCENARIO_KINDS", "VARIED",
           "fall_scenario", "generate_scenarios", "generate_subjects", "nofall_scenario", "ranges_of",
           "subject_table"]
