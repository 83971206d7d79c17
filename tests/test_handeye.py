"""Hand-eye initialisation (graphcal.spinning.handeye) on synthetic motions with a known mounting.

The lidar odometry is made from a known trajectory and a known X = T_body_lidar: the lidar pose
stamped t is the body pose at t - time_offset times X, expressed in the first scan's lidar frame;
odometry noise is a random walk of small per-scan relative errors, as kiss-icp's drift is.
"""

from __future__ import annotations

import numpy as np
import pytest

from graphcal.errors import SolverError
from graphcal.rotations import rpy_to_matrix, so3_exp, so3_log
from graphcal.spinning.handeye import (
    HandEyeConfig,
    axis_angle_deg,
    estimate_time_offset,
    hand_eye,
    relative_motions,
    solve_hand_eye,
)
from graphcal.trajectory import LocalTrajectory

LEVER_ARM = np.array([0.45, -0.13, -0.59])
SCAN_INTERVAL = 0.1


def mounting(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = rpy_to_matrix(*np.radians([roll_deg, pitch_deg, yaw_deg]))
    X[:3, 3] = LEVER_ARM
    return X


def drive(kind: str, duration: float = 60.0, rate: float = 100.0) -> LocalTrajectory:
    """A body trajectory (x forward along travel): 'hilly' turns with roll/pitch, 'planar'
    turns on flat ground, 'straight' a straight line; 4 m/s."""
    t = 1000.0 + np.arange(int(duration * rate)) / rate
    zero = np.zeros_like(t)
    if kind == "straight":
        yaw, roll, pitch = zero + 0.3, zero, zero
    else:
        yaw = 0.7 * np.sin(2 * np.pi * t / 20) + 0.35 * np.sin(2 * np.pi * t / 7.3)
        hilly = kind == "hilly"
        roll = 0.08 * np.sin(2 * np.pi * t / 5.1) if hilly else zero
        pitch = 0.06 * np.sin(2 * np.pi * t / 3.7 + 1) if hilly else zero
    R = rpy_to_matrix(roll, pitch, yaw)
    p = np.cumsum(R[:, :, 0] * 4.0 / rate, axis=0)
    return LocalTrajectory(t, p, R)


def odometry(trajectory: LocalTrajectory, X: np.ndarray, *, time_offset: float = 0.0,
             rot_noise_deg: float = 0.0, trans_noise_m: float = 0.0, seed: int = 0
             ) -> tuple[np.ndarray, np.ndarray]:
    """Scan times and T_odom_lidar of a lidar mounted with X, stamped late by time_offset."""
    times = np.arange(trajectory.time[0] + 1.0, trajectory.time[-1] - 1.0, SCAN_INTERVAL)
    p, R = trajectory.interpolate(times - time_offset)
    T_local_lidar = np.tile(np.eye(4), (len(times), 1, 1))
    T_local_lidar[:, :3, :3], T_local_lidar[:, :3, 3] = R, p
    T_local_lidar = T_local_lidar @ X
    T = np.linalg.inv(T_local_lidar[0]) @ T_local_lidar
    if rot_noise_deg or trans_noise_m:
        rng = np.random.default_rng(seed)
        steps = np.linalg.inv(T[:-1]) @ T[1:]
        noisy = [T[0]]
        for step in steps:
            E = np.eye(4)
            E[:3, :3] = so3_exp(rng.normal(0, np.radians(rot_noise_deg), 3))
            E[:3, 3] = rng.normal(0, trans_noise_m, 3)
            noisy.append(noisy[-1] @ step @ E)
        T = np.stack(noisy)
    return times, T


def rotation_error_deg(R: np.ndarray, R_true: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(R @ R_true.T))))


# Any mounting, no initial guess: level, turned 90 deg, upside down (z up on a z-down body), odd.
MOUNTINGS = [(0, 0, 0), (0, 0, 90), (180, 0, 0), (180, 1.5, -90), (37, -120, 200)]


@pytest.mark.parametrize("rpy", MOUNTINGS)
def test_exact_motions_give_the_mounting_back(rpy) -> None:
    X = mounting(*rpy)
    traj = drive("hilly")
    times, T = odometry(traj, X)
    result = solve_hand_eye(relative_motions(times, T, traj))
    assert rotation_error_deg(result.R_body_lidar, X[:3, :3]) < 1e-6
    np.testing.assert_allclose(result.lever_arm_m, LEVER_ARM, atol=1e-6)
    assert result.rotation_determined.all() and result.lever_arm_determined.all()
    assert result.notes == []


@pytest.mark.parametrize("rpy", [(180, 0.8, 90), (0.5, -1.0, 180)])
def test_noisy_odometry_recovers_the_mounting_within_its_sigma(rpy) -> None:
    """kiss-icp-like drift (0.05 deg, 1 cm per scan): rotation within 0.2 deg and 3 sigma per axis,
    lever arm within 5 cm and 3 sigma."""
    X = mounting(*rpy)
    traj = drive("hilly", duration=120.0)
    times, T = odometry(traj, X, rot_noise_deg=0.05, trans_noise_m=0.01, seed=1)
    result = solve_hand_eye(relative_motions(times, T, traj))
    dtheta_deg = np.degrees(so3_log(result.R_body_lidar @ X[:3, :3].T))  # about body axes
    assert np.linalg.norm(dtheta_deg) < 0.2
    assert np.all(np.abs(dtheta_deg) < 3 * result.rotation_sigma_deg)
    error_m = result.lever_arm_m - LEVER_ARM
    assert np.all(np.abs(error_m) < 0.05)
    assert np.all(np.abs(error_m) < 3 * result.lever_arm_sigma_m)
    assert result.rotation_determined.all() and result.lever_arm_determined.all()
    # The residual-based sigma of one pair is of the order of the simulated drift.
    assert 0.02 < result.sigma_rotation_deg < 0.5


def test_planar_motion_leaves_the_lever_arm_height_undetermined() -> None:
    """Flat ground: every rotation is about body z. The rotation vectors alone leave the rotation
    about z free (a zero singular value along z); the directions of travel pin it. The lever arm
    along z cannot be seen at all: flagged, reported as 0 with a huge sigma, and named in a note."""
    X = mounting(180, 1.0, 90)
    traj = drive("planar")
    times, T = odometry(traj, X, rot_noise_deg=0.02, trans_noise_m=0.005, seed=2)
    result = solve_hand_eye(relative_motions(times, T, traj))
    assert result.rotation_singular_values[2] < 1e-3 * result.rotation_singular_values[0]
    assert abs(result.rotation_directions[2, 2]) > 0.999  # the free direction is body z
    assert result.lever_arm_singular_values[2] < 1e-3 * result.lever_arm_singular_values[0]
    assert rotation_error_deg(result.R_body_lidar, X[:3, :3]) < 0.2
    assert result.rotation_determined.all()
    assert list(result.lever_arm_determined) == [True, True, False]
    assert result.lever_arm_sigma_m[2] > 1.0
    assert result.lever_arm_m[2] == 0.0
    np.testing.assert_allclose(result.lever_arm_m[:2], LEVER_ARM[:2], atol=0.05)
    assert any("lever arm along body z not determined" in note for note in result.notes)
    assert any("rests on the directions of travel alone" in note for note in result.notes)


def test_straight_line_flags_what_it_cannot_see() -> None:
    """No turn at all: only the direction of travel links the frames, so the rotation about it
    (body x) and the whole lever arm are reported as not determined."""
    X = mounting(180, 0.0, 90)
    traj = drive("straight")
    times, T = odometry(traj, X, rot_noise_deg=0.02, trans_noise_m=0.005, seed=3)
    result = solve_hand_eye(relative_motions(times, T, traj))
    assert list(result.rotation_determined) == [False, True, True]
    assert not result.lever_arm_determined.any()
    # What is determined is right: the lidar axis along the direction of travel.
    x_lidar_in_body = result.R_body_lidar.T @ np.array([1.0, 0.0, 0.0])
    x_true = X[:3, :3].T @ np.array([1.0, 0.0, 0.0])
    assert np.degrees(np.arccos(np.clip(x_lidar_in_body @ x_true, -1, 1))) < 0.5
    assert any("rotation about body x not determined" in note for note in result.notes)


def test_failed_registrations_are_rejected_as_outliers() -> None:
    X = mounting(0, 0, 90)
    traj = drive("hilly", duration=90.0)
    times, T = odometry(traj, X, rot_noise_deg=0.02, trans_noise_m=0.005, seed=4)
    jump = np.eye(4)
    jump[:3, :3], jump[:3, 3] = so3_exp(np.radians([0.0, 0.0, 8.0])), [0.5, 0.0, 0.0]
    for k in (100, 350, 600):  # three scans registered 8 deg and 0.5 m off, then recovered
        T[k] = T[k] @ jump
    result = solve_hand_eye(relative_motions(times, T, traj))
    assert result.n_inliers <= result.n_pairs - 3
    assert rotation_error_deg(result.R_body_lidar, X[:3, :3]) < 0.1
    np.testing.assert_allclose(result.lever_arm_m, LEVER_ARM, atol=0.03)


def test_bad_registrations_are_not_paired() -> None:
    X = mounting(0, 0, 0)
    traj = drive("hilly")
    times, T = odometry(traj, X)
    ok = np.ones(len(times), bool)
    ok[200:260] = False
    pairs = relative_motions(times, T, traj, ok=ok)
    inside = (pairs.t0 < times[259]) & (pairs.t1 > times[200])
    assert len(pairs) > 10 and not inside.any()


def test_clock_offset_is_recovered_and_used() -> None:
    """A lidar clock 7 ms late: found within 2 ms and 3 sigma (a start for the factor graph,
    which refines it), and the mounting with it."""
    X = mounting(180, 0.5, -90)
    traj = drive("hilly", duration=90.0)
    times, T = odometry(traj, X, time_offset=0.007, rot_noise_deg=0.02, trans_noise_m=0.005)
    result = hand_eye(times, T, traj)
    offset = result.time_offset
    assert offset.plausible, offset.reason
    assert abs(offset.time_offset_s - 0.007) < 0.002
    assert abs(offset.time_offset_s - 0.007) < 3 * offset.sigma_s
    assert offset.correlation > 0.9
    assert rotation_error_deg(result.R_body_lidar, X[:3, :3]) < 0.1


def test_clock_offset_on_a_straight_line_is_not_plausible() -> None:
    traj = drive("straight")
    times, T = odometry(traj, mounting(0, 0, 0), time_offset=0.01, rot_noise_deg=0.02,
                        trans_noise_m=0.005)
    offset = estimate_time_offset(times, T, traj)
    assert not offset.plausible and offset.reason


def test_clock_offset_at_the_edge_of_the_search_is_not_plausible() -> None:
    traj = drive("hilly")
    times, T = odometry(traj, mounting(0, 0, 0), time_offset=0.3)
    offset = estimate_time_offset(times, T, traj, config=HandEyeConfig(max_lag_s=0.1))
    assert not offset.plausible and "edge" in offset.reason


def test_too_few_pairs_is_a_clear_error() -> None:
    traj = drive("hilly", duration=2.25)  # three scans: two pairs
    times, T = odometry(traj, mounting(0, 0, 0))
    with pytest.raises(SolverError, match="motion pair"):
        solve_hand_eye(relative_motions(times, T, traj))


def test_axis_angle_ignores_the_sign_of_the_axis() -> None:
    R = rpy_to_matrix(np.radians(180.0), np.radians(1.0), 0.0)  # lidar z up on a z-down body
    assert axis_angle_deg(R) == pytest.approx(1.0, abs=1e-9)
