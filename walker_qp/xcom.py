"""Extrapolated-centre-of-mass fall trigger (``trigger.kind = "xcom"``, the default).

Hof's extrapolated centre of mass (Hof, Gazendam, Sinke 2005, J Biomech 38:1-8)
of an inverted pendulum of length ``L`` is ``xi = x + v / omega0`` with
``omega0 = sqrt(g / L)``: the point over which the body would come to rest; a
fall is the XCoM leaving the region the gait keeps it in.  Here ``x, v`` are the
torso's position and velocity *relative to what the gait predicts*, in the
walker's heading frame (forward, lateral), so one physical criterion covers
left, right, forward and backward falls:

* **deviation** ``xi_dev = e + e' / omega0``: ``e`` the torso's displacement
  from its own moving midline (a second-order high-pass, ``s^2/(s+w_m)^2`` with
  ``w_m = 1/T_stride``: zero lag on a steady drift, so walking, turning and side
  steps have ``e`` near the sway only);
* **against the harness anchor** ``xi_rel = d + d' / omega0``: ``d`` the
  torso's displacement from the walker (``F/K``, section 5.2: where the harness
  rope hangs from), high-passed the same way so a steady push is not counted;
  gait sways the torso a few centimetres about the walker, a fall pulls it away;
* **stride comb** ``xi_comb = D + dV / omega0``: the torso's velocity minus its
  velocity one stride earlier (``dV``) and its progress over the last stride
  minus the one before (``D``): zero for any periodic gait (any sway shape,
  skew or one-sided asymmetry: Lemma 7.1's premise), and the fall's own
  displacement and velocity from the first cycle on.

A direction fires when either XCoM exceeds its threshold [m] for
``xcom_persist_s``.  The thresholds are the largest values of each feature
over the tuning population's no-fall walking times a margin
(``sim/tune_trigger.py``), so each is a distance in metres with a stated origin.

Rate independence: every filter is a continuous-time system discretised
exactly (first-order hold, :func:`foh`: the input is the line between samples), the comb reads its history at ``t - T``
by linear interpolation, the stride period comes from interpolated zero
crossings, and the persistence is in seconds: decisions agree across 100-1000 Hz
(tested).  The input is the raw torso reading ``p_walker + F/K + (b/K) v_walker``
(section 5.2), not a rate-tuned Kalman estimate.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from walker_qp.config import TriggerConfig

if TYPE_CHECKING:
    from walker_qp.triggers import TriggerInputs

Array = NDArray[np.float64]
G_MPS2 = 9.81
#: (name, axis index in (forward, lateral), sign): the four fall directions.
DIRECTIONS: tuple[tuple[str, int, float], ...] = (
    ("forward", 0, 1.0),
    ("backward", 0, -1.0),
    ("left", 1, 1.0),
    ("right", 1, -1.0),
)


def zoh(a: Array, b: Array, dt_s: float) -> tuple[Array, Array]:
    """Exact zero-order-hold discretisation ``x+ = Ad x + Bd u`` of ``x' = A x + B u``."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = a, b
    e = expm(big * dt_s)
    return e[:n, :n], e[:n, n:]


def foh(a: Array, b: Array, dt_s: float) -> tuple[Array, Array, Array]:
    """Exact first-order-hold discretisation ``x_k = Ad x_{k-1} + B0 u_{k-1} + B1 u_k``.

    The input is taken as the straight line between successive samples, so a
    ramp is followed exactly at every sampling rate (a zero-order hold delays it
    by half a sample and ripples).  From the augmented system ``[x, u, u']``.
    Memoised by the bytes of ``a``, ``b`` and ``dt_s`` (issue #13: scipy's ``expm`` of the
    small augmented matrix took 5-15 ms here, three of them per controller built, a
    sweep builds one per trial); each call returns fresh copies.
    """
    a = np.ascontiguousarray(a, dtype=float)
    b = np.ascontiguousarray(b, dtype=float)
    ad, b0, b1 = _foh_memo(a.tobytes(), a.shape, b.tobytes(), b.shape, float(dt_s))
    return ad.copy(), b0.copy(), b1.copy()


@lru_cache(maxsize=64)
def _foh_memo(
    a_bytes: bytes, a_shape: tuple[int, ...], b_bytes: bytes, b_shape: tuple[int, ...], dt_s: float
) -> tuple[Array, Array, Array]:
    """:func:`foh` computed once per ``(a, b, dt_s)`` (read-only arrays: callers get copies)."""
    a = np.frombuffer(a_bytes).reshape(a_shape)
    b = np.frombuffer(b_bytes).reshape(b_shape)
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n], big[:n, n : n + m], big[n : n + m, n + m :] = a, b, np.eye(m)
    e = expm(big * dt_s)
    e12, e13 = e[:n, n : n + m], e[:n, n + m :] / dt_s
    out = (e[:n, :n].copy(), e12 - e13, e13.copy())
    for arr in out:
        arr.setflags(write=False)
    return out


def xcom(position_m: float, velocity_mps: float, omega0_rad_s: float) -> float:
    """Extrapolated centre of mass ``x + v / omega0`` [m] (Hof 2005, eq 3)."""
    return position_m + velocity_mps / omega0_rad_s


class StateVariableFilter:
    """Critically damped second-order low-pass ``w^2/(s+w)^2`` with its derivative.

    State ``(y, y')`` per channel; ``y`` the filtered signal, ``y'`` its
    velocity.  Exact ZOH discretisation, so the response does not depend on the
    sampling rate (up to the half-sample hold delay).
    """

    def __init__(self, bandwidth_rad_s: float, dt_s: float, channels: int) -> None:
        w = bandwidth_rad_s
        self.ad, b0, b1 = foh(np.array([[0.0, 1.0], [-w * w, -2.0 * w]]), np.array([[0.0], [w * w]]), dt_s)
        self.b0, self.b1 = b0[:, 0], b1[:, 0]
        self._adt = self.ad.T  # a view, as the product was always written (``x @ Ad.T``)
        self._b = (*self.b0.tolist(), *self.b1.tolist())
        self.x = np.zeros((channels, 2))
        self._xa = np.zeros((channels, 2))  # x Ad', preallocated
        self._xa_flat = self._xa.reshape(-1)  # a view
        # writes the state's floats into :attr:`x` as they are (a C-contiguous block)
        self._pack: Callable[..., None] = struct.Struct(f"{2 * channels}d").pack_into
        self._u_prev = [0.0] * channels
        self.started = False

    @property
    def u_prev(self) -> Array:
        """The last input (one value per channel)."""
        return np.array(self._u_prev)

    def reset(self) -> None:
        self.started = False

    def update(self, u: Array | Sequence[float]) -> Array:
        """``x <- x Ad' + u_prev b0' + u b1'`` per channel (the first-order hold of :func:`foh`).

        In place: the returned :attr:`x` is the same array every call (:meth:`update_floats`).
        """
        self.update_floats(u.tolist() if isinstance(u, np.ndarray) else u)
        return self.x

    def update_floats(self, u: Sequence[float]) -> list[float]:
        """:meth:`update`; returns the new state as floats, flat (``y, y'`` of channel 0, then 1, ...).

        The product ``x Ad'`` is numpy's (a BLAS product into a preallocated array: ``np.dot``, the
        same ``dgemm`` as the ``@`` it replaces at half its call cost), the rest Python floats: the
        same products and sums, in the same order, as ``x @ Ad.T + np.outer(u_prev, b0) +
        np.outer(u, b1)`` (issue #13: several times cheaper on 2-4 channels;
        ``tests/test_hot_path.py`` holds the two to the same bits).
        """
        uu = list(map(float, u))
        if not self.started:
            self.x[:, 0], self.x[:, 1], self.started = uu, 0.0, True
            self._u_prev = uu
        np.dot(self.x, self._adt, out=self._xa)
        xa = self._xa_flat.tolist()
        b00, b01, b10, b11 = self._b
        prev = self._u_prev
        if len(uu) == 2:  # the speed observer's and the force filter's two channels: unrolled
            (a0, a1), (c0, c1) = prev, uu
            p0, v0, p1, v1 = xa
            out = [(p0 + a0 * b00) + c0 * b10, (v0 + a0 * b01) + c0 * b11, (p1 + a1 * b00) + c1 * b10]
            out.append((v1 + a1 * b01) + c1 * b11)
        else:
            out = []
            for i, (a, c) in enumerate(zip(prev, uu, strict=True)):
                out += ((xa[2 * i] + a * b00) + c * b10, (xa[2 * i + 1] + a * b01) + c * b11)
        self._pack(self.x, 0, *out)
        self._u_prev = uu
        return out


class HighPass2:
    """``s^2 / (s + w)^2`` on ``(X, V = X')`` per channel: the displacement from a
    moving midline that follows a steady drift without lag.

    Implemented as the midline ``m`` of the type-2 tracker
    ``m'' = w^2 (X - m) + 2 w (V - m')``; returns ``(X - m, V - m')``.  ``w``
    follows the stride period, so the discretisation is recomputed when it moves
    by more than 1 %.
    """

    def __init__(self, dt_s: float, channels: int) -> None:
        self.dt_s = dt_s
        self.w = -1.0
        self.m = np.zeros((channels, 2))
        self.started = False

    def _discretise(self, w: float) -> None:
        a = np.array([[0.0, 1.0], [-w * w, -2.0 * w]])
        b = np.array([[0.0, 0.0], [w * w, 2.0 * w]])
        self.ad, self.b0, self.b1 = foh(a, b, self.dt_s)
        self.w = w

    def update(self, x: Array, v: Array, w: float) -> tuple[Array, Array]:
        if abs(w - self.w) > 0.01 * w:
            self._discretise(w)
        u = np.stack([x, v], axis=1)
        if not self.started:
            self.m[:, 0], self.m[:, 1], self.started = x, v, True
            self.u_prev = u
        self.m = self.m @ self.ad.T + self.u_prev @ self.b0.T + u @ self.b1.T
        self.u_prev = u
        return x - self.m[:, 0], v - self.m[:, 1]


class StrideClock:
    """Stride period from successive upward crossings of the lateral sway velocity.

    The sway has one maximum and one minimum per stride (section 7.4), so its
    velocity crosses zero upwards once a stride.  A crossing counts after the
    signal has been below ``-band`` (hysteresis); its time is interpolated
    between samples.  Periods outside ``[lo, hi]`` are ignored; accepted ones
    move the estimate by ``gain``.
    """

    def __init__(self, initial_s: float, band_mps: float, lo_s: float, hi_s: float, gain: float = 0.3) -> None:
        self.initial_s, self.band, self.lo, self.hi, self.gain = initial_s, band_mps, lo_s, hi_s, gain
        self.reset()

    def reset(self) -> None:
        self.period_s = self.initial_s
        self._armed = False
        self._last_up: float | None = None
        self._prev: tuple[float, float] | None = None

    def update(self, t_s: float, v: float) -> float:
        prev = self._prev
        self._prev = (t_s, v)
        if v < -self.band:
            self._armed = True
        elif self._armed and v >= 0.0 and prev is not None and prev[1] < 0.0:
            t0, v0 = prev
            tc = t0 + (t_s - t0) * (-v0) / (v - v0) if v != v0 else t_s
            self._armed = False
            if self._last_up is not None:
                p = tc - self._last_up
                if self.lo <= p <= self.hi:
                    self.period_s += self.gain * (p - self.period_s)
            self._last_up = tc
        return self.period_s


class History:
    """Uniformly sampled history of a few channels, read at ``t - lag`` by linear interpolation."""

    def __init__(self, dt_s: float, span_s: float, channels: int) -> None:
        self.dt_s = dt_s
        self.n = math.ceil(span_s / dt_s) + 3
        self.buf = np.zeros((self.n, channels))
        self.count = 0

    def push(self, row: Array) -> None:
        self.buf[self.count % self.n] = row
        self.count += 1

    def available(self, lag_s: float) -> bool:
        return self.count - 1 - lag_s / self.dt_s >= 1.0 and lag_s / self.dt_s < self.n - 2

    def at_lag(self, lag_s: float) -> Array:
        """Value ``lag_s`` before the newest sample (linear interpolation)."""
        pos = self.count - 1 - lag_s / self.dt_s
        i = math.floor(pos)
        f = pos - i
        a, b = self.buf[i % self.n], self.buf[(i + 1) % self.n]
        return a + f * (b - a)


class XcomTrigger:
    """The default fall trigger: torso XCoM against the gait's prediction, four directions.

    Attributes
    ----------
    xi_dev, xi_comb
        (2,) current XCoM features ``(forward, lateral)`` [m].
    fired_axis
        ``forward``/``backward``/``left``/``right`` of the firing direction.
    """

    name = "xcom"

    def __init__(self, cfg: TriggerConfig, dt_s: float | None = None) -> None:
        self.cfg = cfg
        self.dt_s = dt_s
        self.omega0 = math.sqrt(G_MPS2 / cfg.xcom_pendulum_length_m)
        self._built_for: float | None = None
        self.thresholds_dev = {
            "forward": cfg.xcom_dev_forward_m,
            "backward": cfg.xcom_dev_backward_m,
            "left": cfg.xcom_dev_lateral_m,
            "right": cfg.xcom_dev_lateral_m,
        }
        self.thresholds_comb = {
            "forward": cfg.xcom_comb_forward_m,
            "backward": cfg.xcom_comb_backward_m,
            "left": cfg.xcom_comb_lateral_m,
            "right": cfg.xcom_comb_lateral_m,
        }
        self.thresholds_rel = {
            "forward": cfg.xcom_rel_forward_m,
            "backward": cfg.xcom_rel_backward_m,
            "left": cfg.xcom_rel_lateral_m,
            "right": cfg.xcom_rel_lateral_m,
        }
        if dt_s is not None:
            self._build(dt_s)
        self.reset()

    def _build(self, dt_s: float) -> None:
        c = self.cfg
        self.dt_s = dt_s
        self.svf = StateVariableFilter(c.xcom_filter_bandwidth_rad_s, dt_s, 4)
        self.hp = HighPass2(dt_s, 4)
        self.clock = StrideClock(
            c.sgc_step_time_s * 2.0, c.xcom_stride_band_mps, c.xcom_stride_min_s, c.xcom_stride_max_s
        )
        self.hist = History(dt_s, c.xcom_stride_max_s + c.xcom_comb_window_s + c.xcom_envelope_gap_s, 6)
        self._built_for = dt_s

    def reset(self) -> None:
        """Forget every filter state (the stride estimate restarts from its prior)."""
        if self._built_for is not None:
            self.svf.reset()
            self.hp = HighPass2(self.dt_s, 4)  # type: ignore[arg-type]
            self.clock.reset()
            self.hist.count = 0
        self.x_heading = np.zeros(2)
        self.xi_dev = np.zeros(2)
        self.xi_rel = np.zeros(2)
        self.xi_comb = np.zeros(2)
        self.rel_heading = np.zeros(2)
        self.envelope = np.zeros(2)
        self.comb_since: float | None = None
        self.t_start: float | None = None
        self._over_since: dict[str, float | None] = {d: None for d, _, _ in DIRECTIONS}
        self.fired_axis = ""
        self.score = 0.0

    @property
    def value(self) -> float:
        """Largest ratio feature / threshold this cycle (> 1 means over a threshold)."""
        return self.score

    def features(
        self, t_s: float, dt_s: float, reading_m: Array, heading_rad: float, walker_m: Array | None = None
    ) -> None:
        """Advance the filters one sample and update :attr:`xi_dev`, :attr:`xi_rel`, :attr:`xi_comb`."""
        if self._built_for is None or abs(dt_s - self._built_for) > 1e-12:
            self._build(dt_s)
            self.reset()
        if self.t_start is None:
            self.t_start = t_s
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        z = np.asarray(reading_m[:2], dtype=float)
        w = z if walker_m is None else np.asarray(walker_m[:2], dtype=float)
        dz = z - w
        rel = np.array([c * dz[0] + s * dz[1], -s * dz[0] + c * dz[1]])  # torso - walker, heading frame
        st = self.svf.update(np.r_[z, rel])
        vw = st[:2, 1]
        v = np.array([c * vw[0] + s * vw[1], -s * vw[0] + c * vw[1]])  # heading frame (forward, lateral)
        self.x_heading += v * dt_s  # displacement integrated in the heading frame (turns do not leak in)
        period = self.clock.update(t_s, float(v[1] - self.hp.m[1, 1]) if self.hp.started else 0.0)
        e, ev = self.hp.update(np.r_[self.x_heading, st[2:, 0]], np.r_[v, st[2:, 1]], 1.0 / period)
        self.xi_dev = e[:2] + ev[:2] / self.omega0
        self.xi_rel = e[2:] + ev[2:] / self.omega0
        comb = np.zeros(2)
        h = self.cfg.xcom_comb_window_s
        ds = self.dt_s  # the history's sample time (given at construction)
        assert ds is not None
        if self.hist.available(period + h):
            a1 = self.hist.at_lag(period - ds)
            # progress over the last h minus the progress over the same h one stride earlier, and the
            # velocity minus the velocity one stride earlier (the newest sample is not yet in the history)
            now_h, then_h = self.hist.at_lag(h - ds), self.hist.at_lag(period + h - ds)
            comb = ((self.x_heading - now_h[:2]) - (a1[:2] - then_h[:2])) + (v - a1[2:4]) / self.omega0
            if self.comb_since is None:
                self.comb_since = t_s
        self.xi_comb = comb
        self.hist.push(np.r_[self.x_heading, v, comb])
        # how unpredictable the gait has just been: peak |comb| up to envelope_gap ago, decaying over a stride
        gap = self.cfg.xcom_envelope_gap_s
        past = np.abs(self.hist.at_lag(gap - ds)[4:6]) if self.hist.available(gap) else np.zeros(2)
        self.envelope = np.maximum(self.envelope * math.exp(-dt_s / period), past)

    def update(self, inp: TriggerInputs) -> bool:
        """One cycle; True when a fall is detected (any direction over threshold long enough)."""
        reading = inp.torso_reading_m if inp.torso_reading_m is not None else inp.position_m
        heading = inp.walker_heading_rad if inp.walker_heading_rad is not None else inp.heading_rad
        t_s, dt_s = float(inp.t_s), float(inp.dt_s)
        if not (np.all(np.isfinite(reading)) and math.isfinite(heading)):
            return False  # an invalid reading is not evidence of a fall (counted by the controller)
        walker = inp.walker_position_m
        if walker is not None and not np.all(np.isfinite(walker)):
            return False
        self.features(t_s, dt_s, np.asarray(reading, dtype=float), float(heading), walker)
        warm = self.t_start is not None and t_s - self.t_start >= self.cfg.xcom_warmup_s - 1e-9
        fired, best = False, 0.0
        # the comb judges only once its envelope has seen two strides of it (the first compares with the start)
        comb_live = self.comb_since is not None and t_s - self.comb_since >= 2.0 * self.clock.period_s
        for name, i, sign in DIRECTIONS:
            r = max(
                sign * self.xi_dev[i] / self.thresholds_dev[name], sign * self.xi_rel[i] / self.thresholds_rel[name]
            )
            if comb_live:
                comb_threshold = max(self.thresholds_comb[name], self.cfg.xcom_envelope_factor * self.envelope[i])
                r = max(r, sign * self.xi_comb[i] / comb_threshold)
            best = max(best, r)
            if r > 1.0 and warm:
                since = self._over_since[name]
                if since is None:
                    self._over_since[name] = since = t_s
                if t_s - since >= self.cfg.xcom_persist_s - 1e-9:
                    fired = True
                    self.fired_axis = name
            else:
                self._over_since[name] = None
        self.score = best
        if not fired:
            self.fired_axis = ""
        return fired
