"""Plane patches: voxel cells of one run's points, a PCA plane per cell, kept when flat enough.

The seed (RiPROCESS) works on quadtree cells; a mobile drive's facades are vertical, so graphcal
uses a 3D voxel grid shared by all runs (the same cell of two runs holds the same piece of surface,
which is what makes matching a join on the cell key). Everything is vectorised: one sort of the
points by cell, per-cell sums with ``np.add.reduceat``, a batched ``eigh`` of the covariances.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from graphcal.config import PatchConfig

Array = NDArray[np.float64]

_KEY_BITS = 21  # 2**21 cells per axis: 2,097 km at 1 m cells; keys pack into one int64
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_UP = 2  # the vertical axis of the local frame


def cell_keys(p_local: Array, cell_size: float) -> NDArray[np.int64]:
    """One int64 key per point: its voxel cell (ix, iy, iz) packed into 63 bits."""
    key = np.zeros(len(p_local), np.int64)
    for axis, shift in enumerate((2 * _KEY_BITS, _KEY_BITS, 0)):  # an (N,) temporary at a time
        ijk = np.floor(p_local[:, axis] / cell_size).astype(np.int64)
        ijk += _KEY_OFFSET
        key |= ijk << shift
    return key


def cell_centres(key: NDArray[np.int64], cell_size: float) -> Array:
    """(M, 3) local ENU centres of the voxel cells ``key`` (inverse of :func:`cell_keys`)."""
    mask = (1 << _KEY_BITS) - 1
    ijk = np.stack([(key >> (2 * _KEY_BITS)) & mask, (key >> _KEY_BITS) & mask, key & mask], -1)
    return (ijk - _KEY_OFFSET + 0.5) * cell_size


@dataclass
class Patches:
    """The plane patches of one run (M patches), local ENU metres.

    Attributes
    ----------
    run : index of the run the patches come from.
    key : (M,) int64 voxel cell key.
    centroid : (M, 3) centre of gravity of the patch points.
    normal : (M, 3) unit normal (smallest eigenvector), sign fixed so it points towards the
        scanner's side is NOT assumed; consumers orient pairs themselves.
    rms : (M,) RMS distance of the points from the plane, m.
    size : (M,) extent of the patch (2 x sqrt of the largest eigenvalue), m.
    flatness : (M,) sqrt(lambda_min / lambda_mid).
    count : (M,) points in the patch.
    t_min, t_max : (M,) time span of the points, GPS s of week.
    sample : (M, S) indices into the run's point arrays of the points carried into the factors.
    sample_mask : (M, S) which entries of ``sample`` are real (patches with fewer than S points).
    """

    run: int
    key: NDArray[np.int64]
    centroid: Array
    normal: Array
    rms: Array
    size: Array
    flatness: Array
    count: NDArray[np.int64]
    t_min: Array
    t_max: Array
    sample: NDArray[np.int64]
    sample_mask: NDArray[np.bool_]

    def __len__(self) -> int:
        return len(self.key)

    def subset(self, index: NDArray[np.int64], run: int | None = None) -> Patches:
        """The patches ``index`` (of run ``run``, this one's by default)."""
        return Patches(self.run if run is None else run,
                       *(getattr(self, f)[index] for f in PATCH_ARRAYS))

    @staticmethod
    def concat(parts: list[Patches], run: int) -> Patches:
        """The patches of ``parts`` one after the other, as patches of run ``run``."""
        return Patches(run, *(np.concatenate([getattr(p, f) for p in parts])
                              for f in PATCH_ARRAYS))


PATCH_ARRAYS = tuple(f.name for f in fields(Patches) if f.name != "run")  # one row a patch


def extract_patches(p_local: Array, t: Array, cfg: PatchConfig, run: int = 0) -> Patches:
    """Plane patches of one run's points.

    A horizontal plane that lies close to a cell face is cut in two there, each half's centroid
    pulled into its cell (a bias of the very quantity the adjustment observes). It is dropped,
    or with ``[patches] level_shifted_grid`` taken from a second grid instead, shifted half a
    cell up, where it lies in the middle of a cell. Dropped, a flat street whose ground lies
    near a face has no ground patches: simulated with no grade, the ground on a face, one run
    kept 1 level patch of 701 at the final estimate; with weak-GNSS nodes of 0.25 s the runs
    ended 0.9-2.3 cm off in height, 0.4-0.5 with the shifted grid. A patch's key is the primary
    grid's cell of its centroid (for a primary patch the cell of its points), so patches of
    both grids match each other. Vertical planes near a face are dropped either way: shifting
    along x and y as well was measured worse on the 42-drive matrix (21 against 25 drives
    passing, the yaw RMS 21.9 against 19.2 mdeg); the vertical shift alone 25 against 25. It
    is off by default: it took the bench outage's along-track correction away (0.33 of the
    navigation's error against 0.14), which the ground's grade had carried.

    Parameters
    ----------
    p_local : (N, 3) float64 points, local ENU metres (georeferenced with the current estimate).
    t : (N,) shot times, GPS seconds of week.
    cfg : thresholds (cell size, minimum points, RMS, flatness, extent ratio, sample size).
    run : index of the run, stored in the result.
    """
    p_local = np.asarray(p_local, np.float64)
    t = np.asarray(t, np.float64)
    primary, cut = _cell_patches(p_local, t, cfg, run, find_cut=cfg.level_shifted_grid)
    if len(cut) == 0:
        return primary
    shifted, _ = _cell_patches(p_local[cut], t[cut], cfg, run, shift_up=True)
    shifted.sample = cut[shifted.sample]
    shifted.key = cell_keys(shifted.centroid, cfg.cell_size_m)
    # only the planes the primary grid cut in two: the others it has, or rejected on merit
    was_cut = ((np.argmax(np.abs(shifted.normal), axis=1) == _UP)
               & (_face_distance(shifted.centroid, _UP, cfg.cell_size_m) < cfg.face_margin_m))
    joined = Patches.concat([primary, shifted.subset(np.flatnonzero(was_cut))], run)
    # one patch a cell and run (the tiles find patches by key), primary first, in key order
    _, first = np.unique(joined.key, return_index=True)
    return joined.subset(first)


def _face_distance(centroid: Array, axis: NDArray[np.int64] | int, cell_size: float) -> Array:
    """Distance of each centroid from the nearest primary cell face across ``axis``, m."""
    x = np.take_along_axis(centroid, np.broadcast_to(np.asarray(axis), (len(centroid),))[:, None],
                           1)[:, 0] / cell_size
    return np.minimum(x - np.floor(x), np.ceil(x) - x) * cell_size


def _cell_patches(p_local: Array, t: Array, cfg: PatchConfig, run: int, shift_up: bool = False,
                  find_cut: bool = False) -> tuple[Patches, NDArray[np.int64]]:
    """The patches of one grid (the primary, or shifted half a cell up) and, for the primary,
    every point of the cells that a shifted cell around a cut one needs: of each cell whose
    horizontal plane lies within the face margin of a face, and of the cells below and above
    it, sparse ones included (a shifted cell missing the tail beyond the face would be biased
    by the very truncation it is there to avoid)."""
    shift = np.array([0.0, 0.0, 0.5 * cfg.cell_size_m if shift_up else 0.0])
    keys = cell_keys(p_local - shift if shift_up else p_local, cfg.cell_size_m)
    order = np.argsort(keys, kind="stable")
    keys_sorted = keys[order]
    del keys
    starts = np.flatnonzero(np.r_[True, keys_sorted[1:] != keys_sorted[:-1]])
    counts = np.diff(np.r_[starts, len(keys_sorted)])
    enough = counts >= cfg.min_points
    members = np.repeat(enough, counts)  # of the sorted points: those of the kept cells
    starts, counts = starts[enough], counts[enough]
    if len(starts) == 0:
        return empty_patches(run, cfg.sample_points), np.zeros(0, np.int64)

    # Centre each cell's points on the cell's first point before summing, for precision.
    idx_sorted = order[members]
    del members
    q = p_local[idx_sorted]
    seg = starts_in_members(counts)
    anchor = q[seg]
    for axis in range(3):  # an (N,) temporary at a time
        q[:, axis] -= np.repeat(anchor[:, axis], counts)
    s1 = np.add.reduceat(q, seg, axis=0)
    s2 = np.empty((len(seg), 3, 3))
    for a in range(3):  # the six distinct second moments, one (N,) product at a time
        for b in range(a, 3):
            s2[:, a, b] = s2[:, b, a] = np.add.reduceat(q[:, a] * q[:, b], seg)
    n = counts[:, None].astype(np.float64)
    mean = s1 / n
    cov = s2 / n[:, :, None] - mean[:, :, None] * mean[:, None, :]
    evals, evecs = np.linalg.eigh(cov)
    evals = np.maximum(evals, 0.0)
    l0, l1, l2 = evals[:, 0], evals[:, 1], evals[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        flatness = np.sqrt(l0 / l1)
        extent_ratio = np.sqrt(l1 / l2)
    rms = np.sqrt(l0)
    centroid = anchor + mean
    dominant = np.argmax(np.abs(evecs[:, :, 0]), axis=1)
    face_distance = _face_distance(centroid - shift, dominant, cfg.cell_size_m)
    axis_aligned = np.abs(np.take_along_axis(evecs[:, :, 0], dominant[:, None], 1)[:, 0]) > 0.8
    cut = axis_aligned & (face_distance < cfg.face_margin_m)
    keep = (
        ~cut
        & (rms <= cfg.max_rms_m)
        & (flatness <= cfg.max_flatness)
        & (extent_ratio >= cfg.min_extent_ratio)
        & np.isfinite(flatness)
    )
    cut_points = np.zeros(0, np.int64)
    cut_keys = keys_sorted[starts][cut & (dominant == _UP)]
    if find_cut and len(cut_keys):
        # z is the key's lowest bits: the cells below and above are key -1 and +1
        around = np.unique((cut_keys[:, None] + np.arange(-1, 2)).ravel())
        lo = np.searchsorted(keys_sorted, around, side="left")
        hi = np.searchsorted(keys_sorted, around, side="right")
        cut_points = _members(order, lo, hi - lo)
    t_sorted = t[idx_sorted]
    t_min = np.minimum.reduceat(t_sorted, seg)
    t_max = np.maximum.reduceat(t_sorted, seg)

    S = cfg.sample_points
    j = np.arange(S)[None, :]
    c = counts[:, None]
    offset = np.where(c >= S, (j * c) // S, j)
    mask = j < c
    pos = seg[:, None] + np.minimum(offset, c - 1)
    sample = idx_sorted[pos]

    sel = np.flatnonzero(keep)
    return Patches(
        run=run,
        key=keys_sorted[starts][sel],
        centroid=centroid[sel],
        normal=evecs[sel, :, 0],
        rms=rms[sel],
        size=2.0 * np.sqrt(l2[sel]),
        flatness=flatness[sel],
        count=counts[sel].astype(np.int64),
        t_min=t_min[sel],
        t_max=t_max[sel],
        sample=sample[sel],
        sample_mask=np.broadcast_to(mask, sample.shape)[sel].copy(),
    ), cut_points


def starts_in_members(counts: NDArray[np.int64]) -> NDArray[np.int64]:
    """Start offset of each cell within the concatenated members of the kept cells."""
    return np.r_[0, np.cumsum(counts)[:-1]].astype(np.int64)


def _members(order: NDArray[np.int64], starts: NDArray[np.int64],
             counts: NDArray[np.int64]) -> NDArray[np.int64]:
    """Point indices of the kept cells, cell after cell (vectorised ragged gather)."""
    total = int(counts.sum())
    cell_start_in_members = starts_in_members(counts)
    within = np.arange(total) - np.repeat(cell_start_in_members, counts)
    return order[np.repeat(starts, counts) + within]


def empty_patches(run: int, S: int) -> Patches:
    """No patches (of run ``run``, S sample slots)."""
    z = np.zeros((0, 3))
    e = np.zeros(0)
    return Patches(run, np.zeros(0, np.int64), z, z.copy(), e, e.copy(), e.copy(),
                   np.zeros(0, np.int64), e.copy(), e.copy(), np.zeros((0, S), np.int64),
                   np.zeros((0, S), bool))
