"""The rerun bridge: pure ``log_*`` functions and the :class:`RerunRecorder` behind them.

Everything here takes plain numpy arrays in the local ENU frame (metres) and a
:class:`rerun.RecordingStream`; nothing here does any maths the pipeline depends on (the section
geometry is graphcal.sections). The pipeline never calls ``rr.log`` itself: it holds a
:class:`graphcal.recording.Recorder`, whose base records nothing, and only a recording that is
asked for imports this module (and rerun).

Entity paths (``<run>`` and ``<scanner>`` are escaped entity-path parts):

==========================================  =====================================================
``world``                                   ViewCoordinates RIGHT_HAND_Z_UP (ENU), static
``world/axes``                              Arrows3D E (red), N (green), U (blue), static
``world/<stage>/clouds/<run>``              Points3D coloured by run (seed Figure 6), static
``world/trajectories/<kind>/<run>``         LineStrips3D, kind "navigation" or "corrected"
``world/odometry_vs_ins/<scanner>/<kind>``  LineStrips3D at a spinning lidar's scans, kind
                                            "odometry" (kiss-icp, aligned at the first scan),
                                            "navigation" or "corrected"
``odometry_minus_ins/<scanner>/<series>``   Scalars (m) per scan: east_m, north_m, up_m and
                                            distance_m, on the ``scan`` and ``scan_time``
                                            (seconds since the first scan) timelines
``trajectory_sigma/<run>/<kind>/<axis>``    Scalars (m) at the run's nodes: position sigma, kind
                                            "smrmsg" (the navigation's) or "adjusted" (the
                                            corrected trajectory's), axis north_m, east_m or
                                            down_m, on the ``gps_time`` timeline (s of week)
``world/patches/<run>/centroids``           Points3D at the patch centroids (+ ``size_m``)
``world/patches/<run>/normals``             Arrows3D, short normals at the centroids
``world/<stage>/correspondences``           LineStrips3D centroid to centroid, coloured by
                                            \\|residual\\| on a fixed scale (+ ``residual_m``)
``world/<stage>/cross_section/<run>``       Points3D of the section slab, coloured by run
``world/section_plane``                     LineStrips3D outline of the section plane
``cross_section/<stage>/<run>``             Points2D (along-section distance, -height), seed Fig. 8
``metrics/rms_m``                           Scalars on the ``iteration`` timeline
``metrics/sigma0``                          Scalars on the ``iteration`` timeline
``metrics/correspondences``                 Scalars on the ``iteration`` timeline
``metrics/boresight/<scanner>/<angle>``     Scalars (deg), angle in roll, pitch, yaw
``histogram/<stage>``                       BarChart of residuals in mm (seed Figure 9), static
==========================================  =====================================================

``<stage>`` is ``"before"`` or ``"after"`` the adjustment.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import rerun as rr
from numpy.typing import ArrayLike, NDArray

from graphcal.errors import ConfigError, OutputError
from graphcal.plots import RUN_PALETTE, residual_bin_edges
from graphcal.recording import Recorder
from graphcal.result import ANGLES, IterationStats
from graphcal.sections import (
    horizontal_unit,
    section_coordinates,
    select_cross_section,
    thin_evenly,
)

Array = NDArray[np.float64]

APPLICATION_ID = "graphcal"
STAGES = ("before", "after")
TRAJECTORY_KINDS = ("navigation", "corrected")
ITERATION_TIMELINE = "iteration"
SCAN_TIMELINES = ("scan", "scan_time")
SIGMA_TIMELINE = "gps_time"
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"

NAVIGATION_COLOR = np.array([200, 200, 200], dtype=np.uint8)
ODOMETRY_COLOR = np.array([213, 94, 0], dtype=np.uint8)  # Okabe-Ito vermilion
CORRECTED_COLOR = np.array([0, 158, 115], dtype=np.uint8)  # Okabe-Ito bluish green

# Viridis at five stops; residuals are mapped linearly onto it over a fixed [0, scale] range so
# that the before and after correspondences share one colour meaning.
_COLORMAP_STOPS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64
)
DEFAULT_RESIDUAL_SCALE_M = 0.05


# --------------------------------------------------------------------------------------------
# Pure helpers (no rerun)
# --------------------------------------------------------------------------------------------


def run_color(run_index: int) -> NDArray[np.uint8]:
    """The fixed palette colour of a run, (3,) uint8 RGB; the palette repeats after 12 runs."""
    return RUN_PALETTE[int(run_index) % len(RUN_PALETTE)]


def residual_colors(
    residuals_m: ArrayLike, scale_m: float = DEFAULT_RESIDUAL_SCALE_M
) -> NDArray[np.uint8]:
    """Colours of residuals: \\|r\\| mapped onto viridis over the fixed range [0, scale_m].

    Parameters
    ----------
    residuals_m : (M,) float, metres (signed or not).
    scale_m : the \\|residual\\| shown in the colormap's brightest colour; larger ones saturate.

    Returns
    -------
    (M, 3) uint8 RGB.
    """
    r = np.abs(np.asarray(residuals_m, dtype=np.float64).reshape(-1))
    t = np.clip(np.nan_to_num(r / scale_m, nan=1.0), 0.0, 1.0) * (len(_COLORMAP_STOPS) - 1)
    x = np.arange(len(_COLORMAP_STOPS))
    rgb = np.stack([np.interp(t, x, _COLORMAP_STOPS[:, k]) for k in range(3)], axis=1)
    return np.round(rgb).astype(np.uint8)


def _part(name: str) -> str:
    return rr.escape_entity_path_part(str(name))


def _check_stage(stage: str) -> str:
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    return stage


def _xyz(a: ArrayLike) -> Array:
    return np.asarray(a, dtype=np.float64).reshape(-1, 3)


# --------------------------------------------------------------------------------------------
# log_* functions: one entity family each
# --------------------------------------------------------------------------------------------


def log_world_axes(rec: rr.RecordingStream, length_m: float = 5.0) -> None:
    """Log the ENU view coordinates on ``world`` and E/N/U arrows at the origin, static."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(
        "world/axes",
        rr.Arrows3D(
            vectors=np.eye(3) * float(length_m),
            origins=np.zeros((3, 3)),
            colors=np.array([[230, 40, 40], [40, 200, 40], [60, 90, 240]], dtype=np.uint8),
            labels=["E", "N", "U"],
        ),
        static=True,
    )


def log_cloud(
    rec: rr.RecordingStream,
    stage: str,
    run_name: str,
    run_index: int,
    p_local: ArrayLike,
    max_points: int,
    radius_m: float = 0.02,
) -> None:
    """Log one run's cloud, evenly thinned to max_points, in the run's palette colour, static.

    Parameters
    ----------
    stage : "before" or "after" the adjustment.
    run_name, run_index : the run's name (entity path part) and its index (palette colour).
    p_local : (N, 3) float64, local ENU metres.
    max_points : most points logged.
    """
    p = _xyz(p_local)
    keep = thin_evenly(len(p), max_points)
    rec.log(
        f"world/{_check_stage(stage)}/clouds/{_part(run_name)}",
        rr.Points3D(p[keep], colors=run_color(run_index), radii=float(radius_m)),
        static=True,
    )


def log_trajectory(
    rec: rr.RecordingStream,
    kind: str,
    run_name: str,
    p_local: ArrayLike,
    run_index: int | None = None,
    max_points: int = 50_000,
) -> None:
    """Log a run's trajectory as one line strip, static.

    Parameters
    ----------
    kind : "navigation" (the input solution, grey) or "corrected" (run palette colour).
    p_local : (K, 3) float64 IMU positions, local ENU metres, in time order.
    run_index : palette index for "corrected"; grey when None.
    max_points : the strip is evenly thinned to this many vertices.
    """
    if kind not in TRAJECTORY_KINDS:
        raise ValueError(f"kind must be one of {TRAJECTORY_KINDS}, got {kind!r}")
    color = (
        NAVIGATION_COLOR if kind == "navigation" or run_index is None else run_color(run_index)
    )
    _log_strip(rec, f"world/trajectories/{kind}/{_part(run_name)}", p_local, color, max_points)


def _log_strip(
    rec: rr.RecordingStream, path: str, p_local: ArrayLike, color: ArrayLike, max_points: int
) -> None:
    p = _xyz(p_local)
    rec.log(
        path,
        rr.LineStrips3D([p[thin_evenly(len(p), max_points)]], colors=color, radii=0.03),
        static=True,
    )


def log_odometry_vs_ins(
    rec: rr.RecordingStream,
    scanner: str,
    time_s: ArrayLike,
    p_odometry: ArrayLike,
    p_navigation: ArrayLike,
    p_corrected: ArrayLike,
    max_points: int = 50_000,
) -> None:
    """Log a spinning lidar's odometry beside the INS and the corrected trajectory at its scans,
    static, and the odometry minus the INS per scan as time series (drift, a GNSS outage).

    Parameters
    ----------
    scanner : the lidar's name (entity path part).
    time_s : (K,) the scans' times, seconds (GPS seconds of week on the navigation's clock).
    p_odometry : (K, 3) float64 IMU positions from kiss-icp's odometry through the mounting,
        aligned with the INS at the first scan, local ENU metres.
    p_navigation, p_corrected : (K, 3) float64 IMU positions of the INS and of the corrected
        trajectory at the same times, local ENU metres.
    """
    base = _part(scanner)
    odometry, navigation = _xyz(p_odometry), _xyz(p_navigation)
    strips = {
        "odometry": (odometry, ODOMETRY_COLOR),
        "navigation": (navigation, NAVIGATION_COLOR),
        "corrected": (p_corrected, CORRECTED_COLOR),
    }
    for kind, (p, color) in strips.items():
        _log_strip(rec, f"world/odometry_vs_ins/{base}/{kind}", p, color, max_points)
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    if not len(t):
        return
    index = [
        rr.TimeColumn(SCAN_TIMELINES[0], sequence=np.arange(len(t))),
        rr.TimeColumn(SCAN_TIMELINES[1], duration=t - t[0]),
    ]
    difference = odometry - navigation
    series = {
        "east_m": difference[:, 0],
        "north_m": difference[:, 1],
        "up_m": difference[:, 2],
        "distance_m": np.linalg.norm(difference, axis=1),
    }
    for name, values in series.items():
        rec.send_columns(
            f"odometry_minus_ins/{base}/{name}",
            indexes=index,
            columns=rr.Scalars.columns(scalars=values),
        )


def log_trajectory_sigma(
    rec: rr.RecordingStream,
    run: str,
    time_s: ArrayLike,
    navigation_m: ArrayLike,
    adjusted_m: ArrayLike,
) -> None:
    """Log one run's position sigma at its nodes as time series: as the navigation's smrmsg
    states it and as the adjustment leaves it (where GNSS was weak, where the patches held).

    Parameters
    ----------
    run : the run's name (entity path part).
    time_s : (K,) the nodes' times, GPS seconds of week.
    navigation_m, adjusted_m : (K, 3) float64 position RMS north, east, down, metres.
    """
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    if not len(t):
        return
    index = [rr.TimeColumn(SIGMA_TIMELINE, duration=t)]
    for kind, sigma in (("smrmsg", navigation_m), ("adjusted", adjusted_m)):
        values = np.asarray(sigma, dtype=np.float64).reshape(len(t), 3)
        for axis, column in zip(("north_m", "east_m", "down_m"), values.T):
            rec.send_columns(f"trajectory_sigma/{_part(run)}/{kind}/{axis}", indexes=index,
                             columns=rr.Scalars.columns(scalars=column))


def log_patches(
    rec: rr.RecordingStream,
    run_name: str,
    centroids: ArrayLike,
    normals: ArrayLike,
    sizes: ArrayLike,
    run_index: int = 0,
) -> None:
    """Log one run's plane patches: centroids as points, normals as short arrows, static.

    Parameters
    ----------
    centroids : (M, 3) float64, local ENU metres.
    normals : (M, 3) float64 unit normals, local ENU.
    sizes : (M,) patch size (extent), metres; arrows are half a patch long, points a tenth wide.
    """
    c, n = _xyz(centroids), _xyz(normals)
    s = np.asarray(sizes, dtype=np.float64).reshape(-1)
    if len(s) == 1 and len(c) != 1:
        s = np.full(len(c), s[0])
    base = f"world/patches/{_part(run_name)}"
    color = run_color(run_index)
    rec.log(
        f"{base}/centroids",
        rr.Points3D(c, colors=color, radii=0.1 * s),
        rr.AnyValues(size_m=s),
        static=True,
    )
    rec.log(
        f"{base}/normals",
        rr.Arrows3D(vectors=n * (0.5 * s)[:, None], origins=c, colors=color, radii=0.01),
        static=True,
    )


def log_correspondences(
    rec: rr.RecordingStream,
    stage: str,
    p1: ArrayLike,
    p2: ArrayLike,
    residuals_m: ArrayLike,
    scale_m: float = DEFAULT_RESIDUAL_SCALE_M,
) -> None:
    """Log correspondences as centroid-to-centroid segments coloured by \\|residual\\|, static.

    The colour scale is fixed ([0, scale_m] on viridis) so before and after compare; each segment
    also carries its residual as the per-instance value ``residual_m``.

    Parameters
    ----------
    stage : "before" or "after".
    p1, p2 : (M, 3) float64 patch centroids of the two runs, local ENU metres.
    residuals_m : (M,) float64 point-to-plane residuals, metres.
    """
    a, b = _xyz(p1), _xyz(p2)
    r = np.asarray(residuals_m, dtype=np.float64).reshape(-1)
    rec.log(
        f"world/{_check_stage(stage)}/correspondences",
        rr.LineStrips3D(np.stack([a, b], axis=1), colors=residual_colors(r, scale_m), radii=0.02),
        rr.AnyValues(residual_m=r),
        static=True,
    )


def log_cross_section(
    rec: rr.RecordingStream,
    stage: str,
    points_by_run: Mapping[str, ArrayLike],
    origin: ArrayLike,
    normal: ArrayLike,
    width_m: float,
    run_indices: Mapping[str, int] | None = None,
) -> None:
    """Log a vertical cross-section of every run, in 3D and as a 2D profile (seed Figure 8), static.

    The 2D entity uses (along-section distance, -height): rerun's 2D views point y down, so the
    height is negated for the profile to stand upright.

    Parameters
    ----------
    stage : "before" or "after".
    points_by_run : run name -> (N, 3) float64 points, local ENU metres.
    origin, normal : the vertical plane (see :func:`select_cross_section`).
    width_m : full slab width, metres.
    run_indices : run name -> palette index; the mapping's order when None.
    """
    _check_stage(stage)
    n = horizontal_unit(normal)
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    extent = np.array([np.inf, -np.inf, np.inf, -np.inf])  # s_min, s_max, z_min, z_max
    for i, (run, points) in enumerate(points_by_run.items()):
        p = _xyz(points)
        slab = p[select_cross_section(p, o, n, width_m)]
        index = run_indices.get(run, i) if run_indices is not None else i
        color = run_color(index)
        rec.log(
            f"world/{stage}/cross_section/{_part(run)}",
            rr.Points3D(slab, colors=color, radii=0.01),
            static=True,
        )
        sh = section_coordinates(slab, o, n)
        rec.log(
            f"cross_section/{stage}/{_part(run)}",
            rr.Points2D(np.column_stack([sh[:, 0], -sh[:, 1]]), colors=color, radii=0.01),
            static=True,
        )
        if len(sh):
            extent = np.array(
                [
                    min(extent[0], sh[:, 0].min()),
                    max(extent[1], sh[:, 0].max()),
                    min(extent[2], sh[:, 1].min()),
                    max(extent[3], sh[:, 1].max()),
                ]
            )
    if np.all(np.isfinite(extent)):
        u = np.array([-n[1], n[0], 0.0])
        corners = [(extent[0], extent[2]), (extent[1], extent[2]), (extent[1], extent[3]),
                   (extent[0], extent[3]), (extent[0], extent[2])]  # fmt: skip
        outline = np.array([o + s * u + (z - o[2]) * np.array([0.0, 0.0, 1.0]) for s, z in corners])
        rec.log(
            "world/section_plane",
            rr.LineStrips3D([outline], colors=[255, 255, 255], radii=0.02),
            static=True,
        )


def log_iteration(
    rec: rr.RecordingStream,
    i: int,
    rms_m: float,
    boresight_rpy_deg: Mapping[str, ArrayLike],
    n_correspondences: int,
    sigma0: float,
) -> None:
    """Log one outer iteration's metrics on the ``iteration`` timeline.

    Parameters
    ----------
    i : the iteration number.
    rms_m : RMS residual, metres.
    boresight_rpy_deg : scanner name -> (3,) full boresight roll, pitch, yaw in degrees.
    n_correspondences : correspondences used.
    sigma0 : standard deviation of unit weight.
    """
    rec.set_time(ITERATION_TIMELINE, sequence=int(i))
    rec.log("metrics/rms_m", rr.Scalars(float(rms_m)))
    rec.log("metrics/sigma0", rr.Scalars(float(sigma0)))
    rec.log("metrics/correspondences", rr.Scalars(float(n_correspondences)))
    for scanner, rpy in boresight_rpy_deg.items():
        values = np.asarray(rpy, dtype=np.float64).reshape(3)
        for angle, value in zip(ANGLES, values):
            rec.log(f"metrics/boresight/{_part(scanner)}/{angle}", rr.Scalars(float(value)))


def log_iterations_columns(rec: rr.RecordingStream, history: Sequence[IterationStats]) -> None:
    """Log a whole iteration history at once with ``rr.send_columns`` (same entities as
    :func:`log_iteration`)."""
    if not history:
        return
    index = [rr.TimeColumn(ITERATION_TIMELINE, sequence=[int(h.iteration) for h in history])]

    def send(path: str, values: ArrayLike) -> None:
        column = rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))
        rec.send_columns(path, indexes=index, columns=column)

    send("metrics/rms_m", [h.rms_m for h in history])
    send("metrics/sigma0", [h.sigma0 for h in history])
    send("metrics/correspondences", [h.n_correspondences for h in history])
    scanners = sorted({name for h in history for name in h.boresight_rpy_deg})
    for scanner in scanners:
        rpy = np.array(
            [h.boresight_rpy_deg.get(scanner, [np.nan] * 3) for h in history], dtype=np.float64
        )
        for k, angle in enumerate(ANGLES):
            send(f"metrics/boresight/{_part(scanner)}/{angle}", rpy[:, k])


def log_histogram(
    rec: rr.RecordingStream, stage: str, residuals_m: ArrayLike, bins: int | ArrayLike = 41
) -> None:
    """Log a bar chart of residuals in millimetres (seed Figure 9), static.

    Parameters
    ----------
    stage : "before" or "after".
    residuals_m : (M,) float64, metres.
    bins : number of bins, or bin edges in metres (use :func:`residual_bin_edges` to give before
        and after the same edges).
    """
    r = np.asarray(residuals_m, dtype=np.float64).reshape(-1)
    r = r[np.isfinite(r)]
    edges = residual_bin_edges(r, bins=bins) if np.ndim(bins) == 0 else np.asarray(bins, float)
    counts, edges = np.histogram(r, bins=edges)
    edges_mm = edges * 1000.0
    rec.log(
        f"histogram/{_check_stage(stage)}",
        rr.BarChart(
            counts.astype(np.float64),
            abscissa=0.5 * (edges_mm[:-1] + edges_mm[1:]),
            widths=np.diff(edges_mm),
            color=[86, 180, 233] if stage == "before" else [0, 158, 115],
        ),
        static=True,
    )


# --------------------------------------------------------------------------------------------
# The recorder the pipeline holds
# --------------------------------------------------------------------------------------------


class RerunRecorder(Recorder):
    """The rerun recorder: each method of :class:`~graphcal.recording.Recorder` is a ``log_*`` call.

    Make one with :meth:`to_file` (an .rrd written whole or not
    at all), :meth:`spawn` (a new viewer) or :meth:`connect` (a running viewer). Use it as a
    context manager, or call :meth:`close` (success) / :meth:`abort` (failure) at the end.
    """

    def __init__(
        self,
        rec: rr.RecordingStream | None = None,
        *,
        path: Path | None = None,
        tmp_path: Path | None = None,
        target: str = "",
    ) -> None:
        self._rec = rec
        self._target = target or (str(path) if path is not None else "the rerun viewer")
        self.path = path
        self._tmp_path = tmp_path
        self._axes_logged = False

    # constructors -----------------------------------------------------------------------------

    @classmethod
    def to_file(
        cls, path: str | os.PathLike[str], application_id: str = APPLICATION_ID
    ) -> RerunRecorder:
        """Record to an .rrd file: written to a temporary name beside it, renamed on close()."""
        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp_name = tempfile.mkstemp(
                prefix=f".{path.name}.", suffix=".part", dir=path.parent
            )
        except OSError as exc:
            raise OutputError(
                f"{path}: cannot create the rerun recording ({exc.strerror})"
            ) from None
        os.close(fd)
        tmp = Path(tmp_name)
        rec = _new_stream(application_id)
        rec.save(tmp)
        return cls(rec, path=path, tmp_path=tmp)

    @classmethod
    def spawn(
        cls, port: int = 9876, application_id: str = APPLICATION_ID, memory_limit: str = "75%"
    ) -> RerunRecorder:
        """Spawn a rerun viewer (``--rerun-spawn``) and stream to it."""
        rec = _new_stream(application_id)
        rec.spawn(port=port, connect=True, memory_limit=memory_limit)
        return cls(rec, target=f"the spawned rerun viewer (port {port})")

    @classmethod
    def connect(cls, url: str | None = None, application_id: str = APPLICATION_ID) -> RerunRecorder:
        """Stream to a running viewer (``--rerun-connect URL``).

        url is a rerun 0.41 gRPC url: ``rerun+http://HOST:PORT/proxy`` (the default is
        ``rerun+http://127.0.0.1:9876/proxy``); ``rerun://`` and ``rerun+https://`` also work.
        """
        url = url or DEFAULT_GRPC_URL
        if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")) or not url.rstrip(
            "/"
        ).endswith("/proxy"):
            raise ConfigError(
                f"--rerun-connect {url!r}: expected a rerun gRPC url such as {DEFAULT_GRPC_URL}"
            )
        rec = _new_stream(application_id)
        rec.connect_grpc(url)
        return cls(rec, target=f"the rerun viewer at {url}")

    # lifecycle --------------------------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        """Whether anything is recorded."""
        return self._rec is not None

    @property
    def stream(self) -> rr.RecordingStream | None:
        """The underlying recording stream (None when disabled)."""
        return self._rec

    def close(self, timeout_s: float = 30.0) -> None:
        """Finalise the recording; a file recording is renamed onto its path. Idempotent.

        Raises
        ------
        OutputError
            The data could not be delivered (a viewer that is unreachable, a full disk); a file
            recording then leaves no .rrd behind.
        """
        rec, self._rec = self._rec, None
        if rec is None:
            return
        failure: str | None = None
        try:
            try:
                rec.flush(timeout_sec=timeout_s)
            except RuntimeError as exc:
                failure = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            rec.disconnect()  # finalises a file sink (footer) and closes connections
        except BaseException:
            self._discard()
            raise
        if failure is not None:
            self._discard()
            raise OutputError(
                f"rerun: could not deliver the recording to {self._target} ({failure})"
            )
        if self._tmp_path is not None and self.path is not None:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self._tmp_path, 0o666 & ~umask)  # mkstemp makes 0600
            os.replace(self._tmp_path, self.path)
            self._tmp_path = None

    def abort(self) -> None:
        """Stop recording and remove a half-written file (the target path is left untouched)."""
        rec, self._rec = self._rec, None
        if rec is not None:
            try:
                rec.disconnect()
            finally:
                self._discard()

    def _discard(self) -> None:
        if self._tmp_path is not None:
            self._tmp_path.unlink(missing_ok=True)
            self._tmp_path = None

    # logging ----------------------------------------------------------------------------------

    def world_axes(self, length_m: float = 5.0) -> None:
        """ENU view coordinates and axes at the origin, logged once, static."""
        if self._rec is None or self._axes_logged:
            return
        log_world_axes(self._rec, length_m)
        self._axes_logged = True

    def cloud(
        self, stage: str, run_name: str, run_index: int, p_local: ArrayLike, max_points: int
    ) -> None:
        """One run's cloud before or after, coloured by run; see :func:`log_cloud`."""
        if self._rec is not None:
            log_cloud(self._rec, stage, run_name, run_index, p_local, max_points)

    def trajectory(
        self, kind: str, run_name: str, p_local: ArrayLike, run_index: int | None = None
    ) -> None:
        """A navigation or corrected trajectory; see :func:`log_trajectory`."""
        if self._rec is not None:
            log_trajectory(self._rec, kind, run_name, p_local, run_index)

    def odometry_vs_ins(
        self,
        scanner: str,
        time_s: ArrayLike,
        p_odometry: ArrayLike,
        p_navigation: ArrayLike,
        p_corrected: ArrayLike,
    ) -> None:
        """A spinning lidar's odometry against the INS; see :func:`log_odometry_vs_ins`."""
        if self._rec is not None:
            log_odometry_vs_ins(self._rec, scanner, time_s, p_odometry, p_navigation, p_corrected)

    def trajectory_sigma(self, run_name: str, time_s: ArrayLike, navigation_m: ArrayLike,
                         adjusted_m: ArrayLike) -> None:
        """One run's position sigma before and after; see :func:`log_trajectory_sigma`."""
        if self._rec is not None:
            log_trajectory_sigma(self._rec, run_name, time_s, navigation_m, adjusted_m)

    def patches(
        self,
        run_name: str,
        centroids: ArrayLike,
        normals: ArrayLike,
        sizes: ArrayLike,
        run_index: int = 0,
    ) -> None:
        """Plane patches of one run; see :func:`log_patches`."""
        if self._rec is not None:
            log_patches(self._rec, run_name, centroids, normals, sizes, run_index)

    def correspondences(
        self,
        stage: str,
        p1: ArrayLike,
        p2: ArrayLike,
        residuals_m: ArrayLike,
        scale_m: float = DEFAULT_RESIDUAL_SCALE_M,
    ) -> None:
        """Correspondence segments coloured by residual; see :func:`log_correspondences`."""
        if self._rec is not None:
            log_correspondences(self._rec, stage, p1, p2, residuals_m, scale_m)

    def cross_section(
        self,
        stage: str,
        points_by_run: Mapping[str, ArrayLike],
        origin: ArrayLike,
        normal: ArrayLike,
        width_m: float,
        run_indices: Mapping[str, int] | None = None,
    ) -> None:
        """A before/after cross-section in 3D and 2D; see :func:`log_cross_section`."""
        if self._rec is not None:
            log_cross_section(
                self._rec, stage, points_by_run, origin, normal, width_m, run_indices
            )

    def iteration(
        self,
        i: int,
        rms_m: float,
        boresight_rpy_deg: Mapping[str, ArrayLike],
        n_correspondences: int,
        sigma0: float,
    ) -> None:
        """One outer iteration's metrics; see :func:`log_iteration`."""
        if self._rec is not None:
            log_iteration(self._rec, i, rms_m, boresight_rpy_deg, n_correspondences, sigma0)

    def iterations_columns(self, history: Sequence[IterationStats]) -> None:
        """A whole iteration history at once; see :func:`log_iterations_columns`."""
        if self._rec is not None:
            log_iterations_columns(self._rec, history)

    def histogram(self, stage: str, residuals_m: ArrayLike, bins: int | ArrayLike = 41) -> None:
        """A residual histogram; see :func:`log_histogram`."""
        if self._rec is not None:
            log_histogram(self._rec, stage, residuals_m, bins)


def _new_stream(application_id: str) -> rr.RecordingStream:
    # An explicit stream (never the global one), with a fresh recording id each time.
    return rr.RecordingStream(application_id)
