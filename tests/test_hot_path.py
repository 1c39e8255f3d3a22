"""The control step's hot path allocates nothing that lives on and calls no deepcopy,
no filterpy and no ``numpy.linalg`` (issue #13).

tracemalloc as for the QP builder (``tests/test_qp_builder.py``): no growth over
many cycles, and a peak of temporaries far below one (4, 3) array per cycle for
the estimator and kinematics.  Over the whole ``Controller.step`` the only thing
a cycle leaves behind is its cycle record (replaced next cycle) and the command.
"""

from __future__ import annotations

import cProfile
import math
import pstats
import tracemalloc
from collections.abc import Callable

import numpy as np

from walker_qp.config import EstimatorConfig, GeometryConfig, WalkerConfig, merge
from walker_qp.controller import Controller, make_solver
from walker_qp.estimation import KalmanBank, Odometry, torso_noise
from walker_qp.kinematics import Kinematics

#: Bytes a run may end up holding beyond its start without a per-cycle leak: a few
#: counters that are heap ints of another size by then, and the fill of the interpreter's
#: free lists (freed floats, tuples and lists are kept for reuse, still traced: up to 100
#: floats = 2.4 kB, and which ones are in them at the two ends depends on the last
#: operations of the code path; issue #13's float arithmetic made that visible).  Anything
#: kept per cycle would be >= 24 bytes x the hundreds of cycles measured (>= 12 kB).
SLACK = 4096


def traced(fn: Callable[[int], object], cycles: int, warmup: int) -> tuple[int, int]:
    """(growth, peak) in bytes of ``cycles`` calls ``fn(k)`` after ``warmup`` traced calls.

    Growth is what the measured calls keep beyond the warm-up (state that is
    merely replaced each cycle -- the last reading, the record -- is in both, and
    one-off caches are filled by then); the peak is above the memory at the start
    of the measured calls.
    """
    tracemalloc.start()
    try:
        for k in range(warmup):
            fn(k)
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for k in range(warmup, warmup + cycles):
            fn(k)
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return current - base, peak - base


def test_kalman_bank_update_allocates_nothing() -> None:
    cfg = EstimatorConfig()
    dt = 0.005
    bank = KalmanBank(cfg, dt, noise=torso_noise(cfg, dt), h_rows=[np.array([1.0, 0.1, 0.0])] * 3)
    z = np.zeros(3)
    rng = np.random.default_rng(1)
    zs = rng.normal(0.0, 0.01, (4000, 3))

    def cycle(k: int) -> None:
        z[:] = zs[k]
        bank.update(z)

    # the schedule (380 steps at 200 Hz) and the steady state after it
    for warmup in (300, 600):  # >= 257: loop counters are heap ints at both ends
        bank.reset()
        growth, peak = traced(cycle, 1000, warmup)
        assert bank.k >= bank.schedule_steps
        assert growth <= SLACK, f"KalmanBank.update keeps {growth} bytes over 1000 cycles"
    assert peak < 512, f"KalmanBank.update peaks at {peak} bytes of temporaries"


def test_odometry_and_caster_frame_allocate_no_arrays() -> None:
    kin = Kinematics(GeometryConfig())
    odo = Odometry(kin, np.full(2, 0.1))
    rng = np.random.default_rng(2)
    steps = rng.normal(0.0, 2e-3, (1700, 4)).cumsum(axis=0).tolist()
    odo.update4(*steps[0])
    before = odo.frame.t

    def cycle(k: int) -> None:
        odo.update4(*steps[k + 1])

    growth, peak = traced(cycle, 1300, 300)
    assert odo.frame.t is before  # T rebuilt in place, once per caster state
    assert growth <= SLACK, f"odometry keeps {growth} bytes over 1000 cycles"
    # a few float tuples (T and its left inverse as 12 floats each), no (4, 3) array per cycle
    assert peak < 2048, f"odometry peaks at {peak} bytes of temporaries"


def _walk_measurements(cfg: WalkerConfig, n: int) -> list[object]:
    from sim.backend import InMemoryBackend
    from sim.scenario import shipped

    ctl = Controller(cfg, make_solver(cfg))
    be = InMemoryBackend(cfg, shipped("nofall_turn_left_S2"))
    meas = be.reset()
    out = []
    for _ in range(n):
        out.append(meas)
        meas = be.step(ctl.step(meas))
    return out


def test_whole_controller_step_does_not_grow() -> None:
    cfg = merge(WalkerConfig(), {"qp": {"solve_deadline_us": 1e6}})
    ms = _walk_measurements(cfg, 800)
    ctl = Controller(cfg, make_solver(cfg))
    kept: list[object] = [None]

    def cycle(k: int) -> None:
        kept[0] = ctl.step(ms[k])  # the loop holds one command at a time

    growth, peak = traced(cycle, 500, 300)
    assert ctl.stats.cycles == 800 and ctl.stats.fallbacks == 0 and not ctl.stats.faults
    assert growth <= SLACK, f"Controller.step keeps {growth} bytes over 500 cycles"
    # one cycle's record (~40 keys), command, QP result and solver output: a few kB, never more
    assert peak < 16384, f"Controller.step peaks at {peak} bytes"


def test_hot_path_calls_no_deepcopy_filterpy_or_linalg() -> None:
    cfg = merge(WalkerConfig(), {"qp": {"solve_deadline_us": 1e6}})
    ms = _walk_measurements(cfg, 300)
    ctl = Controller(cfg, make_solver(cfg))
    prof = cProfile.Profile()
    prof.enable()
    for m in ms:
        ctl.step(m)
    prof.disable()
    called = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    names = {(fn, name) for (fn, _line, name) in called}
    assert not [n for n in names if n[1] == "deepcopy"]
    assert not [n for n in names if "filterpy" in n[0]]
    # no inverse, solve or least squares (the SGC's np.linalg.norm of a 3-vector is issue #11's)
    assert not [n for n in names if "linalg" in n[0] and n[1] in ("inv", "solve", "lstsq", "pinv", "det")]
    # and T is built once per caster state: one CasterFrame.set that changes T per cycle
    sets = [v[1] for (fn, _line, name), v in called.items() if name in ("wheel_rows", "wheel_rows_cs", "wheel_rows_rigid")]
    assert sets and sum(sets) <= len(ms)


def test_state_variable_filter_is_the_numpy_expression_bit_for_bit() -> None:
    """``StateVariableFilter.update`` (in place, floats; issue #13) against ``x @ Ad.T + outer + outer``."""
    from walker_qp.xcom import StateVariableFilter

    rng = np.random.default_rng(6)
    for channels in (1, 2, 4):
        f = StateVariableFilter(4.0, 0.001, channels)
        x, u_prev = np.zeros((channels, 2)), np.zeros(channels)
        for k in range(3000):
            u = rng.normal(0.0, 1.0, channels) + 1e-3 * k
            if k == 0:
                x[:, 0], x[:, 1], u_prev = u, 0.0, u.copy()
            x = x @ f.ad.T + np.outer(u_prev, f.b0) + np.outer(u, f.b1)
            u_prev = u
            assert f.update(u).tobytes() == x.tobytes(), f"{channels} channels, cycle {k}"


def test_stride_comb_trigger_step_allocates_nothing_that_lives_on() -> None:
    """The default trigger alone over many grid samples and period searches (issue #13)."""
    from walker_qp.config import TriggerConfig
    from walker_qp.stride_comb import StrideCombTrigger
    from walker_qp.triggers import TriggerInputs

    dt = 0.001
    trig = StrideCombTrigger(TriggerConfig(), dt)
    t = np.arange(6000) * dt
    xy = np.stack([0.5 * t, 0.03 * np.sin(2.0 * np.pi * t / 1.1)], axis=1)
    xy += np.random.default_rng(3).normal(0.0, 1e-3, xy.shape)
    zero = np.zeros(2)

    def cycle(k: int) -> None:
        trig.update(TriggerInputs(float(t[k]), dt, zero, zero, zero, 0.0, 0.0, (0.0, 0.0, 0.0), xy[k], 0.0, zero))

    growth, peak = traced(cycle, 3000, 3000)
    assert trig.judged > 200 and trig.period_known  # grid samples judged, the period found
    assert growth <= SLACK, f"StrideCombTrigger.update keeps {growth} bytes over 3000 cycles"
    assert peak < 8192, f"StrideCombTrigger.update peaks at {peak} bytes"


def test_foh_is_computed_once_and_hands_out_fresh_copies() -> None:
    """``xcom.foh`` is memoised (issue #13: scipy's ``expm`` took 5-15 ms a call, three per controller
    built): the same numbers as the discretisation itself, and a caller writing into its arrays does
    not change what the next caller gets."""
    from scipy.linalg import expm

    from walker_qp.xcom import _foh_memo, foh

    w, dt = 7.0, 0.005
    a, b = np.array([[0.0, 1.0], [-w * w, -2.0 * w]]), np.array([[0.0], [w * w]])
    big = np.zeros((4, 4))
    big[:2, :2], big[:2, 2:3], big[2:3, 3:] = a, b, np.eye(1)
    e = expm(big * dt)
    ref = (e[:2, :2], e[:2, 2:3] - e[:2, 3:] / dt, e[:2, 3:] / dt)
    _foh_memo.cache_clear()
    first = foh(a, b, dt)
    for got, want in zip(first, ref, strict=True):
        assert got.tobytes() == want.tobytes() and got.flags.writeable
        got[...] = np.nan  # the caller's copy only
    again = foh(a.copy(), b.copy(), dt)
    assert _foh_memo.cache_info().hits == 1 and _foh_memo.cache_info().misses == 1
    for got, want in zip(again, ref, strict=True):
        assert got.tobytes() == want.tobytes()
    assert foh(a, b, 2 * dt)[0].tobytes() != ref[0].tobytes()  # another period: another entry


# -- issue #13 round 7: the float forms against the numpy forms they replace, bit for bit ---------


def _numpy_bank_update(bank: KalmanBank, state: np.ndarray, k: int, z: np.ndarray) -> np.ndarray:
    """The numpy form of :meth:`KalmanBank.update` before the float correction (issue #13 round 6)."""
    axes = bank.axes
    xp = np.dot(state, bank.ft)
    hx = np.dot(xp, np.ascontiguousarray(bank.h.T))
    innov = np.zeros((axes, axes))
    np.subtract(z, hx.reshape(-1)[:: axes + 1], out=innov.reshape(-1)[:: axes + 1])
    gain = bank.gains[k] if k < bank.schedule_steps else bank.steady_gain
    return np.add(xp, np.dot(innov, gain))


def test_kalman_correction_in_floats_is_the_numpy_form_bit_for_bit() -> None:
    """:meth:`KalmanBank.correct` (the correction in floats) against ``x + diag(z - H F x) K`` in
    numpy, through the gain schedule's transient and its steady state, with zero innovations
    and signed zeros in the readings (the sign a zero takes must be numpy's too)."""
    from walker_qp.config import SensorConfig
    from walker_qp.estimation import EncoderFilter

    cfg = EstimatorConfig()
    tau = 0.1
    rng = np.random.default_rng(13)
    for dt in (0.001, 0.005):
        banks = [
            KalmanBank(cfg, dt),
            KalmanBank(cfg, dt, noise=torso_noise(cfg, dt), h_rows=[np.array([1.0, tau, 0.0])] * 2 + [None]),
            EncoderFilter(cfg, SensorConfig(), dt).bank,
        ]
        for bank in banks:
            ref = bank.state.copy()
            n = bank.schedule_steps + 340  # past the switch to the steady gain (the reset at 40 restarts it)
            zs = rng.normal(0.0, 0.05, (n, bank.axes)).cumsum(axis=0)
            zs[::7] = 0.0  # readings of exactly zero: zero innovations once the state is zero too
            zs[3::11] = -0.0
            for k in range(n):
                if k == 40:  # a restart at zeros, as a reset does
                    bank.reset()
                    ref[...] = 0.0
                want = _numpy_bank_update(bank, ref, bank.k, zs[k])
                got = bank.correct(zs[k].tolist())
                assert np.array(got).reshape(bank.axes, 3).tobytes() == want.tobytes(), f"dt {dt}, cycle {k}"
                assert bank.state.tobytes() == want.tobytes()
                ref = want
            assert bank.k == bank.schedule_steps  # the steady gain was applied in the last 300 cycles


def test_daqp_bounds_through_the_models_pointers_are_the_full_update() -> None:
    """The DAQP backend hands the bounds to the model only when they are other arrays than the last
    update's (issue #13): the model re-reads the same arrays, overwritten in place, through its
    pointers.  Over the builder's cycles (its bounds change in place when the tunnel rows come and
    go) that must be what a full update gives, to the bit and the iteration; it fails if a daqp
    release copies the bounds at an update instead of pointing to them."""
    import solvers
    from walker_qp.analysis.reference_qp import random_inputs
    from walker_qp.safety_filter import QPBuilder

    cfg = WalkerConfig()
    rng = np.random.default_rng(21)
    builder = QPBuilder(cfg)
    lean, full = solvers.get_backend("daqp"), solvers.get_backend("daqp")
    skipped = 0
    kinds = ("free", "tunnel", "slip", "slip", "wheel", "ramp", "tunnel", "zone", "free")
    for i in range(300):
        u_ref, u_prev, t, tunnel, _ = random_inputs(rng, cfg, kinds[i % len(kinds)])
        p = builder.build(u_ref, u_prev, t, tunnel)  # the same arrays every cycle, bounds in place
        skipped += lean._bounds_from is not None and p.u is lean._bounds_from[0]
        a = lean.solve(p)
        full._bounds_from = None  # the full update: the bounds handed over again
        b = full.solve(p)
        assert a.found == b.found and a.iterations == b.iterations, i
        assert a.x.tobytes() == b.x.tobytes(), i
    assert skipped > 250  # the lean path was the one exercised


def test_finite_point_is_isfinite_of_x_dot_x() -> None:
    """:func:`solvers.daqp_backend.finite_point` against ``math.isfinite(x @ x)``, edge cases included."""
    import math

    from solvers.daqp_backend import finite_point

    big = [1e149, 9.99e149, 1e150, 1e154, 1.4e154, 1e200, 1e308]
    cases = [np.zeros(5), np.array([1.0, -2.0, 3.0, 0.0, -0.0])]
    cases += [np.array([v, 0.0, 0.0]) for v in big] + [np.array([v, -v, v, v, v]) for v in big]
    cases += [np.array([math.nan, 0.0]), np.array([math.inf, 1.0]), np.array([-math.inf]), np.array([1.0, math.nan])]
    rng = np.random.default_rng(5)
    cases += [rng.normal(0.0, 10.0 ** rng.uniform(-3, 160), 5) for _ in range(400)]
    with np.errstate(over="ignore"):
        for x in cases:
            assert finite_point(x) == math.isfinite(x @ x), x


def test_warm_up_changes_no_number() -> None:
    """The safety filter's warm-up solves the dummy problem twice with the primary (the second on
    the update path, issue #13): the same commands and iterations, cycle by cycle, as with the one
    solve before it."""
    from sim.backend import InMemoryBackend
    from sim.scenario import shipped
    from solvers.base import silenced_c_stdout

    t = np.zeros((4, 3))
    t[:, 0] = 1.0

    cfg = merge(WalkerConfig(), {"qp": {"solve_deadline_us": 1e6}})
    runs = []
    for once in (False, True):
        for solver in ("daqp", "osqp"):
            c = merge(cfg, {"qp": {"solver": solver}})
            ctl = Controller(c, make_solver(c))
            if once:  # the primary as the warm-up left it before: set up by one dummy solve
                ctl.solver.reset()
                with silenced_c_stdout():
                    ctl.solver.solve(ctl.filter.builder.build(np.zeros(3), np.zeros(3), t, None))
            be = InMemoryBackend(c, shipped("fall_S1"))
            meas = be.reset()
            rows = []
            for _ in range(900):
                cmd = ctl.step(meas)
                rows.append((*ctl.record["u_cmd"], ctl.record["qp_iterations"]))
                meas = be.step(cmd)
            runs.append(np.array(rows))
    assert runs[0].tobytes() == runs[2].tobytes() and runs[1].tobytes() == runs[3].tobytes()


def test_loop_warm_up_before_the_first_cycle_changes_no_number() -> None:
    """``run_loop`` warms the primary solver once more after the backend's start-up
    (:meth:`Controller.warm_up`): its records are those of a loop without it, and a controller
    that has stepped is not warmed again (its solver's warm start is a real solve's)."""
    from sim.backend import InMemoryBackend
    from sim.scenario import shipped
    from walker_qp.loop import run_loop

    cfg = merge(WalkerConfig(), {"qp": {"solve_deadline_us": 1e6}})
    sc = shipped("fall_S1")
    ctl = Controller(cfg, make_solver(cfg))
    recs, _ = run_loop(cfg, InMemoryBackend(cfg, sc), ctl, 700, log=None, keep_records=True)
    assert not ctl.warm_up()  # it has stepped
    plain = Controller(cfg, make_solver(cfg))
    be = InMemoryBackend(cfg, sc)
    meas = be.reset()
    for k in range(700):
        cmd = plain.step(meas)
        r = plain.record
        assert (r["u_cmd"], r["qp_iterations"]) == (recs[k]["u_cmd"], recs[k]["qp_iterations"]), k
        meas = be.step(cmd)
    plain.reset()
    assert plain.warm_up()  # fresh again


# -- issue #13 round 8: the learned trigger's grid sample, against the numpy forms it replaces ----


def _numpy_walk(ens: object, x: np.ndarray) -> float:
    """The one-row walk :meth:`TreeEnsemble.score` made before :class:`walker_qp.learned.SplitWalk`."""
    from walker_qp.learned import TreeEnsemble

    assert isinstance(ens, TreeEnsemble)
    n = ens.feature.shape[1]
    off = (ens.rows * n)[:, None]
    feat, thr, leaf = ens.feature.ravel(), ens.threshold.ravel(), ens.leaf.ravel()
    left, right = (ens.left + off).ravel(), (ens.right + off).ravel()
    xe = np.empty(x.size + 1)
    xe[:-1] = x.astype(np.float32) if ens.float32 else x
    xe[-1] = 0.0
    node = (ens.rows * n).astype(np.int64)
    for _ in range(ens.depth):
        f = feat[node]
        nxt = np.where(xe[f] <= thr[node], left[node], right[node])
        node = np.where(f < 0, node, nxt)
    return ens.base + ens.rate * float(leaf[node].sum())


def test_split_walk_is_the_tree_walk_bit_for_bit() -> None:
    """:class:`walker_qp.learned.SplitWalk` (every split compared at once, then the steps down a child
    table) against the per-level numpy walk it replaces and the training script's batched walk, on the
    packaged model (incomplete trees among them) with rows sitting exactly on its thresholds, a walk
    shorter than the trees (``depth``), and both comparisons (float32 and float64)."""
    import copy

    from walker_qp.learned import FEATURES, TreeEnsemble, load_model

    model = load_model()
    rng = np.random.default_rng(21)
    ens0 = TreeEnsemble(model)
    thresholds = [ens0.threshold[ens0.feature == f] for f in range(len(FEATURES))]
    xs = np.array([[rng.choice(t) if t.size else 0.0 for t in thresholds] for _ in range(400)])
    xs[200:] += rng.normal(0.0, 1e-3, xs[200:].shape) * (rng.random(xs[200:].shape) < 0.5)
    short = copy.deepcopy(model)
    for t in short["trees"]:
        t["depth"] = 2
    assert any((ens0.feature[i] >= 0).sum() < 15 for i in range(ens0.feature.shape[0]))  # incomplete trees
    for m in (model, {**model, "compare": "float32"}, {**model, "compare": "float64"}, short):
        ens = TreeEnsemble(m)
        got = np.array([ens.score(x) for x in xs])
        want = np.array([_numpy_walk(ens, x) for x in xs])
        assert got.tobytes() == want.tobytes()
        assert got.tobytes() == ens.scores(xs).tobytes()
        assert np.ptp(got) > 1.0  # the rows reach different leaves


def test_sway_features_are_the_numpy_expressions_bit_for_bit() -> None:
    """``GridFeatures._sway`` (preallocated windows, plain runs or clipped indices) against the numpy
    expressions it replaces, on short histories (the first row repeats) and full ones, every lag."""
    from tests.gait import sway_reference
    from walker_qp.config import TriggerConfig
    from walker_qp.learned import GridFeatures

    gf = GridFeatures(TriggerConfig(kind="learned"))
    h = gf.comb.hist
    rng = np.random.default_rng(23)
    h[...] = rng.normal(0.0, 0.2, h.shape)
    h[5:9, 1] = 0.0
    nh = gf.lag_h
    for m in [1, 2, gf.lag_mid - 1, gf.lag_mid, gf.lag_mid + 1, 60, 100, 200, h.shape[0]]:
        for p in (1, 30, 60, 110, 150):
            assert gf._sway(m, p) == sway_reference(h, m, p, gf.lag_mid, nh), (m, p)


def test_learned_trigger_step_allocates_nothing_that_lives_on() -> None:
    """The default (learned) trigger over many grid samples, feature rows, scores and period searches."""
    from walker_qp.config import TriggerConfig
    from walker_qp.learned import LearnedTrigger
    from walker_qp.triggers import TriggerInputs

    dt = 0.001
    trig = LearnedTrigger(TriggerConfig(kind="learned"), dt)
    t = np.arange(8000) * dt
    xy = np.stack([0.5 * t, 0.03 * np.sin(2.0 * np.pi * t / 1.1)], axis=1)
    xy += np.random.default_rng(4).normal(0.0, 1e-3, xy.shape)
    walker = np.stack([0.5 * t, np.zeros_like(t)], axis=1)

    def cycle(k: int) -> None:
        trig.update(
            TriggerInputs(float(t[k]), dt, xy[k], xy[k], xy[k], 0.0, 0.0, (0.5, 0.0, 0.0), xy[k], 0.0, walker[k])
        )

    growth, peak = traced(cycle, 4000, 4000)
    assert trig.features.warm and math.isfinite(trig.score)  # feature rows scored
    assert growth <= SLACK, f"LearnedTrigger.update keeps {growth} bytes over 4000 cycles"
    assert peak < 8192, f"LearnedTrigger.update peaks at {peak} bytes"


def test_np_dot_is_matmul_on_the_small_filters_products_bit_for_bit() -> None:
    """The state-variable filters and the stride comb's grid filter take ``x Ad'`` with ``np.dot`` (issue
    #13: half the call cost of ``np.matmul``); both are BLAS ``dgemm`` calls, and on these (2, 2) and
    (4, 2) products with a transposed operand they give the same bits."""
    rng = np.random.default_rng(24)
    ad = rng.normal(size=(2, 2))
    for rows in (1, 2, 4):
        x, out = np.zeros((rows, 2)), np.zeros((rows, 2))
        for _ in range(3000):
            x[...] = rng.normal(size=(rows, 2)) * rng.choice([1e-4, 1.0, 1e4])
            assert np.dot(x, ad.T, out=out).tobytes() == np.matmul(x, ad.T).tobytes()
            assert np.dot(ad, x[:2].T).tobytes() == np.matmul(ad, x[:2].T).tobytes()


def _odometry_by_the_functions(odo: Odometry, w: list[float]) -> None:
    """:meth:`Odometry.update4` as it was before it was written out (issue #13): the kinematics
    functions it stands for, called one by one (the reference of the next test)."""
    from walker_qp.estimation import MID_ANGLE_ITERATIONS
    from walker_qp.kinematics import PACK3, baseline_turn, pivot_displacements

    w0, w1, w2, w3 = w
    if odo._ref_n < odo.reference_readings:
        odo._reference(w0 - w1, w2 - w3)
    last = odo._last
    odo._last = [w0, w1, w2, w3]
    if last is None:
        return
    d0, d1, d2, d3 = w0 - last[0], w1 - last[1], w2 - last[2], w3 - last[3]
    fr = odo.frame
    dx, dy, dpsi_ls = fr.forward(d0, d1, d2, d3)
    t0, t1, t2, t3 = fr.inverse(dx, dy, dpsi_ls)
    odo.residual = (d0 - t0, d1 - t1, d2 - t2, d3 - t3)
    a1, a2 = fr.alphas_rad
    bl, dinv = odo._baseline, odo._d_inv
    h1, h2 = 0.5 * (d0 - d1) * dinv, 0.5 * (d2 - d3) * dinv
    lx1, ly1, lx2, ly2 = pivot_displacements(d0, d1, d2, d3, odo._jw)
    dpsi = baseline_turn(*fr.cs, lx1, ly1, lx2, ly2, bl)
    for _ in range(MID_ANGLE_ITERATIONS):
        m1, m2 = a1 + h1 - 0.5 * dpsi, a2 + h2 - 0.5 * dpsi
        dpsi = baseline_turn(math.cos(m1), math.sin(m1), math.cos(m2), math.sin(m2), lx1, ly1, lx2, ly2, bl)
    x, y, psi = odo.pose.tolist()
    psi_mid = psi + 0.5 * dpsi
    c, s = math.cos(psi_mid), math.sin(psi_mid)
    PACK3(odo.pose, 0, x + (c * dx - s * dy), y + (s * dx + c * dy), psi + dpsi)
    n1, n2 = odo.kin.caster_increments(a1, a2, d0, d1, d2, d3, dpsi)
    if odo._shift is not None:
        n1, n2 = n1 - odo._shift[0], n2 - odo._shift[1]
        odo._shift = None
    fr.set(n1, n2)


def test_written_out_odometry_is_the_kinematics_functions_bit_for_bit() -> None:
    """:meth:`Odometry.update4` writes :meth:`CasterFrame.forward` / ``inverse``,
    :func:`pivot_displacements`, :func:`baseline_turn` and :meth:`Kinematics.caster_increments` out
    (issue #13: the calls and their tuples were a fifth of the odometry stage); the pose, the
    residual and the caster angles are the functions' bits, through the homing reference's window,
    turns both ways, standing still (zero increments) and signed zeros in the readings."""
    kin = Kinematics(GeometryConfig())
    rng = np.random.default_rng(31)
    for trial in range(6):
        a0 = rng.uniform(-3.0, 3.0, 2)
        odo = Odometry(kin, a0, reference_readings=20, reference_tolerance_m=0.01)
        ref = Odometry(kin, a0, reference_readings=20, reference_tolerance_m=0.01)
        n = 1500
        turn = np.array([1.0, 1.0, -1.0, -1.0]) * (1e-3 if trial % 2 else -1e-3)  # the platform turns
        speeds = rng.normal(0.0, 1.5e-3, (n, 4)) + rng.normal(0.0, 2e-3, 4) + turn
        speeds[200:260] = 0.0  # standing still
        w = speeds.cumsum(axis=0)
        w[300] = -0.0 if trial % 2 else 0.0
        for k in range(n):
            reading = w[k].tolist()
            odo.update4(*reading)
            _odometry_by_the_functions(ref, reading)
            assert odo.pose.tobytes() == ref.pose.tobytes(), f"trial {trial}, cycle {k}"
            assert np.array(odo.residual).tobytes() == np.array(ref.residual).tobytes()
            assert np.array(odo.frame.alphas_rad).tobytes() == np.array(ref.frame.alphas_rad).tobytes()
        assert abs(odo.pose[2]) > 0.05 and odo.frame.alphas_rad != tuple(a0.tolist())  # it turned
