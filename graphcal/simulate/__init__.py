"""Synthetic mobile-laser-scanning surveys with known truth (RIEGL VZ-400 + POS LV 420 style).

``simulate(config, out_dir)`` writes what a real export holds (SBET, smrmsg, one LAS/LAZ per run,
a project file) plus the truth (truth.json, truth.npz). See :mod:`graphcal.simulate.run`; the
navigation error models are described in :mod:`graphcal.simulate.navigation`, and
``random_drive_config(seed)`` (:mod:`graphcal.simulate.variety`) draws varied drives.
A config with a ``[lidar]`` section simulates a spinning lidar instead, written as PCD scans
(:mod:`graphcal.simulate.spinning`); one with a ``[city]`` section drives through a street grid
instead of along one street (:mod:`graphcal.simulate.city`, configs/city.toml).
"""

from graphcal.simulate.config import (
           SimulationConfig,
           load_simulation_config,
           parse_simulation_config,
)
from graphcal.simulate.run import SimulationOutput, simulate

__all__ = ["SimulationConfig", "SimulationOutput", "load_simulation_config",
           "parse_simulation_config", "simulate"]
