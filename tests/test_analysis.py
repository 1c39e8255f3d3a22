"""The thesis's chapter 5 numbers, reproduced by walker_qp.analysis.

Thesis values (section 5.1-5.4): M_p = 0.57, T_hat = 0.3 s -> zeta = 0.17, wn = 10.64 rad/s,
eq 5.6 = 113.20 / (s^2 + 3.62 s + 113.20); K = 150 N/m; eq 5.23 -> b > 43 N*s/m;
J = 60 kg, b = 60 N*s/m -> GM 18.1 dB, PM 32 deg.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from walker_qp.analysis import sysid
from walker_qp.analysis.__main__ import main
from walker_qp.analysis.stability import (
    LoopParams,
    b_min_any_j,
    b_min_given_j,
    characteristic_poly,
    check_admittance,
    closed_loop,
    hurwitz_cubic,
    in_intervals,
    is_routh_stable,
    margins,
    margins_poly,
    open_loop,
    routh_conditions,
    stable_b_intervals,
    worst_case_j,
)
from walker_qp.config import WalkerConfig, merge
from walker_qp.errors import ConfigError

K, ZETA, WN = 150.0, 0.17, 10.64  # section 5.2 and eq 5.6
THESIS = LoopParams(K, ZETA, WN, 60.0, 60.0)  # section 5.4


def max_real_pole(p: LoopParams) -> float:
    """Largest real part of the roots of eq 5.9, straight from numpy."""
    return float(np.max(np.roots(characteristic_poly(p)).real))


# --------------------------------------------------------------------------- section 5.1: sysid


def test_eq_5_5_overshoot_gives_zeta_0176_which_the_thesis_truncates_to_017() -> None:
    zeta = sysid.zeta_from_overshoot(0.57)
    assert zeta == pytest.approx(0.17613, abs=1e-5)
    assert math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)) == pytest.approx(0.57, rel=1e-12)
    # The thesis's 0.17 is a truncation: rounding would give 0.18.
    assert math.floor(zeta * 100) / 100 == 0.17
    assert round(zeta, 2) == 0.18


def test_eq_5_4_half_period_gives_wn_1064_from_the_unrounded_zeta() -> None:
    model = sysid.from_overshoot(0.57, 0.3)
    assert model.wn_rad_s == pytest.approx(10.6383, abs=1e-4)
    assert round(model.wn_rad_s, 2) == WN
    # With the rounded zeta = 0.17, eq 5.4 gives 10.63: the thesis used the unrounded one.
    assert round(sysid.wn_from_half_period(0.3, ZETA), 2) == 10.63


def test_eq_5_6_coefficients() -> None:
    m = sysid.SecondOrder(ZETA, WN)
    assert m.num[0] == pytest.approx(113.20, abs=0.01)  # 10.64^2 = 113.2096, printed 113.20
    assert m.den[0] == 1.0
    assert m.den[1] == pytest.approx(3.62, abs=0.005)
    assert m.den[2] == pytest.approx(113.20, abs=0.01)
    assert float(control.dcgain(m.tf())) == pytest.approx(1.0)


def test_fit_recovers_the_plant_exactly_from_a_clean_step() -> None:
    fit = sysid.fit_step(sysid.synthetic_step(sysid.SecondOrder(ZETA, WN)))
    assert fit.model.zeta == pytest.approx(ZETA, abs=1e-6)
    assert fit.model.wn_rad_s == pytest.approx(WN, abs=1e-5)
    assert fit.residual_rms_mps < 1e-8


def test_fit_recovers_zeta_wn_from_a_noisy_step_within_tolerance() -> None:
    # Fig 5.1-like step (0 -> 0.2 m/s at t = 2 s, 200 Hz, 5 s) with 0.01 m/s white noise.
    # Over 200 seeds the estimates scatter with sd 0.0022 (zeta) and 0.024 rad/s (wn);
    # the tolerances are about 4.5 and 4 sd.
    rec = sysid.synthetic_step(sysid.SecondOrder(ZETA, WN), noise_mps=0.01, seed=0)
    fit = sysid.fit_step(rec)
    assert abs(fit.model.zeta - ZETA) < 0.01
    assert abs(fit.model.wn_rad_s - WN) < 0.1
    assert fit.residual_rms_mps == pytest.approx(0.01, rel=0.1)  # the residual is the noise
    assert 0.98 < fit.r_squared < 1.0
    assert fit.zeta_ci95[0] < fit.model.zeta < fit.zeta_ci95[1]
    # The graphical start (eqs 5.4-5.5 on noisy data) is worse than the fit.
    assert abs(fit.initial.zeta - ZETA) > abs(fit.model.zeta - ZETA)


def test_fit_confidence_intervals_cover_the_truth_at_about_95_percent() -> None:
    truth = sysid.SecondOrder(ZETA, WN)
    n, cover_z, cover_w = 40, 0, 0
    for seed in range(n):
        fit = sysid.fit_step(sysid.synthetic_step(truth, noise_mps=0.01, seed=100 + seed))
        cover_z += fit.zeta_ci95[0] < ZETA < fit.zeta_ci95[1]
        cover_w += fit.wn_ci95[0] < WN < fit.wn_ci95[1]
    # Nominal 95 %; 80 % is more than 4 binomial sd below it.
    assert cover_z / n >= 0.8
    assert cover_w / n >= 0.8


def test_fit_of_an_overdamped_plant() -> None:
    truth = sysid.SecondOrder(1.4, 6.0)
    fit = sysid.fit_step(sysid.synthetic_step(truth, noise_mps=0.002, seed=3))
    assert fit.model.zeta == pytest.approx(1.4, rel=0.1)
    assert fit.model.wn_rad_s == pytest.approx(6.0, rel=0.1)


def _write_csv(path: Path, header: str, rec: sysid.StepRecord, t: np.ndarray | None = None) -> Path:
    t = rec.t_s if t is None else t
    rows = [header] + [f"{a:.6f},{b:.6f},{c:.6f}" for a, b, c in zip(t, rec.v_ref_mps, rec.v_meas_mps, strict=True)]
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return path


def test_csv_with_aliases_and_with_an_explicit_header_map(tmp_path: Path) -> None:
    rec = sysid.synthetic_step(sysid.SecondOrder(ZETA, WN))
    a = sysid.load_step_csv(_write_csv(tmp_path / "a.csv", "Time,V_Ref,V_Meas", rec))
    np.testing.assert_allclose(a.v_meas_mps, rec.v_meas_mps, atol=1e-6)
    mapping = {"t_s": "stamp", "v_ref_mps": "cmd", "v_meas_mps": "vel"}
    b = sysid.load_cycle_log(_write_csv(tmp_path / "b.csv", "stamp,cmd,vel", rec), mapping)
    np.testing.assert_allclose(b.v_ref_mps, rec.v_ref_mps, atol=1e-6)
    with pytest.raises(sysid.StepDataError, match="v_meas_mps"):
        sysid.load_step_csv(_write_csv(tmp_path / "c.csv", "t_s,v_ref_mps,speed", rec))


def test_jittered_timestamps_are_resampled_and_still_fit(tmp_path: Path) -> None:
    rec = sysid.synthetic_step(sysid.SecondOrder(ZETA, WN))
    rng = np.random.default_rng(1)
    t = rec.t_s + rng.uniform(-2e-4, 2e-4, len(rec.t_s))  # +-0.2 ms on a 5 ms period
    loaded = sysid.load_step_csv(_write_csv(tmp_path / "j.csv", "t_s,v_ref_mps,v_meas_mps", rec, t))
    assert loaded.resampled
    fit = sysid.fit_step(loaded)
    assert fit.model.zeta == pytest.approx(ZETA, abs=0.005)
    assert fit.model.wn_rad_s == pytest.approx(WN, abs=0.05)


def test_truncated_mcap_cycle_log_is_a_clear_error(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    log.write_bytes(sysid.MCAP_MAGIC + b"0\r\n\n")
    with pytest.raises(sysid.StepDataError, match="MCAP"):
        sysid.load_cycle_log(log)


# --------------------------------------------------------------------------- section 5.4: Routh-Hurwitz


def test_closed_loop_is_eq_5_8_and_equals_feedback_of_eq_5_7() -> None:
    h = closed_loop(THESIS)
    np.testing.assert_allclose(h.den[0][0], characteristic_poly(THESIS))
    fb = control.feedback(open_loop(THESIS), 1)
    np.testing.assert_allclose(np.sort_complex(control.poles(h)), np.sort_complex(control.poles(fb)), rtol=1e-9)
    assert float(control.dcgain(h)) == pytest.approx(1.0)  # the walker ends where the patient is


@given(
    st.floats(0.01, 500.0),
    st.floats(0.01, 500.0),
)
@settings(max_examples=50, deadline=None, derandomize=True)
def test_routh_table_entries_match_eqs_5_13_and_5_14(J: float, b: float) -> None:
    p = LoopParams(K, ZETA, WN, J, b)
    r = routh_conditions(p)
    a = 2 * ZETA * WN
    # eq 5.13: Delta_1 times (2 J zeta wn + b) is a sum of positive terms.
    eq_5_13 = 2 * ZETA * J**2 * WN**3 + 4 * ZETA**2 * WN**2 * b * J + 2 * ZETA * WN * b**2
    assert r["delta1"] * r["a3"] == pytest.approx(eq_5_13, rel=1e-9)
    # The cubic in b is the numerator of eq 5.11 over wn^2.
    f = np.polyval(hurwitz_cubic(K, ZETA, WN, J), b)
    assert r["delta2"] == pytest.approx(f * WN**2 / (a * (WN**2 * J**2 + a * J * b + b**2)), rel=1e-7, abs=1e-9)


def test_eq_5_23_gives_b_greater_than_43() -> None:
    bound = b_min_any_j(K, ZETA, WN)
    assert bound == pytest.approx(42.698, abs=1e-3)
    assert round(bound) == 43
    assert K / (2 * ZETA * WN) == pytest.approx(41.464, abs=1e-3)  # the other (smaller) term of eq 5.23
    # With the unrounded zeta = 0.176 the same formula gives 41.3: the printed 43 uses zeta = 0.17.
    assert b_min_any_j(K, sysid.zeta_from_overshoot(0.57), WN) == pytest.approx(41.31, abs=0.01)


def test_eq_5_23_is_the_supremum_over_j_of_the_exact_bound() -> None:
    bound = b_min_any_j(K, ZETA, WN)
    js = np.logspace(-3, 3, 3001)
    exact = np.array([b_min_given_j(K, ZETA, WN, j) for j in js])
    assert np.all(exact <= bound * (1 + 1e-9))
    assert exact.max() == pytest.approx(bound, rel=1e-6)
    # Attained at a finite J (about 0.72 kg), not in the limit J -> 0 (where it tends to K / alpha).
    assert js[np.argmax(exact)] == pytest.approx(worst_case_j(K, ZETA, WN), rel=0.01)
    assert worst_case_j(K, ZETA, WN) == pytest.approx(0.724, abs=0.001)
    assert exact[0] == pytest.approx(K / (2 * ZETA * WN), rel=1e-3)


def test_exact_bound_at_the_thesis_j_is_far_below_eq_5_23() -> None:
    b_exact = b_min_given_j(K, ZETA, WN, 60.0)
    assert b_exact == pytest.approx(5.0031, abs=1e-4)
    assert stable_b_intervals(K, ZETA, WN, 60.0) == [(pytest.approx(b_exact), math.inf)]
    # On the boundary a pole pair sits on the imaginary axis.
    poles = np.roots(characteristic_poly(LoopParams(K, ZETA, WN, 60.0, b_exact)))
    assert np.max(poles.real) == pytest.approx(0.0, abs=1e-9)
    assert max_real_pole(LoopParams(K, ZETA, WN, 60.0, b_exact * 0.999)) > 0
    assert max_real_pole(LoopParams(K, ZETA, WN, 60.0, b_exact * 1.001)) < 0


@pytest.mark.parametrize(
    ("k", "zeta", "wn"),
    [(K, ZETA, WN), (22.87, 0.01, 4.885), (753.1, 0.011, 44.96), (5.0, 0.9, 2.0)],
)
def test_exact_region_agrees_with_the_characteristic_roots_on_a_grid(k: float, zeta: float, wn: float) -> None:
    checked = 0
    for j in np.logspace(-2, 3, 30):
        intervals = stable_b_intervals(k, zeta, wn, j)
        for b in np.logspace(-2, 3.3, 60):
            p = LoopParams(k, zeta, wn, j, b)
            re = max_real_pole(p)
            if abs(re) < 1e-7:
                continue  # on the boundary to rounding
            assert in_intervals(b, intervals) == (re < 0), (j, b, intervals, re)
            assert is_routh_stable(p) == (re < 0), (j, b)
            checked += 1
    assert checked > 1700


def test_lightly_damped_plant_has_a_stable_set_with_a_gap() -> None:
    k, zeta, wn, j = 22.87, 0.01, 4.885, 18.03
    (lo1, hi1), (lo2, hi2) = stable_b_intervals(k, zeta, wn, j)
    assert lo1 < hi1 < lo2 and math.isinf(hi2)
    for b, stable in [((lo1 + hi1) / 2, True), ((hi1 + lo2) / 2, False), (lo2 * 1.01, True), (lo1 * 0.99, False)]:
        assert (max_real_pole(LoopParams(k, zeta, wn, j, b)) < 0) == stable, b


@given(st.floats(1.0, 1e4), st.floats(0.02, 0.95), st.floats(0.5, 200.0), st.floats(1e-2, 1e3))
@settings(max_examples=60, deadline=None, derandomize=True)
def test_every_boundary_of_the_exact_region_is_a_pole_crossing(k: float, zeta: float, wn: float, j: float) -> None:
    for lo, hi in stable_b_intervals(k, zeta, wn, j):
        for edge in (lo, hi):
            if math.isinf(edge):
                continue
            poles = np.roots(characteristic_poly(LoopParams(k, zeta, wn, j, edge)))
            scale = float(np.max(np.abs(poles)))
            assert abs(float(np.max(poles.real))) <= 1e-6 * scale


# --------------------------------------------------------------------------- margins (fig 5.4)


def test_margins_at_j60_b60_match_the_published_181_db_and_32_deg() -> None:
    m = margins(THESIS)
    # Measured: GM 18.058 dB, PM 31.957 deg; the thesis prints 18.1 dB and 32 deg (rounded).
    assert m.gain_margin_db == pytest.approx(18.1, abs=0.05)
    assert m.phase_margin_deg == pytest.approx(32.0, abs=0.05)
    g = open_loop(THESIS)
    # Crossovers: |G| = 1 at the gain crossover, arg G = -180 deg at the phase crossover.
    assert m.gain_crossover_rad_s == pytest.approx(1.4467, abs=1e-4)
    assert m.phase_crossover_rad_s == pytest.approx(4.9515, abs=1e-4)
    assert abs(complex(g(1j * m.gain_crossover_rad_s))) == pytest.approx(1.0, rel=1e-6)
    gpc = complex(g(1j * m.phase_crossover_rad_s))
    assert gpc.imag == pytest.approx(0.0, abs=1e-9) and gpc.real < 0
    assert -20 * math.log10(abs(gpc)) == pytest.approx(m.gain_margin_db, rel=1e-9)


def test_the_published_margins_fit_the_rounded_zeta_better_than_the_unrounded_one() -> None:
    rounded = margins(THESIS)
    raw = margins(LoopParams(K, sysid.zeta_from_overshoot(0.57), WN, 60.0, 60.0))  # GM 17.89 dB
    assert abs(rounded.gain_margin_db - 18.1) < abs(raw.gain_margin_db - 18.1)
    assert abs(raw.gain_margin_db - 18.1) > 0.15


@settings(max_examples=300, deadline=None)
@given(
    st.floats(10.0, 1e4),
    st.floats(0.02, 2.0),
    st.floats(1.0, 50.0),
    st.floats(0.1, 500.0),
    st.floats(0.5, 2000.0),
)
def test_numpy_margins_of_the_start_up_check_equal_python_controls(
    k: float, zeta: float, wn: float, j: float, b: float
) -> None:
    # the start-up check reads margins_poly (no python-control import); it must be the same numbers
    p = LoopParams(k, zeta, wn, j, b)
    ref, got = margins(p), margins_poly(p)
    for f in ("gain_margin_db", "phase_margin_deg", "gain_crossover_rad_s", "phase_crossover_rad_s"):
        a, c = getattr(ref, f), getattr(got, f)
        assert (math.isnan(a) and math.isnan(c)) or c == pytest.approx(a, rel=1e-12, abs=1e-12), f


def test_the_run_time_check_does_not_import_python_control() -> None:
    code = (
        "import sys; from walker_qp.analysis.stability import check_admittance; "
        "from walker_qp.config import WalkerConfig; check_admittance(WalkerConfig()); "
        "print('control' in sys.modules, 'matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=os.environ)
    assert out.stdout.split() == ["False", "False"]


# --------------------------------------------------------------------------- run-time config check


def _cfg(**admittance: float) -> WalkerConfig:
    return merge(WalkerConfig(), {"admittance": admittance})


def test_check_admittance_accepts_the_thesis_values_without_warnings() -> None:
    assert check_admittance(WalkerConfig()) == []


def test_check_admittance_refuses_an_unstable_damping_and_names_the_bound() -> None:
    with pytest.raises(ConfigError, match=r"b > 5\.003.*b > 42\.7"):
        check_admittance(_cfg(mass_kg=60.0, damping_ns_m=4.0))
    # b = 30 is below eq 5.23's 43 but inside the exact region at J = 60: accepted.
    assert is_routh_stable(LoopParams(K, ZETA, WN, 60.0, 30.0))
    check_admittance(_cfg(mass_kg=60.0, damping_ns_m=30.0))
    with pytest.raises(ConfigError, match=r"admittance\.damping_ns_m = 30"):
        check_admittance(_cfg(mass_kg=1.0, damping_ns_m=30.0))


def test_check_admittance_warns_below_the_margin_minima() -> None:
    warnings = check_admittance(_cfg(min_gain_margin_db=20.0, min_phase_margin_deg=40.0))
    assert len(warnings) == 2
    assert "gain margin 18.06 dB" in warnings[0] and "20 dB" in warnings[0]
    assert "phase margin 31.96 deg" in warnings[1] and "40 deg" in warnings[1]


# --------------------------------------------------------------------------- command line


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_cli_sysid_overshoot_json(capsys: pytest.CaptureFixture[str]) -> None:
    d = _json(capsys, ["sysid", "--overshoot", "0.57", "--half-period", "0.3"])
    assert d["zeta"] == pytest.approx(0.17613, abs=1e-5)
    assert d["wn_rad_s"] == pytest.approx(10.6383, abs=1e-4)
    assert d["num"] == [pytest.approx(d["wn_rad_s"] ** 2)]
    assert d["den"] == [1.0, pytest.approx(2 * d["zeta"] * d["wn_rad_s"]), pytest.approx(d["wn_rad_s"] ** 2)]


def test_cli_sysid_csv_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = sysid.synthetic_step(sysid.SecondOrder(0.3, 8.0), noise_mps=0.005, seed=7)
    path = _write_csv(tmp_path / "step.csv", "time,cmd,vel", rec)
    d = _json(capsys, ["sysid", "--csv", str(path), "--columns", "t_s=time,v_ref_mps=cmd,v_meas_mps=vel"])
    assert d["zeta"] == pytest.approx(0.3, abs=0.01)
    assert d["wn_rad_s"] == pytest.approx(8.0, abs=0.1)
    assert d["zeta_ci95"][0] < d["zeta"] < d["zeta_ci95"][1]
    assert d["residual_rms_mps"] == pytest.approx(0.005, rel=0.15)


def test_cli_stability_json_defaults_are_the_thesis_numbers(capsys: pytest.CaptureFixture[str]) -> None:
    d = _json(capsys, ["stability", "--j-range", "1:100:3"])
    assert d["b_min_any_J"] == pytest.approx(42.698, abs=1e-3)
    assert d["b_min_given_J"] == pytest.approx(5.0031, abs=1e-4)
    assert d["stable"] is True
    assert d["gain_margin_db"] == pytest.approx(18.058, abs=1e-3)
    assert d["phase_margin_deg"] == pytest.approx(31.957, abs=1e-3)
    assert d["gain_crossover_rad_s"] == pytest.approx(1.4467, abs=1e-4)
    assert d["phase_crossover_rad_s"] == pytest.approx(4.9515, abs=1e-4)
    assert len(d["poles"]) == 4 and all(re < 0 for re, _ in d["poles"])
    assert [r["J_kg"] for r in d["region"]] == pytest.approx([1.0, 10.0, 100.0])
    assert d["b_stable_given_J"] == [[pytest.approx(5.0031, abs=1e-4), None]]  # inf -> null


def test_cli_stability_overrides_unstable_verdict_and_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = _json(capsys, ["stability", "--J", "60", "--b", "4"])
    assert d["stable"] is False and d["verdict"].startswith("UNSTABLE")
    assert any(re > 0 for re, _ in d["poles"])
    cfg = tmp_path / "walker.toml"
    cfg.write_text("[interaction]\nstiffness_n_m = 300.0\n", encoding="utf-8")
    d = _json(capsys, ["stability", "--config", str(cfg)])
    assert d["K_n_m"] == 300.0
    assert d["b_min_any_J"] == pytest.approx(2 * 42.698, abs=2e-3)  # eq 5.23 is linear in K


def test_cli_errors_exit_non_zero(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["stability", "--config", str(tmp_path / "missing.toml")]) == 2
    assert main(["stability", "--zeta", "-1"]) == 2
    assert main(["sysid", "--overshoot", "0.57"]) == 2
    assert main(["sysid", "--csv", str(tmp_path / "missing.csv")]) == 2
    err = capsys.readouterr().err
    assert "config file not found" in err and "plant.zeta" in err and "half-period" in err


def test_cli_plot_writes_the_two_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _json(capsys, ["stability", "--plot", str(tmp_path)])
    names = sorted(Path(f).name for f in d["figures"])
    assert names == ["analysis_bode.png", "analysis_stability_region.png"]
    for name in names:
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and 5_000 < len(data) < 200_000


def test_python_dash_m_entry_point() -> None:
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
    cmd = [sys.executable, "-m", "walker_qp.analysis", "stability"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=root, env=env).stdout
    assert "b > 42.7" in out and "b > 5.003" in out and "18.058 dB" in out and "Verdict: stable" in out


def test_fit_from_an_mcap_cycle_log_recovers_the_plant(tmp_path):
    """The cycle log run writes is an identification record: eq 5.3 fitted to u_cmd -> velocity."""
    from walker_qp import run as run_mod

    log = tmp_path / "walk.mcap"
    assert run_mod.main(["--backend", "memory", "--scenario", "sim/scenarios/fall_S1.toml", "--log", str(log),
                         "--no-progress", "--json"]) == 0
    fit = sysid.fit_step(sysid.load_cycle_log(log))
    assert fit.model.zeta == pytest.approx(0.17, abs=0.01)
    assert fit.model.wn_rad_s == pytest.approx(10.64, abs=0.3)
