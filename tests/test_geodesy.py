"""Geodesy: conversions, the NED rotation, and why one NED for a whole drive is not good enough."""

from __future__ import annotations

import numpy as np
import pytest

from graphcal.errors import ConfigError, GeoreferenceError
from graphcal.geodesy import (
    R_ecef_ned,
    LocalFrame,
    PointCrs,
    ecef_to_geodetic,
    geodetic_to_ecef,
    parse_crs,
    transformer,
)
from graphcal.georeference import Mounting, georeference
from graphcal.rotations import rpy_to_matrix
from graphcal.trajectory import Trajectory

RNG = np.random.default_rng(11)
LAT = np.radians(RNG.uniform(-85.0, 85.0, 2000))
LON = np.radians(RNG.uniform(-180.0, 180.0, 2000))
H = RNG.uniform(-100.0, 9000.0, 2000)


def test_geodetic_ecef_round_trip_sub_mm() -> None:
    x_e = geodetic_to_ecef(LAT, LON, H)
    lat, lon, h = ecef_to_geodetic(x_e)
    assert np.abs(lat - LAT).max() * 6.4e6 < 1e-4
    assert np.abs((lon - LON + np.pi) % (2 * np.pi) - np.pi).max() * 6.4e6 < 1e-4
    assert np.abs(h - H).max() < 1e-4
    np.testing.assert_allclose(np.linalg.norm(x_e, axis=1), 6.37e6, rtol=3e-3)


def test_ecef_local_round_trip_sub_mm() -> None:
    frame = LocalFrame(np.radians(52.3758), np.radians(20.9356), 111.5)
    p_local = RNG.uniform(-5000.0, 5000.0, (1000, 3))
    back = frame.ecef_to_local(frame.local_to_ecef(p_local))
    assert np.abs(back - p_local).max() < 1e-4
    lat, lon, h = frame.local_to_geodetic(p_local)
    assert np.abs(frame.geodetic_to_local(lat, lon, h) - p_local).max() < 1e-4
    np.testing.assert_allclose(frame.geodetic_to_local(frame.lat_rad, frame.lon_rad, frame.h_m),
                               [0.0, 0.0, 0.0], atol=1e-6)


def test_local_frame_up_is_the_ellipsoid_normal() -> None:
    frame = LocalFrame(np.radians(48.0), np.radians(11.0), 500.0)
    np.testing.assert_allclose(frame.geodetic_to_local(frame.lat_rad, frame.lon_rad, 600.0),
                               [0.0, 0.0, 100.0], atol=1e-6)


def test_R_ecef_ned_is_a_rotation() -> None:
    R = R_ecef_ned(LAT, LON)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)


def test_R_ecef_ned_matches_pyproj_finite_differences() -> None:
    lat, lon, h = LAT[:200], LON[:200], H[:200]
    d_ang, d_h = 1e-7, 0.1
    north = geodetic_to_ecef(lat + d_ang, lon, h) - geodetic_to_ecef(lat - d_ang, lon, h)
    east = geodetic_to_ecef(lat, lon + d_ang, h) - geodetic_to_ecef(lat, lon - d_ang, h)
    down = geodetic_to_ecef(lat, lon, h - d_h) - geodetic_to_ecef(lat, lon, h + d_h)
    R = R_ecef_ned(lat, lon)
    for k, axis in enumerate((north, east, down)):
        unit = axis / np.linalg.norm(axis, axis=1, keepdims=True)
        np.testing.assert_allclose(R[:, :, k], unit, atol=1e-8)


def test_point_crs_utm_round_trip_and_checks() -> None:
    utm = PointCrs(parse_crs("EPSG:32633", source="test"))
    xyz = np.column_stack([RNG.uniform(3e5, 7e5, 500), RNG.uniform(4e6, 6e6, 500),
                           RNG.uniform(0, 2000, 500)])
    x_e = utm.to_ecef(xyz[:, 0], xyz[:, 1], xyz[:, 2])
    assert np.abs(utm.from_ecef(x_e) - xyz).max() < 1e-4
    with pytest.raises(GeoreferenceError, match="projected"):
        utm.check(np.array([1e9]), np.array([0.0]), np.array([0.0]), source="f.las")
    geocentric = PointCrs(parse_crs("EPSG:4978", source="test"))
    with pytest.raises(GeoreferenceError, match="geocentric"):
        geocentric.check(xyz[:, 0], xyz[:, 1], xyz[:, 2], source="f.las")
    with pytest.raises(ConfigError, match="EPSG"):
        parse_crs("EPSG:not-a-code", source="[frame] crs")


# ------------------------------------------------------- the "one NED for the whole drive" shortcut


def _drive_east(length_m: float = 1000.0, lat_deg: float = 48.0):
    """A level drive due east along a parallel at 10 m/s, 10 Hz, heading east at every epoch."""
    lat0, lon0, h0 = np.radians(lat_deg), np.radians(11.0), 500.0
    n = int(length_m / 10.0 * 10) + 1
    t = 200_000.0 + np.arange(n) * 0.1
    frame = LocalFrame(lat0, lon0, h0)
    # the east distance along the parallel: radius of the parallel = N cos(lat) (+ h)
    a, e2 = 6378137.0, 6.69437999014e-3
    N = a / np.sqrt(1 - e2 * np.sin(lat0) ** 2)
    lon = lon0 + np.linspace(0.0, length_m, n) / ((N + h0) * np.cos(lat0))
    traj = Trajectory(time=t, lat=np.full(n, lat0), lon=lon, height=np.full(n, h0),
                      roll=np.zeros(n), pitch=np.zeros(n), heading=np.full(n, np.pi / 2))
    return traj, frame


def test_one_ned_for_the_whole_drive_is_wrong_by_millimetres_per_km() -> None:
    """Georeference a point 30 m to the right (south) for a 1 km drive east at 48 deg N.

    The NED frame turns by 1 km / (N cos lat) = 2.34e-4 rad about the Earth's axis over the drive;
    for a point 30 m south of the vehicle that is 30 m * 2.34e-4 * sin(48 deg) = 5.2 mm at the end
    (mostly a heading error: the meridians converge). graphcal's per-epoch path agrees with the
    rigorous ECEF equation within 0.1 mm.
    """
    traj, frame = _drive_east()
    mounting = Mounting.from_degrees([0.0, 0.0, 0.0], np.eye(3), [0.0, 0.0, 0.0])
    x_b = np.tile([0.0, 30.0, 0.0], (len(traj), 1))  # body y = right = south when heading east

    p_e = geodetic_to_ecef(traj.lat, traj.lon, traj.height)
    R_bn = traj.R_ned_body
    rigorous = p_e + np.einsum("nij,njk,nk->ni", R_ecef_ned(traj.lat, traj.lon), R_bn, x_b)
    one_ned = R_ecef_ned(traj.lat[0], traj.lon[0])
    shortcut = p_e + np.einsum("ij,njk,nk->ni", one_ned, R_bn, x_b)
    graphcal = frame.local_to_ecef(georeference(x_b, traj.time, traj.in_frame(frame), mounting))

    err_shortcut = np.linalg.norm(shortcut - rigorous, axis=1)
    assert np.abs(graphcal - rigorous).max() < 1e-4
    assert err_shortcut[0] < 1e-9
    assert 5.0e-3 < err_shortcut[-1] < 5.5e-3  # 5.2 mm after 1 km
    assert err_shortcut[len(traj) // 2] == pytest.approx(err_shortcut[-1] / 2, rel=0.01)

    # the far-range case of the same mistake: a point 300 m ahead is off by ~5 cm vertically
    ahead = np.tile([300.0, 0.0, 0.0], (len(traj), 1))
    rig = p_e + np.einsum("nij,njk,nk->ni", R_ecef_ned(traj.lat, traj.lon), R_bn, ahead)
    cut = p_e + np.einsum("ij,njk,nk->ni", one_ned, R_bn, ahead)
    up_e = -R_ecef_ned(traj.lat, traj.lon)[:, :, 2]
    dz = np.einsum("ni,ni->n", cut - rig, up_e)
    assert 0.045 < abs(dz[-1]) < 0.050


def test_transformers_are_cached() -> None:
    assert transformer("EPSG:4979", "EPSG:4978") is transformer("EPSG:4979", "EPSG:4978")


def test_rpy_matrix_composition_order() -> None:
    """Rz(h) Ry(p) Rx(r): a pure heading of 90 deg maps body x (forward) to NED east."""
    np.testing.assert_allclose(rpy_to_matrix(0.0, 0.0, np.pi / 2) @ [1.0, 0.0, 0.0], [0, 1, 0],
                               atol=1e-15)
