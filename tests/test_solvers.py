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
from walker_qp.analysis.reference_qp import INPUT_KINDS, ReferenceQP, random_inputs
from walker_qp.config import WalkerConfig, merge
from walker_qp.safety_filter import QPBuilder, SafetyFilter

CFG = WalkerConfig()
N_PER_KIND = 10
#: |sigma| error allowed per unit of twist tolerance (sigma = R u_xy - v_tunnel, both in m/s)
SLACK_PER_TWIST = 2.0


@dataclass(frozen=True)
class Quirk:
    """What the agreement test must know about a backend (everything else is generic)."""

    options: dict[str, Any] = field(default_factory=dict)
    max_fail: float = 0.0  # fraction of instances allowed to come back "not found"
    why: str = ""


QUIRKS: dict[str, Quirk] = {
    "daqp": Quirk(),
    "qpsolvers": Quirk(options={"solver": "quadprog"}),
    "qpsolvers:proxqp": Quirk(options={"tight": True}, max_fail=0.15, why="PrimalInfeasible on some tunnel onsets "
                                                                         "(measured before the scaling)"),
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


def c_of(tunnel: Any) -> np.ndarray:
    """The tunnel law's gains ``c_i`` (the reference's slack is ``c_i sigma_i``)."""
    adm = CFG.admittance
    return adm.mass_kg / CFG.dt_s + adm.damping_ns_m + tunnel.damping_ns_m + tunnel.stiffness_n_m * CFG.dt_s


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
            ds = float(np.max(np.abs(sol.x[3:5] - ref.s / c_of(tunnel)))) if ref.tunnel_on else 0.0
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
        # 1e-8: the reference is solved in the unscaled variables (KKT condition ~1e8), DAQP in the scaled
        assert np.max(np.abs(sol.x[:3] - ref.u)) <= 1e-8
    assert backend.exact and backend.tolerance <= 1e-6


# -- registry -------------------------------------------------------------------------------------


def test_registry_lists_every_installed_qpsolvers_backend() -> None:
    import qpsolvers

    listed = solvers.available()  # registers qpsolvers' solvers (lazily: not at import solvers)
    for name in qpsolvers.available_solvers:
        assert f"qpsolvers:{name}" in listed and f"qpsolvers:{name}" in solvers.BACKENDS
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
    seq = _sequence(40, 7)
    warm = solvers.get_backend(name)
    compared = 0
    with silenced_c_stdout():
        for p in seq:
            a = warm.solve(p)
            b = solvers.get_backend(name).solve(p)
            assert a.found and b.found
            if a.found and b.found:
                assert np.max(np.abs(a.x - b.x)) <= tol * max(1.0, float(np.max(np.abs(b.x))))
                compared += 1
    assert compared == 40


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
        elif self.mode == "short":  # a point without the slack entries
            sol.x = sol.x[:3].copy()
        return sol


#: generous deadline so a loaded machine never turns another rejection into "deadline"
#: (the "slow" fake reports 1 s, far beyond it)
RELAXED = merge(CFG, {"qp": {"solve_deadline_us": 1e5, "secondary": "none"}})

REASONS = {"slow": "deadline", "bad_point": "hard row violated", "fail": "solver failed",
           "nan": "non-finite solution", "raise": "solver exception", "short": "solution of wrong size"}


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
        g, h = sf.last_problem.hard_halfspaces(3)
        assert np.all(g @ res.command <= h)
        assert np.max(np.abs(t @ res.command)) <= CFG.limits.wheel_speed_max_mps


def test_good_answer_passes_the_filter() -> None:
    rng = np.random.default_rng(6)
    sf = SafetyFilter(RELAXED, FakeBackend("none"))
    u_ref, u_prev, t, tunnel, _ = random_inputs(rng, CFG, "slip")
    res = sf.filter(u_ref, u_prev, t, tunnel)
    assert res.source == "qp" and res.reason == ""


@pytest.mark.parametrize("secondary", ["osqp", "quadprog"])
@pytest.mark.parametrize("mode", sorted(set(REASONS) - {"slow"}))
def test_secondary_solver_takes_over_when_the_primary_is_rejected(mode: str, secondary: str) -> None:
    """The primary made to fail every way but by time: the certified second solver's command is sent,
    counted by reason.  (A primary past the deadline leaves no budget: see the next test.)"""
    cfg = merge(RELAXED, {"qp": {"secondary": secondary}})
    sf = SafetyFilter(cfg, FakeBackend(mode))
    exact = solvers.get_backend("daqp")
    rng = np.random.default_rng(8)
    kinds = ("wheel", "slip", "tunnel", "zone")
    for kind in kinds:
        u_ref, u_prev, t, tunnel, _ = random_inputs(rng, CFG, kind)
        res = sf.filter(u_ref, u_prev, t, tunnel)
        assert res.source == "secondary", (res.reason, res.secondary_reason)
        assert res.reason.split(":")[0] == REASONS[mode] and res.secondary_reason == ""
        # the secondary's optimum (not the fallback's rate-limited step), then the exact guard
        x = exact.solve(sf.last_problem).x
        np.testing.assert_allclose(res.command, x[:3], atol=1e-6)
        g, h = sf.last_problem.hard_halfspaces(3)
        assert np.all(g @ res.command <= h)
    assert sf.stats.primary_rejected == {REASONS[mode]: len(kinds)}
    assert sf.stats.secondary_used == len(kinds) and sf.stats.fallbacks == 0


def test_fallback_when_the_secondary_is_rejected_too() -> None:
    sf = SafetyFilter(RELAXED, FakeBackend("fail"), secondary=FakeBackend("bad_point"))
    u_ref, u_prev, t, tunnel, _ = random_inputs(np.random.default_rng(9), CFG, "slip")
    res = sf.filter(u_ref, u_prev, t, tunnel)
    assert res.source == "fallback" and res.reason.startswith("solver failed")
    assert res.secondary_reason.startswith("hard row violated")
    assert sf.stats.secondary_rejected == {"hard row violated": 1} and sf.stats.fallbacks == 1
    # no budget left after a primary past the deadline: straight to the fallback, said so
    tight = merge(CFG, {"qp": {"solve_deadline_us": 1.0}})
    sf = SafetyFilter(tight, FakeBackend("slow"), secondary=solvers.get_backend("osqp"))
    res = sf.filter(u_ref, u_prev, t, tunnel)
    assert res.source == "fallback" and res.secondary_reason.startswith("deadline")


def test_secondary_must_differ_from_the_primary() -> None:
    from walker_qp.errors import ConfigError

    with pytest.raises(ConfigError, match=r"qp.secondary = 'daqp' is qp.solver"):
        SafetyFilter(merge(CFG, {"qp": {"secondary": "daqp"}}), solvers.get_backend("daqp"))
    assert SafetyFilter(merge(CFG, {"qp": {"secondary": "none"}}), solvers.get_backend("daqp")).secondary is None
    assert SafetyFilter(CFG, solvers.get_backend("daqp")).secondary.name == "osqp"  # the default, 'auto'
    assert SafetyFilter(merge(CFG, {"qp": {"solver": "osqp"}}), solvers.get_backend("osqp")).secondary.name == "daqp"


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
    assert out["cycles"] == 40 and out["fall_trials"]["cycles"] == 40
    rows = {r["label"]: r for r in out["backends"]}
    assert rows["daqp"]["max_err"] <= 1e-8 and rows["daqp"]["cycles_off"] == 0
    assert out["reference"]["refined_cycles"] == 40
    kc = out["kkt_condition"]
    assert kc["scaled"]["median"] >= 1.0 and kc["before_scaling"]["median"] >= 1.0
    for key in ("median_us", "p99_us", "max_us", "ratio", "max_err", "cycles_off"):
        assert key in rows["cvxpy"]


# -- rooms: what each import pulls in --------------------------------------------------------------


@pytest.mark.parametrize(("code", "banned"), [
    ("import solvers", ("cvxpy", "walker_qp", "sim")),
    ("import solvers.bench", ("cvxpy", "walker_qp", "sim")),
    ("import walker_qp.controller, walker_qp.safety_filter, walker_qp.run", ("cvxpy", "sim", "hw")),
    ("import sys; sys.argv = ['walker_qp.run', '--help']\nimport runpy\ntry:\n"
     "    runpy.run_module('walker_qp.run', run_name='__main__')\nexcept SystemExit:\n    pass", ("cvxpy",)),
    # the run's start-up path (issue #13): config, the ch. 5 check, the controller with its solvers
    ("from walker_qp.config import load_config\nfrom walker_qp.controller import Controller\n"
     "from walker_qp.run import check_stability\ncfg = load_config()\ncheck_stability(cfg)\nController(cfg)",
     ("cvxpy", "qpsolvers", "filterpy", "control", "matplotlib", "scipy.stats")),
])
def test_imports_stay_in_their_room(code: str, banned: tuple[str, ...]) -> None:
    """solvers needs numpy and solver libraries only; nothing real-time imports cvxpy (lazy registration)."""
    check = (f"{code}\nimport sys\nbad = [m for m in {banned!r} if m in sys.modules]\n"
             "print('LOADED', bad)")
    out = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "LOADED []" in out.stdout, out.stdout[-500:]


def test_cvxpy_is_registered_lazily_and_loads_on_request() -> None:
    code = ("import sys, solvers\nassert 'cvxpy' in solvers.available() and 'cvxpy' not in sys.modules\n"
            "b = solvers.get_backend('cvxpy')\nassert 'cvxpy' in sys.modules and b.name == 'cvxpy'\nprint('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_bench_default_is_the_controllers_default() -> None:
    from solvers import bench

    assert bench.REALTIME_DEFAULT == CFG.qp.solver
    assert bench.DEADLINE_US == CFG.qp.solve_deadline_us and bench.HARD_ROW_TOL == CFG.limits.hard_row_tolerance


# -- every named solver on the recorded cycles -------------------------------------------------------


@pytest.fixture(scope="module")
def recorded() -> Any:
    from solvers import bench

    return bench.load()


@pytest.mark.parametrize(("name", "options", "stride"), [
    ("osqp", {}, 1),
    ("cvxpy", {}, 12),
    ("qpsolvers:quadprog", {}, 1),
    ("qpsolvers:clarabel", {"tight": True}, 3),
    ("qpsolvers:highs", {}, 2),
])
@pytest.mark.parametrize("part", ["near_limit", "falls"])
def test_named_solvers_agree_on_recorded_cycles(recorded: Any, name: str, options: dict[str, Any], stride: int,
                                                part: str) -> None:
    """OSQP (warm-started, default settings), cvxpy (CLARABEL), quadprog, CLARABEL and HiGHS (with
    its set-once settings) within 1e-6 of the certified optimum on >= 99.9 % of the recorded
    near-limit and fall-trial cycles, in order."""
    from solvers import bench

    if name not in solvers.available():
        pytest.skip(f"{name} not installed")
    cs = bench.select(recorded, part)
    cs = cs.subset(np.arange(len(cs.problems)) % stride == 0)
    row = bench.replay(cs, bench.Spec(name, name, options), deadline_us=1e9)
    assert row["agree_fraction"] >= bench.TARGET_AGREE, row
    assert row["failed"] == 0 and row["rejected_by_reason"]["hard row"] == 0, row


def test_highs_solves_equality_rows_with_tiny_right_hand_sides(recorded: Any) -> None:
    """HiGHS rounds its phase-1 starting point to zero below 1e-4 (hard-coded); with the set-once
    settings (qpsolvers_backend.SETTINGS) a tunnel row whose right-hand side is anywhere from 3e-5 down
    to 3e-20 m/s - a walker coming to rest - is still solved, and to DAQP's answer."""
    from solvers import bench

    if "qpsolvers:highs" not in solvers.available():
        pytest.skip("highspy not installed")
    cs = bench.select(recorded, "falls")
    k = int(np.flatnonzero(cs.tunnel_on)[0])
    base = cs.problems[k]
    eq = np.flatnonzero(base.equalities())
    assert eq.size == 2  # the two tunnel rows
    highs, daqp = solvers.get_backend("qpsolvers:highs"), solvers.get_backend("daqp", primal_tol=1e-12)
    worst = 0.0
    with silenced_c_stdout():
        for e in range(16):
            p = base.copy()
            p.l[eq[0]] = p.u[eq[0]] = 2.7e-5 * 10.0**-e
            p.l[eq[1]] = p.u[eq[1]] = -2.5e-2 * 10.0 ** -(e // 2)
            ref, sol = daqp.solve(p), highs.solve(p)
            assert ref.found and sol.found, (e, sol.status)
            worst = max(worst, float(np.max(np.abs(sol.x[:3] - ref.x[:3]))))
    assert worst <= 1e-9, worst
