"""State estimation: odometry from the wheel encoders and the triple-integrator
Kalman filter per axis (thesis ch. 6, eqs 6.1-6.9).

The filter is designed and checked with filterpy (:func:`make_axis_filter`,
:class:`StateEstimator`).  The control loop runs the same filter as
:class:`KalmanBank`: the covariance recursion of a linear Kalman filter does not
depend on the measurements, so its gain sequence ``K_1, K_2, ...`` is computed
once, ahead of the loop, by filterpy's own equations (:func:`gain_schedule`,
until the gain reaches its fixed point -- the steady-state gain of the DARE,
eq 6.9), and each cycle only applies ``x <- F x; x <- x + K_k (z - H x)`` to all
axes in one numpy operation.  Same numbers, transient included
(``tests/test_estimator_equivalence.py``), at a fraction of the cost and with no
allocation per cycle.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from walker_qp.config import EstimatorConfig, SensorConfig
from walker_qp.kinematics import PACK3, CasterFrame, Kinematics

if TYPE_CHECKING:  # filterpy is imported where a filterpy filter is built: its package pulls in
    # scipy.stats (about 0.4 s of the run's start-up) and the hot path never needs it
    from filterpy.kalman import KalmanFilter

Array = NDArray[np.float64]


def triple_integrator(dt_s: float) -> tuple[Array, Array]:
    """Prediction and jerk-input matrices ``F``, ``G`` of eq 6.3.

    ``G = [0, dt^2/2, dt]`` as printed in eq 6.3 (the jerk input is zero in use,
    so the missing ``dt^3/6`` in the position row never matters).
    """
    f = np.array([[1.0, dt_s, 0.5 * dt_s**2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    g = np.array([[0.0], [0.5 * dt_s**2], [dt_s]])
    return f, g


def thesis_noise(cfg: EstimatorConfig) -> tuple[Array, float]:
    """``Q_d = q I`` (eq 6.6) and ``R_d`` (eq 6.7) of the thesis's walker filter."""
    return cfg.process_noise_q * np.eye(3), cfg.measurement_noise_r


def torso_noise(cfg: EstimatorConfig, dt_s: float) -> tuple[Array, float]:
    """White-jerk process noise (the jerk input of eq 6.2-6.3) and the reading's variance.

    The thesis's ``Q_d = 0.1 I`` puts most of the uncertainty on the position
    itself, so velocity and acceleration lag by seconds; the SGC needs the
    torso's acceleration within a fraction of a step, so the torso filter uses
    the jerk-driven model: filterpy's ``Q_discrete_white_noise(dim=3, dt, var)``
    (Bar-Shalom p. 274), written out with filterpy's own expressions so start-up
    does not import filterpy; ``tests/test_estimator_equivalence.py`` checks the
    two are the same bits.
    """
    dt = dt_s
    q = [[0.25 * dt**4, 0.5 * dt**3, 0.5 * dt**2], [0.5 * dt**3, dt**2, dt], [0.5 * dt**2, dt, 1]]
    return np.array(q, dtype=float) * cfg.torso_jerk_std**2, cfg.torso_measurement_std_m**2


def encoder_noise(cfg: EstimatorConfig, sensor: SensorConfig, dt_s: float) -> tuple[Array, float]:
    """Process and measurement noise of one wheel's encoder filter (:class:`EncoderFilter`).

    Continuous white jerk of spectral density ``estimator.encoder_jerk_density``
    (``filterpy.common.Q_continuous_white_noise``: the same model at every rate) and the
    reading's variance from the datasheet, ``(sensor.encoder_accuracy_m / 3)^2`` (section
    3.3's +-1 cm as a 3-sigma bound, as the simulator draws it).  The ``Q`` is written out
    with filterpy's own expressions (``dim=3``) so start-up does not import filterpy;
    ``tests/test_estimator_equivalence.py`` checks the two are the same bits.
    """
    dt = dt_s
    q = [
        [(dt**5) / 20.0, (dt**4) / 8.0, (dt**3) / 6.0],
        [(dt**4) / 8.0, (dt**3) / 3.0, (dt**2) / 2.0],
        [(dt**3) / 6.0, (dt**2) / 2.0, dt],
    ]
    return np.array(q, dtype=float) * cfg.encoder_jerk_density, (sensor.encoder_accuracy_m / 3.0) ** 2


def make_axis_filter(
    cfg: EstimatorConfig,
    dt_s: float,
    position0: float = 0.0,
    noise: tuple[Array, float] | None = None,
    h: Array | None = None,
) -> KalmanFilter:
    """One axis's Kalman filter: state ``[p, v, a]``, ``F`` of eq 6.3, ``H = [1 0 0]``
    (eq 6.7) unless ``h`` says otherwise; noise ``(Q_d, R_d)`` defaults to the
    thesis's (eqs 6.6-6.7).
    """
    from filterpy.kalman import KalmanFilter  # the reference filter only (see the module docstring)

    q, r = thesis_noise(cfg) if noise is None else noise
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.F, _ = triple_integrator(dt_s)
    kf.H = np.array([[1.0, 0.0, 0.0]]) if h is None else np.asarray(h, dtype=float).reshape(1, 3)
    kf.Q = q
    kf.R = np.array([[r]])
    kf.x = np.array([[position0], [0.0], [0.0]])
    kf.P = np.eye(3)
    return kf


#: Longest gain schedule computed before the gain is taken as converged (steps).
MAX_SCHEDULE_STEPS = 200_000


def gain_schedule(f: Array, h: Array, q: Array, r: float, p0: Array) -> tuple[Array, bool]:
    """Kalman gains ``K_1, …, K_n`` of filterpy's ``KalmanFilter`` from ``P_0 = p0``.

    One ``predict()`` then ``update(z)`` per step: ``P <- F P F' + Q`` (eq 6.5);
    ``S = H P H' + R``; ``K = P H' / S``; ``P <- P - K S K'`` (eqs 6.7-6.9; the
    Joseph form filterpy uses is the same matrix for the optimal gain).  None of it
    depends on ``z``, so the sequence is the filter's, whatever it will measure.
    The recursion runs on the six entries of the symmetric ``P`` in floats (a
    step costs a few microseconds; at 1 kHz the walker's filter needs ~17 000 of
    them before start-up).  It stops at the first step whose gain equals the
    previous one within 4 ulp: from there on every gain is the steady-state one
    (the DARE's, eq 6.9), so applying the last row forever is exact.

    Returns
    -------
    gains
        (n, 3) gain per step, ``gains[k]`` used by the ``k+1``-th update.
    converged
        False if :data:`MAX_SCHEDULE_STEPS` ran out first (the last gain is then used
        from there on; never the case for the thesis's filters, see the tests).
    """
    (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = np.asarray(f, dtype=float).tolist()
    h0, h1, h2 = np.asarray(h, dtype=float).reshape(3).tolist()
    qm = np.asarray(q, dtype=float)
    q00, q01, q02, q11, q12, q22 = (float(qm[i, j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
    pm = np.asarray(p0, dtype=float)
    p00, p01, p02, p11, p12, p22 = (float(pm[i, j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
    r = float(r)
    tol = 4.0 * float(np.finfo(float).eps)
    gains: list[tuple[float, float, float]] = []
    k0 = k1 = k2 = math.nan
    for _ in range(MAX_SCHEDULE_STEPS):
        # M = F P, then P <- M F' + Q (symmetric: six entries)
        m00 = f00 * p00 + f01 * p01 + f02 * p02
        m01 = f00 * p01 + f01 * p11 + f02 * p12
        m02 = f00 * p02 + f01 * p12 + f02 * p22
        m10 = f10 * p00 + f11 * p01 + f12 * p02
        m11 = f10 * p01 + f11 * p11 + f12 * p12
        m12 = f10 * p02 + f11 * p12 + f12 * p22
        m20 = f20 * p00 + f21 * p01 + f22 * p02
        m21 = f20 * p01 + f21 * p11 + f22 * p12
        m22 = f20 * p02 + f21 * p12 + f22 * p22
        p00 = m00 * f00 + m01 * f01 + m02 * f02 + q00
        p01 = m00 * f10 + m01 * f11 + m02 * f12 + q01
        p02 = m00 * f20 + m01 * f21 + m02 * f22 + q02
        p11 = m10 * f10 + m11 * f11 + m12 * f12 + q11
        p12 = m10 * f20 + m11 * f21 + m12 * f22 + q12
        p22 = m20 * f20 + m21 * f21 + m22 * f22 + q22
        # update: P H', S, K, P <- P - (P H')(P H')' / S
        a0 = p00 * h0 + p01 * h1 + p02 * h2
        a1 = p01 * h0 + p11 * h1 + p12 * h2
        a2 = p02 * h0 + p12 * h1 + p22 * h2
        sv = h0 * a0 + h1 * a1 + h2 * a2 + r
        n0, n1, n2 = a0 / sv, a1 / sv, a2 / sv
        p00, p01, p02 = p00 - n0 * a0, p01 - n0 * a1, p02 - n0 * a2
        p11, p12, p22 = p11 - n1 * a1, p12 - n1 * a2, p22 - n2 * a2
        gains.append((n0, n1, n2))
        if abs(n0 - k0) <= tol * abs(n0) and abs(n1 - k1) <= tol * abs(n1) and abs(n2 - k2) <= tol * abs(n2):
            return np.array(gains), True
        k0, k1, k2 = n0, n1, n2
    return np.array(gains), False


@lru_cache(maxsize=32)
def _cached_schedule(key: tuple[float, ...]) -> tuple[Array, bool]:
    f = np.array(key[0:9]).reshape(3, 3)
    h = np.array(key[9:12])
    q = np.array(key[12:21]).reshape(3, 3)
    gains, ok = gain_schedule(f, h, q, key[21], np.array(key[22:31]).reshape(3, 3))
    gains.setflags(write=False)
    return gains, ok


def cached_gain_schedule(f: Array, h: Array, q: Array, r: float, p0: Array) -> tuple[Array, bool]:
    """:func:`gain_schedule`, memoised per process (a sweep's trials share one)."""
    key = (*np.ravel(f).tolist(), *np.ravel(h).tolist(), *np.ravel(q).tolist(), float(r), *np.ravel(p0).tolist())
    return _cached_schedule(tuple(float(v) for v in key))


class _AxisStates:
    """Views of the per-axis state ``(n_axes, 3)``: position, velocity, acceleration columns."""

    state: Array

    @property
    def position(self) -> Array:
        return self.state[:, 0]

    @property
    def velocity(self) -> Array:
        return self.state[:, 1]

    @property
    def acceleration(self) -> Array:
        return self.state[:, 2]


class KalmanBank(_AxisStates):
    """Several axes' triple-integrator Kalman filters (eqs 6.4-6.9) run as one.

    Numerically the filter of :func:`make_axis_filter` per axis (same ``F``,
    ``H``, ``Q``, ``R``, ``P_0 = I``), with the gains precomputed by
    :func:`gain_schedule`: each :meth:`update` is the predict (eq 6.4) and the
    correction (eq 6.8) of every axis in a handful of numpy operations into
    preallocated arrays.

    Parameters
    ----------
    cfg, dt_s, noise, h_rows, axes
        As :class:`StateEstimator`.

    Attributes
    ----------
    state
        (axes, 3): rows axis, columns ``p, v, a`` (the array :meth:`update` returns,
        updated in place).
    """

    def __init__(
        self,
        cfg: EstimatorConfig,
        dt_s: float,
        pose0: Array | None = None,
        noise: tuple[Array, float] | None = None,
        axes: int = 3,
        h_rows: list[Array | None] | None = None,
    ) -> None:
        self.axes = axes
        q, r = thesis_noise(cfg) if noise is None else noise
        f, _ = triple_integrator(dt_s)
        hs = [
            np.array([1.0, 0.0, 0.0]) if h is None else np.asarray(h, dtype=float).reshape(3)
            for h in (h_rows or [None] * axes)
        ]
        scheds = [cached_gain_schedule(f, h, q, r, np.eye(3)) for h in hs]
        self.converged = all(ok for _, ok in scheds)
        n = max(len(g) for g, _ in scheds)
        table = np.empty((n, axes, 3))
        for i, (g, _) in enumerate(scheds):
            table[: len(g), i] = g
            table[len(g) :, i] = g[-1]  # steady state from here on
        self.gains = table
        self.steady_gain = table[-1]
        self.schedule_steps = n
        self.ft = np.ascontiguousarray(f.T)
        self.h = np.array(hs)
        self._ht = np.ascontiguousarray(self.h.T)
        self.state = np.zeros((axes, 3))
        # scratch, all preallocated: a broadcast or a reduction along an axis would make numpy
        # allocate iterator buffers every call, so both are written as (axes x axes) products
        self._xp = np.zeros((axes, 3))
        self._hx = np.zeros((axes, axes))  # xp @ H': its diagonal is H_a x_a per axis
        self._hx_diag = self._hx.reshape(-1)[:: axes + 1]
        # row k of the gains (K_k of every axis, flat) read as floats straight from the table's buffer, one
        # struct call at byte k * 8 w (a row view and its tolist cost twice that; a list of the schedule's
        # floats made once read cold objects scattered over megabytes each cycle; issue #13)
        self._row_bytes = 8 * axes * 3
        self._gain_row: Callable[..., tuple[float, ...]] = struct.Struct(f"{3 * axes}d").unpack_from
        self._gain_buf = table.reshape(-1)  # C-contiguous (np.empty), a view of :attr:`gains`
        self._steady = tuple(self.steady_gain.ravel().tolist())
        self._xp_flat = self._xp.reshape(-1)  # a view (re-made by a SharedPrediction)
        # writes the state's floats into :attr:`state` as they are (a C-contiguous block of rows)
        self._pack: Callable[..., None] = struct.Struct(f"{3 * axes}d").pack_into
        #: the prediction made ahead for this cycle by a :class:`SharedPrediction` (None: make it here)
        self._ahead: SharedPrediction | None = None
        self._ahead_row = 0  # this bank's first row in it
        self._ahead_state: Array | None = None  # the state array it was made from
        self._ahead_fresh = False
        self.reset(pose0)

    def reset(self, pose0: Array | None = None) -> None:
        """Restart at ``pose0`` with zero velocity and acceleration, ``P = I``, gain step 0."""
        self._ahead_fresh = False
        self.state[...] = 0.0
        if pose0 is not None:
            self.state[:, 0] = np.asarray(pose0, dtype=float)[: self.axes]
        self.k = 0

    def predict(self) -> Array:
        """Predict only (eq 6.4), for a cycle without a reading; returns :attr:`state`.

        The gain step is not advanced: the next reading is corrected with the gain
        the schedule holds for it (exact once the gain has converged)."""
        self._ahead_fresh = False
        np.dot(self.state, self.ft, out=self._xp)
        self.state[...] = self._xp
        return self.state

    def update(self, z: Array) -> Array:
        """Predict and correct every axis with one reading each; returns :attr:`state`."""
        self.correct(np.asarray(z, dtype=float).reshape(self.axes).tolist())
        return self.state

    def correct(self, z: Sequence[float]) -> list[float]:
        """:meth:`update` with the readings as floats; returns the new state as floats, flat
        (``p, v, a`` of axis 0, then of axis 1, ...), and writes it into :attr:`state`.

        The prediction ``x <- F x`` and ``H F x`` (eq 6.4) are numpy's products (OpenBLAS uses FMA,
        floats would not: other bits); the correction ``x <- x + K_k (z - H x)`` (eq 6.8) is done in
        floats, the same IEEE operations numpy made (issue #13): the innovation is one subtraction
        per axis, the product ``diag(y) K`` of the numpy form is ``y_a K_aj`` rounded once (its other
        terms are exact zeros) and ``+ 0.0`` gives its zero the sign BLAS's zero-started sum gives
        it, and the sum one addition (``tests/test_estimator_equivalence.py`` holds the two forms to
        the same bits, transient included).
        """
        ahead = self._ahead
        if self._ahead_fresh and ahead is not None and self.state is self._ahead_state:
            # F x and H F x made ahead, from this very state (SharedPrediction)
            self._ahead_fresh = False
            xp, hx, o = ahead.xp_list, ahead.hx_list, self._ahead_row
        else:
            np.dot(self.state, self.ft, out=self._xp)  # x <- F x, per row (eq 6.4)
            np.dot(self._xp, self._ht, out=self._hx)
            xp, hx, o = self._xp_flat.tolist(), self._hx_diag.tolist(), 0
        k = self.k
        if k < self.schedule_steps:
            g: Sequence[float] = self._gain_row(self._gain_buf, k * self._row_bytes)
            self.k = k + 1
        else:
            g = self._steady
        i = 3 * o
        axes = self.axes
        # unrolled for the pose and torso banks (3 axes) and the encoder bank (4): the floats unpacked
        # once (a slice and an unpack instead of an index expression per entry; the same operations)
        if axes == 3:
            x0, x1, x2, x3, x4, x5, x6, x7, x8 = xp[i : i + 9]
            h0, h1, h2 = hx[o : o + 3]
            z0, z1, z2 = z
            g0, g1, g2, g3, g4, g5, g6, g7, g8 = g
            y0, y1, y2 = z0 - h0, z1 - h1, z2 - h2  # innovation (eq 6.8)
            new = [
                x0 + (y0 * g0 + 0.0),
                x1 + (y0 * g1 + 0.0),
                x2 + (y0 * g2 + 0.0),
                x3 + (y1 * g3 + 0.0),
                x4 + (y1 * g4 + 0.0),
                x5 + (y1 * g5 + 0.0),
                x6 + (y2 * g6 + 0.0),
                x7 + (y2 * g7 + 0.0),
                x8 + (y2 * g8 + 0.0),
            ]
        elif axes == 4:
            x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11 = xp[i : i + 12]
            h0, h1, h2, h3 = hx[o : o + 4]
            z0, z1, z2, z3 = z
            g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11 = g
            y0, y1, y2, y3 = z0 - h0, z1 - h1, z2 - h2, z3 - h3  # innovation (eq 6.8)
            new = [
                x0 + (y0 * g0 + 0.0),
                x1 + (y0 * g1 + 0.0),
                x2 + (y0 * g2 + 0.0),
                x3 + (y1 * g3 + 0.0),
                x4 + (y1 * g4 + 0.0),
                x5 + (y1 * g5 + 0.0),
                x6 + (y2 * g6 + 0.0),
                x7 + (y2 * g7 + 0.0),
                x8 + (y2 * g8 + 0.0),
                x9 + (y3 * g9 + 0.0),
                x10 + (y3 * g10 + 0.0),
                x11 + (y3 * g11 + 0.0),
            ]
        else:
            new = []
            for a in range(axes):
                y = z[a] - hx[o + a]
                j = 3 * a
                new += (
                    xp[i + j] + (y * g[j] + 0.0),
                    xp[i + j + 1] + (y * g[j + 1] + 0.0),
                    xp[i + j + 2] + (y * g[j + 2] + 0.0),
                )
        self._pack(self.state, 0, *new)
        return new


class SharedPrediction:
    """The predictions ``F x`` (eq 6.4) and ``H F x`` of several :class:`KalmanBank` s in one
    product each, made ahead of the cycle's readings (issue #13).

    A cycle's banks are corrected one after the other (the encoders' output is the odometry's
    input, the pose the walker filter's, its heading the torso reading's), but none of their
    predictions depends on this cycle's readings: :meth:`predict` makes all of them at the top
    of the cycle, two numpy products instead of two per bank.  The banks' states become rows of
    one array (:attr:`state`; each bank's :attr:`KalmanBank.state` is a view of its rows, updated
    in place as before).  Each row's product is the one the bank makes alone (a row of a BLAS
    product does not depend on the other rows: ``tests/test_estimator_equivalence.py`` checks the
    bits), and a bank whose state changed after :meth:`predict` (a reset, a predict-only cycle)
    predicts for itself as before.

    Parameters
    ----------
    banks
        Banks with the same ``F`` (the same period), in any order.
    """

    def __init__(self, banks: list[KalmanBank]) -> None:
        ft = banks[0].ft
        if any(b.ft.tobytes() != ft.tobytes() for b in banks):
            raise ValueError("SharedPrediction needs banks with the same F (the same period)")
        n = sum(b.axes for b in banks)
        self.banks = banks
        self.ft = ft
        self.state = np.zeros((n, 3))
        self._xp = np.zeros((n, 3))
        self._ht = np.ascontiguousarray(np.vstack([b.h for b in banks]).T)
        self._hx = np.zeros((n, n))  # xp @ H' of every row against every row: its diagonal is used
        hx_diag = self._hx.reshape(-1)[:: n + 1]
        self._hx_diag = hx_diag
        #: this cycle's predictions as floats (rows of :attr:`state` flat; the diagonal of ``H F x``)
        self.xp_list: list[float] = []
        self.hx_list: list[float] = []
        self._xp_flat = self._xp.reshape(-1)
        o = 0
        for b in banks:
            rows = slice(o, o + b.axes)
            self.state[rows] = b.state
            b.state, b._xp, b._ahead, b._ahead_row = self.state[rows], self._xp[rows], self, o
            b._xp_flat = b._xp.reshape(-1)  # a view of contiguous rows
            b._ahead_state = b.state
            o += b.axes

    def predict(self) -> None:
        """``F x`` and ``H F x`` of every bank's current state; each bank's next :meth:`KalmanBank.update` uses them."""
        np.dot(self.state, self.ft, out=self._xp)  # x <- F x, per row (eq 6.4)
        np.dot(self._xp, self._ht, out=self._hx)
        self.xp_list, self.hx_list = self._xp_flat.tolist(), self._hx_diag.tolist()
        for b in self.banks:
            b._ahead_fresh = True


class EncoderFilter:
    """The four wheel encoders through the thesis's Kalman form (eqs 6.2-6.9) before the odometry.

    Each wheel's position is a triple integrator (eq 6.3) read with ``H = [1 0 0]``;
    the noise model is :func:`encoder_noise` (continuous white jerk, the datasheet's
    reading variance), gains precomputed as in :class:`KalmanBank`.

    Why (issue 11): the odometry propagates the caster angles from the same wheel
    increments it turns into platform motion (eq 4.1), so a reading's noise ``n_k``
    enters both the angle used for the next interval and that interval's increment
    (``-n_k``).  The product has a nonzero mean, ``~ sigma^2 / D`` per cycle: with the
    +-1 cm encoders of section 3.3 (``sigma`` = 3.3 mm, ``D`` = 0.18 m) a pose drift of
    centimetres per second that grows with the control rate (measured: 0.3-0.65 m
    within a 10 s trial at 1 kHz, 3-7 cm at 100 Hz).  The filtered positions are
    smooth: the same product then shrinks as ``(omega dt)^2`` per cycle.
    """

    def __init__(self, cfg: EstimatorConfig, sensor: SensorConfig, dt_s: float) -> None:
        self.bank = KalmanBank(cfg, dt_s, noise=encoder_noise(cfg, sensor, dt_s), axes=4)
        self.enabled = cfg.encoder_filter
        self.started = False
        self.positions_m = [0.0, 0.0, 0.0, 0.0]

    def reset(self) -> None:
        self.bank.reset()
        self.started = False

    def update4(self, w0: float, w1: float, w2: float, w3: float) -> list[float]:
        """Filtered wheel positions [m] after this reading (the reading itself when disabled)."""
        if not self.enabled:
            self.positions_m = [w0, w1, w2, w3]
            return self.positions_m
        if not self.started:  # the first reading, or the first after an outage: start from it
            self.bank.reset(np.array([w0, w1, w2, w3]))
            self.started = True
        s = self.bank.correct((w0, w1, w2, w3))
        self.positions_m = [s[0], s[3], s[6], s[9]]
        return self.positions_m

    def predict(self) -> None:
        """A cycle without a valid reading: nothing to filter; start again at the next reading.

        Not a prediction (eq 6.4): an outage is a safe stop, so the wheels brake while a
        triple integrator would carry the speed and acceleration from before it, and the
        odometry would sum motion that did not happen (seen: a false fall trigger right after
        a 0.5 s outage).  The pose is held instead and the first reading after the outage
        gives the odometry the whole displacement at once, as the raw readings do.
        """
        self.started = False

    @property
    def speeds_mps(self) -> Array:
        """Filtered wheel speeds [m/s] (zeros when disabled)."""
        return self.bank.state[:, 1].copy() if self.enabled else np.zeros(4)


#: Fixed-point steps for the mid-interval caster angles of :meth:`Odometry.update4` (each one
#: shrinks the error by ~ the yaw change per cycle; two leave ~1e-8 rad at 0.6 rad/s and 100 Hz).
MID_ANGLE_ITERATIONS = 2


class Odometry:
    """Pose in the world from encoder wheel positions and the caster angles.

    Each cycle the wheel displacements give the platform's translation by the
    least-squares forward kinematics (:meth:`Kinematics.forward`) and its yaw
    change by the turn of the pivot-to-pivot baseline
    (:func:`walker_qp.kinematics.baseline_rotation`); the translation is rotated
    into the world at the mid-interval heading and summed.  The caster angles are
    propagated from the same displacements (:meth:`Kinematics.propagate_casters`).
    The least-squares residual is kept as a wheel-slip signal.
    """

    def __init__(
        self,
        kin: Kinematics,
        alphas0_rad: Array,
        pose0: Array | None = None,
        reference_readings: int = 1,
        reference_tolerance_m: float = math.inf,
    ) -> None:
        self.kin = kin
        self.frame: CasterFrame = kin.frame()
        self.reference_readings = max(1, int(reference_readings))
        self.reference_tolerance_m = reference_tolerance_m
        self._jw, self._baseline = kin.jw_rows, kin.baseline_m
        self._d = kin.geometry.wheel_separation_d_m
        self._d_inv = 1.0 / self._d
        bx, by = self._baseline
        self._bb = bx * bx + by * by  # |b|^2 of kinematics.baseline_turn's denominator
        self.pose = np.zeros(3)
        self.reset(alphas0_rad, pose0)

    def reset(self, alphas0_rad: Array, pose0: Array | None = None, wheel_positions_m: Array | None = None) -> None:
        """Restart from known caster angles and pose ``(x [m], y [m], psi [rad])``."""
        a1, a2 = np.asarray(alphas0_rad, dtype=float).tolist()
        self.pose[:] = 0.0 if pose0 is None else np.asarray(pose0, dtype=float)
        self._last: list[float] | None = (
            None if wheel_positions_m is None else np.asarray(wheel_positions_m, dtype=float).tolist()
        )
        self.residual: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
        self.frame.set(a1, a2)
        # the caster angles are homed against the wheel-pair differences of the first readings (their mean)
        self._ref_n = 0 if self._last is None else self.reference_readings
        self._ref = [0.0, 0.0]
        self._shift: tuple[float, float] | None = None

    @property
    def alphas_rad(self) -> Array:
        """Caster angles ``(alpha_1, alpha_2)`` [rad] (those the :attr:`frame` is built at)."""
        return np.array(self.frame.alphas_rad)

    @property
    def last_wheel_positions_m(self) -> Array | None:
        """The last encoder reading integrated, or None before the first."""
        return None if self._last is None else np.array(self._last)

    @property
    def residual_m(self) -> Array:
        """Least-squares wheel residual ``dw - T d`` of the last interval [m] (wheel-slip signal)."""
        return np.array(self.residual)

    @property
    def wheel_matrix(self) -> Array:
        """``T`` at the current caster angles, (4, 3) (built once per caster state)."""
        return self.frame.t

    def update(self, wheel_positions_m: Array) -> Array:
        """Integrate one encoder reading; returns the pose ``(x, y, psi)`` (updated in place)."""
        w0, w1, w2, w3 = np.asarray(wheel_positions_m, dtype=float).tolist()
        return self.update4(w0, w1, w2, w3)

    def update4(self, w0: float, w1: float, w2: float, w3: float) -> Array:
        """:meth:`update` with the four positions as floats (the controller's hot path)."""
        if self._ref_n < self.reference_readings:
            self._reference(w0 - w1, w2 - w3)
        last = self._last
        self._last = [w0, w1, w2, w3]
        if last is None:
            return self.pose
        l0, l1, l2, l3 = last
        d0, d1, d2, d3 = w0 - l0, w1 - l1, w2 - l2, w3 - l3
        fr = self.frame  # T at the caster angles of the interval's start
        # CasterFrame.forward, then CasterFrame.inverse of its twist (the residual), written out: the
        # same operations in the same order, without the calls and their tuples (issue #13)
        p0, p1, p2, p3, p4, p5, p6, p7, p8, p9, p10, p11 = fr.pinv_rows
        dx = p0 * d0 + p1 * d1 + p2 * d2 + p3 * d3
        dy = p4 * d0 + p5 * d1 + p6 * d2 + p7 * d3
        dpsi_ls = p8 * d0 + p9 * d1 + p10 * d2 + p11 * d3
        r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11 = fr.rows
        self.residual = (
            d0 - (r0 * dx + r1 * dy + r2 * dpsi_ls),
            d1 - (r3 * dx + r4 * dy + r5 * dpsi_ls),
            d2 - (r6 * dx + r7 * dy + r8 * dpsi_ls),
            d3 - (r9 * dx + r10 * dy + r11 * dpsi_ls),
        )
        a1, a2 = fr.alphas_rad
        # the yaw from the baseline's turn, not the least-squares Omega (kinematics.baseline_rotation):
        # the latter turns part of the along-baseline inconsistency into yaw, and a heading error then
        # grows through the caster angles in U-turns (issue 11: 125 deg on a validation session).
        # At the interval's mid caster angles: the start angles carry the last reading's error, which
        # this interval's increment carries with the opposite sign, and their product is a heading bias.
        # (kinematics.baseline_turn at three pairs of angles, written out: the pivot displacements
        # (kinematics.pivot_displacements) once, and at the start angles the frame's cos and sin,
        # computed when it was set at them; |b|^2 once at construction, the same number)
        bx, by = self._baseline
        bb = self._bb
        dinv = self._d_inv
        dd1, dd2 = d0 - d1, d2 - d3
        h1, h2 = 0.5 * dd1 * dinv, 0.5 * dd2 * dinv
        j00, j01, j10, j11 = self._jw
        lx1, ly1, lx2, ly2 = j00 * d0 + j01 * d1, j10 * d0 + j11 * d1, j00 * d2 + j01 * d3, j10 * d2 + j11 * d3
        cos, sin = math.cos, math.sin
        c1, s1, c2, s2 = fr.cs
        dpsi = 0.0  # set by the first pass (at the start angles), read from the second on
        for it in range(MID_ANGLE_ITERATIONS + 1):  # at the start angles, then at the mid angles
            if it:
                m1, m2 = a1 + h1 - 0.5 * dpsi, a2 + h2 - 0.5 * dpsi
                c1, s1, c2, s2 = cos(m1), sin(m1), cos(m2), sin(m2)
            ddx = (c2 * lx2 - s2 * ly2) - (c1 * lx1 - s1 * ly1)
            ddy = (s2 * lx2 + c2 * ly2) - (s1 * lx1 + c1 * ly1)
            dpsi = (bx * ddy - by * ddx) / bb
        pose = self.pose
        x, y, psi = pose.tolist()
        psi_mid = psi + 0.5 * dpsi
        c, s = cos(psi_mid), sin(psi_mid)
        PACK3(pose, 0, x + (c * dx - s * dy), y + (s * dx + c * dy), psi + dpsi)
        # Kinematics.caster_increments (kinematics.caster_rate of each ASOC), written out
        dsep = self._d
        n1, n2 = a1 + (dd1 / dsep - dpsi), a2 + (dd2 / dsep - dpsi)
        if self._shift is not None:  # the homing reference moved (:meth:`_reference`)
            n1, n2 = n1 - self._shift[0], n2 - self._shift[1]
            self._shift = None
        fr.set(n1, n2)
        return self.pose

    def _reference(self, diff1_m: float, diff2_m: float) -> None:
        """Average the homed wheel-pair differences ``w_i1 - w_i2`` over the first readings.

        Each ASOC's world heading is its homed angle plus ``((w_1 - w_2) - ref) / D`` (eq 4.1,
        summed), so an error in ``ref`` stays in the caster angle for good: the mean of the first
        :attr:`reference_readings` differences replaces the first one alone, and the caster angles
        move by the change of that mean.  A difference leaving the mean by more than
        :attr:`reference_tolerance_m` is a caster turning: the reference is kept from there on.
        """
        n, r = self._ref_n, self._ref
        if n == 0:
            self._ref, self._ref_n = [diff1_m, diff2_m], 1
            return
        if abs(diff1_m - r[0]) > self.reference_tolerance_m or abs(diff2_m - r[1]) > self.reference_tolerance_m:
            self._ref_n = self.reference_readings
            return
        m1, m2 = r[0] + (diff1_m - r[0]) / (n + 1), r[1] + (diff2_m - r[1]) / (n + 1)
        inv_d = self._d_inv
        self._shift = ((m1 - r[0]) * inv_d, (m2 - r[1]) * inv_d)  # taken off with this cycle's caster update
        self._ref, self._ref_n = [m1, m2], n + 1

    @property
    def last_positions(self) -> list[float] | None:
        """The last encoder reading as floats (no copy; do not modify)."""
        return self._last


class StateEstimator(_AxisStates):
    """Kalman filters on world ``x``, ``y`` (and heading ``psi``) (eqs 6.4-6.9).

    Attributes
    ----------
    position, velocity, acceleration
        (3,) estimates ``(x, y, psi)`` in [m], [m/s], [m/s^2] (rad for psi).
    """

    def __init__(
        self,
        cfg: EstimatorConfig,
        dt_s: float,
        pose0: Array | None = None,
        noise: tuple[Array, float] | None = None,
        axes: int = 3,
        h_rows: list[Array | None] | None = None,
    ) -> None:
        self.cfg, self.dt_s, self.noise, self.axes = cfg, dt_s, noise, axes
        self.h_rows = h_rows
        self.reset(pose0)

    def reset(self, pose0: Array | None = None) -> None:
        """Restart the filters at ``pose0`` with zero velocity and acceleration."""
        p0 = np.zeros(self.axes) if pose0 is None else np.asarray(pose0, dtype=float)[: self.axes]
        hs = self.h_rows or [None] * self.axes
        self.filters = [
            make_axis_filter(self.cfg, self.dt_s, float(p), self.noise, h) for p, h in zip(p0, hs, strict=True)
        ]
        self.state = np.zeros((self.axes, 3))  # rows: axis; cols: p, v, a
        self.state[:, 0] = p0

    def update(self, pose: Array) -> Array:
        """Predict (eq 6.4-6.5) and correct (eq 6.7-6.9) each axis with one pose reading."""
        for i, kf in enumerate(self.filters):
            kf.predict()
            kf.update(np.array([[pose[i]]]))
            self.state[i] = kf.x[:, 0]
        return self.state

    def correct(self, z: Sequence[float]) -> list[float]:
        """:meth:`update` with the readings as floats; the state as floats, flat (as :meth:`KalmanBank.correct`)."""
        return self.update(np.asarray(z, dtype=float)).ravel().tolist()
