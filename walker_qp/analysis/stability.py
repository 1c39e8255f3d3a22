"""Stability of the human-walker loop (thesis section 5.4, eqs 5.7-5.23).

The loop of fig 5.3 is: interaction spring ``K`` (section 5.2, damping taken
as zero as the thesis does), admittance ``1 / (J s + b)`` and the platform
velocity model of eq 5.3, closed through an integrator (velocity to
position).  Its open loop is eq 5.7 and its characteristic polynomial eq 5.9::

    J s^4 + (2 J zeta wn + b) s^3 + (wn^2 J + 2 zeta wn b) s^2 + b wn^2 s + K wn^2

What is ours here is the Routh-Hurwitz algebra: the thesis's J-independent
bound (eq 5.23) and the exact stable set of ``b`` for a given ``J``, obtained
from the Hurwitz condition ``Delta_2 > 0`` (eq 5.11), which is a cubic in
``b``.  Margins, crossovers and poles come from python-control; the run's start-up check
(:func:`check_admittance`) reads the margins from :func:`margins_poly`, the same polynomial
crossing method in numpy alone (python-control's import pulls in matplotlib and costs about
half a second of start-up; ``tests/test_analysis.py`` checks the two agree).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from walker_qp.config import WalkerConfig
from walker_qp.errors import ConfigError

if TYPE_CHECKING:
    import control

Interval = tuple[float, float]


@dataclass(frozen=True)
class LoopParams:
    """Parameters of the human-walker loop of fig 5.3.

    Attributes
    ----------
    stiffness_n_m
        Interaction stiffness ``K`` [N/m] (section 5.2).
    zeta
        Plant damping ratio [-] (eq 5.3).
    wn_rad_s
        Plant natural frequency [rad/s] (eq 5.3).
    mass_kg
        Admittance inertia ``J`` [kg] (section 5.3).
    damping_ns_m
        Admittance damping ``b`` [N*s/m] (section 5.3).
    """

    stiffness_n_m: float
    zeta: float
    wn_rad_s: float
    mass_kg: float
    damping_ns_m: float

    @classmethod
    def from_config(cls, cfg: WalkerConfig) -> LoopParams:
        """Take ``K``, ``zeta``, ``wn``, ``J`` and ``b`` from a :class:`WalkerConfig`."""
        return cls(
            stiffness_n_m=cfg.interaction.stiffness_n_m,
            zeta=cfg.plant.zeta,
            wn_rad_s=cfg.plant.wn_rad_s,
            mass_kg=cfg.admittance.mass_kg,
            damping_ns_m=cfg.admittance.damping_ns_m,
        )


# --------------------------------------------------------------------------- transfer functions


def open_loop_den(p: LoopParams) -> np.ndarray:
    """Denominator of the open loop, eq 5.7, highest power first."""
    J, b, z, w = p.mass_kg, p.damping_ns_m, p.zeta, p.wn_rad_s
    return np.array([J, 2 * J * z * w + b, w**2 * J + 2 * z * w * b, b * w**2, 0.0])


def characteristic_poly(p: LoopParams) -> np.ndarray:
    """Characteristic polynomial of the closed loop, eq 5.9, highest power first."""
    den = open_loop_den(p)
    den[-1] = p.stiffness_n_m * p.wn_rad_s**2
    return den


def open_loop(p: LoopParams) -> control.TransferFunction:
    """Open loop ``G(s)`` of eq 5.7 (from walker position to the force it causes)."""
    import control  # analysis only: not on the run's start-up path

    return control.tf([p.stiffness_n_m * p.wn_rad_s**2], open_loop_den(p))


def closed_loop(p: LoopParams) -> control.TransferFunction:
    """Closed loop ``H(s) = G / (1 + G)`` of eq 5.8 (patient position to walker position).

    Written out as eq 5.8 prints it (numerator ``K wn^2`` over eq 5.9), so the
    coefficients keep the thesis's scaling; it equals ``control.feedback(G, 1)``.
    """
    import control

    return control.tf([p.stiffness_n_m * p.wn_rad_s**2], characteristic_poly(p))


# --------------------------------------------------------------------------- Routh-Hurwitz


def hurwitz_cubic(stiffness_n_m: float, zeta: float, wn_rad_s: float, mass_kg: float) -> np.ndarray:
    """Coefficients in ``b`` of the numerator of ``Delta_2`` (eq 5.11), divided by ``wn^2``.

    With ``a = 2 zeta wn`` the numerator of eq 5.11 is ``wn^2 f(b)`` with::

        f(b) = a b^3 + (a^2 J - K) b^2 + (a wn^2 J^2 - 2 a K J) b - K a^2 J^2

    Its denominator is ``a (wn^2 J^2 + a J b + b^2) > 0`` (eq 5.13), so for
    ``J, b > 0`` the loop is stable exactly when ``f(b) > 0``.

    Returns
    -------
    numpy.ndarray
        ``[c3, c2, c1, c0]``, highest power of ``b`` first.
    """
    K, J, w = stiffness_n_m, mass_kg, wn_rad_s
    a = 2 * zeta * w
    return np.array([a, a * a * J - K, a * w * w * J * J - 2 * a * K * J, -K * a * a * J * J])


def routh_conditions(p: LoopParams) -> dict[str, float]:
    """The Hurwitz quantities of the Routh table of section 5.4.

    Returns
    -------
    dict
        ``a0..a4`` (coefficients of eq 5.9, ``a4`` leading), ``delta1`` (eq 5.10)
        and ``delta2`` (eq 5.11).  The loop is stable iff all are positive.
    """
    a4, a3, a2, a1, a0 = characteristic_poly(p)
    d1_num = a3 * a2 - a4 * a1
    delta1 = d1_num / a3 if a3 != 0 else -math.inf
    delta2 = (d1_num * a1 - a3 * a3 * a0) / d1_num if d1_num != 0 else -math.inf
    return {"a4": a4, "a3": a3, "a2": a2, "a1": a1, "a0": a0, "delta1": delta1, "delta2": delta2}


def is_routh_stable(p: LoopParams) -> bool:
    """True when every first-column entry of the Routh table (section 5.4) is positive."""
    return all(v > 0 for v in routh_conditions(p).values())


def _polish(coeffs: np.ndarray, root: float, steps: int = 3) -> float:
    """A few Newton steps on a real root from ``np.roots`` (kept only if they improve it)."""
    d = np.polyder(coeffs)
    x = root
    for _ in range(steps):
        slope = np.polyval(d, x)
        if slope == 0:
            break
        nxt = x - np.polyval(coeffs, x) / slope
        if abs(np.polyval(coeffs, nxt)) >= abs(np.polyval(coeffs, x)):
            break
        x = float(nxt)
    return x


def stable_b_intervals(stiffness_n_m: float, zeta: float, wn_rad_s: float, mass_kg: float) -> list[Interval]:
    """Exact set of admittance dampings ``b > 0`` that stabilise the loop for this ``J``.

    The boundary values are the positive real roots of the cubic of
    :func:`hurwitz_cubic`; the loop is stable on the intervals where that cubic
    is positive.  Usually this is one interval ``(b_min, inf)``; for very lightly
    damped plants the cubic can have three positive roots, giving two intervals.

    Returns
    -------
    list of (float, float)
        Open intervals ``(lo, hi)``, ascending; ``hi`` may be ``inf``.
    """
    if min(stiffness_n_m, zeta, wn_rad_s, mass_kg) <= 0:
        raise ValueError("K, zeta, wn and J must all be positive")
    coeffs = hurwitz_cubic(stiffness_n_m, zeta, wn_rad_s, mass_kg)
    roots = np.roots(coeffs)
    scale = max(1.0, float(np.max(np.abs(roots))))
    real = sorted(_polish(coeffs, float(r.real)) for r in roots if abs(r.imag) <= 1e-9 * scale and r.real > 0)
    edges = [0.0, *real, math.inf]
    out: list[Interval] = []
    for lo, hi in itertools.pairwise(edges):
        mid = 2.0 * lo + 1.0 if math.isinf(hi) else 0.5 * (lo + hi)
        if np.polyval(coeffs, mid) > 0:
            if out and out[-1][1] == lo:  # a double root does not split the set
                out[-1] = (out[-1][0], hi)
            else:
                out.append((lo, hi))
    return out


def b_min_given_j(stiffness_n_m: float, zeta: float, wn_rad_s: float, mass_kg: float) -> float:
    """Exact lower bound on the admittance damping ``b`` for this ``J`` (Routh-Hurwitz, eq 5.11).

    This is the infimum of :func:`stable_b_intervals`: ``b`` must exceed it.  If
    the stable set has a gap (two intervals), ``b`` above this value is not
    sufficient on its own; use :func:`stable_b_intervals`.
    """
    return stable_b_intervals(stiffness_n_m, zeta, wn_rad_s, mass_kg)[0][0]


def b_min_any_j(stiffness_n_m: float, zeta: float, wn_rad_s: float) -> float:
    """The thesis's J-independent bound on ``b``, eq 5.23.

    ``b > max[K / a, 4 K wn^2 / (4 a wn^2 - a^3)]`` with ``a = 2 zeta wn`` keeps
    the quadratic of eq 5.17 positive for every ``x = b / J``, so it is
    sufficient for every ``J``.  It is also tight: it equals the supremum over
    ``J`` of :func:`b_min_given_j` (attained at :func:`worst_case_j`).

    Raises
    ------
    ValueError
        For ``zeta >= 1``, where the discriminant argument of eqs 5.18-5.20 does
        not apply (``4 a wn^2 - a^3 <= 0``).
    """
    K, w = stiffness_n_m, wn_rad_s
    a = 2 * zeta * w
    den = 4 * a * w * w - a**3
    if den <= 0:
        raise ValueError(f"eq 5.23 needs an underdamped plant (zeta < 1); got zeta = {zeta}")
    return max(K / a, 4 * K * w * w / den)


def worst_case_j(stiffness_n_m: float, zeta: float, wn_rad_s: float) -> float:
    """The ``J`` at which the exact bound equals eq 5.23 (the vertex of eq 5.17).

    At ``b = b*`` of eq 5.23 the quadratic of eq 5.17 touches zero at
    ``x* = -(a^2 - 2 a K y) / (2 (a - K y))`` with ``y = 1/b*``; the worst-case
    inertia is ``J* = b* / x*``.  Returns ``0.0`` when the vertex is not at a
    positive ``x`` (then the worst case is the limit ``J -> 0``).
    """
    K = stiffness_n_m
    a = 2 * zeta * wn_rad_s
    b = b_min_any_j(stiffness_n_m, zeta, wn_rad_s)
    y = 1.0 / b
    if a - K * y <= 0:
        return 0.0
    x = -(a * a - 2 * a * K * y) / (2 * (a - K * y))
    return b / x if x > 0 else 0.0


def stability_region(
    stiffness_n_m: float, zeta: float, wn_rad_s: float, mass_values_kg: Iterable[float]
) -> list[tuple[float, list[Interval]]]:
    """The exact stable region over a range of ``J``: ``[(J, stable b intervals), ...]``."""
    return [(float(J), stable_b_intervals(stiffness_n_m, zeta, wn_rad_s, float(J))) for J in mass_values_kg]


def in_intervals(x: float, intervals: Sequence[Interval]) -> bool:
    """True when ``x`` lies strictly inside one of the open ``intervals``."""
    return any(lo < x < hi for lo, hi in intervals)


# --------------------------------------------------------------------------- margins and report


@dataclass(frozen=True)
class Margins:
    """Gain and phase margins of the open loop eq 5.7 (python-control ``stability_margins``).

    Attributes
    ----------
    gain_margin_db
        Gain margin [dB]; ``inf`` when the phase never crosses -180 deg.
    phase_margin_deg
        Phase margin [deg]; ``inf`` when the gain never crosses 0 dB.
    gain_crossover_rad_s
        Frequency where ``|G| = 1`` (the phase margin is read there) [rad/s].
    phase_crossover_rad_s
        Frequency where ``arg G = -180 deg`` (the gain margin is read there) [rad/s].
    """

    gain_margin_db: float
    phase_margin_deg: float
    gain_crossover_rad_s: float
    phase_crossover_rad_s: float


def margins(p: LoopParams) -> Margins:
    """Gain and phase margins of eq 5.7 with their crossover frequencies (python-control)."""
    import control

    gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(open_loop(p))
    gm_db = 20 * math.log10(gm) if math.isfinite(gm) and gm > 0 else math.inf
    return Margins(
        gain_margin_db=float(gm_db),
        phase_margin_deg=float(pm),
        gain_crossover_rad_s=float(wgc),
        phase_crossover_rad_s=float(wpc),
    )


def _real_positive_roots(coeffs: np.ndarray) -> np.ndarray:
    """Real roots ``w >= 0`` of a real polynomial (highest power first), as python-control keeps them."""
    r = np.roots(coeffs)
    r = np.real(r[np.isreal(r)])
    return r[r >= 0.0]


def margins_poly(p: LoopParams) -> Margins:
    """Gain and phase margins of eq 5.7 in numpy alone: the polynomial crossing method.

    With ``s = jw``, ``G = n / d``: the phase crosses -180 deg where ``Im G(jw) = 0`` with
    ``G(jw) <= 0`` (real roots of ``Im(n) Re(d) - Re(n) Im(d)``), the gain crosses 0 dB
    where ``|n(jw)|^2 - |d(jw)|^2 = 0``.  Of several crossings it keeps the gain margin
    nearest 0 dB and the smallest ``|PM|``: python-control's ``stability_margins`` rule
    (method ``"poly"``), which :func:`margins` calls; the start-up check uses this one so the
    run does not import python-control.
    """
    num = np.array([p.stiffness_n_m * p.wn_rad_s**2])
    den = open_loop_den(p)
    num_iw = (1j) ** np.arange(len(num) - 1, -1, -1) * num
    den_iw = (1j) ** np.arange(len(den) - 1, -1, -1) * den

    def g(w: np.ndarray) -> Any:
        with np.errstate(all="ignore"):  # the integrator's pole at w = 0: G is infinite there
            return np.polyval(num, 1j * w) / np.polyval(den, 1j * w)

    w180 = _real_positive_roots(np.polysub(np.polymul(num_iw.imag, den_iw.real), np.polymul(num_iw.real, den_iw.imag)))
    r180 = g(w180)
    keep = r180 <= 0.0
    w180, r180 = w180[keep], r180[keep]
    sq = lambda a: np.real(np.polymul(a, a.conj()))  # noqa: E731 - |a(jw)|^2 as a polynomial in w
    wc = _real_positive_roots(np.polysub(sq(num_iw), sq(den_iw)))
    wc = wc[wc > 0.0]
    gm_db, wpc = math.inf, math.nan
    if w180.size:
        with np.errstate(all="ignore"):
            gm = 1.0 / np.abs(r180)
        if not np.isinf(gm).all():
            with np.errstate(all="ignore"):
                i = int(np.argmin(np.abs(np.log(gm))))
            gm_db = 20 * math.log10(gm[i]) if math.isfinite(gm[i]) and gm[i] > 0 else math.inf
            wpc = float(w180[i])
    pm, wgc = math.inf, math.nan
    if wc.size:
        pms = np.remainder(np.angle(g(wc), deg=True), 360.0) - 180.0
        i = int(np.argmin(np.abs(pms)))
        pm, wgc = float(pms[i]), float(wc[i])
    return Margins(
        gain_margin_db=float(gm_db), phase_margin_deg=pm, gain_crossover_rad_s=wgc, phase_crossover_rad_s=wpc
    )


def closed_loop_poles(p: LoopParams) -> np.ndarray:
    """Poles of the closed loop eq 5.8 (python-control), sorted by real part then imaginary part."""
    import control

    poles = np.asarray(control.poles(closed_loop(p)), dtype=complex)
    return poles[np.lexsort((poles.imag, poles.real))]


@dataclass(frozen=True)
class StabilityReport:
    """Everything ``python -m walker_qp.analysis stability`` prints."""

    params: LoopParams
    b_min_any_j: float | None
    worst_case_j_kg: float | None
    b_intervals_given_j: list[Interval]
    stable: bool
    margins: Margins
    poles: np.ndarray
    min_gain_margin_db: float
    min_phase_margin_deg: float
    region: list[tuple[float, list[Interval]]] = field(default_factory=list)

    @property
    def b_min_given_j(self) -> float:
        """Infimum of the exact stable set of ``b`` at the configured ``J``."""
        return self.b_intervals_given_j[0][0]

    @property
    def warnings(self) -> list[str]:
        """Margin warnings (empty when both margins meet the configured minima)."""
        return margin_warnings(self.margins, self.min_gain_margin_db, self.min_phase_margin_deg)

    @property
    def verdict(self) -> str:
        """One line: stable or not, and whether the margins meet the minima."""
        p = self.params
        if not self.stable:
            return (
                f"UNSTABLE: b = {p.damping_ns_m:g} N*s/m is outside the exact stable set "
                f"{format_intervals(self.b_intervals_given_j)} at J = {p.mass_kg:g} kg"
            )
        if self.warnings:
            return "stable, but " + "; ".join(self.warnings)
        return f"stable, margins OK (GM >= {self.min_gain_margin_db:g} dB, PM >= {self.min_phase_margin_deg:g} deg)"


def margin_warnings(m: Margins, min_gain_margin_db: float, min_phase_margin_deg: float) -> list[str]:
    """Warning strings for margins below the configured minima."""
    out = []
    if m.gain_margin_db < min_gain_margin_db:
        out.append(f"gain margin {m.gain_margin_db:.2f} dB is below the minimum {min_gain_margin_db:g} dB")
    if m.phase_margin_deg < min_phase_margin_deg:
        out.append(f"phase margin {m.phase_margin_deg:.2f} deg is below the minimum {min_phase_margin_deg:g} deg")
    return out


def format_intervals(intervals: Sequence[Interval]) -> str:
    """Human form of a union of open intervals of ``b``, e.g. ``b > 5.003``."""
    parts = []
    for lo, hi in intervals:
        parts.append(f"b > {lo:.4g}" if math.isinf(hi) else f"{lo:.4g} < b < {hi:.4g}")
    return " or ".join(parts) if parts else "(empty)"


def analyse(
    p: LoopParams,
    mass_values_kg: Sequence[float] = (),
    min_gain_margin_db: float = 6.0,
    min_phase_margin_deg: float = 20.0,
) -> StabilityReport:
    """Run the whole section 5.4 analysis for one parameter set.

    Parameters
    ----------
    p
        Loop parameters (``K``, plant, ``J``, ``b``).
    mass_values_kg
        ``J`` values at which to tabulate the exact stable region.
    min_gain_margin_db, min_phase_margin_deg
        Minima below which the verdict warns.
    """
    K, z, w = p.stiffness_n_m, p.zeta, p.wn_rad_s
    try:
        bound: float | None = b_min_any_j(K, z, w)
        j_star: float | None = worst_case_j(K, z, w)
    except ValueError:
        bound = j_star = None
    intervals = stable_b_intervals(K, z, w, p.mass_kg)
    return StabilityReport(
        params=p,
        b_min_any_j=bound,
        worst_case_j_kg=j_star,
        b_intervals_given_j=intervals,
        stable=is_routh_stable(p),
        margins=margins(p),
        poles=closed_loop_poles(p),
        min_gain_margin_db=min_gain_margin_db,
        min_phase_margin_deg=min_phase_margin_deg,
        region=stability_region(K, z, w, mass_values_kg),
    )


def check_admittance(cfg: WalkerConfig) -> list[str]:
    """Refuse admittance parameters outside the exact stable region; warn on thin margins.

    Called at start-up by the run-time entry point.

    Parameters
    ----------
    cfg
        The validated configuration; uses ``interaction.stiffness_n_m``,
        ``plant.zeta``, ``plant.wn_rad_s``, ``admittance.mass_kg``,
        ``admittance.damping_ns_m`` and the margin minima.

    Returns
    -------
    list of str
        Warnings for a gain or phase margin (eq 5.7) below
        ``admittance.min_gain_margin_db`` / ``admittance.min_phase_margin_deg``.

    Raises
    ------
    ConfigError
        When ``(J, b)`` makes the closed loop of eq 5.8 unstable (Routh-Hurwitz,
        eqs 5.10-5.11); the message gives the exact bound on ``b`` for this ``J``
        and the J-independent bound of eq 5.23.
    """
    p = LoopParams.from_config(cfg)
    if not is_routh_stable(p):
        intervals = stable_b_intervals(p.stiffness_n_m, p.zeta, p.wn_rad_s, p.mass_kg)
        try:
            any_j = (
                f"; b > {b_min_any_j(p.stiffness_n_m, p.zeta, p.wn_rad_s):.4g} N*s/m is stable for every J (eq 5.23)"
            )
        except ValueError:
            any_j = ""
        raise ConfigError(
            f"admittance.mass_kg = {p.mass_kg:g} kg, admittance.damping_ns_m = {p.damping_ns_m:g} N*s/m: "
            f"the human-walker loop (eq 5.8) is unstable for interaction.stiffness_n_m = {p.stiffness_n_m:g} N/m, "
            f"plant.zeta = {p.zeta:g}, plant.wn_rad_s = {p.wn_rad_s:g} rad/s. "
            f"At this J the exact Routh-Hurwitz region (eqs 5.10-5.11) is {format_intervals(intervals)} N*s/m{any_j}."
        )
    m = margins_poly(p)  # python-control's margins() without its import (tests: they agree)
    return [
        f"admittance (J = {p.mass_kg:g} kg, b = {p.damping_ns_m:g} N*s/m): {w}"
        for w in margin_warnings(m, cfg.admittance.min_gain_margin_db, cfg.admittance.min_phase_margin_deg)
    ]
