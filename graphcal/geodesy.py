"""Geodesy: WGS84 geodetic <-> ECEF <-> local ENU, per-epoch NED rotations, point CRSs.

Every CRS and geodetic conversion goes through pyproj; transformers are built once per pair of CRSs
and cached. What is computed here by hand is only the rotation between ECEF and a local-level frame
at a given latitude and longitude, which is exact trigonometry, not projection maths.

Frames (../shared/CONVENTIONS.md): e = ECEF (EPSG:4978), geodetic = EPSG:4979 (lat, lon,
ellipsoidal height), n = NED at a position, l = ENU tangent to the ellipsoid at a project origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from graphcal.errors import ConfigError, GeoreferenceError

Array = NDArray[np.float64]

ECEF = "EPSG:4978"
GEODETIC = "EPSG:4979"

# NED axes expressed in ENU, and back: the same matrix (it is its own inverse).
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@lru_cache(maxsize=64)
def transformer(source: str, target: str) -> Transformer:
    """A cached pyproj transformer, x/y in (lon, lat) / (easting, northing) order."""
    return Transformer.from_crs(source, target, always_xy=True)


def geodetic_to_ecef(lat_rad: ArrayLike, lon_rad: ArrayLike, h_m: ArrayLike) -> Array:
    """WGS84 latitude, longitude (rad) and ellipsoidal height (m) to ECEF (N, 3) metres."""
    x, y, z = transformer(GEODETIC, ECEF).transform(
        np.asarray(lon_rad, np.float64), np.asarray(lat_rad, np.float64),
        np.asarray(h_m, np.float64), radians=True,
    )
    return np.stack(np.broadcast_arrays(x, y, z), -1)


def ecef_to_geodetic(x_ecef: ArrayLike) -> tuple[Array, Array, Array]:
    """ECEF (N, 3) metres to WGS84 latitude, longitude (rad) and ellipsoidal height (m)."""
    x_ecef = np.asarray(x_ecef, np.float64)
    lon, lat, h = transformer(ECEF, GEODETIC).transform(
        x_ecef[..., 0], x_ecef[..., 1], x_ecef[..., 2], radians=True
    )
    return np.asarray(lat), np.asarray(lon), np.asarray(h)


def R_ecef_ned(lat_rad: ArrayLike, lon_rad: ArrayLike) -> Array:
    """Rotation NED -> ECEF at each latitude/longitude: columns are north, east, down. (..., 3, 3)."""
    lat = np.asarray(lat_rad, np.float64)
    lon = np.asarray(lon_rad, np.float64)
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    R = np.empty(np.broadcast(lat, lon).shape + (3, 3))
    R[..., :, 0] = np.stack(np.broadcast_arrays(-sl * co, -sl * so, cl), -1)
    R[..., :, 1] = np.stack(np.broadcast_arrays(-so, co, np.zeros_like(co)), -1)
    R[..., :, 2] = np.stack(np.broadcast_arrays(-cl * co, -cl * so, -sl), -1)
    return R


def R_ecef_enu(lat_rad: ArrayLike, lon_rad: ArrayLike) -> Array:
    """Rotation ENU -> ECEF at each latitude/longitude: columns are east, north, up. (..., 3, 3)."""
    return R_ecef_ned(lat_rad, lon_rad) @ R_ENU_NED


@dataclass(frozen=True)
class LocalFrame:
    """East-North-Up Cartesian frame tangent to WGS84 at an origin; all estimation happens here.

    Parameters
    ----------
    lat_rad, lon_rad, h_m
        Geodetic origin (WGS84, radians and ellipsoidal metres).
    """

    lat_rad: float
    lon_rad: float
    h_m: float
    origin_ecef: Array = field(init=False, repr=False)
    R_ecef_local: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "origin_ecef", geodetic_to_ecef(self.lat_rad, self.lon_rad, self.h_m).reshape(3)
        )
        object.__setattr__(self, "R_ecef_local", R_ecef_enu(self.lat_rad, self.lon_rad))

    @classmethod
    def at_ecef(cls, x_ecef: ArrayLike) -> LocalFrame:
        """A frame whose origin is the geodetic position of one ECEF point (3,)."""
        lat, lon, h = ecef_to_geodetic(np.asarray(x_ecef, np.float64).reshape(1, 3))
        return cls(float(lat[0]), float(lon[0]), float(h[0]))

    def ecef_to_local(self, x_ecef: ArrayLike) -> Array:
        """ECEF (N, 3) to local ENU (N, 3) metres."""
        return (np.asarray(x_ecef, np.float64) - self.origin_ecef) @ self.R_ecef_local

    def local_to_ecef(self, p_local: ArrayLike) -> Array:
        """Local ENU (N, 3) to ECEF (N, 3) metres."""
        return np.asarray(p_local, np.float64) @ self.R_ecef_local.T + self.origin_ecef

    def geodetic_to_local(self, lat_rad: ArrayLike, lon_rad: ArrayLike, h_m: ArrayLike) -> Array:
        """WGS84 geodetic (rad, rad, m) to local ENU (N, 3) metres."""
        return self.ecef_to_local(geodetic_to_ecef(lat_rad, lon_rad, h_m))

    def local_to_geodetic(self, p_local: ArrayLike) -> tuple[Array, Array, Array]:
        """Local ENU (N, 3) metres to WGS84 latitude, longitude (rad) and ellipsoidal height (m)."""
        return ecef_to_geodetic(self.local_to_ecef(p_local))

    def R_local_ned(self, lat_rad: ArrayLike, lon_rad: ArrayLike) -> Array:
        """Rotation from the NED frame at each position to this local frame, (N, 3, 3)."""
        return self.R_ecef_local.T @ R_ecef_ned(lat_rad, lon_rad)


def parse_crs(crs: str | CRS, *, source: str) -> CRS:
    """Parse a CRS given by a user (EPSG code, WKT, PROJ string); ``source`` names where it came from."""
    try:
        return crs if isinstance(crs, CRS) else CRS.from_user_input(crs)
    except CRSError as exc:
        raise ConfigError(f"{source}: cannot read CRS {str(crs)[:60]!r} ({exc}); "
                          "give an EPSG code such as 'EPSG:32633'") from None


@dataclass(frozen=True)
class PointCrs:
    """The CRS of point coordinates (projected, geographic or geocentric; heights ellipsoidal).

    Converts between that CRS and a :class:`LocalFrame` through ECEF with cached pyproj
    transformers, and checks that coordinates are possible for it.
    """

    crs: CRS

    @property
    def name(self) -> str:
        return self.crs.to_string()

    def to_ecef(self, x: ArrayLike, y: ArrayLike, z: ArrayLike, *, source: str = "points") -> Array:
        """Coordinates in this CRS (heights ellipsoidal) to ECEF (N, 3); ``source`` names the file."""
        x, y, z = (np.asarray(v, np.float64) for v in (x, y, z))
        self.check(x, y, z, source=source)
        if self.crs.is_geocentric:
            return np.stack([x, y, z], -1)
        X, Y, Z = transformer(self.crs.to_wkt(), ECEF).transform(x, y, z)
        out = np.stack([X, Y, Z], -1)
        if not np.all(np.isfinite(out)):
            raise GeoreferenceError(
                f"{source}: coordinates cannot be converted from {self.name}; "
                "check that the CRS record or [frame] crs matches the data"
            )
        return out

    def from_ecef(self, x_ecef: ArrayLike) -> Array:
        """ECEF (N, 3) to coordinates (N, 3) in this CRS."""
        x_ecef = np.asarray(x_ecef, np.float64)
        if self.crs.is_geocentric:
            return x_ecef.copy()
        X, Y, Z = transformer(ECEF, self.crs.to_wkt()).transform(
            x_ecef[:, 0], x_ecef[:, 1], x_ecef[:, 2]
        )
        return np.stack([X, Y, Z], -1)

    def check(self, x: Array, y: Array, z: Array, *, source: str) -> None:
        """Refuse coordinates that cannot belong to this CRS (e.g. metres labelled as degrees)."""
        if x.size == 0:
            return
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(np.isfinite(z))):
            raise GeoreferenceError(f"{source}: coordinates contain NaN or infinity")
        hint = "fix the file's CRS record or set [frame] crs in the project file"
        if self.crs.is_geographic:
            if np.abs(x).max() > 180.0 or np.abs(y).max() > 90.0:
                raise GeoreferenceError(
                    f"{source}: coordinates up to ({np.abs(x).max():.6g}, {np.abs(y).max():.6g}) "
                    f"cannot be degrees of the geographic CRS {self.name}; {hint}"
                )
        elif self.crs.is_geocentric:
            r = np.sqrt(x * x + y * y + z * z)
            if r.min() < 6.2e6 or r.max() > 6.5e6:
                raise GeoreferenceError(
                    f"{source}: coordinates are not near the Earth's surface in the geocentric "
                    f"CRS {self.name} (radius {r.min():.6g} m); {hint}"
                )
        else:
            if np.abs(x).max() > 5e7 or np.abs(y).max() > 5e7:
                raise GeoreferenceError(
                    f"{source}: coordinates up to {max(np.abs(x).max(), np.abs(y).max()):.6g} "
                    f"are impossible for the projected CRS {self.name}; {hint}"
                )
        if np.abs(z).max() > 1e5:
            raise GeoreferenceError(
                f"{source}: heights up to {np.abs(z).max():.6g} m are impossible for {self.name}; "
                f"{hint}"
            )
