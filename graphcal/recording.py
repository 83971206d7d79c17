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

from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from graphcal.model import Estimate, RunGeometry, georeference_run
from graphcal.sections import facade_of, select_cross_section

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
    """Record the adjusted clouds, trajectory, patches, residuals and a before/after section."""
    if not recorder.enabled:
        return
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
