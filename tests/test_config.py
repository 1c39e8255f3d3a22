"""Config: thesis defaults, TOML loading, and clear errors for unknown keys and bad values."""

from __future__ import annotations

from pathlib import Path

import pytest

from walker_qp.config import WalkerConfig, describe, load_config, merge
from walker_qp.errors import ConfigError, WalkerError


def test_thesis_defaults():
    c = load_config()
    assert (c.admittance.mass_kg, c.admittance.damping_ns_m) == (60.0, 60.0)  # section 5.4
    assert (c.plant.wn_rad_s, c.plant.zeta) == (10.64, 0.17)  # eq 5.6
    assert (c.estimator.process_noise_q, c.estimator.measurement_noise_r) == (0.1, 0.01)  # eqs 6.6-6.7
    assert c.interaction.stiffness_n_m == 150.0  # section 5.2
    assert c.sensor.encoder_accuracy_m == 0.01 and c.sensor.ft_force_accuracy_n == 1.0  # section 3.3
    assert c.limits.slip_force_max_n == 80.0  # section 7.2.1.1
    assert c.tunnel.stiffness_n_m > 80.0 / 0.15  # eq 7.9
    assert c.trigger.sgc_delta_m2_s2 == 0.01 and c.trigger.zone_y1_m == 0.05


def test_every_parameter_has_unit_and_source():
    rows = describe(WalkerConfig())
    assert len(rows) > 40
    for key, _value, unit, source in rows:
        assert unit and source, key


def test_load_toml(tmp_path: Path):
    p = tmp_path / "walker.toml"
    p.write_text("[admittance]\nmass_kg = 40.0\n[control]\nrate_hz = 500\n")
    c = load_config(p)
    assert c.admittance.mass_kg == 40.0 and c.control.rate_hz == 500.0
    assert c.admittance.damping_ns_m == 60.0  # untouched default


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[admittance]\nmas_kg = 40.0\n", "mas_kg"),
        ("[admitance]\nmass_kg = 40.0\n", "admitance"),
        ("[admittance]\nmass_kg = -1.0\n", "admittance.mass_kg"),
        ("[control]\nrate_hz = 5000\n", "control.rate_hz"),
        ("[control]\nrate_hz = 'fast'\n", "control.rate_hz"),
        ("[qp]\nsolver = 'gurobi'\n", "qp.solver"),
        ("[limits]\npolygon_sides = 2\n", "limits.polygon_sides"),
        ("[limits]\npolygon_sides = 16.5\n", "limits.polygon_sides"),
        ("[tunnel]\nmanual_reset = 1\n", "tunnel.manual_reset"),
        ("[admittance]\nmass_kg = nan\n", "admittance.mass_kg"),
        ("admittance = 3\n", "admittance"),
        ("not toml = = =\n", "not valid TOML"),
    ],
)
def test_bad_config_is_a_clear_error(tmp_path: Path, text: str, needle: str):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")) as e:
        load_config(p)
    assert isinstance(e.value, WalkerError)


def test_missing_file_is_a_config_error(tmp_path: Path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")


def test_merge_overrides_and_validates():
    c = merge(WalkerConfig(), {"qp": {"slack_weight_rho": 5.0}})
    assert c.qp.slack_weight_rho == 5.0
    with pytest.raises(ConfigError):
        merge(WalkerConfig(), {"qp": {"slack_weight_rho": -5.0}})
