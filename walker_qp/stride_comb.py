"""Stride-comb fall trigger (``trigger.kind = "stride_comb"``, issue 11).

What physically distinguishes a fall from gait, as the walker sees the torso
(the reading ``p_walker + F/K + (b/K) v_walker = p_t + (b/K) v_t``, section 5.2):

* a fall starts with a **perturbation** -- a trip, a stumble, the stance knee
  giving way -- that changes the torso's velocity within about 0.1 s (the
  collapse time scale; 583 +- 255 ms from the start of descent to impact,
  Choi et al. 2015), while voluntary gait changes its velocity over a step or
  more (starts, stops, side steps, turns: >= 0.5 s);
* gait is **stride-periodic**: the lateral sway (one maximum and one minimum
  per stride, section 7.4) and the forward surge repeat every stride ``T``, of
  any shape, skew or one-sided asymmetry (Lemma 7.1's premise, without its EMA
  heuristic).

So the trigger watches the change of the torso's velocity over the fall's time
scale ``H`` (``comb_window_s``) *minus the change over the same window one
stride earlier*, in the walker's heading frame (forward, lateral)::

    r(t) = [v(t) - v(t - H)] - g [v(t - T) - v(t - T - H)]      [m/s]

a comb filter that is zero for any stride-periodic gait and equals the fall's
own velocity change from its first sample on.  ``g`` in [0, 1] (per axis,
:func:`prediction_gain`) is the share of the last stride the gait still
follows: the least-squares coefficient of the velocity changes over the last
``comb_gain_window_s`` (ending ``comb_persist_s`` ago) on the same changes one
stride earlier.  1 for a gait that repeats itself; less when the torso slows
and its sway dies out (a pause, the end of walking), so that the comb does not
subtract a stride the patient no longer makes -- without it the "residual" of a
torso that has stopped is minus its last stride.  ``T`` is the lag at which the
gait best predicts itself: the minimum of the average squared difference of
the lateral velocity with itself (AMDF) over the last ``comb_period_window_s``,
re-estimated every 0.1 s.  A direction fires when ``|r|`` exceeds its threshold
for ``comb_persist_s``.  The thresholds [m/s] are velocity changes: fitted as a
margin over the largest the tuning population's no-fall walking reached
(``python -m sim.tune_trigger --trigger stride_comb``), never on validation.

Rate independence by construction: the detector runs on its own fixed time grid
(``comb_grid_s`` = 10 ms): the control-rate readings are averaged over each grid
interval (100 Hz: one reading, 1000 Hz: ten), so every filter, lag, window and
persistence is the same at 100-1000 Hz and only the noise (lower at higher
rates) differs.  The velocity filter is critically damped, discretised exactly
(first-order hold) on the grid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from walker_qp.config import TriggerConfig
from walker_qp.xcom import foh

if TYPE_CHECKING:
    from walker_qp.triggers import TriggerInputs

Array = NDArray[np.float64]
#: (name, axis in (forward, lateral), sign) of the four fall directions.
DIRECTIONS: tuple[tuple[str, int, float], ...] = (
    ("forward", 0, 1.0),
    ("backward", 0, -1.0),
    ("left", 1, 1.0),
    ("right", 1, -1.0),
)
#: How often the stride period is re-estimated [s].
PERIOD_UPDATE_S = 0.1


def stride_comb(v: Array, lag_h: int, lag_t: float, gain: Sequence[float] = (1.0, 1.0)) -> Array:
    """``[v(t) - v(t-H)] - g [v(t-T) - v(t-T-H)]`` on a history ``v`` (oldest first, rows = samples).

    ``lag_h`` is ``H`` in samples, ``lag_t`` is ``T`` in samples (fractional:
    linear interpolation), both counted back from the newest row; ``gain`` is ``g``
    per column (:func:`prediction_gain`; 1: the plain comb, bit for bit).  The
    array of :func:`stride_comb_floats`.
    """
    return np.array(stride_comb_floats(v, lag_h, lag_t, gain))


def stride_comb_floats(v: Array, lag_h: int, lag_t: float, gain: Sequence[float] = (1.0, 1.0)) -> list[float]:
    """:func:`stride_comb` as Python floats, one per column of ``v`` (the trigger's hot path).

    Row by row in Python floats (issue #13): the same elementwise operations, in the same
    order, as on numpy rows.
    """
    n = v.shape[0] - 1
    if v.shape[1] == 2:  # the trigger's (forward, lateral): the same operations written out per column
        return _comb_xy(v, n, lag_h, lag_t, gain)

    def at(lag: float) -> list[float]:
        pos = n - lag
        i = math.floor(pos)
        f = pos - i
        a: list[float] = v[i].tolist()
        if f == 0.0:
            return a
        b: list[float] = v[i + 1].tolist()
        return [p + f * (q - p) for p, q in zip(a, b, strict=True)]

    now, back = v[n].tolist(), v[n - lag_h].tolist()
    then, before = at(lag_t), at(lag_t + lag_h)
    return [(a - b) - g * (c - d) for a, b, c, d, g in zip(now, back, then, before, gain, strict=True)]


def _row_at(v: Array, pos: float) -> tuple[float, float]:
    """The two-column history at the fractional row ``pos``: the row itself, or the linear
    interpolation of its two neighbours taken in one slice (the general form's operations)."""
    i = math.floor(pos)
    f = pos - i
    if f == 0.0:
        r0, r1 = v[i].tolist()
        return r0, r1
    (p0, p1), (q0, q1) = v[i : i + 2].tolist()
    return p0 + f * (q0 - p0), p1 + f * (q1 - p1)


def _comb_xy(v: Array, n: int, lag_h: int, lag_t: float, gain: Sequence[float]) -> list[float]:
    """:func:`stride_comb_floats` of a two-column history: each lagged row and its neighbour in one
    slice (both interpolation points), the operations of the general form in its order per column."""
    a0, a1 = v[n].tolist()
    b0, b1 = v[n - lag_h].tolist()
    c0, c1 = _row_at(v, n - lag_t)
    d0, d1 = _row_at(v, n - (lag_t + lag_h))
    g0, g1 = gain
    return [(a0 - b0) - g0 * (c0 - d0), (a1 - b1) - g1 * (c1 - d1)]


def prediction_gain(cross: float, e_ref: float) -> float:
    """How much of the stride's prediction the recent gait still follows: ``clip(cross / e_ref, 0, 1)``.

    The least-squares coefficient of the torso's velocity changes over ``H`` in a
    recent window on the same changes one stride earlier (``cross``: the sum of
    their products, ``e_ref``: the sum of squares of the earlier ones).  A gait
    that repeats itself gives 1; a pause or the end of walking (the torso slows
    and its sway dies out) or a gait that no longer follows its last stride gives
    less, down to 0, and the comb predicts only that share of the last stride; it
    never predicts more than the stride itself (at most 1).  No earlier change
    (``e_ref`` 0): nothing to scale, 1.
    """
    if not e_ref > 0.0:
        return 1.0
    return min(1.0, max(0.0, cross / e_ref))


def amdf_work_size(lo: int, hi: int, window: int) -> int:
    """Floats of the ``work`` buffer :func:`amdf_period` needs for lags ``lo..hi`` over ``window`` samples."""
    return (hi - lo + 1) * (2 * window + 1)


def amdf_period(lateral: Array, lo: int, hi: int, window: int, work: Array | None = None) -> float | None:
    """Stride period [samples]: the lag in ``[lo, hi]`` minimising the mean squared difference
    ``(x(s) - x(s - L))^2`` over the newest ``window`` samples of ``lateral``.

    The first local minimum within 20 % of the global one wins (a multiple of the
    period is as good a predictor; the period itself is the shortest); refined by
    a parabola through the three neighbouring lags.  None without enough history
    or without any sway (flat).

    All lags at once (issue #13): the lagged windows are one strided view of ``lateral``, copied
    into a (lags, window) buffer beside the newest window repeated, subtracted in one call, and
    each row's sum of squares is ``np.vecdot`` -- numpy's dot product of each row with itself
    (the BLAS ``ddot`` ``np.dot`` calls), so every sum is the one the per-lag loop
    ``np.dot(d, d)`` made, bit for bit (``tests/test_stride_comb.py``).  Both operands of the
    subtraction are contiguous and of one shape: a broadcast or strided operand would make the
    ufunc allocate 64 kB iteration buffers per call.  ``work`` (:func:`amdf_work_size` floats,
    ~0.26 MB for the default lags) makes it allocation-free, so the control loop allocates
    nothing here.
    """
    n = lateral.shape[0]
    hi = min(hi, n - window - 1)  # a short history searches the lags it holds
    if hi < lo + 2:
        return None
    m = hi - lo + 1
    if work is None:
        work = np.empty(amdf_work_size(lo, hi, window))
    e = work[:m]
    d = work[m : m + m * window].reshape(m, window)
    now = work[m + m * window : m + 2 * m * window].reshape(m, window)
    lateral = np.ascontiguousarray(lateral, dtype=float)  # no copy when it already is (the trigger's)
    step = lateral.itemsize
    # row j: lateral[n - window - (lo + j) : n - (lo + j)], the window lo + j samples back (a view on
    # lateral's buffer: ``np.ndarray`` on it allocates nothing, ``as_strided`` would make ~2 kB of objects)
    lagged = np.ndarray(
        (m, window), dtype=float, buffer=lateral, offset=(n - window - lo) * step, strides=(-step, step)
    )
    d[...] = lagged
    now[...] = lateral[n - window :]
    np.subtract(now, d, out=d)
    np.vecdot(d, d, out=e)
    best = float(e.min())
    if best <= 0.0 or float(e.max()) <= 1.2 * best:
        return None
    k = int(np.flatnonzero(e <= 1.2 * best)[0])
    while k + 1 < e.size and e[k + 1] < e[k]:
        k += 1
    lag = float(lo + k)
    if 0 < k < e.size - 1:
        em, e0, ep = e[k - 1 : k + 2].tolist()  # Python floats: the same operations as on numpy scalars
        den = em - 2.0 * e0 + ep
        if den > 0.0:
            lag += 0.5 * (em - ep) / den
    return lag


class StrideCombTrigger:
    """Torso velocity change against the stride-periodic prediction, four directions.

    Parameters
    ----------
    cfg
        The ``[trigger]`` configuration (its ``comb_*`` keys).
    dt_s
        Control period [s] (unused: the detector runs on its own ``comb_grid_s`` grid).
    gain
        Scale the stride's prediction by :func:`prediction_gain` (default); False is the plain comb,
        ``g = 1``, whose features the learned detector was fitted on.

    Attributes
    ----------
    residual
        ``(forward, lateral)`` comb residual ``r`` [m/s] at the newest grid sample.
    floor
        ``(forward, lateral)`` innovation floor [m/s]: ``comb_innovation_sigmas`` x the residual's RMS.
    period_s
        Current stride period estimate [s].
    fired_axis
        ``forward``/``backward``/``left``/``right`` of the firing direction.
    """

    name = "stride_comb"

    def __init__(self, cfg: TriggerConfig, dt_s: float | None = None, gain: bool = True) -> None:
        self.cfg = cfg
        self.use_gain = gain
        g = cfg.comb_grid_s
        self.grid_s = g
        w = cfg.comb_filter_bandwidth_rad_s
        ad, b0, b1 = foh(np.array([[0.0, 1.0], [-w * w, -2.0 * w]]), np.array([[0.0], [w * w]]), g)
        self.ad, self.b0, self.b1 = ad, b0[:, 0], b1[:, 0]
        self._b = (*self.b0.tolist(), *self.b1.tolist())
        self._ad_state = np.zeros((2, 2))  # Ad state', preallocated
        self.lag_h = max(1, round(cfg.comb_window_s / g))
        self.lo = max(1, round(cfg.comb_stride_min_s / g))
        self.hi = max(self.lo + 2, round(cfg.comb_stride_max_s / g))
        self.window = max(2, round(cfg.comb_period_window_s / g))
        self.gain_w = max(1, round(cfg.comb_gain_window_s / g))
        # the period search's window, or the gain's reference window (H old, one stride back, each
        # sample a change over H), behind the longest stride
        self.n_hist = max(self.window, self.gain_w + self.lag_h) + self.hi + self.lag_h + 4
        self.work = np.empty(amdf_work_size(self.lo, self.hi, self.window))  # amdf_period's buffers
        self.every = max(1, round(PERIOD_UPDATE_S / g))
        self.persist = max(1, round(cfg.comb_persist_s / g))
        self.gap = max(1, round(cfg.comb_innovation_gap_s / g))
        self.k_var = 1.0 - math.exp(-g / cfg.comb_innovation_time_s)
        self.thresholds = {
            "forward": cfg.comb_forward_mps,
            "backward": cfg.comb_backward_mps,
            "left": cfg.comb_lateral_mps,
            "right": cfg.comb_lateral_mps,
        }
        self.reset()

    def reset(self) -> None:
        """Forget every filter state and the history (the period restarts from its prior)."""
        self.bin = -1  # the current grid interval's index (-1: none yet)
        self.acc = [0.0, 0.0, 0.0]  # sum of (x, y, heading) over the current grid interval (floats)
        self.acc_n = 0
        self.state = np.zeros((2, 2))  # (x, y) rows: filtered position, velocity
        self._state_flat = self.state.reshape(-1)  # a view: slice assignment into it allocates nothing
        self.u_prev: tuple[float, float] | None = None  # the last grid sample (the hold's first input)
        self.hist = np.zeros((self.n_hist, 2))
        # (forward, lateral) velocity change over H, per row of hist (kept with the gain only: its data)
        self.ah = np.zeros((self.n_hist, 2))
        self.gain = np.ones(2)  # (forward, lateral) share of the stride's prediction kept (prediction_gain)
        self.lateral = np.zeros(self.n_hist)
        self.count = 0  # grid samples seen
        self.period_s = 2.0 * self.cfg.sgc_step_time_s
        self.period_known = False
        self.residual = np.zeros(2)
        self.floor = np.zeros(2)  # the innovation floor under the thresholds [m/s]
        # the residual's last gap + 1 grid samples, a ring of float pairs
        self.res_hist: list[tuple[float, float]] = [(0.0, 0.0)] * (self.gap + 1)
        self.judged = 0  # residuals computed
        self.var_weight = 0.0
        # EMA of the residual's square, gap old: the gait's own prediction error (floats: the hot path)
        self._res_var = (0.0, 0.0)
        self.over = {d: 0 for d, _, _ in DIRECTIONS}
        self.fired_axis = ""
        self.score = 0.0
        self.heading_ref: float | None = None

    @property
    def judging(self) -> bool:
        """True once the gait has shown its period and the warm-up is over (decisions are made)."""
        c = self.cfg
        return (
            self.period_known
            and self.count * self.grid_s >= c.comb_warmup_s
            and self.judged * self.grid_s >= c.comb_innovation_gap_s + 0.5 * c.comb_innovation_time_s
        )

    @property
    def res_var(self) -> Array:
        """EMA of the residual's square per axis, ``gap`` samples old [(m/s)^2] (not bias-corrected:
        divide by :attr:`var_weight`)."""
        return np.array(self._res_var)

    @property
    def residual_rms(self) -> tuple[float, float]:
        """The residual's RMS per axis [m/s], ``sqrt(res_var / var_weight)`` (the EMA bias-corrected),
        as floats; ``(0, 0)`` before the first update.  ``np.sqrt(res_var / var_weight)`` elementwise:
        the same IEEE division and square root per axis."""
        w = self.var_weight
        if not w > 0.0:
            return 0.0, 0.0
        v0, v1 = self._res_var
        return math.sqrt(v0 / w), math.sqrt(v1 / w)

    @property
    def value(self) -> float:
        """Largest ``|r| / threshold`` at the newest grid sample (> 1: over a threshold)."""
        return self.score

    def _grid_sample(self, z0: float, z1: float, heading: float) -> bool:
        """One grid sample ``(z0, z1)``: filter, heading frame, history, period, comb; True when a direction fires.

        Elementwise work in Python floats (issue #13): each is the one IEEE operation numpy's
        elementwise call made, in the same order; the products and sums over arrays (the filter's
        product, the gain's einsum, the period search's dot products) stay numpy's.
        """
        if self.u_prev is None:
            self.state[:, 0], self.state[:, 1] = (z0, z1), 0.0
            self.u_prev = (z0, z1)
        # state <- (Ad state')' + u_prev b0' + z b1' (first-order hold): the product into a buffer (np.dot:
        # the same BLAS dgemm as np.matmul, at half its call cost), the rest in floats, the same operations
        # in the same order as with numpy's outer products
        (px, py), (vx, vy) = np.dot(self.ad, self.state.T, out=self._ad_state).tolist()
        u0, u1 = self.u_prev
        b00, b01, b10, b11 = self._b
        vx, vy = (vx + u0 * b01) + z0 * b11, (vy + u1 * b01) + z1 * b11
        self._state_flat[:] = ((px + u0 * b00) + z0 * b10, vx, (py + u1 * b00) + z1 * b10, vy)
        self.u_prev = (z0, z1)
        c, s = math.cos(heading), math.sin(heading)
        row = (c * vx + s * vy, -s * vx + c * vy)
        hist, grid = self.hist, self.grid_s
        count = self.count
        gain = self.use_gain  # the velocity changes over H are the gain's regression data only
        if count < self.n_hist:
            k = count
        else:
            hist[:-1] = hist[1:]
            if gain:
                self.ah[:-1] = self.ah[1:]
            k = self.n_hist - 1
        hist[k] = row
        if gain and k >= self.lag_h:
            fb, lb = hist[k - self.lag_h].tolist()
            self.ah[k] = (row[0] - fb, row[1] - lb)
        count += 1
        self.count = count
        n = k + 1  # rows of history held
        h = hist[:n]
        if count % self.every == 0:
            lateral = self.lateral[:n]
            lateral[:] = h[:, 1]  # contiguous, for the period search
            lag = amdf_period(lateral, self.lo, self.hi, self.window, self.work)
            if lag is not None:
                self.period_s = lag * grid
                self.period_known = True
        period = self.period_s / grid  # [grid samples]
        if n < period + self.lag_h + 2:
            self.residual[:] = 0.0
            return False
        # the gain (prediction_gain): the regression of the velocity changes over the gain window, ending
        # comb_persist_s ago (the samples a decision is taken on are not in it), on the same window one
        # stride earlier
        end = n - self.persist
        ref_end = end - round(period)
        gw = self.gain_w
        if self.use_gain and ref_end - gw >= self.lag_h:
            x = self.ah[end - gw : end]
            y = self.ah[ref_end - gw : ref_end]
            cf, cl = np.einsum("ij,ij->j", x, y).tolist()
            ef, el = np.einsum("ij,ij->j", y, y).tolist()
            gf, gl = prediction_gain(cf, ef), prediction_gain(cl, el)
        else:
            gf = gl = 1.0
        self.gain[:] = (gf, gl)
        r0, r1 = stride_comb_floats(h, self.lag_h, period, (gf, gl))
        self.residual[:] = (r0, r1)
        # the innovation test: the comb's recent prediction error (RMS, gap old so a fall's own rise does
        # not raise it before it is judged) sets a floor of comb_innovation_sigmas x RMS under the threshold
        judged = self.judged
        ring = self.res_hist
        slot = judged % len(ring)
        old = ring[slot]
        ring[slot] = (r0, r1)
        self.judged = judged = judged + 1
        if judged > self.gap + 1:  # ``old`` is a residual gap + 1 samples back
            kv = self.k_var
            o0, o1 = old
            v0, v1 = self._res_var
            v0, v1 = v0 + kv * (o0 * o0 - v0), v1 + kv * (o1 * o1 - v1)
            self._res_var = (v0, v1)
            self.var_weight += kv * (1.0 - self.var_weight)  # the EMA's bias correction (its start at 0)
        # judged once the gait has shown its period and its prediction error has been measured
        if not self.judging:
            return False
        v0, v1 = self._res_var
        w = max(self.var_weight, 1e-12)
        sigmas = self.cfg.comb_innovation_sigmas
        f0, f1 = math.sqrt(v0 / w) * sigmas, math.sqrt(v1 / w) * sigmas  # IEEE sqrt, as numpy's
        self.floor[:] = (f0, f1)
        floors, res = (f0, f1), (r0, r1)
        over, thresholds = self.over, self.thresholds
        fired, best = False, 0.0
        for name, i, sign in DIRECTIONS:
            r = sign * res[i] / max(thresholds[name], floors[i])
            best = max(best, r)
            over[name] = over[name] + 1 if r > 1.0 else 0
            if over[name] >= self.persist and not fired:
                fired = True
                self.fired_axis = name
        self.score = best
        return fired

    def update(self, inp: TriggerInputs) -> bool:
        """One control cycle; True when a fall is detected.

        The cycle's reading joins the current grid interval; when the interval is
        complete its mean is one grid sample.  An invalid (NaN) reading is left out
        of the mean: it is no evidence of a fall (the controller counts it).
        """
        reading = inp.torso_reading_m if inp.torso_reading_m is not None else inp.position_m
        heading = inp.walker_heading_rad if inp.walker_heading_rad is not None else inp.heading_rad
        b = math.floor(float(inp.t_s) / self.grid_s + 1e-9)
        fired = False
        bin_ = self.bin
        if bin_ >= 0 and b != bin_:
            n = self.acc_n
            if n > 0:
                # the interval's mean: the same divisions numpy's ``acc / n`` makes, in floats
                ax, ay, ah = self.acc
                fired = self._grid_sample(ax / n, ay / n, ah / n)
                self.acc = [0.0, 0.0, 0.0]
                self.acc_n = 0
            else:
                self.fired_axis = ""
        self.bin = b
        if not fired:
            self.fired_axis = ""
        # Python floats (issue #13): numpy's all(isfinite) and in-place add cost microseconds here
        r = reading.tolist() if isinstance(reading, np.ndarray) else list(reading)
        if all(map(math.isfinite, r)) and math.isfinite(heading):
            ref = self.heading_ref
            if ref is None:
                ref = heading
            # unwrap the heading against the last one so the interval's mean is not torn at +-pi
            hd = ref + math.remainder(heading - ref, 2.0 * math.pi)
            self.heading_ref = hd
            acc = self.acc
            acc[0] += float(r[0])
            acc[1] += float(r[1])
            acc[2] += hd
            self.acc_n += 1
        return fired
