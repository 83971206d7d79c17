"""The Python API (graphcal.load_project / calibrate / adjust / write_outputs / simulate_drive), tested
like the CLI: a known boresight recovered, the files of the conventions written, bad input a
one-line GraphcalError, inputs untouched."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from sims import simulate_small, small_street

import graphcal
from graphcal.evaluation import compare_to_truth

SMALL_SIM = small_street(11, (-0.05, 0.04, 0.12),
                         "zero_errors = true  # perfect navigation: boresight-only must hit the truth")


def digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.iterdir()}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate_small(tmp_path_factory, "api", SMALL_SIM)


@pytest.fixture(scope="module")
def calib(sim):
    return graphcal.calibrate(sim.project, mode="boresight-only")


def test_simulate_writes_a_project_with_its_truth(sim):
    assert sim.project.is_file() and sim.truth_json.is_file() and sim.n_points > 10_000
    truth = json.loads(sim.truth_json.read_text())
    assert truth["scanner"]["true_boresight_rpy_deg"] == pytest.approx([-0.05, 0.04, 0.12])


def test_calibrate_recovers_the_simulated_boresight(sim, calib):
    assert calib.result.mode == "boresight-only"
    error = compare_to_truth(calib, sim.truth_json).boresight_error_deg["VZ-400"]
    assert np.all(np.abs(error) < [0.005, 0.005, 0.02]), error


def test_mode_and_optimizer_override_the_project_only_when_given(sim):
    project = graphcal.load_project(sim.project, {"solver": {"optimizer": "lm"}})
    assert project.config.solver.optimizer == "lm"
    from graphcal.api import _project

    assert _project(project).config.solver.optimizer == "lm"
    assert _project(project, mode="strip").config.solver.mode == "strip"
    assert _project(project, mode=None).config.solver.mode == project.config.solver.mode


def test_write_outputs_then_adjust_with_the_calibration(sim, calib, tmp_path):
    before = digests(sim.out_dir)
    written = graphcal.write_outputs(calib, tmp_path / "cal")
    names = {p.name for p in written}
    assert {"calibration.json", "protocol.txt", "residuals.png", "sbet_adjusted.out",
            "config_effective.json"} <= names
    data = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    np.testing.assert_allclose(data["scanners"]["VZ-400"]["boresight_rpy_deg"],
                               calib.result.scanners["VZ-400"].boresight_rpy_deg)
    # boresight-only: the sigma counts the held navigation's stated errors, and says so
    protocol = (tmp_path / "cal" / "protocol.txt").read_text()
    assert "the held navigation's stated errors" in protocol
    s = data["scanners"]["VZ-400"]
    assert np.all(np.array(s["boresight_sigma_deg"]) > np.array(s["boresight_sigma_formal_deg"]))

    strips = graphcal.adjust(sim.project, tmp_path / "cal")
    assert strips.result.mode == "strip"
    held = strips.result.scanners["VZ-400"].boresight_rpy_deg
    np.testing.assert_allclose(held, data["scanners"]["VZ-400"]["boresight_rpy_deg"], atol=1e-9)
    assert strips.result.residual_std_after_m <= strips.result.residual_std_before_m
    out = graphcal.write_outputs(strips, tmp_path / "adj", export_points=True)
    assert sum(p.suffix in (".las", ".laz") for p in out) == len(sim.runs)
    assert digests(sim.out_dir) == before, "inputs were modified"


def test_bad_input_is_one_graphcal_error(tmp_path):
    with pytest.raises(graphcal.GraphcalError, match="not found") as info:
        graphcal.calibrate(tmp_path / "missing.toml")
    assert "\n" not in str(info.value) and "missing.toml" in str(info.value)
    (tmp_path / "p.toml").write_text('[trajectory]\npath = "x.out"\n')
    with pytest.raises(graphcal.GraphcalError, match="p.toml"):
        graphcal.load_project(tmp_path / "p.toml")


def test_a_spinning_lidar_beside_a_line_scanner_is_refused_in_one_line(tmp_path):
    """A spinning lidar calibrates in a project of its own (tests/test_spinning_calibration.py);
    beside a line scanner it is refused before anything is read."""
    (tmp_path / "scans").mkdir()
    (tmp_path / "p.toml").write_text('[trajectory]\npath = "sbet.out"\n[[scanner]]\nname = "VLP-16"\n'
                                     'lever_arm_m = [0, 0, 0]\nscans = "scans"\n'
                                     '[[scanner]]\nname = "VZ"\nlever_arm_m = [0, 0, 0]\n'
                                     'runs = ["run_1.las"]\n')
    with pytest.raises(graphcal.GraphcalError, match="spinning") as info:
        graphcal.calibrate(tmp_path / "p.toml")
    assert "\n" not in str(info.value) and "p.toml" in str(info.value)


def test_the_api_survives_importing_the_simulator_package():
    import graphcal.simulate.config  # noqa: F401  (rebinds graphcal.simulate to the package)

    assert callable(graphcal.simulate_drive) and callable(graphcal.calibrate)
