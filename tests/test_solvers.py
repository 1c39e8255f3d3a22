"""QP backends: agreement with the exact reference, registry errors, update path, rejection.

The agreement test is generated per installed backend (one parametrised case
each); what is special about a backend (options, how often it may fail to
return a point) is data in :data:`QUIRKS`, and the tolerance it must meet is
the backend's own stated ``tolerance``.
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

import solvers
from solvers import Backend, Problem, Solution, SolverNotAvailableError
from solvers.base import silenced_c_stdout
from walker_qp.config import WalkerConfig, merge
from walker_qp.reference_qp import INPUT_KINDS, ReferenceQP, random_inputs
from walker_qp.safety_filter import QPBuilder, SafetyFilter, hard_rows_at

CFG = WalkerConfig()
N_PER_KIND = 10
#: |s| error allowed per unit of twist tolerance: s = c R u - rhs with c ~ 1.3e4 N s/m
SLACK_PER_TWIST = 2e4


@dataclass(frozen=True)
class Quirk:
    """What the agreement test must know about a backend (everything else is generic)."""

    options: dict[str, Any] = field(default_factory=dict)
    max_fail: float = 0.0  # fraction of instances allowed to come back "not found"
    why: str = ""


QUIRKS: dict[str, Quirk] = {
    "daqp": Quirk(),
    "osqp": Quirk(max_fail=0.35, why="ADMM hits max_iter on tunnel rows scaled ~1.3e4 N s/m (ill-conditioned)"),
    "cvxpy": Quirk(max_fail=0.05, why="CLARABEL may end 'optimal_inaccurate' at tunnel onsets (cost ~1e7)"),
    "qpsolvers": Quirk(options={"solver": "quadprog"}),
    "qpsolvers:daqp": Quirk(max_fail=0.2, why="qpsolvers 4.13 passes blower=-1e30 with sense=5 on equality rows; "
                                              "DAQP then reports infeasible on some tunnel QPs (use 'daqp')"),
    "qpsolvers:osqp": Quirk(options={"tight": True}, max_fail=0.35, why="as osqp"),
    "qpsolvers:proxqp": Quirk(options={"tight": True}, max_fail=0.15, why="PrimalInfeasible on some tunnel onsets"),
}
DEFAULT_QUIRK = Quirk(options={"tight": True})


def quirk(name: str) -> Quirk:
    if name in QUIRKS:
        return QUIRKS[name]
    return DEFAULT_QUIRK if name.startswith("qpsolvers:") else Quirk()


@pytest.fixture(scope="module")
def instances() -> list[tuple[Any, ...]]:
    """Seeded random feasible cycles of every kind, with their exact reference solutions."""
    rng = np.random.default_rng(20261214)
    ref = ReferenceQP(CFG)
    out = []
    for kind in INPUT_KINDS:
        for _ in range(N_PER_KIND):
            u_ref, u_prev, t, tunnel, _ = random_inputs(rng, CFG, kind)
            out.append((u_ref, u_prev, t, tunnel, kind, ref.solve(u_ref, u_prev, t, tunnel)))
    return out


def test_instances_cover_every_row_kind(instances: list[tuple[Any, ...]]) -> None:
    refs = [r for *_, r in instances]
    assert all(r.refined for r in refs), "reference must be certified (KKT) on every instance"
    assert sum(r.tunnel_on for r in refs) >= 3 * N_PER_KIND
    assert sum(bool(np.any(r.active_wheel)) for r in refs) >= N_PER_KIND
    assert sum(bool(np.any(r.active_slip)) for r in refs) >= N_PER_KIND
    both = sum(bool(np.any(r.active_wheel) and np.any(r.active_slip)) for r in refs)
    assert both >= 3
    # tunnel rows active with a non-trivial slack, including a releasing ramp
    assert any(r.tunnel_on and np.max(np.abs(r.s)) > 1.0 for r in refs)
    assert any(kind == "ramp" and r.tunnel_on for *_, kind, r in instances)


AGREEMENT = [n for n in solvers.available()]


@pytest.mark.parametrize("name", AGREEMENT)
def test_backend_agrees_with_exact_reference(name: str, instances: list[tuple[Any, ...]]) -> None:
    """One backend, all instances in sequence (warm starts in play), within its stated tolerance."""
    q = quirk(name)
    backend = solvers.get_backend(name, **q.options)
    tol = backend.tolerance
    builder = QPBuilder(CFG)
    fails, errors = 0, []
    with silenced_c_stdout():
        for u_ref, u_prev, t, tunnel, kind, ref in instances:
            sol = backend.solve(builder.build(u_ref, u_prev, t, tunnel))
            if not sol.found:
                fails += 1
                assert np.all(np.isnan(sol.x)), "a 'not found' answer must not look like a point"
                continue
            du = float(np.max(np.abs(sol.x[:3] - ref.u)))
            ds = float(np.max(np.abs(sol.x[3:5] - ref.s)))
            errors.append(du)
            assert du <= tol, f"{name} ({kind}): |u - u*| = {du:.2e} > stated tolerance {tol:.0e}"
            if ref.tunnel_on:
                assert ds <= SLACK_PER_TWIST * tol, f"{name} ({kind}): |s - s*| = {ds:.2e} N"
    assert fails <= math.floor(q.max_fail * len(instances)), f"{name}: {fails} failures ({q.why or 'no quirk'})"
    assert errors, f"{name} never returned a point"


def test_exact_backends_are_exact(instances: list[tuple[Any, ...]]) -> None:
    """The real-time default matches the certified reference to rounding on every instance."""
    backend = solvers.get_backend("daqp")
    builder = QPBuilder(CFG)
    for u_ref, u_prev, t, tunnel, _, ref in instances:
        sol = backend.solve(builder.build(u_ref, u_prev, t, tunnel))
        assert sol.found
        assert np.max(np.abs(sol.x[:3] - ref.u)) <= 1e-9
    assert backend.exact and backend.tolerance <= 1e-6


# -- registry -------------------------------------------------------------------------------------


def test_registry_lists_every_installed_qpsolvers_backend() -> None:
    import qpsolvers

    for name in qpsolvers.available_solvers:
        assert f"qpsolvers:{name}" in solvers.BACKENDS
    b = solvers.get_backend("qpsolvers", solver="clarabel")
    assert b.name == "qpsolvers:clarabel"
    assert solvers.get_backend("qpsolvers").name.startswith("qpsolvers:")  # a preferred default


@pytest.mark.parametrize(("name", "package"), [("nonexistent", None), ("qpsolvers:gurobi", "gurobipy"),
                                                ("qpsolvers:no_such_solver", "qpsolvers[no_such_solver]")])
def test_missing_backend_is_a_clear_error(name: str, package: str | None) -> None:
    with pytest.raises(SolverNotAvailableError) as e:
        solvers.get_backend(name)
    msg = str(e.value)
    assert name.split(":")[-1] in msg
    if package:
        assert f"pip install {package}" in msg


def test_missing_qpsolvers_solver_by_option() -> None:
    with pytest.raises(SolverNotAvailableError, match="pip install gurobipy"):
        solvers.get_backend("qpsolvers", solver="gurobi")


def test_uninstalled_package_is_not_registered_and_names_what_to_install() -> None:
    """Run in a fresh interpreter where ``import osqp`` fails."""
    code = (
        "import sys; sys.modules['osqp'] = None\n"
        "import solvers\n"
        "assert 'osqp' not in solvers.available(), solvers.available()\n"
        "assert 'daqp' in solvers.available()\n"
        "try:\n"
        "    solvers.get_backend('osqp')\n"
        "except solvers.SolverNotAvailableError as e:\n"
        "    assert 'pip install osqp' in str(e), str(e); print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_controller_make_solver_wraps_the_error() -> None:
    from walker_qp import errors
    from walker_qp.controller import make_solver

    with pytest.raises(errors.SolverNotAvailableError, match="not available"):
        make_solver(CFG, "nonexistent")


# -- update path and ownership ---------------------------------------------------------------------


def _sequence(n: int, seed: int, kinds: tuple[str, ...] = INPUT_KINDS) -> list[Problem]:
    rng = np.random.default_rng(seed)
    builder = QPBuilder(CFG)
    return [builder.build(*random_inputs(rng, CFG, kinds[i % len(kinds)])[:4]).copy() for i in range(n)]


@pytest.mark.parametrize(("name", "tol"), [("daqp", 1e-9), ("osqp", 1e-6)])
def test_update_path_equals_fresh_setup(name: str, tol: float) -> None:
    """Updating a set-up workspace gives what a fresh setup gives, cycle after cycle."""
    kinds = INPUT_KINDS if name == "daqp" else ("free", "wheel")  # OSQP: where it converges
    seq = _sequence(40, 7, kinds)
    warm = solvers.get_backend(name)
    compared = 0
    with silenced_c_stdout():
        for p in seq:
            a = warm.solve(p)
            b = solvers.get_backend(name).solve(p)
            assert a.found == b.found or name == "osqp"
            if a.found and b.found:
                assert np.max(np.abs(a.x - b.x)) <= tol * max(1.0, float(np.max(np.abs(b.x))))
                compared += 1
    assert compared >= 30


@pytest.mark.parametrize("name", ["daqp", "osqp"])
def test_backend_keeps_no_reference_to_caller_arrays(name: str) -> None:
    """The caller may overwrite or drop its arrays after a solve (the builder does, every cycle)."""
    seq = _sequence(12, 11, ("free", "wheel"))
    backend = solvers.get_backend(name)
    for k, p in enumerate(seq):
        work = p.copy()
        got = backend.solve(work)
        for arr in (work.P, work.q, work.A, work.l, work.u):
            arr[...] = np.nan  # garbage where the data was
        del work
        ref = solvers.get_backend(name).solve(p)
        assert got.found and ref.found, k
        assert np.max(np.abs(got.x - ref.x)) <= 1e-6


def test_daqp_warm_start_is_kept_between_cycles() -> None:
    """Same active set as the last cycle: DAQP starts from it (one or two iterations, not all again)."""
    rng = np.random.default_rng(0)
    u_ref, u_prev, t, tunnel, _ = random_inputs(rng, CFG, "slip")
    builder, backend = QPBuilder(CFG), solvers.get_backend("daqp")
    first = backend.solve(builder.build(u_ref, u_prev, t, tunnel))
    again = backend.solve(builder.build(u_ref * (1 + 1e-6), u_prev, t, tunnel))
    cold = solvers.get_backend("daqp", warm_start=False)
    cold.solve(builder.build(u_ref, u_prev, t, tunnel))
    cold_again = cold.solve(builder.build(u_ref * (1 + 1e-6), u_prev, t, tunnel))
    assert first.found and again.found and cold_again.found
    assert again.iterations <= 2 and again.iterations < cold_again.iterations == first.iterations


# -- the safety filter's rejection of bad answers -------------------------------------------------


class FakeBackend(Backend):
    """Answers with the exact solution, then spoils it the way ``mode`` says."""

    name = "fake"

    def __init__(self, mode: str) -> None:
        super().__init__(mode=mode)
        self.mode = mode
        self.inner = solvers.get_backend("daqp")

    def solve(self, problem: Problem) -> Solution:
        sol = self.inner.solve(problem)
        if self.mode == "slow":  # no sleeping: a reported solve time past any deadline
            sol.solve_time = 1.0
        elif self.mode == "bad_point":
            sol.x = sol.x.copy()
            sol.x[:3] = 100.0  # far outside the wheel box
        elif self.mode == "fail":
            return Solution(False, np.full(problem.n, np.nan), "fake failure")
        elif self.mode == "nan":
            sol.x = np.full(problem.n, np.nan)
        elif self.mode == "raise":
            raise RuntimeError("fake crash")
        return sol


#: generous deadline so a loaded machine never turns another rejection into "deadline"
#: (the "slow" fake reports 1 s, far beyond it)
RELAXED = merge(CFG, {"qp": {"solve_deadline_us": 1e5}})

REASONS = {"slow": "deadline", "bad_point": "hard row violated", "fail": "solver failed",
           "nan": "non-finite solution", "raise": "solver exception"}


@pytest.mark.parametrize("mode", sorted(REASONS))
def test_safety_filter_rejects_and_falls_back(mode: str) -> None:
    rng = np.random.default_rng(5)
    sf = SafetyFilter(RELAXED, FakeBackend(mode))
    for kind in ("wheel", "slip", "tunnel"):
        u_ref, u_prev, t, tunnel, _ = random_inputs(rng, CFG, kind)
        res = sf.filter(u_ref, u_prev, t, tunnel)
        assert res.source == "fallback"
        assert res.reason.split(":")[0] == REASONS[mode]
        # the command that leaves the filter satisfies the hard rows exactly
        poly_a, poly_h = sf.builder.polygon()
        gu, h = hard_rows_at(res.command, t, poly_a, poly_h, CFG.limits.wheel_speed_max_mps)
        assert np.all(gu <= h)
        assert np.max(np.abs(t @ res.command)) <= CFG.limits.wheel_speed_max_mps


def test_good_answer_passes_the_filter() -> None:
    rng = np.random.default_rng(6)
    sf = SafetyFilter(RELAXED, FakeBackend("none"))
    u_ref, u_prev, t, tunnel, _ = random_inputs(rng, CFG, "slip")
    res = sf.filter(u_ref, u_prev, t, tunnel)
    assert res.source == "qp" and res.reason == ""


@pytest.mark.parametrize("mode", ["slow", "bad_point"])
def test_controller_counts_rejections_by_reason(mode: str) -> None:
    """Every rejected cycle is counted under one key per reason (not one per value)."""
    from sim.backend import InMemoryBackend
    from sim.scenario import shipped
    from walker_qp.controller import Controller

    sc = shipped("near_limit")
    cfg = merge(RELAXED, sc.controller)
    ctl = Controller(cfg, FakeBackend(mode))
    sim = InMemoryBackend(cfg, sc)
    meas = sim.reset()
    n = 60
    for _ in range(n):
        cmd = ctl.step(meas)
        assert np.max(np.abs(cmd.wheel_velocities_mps)) <= cfg.limits.wheel_speed_max_mps
        meas = sim.step(cmd)
    reasons = ctl.stats.fallback_reasons
    assert reasons == {REASONS[mode]: ctl.stats.fallbacks}
    assert ctl.stats.fallbacks == n - ctl.stats.stop_cycles


# -- the benchmark runs ---------------------------------------------------------------------------


def test_bench_json_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from solvers import bench

    assert bench.main(["--cycles", "40", "--backends", "daqp,cvxpy", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cycles"] == 40
    rows = {r["label"]: r for r in out["backends"]}
    assert rows["daqp"]["max_err"] <= 1e-9 and rows["daqp"]["cycles_off"] == 0
    assert out["reference"]["refined_cycles"] == 40
    for key in ("median_us", "p99_us", "max_us", "ratio", "max_err", "cycles_off"):
        assert key in rows["cvxpy"]
