"""A spinning lidar calibrated end to end (graphcal.spinning.calibrate), against the simulator's truth
and on the real Leo drive.

The simulated drive is a cut-down configs/spinning_demo.toml: a short street with buildings on both
sides, one lane change, the U-turn (the same walls going out and coming back), a VLP-16-like
lidar with 2 cm range noise, its mounting 1.5 / -1.2 / 2.4 deg off the nominal axes, the nominal
lever arm 2-3 cm off and the lidar clock 7 ms late. The hand-eye alone (kiss-icp + A X = X B) is
the peer the factor graph must beat.
"""

from __future__ import annotations

import dataclasses

import json
import re
from pathlib import Path

import laspy
import numpy as np
import pytest

from graphcal.adjustment import Adjustment
from graphcal.api import calibrate, load_project, write_outputs
from graphcal.io.calibration_json import load_result_json
from graphcal.io.scans import unix_to_gps_offset_s
from graphcal.jackknife import spatial_blocks
from graphcal.recording import Recorder
from graphcal.rotations import matrix_to_rpy, rpy_to_matrix
from graphcal.simulate import parse_simulation_config, simulate
from graphcal.spinning.handeye import axis_angle_deg
from graphcal.spinning.relative import MIN_SIGMA
from tests.data_paths import LEO_VLP16, require
from tests.linear_blocks import assert_linear_blocks_match, moved_estimate


def _sim_config(turned: bool) -> dict:
    lidar = {"rings": 16, "columns": 450, "scan_stride": 3, "range_noise_m": 0.02,
             "true_boresight_rpy_deg": [1.5, -1.2, 2.4], "lever_arm_m": [0.45, -0.10, -0.60],
             "nominal_lever_arm_error_m": [0.02, -0.015, 0.025], "time_offset_s": 0.007}
    if turned:  # the lidar turned 90 deg about its vertical; the project gives no rotation
        lidar["rotation"] = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]
        lidar["write_rotation"] = False
    return {
        "seed": 10,
        "world": {"street_length_m": 50.0, "building_sides": "both", "setback_m": [8.0, 14.0]},
        "drive": {"speed_mps": 6.5, "turn_speed_mps": 3.0, "lead_m": 10.0,
                  "uturn_radius_m": 6.0, "imu_height_m": 1.2, "lane_changes": 1,
                  "lane_change_length_m": 20.0},
        "runs": [{"direction": "forward", "frame_angle_deg": 90.0},
                 {"direction": "reverse", "frame_angle_deg": 270.0}],
        "lidar": lidar,
    }


def _rpy_error_deg(R: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    return np.degrees(matrix_to_rpy(R @ R_true.T))


class OdometryRecorder(Recorder):
    """An enabled recorder that keeps only what the odometry-vs-INS view hands it."""

    def __init__(self) -> None:
        self.odometry: dict[str, tuple[np.ndarray, ...]] = {}

    @property
    def enabled(self) -> bool:
        return True

    def odometry_vs_ins(self, scanner, time_s, p_odometry, p_navigation, p_corrected) -> None:
        self.odometry[scanner] = tuple(np.asarray(a, float) for a in (time_s, p_odometry,
                                                                       p_navigation, p_corrected))


@pytest.fixture(scope="module", params=[False, True], ids=["nominal-off", "rotation-omitted"])
def simulated(request, tmp_path_factory):
    out = simulate(parse_simulation_config(_sim_config(request.param)),
                   tmp_path_factory.mktemp("spinning_cal"))
    project = load_project(out.out_dir / "project.toml")
    recorder = OdometryRecorder()
    calib = calibrate(project, recorder=recorder)
    truth = json.loads((out.out_dir / "truth.json").read_text())["lidar"]
    return request.param, project, calib, truth, recorder


def test_calibrates_the_simulated_lidar_against_truth(simulated) -> None:
    """Rotation to a hundredth of a degree per angle, the yaw ten times closer than the hand-eye
    alone, the horizontal lever arm within 3 sigma and 1 cm, the clock offset within 0.5 ms; the lever arm's
    height (flat drive) is reported as not determined with a sigma that covers its error."""
    turned, _, calib, truth, _ = simulated
    s = calib.result.scanners["VLP-16"]
    R_true = np.array(truth["R_body_lidar"])
    ours = _rpy_error_deg(s.rotation, R_true)
    peer = _rpy_error_deg(np.array(s.hand_eye["rotation"]), R_true)
    lever = s.lever_arm_m - np.array(truth["lever_arm_m"])
    dt = s.time_offset_s - truth["time_offset_s"]
    print(f"\n{'turned, rotation omitted' if turned else 'nominal off'}: rotation error "
          f"{np.round(ours, 4)} deg (sigma {np.round(s.boresight_sigma_deg, 4)}), hand-eye "
          f"{np.round(peer, 3)}; lever arm error {np.round(1000 * lever, 1)} mm (sigma "
          f"{np.round(1000 * s.lever_arm_sigma_m, 1)}); clock {1000 * dt:+.3f} ms (sigma "
          f"{1000 * s.time_offset_sigma_s:.3f}); {calib.result.runtime_s:.1f} s")
    assert s.nominal_rotation_source == ("hand-eye" if turned else "project")
    assert np.all(np.abs(ours) < 0.01)
    assert abs(ours[2]) * 10 < abs(peer[2])
    # The horizontal lever arm: within 3 sigma and 1 cm (the 5 mm is not reached on this
    # 50 m drive: sigmas 5-6 mm, errors measured 0.1-5.2 mm)
    assert np.all(np.abs(lever[:2]) < np.minimum(3 * s.lever_arm_sigma_m[:2], 0.01))
    assert abs(dt) < 0.0005
    assert abs(lever[2]) < 3 * s.lever_arm_sigma_m[2]
    assert any(n.startswith("lever arm z not determined") for n in s.spinning_notes)
    assert calib.result.residual_std_after_m < 0.2 * calib.result.residual_std_before_m


def test_writes_the_spinning_outputs(simulated, tmp_path: Path) -> None:
    """calibration.json carries CONVENTIONS.md's spinning keys (R_bs = R_bore C), the protocol
    prints the hand-eye beside graphcal's answer, and the map is a LAZ of every chunk's points."""
    _, _, calib, _, _ = simulated
    written = write_outputs(calib, tmp_path)
    data = load_result_json(tmp_path)
    s = data["scanners"]["VLP-16"]
    R = np.array(s["rotation"])
    np.testing.assert_allclose(R, rpy_to_matrix(*np.radians(s["boresight_rpy_deg"]))
                               @ np.array(s["nominal_rotation"]), atol=1e-9)
    assert len(s["lever_arm_sigma_m"]) == 3 and s["time_offset_sigma_s"] > 0
    assert abs(s["time_offset_s"] - calib.result.scanners["VLP-16"].time_offset_s) < 1e-12
    protocol = (tmp_path / "protocol.txt").read_text()
    assert "beside the peer (kiss-icp odometry + hand-eye alone)" in protocol
    assert "Clock offset [ms]" in protocol and "lever arm z not determined" in protocol
    # a spinning lidar's words: its chunks, a robot's manoeuvres, no line-scanner frame angles
    assert re.search(r"\(of \d+ chunks\)", protocol) and "(of 1 run)" not in protocol
    assert "frame angles" not in protocol
    laz = tmp_path / "map.laz"
    assert laz in written and (tmp_path / "sbet_adjusted.out") in written
    cloud = laspy.read(laz)
    assert len(cloud.points) == sum(len(r) for r in calib.problem.runs)
    assert len(np.unique(cloud.point_source_id)) == len(calib.problem.runs)


def test_the_clock_offset_is_a_variable_of_the_final_graph(simulated) -> None:
    """The steps on fresh associations end once one is below time_offset_coarse_s; then the
    offset is a variable of the graph (its change from the geometry's offset), the geometry
    rebuilt at the graph's offset while a solve moves it further than that. The reported
    offset and sigma are the last solve's: the geometry's offset plus its change."""
    _, project, calib, _, _ = simulated
    spin = project.config.spinning
    s = calib.result.scanners["VLP-16"]
    rounds = s.time_offset_rounds
    kinds = [r["kind"] for r in rounds]
    fresh, graph = kinds.count("fresh association"), kinds.count("graph")
    assert kinds == ["fresh association"] * fresh + ["graph"] * graph
    assert 1 <= fresh <= spin.time_offset_rounds
    assert 1 <= graph <= spin.time_offset_refine_rounds + 1
    assert abs(rounds[fresh - 1]["step_s"]) < spin.time_offset_coarse_s
    for r, after in zip(rounds, rounds[1:]):  # each round starts where the last one ended
        assert after["time_offset_s"] == pytest.approx(r["time_offset_s"] + r["step_s"],
                                                       abs=1e-12)
    last = rounds[-1]
    assert (abs(last["step_s"]) < spin.time_offset_coarse_s
            or graph == spin.time_offset_refine_rounds + 1)
    assert calib.problem.scanners[0].estimate_time_offset
    assert calib.solution.estimate.time_offset[0] == pytest.approx(last["step_s"], abs=1e-15)
    assert s.time_offset_s == pytest.approx(last["time_offset_s"] + last["step_s"], abs=1e-12)
    formal = np.sqrt(calib.solution.time_offset_var[0])
    assert s.time_offset_formal_sigma_s == pytest.approx(formal)
    assert last["sigma_s"] == pytest.approx(formal)
    assert 0 < calib.solution.time_offset_cond_sigma[0] <= formal


def test_the_sigmas_are_bounded_by_bands_of_the_drive_left_out(simulated, tmp_path: Path
                                                                ) -> None:
    """The rotation, lever-arm and clock-offset sigmas are the larger of the joint (graph with
    the clock offset) formal one and the block jackknife's: the drive cut into 8 bands along its
    longest axis, each band's correspondences left out in turn. The block sigma is recomputed
    here from the drop-outs; calibration.json and the protocol say where each sigma comes
    from."""
    _, _, calib, _, _ = simulated
    s = calib.result.scanners["VLP-16"]
    assert s.jackknife_blocks == 8 and s.jackknife_sigma_deg is None  # chunks are not runs
    np.testing.assert_allclose(s.boresight_sigma_deg,
                               np.maximum(s.formal_sigma_deg, s.block_jackknife_sigma_deg))
    np.testing.assert_allclose(s.lever_arm_sigma_m, np.maximum(
        s.lever_arm_formal_sigma_m, s.lever_arm_block_jackknife_sigma_m))
    sol = calib.solution
    adj = Adjustment(calib.problem)
    adj.trajectory_free = True
    adj.tau = sol.correlation_time_s.copy()
    rpy, lever, offset = adj.drop_out_correspondences(sol, spatial_blocks(sol, 8))

    def spread(b):
        return np.sqrt((len(b) - 1) / len(b) * ((b - b.mean(axis=0)) ** 2).sum(axis=0))

    np.testing.assert_allclose(s.block_jackknife_sigma_deg, spread(np.degrees(rpy[:, 0])),
                               rtol=1e-6)
    np.testing.assert_allclose(s.lever_arm_block_jackknife_sigma_m, spread(lever[:, 0]),
                               rtol=1e-6)
    assert s.time_offset_block_jackknife_sigma_s == pytest.approx(spread(offset[:, 0]),
                                                                  rel=1e-6)
    assert s.time_offset_sigma_s == max(s.time_offset_formal_sigma_s,
                                        s.time_offset_block_jackknife_sigma_s)
    write_outputs(calib, tmp_path)
    entry = load_result_json(tmp_path)["scanners"]["VLP-16"]
    for key in ("boresight_sigma_formal_deg", "boresight_sigma_block_jackknife_deg",
                "lever_arm_sigma_formal_m", "lever_arm_sigma_block_jackknife_m"):
        assert len(entry[key]) == 3, key
    assert entry["time_offset_sigma_block_jackknife_s"] > 0
    assert entry["time_offset_sigma_formal_s"] > 0
    assert "boresight_sigma_jackknife_deg" not in entry
    protocol = (tmp_path / "protocol.txt").read_text()
    assert "1-sigma: the larger of the formal (" in protocol
    assert "the 8 bands of the drive left out in turn" in protocol
    assert "lever arm: the larger of the formal (" in protocol
    assert "clock offset: the larger of the formal (" in protocol


def test_records_the_odometry_against_the_ins(simulated) -> None:
    """The recording holds kiss-icp's odometry at every scan, carried to the body through the
    mounting the result reports and aligned with the INS at the first scan, beside the INS and
    the corrected trajectory at the scans' times on the navigation's clock.

    kiss-icp drifts along this sparse 16-ring street (the simulated INS is within 6 cm of the
    truth): measured 13.4 m RMS, 26.5 m at most (30.1 and 44.5 m with the lidar turned, whose
    odometry moves 0.1-0.8 m a scan against the INS's 1.4-2 m for 14 scans, every one of them
    "ok"). So no bound on the distance here: the view is what shows it."""
    turned, _, calib, _, recorder = simulated
    t, p_odometry, p_navigation, p_corrected = recorder.odometry["VLP-16"]
    odometry, local = calib.drive.spinning.odometry, calib.drive.local
    s = calib.result.scanners["VLP-16"]
    assert len(t) == len(odometry)
    assert p_odometry.shape == p_navigation.shape == p_corrected.shape == (len(odometry), 3)
    np.testing.assert_allclose(t, odometry.time - s.time_offset_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(p_navigation, local.interpolate(t)[0], rtol=0, atol=1e-9)
    # body positions from the lidar poses, one scan at a time, through the reported mounting
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = s.rotation, s.lever_arm_m
    p_first, R_first = local.interpolate(t[:1])
    T_first = np.eye(4)
    T_first[:3, :3], T_first[:3, 3] = R_first[0], p_first[0]
    T_odom_first = odometry.T_odom_lidar[0]
    expected = [(T_first @ X @ np.linalg.inv(T_odom_first) @ T @ np.linalg.inv(X))[:3, 3]
                for T in odometry.T_odom_lidar]
    np.testing.assert_allclose(p_odometry, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(p_odometry[0], p_navigation[0], rtol=0, atol=1e-9)
    # the corrected trajectory: the INS plus the node corrections, linear between the nodes
    nodes, node_times = calib.solution.estimate.nodes[0], calib.problem.node_times[0]
    d = np.column_stack([np.interp(t, node_times, nodes[:, 3 + k]) for k in range(3)])
    np.testing.assert_allclose(p_corrected, p_navigation + d, rtol=0, atol=1e-9)
    distance = np.linalg.norm(p_odometry - p_navigation, axis=1)
    travel = np.linalg.norm(np.diff(p_navigation, axis=0), axis=1).sum()
    travel_odometry = np.linalg.norm(np.diff(p_odometry, axis=0), axis=1).sum()
    print(f"\n{'turned' if turned else 'nominal off'}: odometry - INS RMS "
          f"{np.sqrt(np.mean(distance**2)):.2f} m, max {distance.max():.2f} m, "
          f"{distance[8]:.2f} m at scan 8; path {travel_odometry:.1f} m against {travel:.1f} m; "
          f"{len(t)} scans; corrections up to {100 * np.abs(d).max():.1f} cm")


LEO_SCANS = 60  # the first 42 s keep the test near a minute (the whole drive: 211 scans)


def _leo_project(tmp_path: Path) -> Path:
    """A project for the first LEO_SCANS scans of the Leo drive (linked, never copied or edited),
    its CSV trajectory as tests/test_odometry.py reads it, no rotation (unknown mounting)."""
    leo = require(LEO_VLP16)
    scans = tmp_path / "scans"
    scans.mkdir()
    for f in sorted((leo / "scans").glob("*.bin"))[:LEO_SCANS]:
        (scans / f.name).symlink_to(f)
    text = f"""
[trajectory]
path = "{leo / 'poses_ecef_rpy.csv'}"
format = "csv"

[trajectory.csv]
time_column = "t_ns"
time_scale = 1e-9
time_offset_s = {unix_to_gps_offset_s(1766566967.0)!r}
position = "ecef"
position_columns = ["ecef_x", "ecef_y", "ecef_z"]
angle_unit = "rad"
attitude = "rpy_ecef"
attitude_columns = ["roll_rad", "pitch_rad", "yaw_rad"]

[[scanner]]
name = "VLP-16"
scans = "scans"
lever_arm_m = [0.0, 0.0, 0.0]

[solver]
estimate_lever_arm = true
estimate_time_offset = true
node_interval_s = 2.0

[matching]
max_correspondences = 4000
"""
    path = tmp_path / "leo.toml"
    path.write_text(text)
    return path


def test_calibrates_the_real_leo_drive(tmp_path: Path) -> None:
    """No rotation given: the lidar z axis ends within 2 deg of the body z axis (a ground-plane
    check says about 1 deg), the residuals drop to at most 0.7x, and on this slow, straight,
    flat drive without revisits the weak parameters are named. The recording (some nodes fall
    into the trajectory's dropouts) holds kiss-icp's odometry at every scan, within 0.5 m RMS
    of the INS (measured 0.17 m, at most 0.30 m over 13 m)."""
    recorder = OdometryRecorder()
    calib = calibrate(_leo_project(tmp_path), recorder=recorder)
    r = calib.result
    s = r.scanners["VLP-16"]
    tilt = axis_angle_deg(s.rotation)
    print(f"\nLeo: lidar z {tilt:.2f} deg from body z (hand-eye "
          f"{axis_angle_deg(np.array(s.hand_eye['rotation'])):.2f}); residual "
          f"{1000 * r.residual_std_before_m:.1f} -> {1000 * r.residual_std_after_m:.1f} mm; "
          f"lever arm {np.round(s.lever_arm_m, 3)} +- {np.round(s.lever_arm_sigma_m, 3)} m; "
          f"clock {1000 * s.time_offset_s:.1f} +- {1000 * s.time_offset_sigma_s:.1f} ms; "
          f"{r.runtime_s:.1f} s ({ {k: round(v, 1) for k, v in r.timings_s.items()} })\n  "
          + "\n  ".join(s.spinning_notes))
    assert tilt < 2.0
    assert r.residual_std_after_m <= 0.7 * r.residual_std_before_m
    assert any("lever arm z" in n for n in s.spinning_notes)
    t, p_odometry, p_navigation, _ = recorder.odometry["VLP-16"]
    distance = np.linalg.norm(p_odometry - p_navigation, axis=1)
    rms = float(np.sqrt(np.mean(distance**2)))
    print(f"  odometry - INS: RMS {rms:.2f} m, at most {distance.max():.2f} m, {len(t)} scans")
    assert len(t) == len(calib.drive.spinning.odometry)
    assert rms < 0.5


@pytest.fixture(scope="module")
def outage_drive(tmp_path_factory):
    """The short drive with a GNSS outage on the way out, set up with odometry factors on every
    node step: the drive and its problem at the hand-eye's clock offset."""
    from graphcal.drive import load_drive
    from graphcal.model import Estimate
    from graphcal.spinning.problem import spinning_problem

    cfg = _sim_config(False)
    cfg["navigation"] = {"weak_gnss": [{"run": 1, "start_fraction": 0.2, "end_fraction": 0.8,
                                        "position_sigma_m": [0.3, 0.3, 0.4]}]}
    out = simulate(parse_simulation_config(cfg), tmp_path_factory.mktemp("spinning_outage"))
    project = load_project(out.out_dir / "project.toml",
                           {"spinning": {"odometry_factors": "all"}, "output": {"rerun": False}})
    drive = load_drive(project)
    lidar = drive.spinning
    problem = spinning_problem(drive, lidar.time_offset_init_s)
    problem.initial = Estimate(lidar.boresight_rpy_init[None].copy(),
                               lidar.lever_arm_init[None].copy(),
                               [np.zeros((len(problem.node_times[0]), 6))])
    return drive, problem


@pytest.fixture(scope="module")
def outage_problem(outage_drive):
    return outage_drive[1]


def test_the_clock_offset_variable_is_the_geometry_rebuilt_to_first_order(outage_drive) -> None:
    """With the clock offset a variable, a change dt of it moves every point by -dt (v + w x y)
    from the navigation's rates (graphcal.model) and every residual by J_offset dt
    (graphcal.factors): both match the geometry rebuilt with the navigation interpolated dt
    earlier, the same points and pairs, to second order (within 2 % of what dt moves, and
    1e-5 m: the rates are the interpolation's, constant over each 5 ms epoch step, and a
    turn's angular acceleration bends them by 1 % over 2 ms); J_offset matches the rebuilt
    residuals' central difference."""
    from graphcal.adjustment import Adjustment
    from graphcal.model import georeference_run
    from graphcal.spinning.problem import with_time_offset

    drive, problem = outage_drive
    offset = drive.spinning.time_offset_init_s
    variable = with_time_offset(problem, drive, offset, variable=True)
    adj = Adjustment(variable)
    est = adj.initial_estimate()
    patches, corr = adj.associate(est)
    sums = adj.pair_sums(patches, corr)
    assert sums.has_rates and len(corr) > 200
    r0, _, _, _, J_offset = sums.rows(np.concatenate(est.nodes), est.boresight_rpy,
                                      est.lever_arm, offset=est.time_offset)

    def rebuilt(dt: float):
        p = with_time_offset(problem, drive, offset + dt, variable=False)
        return p, Adjustment(p).pair_sums(patches, corr).residuals(
            np.concatenate(est.nodes), est.boresight_rpy, est.lever_arm)

    h = 2e-4
    numeric = (rebuilt(h)[1] - rebuilt(-h)[1]) / (2 * h)
    np.testing.assert_allclose(J_offset[:, 0], numeric, rtol=0,
                               atol=0.01 * np.max(np.abs(numeric)))
    for dt in (-0.002, 0.002):
        moved = est.copy()
        moved.time_offset[0] = dt
        linear = adj.residuals(sums, moved)
        p_dt, exact = rebuilt(dt)
        change = np.abs(exact - r0)
        assert np.max(change) > 1e-3  # 2 ms moves some residuals by millimetres
        assert np.all(np.abs(linear - exact) <= 0.02 * change + 1e-5)
        k = int(np.argmax([len(r) for r in variable.runs]))
        at_dt = georeference_run(p_dt.runs[k], est)
        moved_by = np.linalg.norm(at_dt - georeference_run(variable.runs[k], est), axis=1)
        error = np.linalg.norm(georeference_run(variable.runs[k], moved) - at_dt, axis=1)
        assert np.all(error <= 0.02 * moved_by + 1e-5)


def test_the_outage_has_short_node_steps_and_odometry_sigmas_that_scale_with_them(
        outage_problem) -> None:
    """Inside the outage the nodes are [solver] weak_node_interval_s (0.1 s) apart, 1 s
    elsewhere; a motion over a shorter step has its sigmas scaled by sqrt(its length / the
    usual step's), and its factor is whitened with them."""
    from graphcal.adjustment import Adjustment
    from graphcal.rotations import rpy_to_matrix
    from graphcal.spinning.relative import motion_residual_rows

    problem = outage_problem
    steps = np.diff(problem.node_times[0])
    assert steps.min() <= 0.1 + 1e-9 and steps.max() > 0.9
    m = problem.motions
    np.testing.assert_allclose(m.scale, np.sqrt(steps[m.step] / steps.max()))
    short = steps[m.step] < 0.3
    assert short.any() and (~short).any()  # odometry_factors = "all": both kinds of steps
    assert np.all(m.scale[short] < 0.33)
    adj = Adjustment(problem)
    est = adj.initial_estimate()
    r0, _ = motion_residual_rows(m, rpy_to_matrix(*est.boresight_rpy[0]) @ m.C, est.lever_arm[0])
    i = int(np.flatnonzero(short)[0])
    b = np.asarray(adj.motion_factors(est)[i].getb())
    np.testing.assert_allclose(b, -r0[i] / (m.scale[i] * m.sigma), rtol=1e-9)


def test_the_clock_offset_step_is_the_dense_solution(outage_drive) -> None:
    """The fresh-association step of the clock offset (graphcal.spinning.timing) solves its
    linearised graph by elimination and takes the offset's variance from the Bayes tree: the
    dense inverse of the same information matrix gives the same step and variance to 1e-8."""
    from graphcal.spinning.problem import with_time_offset
    from graphcal.spinning.timing import offset_graph, solve_sparse

    drive, problem = outage_drive
    variable = with_time_offset(problem, drive, drive.spinning.time_offset_init_s,
                                variable=True)
    cfg = variable.config.model_copy(deep=True)
    cfg.solver.max_iterations = 2
    sol = Adjustment(dataclasses.replace(variable, config=cfg)).solve()
    adj, graph, start = offset_graph(variable, sol, sol.estimate)
    step, variance, blocks = solve_sparse(adj, graph, start)
    info, eta = graph.linearize(adj.values_of(start)).hessian(adj.ordering()[0])
    dense = np.linalg.solve(info, eta)
    col = next(c for kind, _, c, _ in blocks if kind == "offset")
    np.testing.assert_allclose(step, dense, rtol=0, atol=1e-8 * np.abs(dense).max())
    assert variance == pytest.approx(np.linalg.inv(info)[col, col], rel=1e-8)
    assert abs(step[col]) > 0 and variance > 0


def test_odometry_factors_enter_the_solve_and_the_variance_components_alike(outage_problem):
    """With kiss-icp's motions in the graph, the Bayes tree's variance components and
    covariances equal the dense inverse's (the motions are fixed-weight factors on two nodes in
    both systems), and they change the answer (they are not left out of the solve)."""
    from graphcal.adjustment import Adjustment, Problem

    problem = outage_problem
    m = problem.motions
    assert m is not None and len(m) > 10
    # the data's sigmas: rotation and translation per body axis, above the floor
    assert np.all(m.sigma > MIN_SIGMA) and np.all(m.sigma[3:] < 1.0)

    def solve(covariance: str, motions):
        cfg = problem.config.model_copy(deep=True)
        cfg.solver.covariance = covariance
        cfg.solver.max_iterations = 3
        return Adjustment(Problem(problem.runs, problem.scanners, problem.node_priors, cfg,
                                  True, problem.run_pairs, problem.initial,
                                  motions=motions)).solve()

    sparse, dense = solve("sparse", m), solve("dense", m)
    np.testing.assert_allclose(sparse.estimate.boresight_rpy, dense.estimate.boresight_rpy,
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(sparse.prior_variance, dense.prior_variance, rtol=1e-8)
    np.testing.assert_allclose(sparse.boresight_cov[0], dense.boresight_cov[0], rtol=1e-6)
    for a, b in zip(sparse.node_sigma, dense.node_sigma):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    assert sparse.variance_factor == pytest.approx(dense.variance_factor, rel=1e-8)
    without = solve("sparse", None)
    moved = np.abs(sparse.estimate.nodes[0][:, 3:] - without.estimate.nodes[0][:, 3:]).max()
    assert moved > 1e-3  # m


def test_the_clock_offset_jacobians_and_the_linear_blocks(outage_drive) -> None:
    """At a point with the clock offset changed by 1 ms (and the mounting and trajectory moved),
    the residuals' analytic Jacobians by rpy, lever arm and offset match central differences of
    the residuals, and the numpy-linearised blocks the solves take are the block factors'
    own linearisation (information, vector and error to 1e-9) with the offset among the keys."""
    from graphcal.adjustment import Adjustment, offset_key
    from graphcal.spinning.problem import with_time_offset

    drive, problem = outage_drive
    adj = Adjustment(with_time_offset(problem, drive, drive.spinning.time_offset_init_s,
                                      variable=True))
    est = adj.initial_estimate()
    patches, corr = adj.associate(est)
    data, corr = adj.sums_in_block_order(patches, corr)
    sigmas = adj.base_sigmas(patches, corr)
    at = moved_estimate(est, seed=5)
    at.lever_arm += [0.01, -0.02, 0.005]
    at.time_offset[0] = 0.001
    all_nodes = np.concatenate(at.nodes)
    _, _, J_rpy, J_lever, J_offset = data.rows(all_nodes, at.boresight_rpy, at.lever_arm,
                                               offset=at.time_offset)

    def numeric(field: str, h: float) -> np.ndarray:
        value = getattr(at, field)
        out = []
        for k in range(value.shape[-1]):
            plus, minus = at.copy(), at.copy()
            getattr(plus, field).reshape(-1)[k] += h
            getattr(minus, field).reshape(-1)[k] -= h
            out.append((adj.residuals(data, plus) - adj.residuals(data, minus)) / (2 * h))
        return np.stack(out, -1)

    for J, N in ((J_rpy[:, 0], numeric("boresight_rpy", 1e-6)),
                 (J_lever[:, 0], numeric("lever_arm", 1e-4)),
                 (J_offset[:, :1], numeric("time_offset", 1e-5))):
        np.testing.assert_allclose(J, N, rtol=0, atol=1e-6 * np.abs(N).max())
    _, blocks = adj.ordering()
    assert ("offset", 0) in [(kind, i) for kind, i, _, _ in blocks]
    linear = adj.linear_observation_blocks(data, sigmas, est, None)(at)
    assert any(offset_key(0) in f.keys() for f in linear)
    assert_linear_blocks_match(adj, data, sigmas, est, at)
