"""The safety filter's preallocated hard rows (:class:`HardRows`, issue #13) decide exactly as the
general functions they replace on the hot path: the same half-spaces as
``Problem.hard_halfspaces``, the same violation as ``halfspace_violation`` and the same guarded
command as ``enforce_hard_limits`` -- bit for bit, on every kind of cycle (tunnel off, on, releasing,
the safety zone's freed faces, the slip polygon binding) and at points inside, on and outside the
hard set, NaN included.
"""

from __future__ import annotations

import numpy as np
import pytest

from solvers.base import halfspace_violation
from walker_qp.analysis.reference_qp import INPUT_KINDS, random_inputs
from walker_qp.config import WalkerConfig
from walker_qp.safety_filter import QPBuilder, enforce_hard_limits


def _rows(g: np.ndarray, h: np.ndarray) -> list[tuple[float, ...]]:
    return sorted((*r, b) for r, b in zip(g.tolist(), h.tolist(), strict=True))


@pytest.mark.parametrize("kind", INPUT_KINDS)
def test_hard_rows_decide_bit_for_bit_as_the_general_functions(kind: str) -> None:
    cfg = WalkerConfig()
    rng = np.random.default_rng(sum(map(ord, kind)))
    b = QPBuilder(cfg)
    freed = binding = 0
    for _ in range(150):
        u_ref, u_prev, t, tunnel, _ = random_inputs(rng, cfg, kind)
        problem = b.build(u_ref, u_prev, t, tunnel)
        g_ref, h_ref = problem.hard_halfspaces()
        g, h = b.hard.update(problem)
        assert _rows(g, h) == _rows(g_ref, h_ref)  # the same half-spaces, in another order
        freed += int(g.shape[0] < 8 + b.sides and problem.hard_rows is not None and problem.hard_rows[6])
        # points inside, near and far outside the set (the solver's answer, a push, garbage)
        for scale in (0.3, 1.0, 1.0 + 1e-9, 3.0, 50.0):
            x = np.concatenate([u_ref * scale + rng.normal(0.0, 0.05, 3), rng.normal(0.0, 0.1, 2)])
            assert b.hard.violation(x) == halfspace_violation(g_ref, h_ref, x)
            u = np.array(x[:3])
            got, lam = b.hard.enforce(u.copy())
            ref, lam_ref = enforce_hard_limits(u.copy(), t, b.w_max, problem)
            assert lam == lam_ref and np.array_equal(got, ref)
            binding += lam < 1.0
    assert binding > 0  # the ratio test itself ran, not only the fast accept
    if kind == "zone":
        assert freed > 0  # the faces freed along the axis with no support force were left out
    bad = np.array([np.nan, 0.1, 0.0, 0.0, 0.0])
    assert b.hard.violation(bad) == halfspace_violation(g_ref, h_ref, bad) == np.inf
    got, lam = b.hard.enforce(bad[:3].copy())
    assert lam == 0.0 and np.array_equal(got, np.zeros(3))


def test_hard_rows_refuse_a_problem_whose_arrays_were_replaced() -> None:
    # the views are of the builder's arrays: reading replaced ones would guard stale rows
    b = QPBuilder(WalkerConfig())
    b.problem.u = b.problem.u.copy()
    with pytest.raises(ValueError, match="arrays of the builder's problem"):
        b.hard.update(b.problem)


def test_a_finite_command_near_the_float_limit_is_a_violation_not_a_nan() -> None:
    """inf - inf inside G x is NaN, which no ``viol > tol`` rejects: it must count as a violation."""
    from solvers.base import halfspace_violation

    g, h = np.array([[2.0, -2.0, 0.0]]), np.array([1.0])
    x = np.array([1e308, 1e308, 0.0])  # finite, and 2e308 overflows in both terms
    assert halfspace_violation(g, h, x) == float("inf")
    assert halfspace_violation(g, h, np.array([0.1, 0.0, 0.0])) < 0.0
