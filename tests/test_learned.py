"""The learned fall trigger (walker_qp/learned.py, ``trigger.kind = "learned"``, issue 11) and its
training script (sim/train_detector.py): the packaged model file, the features at run time against
the training replay, rate independence and quietness on synthetic gait, invalid inputs.
"""

from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from sim.scenario import Scenario, shipped
from sim.train_detector import cusum, decide, labels, main, mirror, record, replay, runmin
from sim.train_detector import events as offline_events
from tests.gait import sway_reference
from tests.gait import synthetic_gait as _gait
from walker_qp.config import TriggerConfig, WalkerConfig
from walker_qp.errors import ConfigError
from walker_qp.learned import (
    FEATURES,
    MODEL_PATH,
    GridFeatures,
    LearnedTrigger,
    TreeEnsemble,
    load_model,
    validate_model,
)
from walker_qp.triggers import TriggerInputs, make_trigger

CFG = TriggerConfig(kind="learned")


#: the walker on the torso's mean path, with its commanded twist (the learned features read both)
synthetic_gait = partial(_gait, walker_on_mean_path=True, commanded_twist=True)


def run(trig: LearnedTrigger, inputs: list[TriggerInputs]) -> list[tuple[float, str]]:
    fired = []
    for inp in inputs:
        if trig.update(inp):
            fired.append((inp.t_s, trig.fired_axis))
    return fired


# -- the model file -------------------------------------------------------------------------------


def test_the_packaged_model_loads_validates_and_states_its_provenance():
    model = load_model()
    assert tuple(model["features"]) == FEATURES
    prov = model["provenance"]
    assert prov["seeds"] and set(prov["seeds"]) <= {101, 102, 103}  # tuning seeds only
    assert prov["fit_date_utc"] and prov["tuning_out_of_fold"]["falls"] > 0
    assert {100.0, 1000.0} <= set(prov["rates_hz"])  # fitted on recordings at both ends of the rate range
    assert model["persist"] >= 1 and math.isfinite(model["threshold"])
    assert isinstance(make_trigger(CFG, 0.01), LearnedTrigger)
    assert TriggerConfig().kind == "learned"  # the default since session 6 (docs/fall-prevention.md)


@pytest.mark.parametrize(
    "breakage, message",
    [
        (lambda m: m.update(schema=99), "schema"),
        (lambda m: m.update(features=m["features"][::-1]), "features"),
        (lambda m: m.update(kind="forest"), "kind"),
        (lambda m: m.update(threshold=float("nan")), "threshold"),
        (lambda m: m.update(persist=0), "persist"),
        (lambda m: m.update(provenance={}), "provenance"),
    ],
)
def test_a_broken_model_file_is_refused_naming_what_is_wrong(breakage, message):
    model = copy.deepcopy(load_model())
    breakage(model)
    with pytest.raises(ValueError, match=message):
        validate_model(model)


def test_a_broken_tree_is_refused():
    model = copy.deepcopy(load_model())
    if model["kind"] != "gbt":
        pytest.skip("the packaged model is not a tree ensemble")
    tree = model["trees"][0]
    tree["left"][0] = len(tree["feature"]) + 5
    with pytest.raises(ValueError, match="child out of range"):
        validate_model(model)
    model = copy.deepcopy(load_model())
    model["trees"][0]["feature"][0] = len(FEATURES)
    with pytest.raises(ValueError, match="feature"):
        validate_model(model)


def _stump(threshold: float) -> dict:
    """One tree: x[r_lat] <= threshold -> -1, else +2; base 0.5, rate 0.1."""
    return {
        "schema": 1,
        "features": list(FEATURES),
        "kind": "gbt",
        "threshold": 0.0,
        "persist": 2,
        "base": 0.5,
        "learning_rate": 0.1,
        "provenance": {"seeds": [101]},
        "trees": [
            {
                "depth": 1,
                "feature": [FEATURES.index("r_lat"), -1, -1],
                "threshold": [threshold, 0.0, 0.0],
                "left": [1, 0, 0],
                "right": [2, 0, 0],
                "value": [0.0, -1.0, 2.0],
            }
        ],
    }


def test_the_tree_walk_computes_the_stated_score_in_float32_like_scikit_learn():
    ens = TreeEnsemble(_stump(0.1))
    x = np.zeros(len(FEATURES))
    assert ens.score(x) == pytest.approx(0.5 - 0.1)
    x[FEATURES.index("r_lat")] = 0.2
    assert ens.score(x) == pytest.approx(0.5 + 0.2)
    # scikit-learn compares float32(x) <= threshold: 0.1 as float32 is above the float64 0.1
    x[FEATURES.index("r_lat")] = 0.1
    assert float(np.float32(0.1)) > 0.1 and ens.score(x) == pytest.approx(0.7)
    x[0] = math.nan
    assert math.isnan(ens.score(x))  # a row that is not finite has no score (never a fall)


def test_the_control_loop_walk_equals_the_batched_walk_of_the_training_script():
    """:meth:`TreeEnsemble.score` (one row, the control loop) and :meth:`TreeEnsemble.scores` (many rows,
    the training script's replay and its check against scikit-learn) give the same numbers."""
    rng = np.random.default_rng(3)
    model = _stump(0.1)
    model["trees"] = [
        {
            "depth": 3,
            "feature": [int(f) for f in rng.integers(len(FEATURES), size=7)] + [-1] * 8,
            "threshold": rng.normal(size=15).tolist(),
            "left": [2 * j + 1 for j in range(7)] + [0] * 8,
            "right": [2 * j + 2 for j in range(7)] + [0] * 8,
            "value": rng.normal(size=15).tolist(),
        }
        for _ in range(30)
    ]
    xs = rng.normal(size=(200, len(FEATURES)))
    for compare in ("float32", "float64"):
        ens = TreeEnsemble({**model, "compare": compare})
        one = np.array([ens.score(x) for x in xs])
        np.testing.assert_array_equal(one, ens.scores(xs))
        assert np.ptp(one) > 1.0  # the rows reach different leaves


def test_the_split_walk_layout_on_mixed_children_a_lone_leaf_and_rows_off_the_finite():
    """:class:`SplitWalk`'s layout (each split's children neighbours, a split's leaf sibling compared on
    the constant slot, so it stays where it is) on trees with a split and a leaf as children, a tree
    that is a single leaf, padding, a walk shorter than the trees, and rows holding NaN and +-inf (the
    walk itself, below :meth:`TreeEnsemble.score`'s finiteness check): the batched walk's numbers."""
    f_a, f_b = FEATURES.index("r_lat"), FEATURES.index("v_fwd")
    model = _stump(0.1)
    model["trees"] = [
        # root split; left a leaf, right a split with two leaves (a mixed pair, then a leaf pair); padding
        {
            "depth": 2,
            "feature": [f_a, -1, f_b, -1, -1, -1],
            "threshold": [0.0, 0.0, 0.5, 0.0, 0.0, 0.0],
            "left": [1, 0, 3, 0, 0, 0],
            "right": [2, 0, 4, 0, 0, 0],
            "value": [0.1, -1.0, 0.2, 3.0, 5.0, 0.0],
        },
        {"depth": 1, "feature": [-1], "threshold": [0.0], "left": [0], "right": [0], "value": [0.25]},
        # children stored in the other order (right before left in the arrays)
        {
            "depth": 2,
            "feature": [f_b, f_a, -1, -1, -1],
            "threshold": [-0.5, 0.3, 0.0, 0.0, 0.0],
            "left": [4, 3, 0, 0, 0],
            "right": [1, 2, 0, 0, 0],
            "value": [0.0, 0.4, 7.0, 11.0, 13.0],
        },
    ]
    rng = np.random.default_rng(5)
    xs = rng.normal(size=(300, len(FEATURES)))
    xs[:50, f_a] = 0.0  # on a threshold
    xs[50:60, f_a] = math.nan
    xs[60:70, f_b] = math.inf
    xs[70:80, f_b] = -math.inf
    xs[80:90] = math.nan  # the dummies' slot is not the row: they stay
    for compare in ("float32", "float64"):
        for depth in (1, 2):
            m = copy.deepcopy({**model, "compare": compare})
            for t in m["trees"]:
                t["depth"] = min(t["depth"], depth)
            ens = TreeEnsemble(m)
            walk = ens._walk
            # compared: the two split roots and their mixed pairs; after them the two leaf pairs and the lone leaf
            assert walk.splits == 6 and walk.next_node.size == 11
            one = np.array([ens.base + ens.rate * walk.leaf_sum(x, ens.float32) for x in xs])
            np.testing.assert_array_equal(one, ens.scores(xs))
            assert len(set(one.tolist())) >= 4  # the rows reach different leaves


# -- the features: run time == training replay ------------------------------------------------------


def _short(name: str, duration_s: float) -> Scenario:
    sc = shipped(name)
    return replace(sc, duration_s=duration_s)


def test_run_time_features_equal_the_training_replay_on_the_same_recording():
    """The controller running the learned trigger, closed loop, computes on every grid sample the same
    feature row as the training script's replay of the tunnel-off recording of the same trial
    (the loop is the same until a first trigger)."""
    sc = _short("nofall_slalom_S1", 8.0)
    rec = record((sc, 100.0))
    rep = replay(rec)
    from sim.backend import InMemoryBackend
    from sim.trials import trial_config
    from walker_qp.controller import Controller, make_solver

    cfg = trial_config(sc, {"trigger": {"kind": "learned"}, "control": {"rate_hz": 100.0}})
    ctl = Controller(cfg, make_solver(cfg))
    trig = ctl.trigger
    assert isinstance(trig, LearnedTrigger)
    rows, last = [], 0
    backend = InMemoryBackend(cfg, sc)
    meas = backend.reset()
    for _ in range(round(sc.total_duration_s / cfg.dt_s)):
        meas = backend.step(ctl.step(meas))
        if trig.features.comb.count != last:
            last = trig.features.comb.count
            rows.append((trig.features.t_s, trig.features.x.copy()))
        if ctl.stats.triggers:
            break
    assert len(rows) > 500
    n = len(rows) - 1 if ctl.stats.triggers else len(rows)
    t_run = np.array([r[0] for r in rows[:n]])
    x_run = np.array([r[1] for r in rows[:n]])
    np.testing.assert_array_equal(t_run, rep.t[:n])
    np.testing.assert_allclose(x_run, rep.x[:n], rtol=0, atol=1e-12)
    assert rep.warm.sum() > 300 and np.isfinite(rep.x).all()


def test_labels_mark_the_fall_window_and_the_walking_before_it():
    rep_t = np.arange(0.0, 10.0, 0.01)
    from sim.train_detector import Replay

    rep = Replay(rep_t, np.zeros((rep_t.size, len(FEATURES))), rep_t >= 1.0, np.ones(rep_t.size, bool))
    y = labels({"onset": 5.0, "fell_at": 5.2, "walking": None}, rep, 0.3)
    assert (y[rep_t < 1.0] == -1).all() and (y[(rep_t >= 1.0) & (rep_t < 5.0)] == 0).all()
    assert (y[(rep_t >= 5.0) & (rep_t < 5.2)] == 1).all() and (y[rep_t >= 5.2] == -1).all()
    y = labels({"onset": math.nan, "fell_at": math.nan}, rep, 0.3)
    assert (y[rep_t >= 1.0] == 0).all()


def test_side_step_weights_mark_the_side_steps_and_their_pauses():
    """``--side-step-weight`` (session 9): a walking sample weighs more while the path side-steps (a
    ``side_step`` segment or a ``stop`` next to one), nowhere else; the falls keep a tenth of the
    walking's total weight."""
    from sim.scenario import Segment
    from sim.train_detector import Replay, side_step_mask, training_set

    seg = (
        Segment("straight", 2.0, 0.5),
        Segment("stop", 1.0),
        Segment("side_step", 2.0, lateral_speed_mps=0.1),
        Segment("stop", 1.0),
        Segment("straight", 2.0, 0.5),
        Segment("stop", 1.0),
    )
    sc = Scenario("side", shipped("nofall_slalom_S1").subject, seg)
    t = np.arange(0.0, 10.0, 0.01)
    mask = side_step_mask(sc, t)
    assert not mask[t < 2.0].any() and mask[(t >= 2.0) & (t < 6.0)].all()
    assert not mask[(t >= 6.0) & (t < 8.0)].any() and not mask[t >= 8.0].any()  # a stop next to walking only
    rep = Replay(t, np.arange(t.size * len(FEATURES), dtype=float).reshape(t.size, -1), t >= 1.0, t < 9.0)
    rec = {"onset": math.nan, "fell_at": math.nan, "direction": ""}
    fall = {"onset": 8.0, "fell_at": math.nan, "direction": "left"}
    _, y, w = training_set([rec, fall], [rep, rep], 0.5, 10, neg_weights=[np.where(mask, 3.0, 1.0)] * 2)
    _, y1, w1 = training_set([rec, fall], [rep, rep], 0.5, 10)
    assert np.array_equal(y, y1)
    assert sorted(set(np.round(w[y == 0] / w1[y == 0], 12))) == [1.0, 3.0]
    assert math.isclose(w[y == 1].sum(), 0.1 * w[y == 0].sum())


def test_mirror_is_the_features_of_the_mirrored_scene():
    """The training's left-right augmentation: the features of a gait mirrored left-right (y and the
    heading negated, a turn to the other side) are :func:`mirror` of the features of the gait."""

    def flip(inp: TriggerInputs) -> TriggerInputs:
        r, w, u = inp.torso_reading_m, inp.walker_position_m, inp.walker_velocity_mps
        assert r is not None and w is not None
        return replace(
            inp,
            torso_reading_m=np.array([r[0], -r[1]]),
            walker_position_m=np.array([w[0], -w[1]]),
            walker_heading_rad=-(inp.walker_heading_rad or 0.0),
            walker_velocity_mps=(u[0], -u[1], -u[2]),
        )

    gait = synthetic_gait(100.0, 6.0, step_at_s=5.0, step_mps=0.3)
    turning = [replace(g, walker_heading_rad=0.05 * g.t_s, walker_velocity_mps=(0.5, 0.02, 0.03)) for g in gait]
    a, b = GridFeatures(CFG), GridFeatures(CFG)
    xa, xb = [], []
    for inp in turning:
        if a.update(inp):
            xa.append(a.x.copy())
        if b.update(flip(inp)):
            xb.append(b.x.copy())
    np.testing.assert_allclose(mirror(np.array(xa)), np.array(xb), rtol=0, atol=1e-9)
    assert np.abs(np.array(xa)[:, list(FEATURES).index("r_lat")]).max() > 0.1  # the step is in it


def test_offline_decision_rule_is_the_run_time_rule():
    """The training script's offline decision (over the threshold ``persist`` grid samples in a row)
    fires on the same grid sample as the run-time trigger."""
    s = np.array([0.0, 2.0, 2.0, 0.0, 2.0, 2.0, 2.0, 0.0])
    over = runmin(s, 3) > 1.0
    assert over.tolist() == [False] * 6 + [True, False]
    assert offline_events(np.arange(8) * 0.01, over) == [0.06]
    trig = LearnedTrigger(CFG, 0.01, _stump(0.1))
    assert trig.persist == 2


# -- the decision rules on scripted scores (persist, and Page's test on the log-odds) ---------------


class _ScriptedRows:
    """Stands in for :class:`GridFeatures`: every cycle a new, warm grid sample (``warm`` settable)."""

    def __init__(self) -> None:
        self.x = np.zeros(len(FEATURES))
        self.warm = True
        self.t_s = 0.0

    def update(self, inp: TriggerInputs) -> bool:
        return True

    def reset(self) -> None:
        pass


class _ScriptedScores:
    """Stands in for :class:`TreeEnsemble`: the given log-odds, one per grid sample."""

    def __init__(self, seq: list[float]) -> None:
        self.seq = list(seq)

    def score(self, x: np.ndarray) -> float:
        return self.seq.pop(0)


def _cusum_model(k: float, h: float) -> dict:
    return {**_stump(0.1), "decision": "cusum", "cusum_k": k, "cusum_h": h}


def _fired(model: dict, seq: list[float], cold: tuple[int, ...] = ()) -> tuple[list[int], LearnedTrigger]:
    """The grid samples (indices) on which the trigger declares a fall, fed ``seq`` as its scores
    (samples in ``cold`` are not warm)."""
    trig = LearnedTrigger(CFG, 0.01, model)
    rows = _ScriptedRows()
    trig.features = rows  # type: ignore[assignment]
    trig.ensemble = _ScriptedScores(seq)  # type: ignore[assignment]
    inp = synthetic_gait(100.0, 0.05)[0]
    out = []
    for i in range(len(seq)):
        rows.warm = i not in cold
        if not rows.warm:
            trig.ensemble.seq.pop(0)  # type: ignore[attr-defined]
        if trig.update(inp):
            out.append(i)
    return out, trig


def test_cusum_fires_soon_far_over_the_reference_and_late_just_over_it():
    """Page's test ``S = max(0, S + score - k)``, a fall at ``S >= h``; k = 2 log-odds, h = 6: a score of
    8 (6 over) fires on the first sample, 5 (3 over) on the second, 4 on the third, 2.5 (0.5 over) on the
    twelfth; 2 (the reference itself) never; the persistence rule (threshold 0, persist 2) fires on the
    second sample of any of them."""
    model = _cusum_model(2.0, 6.0)
    assert _fired(model, [8.0] * 3)[0] == [0, 1, 2]  # fires on every sample while S >= h
    assert _fired(model, [5.0] * 3)[0] == [1, 2]
    assert _fired(model, [4.0] * 4)[0] == [2, 3]
    assert _fired(model, [2.5] * 14)[0] == [11, 12, 13]
    assert _fired(model, [2.0] * 50)[0] == []
    assert _fired(model, [1.9] * 50)[1].cusum == 0.0  # never below 0
    for seq in ([8.0] * 3, [5.0] * 3, [2.5] * 14):
        assert _fired(_stump(0.1), seq)[0][0] == 1  # the old rule: persist 2 grid samples over 0


def test_cusum_a_score_under_the_reference_takes_evidence_away_and_nan_resets():
    model = _cusum_model(2.0, 6.0)
    # 5, 1, 5, 3: S = 3, 2, 5, 6 -> a fall on the fourth sample (the persistence rule would restart at 1)
    fired, trig = _fired(model, [5.0, 1.0, 5.0, 3.0])
    assert fired == [3] and trig.cusum == pytest.approx(6.0) and trig.value == pytest.approx(0.0)
    assert _fired({**_stump(0.1), "threshold": 1.5}, [5.0, 1.0, 5.0, 3.0])[0] == [3]  # persist 2: samples 2, 3
    assert _fired({**_stump(0.1), "threshold": 3.5}, [5.0, 1.0, 5.0, 3.0])[0] == []
    # a NaN score is never a fall and resets S: 5, NaN, 5 -> 3, 0, 3; then 5 -> 6 fires
    fired, trig = _fired(model, [5.0, math.nan, 5.0, 5.0])
    assert fired == [3]
    fired, trig = _fired(model, [5.0, 5.0, math.nan])
    assert fired == [1] and trig.cusum == 0.0 and trig.fired_axis == "" and math.isnan(trig.value)
    # a sample that is not judged (warm-up) resets too
    assert _fired(model, [5.0, 5.0, 5.0, 5.0], cold=(1,))[0] == [3]


def test_the_old_model_file_decides_by_its_persistence_and_offline_equals_run_time():
    """A model file without a ``decision`` key (every file before session 8) decides by ``threshold`` and
    ``persist`` exactly as before; ``decision = "persist"`` is the same; the training script's offline
    :func:`decide` fires on the same grid samples as the run-time trigger for both rules."""
    rng = np.random.default_rng(11)
    seq = rng.normal(1.0, 2.0, size=400)
    seq[rng.integers(0, 400, size=12)] = math.nan
    cold = tuple(int(i) for i in rng.integers(0, 400, size=8))
    warm = np.array([i not in cold for i in range(seq.size)])
    old = _stump(0.1)  # threshold 0, persist 2, no decision key
    assert "decision" not in old
    old_fired = _fired(old, seq.tolist(), cold)[0]
    ok = np.where(warm & np.isfinite(seq), seq, -np.inf)
    assert old_fired == np.flatnonzero(runmin(ok, 2) > 0.0).tolist() and len(old_fired) > 20
    assert _fired({**old, "decision": "persist"}, seq.tolist(), cold)[0] == old_fired
    assert np.flatnonzero(decide(seq, warm, old)).tolist() == old_fired
    model = _cusum_model(2.0, 6.0)
    run_time = _fired(model, seq.tolist(), cold)[0]
    assert np.flatnonzero(decide(seq, warm, model)).tolist() == run_time and 0 < len(run_time) != len(old_fired)
    # the vectorised statistic is the sequential recursion
    s_seq, ref = 0.0, []
    for v, w in zip(seq, warm, strict=True):
        s_seq = max(0.0, s_seq + v - 2.0) if (w and math.isfinite(v)) else 0.0
        ref.append(s_seq)
    np.testing.assert_allclose(cusum(ok, 2.0), ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "breakage, message",
    [
        (lambda m: m.update(decision="sprt"), "decision"),
        (lambda m: m.pop("cusum_k"), "cusum_k"),
        (lambda m: m.update(cusum_k=float("nan")), "cusum_k"),
        (lambda m: m.update(cusum_k=True), "cusum_k"),
        (lambda m: m.update(cusum_k="2"), "cusum_k"),
        (lambda m: m.pop("cusum_h"), "cusum_h"),
        (lambda m: m.update(cusum_h=0.0), "cusum_h"),
        (lambda m: m.update(cusum_h=-1.0), "cusum_h"),
        (lambda m: m.update(cusum_h=float("inf")), "cusum_h"),
    ],
)
def test_a_broken_decision_is_refused_naming_what_is_wrong(breakage, message):
    model = _cusum_model(2.0, 6.0)
    validate_model(model)
    breakage(model)
    with pytest.raises(ConfigError, match=message):
        validate_model(model)
    with pytest.raises(ConfigError, match=message):
        LearnedTrigger(CFG, 0.01, model)


# -- synthetic gait: quiet, rate independent, a stumble fires -------------------------------------------


@pytest.mark.parametrize("rate", [100.0, 1000.0])
def test_no_trigger_on_periodic_gait(rate):
    """A minute of strongly one-sided, skewed 5 cm sway at 0.6 m/s (and a slow 0.3 m/s one): no trigger."""
    for speed, stride in ((0.6, 1.1), (0.3, 1.6)):
        trig = LearnedTrigger(CFG, 1.0 / rate)
        assert run(trig, synthetic_gait(rate, 60.0, stride_s=stride, speed_mps=speed)) == []


def _first_fire(model: dict | None, rate: float, at: float, step: float, axis: int) -> float | None:
    fired = run(
        LearnedTrigger(CFG, 1.0 / rate, model), synthetic_gait(rate, 10.0, step_at_s=at, step_mps=step, axis=axis)
    )
    return fired[0][0] if fired else None


def test_the_same_decision_at_100_and_1000_hz_on_synthetic_gait():
    """Stumbles of the torso at three phases of the stride: the packaged model decides the same at 100
    and 1000 Hz, and fires within one grid sample at both rates.  It fires on every backward one
    (0.5-0.6 m/s) within 0.15 s (0.11-0.13 s measured with Page's test on the log-odds, session 8;
    0.18-0.20 s with the 12-sample persistence before it: fails on the session-7 decision).  A
    torso-only *lateral* stumble, with the walker not following, is outside what it was fitted on (in
    the simulated falls the walker is pushed along): the model fires on three of the six at both rates,
    0.14-0.25 s after the step, never before it (the persistence rule: five, 0.17-0.27 s and once
    1.14 s after the step; the session-6 model: none).  The one stumble decided differently by the rates
    is that late one, 1.14 s after the step at 1000 Hz and not at 100 Hz (the gait has settled by then:
    not a detection of the stumble): stated, so that any other difference fails."""
    late_at_one_rate = {(1, 0.5, 8.6)}
    outcomes = []
    for axis, step in ((0, -0.5), (0, -0.6), (1, 0.5), (1, -0.5)):
        for at in (8.0, 8.3, 8.6):
            t100, t1000 = _first_fire(None, 100.0, at, step, axis), _first_fire(None, 1000.0, at, step, axis)
            outcomes.append((axis, step, at, t100, t1000))
            if (axis, step, at) in late_at_one_rate:
                assert (t100 is None) != (t1000 is None), outcomes[-1]
                assert (t100 or t1000 or 0.0) > at + 1.0, outcomes[-1]
            elif t100 is None or t1000 is None:
                assert t100 is None and t1000 is None, outcomes[-1]
            else:
                assert abs(t100 - t1000) <= 0.01 + 1e-9 and at <= t100, outcomes[-1]
                assert t100 <= at + (0.15 if axis == 0 else 0.3), outcomes[-1]
    assert all(o[3] is not None for o in outcomes if o[0] == 0), outcomes  # every backward stumble fires
    assert sum(o[3] is not None and o[4] is not None for o in outcomes if o[0] == 1) >= 3, outcomes


def _feature_rows(rate: float, stop_at_s: float | None) -> tuple[np.ndarray, np.ndarray]:
    feats = GridFeatures(CFG)
    t, xs = [], []
    for inp in synthetic_gait(rate, 10.0, stop_at_s=stop_at_s):
        if feats.update(inp):
            t.append(feats.t_s)
            xs.append(feats.x.copy())
    return np.array(t), np.array(xs)


def test_the_sway_features_see_the_stride_stop_that_its_prediction_does_not():
    """Issue 11 (forward falls): a fall stops the gait and its sway coasts out, the stride's prediction
    (the lateral velocity one stride earlier) does not.  On periodic 5 cm sway the sway features stay
    at the noise-free gait's 0 (below 3 mm/s, 0.011 for the log spread ratio); when the gait stops at
    8 s (speed and sway dying out with 0.6 s) the RMS of ``v_lat`` minus its stride prediction and the
    sway's deficit reach 0.088 / 0.113 m/s within 0.5 s (measured), at 100 and at 1000 Hz alike (point
    samples: within 1 mm/s).  The forward margin is the XCoM in the walker's frame, ``d + (v - u) /
    omega0`` with the XCoM trigger's pendulum length."""
    sway = [FEATURES.index(f) for f in ("e_lat_h", "e_lat_m", "sway_def_h", "sway_def_m")]
    peaks = {}
    for rate in (100.0, 1000.0):
        t, x = _feature_rows(rate, None)
        walk = t > 4.0
        assert np.abs(x[walk][:, sway]).max() < 0.003
        assert np.abs(x[walk, FEATURES.index("sway_ratio")]).max() < 0.02
        t, x = _feature_rows(rate, 8.0)
        after = (t > 8.0) & (t < 8.5)
        peaks[rate] = x[after][:, sway].max(axis=0)
        assert peaks[rate][1] > 0.05 and peaks[rate][2] > 0.05, (rate, peaks[rate])
        assert x[after, FEATURES.index("sway_ratio")].min() < -0.3
        omega0 = math.sqrt(9.81 / CFG.xcom_pendulum_length_m)
        d, v, u = (x[:, FEATURES.index(f)] for f in ("d_fwd", "v_fwd", "u_fwd"))
        np.testing.assert_allclose(x[:, FEATURES.index("vrel_fwd")], v - u, atol=1e-12)
        np.testing.assert_allclose(x[:, FEATURES.index("xi_fwd")], d + (v - u) / omega0, atol=1e-12)
    np.testing.assert_allclose(peaks[100.0], peaks[1000.0], atol=1e-3)


#: Tuning fall trials of seed 101 (indices into its 100 falls; in the model's training set) that the
#: model fitted at 100 Hz on the grid means detected at 100 Hz and missed at 1000 Hz, closed loop
#: (9 of the first 40 falls did so: indices 0, 7, 16, 17, 20, 25, 30, 32, 34).  The packaged model
#: decides the same on 8 of those 9 (7, ``steady_right``, is still detected at 100 Hz only); these
#: five are the test's.  The session-7 model (the sway features, the 0.5 s label) decides the same on
#: four of them and detects 16, ``stop_forward``, at 1000 Hz only (0.42 s after the onset): a known
#: disagreement, strict xfail (the test says so when it agrees again); still so with Page's test on the
#: log-odds (session 8: at 1000 Hz only, 0.39 s).
RATE_TRIALS = [0, 16, 20, 30, 34]
_RATE_KNOWN = {
    16: "session-7 model: pfall_101_0017_stop_forward detected at 1000 Hz only (0.42 s; session 8's CUSUM "
    "decision: 0.39 s), not at 100 Hz"
}


@pytest.mark.parametrize(
    "index",
    [
        pytest.param(i, marks=pytest.mark.xfail(strict=True, reason=_RATE_KNOWN[i])) if i in _RATE_KNOWN else i
        for i in RATE_TRIALS
    ],
)
def test_the_same_decision_at_100_and_1000_hz_on_tuning_falls(index):
    """Issue 11: the same decision at 100 and 1000 Hz, closed loop with the learned trigger, on tuning
    falls (to one second after the onset): no false trigger, detected at both rates or at neither,
    and when detected the trigger times within 0.15 s (measured with the session-8 decision: 0.02, -,
    0, 0.05, 0.01 s, latencies 0.23-0.45, 0.12, 0.13 s; the session-7 model with its persistence: 0, -,
    0, 0.05, 0.01 s; 16 is detected at 1000 Hz only, see :data:`RATE_TRIALS`; with the session-6 model
    0, 0.12, 0.01, -, 0 s, 30 missed at both)."""
    from sim.evaluation.runner import run_population_trial
    from sim.subjects import generate_population

    falls, _ = generate_population(100, 101, 0.0)
    sc = falls[index]
    assert sc.fall is not None
    sc = replace(sc, duration_s=round(sc.fall.onset_s + 1.0, 3))
    rows = [run_population_trial(sc, "learned", rate) for rate in (100.0, 1000.0)]
    assert [r["false_triggers"] for r in rows] == [0, 0], (sc.name, rows)
    detected = [r["detection_latency_s"] is not None for r in rows]
    assert detected[0] == detected[1], (sc.name, detected)
    if detected[0]:
        assert abs(rows[0]["triggered_at_s"] - rows[1]["triggered_at_s"]) <= 0.15, sc.name


def test_the_feature_pipeline_is_rate_independent_for_a_lateral_stumble():
    """The same with a one-tree model on the comb residual alone (r_lat > 0.15 m/s for 5 grid samples,
    the stride comb's own rule): a lateral stumble fires at 100 and 1000 Hz within one grid sample."""
    model = {**_stump(0.15), "persist": 5, "base": 0.0}
    model["trees"][0]["value"] = [0.0, -1.0, 1.0]
    for at in (8.0, 8.3, 8.6):
        t100, t1000 = _first_fire(model, 100.0, at, 0.4, 1), _first_fire(model, 1000.0, at, 0.4, 1)
        assert t100 is not None and t1000 is not None and abs(t100 - t1000) <= 0.01 + 1e-9, (at, t100, t1000)
        assert at < t100 <= at + 0.25


@pytest.mark.parametrize("session", [0, 1])
def test_the_features_carry_the_same_noise_at_100_and_1000_hz_on_tuning_sessions(session):
    """The noise-bearing features (the comb residual and its RMS, the model's most-used inputs) on the
    first 30 s of a tuning session (seed 101, tunnel off) at 1000 Hz against 100 Hz: the medians of
    ``|r_lat|`` and ``rms_lat`` at 1000 Hz are at least 0.62 of those at 100 Hz (measured with the
    point samples: 0.81 / 0.73 on the speed-changes session, 0.79 / 0.79 on the turns).  With the
    grid mean of the readings (ten at 1000 Hz, one at 100 Hz) they were 0.38 / 0.36 and 0.47 / 0.51:
    the same walk looked a third less noisy to the model at 1000 Hz.  What remains below 1 is the
    closed loop itself (the commanded velocity in the reading is smoother at 1000 Hz)."""
    from sim.subjects import generate_population

    _, sessions = generate_population(0, 101, 3.0)
    sc = replace(sessions[session], duration_s=30.0)
    med = {}
    for rate in (100.0, 1000.0):
        rep = replay(record((sc, rate)))
        x = rep.x[rep.warm]
        assert x.shape[0] > 2000  # 10 ms samples of the judged walk
        med[rate] = [float(np.median(np.abs(x[:, FEATURES.index(f)]))) for f in ("r_lat", "rms_lat")]
    ratios = [a / b for a, b in zip(med[1000.0], med[100.0], strict=True)]
    assert min(ratios) >= 0.62 and max(ratios) <= 1.2, (sc.name, ratios, med)


def test_nan_and_invalid_inputs_never_trigger_and_never_crash():
    trig = LearnedTrigger(CFG, 0.01)
    inputs = synthetic_gait(100.0, 20.0)
    bad = [np.full(2, np.nan), np.array([np.inf, 0.0]), np.array([0.0, -np.inf])]
    for k, inp in enumerate(inputs):
        if k % 3 == 0:
            inp = replace(inp, torso_reading_m=bad[k % len(bad)])
        if k % 7 == 0:
            inp = replace(inp, walker_heading_rad=math.nan)
        if k % 11 == 0:
            inp = replace(inp, walker_velocity_mps=(math.nan, 0.0, 0.0))
        if k % 13 == 0:
            inp = replace(inp, walker_position_m=None)
        assert trig.update(inp) is False
    # nothing valid at all: no grid sample, no decision
    trig = LearnedTrigger(CFG, 0.01)
    for inp in synthetic_gait(100.0, 5.0):
        assert trig.update(replace(inp, torso_reading_m=np.full(2, np.nan))) is False
    assert trig.features.comb.count == 0 and math.isnan(trig.score)
    # a non-finite feature row is not a fall, and restarts the persistence
    trig = LearnedTrigger(CFG, 0.01, _stump(-1.0))  # over its threshold on any finite row
    feats = trig.features
    fired = run(trig, synthetic_gait(100.0, 3.0))
    assert fired and trig.over >= trig.persist
    feats.x[:] = np.nan
    feats.update = lambda inp: True
    assert trig.update(synthetic_gait(100.0, 3.01)[-1]) is False and trig.over == 0


def test_training_refuses_validation_seeds(capsys):
    assert main(["--seeds", "9001", "101"]) == 2
    assert "refusing seeds [9001]" in capsys.readouterr().err
    assert main(["--seeds", "101"]) == 2  # the decision is chosen out of fold: two seeds at least


def test_export_matches_scikit_learn():
    """The JSON export scores exactly as scikit-learn (needs scikit-learn: the training extra)."""
    pytest.importorskip("sklearn")
    from sim.train_detector import _with_decision, fit_model

    rng = np.random.default_rng(0)
    x = rng.normal(size=(3000, len(FEATURES)))
    y = (x[:, 1] + 0.5 * x[:, 4] ** 2 > 1.0).astype(float)
    params = {"n_estimators": 20, "max_depth": 3, "learning_rate": 0.1, "min_samples_leaf": 20}
    model = fit_model(x, y, np.ones(y.size), "gbt", params)  # raises if the export differs by > 1e-9
    ens = TreeEnsemble(_with_decision(model, 0.0, 1))
    assert ens.scores(x[:10]).shape == (10,)
    json.dumps(model)  # serialisable
    logit = fit_model(x, y, np.ones(y.size), "logistic", {"C": 1.0})
    assert TreeEnsemble(_with_decision(logit, 0.0, 1)).score(x[0]) == pytest.approx(
        logit["intercept"] + float(np.dot(logit["coef"], (x[0] - logit["mean"]) / np.array(logit["scale"])))
    )


def test_the_model_path_is_inside_the_package():
    import walker_qp

    assert MODEL_PATH.parent == Path(walker_qp.__file__).parent / "data"
    assert WalkerConfig().trigger.kind == "learned"


def test_the_packaged_model_is_parsed_once_per_version_of_the_file(tmp_path):
    """A trial builds a trigger: the 200 trees are parsed once, not at every build; a changed file is
    parsed again, and a model handed in is the one used."""
    from walker_qp import learned

    a, b = LearnedTrigger(CFG, 0.01), LearnedTrigger(CFG, 0.01)
    assert a.ensemble is b.ensemble and a.model is b.model
    copy_path = tmp_path / "model.json"
    copy_path.write_text(learned.MODEL_PATH.read_text(encoding="utf-8"), encoding="utf-8")
    first = learned.packaged_model(copy_path)
    assert learned.packaged_model(copy_path)[1] is first[1]
    model = copy.deepcopy(first[0])
    model["threshold"] = first[0]["threshold"] + 1.0
    copy_path.write_text(json.dumps(model), encoding="utf-8")
    os.utime(copy_path, ns=(0, copy_path.stat().st_mtime_ns + 10**9))
    again = learned.packaged_model(copy_path)
    assert again[1] is not first[1] and again[0]["threshold"] == model["threshold"]
    own = LearnedTrigger(CFG, 0.01, model=model)
    assert own.threshold == model["threshold"] and own.ensemble is not a.ensemble


@pytest.mark.parametrize("rate", [100.0, 1000.0])
def test_a_slow_forward_fall_the_sway_shows_is_detected_and_caught(rate):
    """Issue 11 (a forward fall caught): ``pfall_101_0032_mid_turn_forward`` (a tuning fall, in the
    training set) was missed at both rates by the session-6 model, closed loop; the sway features
    and the 0.5 s fall label detect it at 100 and 1000 Hz (0.31 s after the onset, measured at both)
    and the support law catches the patient."""
    from sim.evaluation.runner import run_population_trial
    from sim.subjects import generate_population

    falls, _ = generate_population(100, 101, 0.0)
    sc = falls[31]
    assert sc.fall is not None and sc.name == "pfall_101_0032_mid_turn_forward"
    sc = replace(sc, duration_s=round(sc.fall.onset_s + 3.0, 3))
    row = run_population_trial(sc, "learned", rate)
    assert row["false_triggers"] == 0
    assert row["detection_latency_s"] is not None and row["detection_latency_s"] <= 0.4, row["detection_latency_s"]
    assert row["patient_caught"] and not row["patient_fell"]


def test_the_sway_features_two_rows_a_call_are_the_one_dimensional_reductions():
    """``GridFeatures._sway`` reduces the two windows of each quantity in one call (rows of a 2-D buffer,
    each along itself): the numbers of ``ndarray.mean`` / ``ndarray.std`` on each window alone, over
    histories of many scales, zeros among them, full and short, and a history array the comb's reset
    replaced."""
    gf = GridFeatures(TriggerConfig(kind="learned"))
    rng = np.random.default_rng(31)
    nh = gf.lag_h
    for trial in range(300):
        if trial == 150:
            gf.reset()  # a new history array under the cached view
        h = gf.comb.hist
        h[...] = rng.normal(rng.normal(0.0, 0.1), 10.0 ** rng.uniform(-4.0, 1.0), h.shape)
        h[rng.random(h.shape[0]) < 0.05, 1] = 0.0
        m = int(rng.integers(1, h.shape[0] + 1)) if trial % 3 == 0 else h.shape[0]
        p = int(rng.integers(1, 160))
        assert gf._sway(m, p) == sway_reference(h, m, p, gf.lag_mid, nh), (trial, m, p)
