"""Rotation helpers, vectorised over leading dimensions.

Conventions (../shared/CONVENTIONS.md): right-handed elementary rotations, and the roll/pitch/yaw
(or roll/pitch/heading) triple composes as ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``. Angles are in
radians unless a name ends in ``_deg``. Quaternions are ``(w, x, y, z)``, scalar first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

_SMALL_ANGLE = 1e-8


def rot_x(angle: ArrayLike) -> Array:
    """Elementary rotation about x; ``angle`` of shape (...) gives (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [
            np.stack([one, zero, zero], -1),
            np.stack([zero, c, -s], -1),
            np.stack([zero, s, c], -1),
        ],
        -2,
    )


def rot_y(angle: ArrayLike) -> Array:
    """Elementary rotation about y; ``angle`` of shape (...) gives (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [
            np.stack([c, zero, s], -1),
            np.stack([zero, one, zero], -1),
            np.stack([-s, zero, c], -1),
        ],
        -2,
    )


def rot_z(angle: ArrayLike) -> Array:
    """Elementary rotation about z; ``angle`` of shape (...) gives (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [
            np.stack([c, -s, zero], -1),
            np.stack([s, c, zero], -1),
            np.stack([zero, zero, one], -1),
        ],
        -2,
    )


def rpy_to_matrix(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Array:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)``, shapes broadcast to (..., 3, 3)."""
    roll, pitch, yaw = np.broadcast_arrays(
        np.asarray(roll, np.float64), np.asarray(pitch, np.float64), np.asarray(yaw, np.float64)
    )
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty(roll.shape + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def matrix_to_rpy(R: ArrayLike) -> Array:
    """Inverse of :func:`rpy_to_matrix`: (..., 3, 3) to (..., 3) roll, pitch, yaw."""
    R = np.asarray(R, dtype=np.float64)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)


def rpy_jacobians(rpy: ArrayLike) -> tuple[Array, Array, Array]:
    """Partial derivatives of ``Rz(y) Ry(p) Rx(r)`` with respect to r, p and y (each 3x3)."""
    r, p, y = np.asarray(rpy, dtype=np.float64)
    Rx, Ry, Rz = rot_x(r), rot_y(p), rot_z(y)
    gx = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64)
    gy = np.array([[0, 0, 1], [0, 0, 0], [-1, 0, 0]], dtype=np.float64)
    gz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 0]], dtype=np.float64)
    return Rz @ Ry @ Rx @ gx, Rz @ Ry @ gy @ Rx, Rz @ gz @ Ry @ Rx


def skew(v: ArrayLike) -> Array:
    """Cross-product matrix: (..., 3) to (..., 3, 3) with ``skew(a) @ b == cross(a, b)``."""
    v = np.asarray(v, dtype=np.float64)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def so3_exp(omega: ArrayLike) -> Array:
    """Rodrigues' formula: rotation vectors (..., 3) to matrices (..., 3, 3)."""
    omega = np.asarray(omega, dtype=np.float64)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = skew(omega)
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: ArrayLike) -> Array:
    """Rotation matrices (..., 3, 3) to rotation vectors (..., 3), angles below pi."""
    R = np.asarray(R, dtype=np.float64)
    cos_theta = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos_theta)[..., None]
    w = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    factor = np.where(small, 0.5 + theta**2 / 12.0, safe / (2.0 * np.sin(safe)))
    return factor * w


def so3_left_jacobian(omega: ArrayLike) -> Array:
    """Left Jacobian of SO(3): ``d/d omega [exp(omega) v] = -skew(exp(omega) v) @ J_l(omega)``."""
    omega = np.asarray(omega, dtype=np.float64)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = skew(omega)
    small = theta < 1e-5
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    return np.eye(3) + a * K + b * (K @ K)


def matrix_to_quaternion(R: ArrayLike) -> Array:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4), (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # Four candidate forms; pick per element the one with the largest (best-conditioned) divisor.
    qs = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, R[..., 2, 1] - R[..., 1, 2],
                      R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22,
                      R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0],
                      1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0],
                      R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )
    diag = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                     1 - m00 - m11 + m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(qs, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: ArrayLike) -> Array:
    """Unit quaternions (..., 4), (w, x, y, z), to rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quaternion_slerp(q0: ArrayLike, q1: ArrayLike, alpha: ArrayLike) -> Array:
    """Spherical linear interpolation between quaternions (N, 4) at fractions ``alpha`` (N,)."""
    return SlerpPairs.of(q0, q1).at(Ellipsis, alpha)


@dataclass(frozen=True)
class SlerpPairs:
    """Slerp between the quaternions q0[k] and q1[k] of K pairs (..., 4), with what it needs of
    each pair formed once: the shortest arc's end q1 and the angle. A trajectory interpolated at
    many shots per epoch step then forms per shot only the weights (the same numbers to the bit
    as forming it all per shot)."""

    q0: Array
    q1: Array
    theta: Array  # (..., 1)
    sin_theta: Array  # (..., 1), 1 where the angle is below 1e-10 rad
    near: NDArray[np.bool_]  # (..., 1), the angle below 1e-10 rad: linear weights

    @classmethod
    def of(cls, q0: ArrayLike, q1: ArrayLike) -> SlerpPairs:
        q0 = np.asarray(q0, dtype=np.float64)
        q1 = np.asarray(q1, dtype=np.float64)
        dot = np.sum(q0 * q1, axis=-1, keepdims=True)
        q1 = np.where(dot < 0, -q1, q1)  # shortest arc
        dot = np.abs(dot)
        theta = np.arccos(np.clip(dot, -1.0, 1.0))
        near = theta < 1e-10
        return cls(q0, q1, theta, np.where(near, 1.0, np.sin(theta)), near)

    def at(self, pair, alpha: ArrayLike) -> Array:
        """Unit quaternions between the pairs ``pair`` (an index into the K pairs, or Ellipsis
        for all) at fractions ``alpha``."""
        alpha = np.asarray(alpha, dtype=np.float64)[..., None]
        theta, sin_theta, near = self.theta[pair], self.sin_theta[pair], self.near[pair]
        w0 = np.where(near, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / sin_theta)
        w1 = np.where(near, alpha, np.sin(alpha * theta) / sin_theta)
        q = w0 * self.q0[pair] + w1 * self.q1[pair]
        return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rotate_by(R: Array, v: Array) -> Array:
    """R_n v_n for rotations R (N, 3, 3), float32 or float64, and vectors v (N, 3) float64.

    Column by column in float64: 2.3x faster than einsum, which first casts a float32 R whole.
    """
    out = R[:, :, 0] * v[:, 0:1]
    out += R[:, :, 1] * v[:, 1:2]
    out += R[:, :, 2] * v[:, 2:3]
    return out
