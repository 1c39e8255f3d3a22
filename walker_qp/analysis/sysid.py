"""System identification of the platform velocity response (thesis section 5.1, eqs 5.3-5.6).

Two ways to get ``zeta`` and ``wn`` of eq 5.3::

    H(s) = V_m(s) / V_r(s) = wn^2 / (s^2 + 2 zeta wn s + wn^2)

1. the thesis's graphical method: peak overshoot ``M_p`` (eq 5.5) and the
   trough-to-crest time ``T_hat`` (eq 5.4), see :func:`from_overshoot`;
2. a least-squares fit of eq 5.3 to a recorded step, see :func:`fit_step`:
   the model is simulated with the recorded reference (scipy.signal.lsim,
   zero-order hold, starting at rest at the first reference value) and
   ``(zeta, wn)`` are fitted with scipy.optimize.least_squares.  The
   covariance is the usual ``s^2 (J^T J)^-1`` with ``s^2 = RSS / (n - 2)``;
   its confidence intervals assume white measurement noise.

Step records are CSV files with a header row; the canonical columns are
``t_s, v_ref_mps, v_meas_mps`` (common aliases such as ``time``, ``v_ref``,
``v_meas`` are recognised, others can be mapped explicitly).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import control
import numpy as np
from scipy import optimize, signal, stats

from walker_qp.errors import WalkerError

CANONICAL_COLUMNS = ("t_s", "v_ref_mps", "v_meas_mps")
COLUMN_ALIASES: dict[str, tuple[str, ...]] = {
    "t_s": ("t_s", "t", "time", "time_s", "stamp_s"),
    "v_ref_mps": ("v_ref_mps", "v_ref", "vref", "ref", "reference", "v_r", "v_cmd_mps", "v_cmd"),
    "v_meas_mps": ("v_meas_mps", "v_meas", "vmeas", "meas", "measured", "v_m", "v_mps"),
}
MCAP_MAGIC = b"\x89MCAP"


class StepDataError(WalkerError, ValueError):
    """A step record is missing, malformed or holds no usable step."""


# --------------------------------------------------------------------------- model


@dataclass(frozen=True)
class SecondOrder:
    """The platform velocity model of eq 5.3.

    Attributes
    ----------
    zeta
        Damping ratio [-].
    wn_rad_s
        Natural frequency [rad/s].
    """

    zeta: float
    wn_rad_s: float

    @property
    def num(self) -> list[float]:
        """Numerator of eq 5.3, ``[wn^2]``."""
        return [self.wn_rad_s**2]

    @property
    def den(self) -> list[float]:
        """Denominator of eq 5.3, ``[1, 2 zeta wn, wn^2]``."""
        return [1.0, 2 * self.zeta * self.wn_rad_s, self.wn_rad_s**2]

    def tf(self) -> control.TransferFunction:
        """Eq 5.3 as a python-control transfer function."""
        return control.tf(self.num, self.den)

    def describe(self) -> str:
        """Eq 5.3 written out, e.g. ``H(s) = 113.2 / (s^2 + 3.618 s + 113.2)``."""
        n, (_, d1, d0) = self.num[0], self.den
        return f"H(s) = {n:.6g} / (s^2 + {d1:.6g} s + {d0:.6g})"


def zeta_from_overshoot(overshoot: float) -> float:
    """Damping ratio from the peak overshoot, eq 5.5 inverted.

    ``M_p = exp(-pi zeta / sqrt(1 - zeta^2))`` gives
    ``zeta = -ln M_p / sqrt(pi^2 + ln^2 M_p)``.

    Parameters
    ----------
    overshoot
        ``M_p = (y_max - y_ss) / y_ss`` as a fraction, ``0 < M_p < 1``.
    """
    if not 0.0 < overshoot < 1.0:
        raise ValueError(f"overshoot M_p must be a fraction in (0, 1), got {overshoot}")
    lnm = math.log(overshoot)
    return -lnm / math.sqrt(math.pi**2 + lnm**2)


def wn_from_half_period(half_period_s: float, zeta: float) -> float:
    """Natural frequency from the trough-to-crest time, eq 5.4 inverted.

    ``T_hat = pi / (sqrt(1 - zeta^2) wn)`` gives ``wn = pi / (T_hat sqrt(1 - zeta^2))``.
    """
    if half_period_s <= 0:
        raise ValueError(f"half period T_hat must be positive, got {half_period_s}")
    if not 0.0 <= zeta < 1.0:
        raise ValueError(f"eq 5.4 needs an underdamped response (0 <= zeta < 1), got {zeta}")
    return math.pi / (half_period_s * math.sqrt(1.0 - zeta**2))


def from_overshoot(overshoot: float, half_period_s: float) -> SecondOrder:
    """Eq 5.3 from the peak overshoot (eq 5.5) and trough-to-crest time (eq 5.4)."""
    zeta = zeta_from_overshoot(overshoot)
    return SecondOrder(zeta=zeta, wn_rad_s=wn_from_half_period(half_period_s, zeta))


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class StepRecord:
    """A recorded step response: time, reference and measured velocity (uniform samples)."""

    t_s: np.ndarray
    v_ref_mps: np.ndarray
    v_meas_mps: np.ndarray
    resampled: bool = False


def _resolve_columns(header: list[str], columns: Mapping[str, str] | None) -> dict[str, int]:
    lower = [h.strip().lower() for h in header]
    out: dict[str, int] = {}
    for name in CANONICAL_COLUMNS:
        wanted = (columns[name],) if columns and name in columns else COLUMN_ALIASES[name]
        hit = next((lower.index(w.lower()) for w in wanted if w.lower() in lower), None)
        if hit is None:
            raise StepDataError(
                f"no column for {name} in header {header}; looked for {', '.join(wanted)} "
                f"(map one with --columns {name}=HEADER)"
            )
        out[name] = hit
    return out


def _uniform(t: np.ndarray, v_ref: np.ndarray, v_meas: np.ndarray) -> StepRecord:
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise StepDataError("time column must be strictly increasing")
    step = float(np.median(dt))
    if np.max(np.abs(dt - step)) <= 1e-3 * step:
        return StepRecord(t, v_ref, v_meas)
    # Jittered log: resample onto the median period; the reference is held (it is a
    # command, piecewise constant), the measurement is linearly interpolated.
    grid = t[0] + step * np.arange(math.floor((t[-1] - t[0]) / step) + 1)
    held = v_ref[np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)]
    return StepRecord(grid, held, np.interp(grid, t, v_meas), resampled=True)


def load_step_csv(path: str | Path, columns: Mapping[str, str] | None = None) -> StepRecord:
    """Read a step record from CSV.

    Parameters
    ----------
    path
        CSV file with a header row.
    columns
        Optional explicit map from canonical name (``t_s``, ``v_ref_mps``,
        ``v_meas_mps``) to the header used in the file; otherwise the aliases of
        ``COLUMN_ALIASES`` are tried (case-insensitive).

    Raises
    ------
    StepDataError
        Missing file or column, a non-numeric cell, fewer than 10 rows, or a
        time column that is not increasing.
    """
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError as e:
        raise StepDataError(f"step record not found: {p}") from e
    except UnicodeDecodeError as e:
        raise StepDataError(f"{p}: not a text CSV file ({e})") from e
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise StepDataError(f"{p}: empty file")
    idx = _resolve_columns(rows[0], columns)
    data = np.empty((len(rows) - 1, 3))
    for i, row in enumerate(rows[1:]):
        for j, name in enumerate(CANONICAL_COLUMNS):
            try:
                data[i, j] = float(row[idx[name]])
            except (ValueError, IndexError) as e:
                raise StepDataError(f"{p}: line {i + 2}: bad or missing value for {name}") from e
    if len(data) < 10:
        raise StepDataError(f"{p}: need at least 10 samples, got {len(data)}")
    if not np.all(np.isfinite(data)):
        raise StepDataError(f"{p}: non-finite values")
    return _uniform(data[:, 0], data[:, 1], data[:, 2])


def cycle_log_record(cycles: list[dict], axis: int = 0) -> StepRecord:
    """Reference and measured velocity of one base axis from cycle records.

    ``v_ref`` is the twist the controller sent (``u_cmd``, held until the next
    cycle: the input of eq 5.3); ``v_meas`` is the measured platform velocity in
    the base frame: the simulator's ground truth when the log has one, otherwise
    the finite difference of the odometry pose (noisy: the fit's residual says so).
    """
    if len(cycles) < 10:
        raise StepDataError(f"need at least 10 cycles, got {len(cycles)}")
    try:
        t = np.array([c["t_s"] for c in cycles], dtype=float)
        v_ref = np.array([c["u_cmd"][axis] for c in cycles], dtype=float)
    except (KeyError, IndexError, TypeError) as e:
        raise StepDataError(f"cycle records lack t_s/u_cmd ({e})") from e
    if all("truth" in c and "walker_velocity_world" in c["truth"] for c in cycles):
        vw = np.array([c["truth"]["walker_velocity_world"] for c in cycles], dtype=float)
        psi = np.array([c["truth"]["walker_pose"][2] for c in cycles], dtype=float)
    else:
        pose = np.array([c["pose"] for c in cycles], dtype=float)
        vw = np.gradient(pose[:, :2], t, axis=0)
        psi = pose[:, 2]
    c, s = np.cos(psi), np.sin(psi)
    v_base = np.stack([c * vw[:, 0] + s * vw[:, 1], -s * vw[:, 0] + c * vw[:, 1]], axis=1)
    # the command of cycle k acts over [t_k, t_k+1): measure at the end of that interval
    return _uniform(t[:-1], v_ref[:-1], v_base[1:, axis])


def load_cycle_log(path: str | Path, columns: Mapping[str, str] | None = None, axis: int = 0) -> StepRecord:
    """Read a step record from a controller cycle log: the MCAP log ``run`` writes
    (:func:`cycle_log_record` on its ``/walker/cycle`` channel), or a CSV export with
    the columns of :func:`load_step_csv`.
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            magic = fh.read(len(MCAP_MAGIC))
    except FileNotFoundError as e:
        raise StepDataError(f"cycle log not found: {p}") from e
    if magic == MCAP_MAGIC:
        from walker_qp.cyclelog import read_cycles

        try:
            cycles = read_cycles(p)
        except Exception as e:  # a truncated or foreign MCAP file
            raise StepDataError(f"{p}: cannot read the MCAP cycle log: {e}") from e
        return cycle_log_record(cycles, axis)
    return load_step_csv(p, columns)


# --------------------------------------------------------------------------- fit


def simulate(model: SecondOrder, rec: StepRecord) -> np.ndarray:
    """Response of eq 5.3 to the recorded reference (zero-order hold, at rest at ``v_ref[0]``)."""
    v0 = float(rec.v_ref_mps[0])
    _, y, _ = signal.lsim((model.num, model.den), rec.v_ref_mps - v0, rec.t_s - rec.t_s[0], interp=False)
    return v0 + y


@dataclass(frozen=True)
class StepFeatures:
    """Overshoot and half period measured on a recorded step (the inputs of eqs 5.4-5.5)."""

    t_step_s: float
    overshoot: float
    half_period_s: float


def step_features(rec: StepRecord) -> StepFeatures:
    """Measure ``M_p`` and the time to first crest (``T_hat`` of eq 5.4) on a recorded step.

    The step is where the reference first moves half-way to its final value;
    ``y_ss`` is the final reference (eq 5.3 has unit DC gain).  On noisy data the
    peak is biased upward: use this as a starting point, not as the estimate.
    """
    v0, v1 = float(rec.v_ref_mps[0]), float(rec.v_ref_mps[-1])
    size = v1 - v0
    if abs(size) <= 1e-9 * max(1.0, abs(v0)):
        raise StepDataError("the reference holds no step (first and last values are equal)")
    k = int(np.argmax(np.abs(rec.v_ref_mps - v0) > 0.5 * abs(size)))
    rel = (rec.v_meas_mps[k:] - v0) / size
    peak = int(np.argmax(rel))
    return StepFeatures(
        t_step_s=float(rec.t_s[k]),
        overshoot=float(rel[peak] - 1.0),
        half_period_s=float(rec.t_s[k + peak] - rec.t_s[k]),
    )


def initial_guess(rec: StepRecord) -> SecondOrder:
    """Starting point of the fit: eqs 5.4-5.5 on the measured features, or a damped guess."""
    f = step_features(rec)
    if 0.01 < f.overshoot < 1.0 and f.half_period_s > 0:
        return from_overshoot(f.overshoot, f.half_period_s)
    k = int(np.searchsorted(rec.t_s, f.t_step_s))
    size = rec.v_ref_mps[-1] - rec.v_ref_mps[0]
    rel = (rec.v_meas_mps[k:] - rec.v_ref_mps[0]) / size
    t63 = float(rec.t_s[k + int(np.argmax(rel > 0.63))] - f.t_step_s)
    return SecondOrder(zeta=0.9, wn_rad_s=2.0 / max(t63, rec.t_s[1] - rec.t_s[0]))


@dataclass(frozen=True)
class FitResult:
    """Least-squares fit of eq 5.3 to a recorded step.

    Attributes
    ----------
    model
        The fitted ``zeta`` and ``wn``.
    initial
        Starting point (eqs 5.4-5.5 on the measured overshoot and half period).
    zeta_std, wn_std
        Standard errors from the Jacobian at the optimum.
    zeta_ci95, wn_ci95
        95 % confidence intervals (Student t, ``n - 2`` degrees of freedom).
    residual_rms_mps
        Root-mean-square residual [m/s].
    r_squared
        Fraction of the measured velocity's variance explained.
    n_samples
        Samples used.
    resampled
        True when the record was resampled onto a uniform grid.
    """

    model: SecondOrder
    initial: SecondOrder
    zeta_std: float
    wn_std: float
    zeta_ci95: tuple[float, float]
    wn_ci95: tuple[float, float]
    residual_rms_mps: float
    r_squared: float
    n_samples: int
    resampled: bool


def fit_step(rec: StepRecord, initial: SecondOrder | None = None) -> FitResult:
    """Fit ``zeta`` and ``wn`` of eq 5.3 to a recorded step by nonlinear least squares.

    Parameters
    ----------
    rec
        The record; it should start at rest (before the step) on a uniform grid.
    initial
        Starting point; by default :func:`initial_guess`.
    """
    x0 = initial or initial_guess(rec)
    n = len(rec.t_s)
    if n < 10:
        raise StepDataError(f"need at least 10 samples, got {n}")

    def residuals(theta: np.ndarray) -> np.ndarray:
        return simulate(SecondOrder(float(theta[0]), float(theta[1])), rec) - rec.v_meas_mps

    start = np.array([min(max(x0.zeta, 1e-3), 4.9), max(x0.wn_rad_s, 1e-2)])
    sol = optimize.least_squares(residuals, start, bounds=([1e-4, 1e-3], [5.0, 1e4]), x_scale="jac")
    res = sol.fun
    dof = n - 2
    s2 = float(res @ res) / dof
    try:
        cov = s2 * np.linalg.inv(sol.jac.T @ sol.jac)
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        std = np.array([math.inf, math.inf])
    q = float(stats.t.ppf(0.975, dof))
    z, w = (float(v) for v in sol.x)
    centred = rec.v_meas_mps - np.mean(rec.v_meas_mps)
    return FitResult(
        model=SecondOrder(z, w),
        initial=x0,
        zeta_std=float(std[0]),
        wn_std=float(std[1]),
        zeta_ci95=(z - q * float(std[0]), z + q * float(std[0])),
        wn_ci95=(w - q * float(std[1]), w + q * float(std[1])),
        residual_rms_mps=math.sqrt(float(res @ res) / n),
        r_squared=1.0 - float(res @ res) / float(centred @ centred),
        n_samples=n,
        resampled=rec.resampled,
    )


def synthetic_step(
    model: SecondOrder,
    duration_s: float = 5.0,
    rate_hz: float = 200.0,
    t_step_s: float = 2.0,
    v_step_mps: float = 0.2,
    noise_mps: float = 0.0,
    seed: int | None = None,
) -> StepRecord:
    """A step record like fig 5.1 (0 to ``v_step_mps`` at ``t_step_s``) with white noise.

    The response is python-control's step response of eq 5.3 (not the
    scipy simulator the fit uses), so a fit to it is not circular.
    """
    t = np.arange(round(duration_s * rate_hz) + 1) / rate_hz
    after = t >= t_step_s - 1e-12
    v_ref = np.where(after, v_step_mps, 0.0)
    y = np.zeros_like(t)
    resp = control.step_response(model.tf(), t[after] - t[after][0])
    y[after] = v_step_mps * np.asarray(resp.outputs)
    rng = np.random.default_rng(seed)
    return StepRecord(t, v_ref, y + noise_mps * rng.standard_normal(len(t)))
