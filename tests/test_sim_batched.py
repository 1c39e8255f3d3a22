"""The simulator's batched fast paths are the step-by-step simulation, bit for bit (issue #13).

``SimWorld.advance`` runs a control period's physics steps as the plant's steps first
(:meth:`sim.plant.WalkerPlant.advance`) and then the patient's (:meth:`sim.patient.Patient.run`);
the sensors draw a cycle's noise in one call and quantise in floats.  Here each is held to
the straightforward version -- one plant step, then one patient step, interleaved; numpy's
``normal`` and ``round`` -- on the same seed, compared by their bits (``float.hex``), so a
reordered operation or a lost signed zero fails.
"""

from __future__ import annotations

import math

import numpy as np

from sim.backend import MAX_SIM_STEP_S, SimWorld
from sim.plant import Sensors
from sim.scenario import shipped
from walker_qp.config import load_config

CFG = load_config()


def bits(x: object) -> object:
    """A value's exact bits (floats as hex, containers element-wise)."""
    if isinstance(x, dict):
        return {k: bits(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [bits(v) for v in list(x)]
    if isinstance(x, (float, np.floating)):
        return float(x).hex()
    return x


def interleaved_advance(world: SimWorld, wheel_cmd: list[float], duration_s: float) -> None:
    """The reference: one plant step, then the patient at the plant's new state, repeated."""
    n = max(1, math.ceil(duration_s / MAX_SIM_STEP_S - 1e-9))
    h = duration_s / n
    plant, patient = world.plant, world.patient
    if abs(h - plant.dt_s) > 1e-12:
        plant.retime(h)
    for _ in range(n):
        plant.step4(*wheel_cmd)
        world.t_s += h
        x, y, psi = plant.pose_floats
        vx, vy = plant.velocity_world_floats()
        patient.step_xy(world.t_s, h, x, y, vx, vy, psi, plant.yaw_rate)


def test_batched_world_is_the_interleaved_simulation_bit_for_bit() -> None:
    """A fall trial's commands (a walk, a push and a fall with the harness): truth and readings agree."""
    sc = shipped("fall_S1")
    fast, ref = SimWorld(CFG, sc), SimWorld(CFG, sc)
    rng = np.random.default_rng(4)
    onset = sc.fall.onset_s if sc.fall else 0.0
    n = round((onset + 1.5) / 0.005)
    fell_through = False
    for k in range(n):
        # a wandering command (casters turn every step), 5 ms periods and an odd 7 ms one
        base = 0.4 * math.sin(0.01 * k)
        cmd = (base + rng.normal(0, 0.05, 4)).tolist()
        dt = 0.007 if k % 97 == 0 else 0.005
        fast.advance(np.array(cmd), dt)
        interleaved_advance(ref, cmd, dt)
        assert bits(fast.truth()) == bits(ref.truth()), k
        m_fast, m_ref = fast.measure(), ref.measure()
        assert bits([m_fast.t_s, m_fast.wheel_positions_m, m_fast.wrench_base]) == bits(
            [m_ref.t_s, m_ref.wheel_positions_m, m_ref.wrench_base]
        ), k
        fell_through |= fast.patient.state.falling
    assert fell_through  # the fall branch of the patient's batch ran
    assert bits(fast.plant.command_residual_mps) == bits(ref.plant.command_residual_mps)
    assert fast.plant.command_residual_mps.any()  # the residual is not trivially zero


def reference_reading(
    rng: np.random.Generator, sensors: Sensors, pos: list[float], wrench: list[float]
) -> tuple[np.ndarray, np.ndarray]:
    """The sensors' formula in numpy: noise by ``normal``, encoder counts by ``np.round``."""
    noisy = np.array(pos) + rng.normal(0.0, sensors._enc_sigma, 4)
    enc = np.round(noisy / sensors._res) * sensors._res
    ft = np.array(wrench) + rng.normal(0.0, 1.0, 3) * sensors._ft_sigma
    return enc, ft


def test_sensor_reading_is_numpys_normal_and_round_bit_for_bit() -> None:
    """Including readings that round to a signed zero (a position within half a count of zero)."""
    a, b = np.random.default_rng(11), np.random.default_rng(11)
    fast, ref = Sensors(CFG.sensor, a), Sensors(CFG.sensor, b)
    res = CFG.sensor.encoder_resolution_m
    zeros = 0
    for k in range(3000):
        pos = [(-1) ** k * 0.2 * res, 1e-3 * k, -2e-3 * k, 0.0]
        wrench = [0.5 * k, -0.1, 0.0]
        enc, ft = fast.read(pos, wrench)
        enc_ref, ft_ref = reference_reading(b, ref, pos, wrench)
        assert bits(enc) == bits(enc_ref) and bits(ft) == bits(ft_ref), k
        zeros += int(np.sum((enc == 0.0) & np.signbit(enc)))
    assert zeros > 0  # a -0.0 count was produced and kept
    # a non-finite position reads as numpy reads it (no exception in the loop)
    enc, _ = fast.read([math.nan, math.inf, 0.0, 1.0], [0.0, 0.0, 0.0])
    enc_ref, _ = reference_reading(b, ref, [math.nan, math.inf, 0.0, 1.0], [0.0, 0.0, 0.0])
    assert bits(enc) == bits(enc_ref)
