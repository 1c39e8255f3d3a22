"""The QP solve deadline is judged on the control thread's CPU time (issue #13).

A solve delayed by preemption (another process, or our own threads holding the interpreter lock)
is still a correct solve: the real-time loop's lateness figures (late SYNCs, ``late_cycles``)
report the delay.  A solver that *works* past ``qp.solve_deadline_us`` is still rejected.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import solvers
from walker_qp.analysis.reference_qp import random_inputs
from walker_qp.config import WalkerConfig, merge
from walker_qp.safety_filter import SafetyFilter

CFG = merge(WalkerConfig(), {"qp": {"secondary": "none", "solve_deadline_us": 500.0}})
DELAY_S = 0.003  # six deadlines


class _Delayed:
    """Wraps a DAQP model: every solve is delayed by ``DELAY_S``, off the CPU or burning it."""

    def __init__(self, model, busy: bool) -> None:
        self.model, self.busy = model, busy
        self.blocker = threading.Event()  # never set: a wait that stands for being preempted

    def solve(self):
        if self.busy:  # a solver that iterates too long
            t_end = time.thread_time() + DELAY_S
            while time.thread_time() < t_end:
                pass
        else:  # the thread is not running (preempted, waiting for the interpreter lock)
            self.blocker.wait(DELAY_S)
        return self.model.solve()

    def __getattr__(self, name):
        return getattr(self.model, name)


@pytest.mark.parametrize("busy", [False, True])
def test_the_deadline_counts_the_solvers_work_not_the_time_it_was_preempted(busy: bool) -> None:
    backend = solvers.get_backend("daqp")
    sf = SafetyFilter(CFG, backend)
    sf.warm_up()
    u_ref, u_prev, t, tunnel, _ = random_inputs(np.random.default_rng(3), CFG, "wheel")
    assert sf.filter(u_ref, u_prev, t, tunnel).source == "qp"
    backend._model = _Delayed(backend._model, busy)
    wall0 = time.perf_counter()
    res = sf.filter(u_ref, u_prev, t, tunnel)
    assert time.perf_counter() - wall0 >= DELAY_S  # the cycle took six deadlines of wall time either way
    if busy:
        assert res.source == "fallback" and res.reason.startswith("deadline:"), res.reason
        assert res.solve_us >= DELAY_S * 1e6
    else:  # on the wall clock this was "deadline: 3xxx us > 500 us" and the fallback
        assert res.source == "qp" and res.reason == "", res.reason
        assert res.solve_us < CFG.qp.solve_deadline_us


class _RaisesAfterDelay(_Delayed):
    """A DAQP model whose solve is delayed by ``DELAY_S`` (off the CPU or burning it), then raises."""

    def solve(self):
        super().solve()
        raise RuntimeError("solver bug")


@pytest.mark.parametrize("busy", [False, True])
def test_a_raising_primary_leaves_the_second_solver_the_cpu_time_it_did_not_use(busy: bool) -> None:
    """The exception path reads the deadline's clock too: what a raising primary spent is the thread's
    CPU time since its solve began (``Backend.solve_started_s``), not the wall time since the build."""
    cfg = merge(WalkerConfig(), {"qp": {"secondary": "osqp", "solve_deadline_us": 2000.0}})
    backend = solvers.get_backend("daqp")
    sf = SafetyFilter(cfg, backend)
    u_ref, u_prev, t, tunnel, _ = random_inputs(np.random.default_rng(3), cfg, "wheel")
    assert sf.filter(u_ref, u_prev, t, tunnel).source == "qp"
    backend._model = _RaisesAfterDelay(backend._model, busy)
    res = sf.filter(u_ref, u_prev, t, tunnel)
    assert res.reason.startswith("solver exception: RuntimeError"), res.reason
    if busy:  # 3 ms of the thread's CPU of a 2 ms deadline: nothing left for the second solver
        assert res.source == "fallback" and res.secondary_reason == "deadline: no time left", res.secondary_reason
    else:  # preempted 3 ms: on the wall clock that was "no time left" too, the CPU time spent is ~0
        assert res.source == "secondary" and res.secondary_reason == "", res.secondary_reason
