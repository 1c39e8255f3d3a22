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
import math
from collections.abc import Sequence

import numpy as np

from sim.patient import Fall, Segment, Subject
from sim.scenario import FALL_DIRECTIONS, Scenario, shipped

#: The Subject attributes a generated subject varies.
VARIED = (
    "mass_kg",
    "pendulum_length_m",
    "body_weight_support",
    "speed_mps",
    "stride_time_s",
    "sway_amplitude_m",
    "sway_skew",
    "sway_asymmetry",
)
SHIPPED_FIVE = tuple(f"fall_S{i}" for i in range(1, 6))


def _shipped_five() -> list[Scenario]:
    return [shipped(n) for n in SHIPPED_FIVE]


def _ranges(scs: Sequence[Scenario]) -> dict[str, tuple[float, float]]:
    return {
        k: (float(min(getattr(s.subject, k) for s in scs)), float(max(getattr(s.subject, k) for s in scs)))
        for k in VARIED
    }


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
    round(max(s.fall.onset_s * s.subject.speed_mps for s in _FIVE if s.fall), 3),
)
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
        return (
            s("straight", 3.0, v),
            s("turn", 4.0, 0.88 * v, 0.4),
            s("turn", 4.0, 0.88 * v, -0.4),
            s("turn", 4.0, 0.88 * v, 0.4),
            s("straight", 3.0, v),
        )
    if kind == "side_steps":
        return (
            s("straight", 4.0, v),
            s("stop", 2.0),
            s("side_step", 3.0, lateral_speed_mps=0.12),
            s("stop", 2.0),
            s("side_step", 3.0, lateral_speed_mps=-0.12),
            s("stop", 2.0),
            s("straight", 4.0, v),
        )
    if kind == "stop_start":
        return (s("straight", 5.0, v), s("stop", 3.0), s("straight", 5.0, v), s("stop", 3.0), s("straight", 4.0, v))
    raise ValueError(f"no-fall kind {kind!r} is not one of {', '.join(NOFALL_KINDS)}")


def fall_scenario(
    subject: Subject, seed: int, direction: str, distance_m: float, after_fall_s: float = AFTER_FALL_S
) -> Scenario:
    """Straight walk at the subject's speed, fall after ``distance_m`` (like ``fall_S*``)."""
    if direction not in FALL_DIRECTIONS:
        raise ValueError(f"direction {direction!r} is not one of {', '.join(FALL_DIRECTIONS)}")
    onset = round(distance_m / subject.speed_mps, 2)
    duration = round(onset + after_fall_s, 2)
    return Scenario(
        name=f"fall_{direction}_{subject.name}",
        subject=subject,
        segments=(Segment("straight", duration, subject.speed_mps),),
        fall=Fall(onset, direction),
        seed=seed,
        duration_s=duration,
    )


def nofall_scenario(subject: Subject, seed: int, kind: str) -> Scenario:
    """One of the shipped no-fall paths walked by ``subject`` (specificity trials)."""
    return Scenario(
        name=f"nofall_{kind}_{subject.name}",
        subject=subject,
        segments=_nofall_segments(kind, subject.speed_mps),
        seed=seed,
    )


def generate_scenarios(
    n: int, seed: int = 0, kinds: Sequence[str] = SCENARIO_KINDS, directions: Sequence[str] = ("right", "left")
) -> list[Scenario]:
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


__all__ = [
    "AFTER_FALL_S",
    "BWS_BANDS",
    "COMMON",
    "FALL_DISTANCE_M",
    "MOMENTS",
    "NOFALL_KINDS",
    "POPULATION_AFTER_FALL_S",
    "POPULATION_RANGES",
    "RANGES",
    "SCENARIO_KINDS",
    "SESSION_KINDS",
    "SPEED_BANDS",
    "TUNING_SEEDS",
    "VALIDATION_SEEDS",
    "VARIED",
    "band",
    "fall_path",
    "fall_scenario",
    "generate_population",
    "generate_scenarios",
    "generate_subjects",
    "nofall_scenario",
    "population_subject",
    "ranges_of",
    "subject_table",
]


# -- the evaluation population (issue 10) ---------------------------------------------
#
# Wider than the shipped five, each range argued from the clinical literature (sources in
# docs/fall-prevention.md, "The population").  Drawn uniformly (seeded); a fall trial draws a
# fresh subject, a moment of onset, a direction and an onset time uniform inside the moment's
# window (so uniform over the gait cycle too); a no-fall session draws a subject and a path kind.

#: (low, high) of each Subject attribute the population varies, with the reason in the docs.
POPULATION_RANGES: dict[str, tuple[float, float]] = {
    "mass_kg": (45.0, 110.0),  # adult stroke survivors, BMI ~18-35
    "pendulum_length_m": (0.80, 1.05),  # pelvis/CoM height ~0.55 x body height 1.45-1.90 m
    "body_weight_support": (0.0, 0.40),  # BWS gait training: 0-40 % of body weight
    "speed_mps": (0.10, 0.90),  # shuffling household walker .. brisk community walker
    "stride_time_s": (0.95, 2.0),  # cadence 60-126 steps/min after stroke
    "sway_amplitude_m": (0.01, 0.05),  # lateral CoM excursion +-1..5 cm
    "sway_skew": (0.0, 0.3),  # the sway model keeps one max/min below 0.35
    "sway_asymmetry": (-0.5, 0.5),  # hemiparetic step-time asymmetry (model: |a| < 0.6)
    "leg_giveway_fraction": (0.2, 0.8),  # how much of its load the stance leg drops in the fall
    "collapse_fraction": (0.05, 0.15),  # destabilising push at the onset [body weight]
    "stumble_speed_mps": (0.05, 0.2),  # torso speed the stumble adds at the onset
    "harness_length_m": (0.6, 1.0),  # rope from the walker's overhead attachment to the harness
    "hand_force_max_n": (70.0, 120.0),  # push/pull the hands sustain (walking at 0.9 m/s takes b0 v = 54 N)
}

#: Moments of onset and their share of the fall trials; the window of each is in fall_path().
MOMENTS: dict[str, float] = {
    "steady": 0.4,
    "start": 0.12,
    "stop": 0.12,
    "turn_entry": 0.12,
    "mid_turn": 0.12,
    "side_steps": 0.12,
}
#: Simulated after a fall onset [s]: a held patient swings to rest in the harness within ~2-4 s.
POPULATION_AFTER_FALL_S = 5.0
#: Kinds of no-fall session (each about NOFALL_SESSION_S of path).
SESSION_KINDS = (
    "speed_changes",
    "turns",
    "turn_in_place",
    "u_turns",
    "slalom",
    "side_step_series",
    "stop_start",
    "one_sided",
    "shuffling",
    "brisk",
)
NOFALL_SESSION_S = 60.0
#: Gait speed bands [m/s] (household < 0.4 <= limited community < 0.8 <= community; Perry et al. 1995).
SPEED_BANDS = (("household", 0.0, 0.4), ("limited", 0.4, 0.8), ("community", 0.8, 9.0))
BWS_BANDS = (("bws<10%", 0.0, 0.1), ("bws10-20%", 0.1, 0.2), ("bws20-30%", 0.2, 0.3), ("bws30-40%", 0.3, 1.0))
#: Seeds: tune only on TUNING_SEEDS; every figure in the docs and the tests is from VALIDATION_SEEDS.
TUNING_SEEDS = (101, 102, 103)
VALIDATION_SEEDS = (9001, 9002, 9003)


def band(value: float, bands: Sequence[tuple[str, float, float]]) -> str:
    return next(name for name, lo, hi in bands if lo <= value < hi)


def population_subject(rng: np.random.Generator, name: str, **fixed: float) -> Subject:
    """One subject drawn uniformly over :data:`POPULATION_RANGES` (``fixed`` overrides)."""
    attrs = {k: float(round(rng.uniform(lo, hi), 4)) for k, (lo, hi) in POPULATION_RANGES.items()}
    attrs.update(fixed)
    return Subject(name=name, **attrs)


def fall_path(rng: np.random.Generator, moment: str, v: float) -> tuple[tuple[Segment, ...], tuple[float, float]]:
    """Path of a fall trial and the window its onset is drawn in (uniform) for ``moment``."""
    s = Segment
    w = float(rng.uniform(0.3, 0.6)) * (1 if rng.random() < 0.5 else -1)
    long = 60.0  # the path outlasts the trial: the trial ends POPULATION_AFTER_FALL_S after the onset
    if moment == "steady":
        return (s("straight", long, v),), (2.0, 7.0)
    if moment == "start":
        t0 = float(rng.uniform(1.0, 2.0))
        return (s("stop", t0), s("straight", long, v)), (t0, t0 + 2.0)
    if moment == "stop":
        t1 = float(rng.uniform(3.0, 5.0))
        return (s("straight", t1, v), s("stop", long)), (t1 - 1.0, t1 + 1.0)
    if moment == "turn_entry":
        t1 = float(rng.uniform(2.5, 3.5))
        return (s("straight", t1, v), s("turn", 6.0, 0.8 * v, w), s("straight", long, v)), (t1, t1 + 2.0)
    if moment == "mid_turn":
        t1 = float(rng.uniform(2.5, 3.5))
        return (s("straight", t1, v), s("turn", 6.0, 0.8 * v, w), s("straight", long, v)), (t1 + 2.0, t1 + 4.0)
    if moment == "side_steps":
        t1 = float(rng.uniform(2.0, 2.5))
        lat = float(rng.uniform(0.08, 0.15)) * (1 if rng.random() < 0.5 else -1)
        return (s("straight", t1, v), s("stop", 1.0), s("side_step", 4.0, lateral_speed_mps=lat), s("stop", long)), (
            t1 + 1.5,
            t1 + 5.0,
        )
    raise ValueError(f"moment {moment!r} is not one of {', '.join(MOMENTS)}")


def _session_segments(rng: np.random.Generator, kind: str, v: float) -> list[Segment]:
    """About :data:`NOFALL_SESSION_S` of one no-fall path kind at the subject's speed ``v``."""
    s, segs, t = Segment, [], 0.0

    def add(seg: Segment) -> None:
        nonlocal t
        segs.append(seg)
        t += seg.duration_s

    def u(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi))

    add(s("stop", u(0.5, 1.5)))
    while t < NOFALL_SESSION_S:
        sign = 1 if rng.random() < 0.5 else -1
        if kind in ("speed_changes", "shuffling", "brisk", "one_sided"):
            add(s("straight", u(4, 8), min(POPULATION_RANGES["speed_mps"][1], v * u(0.6, 1.3))))
            if kind == "one_sided" and rng.random() < 0.5:
                add(s("turn", u(3, 6), 0.8 * v, sign * u(0.2, 0.5)))
        elif kind == "turns":
            add(s("straight", u(3, 5), v))
            add(s("turn", u(4, 8), 0.85 * v, sign * u(0.25, 0.6)))
        elif kind == "turn_in_place":
            add(s("straight", u(3, 5), v))
            add(s("stop", u(0.5, 1.5)))
            rate = u(0.3, 0.6)
            add(s("turn", u(0.5, 1.0) * math.pi / rate, 0.0, sign * rate))
        elif kind == "u_turns":
            add(s("straight", u(4, 7), v))
            rate = u(0.4, 0.7)
            add(s("turn", math.pi / rate, 0.25 * v, sign * rate))
        elif kind == "slalom":
            rate = u(0.3, 0.6)
            for _ in range(3):
                add(s("turn", u(2.5, 4.0), 0.85 * v, sign * rate))
                sign = -sign
            add(s("straight", u(2, 4), v))
        elif kind == "side_step_series":
            add(s("straight", u(2, 4), v))
            for _ in range(int(rng.integers(2, 5))):
                add(s("stop", u(0.5, 1.5)))
                add(s("side_step", u(1.5, 3.0), lateral_speed_mps=sign * u(0.06, 0.15)))
                if rng.random() < 0.5:
                    sign = -sign
        elif kind == "stop_start":
            add(s("straight", u(2, 5), v))
            add(s("stop", u(1, 3)))
        else:
            raise ValueError(f"session kind {kind!r} is not one of {', '.join(SESSION_KINDS)}")
    return segs


def planned_walking_s(sc: Scenario) -> float:
    """Walking the session's path asks for [s]: every segment but standing pauses.

    The patient walks less when a false trigger holds the walker (they stand and
    give way), so a run's measured ``walking_time_s`` is at most this.
    """
    return sum(seg.duration_s for seg in sc.segments if seg.kind != "stop")


def generate_population(n_falls: int, seed: int, nofall_min: float = 60.0) -> tuple[list[Scenario], list[Scenario]]:
    """``n_falls`` fall trials and no-fall sessions totalling at least ``nofall_min`` minutes of walking.

    Deterministic given ``seed``.  Each fall trial draws its own subject, moment
    (:data:`MOMENTS`), direction (left, right, forward, backward, equal shares)
    and onset time uniform in the moment's window; it ends
    :data:`POPULATION_AFTER_FALL_S` after the onset.  Each no-fall session draws a
    subject and a kind (cycling :data:`SESSION_KINDS`; ``shuffling``/``brisk``
    pin the speed to the ends of its range, ``one_sided`` the asymmetry and skew
    to the ends of theirs).  Tags carry the breakdown keys.
    """
    if n_falls < 0 or nofall_min < 0:
        raise ValueError("n_falls and nofall_min must be >= 0")
    rng = np.random.default_rng([seed, 0x10FA])
    moments, shares = list(MOMENTS), np.array(list(MOMENTS.values()))
    falls: list[Scenario] = []
    for i in range(n_falls):
        sub = population_subject(rng, f"P{seed}-{i + 1}")
        moment = str(rng.choice(moments, p=shares / shares.sum()))
        direction = FALL_DIRECTIONS[int(rng.integers(len(FALL_DIRECTIONS)))]
        segs, (lo, hi) = fall_path(rng, moment, sub.speed_mps)
        onset = round(float(rng.uniform(lo, hi)), 3)
        dur = round(onset + POPULATION_AFTER_FALL_S, 3)
        tags = {
            "moment": moment,
            "direction": direction,
            "speed_band": band(sub.speed_mps, SPEED_BANDS),
            "bws_band": band(sub.body_weight_support, BWS_BANDS),
            "population_seed": seed,
        }
        falls.append(
            Scenario(
                f"pfall_{seed}_{i + 1:04d}_{moment}_{direction}",
                sub,
                segs,
                Fall(onset, direction),
                seed=int(rng.integers(1, 2**31 - 1)),
                duration_s=dur,
                tags=tags,
            )
        )
    sessions: list[Scenario] = []
    total, j = 0.0, 0
    while total < 60.0 * nofall_min:
        kind = SESSION_KINDS[j % len(SESSION_KINDS)]
        fixed: dict[str, float] = {}
        lo, hi = POPULATION_RANGES["speed_mps"]
        if kind == "shuffling":
            fixed["speed_mps"] = float(round(rng.uniform(lo, lo + 0.15), 4))
        elif kind == "brisk":
            fixed["speed_mps"] = float(round(rng.uniform(hi - 0.15, hi), 4))
        elif kind == "one_sided":
            _a_lo, a_hi = POPULATION_RANGES["sway_asymmetry"]
            fixed["sway_asymmetry"] = float(round(rng.uniform(0.8 * a_hi, a_hi), 4)) * (1 if rng.random() < 0.5 else -1)
            fixed["sway_skew"] = float(
                round(rng.uniform(0.8 * POPULATION_RANGES["sway_skew"][1], POPULATION_RANGES["sway_skew"][1]), 4)
            )
            fixed["sway_amplitude_m"] = float(round(rng.uniform(0.035, POPULATION_RANGES["sway_amplitude_m"][1]), 4))
        sub = population_subject(rng, f"Q{seed}-{j + 1}", **fixed)
        segs = tuple(_session_segments(rng, kind, sub.speed_mps))
        path_s = sum(s.duration_s for s in segs)
        tags = {
            "session": kind,
            "speed_band": band(sub.speed_mps, SPEED_BANDS),
            "bws_band": band(sub.body_weight_support, BWS_BANDS),
            "population_seed": seed,
        }
        sessions.append(
            Scenario(
                f"pnofall_{seed}_{j + 1:03d}_{kind}",
                sub,
                segs,
                None,
                seed=int(rng.integers(1, 2**31 - 1)),
                duration_s=round(path_s + 1.0, 3),
                tags=tags,
            )
        )
        total += planned_walking_s(sessions[-1])
        j += 1
    return falls, sessions
