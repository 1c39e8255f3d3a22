"""Synthetic gait for the trigger tests (the stride comb's and the learned detector's)."""

from __future__ import annotations

import math

import numpy as np

from sim.patient import sway_shape
from walker_qp.triggers import TriggerInputs


def synthetic_gait(
    rate_hz: float,
    duration_s: float,
    stride_s: float = 1.1,
    amp_m: float = 0.05,
    skew: float = 0.3,
    asym: float = 0.5,
    speed_mps: float = 0.6,
    step_at_s: float | None = None,
    step_mps: float = 0.0,
    stop_at_s: float | None = None,
    axis: int = 1,
    walker_on_mean_path: bool = False,
    commanded_twist: bool = False,
) -> list[TriggerInputs]:
    """Walking straight along x with a skewed, one-sided sway, the walker 0.2 m behind.

    Optionally a velocity step of the torso alone (a stumble) on ``axis`` after ``step_at_s``, and a
    stop (from ``stop_at_s`` the speed and the sway die out with the patient model's 0.6 s).  The
    walker follows the torso with its surge, or (``walker_on_mean_path``) the torso's mean path; with
    ``commanded_twist`` the inputs carry the walker's commanded forward speed.
    """
    dt = 1.0 / rate_hz
    out = []
    z2 = np.zeros(2)
    for k in range(1, round(duration_s * rate_hz) + 1):
        t = k * dt
        ramp = 1.0 - math.exp(-t / 0.6)  # a smooth start from standing, like the patient model's
        path = speed_mps * (t - 0.6 * ramp)
        if stop_at_s is not None and t > stop_at_s:
            ramp_s = 1.0 - math.exp(-stop_at_s / 0.6)
            path = speed_mps * (stop_at_s - 0.6 * ramp_s) + speed_mps * ramp_s * 0.6 * (
                1.0 - math.exp(-(t - stop_at_s) / 0.6)
            )
            ramp = ramp_s * math.exp(-(t - stop_at_s) / 0.6)
        x = path + ramp * 0.006 * math.sin(4 * math.pi * t / stride_s)  # surge: 2/stride
        p = [x, ramp * amp_m * sway_shape((t / stride_s) % 1.0, skew, asym)]
        if step_at_s is not None and t > step_at_s:
            p[axis] += step_mps * (t - step_at_s)
        out.append(
            TriggerInputs(
                t,
                dt,
                z2,
                z2,
                z2,
                0.0,
                0.0,
                (speed_mps * ramp, 0.0, 0.0) if commanded_twist else (0.0, 0.0, 0.0),
                torso_reading_m=np.array(p),
                walker_heading_rad=0.0,
                walker_position_m=np.array([(path if walker_on_mean_path else x) - 0.2, 0.0]),
            )
        )
    return out


def sway_reference(h: np.ndarray, m: int, p: int, lag_mid: int, lag_h: int) -> tuple[float, ...]:
    """What ``GridFeatures._sway(m, p)`` must return for the history ``h`` (column 1 the lateral
    velocity), by plain 1-D numpy: the RMS over the last ``lag_h`` / ``lag_mid`` samples of ``v_lat``
    minus ``v_lat`` one stride (``p`` samples) earlier, the sway's deficit over the same windows and
    the log ratio of the spreads (walker_qp.learned)."""
    from walker_qp.learned import Z_FLOOR_MPS

    ia = np.maximum(m - 1 - np.arange(lag_mid), 0)
    ib = np.maximum(ia - p, 0)
    now, then = h[ia, 1], h[ib, 1]
    e2 = (now - then) ** 2
    deficit = np.abs(then) - np.abs(now)
    return (
        math.sqrt(float(e2[:lag_h].mean())),
        math.sqrt(float(e2.mean())),
        float(deficit[:lag_h].mean()),
        float(deficit.mean()),
        math.log((float(now.std()) + Z_FLOOR_MPS) / (float(then.std()) + Z_FLOOR_MPS)),
    )
