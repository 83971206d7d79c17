"""The estimation model: trajectory corrections, boresight, and georeferencing with them.

A run's trajectory correction lives at nodes every ``node_interval`` seconds. Each node holds a
6-vector ``[theta, d]``: a small rotation vector theta (local ENU, radians) applied on the left of
the navigation attitude, and a translation d (local ENU, metres) added to the IMU position. At a
shot time the correction is interpolated linearly between its two nodes, which for rotations is
interpolation in the exponential coordinates around the navigation solution (the corrections are
far below a degree, where this and slerp between corrected poses agree to 1e-12 rad):

    x_local = p_nav(t) + d(t) + Exp(theta(t)) R_nav(t) (R_bore(rpy) C x_scanner + a)

Why vectors and not Pose3 nodes: the priors are then exact Gaussians in the frame the navigation
accuracy is stated in (NED position RMS, roll/pitch/heading RMS), between-factors are linear, and
rotation about the IMU (not the local origin, kilometres away) keeps attitude and position
decoupled.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from graphcal.rotations import rpy_to_matrix
from graphcal.store import is_mapped, mapped_dict, restored_dict
from graphcal.trajectory import ShotNavigation

Array = NDArray[np.float64]
Columns = Sequence[Array]  # the coordinates of N vectors, three (N,) arrays


# Below this squared angle (0.01 rad) the series of sin(x)/x and (1 - cos x)/x^2 to x^4 is exact
# to double precision (the next terms are x^6/5040 and x^6/40320).
_SERIES_ANGLE2 = 1e-4


def rotate_vectors(theta: Array, v: Array) -> Array:
    """Exp(theta) v for rotation vectors theta (N, 3) and vectors v (N, 3), without matrices
    (Rodrigues, :func:`rotate_columns`)."""
    return np.stack(rotate_columns(theta.T, v.T), axis=1)


def rotate_columns(theta: Columns, v: Columns) -> list[Array]:
    """Exp(theta) v given as their three coordinates, each an (N,) array.

    Rodrigues: v + a theta x v + b theta x (theta x v). Trajectory corrections are far below
    0.01 rad, where a and b come from their series (no square root, sine or cosine: 5x faster
    on 2.4 M points); larger angles take the closed form. Coordinate arrays rather than (N, 3)
    rows: every product is of contiguous arrays (the row form's columns are strided), 2.7x
    faster at the georeferencing's chunk size.
    """
    t0, t1, t2 = theta
    angle2 = t0 * t0 + t1 * t1 + t2 * t2
    a = 1.0 - angle2 / 6.0 + angle2**2 / 120.0
    b = 0.5 - angle2 / 24.0 + angle2**2 / 720.0
    large = np.flatnonzero(angle2 >= _SERIES_ANGLE2)
    if len(large):
        angle = np.sqrt(angle2[large])
        a[large] = np.sin(angle) / angle
        b[large] = (1.0 - np.cos(angle)) / angle2[large]
    c = _cross_columns(theta, v)
    out = _cross_columns(theta, c)
    for i in range(3):
        out[i] *= b
        c[i] *= a
        out[i] += c[i]
        out[i] += v[i]
    return out


def _cross_columns(a: Columns, b: Columns) -> list[Array]:
    """a x b of vectors given as their three coordinates."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def node_times_for(t_min: float, t_max: float, interval: float) -> Array:
    """Evenly spaced node times covering [t_min, t_max], at most ``interval`` apart, at least 2."""
    span = max(t_max - t_min, 1e-6)
    k = max(int(np.ceil(span / interval)), 1)
    return np.linspace(t_min, t_max, k + 1)


def _itself(array: NDArray) -> NDArray:
    return array


class RunGeometry:
    """What one run contributes that does not change during the adjustment.

    Attributes
    ----------
    name, group, scanner : the run's name, the index of its node group in an :class:`Estimate`
    (runs that overlap in time, e.g. two scanners on one drive, share one group of nodes: one
    trajectory) and the index of its scanner.
    t : (N,) shot times.  u : (N, 3) scanner points rotated by the nominal C (``C x_scanner``).
    p_nav : (N, 3) navigation IMU position at each shot (local ENU).
    R_nav : (N, 3, 3) float32, navigation body-to-local rotation at each shot.
    node_times : (K,) times of the correction nodes.  seg : (N,) index k of the node before each
    shot (int32).  alpha : (N,) fraction of the way from node k to node k + 1.

    v_nav, w_nav : (N, 3) float32 or None: the navigation's velocity (m/s) and angular rate
    (rad/s, dR_nav/dt = [w_nav]x R_nav), both local ENU, at each shot. A run whose scanner's
    clock offset is a variable carries them: the offset's estimate ``Estimate.time_offset`` is
    the change dt from the offset this geometry was built at, and a shot stamped t then sits at
    the navigation of t - dt earlier, p_nav - dt v_nav and (I - dt [w_nav]x) R_nav to first
    order: for dt = 2 ms in the spinning demo's U-turn, points land within 2 % of their move
    from the geometry rebuilt at the new offset (the rates are constant over each epoch step of
    the trajectory), so graphcal.spinning.calibrate rebuilds it once a solve moves dt beyond
    1 ms.

    Given the nominal ``C``, ``u`` is taken as the scanner points themselves: the run keeps that
    array (the drive's, not a copy) and forms C x where it is used. The navigation positions are
    kept as float32 offsets from the run's mean position (within 0.03 mm for a run 1 km long);
    ``p_nav``, ``u`` and their ``*_at(index)`` forms give them back in float64.
    """

    def __init__(self, name: str, group: int, scanner: int, t: Array, u: Array, p_nav: Array,
                 R_nav: Array, node_times: Array, C: Array | None = None,
                 rates: tuple[Array, Array] | None = None) -> None:
        # The per-shot rotation is the largest array of a drive: float32, as ShotNavigation
        # says. Every product with it is taken with a float64 operand (points, weights).
        self._init(name, group, scanner, t, u, ShotNavigation.of(p_nav, R_nav), node_times, C,
                   rates)

    @classmethod
    def from_navigation(cls, name: str, group: int, scanner: int, t: Array, u: Array,
                        navigation: ShotNavigation, node_times: Array, C: Array | None = None,
                        keep: Callable[[NDArray], NDArray] = _itself) -> RunGeometry:
        """A run whose navigation at each shot is at hand (kept from un-georeferencing): its
        arrays are taken, not copied; ``keep`` stores the node indices and fractions made here
        (graphcal.store.ShotStore.keep)."""
        out = cls.__new__(cls)
        out._init(name, group, scanner, t, u, navigation, node_times, C, None, keep)
        return out

    def _init(self, name: str, group: int, scanner: int, t: Array, u: Array,
              navigation: ShotNavigation, node_times: Array, C: Array | None,
              rates: tuple[Array, Array] | None,
              keep: Callable[[NDArray], NDArray] = _itself) -> None:
        self.name, self.group, self.scanner = name, group, scanner
        self.t = t
        # not np.asarray: it would make a view of a store's memory map that pickles its data
        self.x = u if isinstance(u, np.ndarray) and u.dtype == np.float64 else \
            np.asarray(u, np.float64)
        self.C = None if C is None else np.asarray(C, np.float64)
        self.p_origin, self.p_offset, self.R_nav = (navigation.origin, navigation.offset,
                                                    navigation.R)
        self.node_times = node_times
        seg, alpha = node_segments(self.node_times, self.t)
        self.seg, self.alpha = keep(seg.astype(np.int32)), keep(alpha)
        self.v_nav = self.w_nav = None
        if rates is not None:
            self.v_nav, self.w_nav = (np.asarray(a, np.float32) for a in rates)

    def __len__(self) -> int:
        return len(self.t)

    # A run whose shots are memory-mapped (graphcal.store) pickles as its files' names: a tile
    # sent to a Dask worker on this machine maps the same files instead of copying its shots.
    def __getstate__(self) -> dict:
        return mapped_dict(self.__dict__)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(restored_dict(state))

    @property
    def mapped(self) -> bool:
        """Whether the shots are memory-mapped files of a store (not arrays of this process)."""
        return is_mapped(self.x) and is_mapped(self.R_nav)

    @property
    def u(self) -> Array:
        return self.u_at(slice(None))

    @property
    def p_nav(self) -> Array:
        return self.p_nav_at(slice(None))

    def u_at(self, index) -> Array:
        """C x_scanner of the shots ``index`` (a slice or an index array)."""
        return self.x[index] if self.C is None else self.x[index] @ self.C.T

    def p_nav_at(self, index) -> Array:
        return self.p_origin + self.p_offset[index]

    def body_points(self, R_bore: Array, index) -> Array:
        """R_bore C x_scanner of the shots ``index``, one product."""
        M = R_bore if self.C is None else R_bore @ self.C
        return self.x[index] @ M.T

    def subset(self, index: NDArray[np.int64]) -> RunGeometry:
        """The run's shots ``index`` as a run of its own (the same nodes)."""
        out = RunGeometry.__new__(RunGeometry)
        out.name, out.group, out.scanner = self.name, self.group, self.scanner
        out.t, out.x, out.C, out.p_origin = self.t[index], self.x[index], self.C, self.p_origin
        out.p_offset, out.R_nav = self.p_offset[index], self.R_nav[index]
        out.node_times, out.seg, out.alpha = self.node_times, self.seg[index], self.alpha[index]
        out.v_nav = None if self.v_nav is None else self.v_nav[index]
        out.w_nav = None if self.w_nav is None else self.w_nav[index]
        return out


@dataclass
class Estimate:
    """The current values of every unknown.

    boresight_rpy : (S, 3) radians per scanner; lever_arm : (S, 3) metres per scanner;
    nodes : per node group, (K, 6) node corrections [theta (rad), d (m)], local ENU;
    time_offset : (S,) per scanner, the change of its clock offset (s) from the one its runs'
    geometry was built at (zero unless the offset is a variable; see :class:`RunGeometry`).
    """

    boresight_rpy: Array
    lever_arm: Array
    nodes: list[Array]
    time_offset: Array | None = None

    def __post_init__(self) -> None:
        if self.time_offset is None:
            self.time_offset = np.zeros(len(self.boresight_rpy))

    def copy(self) -> Estimate:
        return Estimate(self.boresight_rpy.copy(), self.lever_arm.copy(),
                        [n.copy() for n in self.nodes], self.time_offset.copy())


def node_segments(node_times: Array, t: Array) -> tuple[NDArray[np.int64], Array]:
    """Where times fall between nodes: the index k of the node before each time and the fraction
    alpha (0..1, clipped at the ends) of the way to node k + 1. node_times (K,) with K >= 2."""
    k = len(node_times)
    seg = np.clip(np.searchsorted(node_times, t, side="right") - 1, 0, k - 2)
    t0, t1 = node_times[seg], node_times[seg + 1]
    return seg, np.clip((t - t0) / (t1 - t0), 0.0, 1.0)


def interpolate_nodes(nodes: Array, seg: NDArray[np.int64], alpha: Array) -> tuple[Array, Array]:
    """theta (N, 3) and d (N, 3) between nodes seg and seg + 1 (see :func:`node_segments`).

    The one place node corrections are interpolated (with :func:`node_columns`, its
    coordinate form): the factors, the georeferencing, the corrected trajectory and the
    comparison with truth all go through it.
    """
    v = np.stack(node_columns(nodes, seg, alpha), axis=1)
    return v[:, :3], v[:, 3:]


def node_columns(nodes: Array, seg: NDArray[np.int64], alpha: Array) -> list[Array]:
    """:func:`interpolate_nodes` coordinate by coordinate: theta and d as six (N,) arrays, each
    a segment's start plus its slope times alpha (one gather of each)."""
    k = np.asarray(seg, np.intp)
    start, slope = nodes[:-1].T.copy(), np.diff(nodes, axis=0).T.copy()  # (6, K - 1)
    return [np.take(start[q], k) + np.take(slope[q], k) * alpha for q in range(6)]


# Shots georeferenced at a time: each coordinate of a chunk's temporaries (256 kB) stays in the
# processor's cache. Measured on the demo's runs: 26 ms a run of 360 k shots at 16-64 k, 56 ms at
# 256 k; a long run's temporaries stay a few MB.
GEOREFERENCE_CHUNK = 1 << 15


def georeference_run(geom: RunGeometry, est: Estimate, index: NDArray[np.int64] | None = None
                     ) -> Array:
    """Local ENU points (N, 3) of a run (or of the shots ``index``) under an estimate."""
    n = len(geom) if index is None else len(index)
    out = np.empty((n, 3))
    for start in range(0, n, GEOREFERENCE_CHUNK):
        part = slice(start, min(start + GEOREFERENCE_CHUNK, n))
        _georeference(geom, est, part if index is None else index[part], out[part])
    return out


def _georeference(geom: RunGeometry, est: Estimate, sl: slice | NDArray[np.int64],
                  out: Array) -> None:
    """The shots ``sl`` into ``out`` (n, 3), coordinate by coordinate (:func:`rotate_columns`)."""
    R_bore = rpy_to_matrix(*est.boresight_rpy[geom.scanner])
    M = R_bore if geom.C is None else R_bore @ geom.C
    x = M @ geom.x[sl].T  # (3, n): the body points but the lever arm
    x += est.lever_arm[geom.scanner][:, None]
    R = geom.R_nav[sl]
    y = [R[:, i, 0] * x[0] for i in range(3)]  # R_nav x_body
    for i in range(3):
        y[i] += R[:, i, 1] * x[1]
        y[i] += R[:, i, 2] * x[2]
    node = node_columns(est.nodes[geom.group], geom.seg[sl], geom.alpha[sl])  # theta, d
    turned = rotate_columns(node[:3], y)
    offset = geom.p_offset[sl]
    for i in range(3):
        column = geom.p_origin[i] + offset[:, i]
        column += node[3 + i]
        column += turned[i]
        out[:, i] = column
    dt = float(est.time_offset[geom.scanner])
    if dt != 0.0 and geom.v_nav is not None:  # the navigation dt earlier (first order)
        w = geom.w_nav[sl]
        out -= dt * (geom.v_nav[sl] + np.stack(_cross_columns(w.T.astype(np.float64), y), 1))
