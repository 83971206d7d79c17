"""A second scanner calibrated against the adjusted cloud of a reference scanner (the seed's
extension to additional scanners): two simulations of one drive with the same navigation, each
scanner with its own boresight, in one project."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from graphcal.config import load_project
from graphcal.pipeline import calibrate
from graphcal.problem import node_groups
from graphcal.simulate.config import parse_simulation_config
from graphcal.simulate.run import simulate


def small(boresight: list[float], angles: list[float]) -> dict:
    runs = [{"direction": d, "frame_angle_deg": a}
            for d, a in zip(["forward", "reverse"] * 3, angles)]
    return {"seed": 7, "world": {"street_length_m": 80.0}, "drive": {"speed_mps": 8.0},
            "scanner": {"line_rate_hz": 50.0, "angular_step_deg": 0.6,
                        "true_boresight_rpy_deg": boresight}, "runs": runs}


def test_node_groups_merge_overlapping_runs():
    groups, spans = node_groups([(10.0, 20.0), (0.0, 5.0), (15.0, 30.0), (40.0, 41.0)])
    assert groups == [1, 0, 1, 2]
    assert spans == [(0.0, 5.0), (10.0, 30.0), (40.0, 41.0)]


def test_second_scanner_against_a_reference(tmp_path: Path):
    true_ref, true_second = [0.04, -0.03, 0.1], [-0.08, 0.05, -0.2]
    simulate(parse_simulation_config(small(true_ref, [90, 270, 60, 240, 120, 300])),
             tmp_path / "ref")
    simulate(parse_simulation_config(small(true_second, [120, 300, 90, 270, 60, 240])),
             tmp_path / "second")
    # one drive: the navigation solution of both simulations is the same file
    assert (tmp_path / "ref/sbet.out").read_bytes() == (tmp_path / "second/sbet.out").read_bytes()
    runs = lambda d: ", ".join(f'"{d}/run_{k}.las"' for k in range(1, 7))  # noqa: E731
    (tmp_path / "project.toml").write_text(f"""
[frame]
crs = "EPSG:32633"
[trajectory]
path = "ref/sbet.out"
accuracy = "ref/smrmsg.out"
[[scanner]]
name = "ref"
lever_arm_m = [0.209, -0.008, -0.204]
reference = true
runs = [{runs("ref")}]
[[scanner]]
name = "second"
lever_arm_m = [0.209, -0.008, -0.204]
runs = [{runs("second")}]
""")
    calib = calibrate(load_project(tmp_path / "project.toml"), "joint")
    result = calib.result
    # both scanners' runs are one trajectory: one node group per simultaneous pass
    assert len(calib.problem.node_times) == 6
    for name, truth in (("ref", true_ref), ("second", true_second)):
        sc = result.scanners[name]
        err = sc.boresight_rpy_deg - np.asarray(truth)
        print(name, err, sc.boresight_sigma_deg)
        assert np.all(np.abs(err[:2]) < 0.02) and abs(err[2]) < 0.06, (name, err)
    # both sigmas are joint ones (stage 2 estimates the trajectory again): both cover
    for name, truth in (("ref", true_ref), ("second", true_second)):
        sc = result.scanners[name]
        assert np.all(np.abs(sc.boresight_rpy_deg - truth) < 3 * sc.boresight_sigma_deg), name
    assert any("two stages" in w and "trajectory's uncertainty" in w for w in result.warnings)
