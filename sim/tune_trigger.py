"""Fit the XCoM or stride-comb trigger's thresholds on the TUNING population: ``python -m sim.tune_trigger``.

Every trial of the tuning population (``sim.subjects.TUNING_SEEDS``; never the
validation seeds) is run closed loop with the tunnel off (``trigger.kind =
"none"``: until the first trigger the loop is the same as with any trigger), and
:class:`walker_qp.xcom.XcomTrigger` -- the one the controller runs -- is fed the
same cycle inputs alongside, with every threshold out of reach.  Its two XCoM
features, per fall direction, are recorded over all *no-fall walking*: the
no-fall sessions and the fall trials before their onset.

Each threshold is then ``margin x`` the largest value its feature took there
(the comb feature only where it could have fired: live and above its
envelope), so the tuning walking gives no false trigger and every threshold
is a distance in metres that normal gait reached on the tuning subjects.  The
script prints the ``[trigger]`` TOML table, and the tuning figures (detection,
latency) those thresholds give -- figures from the tuning set, not results.

``--trigger stride_comb`` (:mod:`walker_qp.stride_comb`): the same recordings replay the
real :class:`StrideCombTrigger`, and each of its three thresholds (lateral, forward,
backward velocity change) is the smallest, in 5 mm/s steps, whose own false triggers over
the tuning no-fall walking stay within a third of ``--fp-per-hour``: a stated false-alarm
budget, not a margin over the worst case (which, for this trigger as for XCoM, leaves
thresholds no fall reaches).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from typing import Any

import numpy as np

from sim.backend import InMemoryBackend
from sim.scenario import Scenario
from sim.trials import trial_config
from walker_qp.config import TriggerConfig
from walker_qp.controller import Controller, make_solver
from walker_qp.triggers import TriggerInputs
from walker_qp.xcom import DIRECTIONS, XcomTrigger

#: Threshold keys of :class:`TriggerConfig` per (feature, direction).
KEYS = {
    (feat, d): f"xcom_{feat}_{'lateral' if d in ('left', 'right') else d}_m"
    for feat in ("dev", "rel", "comb")
    for d in ("forward", "backward", "left", "right")
}
OUT_OF_REACH_M = 100.0
#: Column of each feature's (forward, lateral) pair in :func:`features`' matrix.
COLUMNS = {"dev": 1, "rel": 3, "comb": 5}


def closed_loop_inputs(sc: Scenario, rate_hz: float) -> tuple[np.ndarray, np.ndarray, InMemoryBackend, float]:
    """Run ``sc`` closed loop with the tunnel off and tap the controller's own trigger inputs.

    Until a first trigger the loop is the same with any trigger, so these are the inputs every
    trigger would see.  Returns the rows of every cycle (``t, reading x, y, walker x, y, heading,
    commanded twist v_fwd, v_lat, l' x yaw rate``; a NaN reading: the force invalid), whether the
    patient's path moves in each cycle (the evaluator's exposure for a false-trigger rate), the
    backend (the patient's outcome) and the control period [s].  The one recording loop of this
    script and of ``sim/train_detector.py``.
    """
    cfg = trial_config(sc, {"trigger": {"kind": "none"}, "control": {"rate_hz": rate_hz}})
    ctl = Controller(cfg, make_solver(cfg))
    rows: list[tuple[float, ...]] = []
    inner = ctl.trigger.update

    def tap(inp: Any) -> bool:
        r, w, u = inp.torso_reading_m, inp.walker_position_m, inp.walker_velocity_mps
        rows.append((inp.t_s, float(r[0]), float(r[1]), float(w[0]), float(w[1]), float(inp.walker_heading_rad), *u))
        return inner(inp)

    ctl.trigger.update = tap  # type: ignore[method-assign]
    backend = InMemoryBackend(cfg, sc)
    meas = backend.reset()
    walking = []
    for _ in range(round(sc.total_duration_s / cfg.dt_s)):
        meas = backend.step(ctl.step(meas))
        walking.append(bool(backend.world.patient.state.walking))
    return np.array(rows), np.array(walking), backend, cfg.dt_s


def record(job: tuple[Scenario, float]) -> dict[str, Any]:
    """One trial closed loop with the tunnel off; the trigger inputs of every cycle
    (:func:`closed_loop_inputs`; the replay reads the first eight columns)."""
    sc, rate = job
    inputs, walking, backend, dt_s = closed_loop_inputs(sc, rate)
    st = backend.world.patient.state
    return {
        "walking": walking,
        "name": sc.name,
        "fall": None if sc.fall is None else (sc.fall.onset_s, sc.fall.direction),
        "dt_s": dt_s,
        "inputs": inputs,
        "fell": bool(backend.truth().get("fallen", False)),
        "fell_at": st.outcome_time_s if st.outcome == "fell" else None,
        "tags": dict(getattr(sc, "tags", {}) or {}),
        "segments": [(seg.kind, seg.duration_s) for seg in sc.segments],
    }


_Z2 = np.zeros(2)


def _recorded_inputs(
    t: float,
    dt: float,
    torso_m: np.ndarray,
    heading_rad: float,
    walker_m: np.ndarray,
    u: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> TriggerInputs:
    """One recorded cycle as a trigger sees it (the raw torso reading; no Kalman estimates)."""
    return TriggerInputs(
        t,
        dt,
        _Z2,
        _Z2,
        _Z2,
        0.0,
        0.0,
        u,
        torso_reading_m=torso_m,
        walker_heading_rad=heading_rad,
        walker_position_m=walker_m,
    )


def features(rec: dict[str, Any], cfg: TriggerConfig | None = None) -> np.ndarray:
    """Replay :class:`XcomTrigger` (thresholds out of reach) on a recorded input stream.

    Columns: ``t, dev f/l, rel f/l, comb f/l, envelope x factor f/l, comb live``.
    """
    base = cfg or TriggerConfig()
    out_of_reach: dict[str, Any] = {k: OUT_OF_REACH_M for k in set(KEYS.values())}
    tcfg = replace(base, **out_of_reach)
    trig = XcomTrigger(tcfg, rec["dt_s"])
    out = np.zeros((len(rec["inputs"]), 10))
    for k, (t, rx, ry, wx, wy, psi) in enumerate(rec["inputs"][:, :6]):
        trig.update(_recorded_inputs(t, rec["dt_s"], np.array([rx, ry]), psi, np.array([wx, wy])))
        live = trig.comb_since is not None and t - trig.comb_since >= 2.0 * trig.clock.period_s
        out[k] = (t, *trig.xi_dev, *trig.xi_rel, *trig.xi_comb, *(tcfg.xcom_envelope_factor * trig.envelope), live)
    return out


def _over(f: np.ndarray, feat: str, i: int, sign: float) -> np.ndarray:
    """The feature's value in a direction where it could fire (comb: live and above its envelope), else 0."""
    v = sign * f[:, COLUMNS[feat] + i]
    if feat == "comb":
        v = np.where((f[:, 9] > 0) & (v > f[:, 7 + i]), v, 0.0)
    return v


def fit(recs: list[dict[str, Any]], feats: list[np.ndarray], margin: float, warmup_s: float) -> dict[str, float]:
    """Thresholds: ``margin x`` the largest value of each feature over the no-fall walking."""
    top: dict[str, float] = {}
    for r, f in zip(recs, feats, strict=True):
        t = f[:, 0]
        onset = r["fall"][0] if r["fall"] else math.inf
        mask = (t >= warmup_s) & (t < onset)
        for name, i, sign in DIRECTIONS:
            for feat in COLUMNS:
                v = _over(f[mask], feat, i, sign)
                if v.size:
                    key = KEYS[(feat, name)]
                    top[key] = max(top.get(key, 0.0), float(v.max()))
    return {k: round(margin * v, 4) for k, v in sorted(top.items())}


def detect_time(f: np.ndarray, th: dict[str, float], after_s: float, persist_s: float) -> float | None:
    """First time at or after ``after_s`` a feature exceeds its threshold for ``persist_s`` (offline)."""
    t = f[:, 0]
    over = np.zeros(len(t), dtype=bool)
    for name, i, sign in DIRECTIONS:
        for feat in COLUMNS:
            over |= _over(f, feat, i, sign) > th[KEYS[(feat, name)]]
    over &= t >= after_s
    k = np.flatnonzero(over)
    return None if not k.size else float(t[k[0]] + persist_s)


def tuning_figures(
    recs: list[dict[str, Any]], feats: list[np.ndarray], th: dict[str, float], persist_s: float
) -> dict[str, Any]:
    """Detection and latency the fitted thresholds give on the tuning falls (offline replay)."""
    lat, missed = [], []
    for r, f in zip(recs, feats, strict=True):
        if r["fall"]:
            hit = detect_time(f, th, r["fall"][0], persist_s)
            (missed.append(r["name"]) if hit is None else lat.append(hit - r["fall"][0]))
    n = len(lat) + len(missed)
    return {
        "falls": n,
        "detected": len(lat),
        "latency_s_p50": float(np.percentile(lat, 50)) if lat else None,
        "latency_s_p95": float(np.percentile(lat, 95)) if lat else None,
        "missed": missed,
    }


# -- the stride-comb trigger (walker_qp/stride_comb.py) -------------------------------------

#: Threshold keys of the stride-comb trigger per direction.
COMB_KEYS = {
    "forward": "comb_forward_mps",
    "backward": "comb_backward_mps",
    "left": "comb_lateral_mps",
    "right": "comb_lateral_mps",
}
#: Two detections closer than this are one event (a trigger holds the walker for longer).
EVENT_GAP_S = 2.0


def comb_replay(rec: dict[str, Any], cfg: TriggerConfig | None = None) -> dict[str, np.ndarray]:
    """Replay :class:`StrideCombTrigger` (thresholds out of reach) on a recorded input stream.

    Returns the grid times, the residual ``(forward, lateral)`` [m/s], its innovation floor, whether
    the trigger was judging (period known, warmed up) at each grid sample, and the walking flag there.
    """
    from walker_qp.stride_comb import StrideCombTrigger

    base = cfg or TriggerConfig()
    out_of_reach: dict[str, Any] = {k: OUT_OF_REACH_M for k in set(COMB_KEYS.values())}
    tcfg = replace(base, **out_of_reach)
    trig = StrideCombTrigger(tcfg, rec["dt_s"])
    t_out, r_out, f_out, live_out, walk_out = [], [], [], [], []
    last = -1
    for row, walking in zip(rec["inputs"], rec["walking"], strict=True):
        u = (float(row[6]), float(row[7]), 0.0) if row.shape[0] > 7 else (0.0, 0.0, 0.0)
        trig.update(_recorded_inputs(row[0], rec["dt_s"], row[1:3], float(row[5]), row[3:5], u))
        if trig.count != last:  # a new grid sample
            last = trig.count
            t_out.append(row[0])
            r_out.append(trig.residual.copy())
            f_out.append(trig.floor.copy())
            live_out.append(trig.judging)
            walk_out.append(walking)
    return {
        "t": np.array(t_out),
        "r": np.array(r_out),
        "floor": np.array(f_out),
        "live": np.array(live_out),
        "walking": np.array(walk_out),
    }


def comb_events(rep: dict[str, np.ndarray], name: str, threshold: float, persist: int, until_s: float) -> list[float]:
    """Detection times of one direction before ``until_s`` (the trigger's own rule: over the threshold
    and the innovation floor for ``persist`` grid samples), events closer than :data:`EVENT_GAP_S` merged."""
    i, sign = {"forward": (0, 1.0), "backward": (0, -1.0), "left": (1, 1.0), "right": (1, -1.0)}[name]
    over = (sign * rep["r"][:, i] > np.maximum(threshold, rep["floor"][:, i])) & rep["live"]
    run, out = 0, []  # type: tuple[int, list[float]]
    for t, o in zip(rep["t"], over, strict=True):
        if t >= until_s:
            break
        run = run + 1 if o else 0
        if run == persist and (not out or t - out[-1] > EVENT_GAP_S):
            out.append(float(t))
    return out


def fit_comb(
    recs: list[dict[str, Any]], reps: list[dict[str, np.ndarray]], per_hour: float, persist: int
) -> dict[str, float]:
    """Each threshold: the smallest velocity change (0.005 m/s steps) whose own false triggers over
    the tuning no-fall walking stay within ``per_hour / 3`` per hour (three thresholds share it)."""
    hours = sum(float(r["walking"][: _onset_index(r)].sum()) * r["dt_s"] for r in recs) / 3600.0
    out: dict[str, float] = {}
    for key, names in (
        ("comb_lateral_mps", ("left", "right")),
        ("comb_forward_mps", ("forward",)),
        ("comb_backward_mps", ("backward",)),
    ):
        th = 0.05
        while th < 2.0:
            n = sum(
                len(comb_events(rep, nm, th, persist, r["fall"][0] if r["fall"] else math.inf))
                for r, rep in zip(recs, reps, strict=True)
                for nm in names
            )
            if n <= per_hour / 3.0 * hours:
                break
            th = round(th + 0.005, 3)
        out[key] = th
    return out


def _onset_index(rec: dict[str, Any]) -> int:
    if not rec["fall"]:
        return len(rec["walking"])
    return int(np.searchsorted(rec["inputs"][:, 0], rec["fall"][0]))


def segment_at(rec: dict[str, Any], t: float) -> str:
    """The path's moment at ``t``: ``previous>current`` segment kind (``-`` none before, ``end`` past the last)."""
    t0, prev = 0.0, "-"
    for kind, dur in rec.get("segments", ()):
        if t < t0 + dur:
            return f"{prev}>{kind}"
        prev, t0 = kind, t0 + dur
    return f"{prev}>end"


def comb_figures(
    recs: list[dict[str, Any]], reps: list[dict[str, np.ndarray]], th: dict[str, float], persist: int
) -> dict[str, Any]:
    """False triggers per hour of tuning walking, detection and latency of the tuning falls (offline)."""
    hours = sum(float(r["walking"][: _onset_index(r)].sum()) * r["dt_s"] for r in recs) / 3600.0
    false, lat, missed = 0, [], []
    by_session: dict[str, int] = {}
    by_moment: dict[str, int] = {}
    for r, rep in zip(recs, reps, strict=True):
        onset = r["fall"][0] if r["fall"] else math.inf
        ev = sorted(t for nm in COMB_KEYS for t in comb_events(rep, nm, th[COMB_KEYS[nm]], persist, math.inf))
        fts = [t for k, t in enumerate(ev) if t < onset and (k == 0 or t - ev[k - 1] > EVENT_GAP_S)]
        false += len(fts)
        tags = r.get("tags", {})
        kind = tags.get("session") or f"fall trial ({tags.get('moment', '?')}), before the onset"
        for t in fts:
            by_session[kind] = by_session.get(kind, 0) + 1
            m = segment_at(r, t)
            by_moment[m] = by_moment.get(m, 0) + 1
        if r["fall"]:
            hit = [t for t in ev if t >= onset and (not r["fell_at"] or t < r["fell_at"])]
            (lat.append(hit[0] - onset) if hit else missed.append(r["name"]))
    return {
        "walking_h": round(hours, 3),
        "false_triggers_per_hour": round(false / hours, 1) if hours else None,
        "falls": len(lat) + len(missed),
        "detected": len(lat),
        "latency_s_p50": float(np.percentile(lat, 50)) if lat else None,
        "latency_s_p95": float(np.percentile(lat, 95)) if lat else None,
        "missed": missed,
        "false_by_session": dict(sorted(by_session.items(), key=lambda kv: -kv[1])),
        "false_by_moment": dict(sorted(by_moment.items(), key=lambda kv: -kv[1])),
    }


def main(argv: list[str] | None = None) -> int:
    from sim.subjects import TUNING_SEEDS, generate_population

    p = argparse.ArgumentParser(prog="python -m sim.tune_trigger", description=__doc__.split("\n\n")[0])
    p.add_argument("--population", type=int, default=60, help="fall trials per tuning seed")
    p.add_argument("--nofall-min", type=float, default=20.0, help="minutes of no-fall walking per tuning seed")
    p.add_argument("--seeds", type=int, nargs="*", default=list(TUNING_SEEDS), help="tuning seeds")
    p.add_argument("--rate-hz", type=float, default=100.0, help="control rate (the noisiest: 100 Hz)")
    p.add_argument("--margin", type=float, default=1.15, help="threshold = margin x largest no-fall value")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--trigger", choices=("xcom", "stride_comb"), default="xcom", help="which trigger's thresholds to fit"
    )
    p.add_argument(
        "--fp-per-hour",
        type=float,
        default=30.0,
        help="stride_comb: false triggers per hour of tuning walking the three thresholds may share",
    )
    args = p.parse_args(argv)
    bad = sorted(set(args.seeds) - set(TUNING_SEEDS))
    if bad:
        print(f"refusing seeds {bad}: only the tuning seeds {list(TUNING_SEEDS)} may be tuned on", file=sys.stderr)
        return 2
    scs: list[Scenario] = []
    for seed in args.seeds:
        falls, nofalls = generate_population(args.population, seed, args.nofall_min)
        scs += falls + nofalls
    base = TriggerConfig()
    jobs = [(s, args.rate_hz) for s in scs]
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as ex:
            recs = list(ex.map(record, jobs, chunksize=1))
    else:
        recs = [record(j) for j in jobs]
    if args.trigger == "stride_comb":
        persist = max(1, round(base.comb_persist_s / base.comb_grid_s))
        reps = [comb_replay(r, base) for r in recs]
        th = fit_comb(recs, reps, args.fp_per_hour, persist)
        figs = comb_figures(recs, reps, th, persist)
    else:
        feats = [features(r, base) for r in recs]
        th = fit(recs, feats, args.margin, base.xcom_warmup_s)
        figs = tuning_figures(recs, feats, th, base.xcom_persist_s)
    if args.json:
        print(json.dumps({"thresholds": th, "tuning": figs}))
    else:
        print("[trigger]")
        for k, v in th.items():
            print(f"{k} = {v}")
        print(
            f"# tuning set ({len(scs)} trials, seeds {args.seeds}, {args.rate_hz:g} Hz): detected "
            f"{figs['detected']}/{figs['falls']}, latency p50 {figs['latency_s_p50']}, p95 {figs['latency_s_p95']}"
            + (f", false triggers {figs['false_triggers_per_hour']}/h" if "false_triggers_per_hour" in figs else "")
        )
        for key in ("false_by_session", "false_by_moment"):
            if key in figs:
                print(f"# {key}: " + ", ".join(f"{k} {v}" for k, v in figs[key].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
