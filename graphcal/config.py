"""Configuration: one pydantic model per stage under one root, read from the TOML project file.

The keys of ../shared/CONVENTIONS.md ([frame], [trajectory], [[scanner]]) are accepted exactly as
written there; graphcal's own stages ([patches], [matching], [solver], [output]) add keys that all
have defaults. Every unknown key or section (with the closest known name), missing key and bad
value of a file is reported at once, in one :class:`~graphcal.errors.ConfigError` line naming the
file; a TOML syntax error names its line and column. Paths in the project file are relative to the
project file.
"""

from __future__ import annotations

import difflib
import re
import tomllib
import typing
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, ValidationError, field_validator, model_validator

from graphcal.errors import ConfigError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class FrameConfig(_Section):
    crs: str | None = Field(None, description="CRS of the point coordinates when the files carry none, e.g. 'EPSG:32633'")
    origin_lat_deg: float | None = Field(None, ge=-90, le=90, description="Latitude of the local ENU origin; default: the trajectory's mean")
    origin_lon_deg: float | None = Field(None, ge=-180, le=180, description="Longitude of the local ENU origin; default: the trajectory's mean")
    origin_height_m: float | None = Field(None, description="Ellipsoidal height of the local ENU origin; default: the trajectory's mean")


class CsvTrajectoryConfig(_Section):
    delimiter: str = Field(",", description="Column delimiter")
    time_column: str = Field("time", description="Column with the epoch time")
    time_scale: float = Field(1.0, gt=0, description="Factor to seconds (1e-9 for nanoseconds)")
    time_offset_s: float = Field(0.0, description="Added after scaling, to reach GPS seconds of week")
    position: Literal["geodetic", "ecef", "local"] = Field("geodetic", description="How positions are given")
    position_columns: list[str] = Field(["lat", "lon", "height"], min_length=3, max_length=3, description="Three position columns (lat, lon, h or x, y, z)")
    angle_unit: Literal["deg", "rad"] = Field("deg", description="Unit of every angle column")
    attitude: Literal["rph_ned", "rpy_ecef", "quaternion_ned", "quaternion_ecef"] = Field(
        "rph_ned", description="rph_ned: roll/pitch/heading body->NED; rpy_ecef: R_ecef_body = Rz Ry Rx; quaternion_*: w, x, y, z")
    attitude_columns: list[str] = Field(["roll", "pitch", "heading"], min_length=3, max_length=4, description="Attitude columns (3 angles or 4 quaternion components w, x, y, z)")
    wander_column: str | None = Field(None, description="Wander angle column; true heading = heading - wander")


class TrajectoryConfig(_Section):
    path: str = Field(..., description="Trajectory file (SBET unless format says otherwise)")
    accuracy: str | None = Field(None, description="smrmsg accuracy file; without it the [solver] default sigmas apply")
    format: Literal["sbet", "csv"] = Field("sbet", description="Trajectory file format")
    gps_week: int | None = Field(None, ge=0, description="GPS week of the trajectory, for LAS files in adjusted standard GPS time")
    gap_factor: float = Field(5.0, gt=1, description="A step longer than this times the median step is a gap, never interpolated")
    csv: CsvTrajectoryConfig = Field(default_factory=CsvTrajectoryConfig, description="Columns of a CSV trajectory")


class ScannerConfig(_Section):
    name: str = Field(..., min_length=1, description="Scanner name, the key of its result")
    lever_arm_m: list[float] = Field(..., min_length=3, max_length=3, description="IMU origin to scanner origin, body frame, m")
    rotation: list[list[float]] | None = Field([[1, 0, 0], [0, -1, 0], [0, 0, -1]], description="Nominal rotation C scanner -> body; a spinning lidar (scans) without it has an unknown mounting, found by hand-eye")
    boresight_rpy_deg: list[float] = Field([0.0, 0.0, 0.0], min_length=3, max_length=3, description="Boresight the points were georeferenced with, deg")
    points_frame: Literal["world", "scanner"] = Field("world", description="world: georeferenced as exported; scanner: SOCS coordinates")
    runs: list[str] | None = Field(None, min_length=1, description="LAS/LAZ files, one run each, relative to the project file (exactly one of runs and scans)")
    scans: str | None = Field(None, min_length=1, description="Spinning lidar: folder of per-scan PCD/PLY/.bin files, or a ROS bag / MCAP file, relative to the project file")
    time_field: str | None = Field(None, min_length=1, description="Per-point time field of the scans; default: the first of time, t, timestamp")
    time_base: Literal["auto", "relative", "unix", "gps"] = Field("auto", description="Scans' point times: auto (by magnitude), relative to the scan stamp, Unix time, or GPS seconds of week")
    rebuild_time: Literal["auto", "always", "never"] = Field("auto", description="Rebuild per-point times from the firing column: auto when a scan's times are constant (organised scans only), always, or never")
    revolution_s: float = Field(0.1, gt=0, description="Duration of one revolution, s (rebuilds constant per-point times of organised scans)")
    topic: str | None = Field(None, min_length=1, description="PointCloud2 topic of a bag; default: its only PointCloud2 topic")
    split_by_point_source_id: bool = Field(False, description="Split each file into runs by point_source_id")
    reference: bool = Field(False, description="Hold this scanner's boresight fixed: its cloud is the reference for the others")

    @model_validator(mode="after")
    def _runs_or_scans(self) -> ScannerConfig:
        if (self.runs is None) == (self.scans is None):
            raise ValueError("give exactly one of runs (LAS/LAZ files) and scans (spinning lidar)")
        if self.scans is None and self.rotation is None:
            raise ValueError("rotation is required for a scanner with runs")
        if self.scans is not None and "rotation" not in self.model_fields_set:
            object.__setattr__(self, "rotation", None)  # unknown mounting: hand-eye finds it
        return self

    @field_validator("rotation")
    @classmethod
    def _rotation_is_orthonormal(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is None:
            return value
        C = np.asarray(value, dtype=float)
        if C.shape != (3, 3):
            raise ValueError("must be a 3x3 matrix")
        if not np.allclose(C @ C.T, np.eye(3), atol=1e-6) or np.linalg.det(C) < 0.999:
            raise ValueError("must be orthonormal with determinant +1")
        return value


class PatchConfig(_Section):
    cell_size_m: float = Field(1.0, gt=0, description="Edge of the voxel cells that become plane patches, m")
    min_points: int = Field(30, ge=5, description="Fewest points in a patch")
    max_rms_m: float = Field(0.02, gt=0, description="Largest RMS distance of the points from the patch plane, m")
    max_flatness: float = Field(0.05, gt=0, lt=1, description="Largest ratio of the smallest to the middle eigenvalue's square root")
    min_extent_ratio: float = Field(0.2, gt=0, le=1, description="Smallest ratio of the middle to the largest eigenvalue's square root (rejects lines)")
    face_margin_m: float = Field(0.1, ge=0, description="Drop a patch whose plane lies closer than this to a parallel cell face (it would be cut in two)")
    level_shifted_grid: bool = Field(False, description="Take a level plane that lies within face_margin_m of a horizontal cell face from a grid shifted half a cell up instead of dropping it: a flat street whose ground lies near a face otherwise loses all of it (simulated: 1 level patch of 701 kept; with 0.25 s weak-GNSS nodes the runs' heights 0.9-2.3 cm off, 0.4-0.5 with it). Off by default: the bench outage kept 0.33 of its navigation error against 0.14, its along-track correction having come from the ground's grade; the 42-drive matrix 25 of 42 either way")
    sample_points: int = Field(48, ge=4, description="Points per patch carried into the factors (georeferenced each with its own time)")
    point_stride: int = Field(1, ge=1, description="Use every n-th point (thinning for very dense drives)")


class MatchingConfig(_Section):
    search_radius_m: float = Field(1.0, gt=0, description="Largest centroid distance of corresponding patches, m")
    angle_tolerance_deg: float = Field(5.0, gt=0, le=90, description="Largest angle between corresponding normals, deg")
    max_normal_distance_m: float = Field(1.0, gt=0, description="Largest distance along the normal, m")
    max_correspondences: int = Field(12000, ge=10, description="Most correspondences per outer iteration (evenly thinned)")


class SolverConfig(_Section):
    mode: Literal["joint", "boresight-only", "strip"] = Field("joint", description="joint: boresight + trajectory; boresight-only: the seed's method; strip: trajectory with the boresight held")
    optimizer: Literal["isam2", "lm"] = Field("isam2", description="iSAM2 (incremental) or batch Levenberg-Marquardt")
    max_iterations: int = Field(12, ge=1, description="Most outer iterations (re-associations) of the last stage")
    jackknife_groups: int = Field(12, ge=4, description="Most drop-out sets of the jackknife: with more runs than this, runs are dealt round robin into this many groups and a group is left out at a time (the delete-a-group jackknife: 12 eliminations for a 42-run city instead of 42)")
    jackknife: Literal["linear", "full", "off"] = Field("linear", description="Leave-one-run-out sigmas of the boresight (joint, 4 or more runs); the reported sigma is the largest of the formal, this and the block jackknife one (jackknife_blocks). linear: one Gauss-Newton step of the final problem without each run's pairs (an elimination per run); full: the joint solved again without each run (one solve per run)")
    jackknife_blocks: int = Field(8, ge=0, description="Bands across the drive's longest horizontal axis, equal in correspondences, left out in turn (linear; 0 or 1: none): the block jackknife. A navigation error that pulls the boresight where one stretch is seen moves every run alike, so leaving a run out cannot show it. The reported sigma is the largest of the formal, the run and the block one")
    min_change_m: float = Field(0.0001, gt=0, description="Stop when the RMS changes by less than this, m")
    weak_node_interval_s: float = Field(0.1, ge=0, description="Spacing of the trajectory nodes where GNSS is weak (horizontal smrmsg above 1.5x its median), s; 0: node_interval_s everywhere. Nodes further apart cannot follow the decimetres of a weak stretch, and the adjustment then fits the patches by slipping the run along the track (0.25 s was not enough on a 40 m street). A spinning lidar's nodes too, with its odometry factors over the shorter steps")
    weak_node_budget: int = Field(1000, ge=0, description="At most this many nodes added by weak_node_interval_s over the whole drive; more weak GNSS gets its steps split as finely as that allows (0: no limit). Where many runs see the same weak street (a city's canyon) the finer nodes make the elimination's cliques larger, at a cost that grows as their cube: the 42-run city (16 canyon passages, 328 s of weak GNSS inside its runs) took 35 min and 14.5 GB at 0.1 s (5,201 nodes against 2,249; its largest clique 2,673 variables against 1,017), against 338 s and 8.1 GB at 1 s (bench/city.md), for weak stretches 14.0 instead of 16.9 cm from the truth; with this budget (0.25 s there) 14 min 19 s and 8.9 GB, weak stretches 13.7 cm (10 min 44 s since the cheaper choice of correlation times, 132fe29). A single street's weak stretches add 135-279 nodes (measured on three of the drive matrix's weak drives, configs/weak_gnss.toml, the bench outage and the spinning outage)")
    weak_node_density: float = Field(24.0, ge=0, description="At most this many weak-GNSS nodes a second of one place, summed over the passages that see it (passages crossing one 25 m square; 0: no limit): where P passages see a weak street its steps are about P / weak_node_density s long. The patches couple all those passages' nodes into one clique of the elimination, at a cost that grows about as the cube of its size, whatever the drive's length (a sixth of the city, 6 passages of its canyon: 475 s and 6.6 GB at 0.1 s, 112-223 s (the VM varied) and 4.3-4.5 GB at 0.25 s, the same weak stretches; the half city 448 s at 0.17 s, 384 s at 0.2 s, 276 s at 0.25 s; bench/city.md). A single street's weak runs at one place (up to 2) keep weak_node_interval_s; 3 get 0.125 s")
    node_interval_s: float = Field(1.0, gt=0, description="Spacing of trajectory correction nodes, s (well below the navigation errors' shortest period)")
    refine_nodes_ratio: float = Field(2.0, ge=0, description="When a solve that frees the trajectory ends with a residual std above this multiple of what the patch noise predicts, its nodes are too far apart for the navigation's errors: solve again with nodes refine_node_interval_s apart, from its estimate (0: never). Errors that are rough at short times (first-order Gauss-Markov, random-walk stretches) left 1.8-3.7 mm between 1 s linear nodes where the patch noise predicts 0.6-0.8 mm (0.7-1.7 mm at 0.25 s); smooth ones stay below 2x. Measured on the nine such drives of the 42-drive matrix: 6 pass against 4, yaw RMS 20.0 against 27.2 mdeg, no good run worse than the navigation against 3; but their calibrate takes longer (a 2.1 M-point weak-GNSS drive 107 s against 18: mostly the correlation times' choice and the variance components at four times the nodes)")
    refine_node_interval_s: float = Field(0.25, gt=0, description="Node spacing of the second solve that refine_nodes_ratio calls for, s")
    correlation_time_s: float = Field(60.0, gt=0, description="Correlation time of the first-order Gauss-Markov chain over the nodes: set so that exp(-dt/tau) matches the navigation error's correlation over one node interval (a smoothed INS/GNSS error of ~15 s is ~0.98 correlated over 1 s: tau ~ 60 s)")
    select_correlation_time: bool = Field(True, description="Choose each prior component's correlation time (tilt, heading, horizontal, vertical) from correlation_time_grid_s by the evidence of the data (marginal likelihood), starting from correlation_time_s: the navigation's error process is an input, not truth")
    correlation_time_grid_s: list[PositiveFloat] = Field([2.0, 5.0, 15.0, 60.0, 240.0], min_length=1, description="Candidate correlation times of the prior chain, s (those below 2.5 node intervals are skipped: the linearly interpolated nodes cannot represent them)")
    correlation_time_components: list[Literal["tilt", "heading", "along", "cross", "vertical"]] = Field(["cross", "vertical"], description="Prior components whose correlation time the evidence chooses (the others keep correlation_time_s)")
    correlation_time_margin: float = Field(1.0, ge=0, description="Log-likelihood a candidate correlation time must gain to replace the current one (the choice settles instead of flipping)")
    default_position_sigma_m: list[float] = Field([0.02, 0.02, 0.03], min_length=3, max_length=3, description="North/east/down position sigma without smrmsg, m")
    default_attitude_sigma_deg: list[float] = Field([0.005, 0.005, 0.015], min_length=3, max_length=3, description="Roll/pitch/heading sigma without smrmsg, deg")
    boresight_prior_sigma_deg: float = Field(1.0, gt=0, description="Weak prior of the boresight around the nominal, deg")
    estimate_lever_arm: bool = Field(False, description="Also estimate the lever arm")
    lever_arm_prior_sigma_m: float = Field(0.05, gt=0, description="Prior of the lever arm when estimated, m")
    estimate_time_offset: bool = Field(False, description="Also estimate each spinning lidar's clock offset (a point stamped t was measured at t - time_offset_s)")
    observation_sigma_floor_m: float = Field(0.01, ge=0, description="Initial floor for unmodelled error in each observation, m (then estimated)")
    estimate_variance: bool = Field(True, description="Estimate the observation variance component from the residuals")
    estimate_prior_variance: bool = Field(True, description="Estimate variance components of the navigation prior per node group (tilt, heading, horizontal, vertical): smrmsg and correlation time are inputs, not truth")
    estimate_attitude_prior_variance: bool = Field(False, description="Also estimate the tilt and heading components (a run's constant attitude error is indistinguishable from the boresight: off by default, the smrmsg attitude RMS stays an input)")
    prior_scale_bounds: tuple[float, float] = Field((0.1, 1.5), description="Bounds of the estimated scale of the navigation prior's sigmas (1 = the smrmsg). Shrinking is safe; loosening feeds the yaw-lateral trade (a looser prior makes it cheaper, the trade inflates the estimate), so the upper bound is tight")
    chain_runs: bool = Field(False, description="Continue the navigation prior's chain from one run to the next in time (one navigation solution: its errors run on through the turns between runs, correlated by the correlation time); off: every run's errors independent of the others'")
    trajectory_sigma_linked: bool = Field(True, description="The corrected trajectory's sigmas (smrmsg_adjusted.out, the protocol's trajectory table) from the navigation prior chained across runs even where the estimate's is not (chain_runs off): the runs' errors are one process, and apart the block of runs seems to know its common error better than it does")
    prior_pooling_dof: float = Field(10.0, ge=0, description="Pseudo degrees of freedom that shrink each run's prior component towards the pooled estimate of all runs")
    variance_iterations: int = Field(15, ge=1, description="Most steps of the variance-component iteration on each outer iteration's linearised problem")
    variance_tolerance: float = Field(0.1, gt=0, description="A stage has converged when no log variance component changes by more than this (0.1: sigmas within 5 %)")
    coarse_to_fine: bool = Field(True, description="Joint mode starts with the boresight alone (trajectory held), then frees the trajectory with the association redone from scratch. Measured off: the drive matrix passes 10 of 14 instead of 8 (weak GNSS bends the held stage), but a run of the synthetic scene test ends 3 % worse than its navigation")
    first_stage_tolerance_deg: float = Field(0.001, gt=0, description="The boresight-only first stage ends when no angle moves by more than this in an iteration, deg")
    first_stage_correspondences: int = Field(4000, ge=10, description="Most correspondences per iteration of the boresight-only first stage (three unknowns per scanner need far fewer than the joint)")
    first_stage_iterations: int = Field(6, ge=1, description="Most iterations of the boresight-only first stage of a joint solve")
    reassociate_m: float = Field(0.05, gt=0, description="Re-associate when the estimate has moved some point by more than this since the last association, m (else the same pairs are solved again)")
    outlier_gate_k: float = Field(5.0, gt=1, description="After a stage's first iteration, pairs whose residual exceeds this many robust stds (1.4826 MAD) are mismatches, left out")
    nav_gate_k: float = Field(3.0, gt=0, description="When a stage frees the trajectory, its first association also admits pairs as far apart as this many sigmas of the navigation prior at their times")
    outlier_gate_min_m: float = Field(0.005, gt=0, description="The gate is never narrower than this, m")
    residual_warning_ratio: float = Field(3.0, gt=1, description="Warn when the final residual std exceeds the patch noise's prediction by this factor")
    robust_kernel: Literal["huber", "cauchy", "none"] = Field("huber", description="Robust kernel on the observations")
    robust_k: float = Field(2.5, gt=0, description="Kernel width in observation sigmas")
    factor_core: Literal["blocks", "custom"] = Field("blocks", description="blocks: the correspondences as a few block factors (those of one node window stacked, analytic Jacobians, robust weights by IRLS between solves); custom: one gtsam CustomFactor per correspondence with the robust kernel (the reference)")
    covariance: Literal["sparse", "dense"] = Field("sparse", description="sparse: covariance blocks and variance-component redundancies from the Bayes tree (linear in the drive); dense: from the inverse of the whole information matrix (the reference)")


class OutputConfig(_Section):
    rerun: bool = Field(True, description="Write the rerun recording graphcal.rrd")
    max_points_per_run: int = Field(200_000, ge=1000, description="Points of each run logged to rerun")
    cross_section_width_m: float = Field(0.5, gt=0, description="Width of the before/after cross-section, m")
    las_format: Literal["same", "las", "laz"] = Field("same", description="Corrected point files: as the input, or LAS/LAZ")


class SpinningConfig(_Section):
    chunk_s: float = Field(2.0, gt=0, description="Consecutive scans of a spinning lidar are grouped into chunks of this many seconds, one 'run' each in the adjustment")
    max_points_per_chunk: int = Field(40_000, ge=1000, description="Points of a chunk kept for the adjustment (thinned uniformly)")
    min_pair_separation_s: float = Field(5.0, ge=0, description="Chunks are matched only when their mid-times are further apart than this (the same wall going out and coming back), so that consecutive overlapping scans do not glue the trajectory to itself")
    patch_max_rms_m: float = Field(0.05, gt=0, description="Largest patch RMS for spinning-lidar chunks (range noise 1-3 cm); replaces [patches] max_rms_m for them")
    patch_max_flatness: float = Field(0.15, gt=0, lt=1, description="Largest flatness (smallest / middle eigenvalue's square root) of a spinning-lidar patch; replaces [patches] max_flatness for them (a wall seen head-on carries the whole range noise across its plane)")
    boresight_prior_sigma_deg: float = Field(5.0, gt=0, description="Weak prior of a spinning lidar's boresight around its nominal, deg (the nominal may be degrees off)")
    select_correlation_time: bool = Field(False, description="Let the evidence choose the prior's correlation times for a spinning lidar too (replaces [solver] select_correlation_time for it). Off: measured on the simulated spinning drive, it chose 5 s cross-track and the lever arm's y went from -0.4 mm (sigma 17.5) to 7.2 mm (sigma 3.3)")
    time_offset_rounds: int = Field(5, ge=1, description="Most Gauss-Newton steps of the clock offset (with the graph's unknowns) on fresh associations before it becomes a variable of the graph")
    round_iterations: int = Field(8, ge=1, description="Most outer iterations of each solve with the clock offset a variable of the graph (it starts from the steps' estimate; the whole real Leo drive needs 4, the spinning demo 3)")
    time_offset_coarse_s: float = Field(0.001, gt=0, description="The steps on fresh associations (Cauchy, no residual gate) end once one moves the clock offset less than this; from there the offset is a variable of the graph, and a solve that moves it further than this has the geometry rebuilt at its offset and solves again (the fresh-association steps settle off the solve's optimum: -0.53 ms at 3.5 sigma on the spinning demo with perfect navigation), s")
    time_offset_refine_rounds: int = Field(2, ge=0, description="Most rebuilds of the geometry at the offset the graph moved to (each followed by a solve)")
    time_offset_prior_sigma_s: float = Field(0.01, gt=0, description="Weak prior of the clock offset's variable around the offset its geometry was built at, s")
    odometry_factors: Literal["weak", "all", "off"] = Field("weak", description="kiss-icp's lidar motion over a node step joins the graph as a relative-pose factor, weighted by its spread against the navigation where the smrmsg is low: 'weak' on the steps where the smrmsg is raised (a GNSS outage is bridged by the lidar itself), 'all' on every step, 'off' on none")
    odometry_gate: float = Field(5.0, gt=0, description="Odometry steps further than this many sigmas from the navigation at the starting mounting are left out (a registration that slipped)")


class TileConfig(_Section):
    enabled: bool = Field(False, description="Cut the association (georeferencing, patches, matching) into square tiles run on Dask; the same result as in one process")
    size_m: float = Field(200.0, gt=0, description="Edge of a tile in the local frame, m")
    halo_m: float = Field(5.0, gt=0, description="Shots this close to a tile are held by it too, m: at least 2 patch cells; the tiles are planned again when the estimate moves shots by more than the halo less 1.5 cells")
    scheduler: str | None = Field(None, description="Address of a running dask.distributed scheduler (tcp://host:8786); without it a local cluster")
    workers: int = Field(0, ge=0, description="Processes of the local cluster; 0: one per core")


class MemoryConfig(_Section):
    shots: Literal["auto", "ram", "disk"] = Field("auto", description="Where a drive's per-shot arrays (scanner points, times, the navigation at each shot: about 92 B a point) live: 'ram', or 'disk' as memory-mapped scratch files that the operating system pages in and out, so that no stage holds the whole drive in the process's memory and the tiles' workers on this machine map the same files; 'auto': disk above auto_disk_points")
    auto_disk_points: int = Field(20_000_000, ge=0, description="With shots = 'auto', drives of more points than this keep their shots on disk")
    scratch_dir: str | None = Field(None, description="Folder for the shot store's temporary files (removed at the end); default: the system's temporary folder (TMPDIR)")


class ProjectConfig(_Section):
    frame: FrameConfig = Field(default_factory=FrameConfig, description="Coordinate frames")
    trajectory: TrajectoryConfig = Field(..., description="The IMU/GNSS navigation solution")
    scanner: list[ScannerConfig] = Field(..., min_length=1, description="Scanners and their runs")
    patches: PatchConfig = Field(default_factory=PatchConfig, description="Plane patch extraction")
    matching: MatchingConfig = Field(default_factory=MatchingConfig, description="Patch correspondences")
    solver: SolverConfig = Field(default_factory=SolverConfig, description="Factor graph and solver")
    output: OutputConfig = Field(default_factory=OutputConfig, description="Outputs")
    spinning: SpinningConfig = Field(default_factory=SpinningConfig, description="Spinning lidars (scans): chunks, pairs, clock offset")
    tiles: TileConfig = Field(default_factory=TileConfig, description="Tiles of the association on Dask (city-scale drives)")
    memory: MemoryConfig = Field(default_factory=MemoryConfig, description="Where the drive's shots live: memory or memory-mapped scratch files")

    @model_validator(mode="after")
    def _halo_holds_two_cells(self) -> ProjectConfig:
        cells = 2.0 * self.patches.cell_size_m
        if self.tiles.halo_m < cells:
            raise ValueError(f"tiles.halo_m = {self.tiles.halo_m:g} is below two patch cells "
                             f"(patches.cell_size_m = {self.patches.cell_size_m:g}); give at "
                             f"least {cells:g}")
        return self


class Project(BaseModel):
    """A loaded project: the validated configuration and the folder its paths are relative to."""

    model_config = ConfigDict(arbitrary_types_allowed=True)
    config: ProjectConfig
    path: Path

    @property
    def base_dir(self) -> Path:
        return self.path.parent

    def resolve(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else (self.base_dir / p)


def _key(loc: tuple[int | str, ...]) -> str:
    """A location as the user wrote it: ``scanner[0].lever_arm_m``, ``solver.mode``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _model_at(root: type[BaseModel], loc: tuple[int | str, ...]) -> type[BaseModel] | None:
    """The model of the table at ``loc`` below ``root`` (list items included), or None."""
    model: Any = root
    for part in loc:
        if isinstance(part, int):
            continue
        info = model.model_fields.get(part) if isinstance(model, type) else None
        if info is None:
            return None
        model = info.annotation
        while typing.get_origin(model) is not None:  # list[ScannerConfig] -> ScannerConfig
            args = [a for a in typing.get_args(model) if a is not type(None)]
            if not args:
                return None
            model = args[0]
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


def _close(name: str, candidates: list[str]) -> str | None:
    found = difflib.get_close_matches(name, candidates, n=1, cutoff=0.6)
    return found[0] if found else None


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _problem(err: dict, root: type[BaseModel] | None, suggested: list[tuple]) -> str | None:
    """One problem of a ValidationError as a short phrase; None for one already explained."""
    loc = tuple(err["loc"])
    kind, key = err["type"], _key(loc)
    parent = _model_at(root, loc[:-1]) if root is not None else None
    if kind == "extra_forbidden":
        match = _close(str(loc[-1]), list(parent.model_fields)) if parent is not None else None
        if match is not None:
            suggested.append((*loc[:-1], match))
        if len(loc) == 1 and isinstance(err["input"], dict | list):
            brackets = "[[{}]]" if isinstance(err["input"], list) else "[{}]"
            text = f"{brackets.format(key)}: unknown section"
            return text + (f"; did you mean {brackets.format(match)}?" if match else "")
        if match is not None:
            return f"unknown key {key} (did you mean {match}?)"
        return f"unknown key {key}"
    if kind == "missing":
        if loc in suggested:
            return None
        if len(loc) == 1:
            return f"missing section [{'[scanner]' if key == 'scanner' else key}]"
        return f"missing key {key}"
    message = re.sub(r"^(Value|Assertion) error, ", "", err["msg"]).replace("\n", " ")
    if key == "scanner" and kind == "list_type":
        return f"{key}: {message}; write each scanner as a [[scanner]] table"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        message = "must be a table"
    got = err.get("input")
    shown = "" if isinstance(got, dict | list) or got is None else f" (got {_shown(got)})"
    return f"{key}: {message}{shown}"


def format_validation_error(source: str, exc: ValidationError, hint: str = "",
                            model: type[BaseModel] | None = None) -> str:
    """Every problem of a pydantic ValidationError in one line: ``source: a; b; c``.

    Unknown keys name the closest key of their section (``unknown key scanner[0].lever_arm_mm
    (did you mean lever_arm_m?)``) when ``model``, the validated root model, is given; a missing
    key that such a suggestion already names is not repeated. ``hint`` ends the line when some
    key is unknown without a close match.
    """
    errors = exc.errors()
    suggested: list[tuple] = []
    # unknown keys first: their suggestions decide which missing keys are already explained
    errors = sorted(errors, key=lambda e: e["type"] != "extra_forbidden")
    problems = [p for p in (_problem(e, model, suggested) for e in errors) if p is not None]
    unmatched = sum(e["type"] == "extra_forbidden" for e in errors) > len(suggested)
    return f"{source}: " + "; ".join(problems) + (hint if unmatched else "")


def parse_config(data: dict, *, source: str = "config") -> ProjectConfig:
    """Validate a configuration dictionary, raising one ConfigError that lists every problem."""
    try:
        return ProjectConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(
            source, exc, " (`graphcal config` lists every key)", ProjectConfig)) from None


def _syntax_error(path: Path, text: str, exc: tomllib.TOMLDecodeError) -> ConfigError:
    """``path:line:column: not valid TOML: why``, for a TOML decode error."""
    message = str(exc)
    at = re.search(r" \(at line (\d+), column (\d+)\)$", message)
    if at is not None:
        line, column = int(at[1]), int(at[2])
        message = message[:at.start()]
    else:  # "(at end of document)": the last line, after its last character
        message = re.sub(r" \(at end of document\)$", "", message)
        lines = text.split("\n")
        line, column = len(lines), len(lines[-1]) + 1
        message += " at the end of the file"
    return ConfigError(f"{path}:{line}:{column}: not valid TOML: {message}; fix the syntax there")


def read_toml(path: str | Path, kind: str) -> dict:
    """The table of a TOML file; a missing, binary or malformed file is a ConfigError naming it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: {kind} not found")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (UTF-8) TOML file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {kind} ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _syntax_error(path, text, exc) from None


def load_project(path: str | Path, overrides: dict | None = None) -> Project:
    """Read and validate a TOML project file; ``overrides`` are merged per section."""
    path = Path(path)
    data = read_toml(path, "project file")
    for section, values in (overrides or {}).items():
        if isinstance(data.setdefault(section, {}), dict):  # else validation names the section
            data[section].update(values)
    return Project(config=parse_config(data, source=str(path)), path=path.resolve())


def describe_defaults() -> list[tuple[str, str, str]]:
    """(key, default, description) of every setting, for `graphcal config`."""
    rows: list[tuple[str, str, str]] = []

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, info in model.model_fields.items():
            ann = info.annotation
            if isinstance(ann, type) and issubclass(ann, BaseModel):
                walk(ann, f"{prefix}{name}.")
                continue
            if name == "scanner":
                walk(ScannerConfig, "[[scanner]].")
                continue
            default = "(required)" if info.is_required() else repr(info.get_default(call_default_factory=True))
            rows.append((f"{prefix}{name}", default, info.description or ""))

    walk(ProjectConfig, "")
    return rows
