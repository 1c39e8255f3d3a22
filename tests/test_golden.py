"""Golden trials: the current code reproduces two recorded closed-loop trials to 1e-9 (issue #13).

The files ``tests/data/golden_fall_S1.npz`` (a lateral fall with the tunnel) and
``tests/data/golden_nofall_slalom_S1.npz`` (a walk with turns, no fall) were
recorded by ``python tests/data/make_golden.py``: per cycle, the wheel commands,
the twist sent, the pose estimate, the trigger value / fired flag / tunnel
state, the support force and the simulator's true pose.  A speed-up (batched
Kalman filter, closed-form kinematics, vectorised plant) must not change a
number.  A change of behaviour *on purpose* (e.g. the patient model of issue
#10) regenerates them with ``PYTHONPATH=$PWD python tests/data/make_golden.py``
and says so in its commit.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"
_spec = importlib.util.spec_from_file_location("make_golden", DATA / "make_golden.py")
assert _spec is not None and _spec.loader is not None
make_golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_golden)

ATOL = 1e-9


@pytest.mark.parametrize("stem", sorted(make_golden.TRIALS))
def test_golden_trial_reproduced(stem: str) -> None:
    golden = dict(np.load(DATA / f"{stem}.npz"))
    now = make_golden.capture(make_golden.TRIALS[stem])
    assert sorted(now) == sorted(golden)
    for key, ref in golden.items():
        got = now[key]
        assert got.shape == ref.shape, f"{stem}.{key}: shape {got.shape} != golden {ref.shape}"
        if ref.dtype.kind == "f":
            # NaN where the golden has NaN (the learned trigger's value before its warm-up), nowhere else
            nan = np.isnan(ref)
            assert np.array_equal(np.isnan(got), nan), f"{stem}.{key}: NaN at other cycles than the golden's"
            err = np.where(nan, 0.0, np.abs(got - ref))
            worst = int(np.argmax(err.max(axis=1) if err.ndim > 1 else err))
            assert float(err.max()) <= ATOL, (f"{stem}.{key}: |diff| {err.max():.3e} > {ATOL:.0e}, first worst at "
                                              f"cycle {worst} (t = {golden['t_s'][worst]:.3f} s)")
        else:
            bad = np.flatnonzero(got != ref)
            assert bad.size == 0, f"{stem}.{key}: differs at {bad.size} cycles, first {bad[:5]}"


def test_golden_trials_exercise_what_they_guard() -> None:
    """The fall file has a trigger, the tunnel and a support force; the no-fall file turns.

    (Whether the no-fall walk stays untriggered is the trigger's specification, tested with the
    triggers; the golden file records whatever the current behaviour is.)
    """
    fall = np.load(DATA / "golden_fall_S1.npz")
    assert fall["fired"].any() and (fall["state"] > 0).any()
    assert np.abs(fall["support_force_n"]).max() > 1.0
    nofall = np.load(DATA / "golden_nofall_slalom_S1.npz")
    assert np.ptp(nofall["truth_walker_pose"][:, 2]) > 0.3  # heading swings by > 0.3 rad
