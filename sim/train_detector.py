"""Fit the learned fall detector on the TUNING population: ``python -m sim.train_detector``.

``trigger.kind = "learned"`` (:mod:`walker_qp.learned`).  Steps, each in one function:

1. :func:`record` -- every trial of the tuning population (``sim.subjects.TUNING_SEEDS``;
   validation seeds are refused) is run closed loop with the tunnel off (``trigger.kind =
   "none"``: until a first trigger the loop is the same with any trigger) at each control
   rate of ``--rates`` (100 and 1000 Hz by default: the closed loop differs a little with
   the rate, and the model must decide the same at every rate), and the controller's own
   trigger inputs of every cycle are recorded (cached as ``.npz``, with the commit).
2. :func:`replay` -- the recordings are fed to :class:`walker_qp.learned.GridFeatures`,
   the run-time feature code itself, so training and run time see the same features.
3. :func:`labels` -- a grid sample is a *fall* (1) from the onset to ``onset + --label-s``
   (and before the patient fell), *walking* (0) before the onset and in every no-fall
   session; later samples are left out.  Only samples the trigger judges (warmed up) count.
4. :func:`fit_model` -- a gradient-boosted ensemble of shallow trees (scikit-learn, in this
   script only; or ``--model logistic``), the scene mirrored left-right as augmentation.
5. :func:`choose_decision` -- the threshold and the persistence (grid samples) are chosen on
   *out-of-fold* scores (leave one tuning seed out, at every rate together) so that the false
   triggers over the tuning walking (every rate pooled) stay within ``--budget-per-hour``,
   maximising the tuning falls detected; the out-of-fold figures per rate and the agreement
   of the rates' decisions (:func:`rate_agreement`) are reported beside them.
6. The model is refitted on every tuning seed and written as JSON with its provenance
   (seeds, rates, features, fit date, the out-of-fold tuning figures): figures from the
   tuning set, not results.  Validation is ``python -m sim.evaluate --trigger learned``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.scenario import Scenario
from sim.tune_trigger import closed_loop_inputs
from walker_qp.config import TriggerConfig
from walker_qp.learned import DECISIONS, FEATURES, LATERAL_ODD, SCHEMA, GridFeatures, TreeEnsemble
from walker_qp.triggers import TriggerInputs

#: Columns of a recording's ``inputs``.
COLUMNS = ("t", "reading_x", "reading_y", "walker_x", "walker_y", "heading", "u_fwd", "u_lat", "u_yaw")
#: Two detections closer than this are one event (a trigger holds the walker for longer) [s].
EVENT_GAP_S = 2.0
#: Persistences tried [grid samples].
PERSISTS = (1, 2, 3, 5, 8, 12, 16, 20)
#: References tried by the CUSUM decision (``--decision cusum``) [log-odds]: -1 to 5 in steps of 0.25.
CUSUM_KS = tuple(0.25 * i for i in range(-4, 21))
#: Decision intervals tried by the CUSUM decision [log-odds x grid samples]: 0.2 to 200, 241 log-spaced.
CUSUM_HS = tuple(float(v) for v in np.geomspace(0.2, 200.0, 241))
#: False-alarm budgets whose out-of-fold trade-off is reported beside the chosen one [per hour].
TRADEOFF_BUDGETS = (1.0, 5.0, 10.0, 30.0, 80.0)


def record(job: tuple[Scenario, float]) -> dict[str, Any]:
    """One trial closed loop with the tunnel off; the trigger inputs of every cycle (:data:`COLUMNS`).

    A NaN reading is the controller's own (the force invalid).  ``walking``: the patient's path
    moves this cycle (the evaluator's exposure for a false-trigger rate).
    """
    sc, rate = job
    inputs, walking, backend, dt_s = closed_loop_inputs(sc, rate)
    st = backend.world.patient.state
    return {
        "name": sc.name,
        "onset": math.nan if sc.fall is None else float(sc.fall.onset_s),
        "direction": "" if sc.fall is None else str(sc.fall.direction),
        "fell_at": float(st.outcome_time_s) if st.outcome == "fell" else math.nan,
        "dt_s": float(dt_s),
        "inputs": inputs,
        "walking": walking,
    }


def record_population(
    seed: int, n_falls: int, nofall_min: float, rate_hz: float, jobs: int, cache: Path | None
) -> list[dict[str, Any]]:
    """The recordings of one tuning seed (read from ``cache`` when there, else run and stored)."""
    from sim.subjects import TUNING_SEEDS, generate_population

    if seed not in TUNING_SEEDS:
        raise ValueError(f"seed {seed} is not a tuning seed {TUNING_SEEDS}: never train on validation seeds")
    path = None if cache is None else cache / f"rec_{seed}_{n_falls}_{nofall_min:g}_{rate_hz:g}.npz"
    if path is not None and path.exists():
        recs, commit = _load(path)
        head = _git_commit()
        if commit != head:
            print(
                f"{path.name}: recorded at commit {commit}, the work tree is {head} (delete it to re-record "
                "if the closed loop changed since)",
                file=sys.stderr,
            )
        return recs
    falls, sessions = generate_population(n_falls, seed, nofall_min)
    work = [(sc, rate_hz) for sc in falls + sessions]
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs) as ex:
            recs = list(ex.map(record, work, chunksize=1))
    else:
        recs = [record(j) for j in work]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        _save(path, recs)
    return recs


def _save(path: Path, recs: list[dict[str, Any]]) -> None:
    arrays: dict[str, Any] = {}
    meta = []
    for i, r in enumerate(recs):
        arrays[f"inputs_{i}"] = r["inputs"]
        arrays[f"walking_{i}"] = r["walking"]
        meta.append({k: r[k] for k in ("name", "onset", "direction", "fell_at", "dt_s")})
    arrays["meta"] = np.array(json.dumps(meta))
    arrays["commit"] = np.array(_git_commit())
    np.savez_compressed(path, **arrays)


def _load(path: Path) -> tuple[list[dict[str, Any]], str]:
    """The recordings of a cache file and the commit they were recorded at ("unknown" if not stored)."""
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        commit = str(z["commit"]) if "commit" in z.files else "unknown"
        recs = [{**m, "inputs": z[f"inputs_{i}"], "walking": z[f"walking_{i}"]} for i, m in enumerate(meta)]
        return recs, commit


_Z2 = np.zeros(2)


def recorded_inputs(row: np.ndarray, dt_s: float) -> TriggerInputs:
    """One recorded cycle as the trigger sees it (the raw reading, the odometry, the commanded twist)."""
    return TriggerInputs(
        float(row[0]),
        dt_s,
        _Z2,
        _Z2,
        _Z2,
        0.0,
        0.0,
        (float(row[6]), float(row[7]), float(row[8])),
        torso_reading_m=row[1:3],
        walker_heading_rad=float(row[5]),
        walker_position_m=row[3:5],
    )


@dataclass
class Replay:
    """The grid samples of one recording: time, feature rows, warm (judged) flag, walking flag."""

    t: np.ndarray
    x: np.ndarray
    warm: np.ndarray
    walking: np.ndarray


def replay(rec: dict[str, Any], cfg: TriggerConfig | None = None) -> Replay:
    """Feed a recording through :class:`GridFeatures` (the run-time code); one row per grid sample."""
    feats = GridFeatures(cfg or TriggerConfig())
    t, xs, warm, walk = [], [], [], []
    for row, walking in zip(rec["inputs"], rec["walking"], strict=True):
        if feats.update(recorded_inputs(row, rec["dt_s"])):
            t.append(feats.t_s)
            xs.append(feats.x.copy())
            warm.append(feats.warm)
            walk.append(bool(walking))
    return Replay(np.array(t), np.array(xs).reshape(-1, len(FEATURES)), np.array(warm), np.array(walk))


def replay_all(recs: list[dict[str, Any]], jobs: int = 1) -> list[Replay]:
    """:func:`replay` of every recording (``jobs`` > 1: in parallel processes), the default trigger config."""
    if jobs <= 1:
        return [replay(r) for r in recs]
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(jobs) as ex:
        return list(ex.map(replay, recs, chunksize=4))


def feature_tag() -> str:
    """A digest of the feature list, the feature code as imported (:class:`GridFeatures`' compiled
    methods) and its module constants: a replay cached under another tag was computed by other
    feature code and is not reused (the source file on disk may have changed since the import)."""
    import marshal

    from walker_qp import learned

    parts = [json.dumps([FEATURES, learned.LONG_WINDOW_S, learned.Z_FLOOR_MPS, learned.MID_WINDOW_S]).encode()]
    for _, member in sorted(vars(GridFeatures).items()):
        fn = member.fget if isinstance(member, property) else member
        code = getattr(fn, "__code__", None)
        if code is not None:
            parts.append(marshal.dumps(code))
    return hashlib.sha256(b"".join(parts)).hexdigest()[:8]


def cached_replays(
    recs: list[dict[str, Any]], jobs: int, cache: Path | None, key: tuple[int, int, float, float]
) -> list[Replay]:
    """:func:`replay_all`, kept in ``cache`` beside the recordings (keyed by :func:`feature_tag` too)."""
    if cache is None:
        return replay_all(recs, jobs)
    tag = feature_tag()
    path = cache / f"rep_{key[0]}_{key[1]}_{key[2]:g}_{key[3]:g}_{tag}.npz"
    if path.exists():
        with np.load(path) as z:
            n = int(z["n"])
            return [Replay(z[f"t_{i}"], z[f"x_{i}"], z[f"warm_{i}"], z[f"walk_{i}"]) for i in range(n)]
    reps = replay_all(recs, jobs)
    arrays: dict[str, Any] = {"n": np.array(len(reps))}
    for i, r in enumerate(reps):
        arrays.update({f"t_{i}": r.t, f"x_{i}": r.x, f"warm_{i}": r.warm, f"walk_{i}": r.walking})
    np.savez(path, **arrays)
    return reps


def labels(rec: dict[str, Any], rep: Replay, label_s: float) -> np.ndarray:
    """Per grid sample: 1 a fall (onset to onset + ``label_s``, before the patient fell), 0 walking before
    the onset or in a no-fall session, -1 left out (later, or not judged)."""
    y = np.full(rep.t.shape, -1, dtype=np.int64)
    onset = rec["onset"]
    if math.isnan(onset):
        y[:] = 0
    else:
        end = onset + label_s
        if not math.isnan(rec["fell_at"]):
            end = min(end, rec["fell_at"])
        y[rep.t < onset] = 0
        y[(rep.t >= onset) & (rep.t < end)] = 1
    y[~rep.warm] = -1
    return y


def mirror(x: np.ndarray) -> np.ndarray:
    """The same rows with the scene mirrored left-right (the lateral features' signs flipped)."""
    m = x.copy()
    for name in LATERAL_ODD:
        m[:, FEATURES.index(name)] *= -1.0
    return m


def side_step_mask(sc: Scenario, t: np.ndarray) -> np.ndarray:
    """Per time ``t`` [s]: the scenario's path is side stepping then, a ``side_step`` segment or a ``stop``
    next to one (the pauses of a side-step series; the patient follows the segments in time)."""
    kinds = [g.kind for g in sc.segments]
    side = [
        k == "side_step" or (k == "stop" and "side_step" in kinds[max(0, i - 1) : i + 2]) for i, k in enumerate(kinds)
    ]
    ends = np.cumsum([g.duration_s for g in sc.segments])
    i = np.searchsorted(ends, t, side="right")
    out: np.ndarray = np.concatenate([side, [False]])[i]
    return out


def training_set(
    recs: list[dict[str, Any]],
    reps: list[Replay],
    label_s: float,
    neg_every: int,
    forward_weight: float = 1.0,
    neg_weights: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows, labels and weights: every fall sample, every ``neg_every``-th walking sample (weight
    ``neg_every``, times ``neg_weights`` of its recording's sample when given), each also mirrored; a
    forward fall's samples weigh ``forward_weight`` times a sample of another direction's (the weakest
    class, issue 11), the falls together a tenth of the walking's total weight."""
    xs, ys, ws = [], [], []
    for j, (r, rep) in enumerate(zip(recs, reps, strict=True)):
        y = labels(r, rep, label_s)
        pos = np.flatnonzero(y == 1)
        neg = np.flatnonzero(y == 0)[::neg_every]
        xs += [rep.x[pos], rep.x[neg]]
        ys += [np.ones(pos.size), np.zeros(neg.size)]
        ws += [
            np.full(pos.size, forward_weight if r["direction"] == "forward" else 1.0),
            float(neg_every) * (np.ones(neg.size) if neg_weights is None else neg_weights[j][neg]),
        ]
    x, y, w = np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)
    x, y, w = np.concatenate([x, mirror(x)]), np.concatenate([y, y]), np.concatenate([w, w])
    pos = y == 1
    if pos.any():
        w[pos] *= 0.1 * w[~pos].sum() / w[pos].sum()
    return x, y, w


def fit_model(x: np.ndarray, y: np.ndarray, w: np.ndarray, kind: str, params: dict[str, Any]) -> dict[str, Any]:
    """Fit with scikit-learn (this script only) and export to the JSON form :class:`TreeEnsemble` reads."""
    if kind == "logistic":
        from sklearn.linear_model import LogisticRegression

        mean, scale = x.mean(axis=0), x.std(axis=0)
        scale[scale <= 0.0] = 1.0
        lr = LogisticRegression(C=params.get("C", 1.0), max_iter=2000)
        lr.fit((x - mean) / scale, y, sample_weight=w)
        return {
            "kind": "logistic",
            "mean": mean.tolist(),
            "scale": scale.tolist(),
            "coef": lr.coef_[0].tolist(),
            "intercept": float(lr.intercept_[0]),
        }
    from sklearn.ensemble import HistGradientBoostingClassifier

    clf = HistGradientBoostingClassifier(
        max_iter=params["n_estimators"],
        max_depth=params["max_depth"],
        learning_rate=params["learning_rate"],
        min_samples_leaf=params["min_samples_leaf"],
        l2_regularization=params.get("l2_regularization", 1.0),
        early_stopping=False,
        random_state=0,
    )
    clf.fit(x, y, sample_weight=w)
    trees = []
    for (pred,) in clf._predictors:  # one tree per iteration (binary); leaf values already shrunk
        nd = pred.nodes
        trees.append(
            {
                "depth": int(nd["depth"].max()),
                "feature": [-1 if leaf else int(f) for f, leaf in zip(nd["feature_idx"], nd["is_leaf"], strict=True)],
                "threshold": [float(v) for v in nd["num_threshold"]],
                "left": [int(c) for c in nd["left"]],
                "right": [int(c) for c in nd["right"]],
                "value": [float(v) for v in nd["value"]],
            }
        )
    base = float(np.ravel(clf._baseline_prediction)[0])
    model = {"kind": "gbt", "compare": "float64", "learning_rate": 1.0, "base": base, "trees": trees}
    # the export must compute scikit-learn's own scores
    check = _with_decision(model, 0.0, 1)
    sub = x[:: max(1, x.shape[0] // 5000)]
    err = float(np.max(np.abs(TreeEnsemble(check).scores(sub) - clf.decision_function(sub))))
    if err > 1e-9:
        raise RuntimeError(f"the exported trees differ from scikit-learn's by {err}")
    return model


def _with_decision(model: dict[str, Any], threshold: float, persist: int) -> dict[str, Any]:
    return {
        "schema": SCHEMA,
        "features": list(FEATURES),
        "threshold": threshold,
        "persist": persist,
        "provenance": {"seeds": ["check"]},
        **model,
    }


def runmin(s: np.ndarray, k: int) -> np.ndarray:
    """The minimum of the last ``k`` samples (fewer at the start): over a threshold for ``k`` samples."""
    out = s.copy()
    for j in range(1, k):
        out[j:] = np.minimum(out[j:], s[:-j])
        out[:j] = -np.inf
    return out


def cusum(s: np.ndarray, k: float) -> np.ndarray:
    """Page's CUSUM of the scores ``s`` over the reference ``k`` (the run-time rule's statistic, vectorised):
    ``S_n = max(0, S_{n-1} + s_n - k)``, and ``S_n = 0`` where ``s_n`` is not finite (a sample not
    judged, or a feature row that is not finite: the state is reset).

    Within a run of finite samples ``S_n = C_n - min(0, min_{j <= n} C_j)``, ``C`` the cumulative sum
    of the increments (Lindley's recursion); equal to the sequential form to rounding (1e-12 here).
    """
    out = np.zeros(s.shape)
    bad = np.flatnonzero(~np.isfinite(s))
    inc = np.where(np.isfinite(s), s, 0.0) - k
    starts = np.concatenate(([0], bad + 1))
    ends = np.concatenate((bad, [s.size]))
    for a, b in zip(starts, ends, strict=True):
        if b > a:
            c = np.cumsum(inc[a:b])
            out[a:b] = c - np.minimum(np.minimum.accumulate(c), 0.0)
    return out


def decide(score: np.ndarray, warm: np.ndarray, decision: dict[str, Any]) -> np.ndarray:
    """Per grid sample: the run-time rule (:class:`walker_qp.learned.LearnedTrigger`) declares a fall.

    ``decision`` holds the model file's decision keys: ``decision = "persist"`` (the default, and
    every model file before session 8): the score over ``threshold`` for ``persist`` samples in a row;
    ``decision = "cusum"``: Page's test on the log-odds, :func:`cusum` with ``cusum_k``, at or over
    ``cusum_h``.  A sample not judged (not warm) or a score that is not
    finite is never a fall and resets the state.
    """
    ok = np.where(warm & np.isfinite(score), score, -np.inf)
    if decision.get("decision", "persist") == "cusum":
        s = cusum(ok, float(decision["cusum_k"]))
        over: np.ndarray = s >= float(decision["cusum_h"])
        return over
    return runmin(ok, int(decision["persist"])) > float(decision["threshold"])


def events(t: np.ndarray, over: np.ndarray) -> list[float]:
    """Times of the rising edges of ``over``, merged within :data:`EVENT_GAP_S`."""
    edge = np.flatnonzero(over & ~np.concatenate(([False], over[:-1])))
    out: list[float] = []
    for k in edge:
        if not out or t[k] - out[-1] > EVENT_GAP_S:
            out.append(float(t[k]))
    return out


def trial_outcome(
    rec: dict[str, Any], rep: Replay, score: np.ndarray, decision: dict[str, Any]
) -> tuple[int, float | None]:
    """One trial offline, one decision (:func:`decide`): (false triggers, latency of the detection [s] or None).

    False: the events of a no-fall session, and those of a fall trial before its onset; the
    detection: the first event at or after the onset and not after the patient fell (a trigger
    held since before the onset is a false one).
    """
    ev = events(rep.t, decide(score, rep.warm, decision))
    onset = rec["onset"]
    if math.isnan(onset):
        return len(ev), None
    fell = rec["fell_at"]
    hit = [e for e in ev if e >= onset and (math.isnan(fell) or e <= fell)]
    return sum(1 for e in ev if e < onset), (hit[0] - onset if hit else None)


def figures(
    recs: list[dict[str, Any]], reps: list[Replay], scores: list[np.ndarray], decision: dict[str, Any]
) -> dict[str, Any]:
    """False triggers per hour of walking, falls detected (by direction), latency: offline, one decision."""
    hours = sum(float(r["walking"][: _onset_index(r)].sum()) * r["dt_s"] for r in recs) / 3600.0
    false, lat, det, n = 0, [], {}, {}  # type: tuple[int, list[float], dict[str, int], dict[str, int]]
    for r, rep, s in zip(recs, reps, scores, strict=True):
        f, latency = trial_outcome(r, rep, s, decision)
        false += f
        if math.isnan(r["onset"]):
            continue
        d = r["direction"]
        n[d] = n.get(d, 0) + 1
        if latency is not None:
            det[d] = det.get(d, 0) + 1
            lat.append(latency)
    falls = sum(n.values())
    return {
        "walking_h": round(hours, 3),
        "false_triggers": false,
        "false_triggers_per_hour": round(false / hours, 2) if hours else None,
        "falls": falls,
        "detected": len(lat),
        "sensitivity": round(len(lat) / falls, 3) if falls else None,
        "detected_by_direction": {d: f"{det.get(d, 0)}/{n[d]}" for d in sorted(n)},
        "latency_s_p50": round(float(np.percentile(lat, 50)), 3) if lat else None,
        "latency_s_p95": round(float(np.percentile(lat, 95)), 3) if lat else None,
    }


def rate_agreement(
    groups: dict[float, tuple[list[dict[str, Any]], list[Replay], list[np.ndarray]]], decision: dict[str, Any]
) -> dict[str, Any]:
    """The same decision at every rate: over the trials recorded at all of ``groups``' rates, a fall
    detected at all or at none, a trial with a false trigger at all or at none (counted apart)."""
    out: dict[str, dict[str, tuple[bool, bool]]] = {}
    for rate, (recs, reps, scores) in groups.items():
        out[f"{rate:g}"] = {
            r["name"]: ((o := trial_outcome(r, rep, s, decision))[1] is not None, o[0] > 0)
            for r, rep, s in zip(recs, reps, scores, strict=True)
        }
    names = set.intersection(*(set(v) for v in out.values())) if out else set()
    falls = sorted(n for n in names if not math.isnan(_onset_of(groups, n)))
    same_det = sum(1 for n in falls if len({v[n][0] for v in out.values()}) == 1)
    same_false = sum(1 for n in names if len({v[n][1] for v in out.values()}) == 1)
    return {
        "rates_hz": sorted(groups),
        "falls_same_detection": f"{same_det}/{len(falls)}",
        "trials_same_false_trigger": f"{same_false}/{len(names)}",
        "falls_differing": [n for n in falls if len({v[n][0] for v in out.values()}) != 1],
    }


def _onset_of(groups: dict[float, tuple[list[dict[str, Any]], list[Replay], list[np.ndarray]]], name: str) -> float:
    for recs, _, _ in groups.values():
        for r in recs:
            if r["name"] == name:
                return float(r["onset"])
    return math.nan


def _onset_index(rec: dict[str, Any]) -> int:
    if math.isnan(rec["onset"]):
        return len(rec["walking"])
    return int(np.searchsorted(rec["inputs"][:, 0], rec["onset"]))


def choose_decision(
    recs: list[dict[str, Any]],
    reps: list[Replay],
    scores: list[np.ndarray],
    budget_per_hour: float,
    persists: tuple[int, ...],
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The persistence rule's decision keys (``threshold``, ``persist``) that detect the most tuning
    falls with at most ``budget_per_hour`` false triggers per hour of tuning walking (ties: the lower
    latency p95), and their figures."""
    allv = np.concatenate([s[np.isfinite(s)] for s in scores])
    grid = np.unique(np.quantile(allv, np.linspace(0.90, 1.0, 401)))
    best: tuple[dict[str, Any], dict[str, Any]] | None = None
    for k in persists:

        def rule(i: int, k: int = k) -> dict[str, Any]:
            return {"decision": "persist", "threshold": float(grid[i]), "persist": k}

        dec = rule(_bisect_budget(recs, reps, scores, budget_per_hour, rule, grid.size))
        fig = figures(recs, reps, scores, dec)
        if fig["false_triggers_per_hour"] > budget_per_hour:
            continue
        key = (fig["detected"], -(fig["latency_s_p95"] or math.inf))
        if best is None or key > (best[1]["detected"], -(best[1]["latency_s_p95"] or math.inf)):
            best = (dec, fig)
    if best is None:
        raise RuntimeError("no threshold meets the budget")
    return best


def _bisect_budget(
    recs: list[dict[str, Any]],
    reps: list[Replay],
    scores: list[np.ndarray],
    budget_per_hour: float,
    rule: Any,
    n: int,
) -> int:
    """The smallest index ``i`` of a grid of ``n`` ever stricter decisions ``rule(i)`` whose false triggers
    are within the budget (the last one, ``n - 1``, if none is)."""
    lo, hi = 0, n - 1  # false triggers fall as the decision gets stricter: bisect the budget
    while lo < hi:
        mid = (lo + hi) // 2
        if figures(recs, reps, scores, rule(mid))["false_triggers_per_hour"] <= budget_per_hour:
            hi = mid
        else:
            lo = mid + 1
    return lo


def choose_cusum(
    recs: list[dict[str, Any]],
    reps: list[Replay],
    scores: list[np.ndarray],
    budget_per_hour: float,
    ks: tuple[float, ...],
    min_detected: int,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Page's test on the log-odds (``decision = "cusum"``): for each reference ``k`` of ``ks`` the smallest
    decision interval ``h`` (:data:`CUSUM_HS`) with at most ``budget_per_hour`` false triggers per hour of
    tuning walking; of those that detect at least ``min_detected`` tuning falls (the persistence rule's
    count on the same scores), the lowest latency p95, then p50 (if none does: the most falls detected)."""
    best: tuple[tuple[Any, ...], dict[str, Any], dict[str, Any]] | None = None
    for k in ks:

        def rule(i: int, k: float = k) -> dict[str, Any]:
            return {"decision": "cusum", "cusum_k": float(k), "cusum_h": CUSUM_HS[i]}

        dec = rule(_bisect_budget(recs, reps, scores, budget_per_hour, rule, len(CUSUM_HS)))
        fig = figures(recs, reps, scores, dec)
        if fig["false_triggers_per_hour"] > budget_per_hour or not fig["detected"]:
            continue
        met = fig["detected"] >= min_detected
        key = (
            (met, -fig["latency_s_p95"], -fig["latency_s_p50"])
            if met
            else (met, fig["detected"], -fig["latency_s_p95"])
        )
        if best is None or key > best[0]:
            best = (key, dec, fig)
    if best is None:
        raise RuntimeError("no CUSUM decision meets the budget")
    return best[1], best[2]


def cusum_tradeoff(
    recs: list[dict[str, Any]], reps: list[Replay], scores: list[np.ndarray], budget_per_hour: float, k: float
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The chosen reference ``k`` with the smallest decision interval within another budget (the trade-off table)."""

    def rule(i: int) -> dict[str, Any]:
        return {"decision": "cusum", "cusum_k": k, "cusum_h": CUSUM_HS[i]}

    dec = rule(_bisect_budget(recs, reps, scores, budget_per_hour, rule, len(CUSUM_HS)))
    fig = figures(recs, reps, scores, dec)
    if fig["false_triggers_per_hour"] > budget_per_hour:
        raise RuntimeError("no decision interval meets the budget")
    return dec, fig


def _git_commit() -> str:
    """HEAD, with ``-dirty`` when the work tree has uncommitted changes."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
        return head + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


Group = tuple[int, float]  # (tuning seed, control rate [Hz]) of one population's recordings


def main(argv: list[str] | None = None) -> int:
    from sim.subjects import TUNING_SEEDS

    p = argparse.ArgumentParser(prog="python -m sim.train_detector", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="*", default=list(TUNING_SEEDS), help="tuning seeds (>= 2)")
    p.add_argument("--population", type=int, default=100, help="fall trials per tuning seed")
    p.add_argument("--rates", type=float, nargs="+", default=[100.0, 1000.0], help="control rates recorded [Hz]")
    p.add_argument(
        "--nofall-min",
        type=float,
        nargs="+",
        default=[60.0],
        help="minutes of no-fall walking per tuning seed: one value, or one per rate",
    )
    p.add_argument(
        "--rate-seeds",
        action="append",
        default=[],
        metavar="RATE=SEED,SEED",
        help="record this rate on these seeds only (default: every seed at every rate)",
    )
    p.add_argument("--label-s", type=float, default=0.3, help="a fall sample: onset to onset + this [s]")
    p.add_argument("--neg-every", type=int, default=10, help="keep every n-th walking sample (weight n)")
    p.add_argument(
        "--forward-weight",
        type=float,
        default=1.0,
        help="weight of a forward fall's samples against another direction's",
    )
    p.add_argument(
        "--side-step-weight",
        type=float,
        default=1.0,
        help="weight of a walking sample while the path side-steps (a side_step segment or a stop next to one)",
    )
    p.add_argument("--oof-out", type=Path, default=None, help="write the out-of-fold scores here (.npz)")
    p.add_argument("--model", choices=("gbt", "logistic"), default="gbt")
    p.add_argument("--trees", type=int, default=200, help="boosting iterations (one tree each)")
    p.add_argument("--depth", type=int, default=4, help="largest tree depth")
    p.add_argument("--budget-per-hour", type=float, default=1.0, help="false triggers per hour of tuning walking")
    p.add_argument(
        "--decision",
        choices=DECISIONS,
        default="persist",
        help="persist: the score over a threshold for a number of grid samples (most falls detected); cusum: "
        "Page's test on the log-odds (at least the persistence rule's falls detected, the lowest latency p95)",
    )
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--cache", type=Path, default=None, help="directory for the recordings (.npz)")
    p.add_argument("--out", type=Path, default=None, help="write the model JSON here")
    args = p.parse_args(argv)
    bad = sorted(set(args.seeds) - set(TUNING_SEEDS))
    if bad:
        print(f"refusing seeds {bad}: only the tuning seeds {list(TUNING_SEEDS)} may be trained on", file=sys.stderr)
        return 2
    if len(args.seeds) < 2:
        print("need at least two tuning seeds (the decision is chosen out of fold)", file=sys.stderr)
        return 2
    if len(args.nofall_min) not in (1, len(args.rates)):
        print("--nofall-min: one value, or one per rate", file=sys.stderr)
        return 2
    minutes = args.nofall_min * len(args.rates) if len(args.nofall_min) == 1 else args.nofall_min
    nofall = dict(zip(args.rates, minutes, strict=True))
    only: dict[float, set[int]] = {}
    for spec in args.rate_seeds:
        rate_s, _, seeds_s = spec.partition("=")
        only[float(rate_s)] = {int(v) for v in seeds_s.split(",") if v}
    if not set(only) <= set(args.rates) or any(not v <= set(args.seeds) for v in only.values()):
        print("--rate-seeds: a rate of --rates and seeds of --seeds", file=sys.stderr)
        return 2
    groups: list[Group] = [(s, r) for s in args.seeds for r in args.rates if s in only.get(r, {s})]
    recs = {g: record_population(g[0], args.population, nofall[g[1]], g[1], args.jobs, args.cache) for g in groups}
    reps = {
        g: cached_replays(recs[g], args.jobs, args.cache, (g[0], args.population, nofall[g[1]], g[1])) for g in groups
    }
    neg_w: dict[Group, list[np.ndarray] | None] = {g: None for g in groups}
    if args.side_step_weight != 1.0:
        from sim.subjects import generate_population

        scen: dict[str, Scenario] = {}
        for s in args.seeds:
            f_sc, n_sc = generate_population(args.population, s, max(nofall.values()))
            scen.update({sc.name: sc for sc in f_sc + n_sc})
        neg_w = {
            g: [
                np.where(side_step_mask(scen[r["name"]], rep.t), args.side_step_weight, 1.0)
                for r, rep in zip(recs[g], reps[g], strict=True)
            ]
            for g in groups
        }

    def weights(keep: list[Group]) -> list[np.ndarray] | None:
        if args.side_step_weight == 1.0:
            return None
        return [w for g in keep for w in neg_w[g] or []]

    params = {
        "n_estimators": args.trees,
        "max_depth": args.depth,
        "learning_rate": 0.1,
        "min_samples_leaf": 50,
        "l2_regularization": 1.0,
        "C": 1.0,
    }
    # out of fold: each seed (at every rate) scored by a model fitted on the other seeds (at every rate)
    oof: dict[Group, list[np.ndarray]] = {}
    for s in args.seeds:
        rest = [g for g in groups if g[0] != s]
        x, y, w = training_set(
            [r for g in rest for r in recs[g]],
            [r for g in rest for r in reps[g]],
            args.label_s,
            args.neg_every,
            args.forward_weight,
            weights(rest),
        )
        ens = TreeEnsemble(_with_decision(fit_model(x, y, w, args.model, params), 0.0, 1))
        for g in groups:
            if g[0] == s:
                oof[g] = [ens.scores(rep.x) for rep in reps[g]]

    def pooled(keep: list[Group]) -> tuple[list[dict[str, Any]], list[Replay], list[np.ndarray]]:
        return [r for g in keep for r in recs[g]], [r for g in keep for r in reps[g]], [c for g in keep for c in oof[g]]

    all_recs, all_reps, all_oof = pooled(groups)
    # the persistence rule (always chosen: its keys are in every model file, and it is the reference of cusum)
    persist_dec, persist_fig = choose_decision(all_recs, all_reps, all_oof, args.budget_per_hour, PERSISTS)
    dec, fig = persist_dec, persist_fig
    if args.decision == "cusum":
        dec, fig = choose_cusum(
            all_recs, all_reps, all_oof, args.budget_per_hour, CUSUM_KS, int(persist_fig["detected"])
        )
    th, persist = float(persist_dec["threshold"]), int(persist_dec["persist"])
    per_seed = {str(s): figures(*pooled([g for g in groups if g[0] == s]), dec) for s in args.seeds}
    per_rate = {f"{r:g}": figures(*pooled([g for g in groups if g[1] == r]), dec) for r in args.rates}
    per_group = {f"{g[0]} at {g[1]:g} Hz": figures(*pooled([g]), dec) for g in groups}
    agreement = rate_agreement({r: pooled([g for g in groups if g[1] == r]) for r in args.rates}, dec)
    tradeoff = []  # what a looser budget would buy (out of fold, tuning)
    for budget in sorted({*TRADEOFF_BUDGETS, args.budget_per_hour}):
        try:
            if args.decision == "cusum":
                b_dec, b_fig = cusum_tradeoff(all_recs, all_reps, all_oof, budget, float(dec["cusum_k"]))
            else:
                b_dec, b_fig = choose_decision(all_recs, all_reps, all_oof, budget, PERSISTS)
        except RuntimeError:
            continue
        shown = {k: round(v, 4) if isinstance(v, float) else v for k, v in b_dec.items() if k != "decision"}
        tradeoff.append({"budget_per_hour": budget, **shown, **b_fig})
    if args.oof_out is not None:
        arrays: dict[str, Any] = {f"{g[0]}_{g[1]:g}_{i}": c for g in groups for i, c in enumerate(oof[g])}
        np.savez(args.oof_out, **arrays)
    x, y, w = training_set(all_recs, all_reps, args.label_s, args.neg_every, args.forward_weight, weights(groups))
    model = fit_model(x, y, w, args.model, params)
    final = TreeEnsemble(_with_decision(model, th, persist))
    in_sample = figures(all_recs, all_reps, [final.scores(r.x) for r in all_reps], dec)
    if args.decision == "cusum":
        how = (
            f"Page's test on the log-odds, S = max(0, S + score - cusum_k), a fall at S >= cusum_h: for each "
            f"cusum_k of {CUSUM_KS[0]:g} to {CUSUM_KS[-1]:g} [log-odds] the smallest cusum_h within the budget; of "
            "those detecting at least the persistence rule's tuning falls (chosen beside it, its threshold and "
            "persist kept in the file), the lowest latency p95, then p50"
        )
    else:
        how = "threshold and persist: most tuning falls detected"
    out = {
        "schema": SCHEMA,
        "features": list(FEATURES),
        "threshold": th,
        "persist": persist,
        **(
            {"decision": "cusum", "cusum_k": dec["cusum_k"], "cusum_h": dec["cusum_h"]}
            if args.decision == "cusum"
            else {}
        ),
        **model,
        "provenance": {
            "seeds": args.seeds,
            "rates_hz": args.rates,
            "seeds_per_rate": {f"{r:g}": sorted(s for s, q in groups if q == r) for r in args.rates},
            "fall_trials_per_seed": args.population,
            "nofall_min_per_seed": {f"{r:g}": m for r, m in nofall.items()},
            "features": f"point samples on the comb's grid (walker_qp.learned.GridFeatures, tag {feature_tag()})",
            "label": f"fall: onset to onset + {args.label_s} s (before the patient fell); walking: before the onset "
            "and every no-fall session; judged grid samples only; mirrored left-right",
            "neg_every": args.neg_every,
            "forward_weight": args.forward_weight,
            "side_step_weight": args.side_step_weight,
            "params": {k: v for k, v in params.items() if (k == "C") == (args.model == "logistic")},
            "decision": f"chosen on leave-one-seed-out scores (every rate of a seed held out together) for <= "
            f"{args.budget_per_hour} false triggers per hour of tuning walking (all rates pooled); {how}",
            "fit_date_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "commit": _git_commit(),
            "training_samples": int(x.shape[0]),
            "tuning_out_of_fold": fig,
            **({"tuning_out_of_fold_persist": persist_fig} if args.decision == "cusum" else {}),
            "tuning_out_of_fold_per_seed": per_seed,
            "tuning_out_of_fold_per_rate": per_rate,
            "tuning_out_of_fold_per_seed_and_rate": per_group,
            "tuning_out_of_fold_rate_agreement": agreement,
            "tuning_in_sample": in_sample,
            "tuning_out_of_fold_tradeoff": tradeoff,
        },
    }
    text = json.dumps(out, indent=None, separators=(",", ":"))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n", encoding="utf-8")
    summary = {k: out["provenance"][k] for k in ("tuning_out_of_fold", "tuning_out_of_fold_per_seed")}
    summary.update(
        {
            k: out["provenance"][k]
            for k in (
                "tuning_out_of_fold_per_rate",
                "tuning_out_of_fold_per_seed_and_rate",
                "tuning_out_of_fold_rate_agreement",
            )
        }
    )
    print(
        json.dumps(
            {
                **dec,
                "persist_rule": persist_dec,
                "persist_rule_figures": persist_fig,
                **summary,
                "in_sample": in_sample,
                "tradeoff": tradeoff,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
