"""Correspondences: pairs of plane patches of different runs that see the same piece of surface.

Patches of all runs live on one voxel grid, so candidates are patches in the same cell or in the
cells beside it along the patch normal (a sorted join, vectorised). A pair is kept when the centroids are within the search radius, the
normals agree within the angle tolerance, and the distance along the normal is within the maximum
normal distance (the seed's 1 m / 5 deg / 1 m). Recomputed at every outer iteration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from graphcal.config import MatchingConfig
from graphcal.patches import _KEY_BITS, Patches

Array = NDArray[np.float64]


@dataclass
class Correspondences:
    """M patch pairs; ``a``/``b`` index into the concatenated patches of all runs.

    run_a, run_b : (M,) run indices (run_a != run_b); patch_a, patch_b : (M,) index of the patch
    within its run's :class:`Patches`; normal : (M, 3) the pair's mean unit normal (n_a + n_b)/2
    with n_b oriented like n_a; residual : (M,) the seed's symmetric distance
    ((P_b - P_a) . n_a + (P_b - P_a) . n_b) / 2 at the patches' current centroids, metres.
    """

    run_a: NDArray[np.int64]
    patch_a: NDArray[np.int64]
    run_b: NDArray[np.int64]
    patch_b: NDArray[np.int64]
    normal: Array
    residual: Array
    priority: NDArray[np.uint64] | None = None  # (M,) a hash of the pair's cells and runs

    def __len__(self) -> int:
        return len(self.run_a)

    def subset(self, keep: NDArray[np.bool_] | NDArray[np.int64]) -> Correspondences:
        """The correspondences selected by a mask or index array."""
        return Correspondences(self.run_a[keep], self.patch_a[keep], self.run_b[keep],
                               self.patch_b[keep], self.normal[keep], self.residual[keep],
                               None if self.priority is None else self.priority[keep])

    def thinned(self, most: int, rng_seed: int = 0) -> Correspondences:
        """At most ``most`` of them, in their original order.

        The ``most`` of lowest priority (a hash of the pair's cells): the same pieces of surface
        from one re-association to the next, so the thinning adds no noise of its own to the
        iterations. Without priorities, a uniform random subset.
        """
        if len(self) <= most:
            return self
        if self.priority is not None:
            return self.subset(np.sort(np.argpartition(self.priority, most - 1)[:most]))
        return self.subset(np.sort(np.random.default_rng(rng_seed).choice(
            len(self), most, replace=False)))


def symmetric_distance(c_a: Array, n_a: Array, c_b: Array, n_b: Array) -> Array:
    """The seed's observation ((P2 - P1).n1 + (P2 - P1).n2) / 2, with n_b oriented like n_a."""
    sign = np.sign(np.sum(n_a * n_b, axis=1))
    sign[sign == 0] = 1.0
    d = c_b - c_a
    return 0.5 * (np.sum(d * n_a, axis=1) + np.sum(d * n_b * sign[:, None], axis=1))


def match_patches(patches: list[Patches], cfg: MatchingConfig, *,
                  allowed: NDArray[np.bool_] | None = None,
                  rng_seed: int = 0, thin: bool = True) -> Correspondences:
    """All acceptable pairs of patches of different runs in the same cell, thinned evenly.

    Parameters
    ----------
    patches : one :class:`Patches` per run (``patches[i].run == i``).
    cfg : search radius, angle tolerance, maximum normal distance, most correspondences.
    allowed : optional (R, R) boolean matrix of run pairs that may be matched (e.g. only pairs
        that involve a scanner being calibrated against a reference).
    """
    run = np.concatenate([np.full(len(p), i, np.int64) for i, p in enumerate(patches)])
    local = np.concatenate([np.arange(len(p), dtype=np.int64) for p in patches])
    key = np.concatenate([p.key for p in patches])
    centroid = np.concatenate([p.centroid for p in patches])
    normal = np.concatenate([p.normal for p in patches])
    if len(key) == 0:
        return _empty()

    # Probe each patch's own cell and the two cells beside it along its normal's dominant axis:
    # a run displaced by decimetres (weak GNSS) puts the same surface in the next cell.
    order = np.argsort(key, kind="stable")
    key_s = key[order]
    axis = np.argmax(np.abs(normal), axis=1)
    step = np.left_shift(np.int64(1), (2 - axis) * _KEY_BITS)
    first, second = [], []
    for offset in (-1, 0, 1):
        probe = key + offset * step
        lo = np.searchsorted(key_s, probe, side="left")
        hi = np.searchsorted(key_s, probe, side="right")
        n = hi - lo
        src = np.repeat(np.arange(len(key)), n)
        within = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        dst = order[np.repeat(lo, n) + within]
        keep_pair = run[src] < run[dst]
        first.append(src[keep_pair])
        second.append(dst[keep_pair])
    ia, ib = np.concatenate(first), np.concatenate(second)
    if len(ia) == 0:
        return _empty()
    pair = np.unique(ia * len(key) + ib)
    ia, ib = pair // len(key), pair % len(key)

    keep = run[ia] != run[ib]
    if allowed is not None:
        keep &= allowed[run[ia], run[ib]]
    ia, ib = ia[keep], ib[keep]
    n_a, n_b = normal[ia], normal[ib]
    cos = np.abs(np.sum(n_a * n_b, axis=1))
    d = centroid[ib] - centroid[ia]
    residual = symmetric_distance(centroid[ia], n_a, centroid[ib], n_b)
    keep = (
        (cos >= np.cos(np.radians(cfg.angle_tolerance_deg)))
        & (np.linalg.norm(d, axis=1) <= cfg.search_radius_m)
        & (np.abs(residual) <= cfg.max_normal_distance_m)
    )
    ia, ib, residual = ia[keep], ib[keep], residual[keep]
    sign = np.sign(np.sum(normal[ia] * normal[ib], axis=1))
    sign[sign == 0] = 1.0
    mean_normal = 0.5 * (normal[ia] + normal[ib] * sign[:, None])
    corr = Correspondences(run[ia], local[ia], run[ib], local[ib], mean_normal, residual,
                           pair_priority(key[ia], key[ib], run[ia], run[ib]))
    return corr.thinned(cfg.max_correspondences, rng_seed) if thin else corr


def pair_priority(key_a: NDArray[np.int64], key_b: NDArray[np.int64], run_a: NDArray[np.int64],
                  run_b: NDArray[np.int64]) -> NDArray[np.uint64]:
    """The thinning priority of pairs: a hash of their two cells and runs (order-free)."""
    runs = _mix(run_a * 1024 + run_b)
    return _mix(key_a.astype(np.uint64) ^ _mix(key_b.astype(np.uint64) ^ runs))


def _mix(x: NDArray[np.int64]) -> NDArray[np.uint64]:
    """The splitmix64 finaliser: well-spread 64-bit hashes of integers, vectorised."""
    z = x.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _empty() -> Correspondences:
    z = np.zeros(0, np.int64)
    return Correspondences(z, z.copy(), z.copy(), z.copy(), np.zeros((0, 3)), np.zeros(0))
