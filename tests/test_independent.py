"""Regression: drives made by a simulator that is not graphcal's (../shared/data/independent).

street-22 has PERFECT navigation and a boresight of -0.25 / 0.31 / 0.74 deg that the joint mode
once missed by 0.21 deg in yaw while moving the perfect trajectory by 8 cm (its README). What is
right there: the joint ends where boresight-only ends, the trajectory stays put, the loop settles.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from graphcal.config import load_project
from graphcal.evaluation import compare_to_independent_truth
from graphcal.pipeline import calibrate

INDEPENDENT = Path(__file__).resolve().parents[2] / "shared" / "data" / "independent"
STREET_22 = INDEPENDENT / "street-22"
TOLERANCE_DEG = np.array([0.005, 0.005, 0.02])  # issue 9's targets


@pytest.fixture(scope="module")
def street_22():
    if not (STREET_22 / "project.toml").is_file():
        pytest.skip(f"{STREET_22} is not here (the shared data lie beside the project folder)")
    project = load_project(STREET_22 / "project.toml",
                           overrides={"output": {"rerun": False}})
    calib = calibrate(project, "joint")
    return calib, compare_to_independent_truth(calib, STREET_22 / "truth.json")


def test_street_22_boresight_within_tolerance_and_its_sigma(street_22):
    calib, cmp = street_22
    err = cmp.boresight_error_deg["VZ-400"]
    sigma = calib.result.scanners["VZ-400"].boresight_sigma_deg
    print("error [deg]", np.round(err, 4), "sigma", np.round(sigma, 4))
    assert np.all(np.abs(err) <= TOLERANCE_DEG)
    assert np.all(np.abs(err) <= 3 * sigma)


def test_street_22_perfect_trajectory_stays_put(street_22):
    _, cmp = street_22
    print("corrected trajectory off the truth [cm]:", round(100 * cmp.trajectory_rms_after_m, 2),
          [round(100 * r.rms_after_m, 2) for r in cmp.runs])
    assert cmp.trajectory_rms_after_m < 0.005
    assert all(r.rms_after_m < 0.005 for r in cmp.runs)


def test_street_22_loop_settles_at_the_noise(street_22):
    calib, _ = street_22
    sol = calib.solution
    rms = np.array([h.rms_m for h in sol.history[-3:]])
    assert sol.converged
    assert rms.max() <= 1.05 * rms.min()
    # the residual the truth gives is 1.1 mm: a wrong fixed point sat at 9-13 mm
    assert calib.result.residual_std_after_m < 0.002
    assert not any("patch noise predicts" in w for w in calib.result.warnings)
