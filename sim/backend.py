"""The simulated world (walker + patient + sensors) and the in-memory backend.

:class:`SimWorld` is the one simulation; the in-memory backend here and the
simulated CAN node (:mod:`sim.can_node`) both drive it, so the two give the same
trajectory up to the bus delay.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.patient import Patient
from sim.plant import Sensors, WalkerPlant
from sim.scenario import Scenario
from walker_qp.config import WalkerConfig
from walker_qp.kinematics import Kinematics
from walker_qp.types import Command, Measurement, WalkerBackend

Array = NDArray[np.float64]

#: Physics step of the simulation [s]; control periods are split into substeps of at most this.
MAX_SIM_STEP_S = 1e-3


class SimWorld:
    """Walker plant, patient and sensors, deterministic given the scenario's seed.

    Parameters
    ----------
    cfg
        Walker configuration (geometry, plant, sensors).
    scenario
        Subject, path, fall and seed.
    seed
        Overrides ``scenario.seed`` (sweep repetitions).
    """

    def __init__(self, cfg: WalkerConfig, scenario: Scenario, seed: int | None = None) -> None:
        self.cfg, self.scenario = cfg, scenario
        self.seed = scenario.seed if seed is None else seed
        self.kin = Kinematics(cfg.geometry)
        self.plant = WalkerPlant(self.kin, cfg.plant, MAX_SIM_STEP_S)
        self.patient = Patient(scenario.subject, list(scenario.segments), scenario.fall)
        self._traj: list[tuple[float, ...]] = []  # the plant's states over one advance (reused)
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.sensors = Sensors(self.cfg.sensor, self.rng)
        self.plant.reset(np.full(2, self.cfg.geometry.homed_caster_angle_rad))
        self.patient.reset(self.plant.pose[:2], float(self.plant.pose[2]))
        self.t_s = 0.0

    def advance(self, wheel_cmd_mps: Array, duration_s: float) -> None:
        """Hold the wheel commands for ``duration_s`` (substeps of <= 1 ms)."""
        n = max(1, math.ceil(duration_s / MAX_SIM_STEP_S - 1e-9))
        h = duration_s / n
        plant, patient = self.plant, self.patient
        if abs(h - plant.dt_s) > 1e-12:
            plant.retime(h)
        c0, c1, c2, c3 = np.asarray(wheel_cmd_mps, dtype=float).tolist()
        # the plant does not feel the patient (velocity-controlled drives): its n steps first, then the
        # patient's n steps driven by them -- the same operations as interleaving the two
        traj = self._traj
        traj.clear()
        plant.advance(c0, c1, c2, c3, n, traj)
        self.t_s = patient.run(self.t_s + h, h, traj)

    def measure(self) -> Measurement:
        """Noisy encoder and F/T readings now."""
        pl = self.plant
        wrench = self.patient.wrench_base_floats(pl.pose_floats[2])
        encoders, ft = self.sensors.read(pl.wheel_positions_floats, wrench)
        return Measurement(self.t_s, encoders, ft)

    def truth(self) -> dict[str, Any]:
        """Ground truth for the cycle log and the ch. 8 metrics."""
        st, pl = self.patient.state, self.plant
        return {
            "walker_pose": list(pl.pose_floats),
            "walker_velocity_world": list(pl.velocity_world_floats()),
            "wheel_speeds_mps": list(pl.wheel_speeds_floats()),
            "alphas_rad": list(pl.alphas_floats),
            "torso_m": [st.tx, st.ty],
            "falling": st.falling,
            "fallen": st.fallen,
            "fall_excursion_m": st.e,
            "interaction_force_n": [st.fx, st.fy],
            # the harnessed patient (sim/patient.py): outcome from the torso's state
            "outcome": st.outcome,
            "caught": st.caught,
            "walking": st.walking,
            "descent_m": st.descent_m,
            "harness_tension_n": st.tension_n,
            "hand_force_limited": st.hand_limited,
        }


class InMemoryBackend(WalkerBackend):
    """The simulated walker called directly, no bus: one ``step`` = one control period."""

    def __init__(self, cfg: WalkerConfig, scenario: Scenario, seed: int | None = None) -> None:
        self.world = SimWorld(cfg, scenario, seed)
        self.dt_s = cfg.dt_s
        self.closed = False

    def reset(self) -> Measurement:
        self.world.reset()
        self.closed = False
        return self.world.measure()

    def step(self, command: Command) -> Measurement:
        self.world.advance(command.wheel_velocities_mps, self.dt_s)
        return self.world.measure()

    def truth(self) -> dict[str, Any]:
        return self.world.truth()

    def close(self) -> None:
        self.closed = True
