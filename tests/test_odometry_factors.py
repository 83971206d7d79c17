"""kiss-icp's lidar motions as relative-pose factors (graphcal.spinning.relative).

The rows must vanish where the corrected navigation and the odometry agree, be the exact
linearisation in the node corrections, weigh themselves by the data's spread, and leave out a
registration that slipped.
"""

from __future__ import annotations

import numpy as np

from graphcal.rotations import rpy_to_matrix, so3_exp
from graphcal.spinning.relative import (
    lidar_poses_at,
    motion_residual_rows,
    relative_motions,
    weighted,
)

R_BL = rpy_to_matrix(*np.radians([1.5, -1.2, 92.4]))  # the lidar turned 90 deg and off by degrees
LEVER = np.array([0.45, -0.10, -0.60])


def _trajectory(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A car on an S-bend at 6.5 m/s with some roll and pitch: R (N, 3, 3), p (N, 3)."""
    heading = 0.3 * np.sin(0.2 * t)
    R = rpy_to_matrix(0.01 * np.sin(t), 0.02 * np.cos(0.7 * t), heading)
    p = np.stack([6.5 * t, 8.0 * np.sin(0.2 * t), 0.05 * t], -1)
    return R, p


def _lidar_poses(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """T_odom_lidar = T_world_body X (the odometry frame is the world's)."""
    T = np.zeros((len(R), 4, 4))
    T[:, :3, :3] = R @ R_BL
    T[:, :3, 3] = p + np.einsum("nij,j->ni", R, LEVER)
    T[:, 3, 3] = 1.0
    return T


def _corrected(R: np.ndarray, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The navigation moved by node corrections [theta, d] (graphcal.model's convention)."""
    return so3_exp(v[:, :3]) @ R, p + v[:, 3:]


def _setup(offset: float = 0.0):
    scan_t = np.arange(0.0, 20.0 + 1e-9, 0.1)  # 10 Hz
    node_t = np.arange(0.0, 20.0 + 1e-9, 1.0)  # nodes on scan times
    R_scan, p_scan = _trajectory(scan_t)
    R_node, p_node = _trajectory(node_t)
    return scan_t, node_t, R_scan, p_scan, R_node, p_node


def test_the_rows_vanish_where_the_navigation_and_the_odometry_agree() -> None:
    scan_t, node_t, R_scan, p_scan, R_node, p_node = _setup()
    T = _lidar_poses(R_scan, p_scan)
    m = relative_motions(scan_t, T, np.ones(len(scan_t), bool), node_t, 0.0, np.eye(3),
                         R_node, p_node)
    assert len(m) == len(node_t) - 1
    r0, _ = motion_residual_rows(m, R_BL, LEVER)
    assert np.abs(r0).max() < 1e-9


def test_the_rows_are_the_linearisation_in_the_node_corrections() -> None:
    """Odometry of a trajectory that differs from the navigation by small corrections: the
    rows at zero plus J v vanish to second order in v."""
    node_t = np.arange(0.0, 20.0 + 1e-9, 0.5)  # a scan on every node
    R_node, p_node = _trajectory(node_t)
    rng = np.random.default_rng(3)
    v = np.concatenate([rng.normal(0, 2e-4, (len(node_t), 3)),
                        rng.normal(0, 0.05, (len(node_t), 3))], 1)
    R_true, p_true = _corrected(R_node, p_node, v)
    # the lidar poses at the node times of the true trajectory (the scans on the nodes)
    T = _lidar_poses(R_true, p_true)
    m = relative_motions(node_t, T, np.ones(len(node_t), bool), node_t, 0.0, np.eye(3),
                         R_node, p_node)
    r0, J = motion_residual_rows(m, R_BL, LEVER)
    x = np.concatenate([v[m.step], v[m.step + 1]], 1)
    linear = r0 + np.einsum("mij,mj->mi", J, x)
    assert np.abs(r0).max() > 0.02  # the corrections matter ...
    assert np.abs(linear).max() < 2e-4  # ... and the rows take them to second order
    # with corrections twice as large the remainder grows fourfold: it is second order
    R2, p2 = _corrected(R_node, p_node, 2 * v)
    m2 = relative_motions(node_t, _lidar_poses(R2, p2), np.ones(len(node_t), bool), node_t,
                          0.0, np.eye(3), R_node, p_node)
    r02, J2 = motion_residual_rows(m2, R_BL, LEVER)
    rest2 = r02 + np.einsum("mij,mj->mi", J2, 2 * x)
    ratio = np.abs(rest2).max() / np.abs(linear).max()
    assert 3.0 < ratio < 5.0


def test_a_node_between_scans_takes_the_interpolated_pose_and_a_gap_none() -> None:
    scan_t, node_t, R_scan, p_scan, R_node, p_node = _setup()
    T = _lidar_poses(R_scan, p_scan)
    ok = np.ones(len(scan_t), bool)
    ok[np.searchsorted(scan_t, 5.0)] = False  # the scan on node 5 did not register
    keep = (scan_t < 11.95) | (scan_t > 12.65)  # no scan for 0.8 s around node 12
    at = np.array([0.55, 5.0, 12.3])
    poses, valid = lidar_poses_at(scan_t[keep], T[keep], ok[keep], at)
    assert valid.tolist() == [True, False, False]
    R_mid, p_mid = _trajectory(np.array([0.55]))
    expected = _lidar_poses(R_mid, p_mid)[0]
    assert np.abs(poses[0][:3, 3] - expected[:3, 3]).max() < 0.01  # linear over 0.1 s
    # the motions skip the steps that touch a node without a pose
    m = relative_motions(scan_t[keep], T[keep], ok[keep], node_t, 0.0, np.eye(3), R_node,
                         p_node)
    assert {4, 5, 11, 12}.isdisjoint(set(m.step.tolist()))
    assert len(m) == len(node_t) - 1 - 4


def test_the_sigmas_are_the_datas_and_a_slipped_registration_is_left_out() -> None:
    scan_t, node_t, R_scan, p_scan, R_node, p_node = _setup()
    rng = np.random.default_rng(5)
    T = _lidar_poses(R_scan, p_scan)
    T[:, :3, 3] += rng.normal(0, 0.01, (len(scan_t), 3))  # 1 cm of registration noise a scan
    T[np.searchsorted(scan_t, 9.0):, :3, 3] += np.array([1.0, 0.0, 0.0])  # slips 1 m at 9 s
    m = relative_motions(scan_t, T, np.ones(len(scan_t), bool), node_t, 0.0, np.eye(3),
                         R_node, p_node)
    good = np.ones(len(m), bool)
    w = weighted(m, R_BL, LEVER, good, gate=5.0)
    # the step over the slip (node 8 -> 9) is gone, the others stay
    assert 8 not in w.step and len(w) == len(m) - 1
    # translation noise of a step: two poses of 1 cm -> about 1.4 cm per axis
    assert np.all((w.sigma[3:] > 0.008) & (w.sigma[3:] < 0.025))
