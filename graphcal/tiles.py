"""Tiles: the association (georeferencing, plane patches, matching) cut into squares of the local
frame and run on Dask, the same result as in one process.

    with TileEngine.start(cfg.tiles) as engine:     # a local cluster, or a running scheduler
        engine.load(runs, est, cell_m)              # plan_tiles: each tile to a worker as built
        patches, corr = engine.associate(est, cfg.patches, cfg.matching, allowed)

A tile owns the voxel cells whose centres lie in its square; it holds every shot that the
starting estimate put within ``halo_m`` of the square, so each cell it owns, and each cell next
to one (where a patch's partner may lie), is complete as long as the estimate has moved no shot
by more than ``halo_m - 1.5 cells``. Each worker reports the largest move; beyond that budget the
engine plans the tiles again from the current estimate and repeats the association.

Per tile: its shots georeferenced under the estimate, patches of every run, pairs between runs,
and of those the patches and pairs it owns (a pair belongs to the tile owning the cell of its
lower run's patch). Merged, they are the patches of each run in cell-key order and the pairs in
the order :func:`graphcal.matching.match_patches` gives them: the same arrays as the association
in one process, whatever the tiling.
"""

from __future__ import annotations

import functools
import logging
import os
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from graphcal import heap
from graphcal.config import MatchingConfig, PatchConfig, TileConfig
from graphcal.errors import ConfigError
from graphcal.matching import Correspondences, match_patches, pair_priority
from graphcal.model import Estimate, RunGeometry, georeference_run
from graphcal.patches import Patches, cell_centres, empty_patches, extract_patches

Array = NDArray[np.float64]

# A patch's partner lies in its own cell or the next one along its normal: a tile's halo must
# hold the owned cells (half a cell beyond the square) and their neighbours (one more).
HALO_CELLS = 1.5


@dataclass
class TileRun:
    """The shots of one run inside a tile: ``index`` into the run, their geometry, their plan.

    ``source`` is the tile's own copy of its shots, or, for a run whose shots are memory-mapped
    (graphcal.store), the whole run: then a tile holds file names and ``index`` only, and its
    shots are taken from the files each time they are used.
    """

    run: int
    index: NDArray[np.int64]
    source: RunGeometry
    planned_en: NDArray[np.float32]  # (n, 2) east, north under the plan's estimate

    @property
    def geometry(self) -> RunGeometry:
        return self.source.subset(self.index) if self.source.mapped else self.source


@dataclass
class Tile:
    """One square of the local frame: ``(ix, iy)`` of ``size_m``, and its runs' shots."""

    ix: int
    iy: int
    size_m: float
    cell_m: float
    halo_m: float
    runs: list[TileRun]

    @property
    def n_points(self) -> int:
        return sum(len(tr.index) for tr in self.runs)


@dataclass
class TileResult:
    """What one tile sends back: its owned patches and pairs, and the largest shot move."""

    patches: list[Patches]  # owned, per run of the tile (``Patches.run`` is the global run)
    run_a: NDArray[np.int64]
    key_a: NDArray[np.int64]
    run_b: NDArray[np.int64]
    key_b: NDArray[np.int64]
    normal: Array
    residual: Array
    max_move_m: float


class TilesMoved(RuntimeError):
    """The estimate moved shots beyond a tile's halo budget: the tiles must be planned again."""


def plan_tiles(runs: list[RunGeometry], est: Estimate, cfg: TileConfig, cell_m: float
               ) -> Iterator[Tile]:
    """Cut the runs' shots into tiles of ``cfg.size_m`` with ``cfg.halo_m`` around each.

    A shot is placed by its position under ``est``; it goes to its own tile and to each
    neighbour whose square is within the halo. Tiles without shots are left out. The tiles
    are made one at a time, so that each can go to a worker before the next is built.
    """
    size, halo = float(cfg.size_m), float(cfg.halo_m)
    if halo < (HALO_CELLS + 0.5) * cell_m:  # the project file's check, for direct callers
        raise ValueError(f"a halo of {halo:g} m is below two {cell_m:g} m cells")
    members: dict[tuple[int, int], list[TileRun]] = {}
    for r, geom in enumerate(runs):
        en = georeference_run(geom, est)[:, :2]
        ij = np.floor(en / size).astype(np.int64)
        frac = en - ij * size
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                near = np.ones(len(en), bool)
                for axis, d in ((0, dx), (1, dy)):
                    if d < 0:
                        near &= frac[:, axis] < halo
                    elif d > 0:
                        near &= frac[:, axis] > size - halo
                index = np.flatnonzero(near)
                if len(index) == 0:
                    continue
                tile_ij = ij[index] + np.array([dx, dy])
                key = tile_ij[:, 0] * (1 << 32) + tile_ij[:, 1]
                order = np.argsort(key, kind="stable")  # shots stay in run order within a tile
                key, index = key[order], index[order]
                starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
                for lo, hi in zip(starts, np.r_[starts[1:], len(key)]):
                    at = (int(tile_ij[order[lo], 0]), int(tile_ij[order[lo], 1]))
                    members.setdefault(at, []).append((r, index[lo:hi]))
    for (ix, iy), parts in sorted(members.items()):
        by_run: dict[int, list[NDArray[np.int64]]] = {}
        for r, index in parts:
            by_run.setdefault(r, []).append(index)
        tile_runs = []
        for r, pieces in sorted(by_run.items()):
            index = np.sort(np.concatenate(pieces))
            source = runs[r] if runs[r].mapped else runs[r].subset(index)
            tile_runs.append(TileRun(r, index, source, georeference_run(runs[r], est, index)
                                     [:, :2].astype(np.float32)))
        yield Tile(ix, iy, size, cell_m, halo, tile_runs)


@functools.cache
def _reuse_freed_memory() -> None:
    """Let glibc reuse freed arrays up to 32 MB in this (worker) process.

    Dask starts its workers with MALLOC_TRIM_THRESHOLD_ set, which fixes glibc's mmap threshold
    at 128 kB: every temporary array above it is mapped, faulted in and unmapped anew, and the
    association ran 2.3x slower on a worker than here (0.83 against 0.36 s for a 1.1 M-shot
    tile). 32 MB is the largest threshold glibc takes (and where its own adaptive one stops).
    """
    heap.mallopt(heap.M_MMAP_THRESHOLD, 32 * 1024 * 1024)


def associate_tile(tile: Tile, est: Estimate, patch_cfg: PatchConfig, match_cfg: MatchingConfig,
                   allowed: NDArray[np.bool_] | None) -> TileResult:
    """The owned patches and pairs of one tile under ``est`` (runs on a worker)."""
    _reuse_freed_memory()
    patches, max_move = [], 0.0
    for local, tr in enumerate(tile.runs):
        shots = tr.geometry
        p = georeference_run(shots, est)
        if len(p):
            max_move = max(max_move, float(np.max(np.abs(p[:, :2] - tr.planned_en))))
        patches.append(extract_patches(p, shots.t, patch_cfg, local))
        del shots
    if max_move > tile.halo_m - HALO_CELLS * tile.cell_m:
        raise TilesMoved(f"tile ({tile.ix}, {tile.iy}): shots moved {max_move:.2f} m")
    run_ids = np.array([tr.run for tr in tile.runs], np.int64)
    sub = None if allowed is None else allowed[np.ix_(run_ids, run_ids)]
    corr = match_patches(patches, match_cfg, allowed=sub, thin=False)
    key_a = np.array([], np.int64)
    if len(corr):
        key_a = _keys(patches, corr.run_a, corr.patch_a)
        mine = _owned(key_a, tile)
        corr = corr.subset(mine)
        key_a = key_a[mine]
    owned = []
    for local, (tr, pt) in enumerate(zip(tile.runs, patches)):
        keep = np.flatnonzero(_owned(pt.key, tile))
        pt = pt.subset(keep, tr.run)
        pt.sample = tr.index[pt.sample]  # shots of the tile -> shots of the run
        owned.append(pt)
    return TileResult(owned, run_ids[corr.run_a], key_a, run_ids[corr.run_b],
                      _keys(patches, corr.run_b, corr.patch_b), corr.normal, corr.residual,
                      max_move)


def _keys(patches: list[Patches], run: NDArray[np.int64], patch: NDArray[np.int64]
          ) -> NDArray[np.int64]:
    out = np.empty(len(run), np.int64)
    for r in np.unique(run):
        sel = run == r
        out[sel] = patches[r].key[patch[sel]]
    return out


def _owned(key: NDArray[np.int64], tile: Tile) -> NDArray[np.bool_]:
    ij = np.floor(cell_centres(key, tile.cell_m)[:, :2] / tile.size_m).astype(np.int64)
    return (ij[:, 0] == tile.ix) & (ij[:, 1] == tile.iy)


def merge_tiles(results: list[TileResult], n_runs: int, sample_points: int
                ) -> tuple[list[Patches], Correspondences]:
    """The patches of every run (cell-key order) and all pairs, as one process finds them."""
    patches = []
    for r in range(n_runs):
        parts = [pt for res in results for pt in res.patches if pt.run == r]
        if not parts:
            patches.append(empty_patches(r, sample_points))
            continue
        joined = Patches.concat(parts, r)
        patches.append(joined.subset(np.argsort(joined.key, kind="stable")))
    cat = {f: np.concatenate([getattr(res, f) for res in results])
           for f in ("run_a", "key_a", "run_b", "key_b", "residual")}
    normal = np.concatenate([res.normal for res in results]).reshape(-1, 3)
    patch_a = _find(patches, cat["run_a"], cat["key_a"])
    patch_b = _find(patches, cat["run_b"], cat["key_b"])
    offset = np.cumsum([0] + [len(p) for p in patches])
    order = np.lexsort((offset[cat["run_b"]] + patch_b, offset[cat["run_a"]] + patch_a))
    corr = Correspondences(cat["run_a"], patch_a, cat["run_b"], patch_b, normal,
                           cat["residual"],
                           pair_priority(cat["key_a"], cat["key_b"], cat["run_a"], cat["run_b"]))
    return patches, corr.subset(order)


def _find(patches: list[Patches], run: NDArray[np.int64], key: NDArray[np.int64]
          ) -> NDArray[np.int64]:
    out = np.empty(len(run), np.int64)
    for r in np.unique(run):
        sel = run == r
        out[sel] = np.searchsorted(patches[r].key, key[sel])
    return out


class TileEngine:
    """The association on tiles, on a Dask cluster (or in this process, for tests and tools).

    ``TileEngine.start(cfg)`` connects to ``cfg.scheduler`` when given, or starts a local
    cluster of ``cfg.workers`` processes (one per core by default); ``TileEngine(None, cfg)``
    runs the tiles one after the other here.
    """

    def __init__(self, client, cfg: TileConfig, cluster=None) -> None:
        self.client, self.cfg, self._cluster = client, cfg, cluster
        self.tiles: list[Tile] = []  # in this process only when it runs them itself
        self.sizes: list[int] = []  # shots of each tile
        self._futures: list | None = None
        self._runs: list[RunGeometry] | None = None
        self._cell_m = 0.0
        self.replans = 0

    @classmethod
    def start(cls, cfg: TileConfig) -> TileEngine:
        from distributed import Client, LocalCluster

        if cfg.scheduler:
            try:
                client = Client(cfg.scheduler, timeout="10s")
            except OSError as exc:
                raise ConfigError(f"[tiles] scheduler (or --scheduler) {cfg.scheduler}: cannot "
                                  f"connect ({exc}); "
                                  "start it with `dask scheduler` or leave it out for a local "
                                  "cluster") from None
            return cls(client, cfg)
        workers = cfg.workers or os.cpu_count() or 1
        # A task's error (a truncated file read on a worker) comes back here and is named in
        # one line; the workers' own log of it would print its traceback beside that line.
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.CRITICAL)
        return cls(Client(cluster), cfg, cluster)

    @property
    def where(self) -> str:
        """Where the tiles run, for the protocol: the scheduler or the local cluster."""
        if self.client is None:
            return "in this process"
        if self._cluster is None:
            return f"on the dask scheduler at {self.cfg.scheduler}"
        return f"on a local dask cluster of {len(self._cluster.workers)} processes"

    def load(self, runs: list[RunGeometry], est: Estimate, cell_m: float) -> None:
        """Plan the tiles under ``est`` and put their shots on the workers."""
        self._runs, self._cell_m = runs, cell_m
        mapped = [r for r in runs if r.mapped]
        if mapped:  # the tiles carry file names: the workers must see the files
            self.check_shared(str(Path(mapped[0].x.filename).parent))
        tiles = plan_tiles(runs, est, self.cfg, cell_m)
        if self.client is None:
            self.tiles = list(tiles)
            self.sizes = [t.n_points for t in self.tiles]
            return
        # Each tile goes to the worker with the fewest shots so far, as soon as it is built:
        # this process holds one tile at a time, and the workers get about equal shares.
        self.tiles, self.sizes, self._futures = [], [], []
        load = dict.fromkeys(self.client.scheduler_info()["workers"], 0)
        for tile in tiles:
            worker = min(load, key=load.get)
            self._futures.append(self.client.scatter(tile, workers=[worker]))
            load[worker] += tile.n_points
            self.sizes.append(tile.n_points)

    def check_shared(self, folder: str) -> None:
        """Refuse a shot store on disk that the workers cannot see (a cluster on other
        machines without a file system it shares with this one)."""
        if self.client is None or self._cluster is not None:  # here, or on this machine
            return
        probe = Path(folder) / f"probe-{uuid.uuid4().hex}"
        probe.touch()
        try:
            seen = self.client.run(os.path.exists, str(probe))
        finally:
            probe.unlink(missing_ok=True)
        blind = sum(not ok for ok in seen.values())
        if blind:
            raise ConfigError(f"[memory] scratch_dir {folder}: {blind} of the {len(seen)} dask "
                              f"workers at {self.cfg.scheduler} cannot see the shot store there; "
                              "give a folder on a file system they share, or shots = \"ram\"")

    def map(self, fn, items: list, *shared) -> list:
        """``fn(item, *shared)`` of every item on the workers (here without a cluster), in
        order; ``shared`` goes to each worker once."""
        if self.client is None:
            return [fn(item, *shared) for item in items]
        sent = [self.client.scatter(x, broadcast=True) for x in shared]
        return self.client.gather([self.client.submit(fn, item, *sent, pure=False)
                                   for item in items])

    def ensure(self, runs: list[RunGeometry], est: Estimate, cell_m: float) -> None:
        """Load ``runs`` unless they are the ones on the workers already."""
        if runs is not self._runs or cell_m != self._cell_m:
            self.load(runs, est, cell_m)

    def associate(self, est: Estimate, patch_cfg: PatchConfig, match_cfg: MatchingConfig,
                  allowed: NDArray[np.bool_] | None) -> tuple[list[Patches], Correspondences]:
        try:
            results = self._map(est, patch_cfg, match_cfg, allowed)
        except TilesMoved:
            self.replans += 1
            self.load(self._runs, est, self._cell_m)
            results = self._map(est, patch_cfg, match_cfg, allowed)
        return merge_tiles(results, len(self._runs), patch_cfg.sample_points)

    def _map(self, est, patch_cfg, match_cfg, allowed) -> list[TileResult]:
        if self.client is None:
            return [associate_tile(t, est, patch_cfg, match_cfg, allowed) for t in self.tiles]
        futures = [self.client.submit(associate_tile, f, est, patch_cfg, match_cfg, allowed,
                                      pure=False) for f in self._futures]
        return self.client.gather(futures)

    def summary(self) -> str:
        """One line for the protocol: how many tiles, how big, where they ran."""
        points = sum(self.sizes)
        own = sum(len(run) for run in self._runs or [])
        halo = f"{points / own - 1:.0%} of the shots held twice" if own else "no shots"
        again = f", planned again {self.replans}x" if self.replans else ""
        return (f"{len(self.sizes)} tiles of {self.cfg.size_m:g} m with a {self.cfg.halo_m:g} m "
                f"halo ({halo}) {self.where}{again}")

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self._cluster is not None:
            self._cluster.close()

    def __enter__(self) -> TileEngine:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
