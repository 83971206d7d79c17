"""Cross-section geometry: the facade a before/after section goes through, and the slab's points.

Pure numpy (no rerun, no matplotlib): the pipeline chooses the section (:func:`densest_facade`),
the rerun bridge and the docs figure draw it (the seed's Figure 8).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


class SectionPlane(NamedTuple):
    """A vertical cross-section plane chosen across a facade.

    origin (3,) local ENU metres, a point on the plane (the facade area's centroid); normal (3,)
    unit, horizontal, the plane's normal (along the facade); facade_normal (3,) unit, horizontal,
    the facade's normal (the section's along axis); n_points the points of the facade area.
    """

    origin: Array
    normal: Array
    facade_normal: Array
    n_points: int


def thin_evenly(n: int, max_points: int) -> NDArray[np.intp]:
    """Indices of at most ``max_points`` of ``n`` items, spread evenly (all of them when n fits)."""
    if max_points <= 0 or n == 0:
        return np.zeros(0, dtype=np.intp)
    if n <= max_points:
        return np.arange(n, dtype=np.intp)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.intp))


def horizontal_unit(normal: ArrayLike) -> Array:
    n = np.asarray(normal, dtype=np.float64).reshape(3).copy()
    n[2] = 0.0
    norm = float(np.linalg.norm(n))
    if norm < 1e-9:
        raise ValueError("the section normal must have a horizontal component")
    return n / norm


def section_coordinates(points: ArrayLike, origin: ArrayLike, normal: ArrayLike) -> Array:
    """Coordinates in a vertical section plane: along-section horizontal distance and height.

    The along axis is u = z x n (horizontal, in the plane); height is the local ENU up
    coordinate itself, so heights in the section match heights in the 3D view.

    Parameters
    ----------
    points : (N, 3) float64, local ENU metres.
    origin : (3,) a point on the plane, local ENU metres.
    normal : (3,) the plane's normal; only its horizontal part is used.

    Returns
    -------
    (N, 2) float64: distance along u from origin (m), height (m).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = horizontal_unit(normal)
    u = np.array([-n[1], n[0], 0.0])
    d = p - np.asarray(origin, dtype=np.float64).reshape(3)
    return np.column_stack([d @ u, p[:, 2]])


def select_cross_section(
    points: ArrayLike, origin: ArrayLike, normal: ArrayLike, width_m: float
) -> NDArray[np.bool_]:
    """Mask of the points within width_m / 2 of a vertical plane (the seed's 0.5 m section).

    Parameters
    ----------
    points : (N, 3) float64, local ENU metres.
    origin : (3,) a point on the plane, local ENU metres.
    normal : (3,) the plane's normal; only its horizontal part is used (the plane is vertical).
    width_m : full width of the slab, metres.

    Returns
    -------
    (N,) bool.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = horizontal_unit(normal)
    distance = (p - np.asarray(origin, dtype=np.float64).reshape(3)) @ n
    return np.abs(distance) <= 0.5 * float(width_m)


def densest_facade(
    centroids: ArrayLike,
    normals: ArrayLike,
    point_counts: ArrayLike,
    *,
    max_tilt_deg: float = 10.0,
    angle_tolerance_deg: float = 10.0,
    plane_tolerance_m: float = 0.3,
    radius_m: float = 5.0,
    max_candidates: int = 256,
) -> SectionPlane | None:
    """Choose a cross-section across the vertical facade area with the most points.

    Every vertical patch scores the points of the vertical patches that lie on its plane (normal
    within angle_tolerance_deg, centroid within plane_tolerance_m of the plane) and within
    radius_m of it horizontally; the best-scoring patch gives the section. The section plane is
    vertical, through the area's point-weighted centroid, with its normal along the facade, so
    the facade shows as a line profile in the section (the seed's Figure 8).

    Parameters
    ----------
    centroids : (M, 3) float64, local ENU metres.
    normals : (M, 3) float64, unit patch normals, local ENU.
    point_counts : (M,) points per patch.
    max_tilt_deg : largest angle of a vertical patch's normal from the horizontal.
    angle_tolerance_deg, plane_tolerance_m, radius_m : what counts as the same facade area.
    max_candidates : only this many of the most populated vertical patches are scored
        (keeps the cost at max_candidates x M).

    Returns
    -------
    SectionPlane, or None when there is no vertical patch.
    """
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(point_counts, dtype=np.float64).reshape(-1)
    n_h = n.copy()
    n_h[:, 2] = 0.0
    horizontal_norm = np.linalg.norm(n_h, axis=1)
    vertical = (np.abs(n[:, 2]) <= np.sin(np.radians(max_tilt_deg)) * np.linalg.norm(n, axis=1)) & (
        horizontal_norm > 1e-9
    )
    if not np.any(vertical):
        return None
    c, w = c[vertical], w[vertical]
    h = n_h[vertical] / horizontal_norm[vertical, None]
    candidates = np.argsort(-w, kind="stable")[:max_candidates]

    cos_tol = np.cos(np.radians(angle_tolerance_deg))

    def members(rows: NDArray[np.intp]) -> NDArray[np.bool_]:
        d = c[None, :, :] - c[rows, None, :]  # (k, M, 3)
        same_direction = np.abs(h[rows] @ h.T) >= cos_tol
        on_plane = np.abs(np.einsum("kmi,ki->km", d, h[rows])) <= plane_tolerance_m
        near = np.hypot(d[..., 0], d[..., 1]) <= radius_m
        return same_direction & on_plane & near

    # Score the candidates in blocks so the (k, M, 3) differences stay a few MB.
    block = max(1, 250_000 // max(len(c), 1))
    score = np.concatenate(
        [
            members(candidates[start : start + block]).astype(np.float64) @ w
            for start in range(0, len(candidates), block)
        ]
    )
    best = int(np.argmax(score))
    weights = members(candidates[best : best + 1])[0] * w
    origin = (weights @ c) / max(weights.sum(), 1e-12)
    facade_normal = h[candidates[best]]
    section_normal = np.array([-facade_normal[1], facade_normal[0], 0.0])
    return SectionPlane(origin, section_normal, facade_normal, int(round(score[best])))



def facade_of(patches: Sequence[object]) -> SectionPlane | None:
    """The section through the densest facade of a drive's plane patches (one Patches per run,
    each with centroid, normal and count); None when no patch is vertical."""
    if not patches:
        return None
    return densest_facade(np.concatenate([p.centroid for p in patches]),
                          np.concatenate([p.normal for p in patches]),
                          np.concatenate([p.count for p in patches]))
