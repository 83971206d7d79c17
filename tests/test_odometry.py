"""kiss-icp lidar odometry (graphcal.spinning.odometry), and the hand-eye on the real Leo drive.

The real drive (shared/data/real/leo_vlp16: a VLP-16 on a Leo Rover with a GNSS/INS, one 0.1 s
revolution kept every 0.7 s) is read with graphcal.io.scans.read_scans (per-point times rebuilt
from the column, GPS seconds of week like its trajectory). Its INS is the independent reference: the body frame is z up
(ROS), and a ground-plane check puts the lidar z axis about 1 deg from vertical.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kiss_icp.preprocess import Preprocessor

from graphcal.config import CsvTrajectoryConfig
from graphcal.errors import InputError
from graphcal.geodesy import LocalFrame
from graphcal.io.csv_trajectory import read_csv_trajectory
from graphcal.io.scans import Scan
from graphcal.rotations import rpy_to_matrix, so3_exp, so3_log
from graphcal.io.scans import read_scans, unix_to_gps_offset_s
from graphcal.spinning.handeye import (
    axis_angle_deg,
    estimate_time_offset,
    hand_eye,
    predicted_lidar_motions,
    relative_motions,
)
from graphcal.spinning.odometry import (
    OdometryConfig,
    _DurationScaledDeskew,
    odometry_in_local,
    pose_matrix,
    run_odometry,
    se3_power,
)

LEO = Path(__file__).resolve().parents[2] / "shared/data/real/leo_vlp16"
# The poses are stamped in Unix ns, the scans are read in GPS seconds of week: the same shift.
LEO_CFG = CsvTrajectoryConfig(
    time_column="t_ns", time_scale=1e-9, time_offset_s=unix_to_gps_offset_s(1766566967.0),
    position="ecef",
    position_columns=["ecef_x", "ecef_y", "ecef_z"], angle_unit="rad", attitude="rpy_ecef",
    attitude_columns=["roll_rad", "pitch_rad", "yaw_rad"],
)
needs_leo = pytest.mark.skipif(not (LEO / "scans").is_dir(),
                               reason=f"the real Leo drive is not at {LEO}")
LEO_SCANS = 100  # the first 70 s (a 35 deg turn among them) keeps the test well under a minute


# ----------------------------------------------------------------------------- deskew and SE(3)


def test_se3_power_scales_the_screw_motion() -> None:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = so3_exp([0.1, -0.2, 0.3]), [1.0, 2.0, -0.5]
    half = se3_power(T, 0.5)
    np.testing.assert_allclose(half @ half, T, atol=1e-12)
    np.testing.assert_allclose(se3_power(T, 1.0), T, atol=1e-12)
    shift = np.eye(4)
    shift[:3, 3] = [1.0, 0.0, 0.0]
    np.testing.assert_allclose(se3_power(shift, 0.25)[:3, 3], [0.25, 0.0, 0.0], atol=1e-15)


def test_odometry_seen_through_a_known_mounting_maps_back_onto_the_ins() -> None:
    """Odometry made from INS body poses through a known mounting X, in an odometry frame of
    its own, lands on the INS poses again; a mounting 1 deg or 1 cm off does not."""
    rng = np.random.default_rng(4)
    K = 50
    yaw = np.linspace(0.0, np.pi, K) + rng.normal(0.0, 0.05, K)  # a U-turn shows a lever arm
    R_local_body = np.stack([so3_exp([r, p, y]) for r, p, y in
                             zip(rng.normal(0, 0.02, K), rng.normal(0, 0.02, K), yaw)])
    p_local = np.array([400.0, -250.0, 30.0]) + np.cumsum(rng.normal(0.0, 1.0, (K, 3)), axis=0)
    T_local_body = pose_matrix(R_local_body, p_local)
    X = pose_matrix(so3_exp([0.02, -3.1, 1.6]), [0.45, -0.10, -0.60])  # lidar upside down
    G = pose_matrix(so3_exp([0.3, 0.1, -0.7]), [5.0, -2.0, 1.0])  # the odometry frame's origin
    T_odom_lidar = G @ np.linalg.inv(T_local_body[0] @ X) @ T_local_body @ X
    np.testing.assert_allclose(odometry_in_local(T_odom_lidar, X, T_local_body[0]),
                               T_local_body, rtol=0, atol=1e-9)
    for wrong in (X @ pose_matrix(so3_exp([0.0, 0.0, np.radians(1.0)]), np.zeros(3)),
                  X @ pose_matrix(np.eye(3), [0.01, 0.0, 0.0])):
        off = odometry_in_local(T_odom_lidar, wrong, T_local_body[0])[:, :3, 3] - p_local
        assert np.abs(off).max() > 0.005


def test_kiss_deskew_refers_to_the_last_point_and_is_scaled_to_the_scan() -> None:
    """kiss-icp moves a point stamped s (normalised to [0, 1]) by exp((s - 1) log(motion)): the
    last point stays, the first moves back by the whole motion. The wrapper hands it the motion
    scaled by ``fraction`` (scan duration / scan interval)."""
    inner = Preprocessor(max_range=100.0, min_range=0.0, deskew=True, max_num_threads=1)
    points = np.array([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [-10.0, 0.0, 0.0]])
    stamps = np.array([0.0, 0.05, 0.1])
    motion = np.eye(4)
    motion[:3, 3] = [1.0, 0.0, 0.0]
    np.testing.assert_allclose(inner.preprocess(points, stamps, motion)[:, 0], [9.0, -0.5, -10.0])
    scaled = _DurationScaledDeskew(inner)
    scaled.fraction = 0.25
    np.testing.assert_allclose(scaled.preprocess(points, stamps, motion)[:, 0],
                               [9.75, -0.125, -10.0])


def _scan(t0: float, n: int = 500) -> Scan:
    rng = np.random.default_rng(0)
    return Scan(x_lidar=rng.normal(0, 5, (n, 3)), t=t0 + np.linspace(0, 0.1, n), stamp=t0 + 0.1,
                source=f"scan_{t0:.1f}.pcd")


def test_scans_out_of_time_order_are_refused_by_name() -> None:
    with pytest.raises(InputError, match="scan_1.0.pcd.*time order"):
        run_odometry([_scan(2.0), _scan(1.0)])


def test_an_empty_scan_is_refused_by_name() -> None:
    empty = Scan(x_lidar=np.zeros((0, 3)), t=np.zeros(0), stamp=3.0, source="scan_3.pcd")
    with pytest.raises(InputError, match="scan_3.pcd.*no point"):
        run_odometry([_scan(1.0), empty])


def test_config_reaches_kiss_icp() -> None:
    kiss = OdometryConfig(max_range_m=80.0, min_range_m=2.0, voxel_size_m=0.7,
                          deskew=False).kiss_config()
    assert (kiss.data.max_range, kiss.data.min_range, kiss.mapping.voxel_size) == (80.0, 2.0, 0.7)
    assert kiss.data.deskew is False


# ----------------------------------------------------------------------------- the real drive


@pytest.fixture(scope="module")
def leo_trajectory():
    traj = read_csv_trajectory(LEO / "poses_ecef_rpy.csv", LEO_CFG)
    return traj.in_frame(LocalFrame(float(traj.lat[0]), float(traj.lon[0]), float(traj.height[0])))


@pytest.fixture(scope="module")
def leo_scans():
    return list(read_scans(LEO / "scans"))


@pytest.fixture(scope="module")
def leo_odometry(leo_scans):
    odometry = run_odometry(leo_scans[:LEO_SCANS])
    print(f"\nkiss-icp on {len(odometry)} Leo scans: {odometry.scans_per_second:.1f} scans/s")
    return odometry


@needs_leo
def test_leo_scan_times_are_rebuilt_per_point(leo_scans) -> None:
    """The recorder's constant time field is replaced by one time per column: a 0.1 s sweep
    ending at the stamp."""
    scan = leo_scans[0]
    assert 0.095 < np.ptp(scan.t) < 0.1
    assert abs(scan.t.max() - scan.stamp) < 0.005
    assert len(np.unique(scan.t)) > 1000


@needs_leo
def test_leo_odometry_follows_the_ins(leo_odometry, leo_trajectory) -> None:
    """Over intervals of about 1 m or 2 deg, the lidar's travel and turn match the INS body's
    (both are rigid motions of the same vehicle; the lever arm changes travel by < 1 cm here)."""
    assert leo_odometry.ok.all()
    pairs = relative_motions(leo_odometry.time, leo_odometry.T_odom_lidar, leo_trajectory)
    assert len(pairs) > 25
    travel_error = np.linalg.norm(pairs.t_B, axis=1) - np.linalg.norm(pairs.t_A, axis=1)
    turn_error_deg = np.degrees(np.linalg.norm(so3_log(pairs.R_B), axis=1)
                                - np.linalg.norm(so3_log(pairs.R_A), axis=1))
    assert np.median(np.abs(travel_error)) < 0.03
    assert np.median(np.abs(turn_error_deg)) < 0.3
    path_lidar = np.linalg.norm(pairs.t_B, axis=1).sum()
    path_ins = np.linalg.norm(pairs.t_A, axis=1).sum()
    assert abs(path_lidar / path_ins - 1) < 0.05  # measured 3.0 % (lever arm, missing revolutions)


@needs_leo
def test_leo_failed_registration_is_flagged(leo_scans) -> None:
    """At 140 s the rover turns 31 deg on the spot while a scan is missing: kiss-icp, predicting
    no turn, registers the next scan (182) about 30 deg off; its fitness gives it away."""
    odometry = run_odometry(leo_scans[178:186])
    assert list(np.flatnonzero(~odometry.ok)) == [4]
    assert odometry.fitness[4] < 0.3 and np.all(np.delete(odometry.fitness, 4) > 0.7)


@needs_leo
def test_leo_hand_eye_finds_the_lidar_vertical_and_names_the_weak_parts(
        leo_odometry, leo_trajectory) -> None:
    """No initial guess: the lidar z axis comes out within 2 deg of the body z axis (a
    ground-plane check says about 1 deg); on this mostly straight, flat drive the lever arm along
    the vertical is reported as not determined, never as a number."""
    result = hand_eye(leo_odometry.time, leo_odometry.T_odom_lidar, leo_trajectory,
                      ok=leo_odometry.ok)
    tilt = axis_angle_deg(result.R_body_lidar)
    print(f"\nLeo hand-eye on {LEO_SCANS} scans: lidar z {tilt:.2f} deg from body z, rotation "
          f"sigma {np.round(result.rotation_sigma_deg, 2)} deg, lever arm "
          f"{np.round(result.lever_arm_m, 3)} +- {np.round(result.lever_arm_sigma_m, 3)} m, "
          f"clock offset {result.time_offset.time_offset_s * 1e3:.1f} +- "
          f"{result.time_offset.sigma_s * 1e3:.1f} ms")
    assert tilt < 2.0
    assert result.rotation_determined.all()
    assert not result.lever_arm_determined[2]
    assert any("lever arm along body z" in note for note in result.notes)
    assert result.time_offset.plausible, result.time_offset.reason


@needs_leo
def test_leo_ins_prediction_rescues_the_failed_registration(leo_scans, leo_odometry,
                                                            leo_trajectory) -> None:
    """Given the INS motion through the first hand-eye as its guess (and deskew motion), kiss-icp
    registers scan 182 after the 31 deg turn on the spot: it fits, and turns as the INS does."""
    first = hand_eye(leo_odometry.time, leo_odometry.T_odom_lidar, leo_trajectory,
                     ok=leo_odometry.ok)
    scans = leo_scans[178:186]
    time = np.array([s.t.max() for s in scans])
    predicted = predicted_lidar_motions(time, leo_trajectory, first.T_body_lidar,
                                        time_offset_s=first.time_offset.time_offset_s)
    odometry = run_odometry(scans, predicted_motion=predicted)
    assert odometry.ok.all() and odometry.fitness[4] > 0.7
    T = odometry.T_odom_lidar
    turn_lidar = np.degrees(np.linalg.norm(so3_log(T[3, :3, :3].T @ T[4, :3, :3])))
    turn_ins = np.degrees(np.linalg.norm(so3_log(predicted[4, :3, :3])))
    assert turn_ins > 25.0 and abs(turn_lidar - turn_ins) < 2.0


def test_a_prediction_of_the_wrong_length_is_refused() -> None:
    with pytest.raises(InputError, match="predicted_motion"):
        run_odometry([_scan(1.0), _scan(2.0)], predicted_motion=np.tile(np.eye(4), (3, 1, 1)))


@needs_leo
def test_leo_hand_eye_needs_no_initial_guess(leo_odometry, leo_trajectory) -> None:
    """The same drive with the lidar turned 90 deg about z and upside down (its odometry
    re-expressed in the turned frame): the mounting comes out turned by exactly that."""
    turn = np.eye(4)
    turn[:3, :3] = rpy_to_matrix(np.pi, 0.0, np.pi / 2)
    T_turned = np.linalg.inv(turn) @ leo_odometry.T_odom_lidar @ turn
    plain = hand_eye(leo_odometry.time, leo_odometry.T_odom_lidar, leo_trajectory,
                     ok=leo_odometry.ok)
    turned = hand_eye(leo_odometry.time, T_turned, leo_trajectory, ok=leo_odometry.ok)
    difference = so3_log(turned.R_body_lidar @ (plain.R_body_lidar @ turn[:3, :3]).T)
    assert np.degrees(np.linalg.norm(difference)) < 1e-6


@needs_leo
def test_leo_clock_offset_is_late_on_both_halves(leo_odometry, leo_trajectory) -> None:
    """Found separately on the two halves of the subset, the lidar clock runs late against the INS
    on both (measured +54 +- 24 and +34 +- 10 ms with the poses at mid-scan; the factor graph
    finds 12-33 ms on the whole drive), and the two halves agree within their sigmas."""
    half = len(leo_odometry) // 2
    found = [estimate_time_offset(leo_odometry.time[part], leo_odometry.T_odom_lidar[part],
                                  leo_trajectory, ok=leo_odometry.ok[part])
             for part in (slice(0, half), slice(half, None))]
    for offset in found:
        assert offset.plausible, offset.reason
        assert offset.time_offset_s > offset.sigma_s
    a, b = found
    assert abs(a.time_offset_s - b.time_offset_s) < 3 * np.hypot(a.sigma_s, b.sigma_s)
