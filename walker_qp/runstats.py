"""Run statistics computed streaming, so a run's memory does not grow with its length.

``python -m walker_qp.run`` used to keep every cycle record for its summary
(62 MB per simulated minute); these accumulators see each record once and keep
a fixed amount of state:

* :class:`Histogram`: fixed log-spaced bins (1 % wide) for the step and solve
  time percentiles; a percentile is exact to within one bin (+-1 %).
* :class:`RunStats`: the histograms, the peaks and fallback time of the summary, and
  the ch. 8 fall block through :class:`walker_qp.metrics.FallMetrics` (the one
  streaming home of those definitions).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from walker_qp.metrics import FallMetrics

Record = dict[str, Any]


class Histogram:
    """Fixed log-spaced histogram of positive values (``lo`` .. ``hi``, relative bin width ``rel``).

    Values below ``lo`` land in the first bin, above ``hi`` in the last; memory is
    ``log(hi/lo)/log(1+rel)`` counters whatever the number of samples.
    """

    def __init__(self, lo: float = 0.1, hi: float = 1e7, rel: float = 0.01) -> None:
        self.lo, self.log_step = lo, math.log1p(rel)
        self.n_bins = math.ceil(math.log(hi / lo) / self.log_step) + 1
        self.counts = np.zeros(self.n_bins, dtype=np.int64)
        self.n = 0

    def add(self, x: float) -> None:
        if not math.isfinite(x):
            return
        i = 0 if x <= self.lo else min(self.n_bins - 1, int(math.log(x / self.lo) / self.log_step))
        self.counts[i] += 1
        self.n += 1

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (geometric centre of its bin; 0.0 with no samples)."""
        if self.n == 0:
            return 0.0
        rank = max(1, math.ceil(q / 100.0 * self.n))
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        return float(self.lo * math.exp((i + 0.5) * self.log_step))


class RunStats:
    """Everything the run summary needs from the cycle records, in fixed memory."""

    def __init__(self, dt_s: float, fall_onset_s: float | None, rest_speed_mps: float) -> None:
        self.dt_s = dt_s
        self.solve_us = Histogram()
        self.step_us = Histogram()
        self.peak_wheel_mps = 0.0
        self.fallback_cycles = 0
        self.records = 0
        self.fall = FallMetrics(fall_onset_s, rest_speed_mps)
        #: the pose estimate's worst error against the simulator's truth (a simulated run only)
        self.pose_error_max_m: float | None = None
        self.heading_error_max_rad: float | None = None
        self.path_m = 0.0  # the walker's true path length (the drift's scale)
        self._last_xy: tuple[float, float] | None = None

    def add(self, r: Record) -> None:
        self.records += 1
        if "qp_solve_us" in r:
            self.solve_us.add(float(r["qp_solve_us"]))
        if "step_us" in r:
            self.step_us.add(float(r["step_us"]))
        w = r.get("wheel_cmd_mps")
        if w is not None:
            self.peak_wheel_mps = max(self.peak_wheel_mps, max(abs(float(x)) for x in w))
        if r.get("qp_source") == "fallback" or r.get("stop"):
            self.fallback_cycles += 1
        self.fall.update(r)
        truth = r.get("truth")
        if truth is not None and "walker_pose" in truth and "est_position" in r:
            self._pose_error(r["est_position"], truth["walker_pose"])

    def _pose_error(self, est: list[float], true: list[float]) -> None:
        """Worst position [m] and heading [rad] error of the estimate, the heading wrapped to (-pi, pi]
        (``math.remainder``), both at the same instant (the loop reads the truth at the measurement's
        time); a non-finite estimate is an infinite error, not a skipped sample."""
        x, y = float(true[0]), float(true[1])
        if self._last_xy is not None:
            self.path_m += math.hypot(x - self._last_xy[0], y - self._last_xy[1])
        self._last_xy = (x, y)
        pos = math.hypot(float(est[0]) - x, float(est[1]) - y)
        head = abs(math.remainder(float(est[2]) - float(true[2]), math.tau))
        pos = pos if math.isfinite(pos) else math.inf
        head = head if math.isfinite(head) else math.inf
        self.pose_error_max_m = pos if self.pose_error_max_m is None else max(self.pose_error_max_m, pos)
        self.heading_error_max_rad = (
            head if self.heading_error_max_rad is None else max(self.heading_error_max_rad, head)
        )

    def summary(self) -> dict[str, Any]:
        """The summary keys these statistics own."""
        return {
            "max_wheel_speed_mps": float(self.peak_wheel_mps),
            "qp_solve_us_p50": self.solve_us.percentile(50),
            "qp_solve_us_p99": self.solve_us.percentile(99),
            "step_us_p50": self.step_us.percentile(50),
            "step_us_p99": self.step_us.percentile(99),
            "time_in_fallback_s": self.dt_s * self.fallback_cycles,
            # None on hardware (no truth): the estimator's error is known only in simulation
            "pose_error_max_m": self.pose_error_max_m,
            "walker_path_m": self.path_m if self._last_xy is not None else None,
            "heading_error_max_deg": None
            if self.heading_error_max_rad is None
            else math.degrees(self.heading_error_max_rad),
        }
