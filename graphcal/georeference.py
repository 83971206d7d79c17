"""Scanner mounting and the direct georeferencing equation, both directions.

    x_b = R_body_scanner x_s + a_b,   R_body_scanner = R_bore(roll, pitch, yaw) C
    x_l = p_l(t) + R_local_body(t) x_b

with R_bore = Rz(yaw) Ry(pitch) Rx(roll) and R_local_body(t) = R_local_ned(t) R_ned_body(t), which is
the ECEF equation of ../shared/CONVENTIONS.md rotated once into the local ENU frame. float64
throughout; points are processed in chunks so memory stays bounded for long drives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from graphcal.errors import ConfigError
from graphcal.rotations import rotate_by, rpy_to_matrix
from graphcal.trajectory import LocalTrajectory, ShotNavigation

Array = NDArray[np.float64]

CHUNK = 65_536  # small chunks: large temporaries cost more in allocation than they save


@dataclass(frozen=True)
class Mounting:
    """How a scanner sits on the IMU.

    Attributes
    ----------
    lever_arm : (3,) IMU origin to scanner origin, body frame, metres.
    C : (3, 3) nominal axis rotation scanner -> body (orthonormal, det +1).
    boresight_rpy : (3,) boresight roll, pitch, yaw about the body axes, RADIANS.
    """

    lever_arm: Array
    C: Array
    boresight_rpy: Array

    @classmethod
    def from_degrees(cls, lever_arm_m: ArrayLike, rotation: ArrayLike,
                     boresight_rpy_deg: ArrayLike, *, name: str = "scanner") -> Mounting:
        C = np.asarray(rotation, np.float64).reshape(3, 3)
        if not np.allclose(C @ C.T, np.eye(3), atol=1e-6) or np.linalg.det(C) < 0.999:
            raise ConfigError(f"scanner {name!r}: rotation must be orthonormal with det +1 "
                              f"(got det {np.linalg.det(C):.4f})")
        return cls(np.asarray(lever_arm_m, np.float64).reshape(3), C,
                   np.radians(np.asarray(boresight_rpy_deg, np.float64).reshape(3)))

    @property
    def boresight_rpy_deg(self) -> Array:
        return np.degrees(self.boresight_rpy)

    @property
    def R_body_scanner(self) -> Array:
        return rpy_to_matrix(*self.boresight_rpy) @ self.C

    def with_boresight(self, rpy_rad: ArrayLike, lever_arm: ArrayLike | None = None) -> Mounting:
        return Mounting(self.lever_arm if lever_arm is None else np.asarray(lever_arm, np.float64),
                        self.C, np.asarray(rpy_rad, np.float64))

    def scanner_to_body(self, x_scanner: Array) -> Array:
        """(N, 3) scanner-frame points to the body frame."""
        return x_scanner @ self.R_body_scanner.T + self.lever_arm

    def body_to_scanner(self, x_body: Array) -> Array:
        """(N, 3) body-frame points to the scanner frame."""
        return (x_body - self.lever_arm) @ self.R_body_scanner


def georeference(x_scanner: Array, t: Array, trajectory: LocalTrajectory, mounting: Mounting,
                 *, source: str = "points") -> Array:
    """Scanner-frame points (N, 3) shot at times t (N,) to local ENU (N, 3) metres."""
    x_scanner = np.asarray(x_scanner, np.float64)
    trajectory.check_coverage(t, source=source)
    out = np.empty_like(x_scanner)
    for s in range(0, len(t), CHUNK):
        sl = slice(s, s + CHUNK)
        p, R = trajectory.interpolate(t[sl], check=False)  # checked above
        x_body = mounting.scanner_to_body(x_scanner[sl])
        out[sl] = p + rotate_by(R, x_body)
    return out


def ungeoreference(p_local: Array, t: Array, trajectory: LocalTrajectory, mounting: Mounting,
                   *, source: str = "points") -> Array:
    """Local ENU points (N, 3) shot at times t (N,) back to the scanner frame (N, 3)."""
    return _ungeoreference(p_local, t, trajectory, mounting, source, None)


def ungeoreference_keeping_navigation(p_local: Array, t: Array, trajectory: LocalTrajectory,
                                      mounting: Mounting, *, source: str = "points"
                                      ) -> tuple[Array, ShotNavigation]:
    """:func:`ungeoreference`, and the navigation it interpolated at each shot (float32, see
    :class:`graphcal.trajectory.ShotNavigation`) for the adjustment's geometry."""
    n = len(t)
    p_nav, R_nav = np.empty((n, 3)), np.empty((n, 3, 3), np.float32)
    x = ungeoreference_into(p_local, t, trajectory, mounting, p_nav, R_nav, source=source)
    return x, ShotNavigation.of(p_nav, R_nav)


def ungeoreference_into(p_local: Array, t: Array, trajectory: LocalTrajectory,
                        mounting: Mounting, p_nav: Array, R_nav: NDArray[np.float32], *,
                        source: str = "points") -> Array:
    """:func:`ungeoreference`, writing the navigation at each shot into ``p_nav`` (N, 3) and
    ``R_nav`` (N, 3, 3) (views of a run's arrays, e.g. of a graphcal.store file)."""
    return _ungeoreference(p_local, t, trajectory, mounting, source, (p_nav, R_nav))


def _ungeoreference(p_local: Array, t: Array, trajectory: LocalTrajectory, mounting: Mounting,
                    source: str, keep: tuple[Array, NDArray[np.float32]] | None) -> Array:
    """The scanner points; with ``keep`` its two arrays take the navigation at each shot."""
    p_local = np.asarray(p_local, np.float64)
    trajectory.check_coverage(t, source=source)
    out = np.empty_like(p_local)
    for s in range(0, len(t), CHUNK):
        sl = slice(s, s + CHUNK)
        p, R = trajectory.interpolate(t[sl], check=False)  # checked above
        x_body = np.einsum("nji,nj->ni", R, p_local[sl] - p)
        out[sl] = mounting.body_to_scanner(x_body)
        if keep is not None:
            keep[0][sl], keep[1][sl] = p, R
    return out
