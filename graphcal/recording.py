"""What the pipeline records for a developer, without knowing how: the :class:`Recorder` interface.

This base records nothing, so a calibration with ``--no-rerun`` never imports rerun; the rerun
recorder (graphcal.rerun_bridge.RerunRecorder) implements every method with a ``log_*`` call.
:func:`record_before` and :func:`record_after` are the pipeline's two recording steps: the clouds
and navigation before, then the clouds, corrected trajectory, patches, correspondences coloured
by residual, histograms and a cross-section through the densest facade after. A spinning
lidar's calibration also records its odometry against the INS
(graphcal.spinning.calibrate.record_odometry).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from graphcal import heap
from graphcal.errors import OutputError
from graphcal.model import Estimate, RunGeometry, georeference_run
from graphcal.sections import facade_of, select_cross_section, thin_evenly

if TYPE_CHECKING:
    from graphcal.adjustment import Problem, Solution
    from graphcal.drive import Drive
    from graphcal.result import IterationStats

Array = NDArray[np.float64]


class Recorder:
    """The recording interface the pipeline holds; this base is the disabled recorder.

    Use it as a context manager, or call :meth:`close` (success) / :meth:`abort` (failure).
    Points are local ENU metres; ``stage`` is "before" or "after" the adjustment.
    """

    path: Path | None = None  # the .rrd a file recording is written to

    @classmethod
    def disabled(cls) -> Recorder:
        """A recorder that does nothing at all."""
        return Recorder()

    @property
    def enabled(self) -> bool:
        """Whether anything is recorded."""
        return False

    def close(self, timeout_s: float = 30.0) -> None:
        """Finalise the recording."""

    def abort(self) -> None:
        """Stop recording and remove a half-written file."""

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def world_axes(self, length_m: float = 5.0) -> None:
        """ENU view coordinates and axes at the origin."""

    def cloud(self, stage: str, run_name: str, run_index: int, p_local: ArrayLike,
              max_points: int) -> None:
        """One run's cloud, at most ``max_points`` of it."""

    def trajectory(self, kind: str, run_name: str, p_local: ArrayLike,
                   run_index: int | None = None) -> None:
        """A "navigation" or "corrected" trajectory of one run."""

    def odometry_vs_ins(self, scanner: str, time_s: ArrayLike, p_odometry: ArrayLike,
                        p_navigation: ArrayLike, p_corrected: ArrayLike) -> None:
        """A spinning lidar's odometry beside the navigation and corrected trajectories.

        time_s (K,) the scans' times on the navigation's clock; p_* (K, 3) IMU positions there.
        """

    def trajectory_sigma(self, run_name: str, time_s: ArrayLike, navigation_m: ArrayLike,
                         adjusted_m: ArrayLike) -> None:
        """One run's position sigma at its nodes, (K, 3) north / east / down metres: the
        smrmsg's and the corrected trajectory's."""

    def patches(self, run_name: str, centroids: ArrayLike, normals: ArrayLike, sizes: ArrayLike,
                run_index: int = 0) -> None:
        """The plane patches of one run."""

    def correspondences(self, stage: str, p1: ArrayLike, p2: ArrayLike, residuals_m: ArrayLike,
                        scale_m: float = 0.05) -> None:
        """Correspondence segments centroid to centroid with their residuals."""

    def cross_section(self, stage: str, points_by_run: Mapping[str, ArrayLike],
                      origin: ArrayLike, normal: ArrayLike, width_m: float,
                      run_indices: Mapping[str, int] | None = None) -> None:
        """A vertical slab of width_m through origin, normal to ``normal``, of every run."""

    def iteration(self, i: int, rms_m: float, boresight_rpy_deg: Mapping[str, ArrayLike],
                  n_correspondences: int, sigma0: float) -> None:
        """One outer iteration's metrics."""

    def iterations_columns(self, history: Sequence[IterationStats]) -> None:
        """A whole iteration history at once."""

    def histogram(self, stage: str, residuals_m: ArrayLike, bins: int | ArrayLike = 41) -> None:
        """A residual histogram."""


class _Spilled(NamedTuple):
    """An array argument a DeferredRecorder keeps in a file until the replay (not a Path any
    recorder method might take)."""

    path: Path


class DeferredRecorder(Recorder):
    """A file recording made at the end: every call is kept and replayed on :meth:`close` into
    the recorder ``open_recorder()`` makes (e.g. a RerunRecorder.to_file).

    rerun is then imported only once the solve is done: its runtime (about 90 MB here, pyarrow
    and the SDK) would otherwise sit on top of the solve's peak (the demo: 287 against 246 bytes
    a point). A cloud is kept thinned to the points that will be logged (``max_points``,
    float32) in a file of a temporary folder beside ``path``, read back on close: the clouds
    (29 MB on the demo) are not resident at the calibration's peak either. :meth:`abort` keeps
    nothing, and no file is left. ``path``: the .rrd it will write, checked writable now (not
    after the solve).
    """

    def __init__(self, open_recorder: Callable[[], Recorder], path: Path) -> None:
        self.path = Path(path)
        self._open = open_recorder
        self._calls: list[tuple[str, tuple, dict]] | None = []
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._spill = tempfile.TemporaryDirectory(prefix=f".{self.path.name}.",
                                                      dir=self.path.parent)
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot create the rerun recording "
                              f"({exc.strerror})") from None

    @property
    def enabled(self) -> bool:
        return self._calls is not None

    def close(self, timeout_s: float = 30.0) -> None:
        calls, self._calls = self._calls, None
        if calls is None:
            return
        try:
            _return_freed_memory()
            recorder = self._open()
            try:
                for name, args, kwargs in calls:
                    getattr(recorder, name)(*(np.load(a.path) if isinstance(a, _Spilled) else a
                                              for a in args), **kwargs)
            except BaseException:
                recorder.abort()
                raise
            recorder.close(timeout_s)
        finally:
            self._spill.cleanup()

    def abort(self) -> None:
        if self._calls is not None:
            self._calls = None
            self._spill.cleanup()

    def _keep(self, name: str, *args, **kwargs) -> None:
        if self._calls is not None:
            self._calls.append((name, args, kwargs))

    def cloud(self, stage: str, run_name: str, run_index: int, p_local: ArrayLike,
              max_points: int) -> None:
        if self._calls is None:
            return
        p = np.asarray(p_local)
        spilled = Path(self._spill.name) / f"cloud_{len(self._calls)}.npy"
        np.save(spilled, p[thin_evenly(len(p), max_points)].astype(np.float32))
        self._keep("cloud", stage, run_name, run_index, _Spilled(spilled), max_points)

    def world_axes(self, length_m: float = 5.0) -> None:
        self._keep("world_axes", length_m)

    def trajectory(self, kind: str, run_name: str, p_local: ArrayLike,
                   run_index: int | None = None) -> None:
        self._keep("trajectory", kind, run_name, np.array(p_local), run_index)

    def odometry_vs_ins(self, scanner: str, time_s: ArrayLike, p_odometry: ArrayLike,
                        p_navigation: ArrayLike, p_corrected: ArrayLike) -> None:
        self._keep("odometry_vs_ins", scanner, *(np.array(a) for a in (
            time_s, p_odometry, p_navigation, p_corrected)))

    def trajectory_sigma(self, run_name: str, time_s: ArrayLike, navigation_m: ArrayLike,
                         adjusted_m: ArrayLike) -> None:
        self._keep("trajectory_sigma", run_name, *(np.array(a) for a in (
            time_s, navigation_m, adjusted_m)))

    def patches(self, run_name: str, centroids: ArrayLike, normals: ArrayLike, sizes: ArrayLike,
                run_index: int = 0) -> None:
        self._keep("patches", run_name, np.array(centroids), np.array(normals), np.array(sizes),
                   run_index)

    def correspondences(self, stage: str, p1: ArrayLike, p2: ArrayLike, residuals_m: ArrayLike,
                        scale_m: float = 0.05) -> None:
        self._keep("correspondences", stage, np.array(p1), np.array(p2), np.array(residuals_m),
                   scale_m)

    def cross_section(self, stage: str, points_by_run: Mapping[str, ArrayLike],
                      origin: ArrayLike, normal: ArrayLike, width_m: float,
                      run_indices: Mapping[str, int] | None = None) -> None:
        self._keep("cross_section", stage, {k: np.array(v) for k, v in points_by_run.items()},
                   np.array(origin), np.array(normal), width_m,
                   None if run_indices is None else dict(run_indices))

    def iteration(self, i: int, rms_m: float, boresight_rpy_deg: Mapping[str, ArrayLike],
                  n_correspondences: int, sigma0: float) -> None:
        self._keep("iteration", i, rms_m, {k: np.array(v) for k, v in boresight_rpy_deg.items()},
                   n_correspondences, sigma0)

    def iterations_columns(self, history: Sequence[IterationStats]) -> None:
        self._keep("iterations_columns", list(history))

    def histogram(self, stage: str, residuals_m: ArrayLike, bins: int | ArrayLike = 41) -> None:
        self._keep("histogram", stage, np.array(residuals_m), bins)


def _return_freed_memory() -> None:
    """Hand the heap's free memory back to the system (glibc's malloc_trim; a no-op elsewhere).

    What the calibration freed stays in glibc's heap, and rerun's runtime allocates beside it
    rather than in it: measured on the demo, 479 MB resident before the trim, 196 after.
    """
    heap.trim()


class Before(NamedTuple):
    """What the recording needs of the start for the before/after cross-section: the problem
    and estimate the "before" clouds were georeferenced with (not the clouds themselves: the
    section's points are georeferenced again at the end, run by run, and the rest dropped)."""

    problem: Problem
    initial: Estimate


def record_before(recorder: Recorder, problem: Problem, initial: Estimate, drive: Drive,
                  max_points: int) -> Before | None:
    """Record every run's cloud and navigation before the adjustment.

    Georeferencing every run once more is for the recording only: nothing when it is off.
    """
    if not recorder.enabled:
        return None
    recorder.world_axes()
    for i, r in enumerate(problem.runs):
        recorder.cloud("before", r.name, i, georeference_run(r, initial), max_points)
        recorder.trajectory("navigation", r.name, _navigation_at_nodes(drive, r)[1], i)
    return Before(problem, initial)


def _navigation_at_nodes(drive: Drive, run: RunGeometry) -> tuple[NDArray[np.int64], Array]:
    """The run's node indices its trajectory strip is drawn at, and the IMU positions there.

    The nodes that bracket the run's shots (a spinning lidar's chunks share the drive's nodes:
    each chunk draws its own stretch, not the whole drive again) and that the trajectory serves
    (they may fall inside a trajectory gap).
    """
    nt = run.node_times
    if len(run.t):
        lo = max(int(np.searchsorted(nt, run.t.min(), side="right")) - 1, 0)
        hi = min(int(np.searchsorted(nt, run.t.max(), side="left")) + 1, len(nt))
    else:
        lo, hi = 0, 0
    k = np.arange(lo, hi)
    k = k[drive.local.coverage(nt[k]).inside]
    return k, drive.local.interpolate(nt[k])[0]


def record_after(recorder: Recorder, problem: Problem, sol: Solution, before: Before | None,
                 width_m: float, max_points: int, drive: Drive) -> None:
    """Record the adjusted clouds, trajectory and its sigmas, patches, residuals and a
    before/after section."""
    if not recorder.enabled:
        return
    from graphcal.summary import run_correction
    plane = facade_of(sol.patches)
    section_before, section_after = {}, {}
    before_runs = {g.name: g for g in before.problem.runs} if before is not None else {}
    for i, r in enumerate(problem.runs):
        after = georeference_run(r, sol.estimate)
        recorder.cloud("after", r.name, i, after, max_points)
        if plane is not None:  # keep the points of the section's slab only, run by run
            section_after[r.name] = after[select_cross_section(after, plane.origin,
                                                               plane.normal, width_m)]
            first = before_runs.get(r.name)
            if first is not None:
                start = georeference_run(first, before.initial)
                section_before[r.name] = start[select_cross_section(start, plane.origin,
                                                                    plane.normal, width_m)]
        del after
        k, p_nav = _navigation_at_nodes(drive, r)
        recorder.trajectory("corrected", r.name, p_nav + sol.estimate.nodes[r.group][k, 3:], i)
        if problem.estimate_trajectory:
            c = run_correction(drive, problem, sol, r)
            recorder.trajectory_sigma(r.name, c.times, c.navigation_sigma_m, c.adjusted_sigma_m)
        p = sol.patches[i]
        recorder.patches(r.name, p.centroid, p.normal, p.size, i)
    corr = sol.correspondences
    centroids = np.concatenate([p.centroid for p in sol.patches])
    offset = np.cumsum([0] + [len(p) for p in sol.patches])
    p1 = centroids[offset[corr.run_a] + corr.patch_a]
    p2 = centroids[offset[corr.run_b] + corr.patch_b]
    recorder.correspondences("before", p1, p2, sol.residuals_final_at_start)
    recorder.correspondences("after", p1, p2, sol.residuals_after)
    recorder.histogram("before", sol.residuals_before)
    recorder.histogram("after", sol.residuals_after)
    if plane is not None:
        idx = {r.name: i for i, r in enumerate(problem.runs)}
        if section_before:
            recorder.cross_section("before", section_before, plane.origin, plane.normal,
                                   width_m, idx)
        recorder.cross_section("after", section_after, plane.origin, plane.normal, width_m, idx)
