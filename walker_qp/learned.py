"""Learned fall trigger (``trigger.kind = "learned"``, issue 11): a small classifier on the stride comb's grid.

The features are physical quantities the stride comb (:mod:`walker_qp.stride_comb`) already
computes, or the same kind of quantity, on its own 10 ms grid (``comb_grid_s``), all in the
walker's heading frame (forward, lateral).  Each grid interval contributes one *point sample*:
its first valid control cycle's reading, odometry and twist (at 100 Hz the interval's only
cycle; at 1000 Hz the first of ten, at the same instant).  So the features are the same
system with the same sensor noise at every rate from 100 to 1000 Hz: the grid *mean* of the
stride comb has the noise of one reading at 100 Hz and of ten averaged at 1000 Hz (a third),
and a classifier keyed on the noise level (the residual's RMS is one of its inputs) then
decides differently at the two rates (issue 11: 0.77 vs 0.61 of the validation falls, the
model fitted at 100 Hz).  The features:

* the comb residual ``r`` [m/s] (the torso's velocity change over ``H`` minus the same
  change one stride earlier), and ``r`` over its own recent RMS (the innovation test's
  ratio, dimensionless);
* the torso's velocity [m/s] and its change over ``H`` (``comb_window_s``) [m/s];
* the reading relative to the walker, ``d = reading - p_walker = F/K + (b/K) v_walker``
  [m] (section 5.2), and its change over ``H`` [m];
* the torso's velocity change over a step, :data:`LONG_WINDOW_S` [m/s] (a voluntary change is slow);
* the walker's commanded twist (forward, lateral, ``l'`` x yaw rate) [m/s] and the change of its
  forward and yaw parts over ``H`` [m/s];
* the stride period [s], whether the comb is judging (period known, warmed up), the comb
  residual's magnitude and its recent RMS per axis [m/s] (how well the gait predicts itself);
* the sway against the stride's prediction, over the last ``H`` and the last
  :data:`MID_WINDOW_S` (about a step): the RMS of the lateral velocity minus the lateral
  velocity one stride earlier [m/s], the sway's deficit (the mean of ``|v_lat|`` one stride
  earlier minus ``|v_lat|`` now) [m/s], and the log of the ratio of the lateral velocity's
  spread now to its spread one stride earlier [-].  A fall stops the gait: its sway coasts
  out, which the stride's prediction does not;
* forward: the torso's velocity relative to the walker's commanded one [m/s], the
  extrapolated centre of mass (Hof 2005) in the walker's frame, ``d + (v - u) / omega0`` with
  the XCoM trigger's ``omega0 = sqrt(g / L)`` [m], and the change of ``d`` over
  :data:`MID_WINDOW_S` [m].

:class:`GridFeatures` computes them; it is the one implementation, used by the run-time
trigger and by the training script (``sim/train_detector.py`` replays recorded trigger
inputs through it), so the features the model was fitted on are the ones it sees.

The model is a gradient-boosted ensemble of shallow regression trees (or a logistic
regression) exported to JSON (``walker_qp/data/learned_detector.json``, with its
provenance: tuning seeds, features, fit date, tuning figures).  The run time is numpy
only: each tree is walked to its leaf, the leaves' values summed into a log-odds
score.  The model file's ``decision`` key names the rule that turns the scores into a fall
(:data:`DECISIONS`; both chosen on the tuning population for a stated false-alarm budget, the
model file says which):

* ``"persist"`` (the default, and every model file before session 8): the score over
  ``threshold`` for ``persist`` consecutive grid samples;
* ``"cusum"``: Page's sequential test (CUSUM) on the log-odds, ``S = max(0, S + score -
  cusum_k)``, a fall when ``S >= cusum_h``.  ``cusum_k`` [log-odds] is the reference a score
  must exceed to count as evidence of a fall, ``cusum_h`` [log-odds x grid samples] the
  evidence summed over the samples that declares one.  A score far over the reference fires
  in a sample or two, one just over it after many (``cusum_h / (score - cusum_k)``); a score
  under it takes evidence away instead of restarting the count.

An invalid cycle (a NaN reading: the force is invalid; a NaN heading, odometry or twist) is no
sample, as in the stride comb: the interval's next valid cycle is its point sample; a feature
row that is not finite is never a fall and resets the decision's state.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import NDArray

from walker_qp.config import TriggerConfig
from walker_qp.errors import ConfigError
from walker_qp.stride_comb import StrideCombTrigger
from walker_qp.xcom import G_MPS2

if TYPE_CHECKING:
    from walker_qp.triggers import TriggerInputs

Array = NDArray[np.float64]

#: The packaged model (fitted by ``python -m sim.train_detector`` on the tuning seeds only).
MODEL_PATH = Path(__file__).resolve().parent / "data" / "learned_detector.json"
#: Model-file schema version this module reads.
SCHEMA = 1
#: The decision rules a model file may name (its ``decision`` key; absent: ``"persist"``).
DECISIONS: tuple[str, ...] = ("persist", "cusum")
#: Feature names, in the order of :attr:`GridFeatures.x` (units in the module docstring).
FEATURES: tuple[str, ...] = (
    "r_fwd",
    "r_lat",
    "z_fwd",
    "z_lat",
    "dv_fwd",
    "dv_lat",
    "v_fwd",
    "v_lat",
    "d_fwd",
    "d_lat",
    "dd_fwd",
    "dd_lat",
    "u_fwd",
    "u_lat",
    "u_yaw",
    "period_s",
    "judging",
    "r_norm",
    "rms_fwd",
    "rms_lat",
    "dvl_fwd",
    "dvl_lat",
    "du_fwd",
    "du_yaw",
    "e_lat_h",
    "e_lat_m",
    "sway_def_h",
    "sway_def_m",
    "sway_ratio",
    "xi_fwd",
    "vrel_fwd",
    "ddm_fwd",
)
#: Features whose sign flips when the scene is mirrored left-right (the training's augmentation).
LATERAL_ODD: tuple[str, ...] = (
    "r_lat",
    "z_lat",
    "dv_lat",
    "v_lat",
    "d_lat",
    "dd_lat",
    "u_lat",
    "u_yaw",
    "dvl_lat",
    "du_yaw",
)
#: The longer window of ``dvl`` (the torso's velocity change over a step) [s].
LONG_WINDOW_S = 0.5
#: RMS floor of the z ratios [m/s]: about the filtered velocity's noise at 100 Hz (0.013 m/s).
Z_FLOOR_MPS = 0.01
#: The window of the sway features and of ``ddm_fwd`` [s]: half the shortest stride searched
#: (``comb_stride_min_s`` = 0.6 s), i.e. about one step: the sway of the last step against the
#: same step one stride earlier.
MID_WINDOW_S = 0.3


class _TimeOnly:
    """A cycle's time with an invalid reading: what the stride comb reads of :class:`TriggerInputs`
    (``walker_qp.triggers`` imports this module, so it is not imported here)."""

    def __init__(self) -> None:
        self.t_s = 0.0
        self.dt_s = 0.0
        self.torso_reading_m = np.full(2, math.nan)
        self.position_m = self.torso_reading_m
        self.walker_heading_rad = 0.0
        self.heading_rad = 0.0


def _xy(v: Array) -> tuple[float, float]:
    """The first two entries of ``v`` as floats (``np.asarray(v, dtype=float).reshape(-1)[:2]``; a
    1-D array, the control loop's views, through ``tolist``: issue #13)."""
    a = v.tolist() if isinstance(v, np.ndarray) and v.ndim == 1 else np.asarray(v, dtype=float).reshape(-1).tolist()
    return float(a[0]), float(a[1])


#: Thresholds handed to the inner stride comb: out of reach, it only computes (never fires).
_OUT_OF_REACH_MPS = 10.0


class GridFeatures:
    """The feature row of every grid sample of the stride comb (see the module docstring).

    Attributes
    ----------
    x
        The newest feature row (``len(FEATURES)`` floats, in :data:`FEATURES` order).
    t_s
        Time of the control cycle that completed it [s] (the comb's own convention: the
        interval's mean is taken when the first reading of the next interval arrives).
    comb
        The inner :class:`StrideCombTrigger` (thresholds out of reach: it never fires).
    """

    def __init__(self, cfg: TriggerConfig) -> None:
        quiet = replace(
            cfg,
            comb_lateral_mps=_OUT_OF_REACH_MPS,
            comb_forward_mps=_OUT_OF_REACH_MPS,
            comb_backward_mps=_OUT_OF_REACH_MPS,
        )
        # the plain comb (no prediction gain): the features the shipped model was fitted on (issue 11)
        self.comb = StrideCombTrigger(quiet, gain=False)
        self.lag_h = self.comb.lag_h
        self.lag_long = max(1, round(LONG_WINDOW_S / self.comb.grid_s))
        self.lag_mid = max(self.lag_h, round(MID_WINDOW_S / self.comb.grid_s))
        self._back = np.arange(self.lag_mid)  # samples back from the newest, over the mid window
        # the sway windows (GridFeatures._sway), preallocated: newest first, and scratch of their length
        # rows (now, then), (squared error, deficit) and scratch: one numpy call does both rows, each row
        # reduced along itself (the pairwise sum of its own 1-D reduction: tests/test_hot_path.py)
        self._nt, self._ed, self._work2 = (np.zeros((2, self.lag_mid)) for _ in range(3))
        self._now, self._then = self._nt
        self._err, self._deficit = self._ed
        self._abs_now, self._abs_then = self._work2
        self._ed_h = self._ed[:, : self.lag_h]  # the last H of both
        self._sums = np.zeros(6)  # the sums over H and over the mid window of (error, deficit); (now, then)
        self._sum_h, self._sum_m, self._mean_nt = self._sums[0:2], self._sums[2:4], self._sums[4:6]
        self._mean_col = self._mean_nt[:, None]  # the two means, a column (broadcast along the rows)
        self._var = np.zeros(2)  # the sums of squared deviations of now, then
        self._rev: Array = np.zeros(0)  # the comb's lateral velocity history, newest first (a view)
        self._rev_of: Array | None = None  # the history array it is a view of
        self._ia = np.zeros(self.lag_mid, dtype=np.int64)
        self._ib = np.zeros(self.lag_mid, dtype=np.int64)
        # omega0 = sqrt(g / L) of the extrapolated centre of mass (Hof 2005), the XCoM trigger's own L
        self.omega0 = math.sqrt(G_MPS2 / cfg.xcom_pendulum_length_m)
        # what the inner comb is handed for a cycle that is not its interval's point sample: the time only
        self._skip = cast("TriggerInputs", _TimeOnly())
        self.reset()

    def reset(self) -> None:
        """Forget every state (the inner comb's too)."""
        self.comb.reset()
        self.x = np.zeros(len(FEATURES))
        self.t_s = math.nan
        self._bin = -1
        self._taken = -1  # the grid interval whose point sample the comb has (-1: none)
        self._point = (math.nan, math.nan, math.nan, math.nan, math.nan)  # d_fwd, d_lat, u_fwd, u_lat, u_yaw
        # d, u_fwd, u_yaw of the last lag_mid + 1 samples (a ring of float tuples)
        self._d_hist: list[tuple[float, float, float, float]] = [(0.0, 0.0, 0.0, 0.0)] * (self.lag_mid + 1)

    @property
    def warm(self) -> bool:
        """The comb's filter and its ``H`` history have settled (``comb_warmup_s``)."""
        c = self.comb
        return c.count * c.grid_s >= c.cfg.comb_warmup_s and c.count > self.lag_h

    def update(self, inp: TriggerInputs) -> bool:
        """One control cycle; True when a new grid sample's feature row is in :attr:`x`.

        Only the first valid cycle of each grid interval is evidence (a *point sample*, see the
        module docstring): the inner comb is handed the others with their reading invalid, which
        it leaves out of its interval mean, so its mean is that one reading at every rate.
        """
        comb = self.comb
        before = comb.count
        b = math.floor(float(inp.t_s) / comb.grid_s + 1e-9)
        if b == self._taken and b == comb.bin:
            # the interval's point sample is taken and the comb is in this interval already: what it would
            # be handed (the time only, an invalid reading) changes nothing in it, nor here (issue #13)
            return False
        reading = inp.torso_reading_m if inp.torso_reading_m is not None else inp.position_m
        heading = inp.walker_heading_rad if inp.walker_heading_rad is not None else inp.heading_rad
        rx, ry = _xy(reading)
        walker = inp.walker_position_m
        wx, wy = (0.0, 0.0) if walker is None else _xy(walker)
        u = list(map(float, inp.walker_velocity_mps))
        vals = (rx, ry, wx, wy, float(heading), *u)
        # the comb's own rule: an invalid reading (or heading, odometry, twist) is no evidence
        take = b != self._taken and all(map(math.isfinite, vals))
        if take:
            comb.update(inp)
        else:  # the interval's sample is taken (or this cycle is invalid): the comb only sees the time
            skip = self._skip
            skip.t_s, skip.dt_s = inp.t_s, inp.dt_s
            comb.update(skip)
        new = comb.count != before
        if new:
            self._row(float(inp.t_s))
        if b != self._bin:
            self._point = (math.nan, math.nan, math.nan, math.nan, math.nan)
            self._bin = b
        if take:
            self._taken = b
            c, s = math.cos(heading), math.sin(heading)
            dx, dy = rx - wx, ry - wy
            self._point = (c * dx + s * dy, -s * dx + c * dy, u[0], u[1], u[2])
        return new

    def _row(self, t_s: float) -> None:
        """The feature row of the grid sample the comb has just completed, into :attr:`x`.

        Elementwise work in Python floats, the sums over the sway windows numpy's reductions (the
        operations ``a.mean()`` and ``a.std()`` make; two windows a call, each row reduced along
        itself) on preallocated windows (issue #13): the same numbers as the numpy expressions.
        """
        comb = self.comb
        self.t_s = t_s
        # the point sample of the interval the comb has just completed (it had a valid reading)
        d_fwd, d_lat, u0, u1, u2 = self._point
        k = comb.count - 1  # this sample's index
        ring = self._d_hist
        size = len(ring)
        ring[k % size] = (d_fwd, d_lat, u0, u2)
        old = ring[(k - self.lag_h) % size] if k >= self.lag_h else ring[0]
        old_mid = ring[(k - self.lag_mid) % size] if k >= self.lag_mid else ring[0]
        m = min(comb.count, comb.n_hist)
        h = comb.hist
        n0, n1 = h[m - 1].tolist()
        b0, b1 = (h[m - 1 - self.lag_h] if m > self.lag_h else h[0]).tolist()
        l0, l1 = (h[m - 1 - self.lag_long] if m > self.lag_long else h[0]).tolist()
        rms0, rms1 = comb.residual_rms
        r0, r1 = comb.residual.tolist()
        z_lat = r1 / (rms1 + Z_FLOOR_MPS)
        e_h, e_m, def_h, def_m, ratio = self._sway(m, max(1, round(comb.period_s / comb.grid_s)))
        vrel = n0 - u0
        self.x[:] = (
            r0,
            r1,
            r0 / (rms0 + Z_FLOOR_MPS),
            z_lat,
            n0 - b0,
            n1 - b1,
            n0,
            n1,
            d_fwd,
            d_lat,
            d_fwd - old[0],
            d_lat - old[1],
            u0,
            u1,
            u2,
            comb.period_s,
            1.0 if comb.judging else 0.0,
            math.hypot(r0, r1),
            rms0,
            rms1,
            n0 - l0,
            n1 - l1,
            u0 - old[2],
            u2 - old[3],
            e_h,
            e_m,
            def_h,
            def_m,
            ratio,
            # forward: the torso's lead on the walker, its extrapolated centre of mass (Hof 2005) in the
            # walker's frame, d + (v_torso - v_walker) / omega0, and the lead's change over the mid window
            d_fwd + vrel / self.omega0,
            vrel,
            d_fwd - old_mid[0],
        )

    def _sway(self, m: int, p: int) -> tuple[float, float, float, float, float]:
        """The sway against the stride's prediction (the lateral velocity ``p`` grid samples, one
        stride, earlier) over the last ``H`` and the last mid window, with ``m`` rows of history:
        ``(e_lat_h, e_lat_m, sway_def_h, sway_def_m, sway_ratio)``.  A fall stops the gait, its sway
        coasts out (fall_stop_time_s), the stride's prediction does not.

        Row ``i`` of the windows is ``i`` samples back from the newest (row 0 at the start of the
        history when it is shorter), as the index arrays ``max(m - 1 - i, 0)`` and ``max(. - p, 0)``
        of the numpy form picked them.
        """
        hist = self.comb.hist
        if self._rev_of is not hist:  # the comb's reset makes a new history array
            self._rev, self._rev_of = hist[::-1, 1], hist
        rev = self._rev
        now, then = self._now, self._then
        top, n = m - 1, now.shape[0]
        if top - (n - 1) - p >= 0:  # both windows inside the history: plain runs, newest first
            first = hist.shape[0] - 1 - top  # rev[first] = lat[top]
            now[...] = rev[first : first + n]
            then[...] = rev[first + p : first + p + n]
        else:  # a short history: the first row repeats (the index arrays clipped at 0)
            lat = hist[:, 1]
            ia, ib = self._ia, self._ib
            np.subtract(top, self._back, out=ia)
            np.maximum(ia, 0, out=ia)
            np.subtract(ia, p, out=ib)
            np.maximum(ib, 0, out=ib)
            lat.take(ia, out=now)
            lat.take(ib, out=then)
        nh = self.lag_h
        err = self._err
        np.subtract(now, then, out=err)
        np.multiply(err, err, out=err)
        np.abs(self._nt, out=self._work2)
        np.subtract(self._abs_then, self._abs_now, out=self._deficit)  # |v_lat then| - |v_lat now|
        np.add.reduce(self._ed_h, axis=1, out=self._sum_h)
        np.add.reduce(self._ed, axis=1, out=self._sum_m)
        # the spreads, as ndarray.std: the mean (sum over count), the squared deviations, their sum
        np.add.reduce(self._nt, axis=1, out=self._mean_nt)
        np.divide(self._mean_nt, n, out=self._mean_nt)
        work = self._work2
        np.subtract(self._nt, self._mean_col, out=work)
        np.multiply(work, work, out=work)
        np.add.reduce(work, axis=1, out=self._var)
        s_eh, s_dh, s_em, s_dm = self._sums[:4].tolist()
        v_now, v_then = self._var.tolist()
        e_h, e_m = math.sqrt(s_eh / nh), math.sqrt(s_em / n)
        def_h, def_m = s_dh / nh, s_dm / n
        ratio = math.log((math.sqrt(v_now / n) + Z_FLOOR_MPS) / (math.sqrt(v_then / n) + Z_FLOOR_MPS))
        return e_h, e_m, def_h, def_m, ratio


class SplitWalk:
    """The one-row walk of a tree ensemble, allocation-free (issue #13): every split's comparison
    at once, every node's next node from it, then ``depth`` lookups for all trees.

    The walk of :meth:`TreeEnsemble.scores` on one row (a node goes left when
    ``x[feature] <= threshold``; a leaf stays where it is; after ``depth`` steps the node's value
    counts), with the same comparisons: each split's is made once, for all splits, and gives
    its next node (:attr:`next_node`: the left child where the comparison holds, the right one
    elsewhere; a leaf's next node is itself), so each step of all trees is one lookup.  The
    reachable nodes are renumbered so that each split's children are neighbours (left, then
    right), so its next node is ``right - go`` (``go`` the comparison as 0 / 1): one integer
    subtraction instead of a copy and a masked copy.  The pairs holding a split and the splits'
    roots come first (one contiguous comparison and subtraction); a leaf among them is compared
    as ``0 <= inf`` on a constant slot after the row (always true) with its own id + 1 as its
    "right", so its next node is itself whatever the row holds.  The leaf pairs and the leaf roots
    follow (next node: themselves).  The values reached are summed by numpy's ``add.reduce`` in
    tree order, the sum ``leaf[rows, node].sum()`` makes, so the score is the same float
    (``tests/test_hot_path.py``, ``tests/test_learned.py``).
    A dozen numpy calls a row: at one grid sample in ten control cycles they run with cold
    caches, where each call costs several times its warm cost.

    Parameters
    ----------
    feature, threshold, left, right, value
        (trees, nodes) arrays of :class:`TreeEnsemble` (feature -1: a leaf or padding).
    depth
        Steps of the walk (:attr:`TreeEnsemble.depth`).
    n_features
        Length of a feature row.
    """

    def __init__(
        self,
        feature: NDArray[np.int64],
        threshold: Array,
        left: NDArray[np.int64],
        right: NDArray[np.int64],
        value: Array,
        depth: int,
        n_features: int,
    ) -> None:
        trees = feature.shape[0]
        # the reachable nodes, renumbered: each split's two children side by side (left, right), the pairs
        # with a split in them and the splits' roots first (the compared region), then the leaf pairs and
        # the leaf roots.  A leaf in the compared region is compared against +inf on the constant slot
        # ``x[n_features] = 0`` (always true), its right neighbour its "right child": it stays where it is.
        region: list[list[tuple[int, int]]] = [[], []]  # (tree, node) in new order: compared, leaves
        for i in range(trees):
            region[0 if feature[i, 0] >= 0 else 1].append((i, 0))
            stack = [0]
            while stack:
                j = stack.pop()
                if feature[i, j] < 0:
                    continue
                lo, hi = int(left[i, j]), int(right[i, j])
                both_leaves = feature[i, lo] < 0 and feature[i, hi] < 0
                region[1 if both_leaves else 0].extend(((i, lo), (i, hi)))
                stack.extend((hi, lo))
        nodes = region[0] + region[1]
        new_id = {node: k for k, node in enumerate(nodes)}
        self.splits = ns = len(region[0])  # the compared region (splits and their leaf siblings)
        self.root = np.array([new_id[(i, 0)] for i in range(trees)], dtype=np.int64)
        self.depth = depth
        self.split_feature = np.full(ns, n_features, dtype=np.int64)
        self.split_threshold = np.full(ns, math.inf)
        self.right = np.arange(1, ns + 1, dtype=np.int64)  # a leaf's: its own id + 1 (its next: itself)
        for k, (i, j) in enumerate(region[0]):
            if feature[i, j] >= 0:
                self.split_feature[k] = feature[i, j]
                self.split_threshold[k] = threshold[i, j]
                self.right[k] = new_id[(i, int(right[i, j]))]
                assert new_id[(i, int(left[i, j]))] == self.right[k] - 1
        self.value = np.array([value[i, j] for i, j in nodes])
        #: every node's next node for this row (the compared region's set by :meth:`leaf_sum`; a leaf: itself)
        self.next_node = np.arange(len(nodes), dtype=np.int64)
        self._next_split = self.next_node[:ns]
        self._xe = np.zeros(n_features + 1)  # the row and the constant slot 0
        self._x_head = self._xe[:n_features]
        self._x32 = np.zeros(n_features, dtype=np.float32)
        self._xv = np.zeros(ns)
        # the comparisons as int64 0 / 1: their bools written into the low byte of each (the other bytes
        # stay 0), so ``right - go`` is one int64 subtraction (a bool operand would be cast through a buffer)
        self._go = np.zeros(ns, dtype=np.int64)
        low = 0 if np.little_endian else 7
        self._go_left = self._go.view(np.bool_).reshape(ns, 8)[:, low]
        self._nodes = (np.zeros(trees, dtype=np.int64), np.zeros(trees, dtype=np.int64))
        self._leaves = np.zeros(trees)

    def leaf_sum(self, x: Array, float32: bool) -> float:
        """Sum of the values the row ``x`` reaches in :attr:`depth` steps, over all trees.

        ``float32``: the row rounded to float32 first (scikit-learn's classic trees), then compared
        in float64, as :meth:`TreeEnsemble.scores` does.
        """
        if float32:
            self._x32[...] = x  # the rounding of ``x.astype(np.float32)``
            np.copyto(self._x_head, self._x32)
        else:
            np.copyto(self._x_head, x)
        self._xe.take(self.split_feature, out=self._xv, mode="clip")  # indices in range by construction
        np.less_equal(self._xv, self.split_threshold, out=self._go_left)
        np.subtract(self.right, self._go, out=self._next_split)  # the left child where it holds, else the right
        node, other = self._nodes
        table = self.next_node
        if self.depth > 0:
            table.take(self.root, out=node, mode="clip")  # the first step, from the roots
        else:
            node[...] = self.root
        for _ in range(self.depth - 1):
            table.take(node, out=other, mode="clip")
            node, other = other, node
        self.value.take(node, out=self._leaves, mode="clip")
        return float(np.add.reduce(self._leaves))  # = leaf[rows, node].sum(): numpy's sum, tree order


class TreeEnsemble:
    """A gradient-boosted tree ensemble (or a logistic regression) from its JSON export.

    ``score(x)`` is the log-odds of "a fall in progress" for one feature row: trees are
    walked from the root (``x[feature] <= threshold`` goes left; with ``compare =
    "float32"`` the row is rounded to float32 first, as scikit-learn's classic trees do,
    its histogram trees compare in float64), and ``base + rate x sum(leaf values)`` is
    returned.  A logistic model is ``intercept + coef . (x - mean) / scale``.
    """

    def __init__(self, model: dict[str, Any]) -> None:
        validate_model(model)
        self.kind = str(model["kind"])
        self.features = tuple(model["features"])
        if self.kind == "gbt":
            trees = model["trees"]
            n = max(len(t["feature"]) for t in trees)
            self.depth = max(int(t.get("depth", n)) for t in trees)
            shape = (len(trees), n)
            self.feature = np.full(shape, -1, dtype=np.int64)
            self.threshold = np.zeros(shape)
            self.left = np.zeros(shape, dtype=np.int64)
            self.right = np.zeros(shape, dtype=np.int64)
            self.leaf = np.zeros(shape)
            for i, t in enumerate(trees):
                k = len(t["feature"])
                self.feature[i, :k] = t["feature"]
                self.threshold[i, :k] = t["threshold"]
                self.left[i, :k] = t["left"]
                self.right[i, :k] = t["right"]
                self.leaf[i, :k] = t["value"]
            self.rows = np.arange(len(trees))
            self._walk = SplitWalk(
                self.feature, self.threshold, self.left, self.right, self.leaf, self.depth, len(FEATURES)
            )
            self.base = float(model["base"])
            self.rate = float(model["learning_rate"])
            self.float32 = model.get("compare", "float32") == "float32"
        else:
            self.mean = np.array(model["mean"], dtype=float)
            self.scale = np.array(model["scale"], dtype=float)
            self.coef = np.array(model["coef"], dtype=float)
            self.intercept = float(model["intercept"])

    def score(self, x: Array) -> float:
        """Log-odds of a fall for one feature row (NaN if the row is not finite).

        The same walk as :meth:`scores` (same comparisons, same leaves, the leaves' values summed
        by numpy in tree order): :class:`SplitWalk`, the control loop's form (issue #13).
        """
        if not all(map(math.isfinite, x.tolist())):  # = np.all(np.isfinite(x)), a fraction of its cost
            return math.nan
        if self.kind == "logistic":
            return self.intercept + float(self.coef @ ((x - self.mean) / self.scale))
        return self.base + self.rate * self._walk.leaf_sum(x, self.float32)

    def scores(self, xs: Array) -> Array:
        """Log-odds of many rows at once (rows = samples); the training script's check of the export."""
        if self.kind == "logistic":
            out: Array = self.intercept + ((xs - self.mean) / self.scale) @ self.coef
            return out
        x32 = xs.astype(np.float32).astype(np.float64) if self.float32 else xs
        n = xs.shape[0]
        node = np.zeros((n, self.rows.size), dtype=np.int64)
        rows = np.broadcast_to(self.rows, node.shape)
        for _ in range(self.depth):
            f = self.feature[rows, node]
            leaf = f < 0
            xv = np.take_along_axis(x32, np.where(leaf, 0, f), axis=1)
            go_left = xv <= self.threshold[rows, node]
            node = np.where(leaf, node, np.where(go_left, self.left[rows, node], self.right[rows, node]))
        total: Array = self.base + self.rate * self.leaf[rows, node].sum(axis=1)
        return total


def validate_model(model: dict[str, Any]) -> None:
    """Raise :class:`~walker_qp.errors.ConfigError` (a ``ValueError``) naming what is wrong unless
    ``model`` is a usable model file."""
    try:
        _validate(model)
    except (TypeError, KeyError, AttributeError, IndexError) as e:  # a malformed file is refused, not a crash
        raise ConfigError(f"learned detector model: malformed ({type(e).__name__}: {e})") from e


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _validate(model: dict[str, Any]) -> None:
    def need(cond: bool, what: str) -> None:
        if not cond:
            raise ConfigError(f"learned detector model: {what}")

    need(isinstance(model, dict), "not a JSON object")
    need(model.get("schema") == SCHEMA, f"schema {model.get('schema')!r}, expected {SCHEMA}")
    need(tuple(model.get("features", ())) == FEATURES, "features differ from walker_qp.learned.FEATURES")
    need(model.get("kind") in ("gbt", "logistic"), f"kind {model.get('kind')!r} is not gbt or logistic")
    need(model.get("compare", "float32") in ("float32", "float64"), "compare must be float32 or float64")
    need(_number(model.get("threshold")), "threshold must be a finite number")
    need(isinstance(model.get("persist"), int) and model["persist"] >= 1, "persist must be an integer >= 1")
    decision = model.get("decision", "persist")
    need(decision in DECISIONS, f"decision {decision!r} is not one of {DECISIONS}")
    if decision == "cusum":
        need(_number(model.get("cusum_k")), "cusum_k (the reference log-odds) must be a finite number")
        need(_number(model.get("cusum_h")) and model["cusum_h"] > 0, "cusum_h must be a finite number > 0")
    prov = model.get("provenance", {})
    need(isinstance(prov, dict) and bool(prov.get("seeds")), "provenance.seeds missing")
    nf = len(FEATURES)
    if model["kind"] == "gbt":
        trees: list[Any] = model.get("trees") or []
        need(isinstance(trees, list) and len(trees) > 0, "no trees")
        for i, t in enumerate(trees):
            k = len(t.get("feature", ()))
            need(k > 0, f"tree {i} is empty")
            for key in ("threshold", "left", "right", "value"):
                need(len(t.get(key, ())) == k, f"tree {i}: {key} has not {k} entries")
            for j in range(k):
                f = t["feature"][j]
                if f >= 0:
                    need(f < nf, f"tree {i} node {j}: feature {f} out of range")
                    need(0 < t["left"][j] < k and 0 < t["right"][j] < k, f"tree {i} node {j}: child out of range")
                    need(math.isfinite(t["threshold"][j]), f"tree {i} node {j}: threshold not finite")
                else:
                    need(math.isfinite(t["value"][j]), f"tree {i} node {j}: leaf value not finite")
        need(math.isfinite(float(model.get("base", math.nan))), "base")
        need(math.isfinite(float(model.get("learning_rate", math.nan))), "learning_rate")
    else:
        for key in ("mean", "scale", "coef"):
            v = model.get(key)
            need(isinstance(v, list) and len(v) == nf and all(math.isfinite(a) for a in v), f"{key}")
        need(all(a > 0 for a in model["scale"]), "scale must be positive")
        need(math.isfinite(float(model.get("intercept", math.nan))), "intercept")


def load_model(path: Path | str | None = None) -> dict[str, Any]:
    """The model file (default: the packaged one), validated."""
    text = Path(path or MODEL_PATH).read_text(encoding="utf-8")
    model: dict[str, Any] = json.loads(text)
    validate_model(model)
    return model


@functools.lru_cache(maxsize=4)
def _cached_model(path: str, mtime_ns: int, size: int) -> tuple[dict[str, Any], TreeEnsemble]:
    """The model file at ``path`` and its ensemble, parsed once per version of the file (a trial
    builds a trigger: parsing 200 trees took ~25 ms of each).  Both are only read afterwards."""
    model = load_model(path)
    return model, TreeEnsemble(model)


def packaged_model(path: Path | str | None = None) -> tuple[dict[str, Any], TreeEnsemble]:
    """The (packaged) model and its ensemble, parsed again only when the file changes."""
    p = Path(path or MODEL_PATH)
    st = p.stat()
    return _cached_model(str(p.resolve()), st.st_mtime_ns, st.st_size)


class LearnedTrigger:
    """``trigger.kind = "learned"``: the model's score, decided by the model file's rule (see the module docstring).

    Attributes
    ----------
    score
        The newest grid sample's log-odds (NaN until the first judged sample).
    decision
        The model file's rule: ``"persist"`` or ``"cusum"`` (:data:`DECISIONS`).
    over
        ``persist``: grid samples in a row over ``threshold``.
    cusum
        ``cusum``: Page's statistic ``S`` [log-odds x grid samples] (0 after a reset).
    fired_axis
        ``forward``/``backward``/``left``/``right``: the sign of the larger comb-residual ratio.
    """

    name = "learned"

    def __init__(self, cfg: TriggerConfig, dt_s: float | None = None, model: dict[str, Any] | None = None) -> None:
        self.cfg = cfg
        if model is None:
            self.model, self.ensemble = packaged_model()
        else:
            self.model, self.ensemble = model, TreeEnsemble(model)
        self.threshold = float(self.model["threshold"])
        self.persist = int(self.model["persist"])
        self.decision = str(self.model.get("decision", "persist"))
        self.cusum_k = float(self.model.get("cusum_k", math.nan))
        self.cusum_h = float(self.model.get("cusum_h", math.nan))
        self.features = GridFeatures(cfg)
        self.reset()

    def reset(self) -> None:
        """Forget every state (re-arm after a release)."""
        self.features.reset()
        self.over = 0
        self.cusum = 0.0
        self.score = math.nan
        self.fired_axis = ""

    @property
    def value(self) -> float:
        """The decision's margin (> 0: over): ``persist``, the newest log-odds minus ``threshold``;
        ``cusum``, the statistic ``S`` minus ``cusum_h`` (NaN until the first judged sample)."""
        if self.decision == "cusum":
            return self.cusum - self.cusum_h if math.isfinite(self.score) else math.nan
        return self.score - self.threshold

    def update(self, inp: TriggerInputs) -> bool:
        """One control cycle; True when a fall is detected (decided on grid samples only)."""
        self.fired_axis = ""
        feats = self.features
        if not feats.update(inp):
            return False
        if not feats.warm:
            self.over = 0
            self.cusum = 0.0
            return False
        s = self.ensemble.score(feats.x)
        self.score = s
        if not math.isfinite(s):  # NaN is never a fall, and resets the state
            self.over = 0
            self.cusum = 0.0
            return False
        if self.decision == "cusum":
            # Page's test: the evidence over the reference, summed, never below 0
            self.cusum = max(0.0, self.cusum + (s - self.cusum_k))
            if not self.cusum >= self.cusum_h:
                return False
        else:
            if not s > self.threshold:
                self.over = 0
                return False
            self.over += 1
            if self.over < self.persist:
                return False
        x = feats.x
        zf, zl = float(x[2]), float(x[3])
        if abs(zf) >= abs(zl):
            self.fired_axis = "forward" if zf >= 0.0 else "backward"
        else:
            self.fired_axis = "left" if zl >= 0.0 else "right"
        return True
