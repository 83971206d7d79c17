"""The direct georeferencing equation: round trips, agreement with the ECEF form, boresight
convention, coverage checks and interpolation."""

from __future__ import annotations

import numpy as np
import pytest

from graphcal.errors import GeoreferenceError
from graphcal.geodesy import R_ecef_ned, LocalFrame, geodetic_to_ecef
from graphcal.georeference import (
    Mounting,
    georeference,
    ungeoreference,
    ungeoreference_keeping_navigation,
)
from graphcal.model import RunGeometry
from graphcal.rotations import rot_z, rpy_to_matrix, so3_exp
from graphcal.trajectory import LocalTrajectory, Trajectory

LAT0, LON0, H0 = np.radians(48.1), np.radians(11.5), 520.0
C_VZ = np.diag([1.0, -1.0, -1.0])


def drive_1km(rate_hz: float = 100.0, duration_s: float = 100.0) -> tuple[Trajectory, LocalFrame]:
    """A 1 km drive north-east at 10 m/s with swaying attitude, geodetic as an SBET holds it."""
    t = 300_000.0 + np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    s = t - t[0]
    frame = LocalFrame(LAT0, LON0, H0)
    p_local = np.column_stack([7.07 * s + 0.5 * np.sin(0.2 * s), 7.07 * s,
                               0.02 * s + 0.1 * np.sin(0.5 * s)])
    lat, lon, h = frame.local_to_geodetic(p_local)
    traj = Trajectory(
        time=t, lat=lat, lon=lon, height=h,
        roll=np.radians(2.0 * np.sin(0.7 * s)), pitch=np.radians(1.0 + np.cos(0.3 * s)),
        heading=np.radians(45.0 + 3.0 * np.sin(0.1 * s)), source="synthetic",
    )
    return traj, frame


@pytest.fixture(scope="module")
def scene():
    traj, frame = drive_1km()
    mounting = Mounting.from_degrees([0.21, -0.01, -0.35], C_VZ, [0.12, -0.08, 0.31])
    return traj, frame, traj.in_frame(frame), mounting


def _scanner_points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-50.0, 50.0, (n, 3))


def test_round_trip_is_exact(scene) -> None:
    _, _, local, mounting = scene
    rng = np.random.default_rng(1)
    t = rng.uniform(local.time[0], local.time[-1], 20_000)
    x_s = _scanner_points(len(t))
    p_local = georeference(x_s, t, local, mounting)
    back = ungeoreference(p_local, t, local, mounting)
    assert np.abs(back - x_s).max() < 1e-4
    assert np.linalg.norm(p_local[:, :2], axis=1).max() > 900.0  # the drive is really 1 km long


def test_the_kept_navigation_is_the_one_the_geometry_would_interpolate(scene) -> None:
    """Un-georeferencing keeps the navigation at each shot (more than one chunk of them) for the
    adjustment's geometry: the same scanner points, and the same geometry to the bit as from
    interpolating the trajectory again."""
    _, _, local, mounting = scene
    rng = np.random.default_rng(2)
    t = np.sort(rng.uniform(local.time[0], local.time[-1], 150_000))
    p_local = georeference(_scanner_points(len(t)), t, local, mounting)
    x, nav = ungeoreference_keeping_navigation(p_local, t, local, mounting)
    assert np.array_equal(x, ungeoreference(p_local, t, local, mounting))
    nodes = np.linspace(local.time[0], local.time[-1], 11)
    kept = RunGeometry.from_navigation("run", 0, 0, t, x, nav, nodes, C=mounting.C)
    again = RunGeometry("run", 0, 0, t, x, *local.interpolate(t), nodes, C=mounting.C)
    for name in ("p_origin", "p_offset", "R_nav", "seg", "alpha"):
        assert np.array_equal(getattr(kept, name), getattr(again, name)), name
    assert kept.R_nav.dtype == np.float32 and kept.p_offset.dtype == np.float32
    assert np.abs(kept.p_nav - local.interpolate(t)[0]).max() < 1e-4


def test_local_equation_equals_the_ecef_equation(scene) -> None:
    """x_e = p_e + R_ne R_bn (R_bs x_s + a), evaluated independently at the trajectory epochs."""
    traj, frame, local, mounting = scene
    idx = np.arange(0, len(traj), 7)
    t = traj.time[idx]
    x_s = _scanner_points(len(idx), seed=2)

    R_bs = rpy_to_matrix(*np.radians([0.12, -0.08, 0.31])) @ C_VZ
    x_b = x_s @ R_bs.T + np.array([0.21, -0.01, -0.35])
    R_bn = rpy_to_matrix(traj.roll[idx], traj.pitch[idx], traj.heading[idx])
    R_ne = R_ecef_ned(traj.lat[idx], traj.lon[idx])
    p_e = geodetic_to_ecef(traj.lat[idx], traj.lon[idx], traj.height[idx])
    x_e = p_e + np.einsum("nij,njk,nk->ni", R_ne, R_bn, x_b)

    got = frame.local_to_ecef(georeference(x_s, t, local, mounting))
    assert np.abs(got - x_e).max() < 1e-4


def test_pure_yaw_boresight_turns_about_body_z() -> None:
    x_s = np.array([[10.0, 0.0, 0.0], [3.0, 4.0, -2.0]])
    yawed = Mounting.from_degrees([0, 0, 0], np.eye(3), [0.0, 0.0, 90.0])
    np.testing.assert_allclose(yawed.scanner_to_body(x_s), [[0.0, 10.0, 0.0], [-4.0, 3.0, -2.0]],
                               atol=1e-12)
    small = Mounting.from_degrees([0, 0, 0], C_VZ, [0.0, 0.0, 0.5])
    nominal = Mounting.from_degrees([0, 0, 0], C_VZ, [0.0, 0.0, 0.0])
    x_b0, x_b = nominal.scanner_to_body(x_s), small.scanner_to_body(x_s)
    np.testing.assert_allclose(x_b, x_b0 @ rot_z(np.radians(0.5)).T, atol=1e-12)
    np.testing.assert_allclose(x_b[:, 2], x_b0[:, 2], atol=1e-12)  # z untouched


def test_pure_yaw_boresight_through_georeferencing() -> None:
    """Level vehicle heading north: body y is east, so a 90 deg yaw puts a forward point east."""
    t = np.array([0.0, 1.0, 2.0])
    p = np.zeros((3, 3))
    R_local_ned = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    local = LocalTrajectory(t, p, np.repeat(R_local_ned[None], 3, axis=0))
    mounting = Mounting.from_degrees([0, 0, 0], np.eye(3), [0.0, 0.0, 90.0])
    out = georeference(np.array([[10.0, 0.0, 0.0]]), np.array([1.0]), local, mounting)
    np.testing.assert_allclose(out, [[10.0, 0.0, 0.0]], atol=1e-12)  # 10 m east


@pytest.mark.parametrize("where", ["before", "after", "gap"])
def test_shots_outside_the_trajectory_are_refused(scene, where: str) -> None:
    traj, frame, local, mounting = scene
    x_s = _scanner_points(3)
    if where == "gap":
        keep = np.ones(len(traj), bool)
        keep[4000:4100] = False  # a 1 s dropout in a 100 Hz trajectory
        local = traj.select(keep).in_frame(frame)
        t = np.array([traj.time[10], traj.time[4050], traj.time[5000]])
    else:
        edge = local.time[0] - 0.01 if where == "before" else local.time[-1] + 0.01
        t = np.array([local.time[10], local.time[20], edge])
    with pytest.raises(GeoreferenceError, match="gap" if where == "gap" else "outside"):
        georeference(x_s, t, local, mounting, source="run_1.las")
    with pytest.raises(GeoreferenceError, match="run_1.las"):
        ungeoreference(x_s, t, local, mounting, source="run_1.las")


def test_slerp_at_the_midpoint() -> None:
    R0 = rpy_to_matrix(0.3, -0.2, 1.1)
    omega = np.array([0.2, -0.1, 0.4])
    R1 = R0 @ so3_exp(omega)
    local = LocalTrajectory(np.array([10.0, 11.0]), np.array([[0.0, 0.0, 0.0], [2.0, -4.0, 6.0]]),
                            np.stack([R0, R1]))
    p, R = local.interpolate(np.array([10.5, 10.25]))
    np.testing.assert_allclose(p, [[1.0, -2.0, 3.0], [0.5, -1.0, 1.5]], atol=1e-12)
    np.testing.assert_allclose(R[0], R0 @ so3_exp(omega / 2), atol=1e-12)
    np.testing.assert_allclose(R[1], R0 @ so3_exp(omega / 4), atol=1e-12)



def test_interpolation_is_the_exponential_map_along_each_step() -> None:
    """Each epoch step's slerp, formed once per step, gives R_k Exp(alpha Log(R_k^T R_k+1)) at
    every shot of the step, across steps whose quaternions flip sign (the shortest arc) and a
    step without rotation (the linear weights)."""
    rng = np.random.default_rng(8)
    n = 40
    omega = rng.normal(0, 0.05, (n - 1, 3))
    omega[7] = 0.0
    R = [rpy_to_matrix(0.3, -0.2, 1.1)]
    for w in omega:
        R.append(R[-1] @ so3_exp(w))
    time = np.arange(n) * 0.005
    local = LocalTrajectory(time, rng.normal(0, 10, (n, 3)), np.stack(R))
    local.q_local_body[1::2] *= -1.0  # the same rotations: every other step is the long arc
    t = np.sort(rng.uniform(time[0], time[-1], 500))
    _, R_t = local.interpolate(t)
    k = np.clip(np.searchsorted(time, t, side="right") - 1, 0, n - 2)
    alpha = (t - time[k]) / (time[k + 1] - time[k])
    expected = np.stack(R)[k] @ so3_exp(alpha[:, None] * omega[k])
    np.testing.assert_allclose(R_t, expected, rtol=0, atol=1e-12)


def test_rotate_vectors_is_the_exponential_map_at_every_angle():
    """The series branch (below 0.01 rad) and the closed form both equal Exp(theta) v from the
    rotation matrix, to 1e-12 relative, from 1e-9 rad to 3 rad and across the switch."""
    from graphcal.model import rotate_vectors

    rng = np.random.default_rng(5)
    axis = rng.normal(size=(400, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.r_[np.geomspace(1e-9, 3.0, 390), 0.01 * (1 + np.linspace(-1e-6, 1e-6, 10))]
    theta = axis * angle[:, None]
    v = rng.normal(0, 30, (400, 3))
    expected = np.einsum("nij,nj->ni", so3_exp(theta), v)
    np.testing.assert_allclose(rotate_vectors(theta, v), expected, rtol=0, atol=1e-12 * 30 * 3)


@pytest.mark.parametrize("by_index", [False, True])
def test_georeference_run_is_the_model_equation_shot_by_shot(scene, monkeypatch, by_index):
    """georeference_run, chunk by chunk and coordinate by coordinate, equals the model equation
    x = p_nav + d + Exp(theta) R_nav (R_bore C x_s + a) written per shot with rotation matrices,
    the clock term included (p_nav - dt v, R_nav - dt [w]x R_nav), over many chunks."""
    import graphcal.model as model
    from graphcal.model import Estimate, georeference_run, interpolate_nodes

    monkeypatch.setattr(model, "GEOREFERENCE_CHUNK", 1000)
    _, _, local, mounting = scene
    rng = np.random.default_rng(6)
    t = np.sort(rng.uniform(local.time[0], local.time[-1], 5_500))
    x_s = _scanner_points(len(t), seed=6)
    v_nav, w_nav = rng.normal(0, 10, (len(t), 3)), rng.normal(0, 0.3, (len(t), 3))
    nodes = np.linspace(local.time[0], local.time[-1], 23)
    geom = RunGeometry("run", 0, 0, t, x_s, *local.interpolate(t), nodes, C=mounting.C,
                       rates=(v_nav, w_nav))
    est = Estimate(np.radians([[0.3, -0.2, 1.1]]), np.array([[0.4, -0.1, 0.2]]),
                   [np.c_[rng.normal(0, 3e-4, (23, 3)), rng.normal(0, 0.05, (23, 3))]],
                   np.array([0.004]))
    index = rng.permutation(len(t))[:3_100] if by_index else np.arange(len(t))
    got = georeference_run(geom, est, index if by_index else None)

    theta, d = interpolate_nodes(est.nodes[0], geom.seg[index], geom.alpha[index])
    R_bore = rpy_to_matrix(*est.boresight_rpy[0])
    y = np.einsum("nij,nj->ni", geom.R_nav[index].astype(np.float64),
                  x_s[index] @ (R_bore @ mounting.C).T + est.lever_arm[0])
    dt = est.time_offset[0]
    wf, vf = geom.w_nav[index].astype(np.float64), geom.v_nav[index].astype(np.float64)
    expected = (geom.p_nav[index] + d + np.einsum("nij,nj->ni", so3_exp(theta), y)
                - dt * (vf + np.cross(wf, y)))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)


def test_served_within_is_coverage_at_every_shift() -> None:
    """A time is served within a margin exactly when the trajectory covers it at every shift
    of the margin (sampled finer than any gap), across the ends and two gaps (405 and 65 ms)."""
    rng = np.random.default_rng(3)
    time = np.cumsum(np.r_[0.0, np.full(2000, 0.005)])
    time[700:] += 0.4
    time[1500:] += 0.06
    local = LocalTrajectory(time, rng.normal(size=(len(time), 3)),
                            np.repeat(rpy_to_matrix(0.1, 0.2, 0.3)[None], len(time), 0))
    t = rng.uniform(time[0] - 0.3, time[-1] + 0.3, 50_000)
    margin = 0.1
    sampled = np.ones(len(t), bool)
    for shift in np.linspace(-margin, margin, 41):
        sampled &= local.coverage(t + shift).inside
    served = local.served_within(t, margin)
    assert np.array_equal(served, sampled)
    assert 0.5 < served.mean() < 0.95
