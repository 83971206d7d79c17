"""The simulation config: one pydantic model per part of the simulated survey, all with defaults.

An empty TOML file is a valid simulation config (the defaults are the demo). Unknown keys and bad
values are a :class:`~graphcal.errors.ConfigError` that names the key.

Street frame (used throughout graphcal.simulate): u along the street towards ``street_azimuth_deg``
(clockwise from true north), v to the left of +u, z up; its origin is the site origin at the
centre of the street. "forward" runs drive towards +u, "reverse" runs towards -u; the "left" side
of the street is +v (the left of a forward run). In a ``[city]`` the same frame is the grid's:
u along the grid's first street direction, its origin at the grid's centre; intersection
[i, j] lies at u = (i - blocks[0] / 2) block_size_m[0], v = (j - blocks[1] / 2) block_size_m[1].
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from graphcal.config import format_validation_error, read_toml
from graphcal.errors import ConfigError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


Range = list[float]


def _check_range(value: Range, name: str) -> None:
    if len(value) != 2 or value[0] > value[1]:
        raise ValueError(f"{name} must be [min, max] with min <= max")


class SiteConfig(_Section):
    lat_deg: float = Field(48.6633, ge=-84, le=84, description="Latitude of the site origin (street centre), deg")
    lon_deg: float = Field(15.6567, ge=-180, le=180, description="Longitude of the site origin, deg")
    height_m: float = Field(355.0, description="Ellipsoidal height of the road at the site origin, m")
    street_azimuth_deg: float = Field(78.0, description="Azimuth of the street axis +u, deg clockwise from true north")
    crs: str | None = Field(None, description="CRS of the exported points; default: the WGS84 UTM zone of the site")


class WorldConfig(_Section):
    street_length_m: float = Field(180.0, gt=10, description="Length of the built-up street, m")
    building_sides: Literal["left", "right", "both"] = Field("left", description="Street side(s) with buildings (left = +v, the left of a forward run)")
    setback_m: Range = Field([9.0, 16.0], description="Distance street axis -> facade, [min, max] m")
    building_width_m: Range = Field([10.0, 24.0], description="Facade width along the street, [min, max] m")
    building_depth_m: Range = Field([8.0, 14.0], description="Building depth across the street, [min, max] m")
    building_gap_m: Range = Field([1.0, 8.0], description="Gap between neighbouring buildings, [min, max] m")
    eave_height_m: Range = Field([4.0, 10.0], description="Wall height above the ground, [min, max] m")
    roof_pitch_deg: Range = Field([30.0, 50.0], description="Pitch of gable roofs, [min, max] deg")
    roof_types: list[Literal["flat", "gable_parallel", "gable_perpendicular"]] = Field(
        ["flat", "gable_parallel", "gable_parallel", "gable_perpendicular"], min_length=1,
        description="Roof types drawn at random (repeat one to weight it): flat, gable with the ridge along or across the street")
    turned_fraction: float = Field(0.35, ge=0, le=1, description="Fraction of buildings turned in plan")
    max_turn_deg: float = Field(15.0, ge=0, le=45, description="Largest turn of a building in plan, deg")
    cross_slope: float = Field(0.02, ge=-0.2, le=0.2, description="Ground slope across the street (dz/dv)")
    grade: float = Field(0.01, ge=-0.2, le=0.2, description="Ground slope along the street (dz/du)")
    trees_per_100m: float = Field(6.0, ge=0, description="Trees per 100 m and side with buildings")
    cars_per_100m: float = Field(5.0, ge=0, description="Parked cars per 100 m and side with buildings")
    poles_per_100m: float = Field(4.0, ge=0, description="Poles per 100 m and side with buildings")
    sidewalk_offset_m: float = Field(6.0, gt=0, description="Distance street axis -> trees and poles, m")
    parking_offset_m: float = Field(4.3, gt=0, description="Distance street axis -> parked car centres, m")

    @model_validator(mode="after")
    def _ranges(self) -> WorldConfig:
        for name in ("setback_m", "building_width_m", "building_depth_m", "building_gap_m",
                     "eave_height_m", "roof_pitch_deg"):
            _check_range(getattr(self, name), name)
        if self.setback_m[0] < self.sidewalk_offset_m + 1.0:
            raise ValueError("setback_m must start at least 1 m beyond sidewalk_offset_m")
        return self


class DriveConfig(_Section):
    speed_mps: float = Field(10.0, gt=0, le=40, description="Speed along the street during the runs, m/s")
    turn_speed_mps: float = Field(4.0, gt=0, le=20, description="Speed in the U-turns, m/s")
    lane_offset_m: float = Field(1.75, ge=0, description="Distance street axis -> lane centre (right-hand traffic), m")
    uturn_radius_m: float = Field(7.0, gt=2, description="Radius of the U-turns beyond the street ends, m")
    lead_m: float = Field(25.0, ge=5, description="Straight drive before and after the built-up street, m")
    imu_height_m: float = Field(2.0, gt=0, description="Height of the IMU above the road, m")
    rate_hz: float = Field(200.0, gt=0, description="Trajectory sample rate, Hz")
    start_time_s: float = Field(388800.0, ge=0, lt=604800, description="Trajectory start, GPS seconds of the week")
    gps_week: int = Field(2300, ge=0, description="GPS week of the survey")
    suspension_deg: list[float] = Field([0.15, 0.10], min_length=2, max_length=2, description="Amplitude of the suspension's roll and pitch motion, deg")
    wander_angle_deg: float = Field(0.0, description="Wander angle at the site origin, deg; non-zero follows a wander-azimuth mechanisation")
    lane_changes: int = Field(0, ge=0, le=10, description="Lane changes per pass over the built-up street (to the other lane and back, alternately), evenly spaced")
    lane_change_length_m: float = Field(25.0, gt=2, description="Length of one lane change along the street, m")


class RunWindow(_Section):
    run: int = Field(..., ge=1, description="Run (1-based) the window lies in")
    start_fraction: float = Field(0.3, ge=0, le=1, description="Start of the window as a fraction of the run's time span")
    end_fraction: float = Field(0.7, ge=0, le=1, description="End of the window as a fraction of the run's time span")

    @model_validator(mode="after")
    def _window(self) -> RunWindow:
        if self.end_fraction <= self.start_fraction:
            raise ValueError("end_fraction must be larger than start_fraction")
        return self


class WeakGnssSegment(RunWindow):
    ramp_s: float = Field(4.0, ge=0, description="Time over which the sigma ramps up and back down (inside the segment), s")
    position_sigma_m: list[float] = Field([0.2, 0.2, 0.3], min_length=3, max_length=3, description="North/east/down position sigma on the plateau, m")
    attitude_sigma_deg: list[float] = Field([0.01, 0.01, 0.03], min_length=3, max_length=3, description="Roll/pitch/heading sigma on the plateau, deg")


class NavigationConfig(_Section):
    position_sigma_m: list[float] = Field([0.02, 0.02, 0.03], min_length=3, max_length=3, description="North/east/down position error sigma (good GNSS), m")
    attitude_sigma_deg: list[float] = Field([0.005, 0.005, 0.015], min_length=3, max_length=3, description="Roll/pitch/heading error sigma (good GNSS), deg")
    correlation_time_s: float = Field(15.0, gt=0, description="Correlation time of the Gauss-Markov navigation errors (first or second order), s")
    smrmsg_rate_hz: float = Field(1.0, gt=0, description="Rate of the smrmsg accuracy records, Hz")
    weak_gnss: list[WeakGnssSegment] = Field([], description="Weak-GNSS (urban canyon) segments")
    error_model: Literal["gauss_markov_2", "gauss_markov_1", "sinusoids", "random_walk"] = Field(
        "gauss_markov_2", description="Unit process of the errors: smooth second-order or first-order Gauss-Markov, a sum of sinusoids, or second-order Gauss-Markov with random-walk stretches")
    sinusoid_period_s: Range = Field([6.0, 60.0], description="error_model sinusoids: periods drawn log-uniformly from [min, max], s")
    sinusoid_count: int = Field(3, ge=1, le=20, description="error_model sinusoids: sinusoids per axis")
    random_walk_windows: list[RunWindow] = Field([], description="error_model random_walk: windows where the error drifts; none: one window per run (random_walk_fraction)")
    random_walk_fraction: float = Field(0.4, gt=0, le=1, description="error_model random_walk without random_walk_windows: each run drifts over this fraction of its time span, placed at random")
    heading_factor: float = Field(1.0, ge=0, description="True heading error = this times the heading sigma the smrmsg is based on")
    smrmsg_scale: float = Field(1.0, gt=0, description="The smrmsg reports sigma times this (< 1 optimistic, > 1 pessimistic); the true errors keep their sigma")
    smrmsg_constant_in_weak: bool = Field(False, description="The smrmsg stays at the nominal sigma inside weak-GNSS segments (a lying INS)")
    zero_errors: bool = Field(False, description="Perfect navigation (no error at all) while the smrmsg still reports the sigmas")

    @model_validator(mode="after")
    def _periods(self) -> NavigationConfig:
        _check_range(self.sinusoid_period_s, "sinusoid_period_s")
        if self.sinusoid_period_s[0] <= 0:
            raise ValueError("sinusoid_period_s must be positive")
        return self


class ScannerSimConfig(_Section):
    name: str = Field("VZ-400", min_length=1, description="Scanner name in the project file")
    lever_arm_m: list[float] = Field([0.209, -0.008, -0.204], min_length=3, max_length=3, description="IMU origin to scanner origin, body frame, m (true and nominal)")
    rotation: list[list[float]] = Field([[1, 0, 0], [0, -1, 0], [0, 0, -1]], description="Nominal rotation C scanner -> body")
    true_boresight_rpy_deg: list[float] = Field([0.05, -0.03, 0.12], min_length=3, max_length=3, description="True boresight roll, pitch, yaw, deg")
    nominal_boresight_rpy_deg: list[float] = Field([0.0, 0.0, 0.0], min_length=3, max_length=3, description="Boresight the exported points are georeferenced with, deg")
    line_rate_hz: float = Field(100.0, gt=0, description="Scan lines per second")
    angular_step_deg: float = Field(0.3, gt=0, le=10, description="Line angle between consecutive shots, deg")
    pulse_rate_hz: float = Field(300_000.0, gt=0, description="Laser pulse repetition rate; shots of a line are 1/pulse_rate apart")
    line_angle_min_deg: float = Field(-40.0, ge=-90, le=90, description="Lowest line angle (elevation above the SOCS x-y plane), deg")
    line_angle_max_deg: float = Field(60.0, ge=-90, le=90, description="Highest line angle, deg")
    range_noise_m: float = Field(0.005, ge=0, description="Gaussian range noise along the beam (1 sigma), m")
    min_range_m: float = Field(1.5, ge=0, description="Shortest range measured, m")
    max_range_m: float = Field(250.0, gt=0, description="Longest range measured, m")

    @model_validator(mode="after")
    def _scan(self) -> ScannerSimConfig:
        if self.line_angle_max_deg <= self.line_angle_min_deg:
            raise ValueError("line_angle_max_deg must be larger than line_angle_min_deg")
        shots = int((self.line_angle_max_deg - self.line_angle_min_deg) / self.angular_step_deg) + 1
        if shots / self.pulse_rate_hz > 1.0 / self.line_rate_hz:
            raise ValueError(f"a line of {shots} shots at pulse_rate_hz does not fit into one "
                             "line period; raise pulse_rate_hz or angular_step_deg, or lower "
                             "line_rate_hz")
        return self


class SpinningLidarSimConfig(_Section):
    """A spinning lidar (Velodyne / Ouster-like) scanning the whole drive, written as PCD scans."""

    name: str = Field("VLP-16", min_length=1, description="Lidar name in the project file")
    rings: Literal[16, 32, 64, 128] = Field(16, description="Laser rings (beams), evenly spread over vertical_fov_deg")
    vertical_fov_deg: Range = Field([-15.0, 15.0], description="Elevation of the lowest and highest ring, deg")
    rate_hz: Literal[10, 20] = Field(10, description="Revolutions per second")
    columns: int = Field(1800, ge=36, le=4096, description="Firing columns per revolution (azimuth steps); all rings of a column fire together")
    range_noise_m: float = Field(0.02, ge=0, le=0.1, description="Gaussian range noise along the beam (1 sigma), m")
    min_range_m: float = Field(1.0, ge=0, description="Shortest range measured, m")
    max_range_m: float = Field(100.0, gt=0, description="Longest range measured, m")
    scan_stride: int = Field(1, ge=1, description="Write every n-th revolution (keeps a long drive small)")
    rotation: list[list[float]] = Field([[1, 0, 0], [0, -1, 0], [0, 0, -1]], description="Axis rotation C lidar -> body (x forward, y left, z up on an x forward, y right, z down IMU)")
    true_boresight_rpy_deg: list[float] = Field([1.5, -1.2, 2.4], min_length=3, max_length=3, description="True R_body_lidar = Rbore(roll, pitch, yaw) C: how far the mounting is off the nominal C, deg")
    lever_arm_m: list[float] = Field([0.45, -0.1, -0.6], min_length=3, max_length=3, description="True lever arm IMU -> lidar origin, body frame, m")
    nominal_lever_arm_error_m: list[float] = Field([0.02, -0.015, 0.025], min_length=3, max_length=3, description="Nominal lever arm in the project file = true + this, m")
    time_offset_s: float = Field(0.007, ge=-0.1, le=0.1, description="Lidar clock offset: a point stamped t was measured at t - time_offset_s")
    write_rotation: bool = Field(True, description="Write the nominal rotation C into the project file (false: omitted, unknown mounting)")

    @model_validator(mode="after")
    def _lidar(self) -> SpinningLidarSimConfig:
        _check_range(self.vertical_fov_deg, "vertical_fov_deg")
        if self.max_range_m <= self.min_range_m:
            raise ValueError("max_range_m must be larger than min_range_m")
        return self


class RunConfig(_Section):
    direction: Literal["forward", "reverse"] = Field(..., description="forward: towards street_azimuth_deg; reverse: the opposite way")
    frame_angle_deg: float = Field(..., ge=0, lt=360, description="Frame angle of the 2D line scan: 90 looks left, 270 right, 60 left-forward")


def _default_runs() -> list[RunConfig]:
    return [RunConfig(direction=d, frame_angle_deg=a) for d, a in
            (("forward", 90), ("reverse", 270), ("forward", 60), ("reverse", 240),
             ("forward", 120), ("reverse", 300))]


class CanyonConfig(_Section):
    """One street of the city built up with tall buildings close to the road: GNSS degrades there."""

    street: str = Field("u1", pattern=r"^[uv][0-9]+$", description="The canyon street: u<j> runs along u through the j-th row of intersections (u0 at the -v edge), v<i> along v through the i-th column (v0 at the -u edge)")
    eave_height_m: Range = Field([16.0, 26.0], description="Wall height of its buildings, [min, max] m")
    setback_m: Range = Field([7.5, 9.5], description="Distance street axis -> facade on the canyon street, [min, max] m")
    building_gap_m: Range = Field([0.0, 1.5], description="Gap between its buildings (a closed row), [min, max] m")
    turned_fraction: float = Field(0.0, ge=0, le=1, description="Fraction of its buildings turned in plan")
    position_sigma_m: list[float] = Field([0.25, 0.25, 0.35], min_length=3, max_length=3, description="North/east/down navigation sigma while driving along the canyon, m")
    attitude_sigma_deg: list[float] = Field([0.01, 0.01, 0.03], min_length=3, max_length=3, description="Roll/pitch/heading navigation sigma while driving along the canyon, deg")
    ramp_s: float = Field(3.0, ge=0, description="Time over which the sigma ramps up after entering and down before leaving, s")

    def world(self, base: WorldConfig) -> WorldConfig:
        """The street settings of the canyon: ``base`` with this section's building keys."""
        keys = ("eave_height_m", "setback_m", "building_gap_m", "turned_fraction")
        return WorldConfig.model_validate({**base.model_dump(), **{k: getattr(self, k) for k in keys}})


class CityRunConfig(_Section):
    nodes: list[list[int]] = Field(..., min_length=2, description="Intersections [i, j] the run drives through in order (i along u, j along v, from 0 at the -u / -v edge); consecutive ones on one street; first = last: a loop")
    frame_angle_deg: float = Field(..., ge=0, lt=360, description="Frame angle of the 2D line scan: 90 looks left, 270 right, 60 left-forward")

    @model_validator(mode="after")
    def _nodes(self) -> CityRunConfig:
        for node in self.nodes:
            if len(node) != 2:
                raise ValueError(f"node {node} must be [i, j]")
        for a, b in zip(self.nodes[:-1], self.nodes[1:]):
            if (a[0] != b[0]) == (a[1] != b[1]):
                raise ValueError(f"nodes {a} -> {b} are not on one street (change i or j, not both)")
        for a, b, c in zip(self.nodes[:-2], self.nodes[1:-1], self.nodes[2:]):
            if (b[0] - a[0]) * (c[0] - b[0]) + (b[1] - a[1]) * (c[1] - b[1]) < 0:
                raise ValueError(f"the run turns back at node {b}; drive around a block instead")
        return self


def _default_city_runs() -> list[CityRunConfig]:
    loop = [[1, 0], [2, 0], [2, 1], [1, 1], [1, 0]]
    return [CityRunConfig(nodes=[[0, 1], [3, 1]], frame_angle_deg=90.0),
            CityRunConfig(nodes=loop, frame_angle_deg=90.0),
            CityRunConfig(nodes=loop[::-1], frame_angle_deg=270.0),
            CityRunConfig(nodes=[[1, 2], [1, 0]], frame_angle_deg=60.0),
            CityRunConfig(nodes=[[3, 1], [0, 1]], frame_angle_deg=240.0)]


class CityConfig(_Section):
    """A street grid: blocks with building rows along both sides of every street (see city.py)."""

    blocks: list[int] = Field([3, 2], min_length=2, max_length=2, description="Blocks along u and along v; the streets run between them and around the grid")
    block_size_m: list[float] = Field([110.0, 100.0], min_length=2, max_length=2, description="Distance between street axes along u and along v, m")
    corner_clearance_m: float = Field(12.0, gt=0, description="No building or clutter of a street nearer to a crossing street's axis than this, m")
    turn_radius_m: float = Field(9.0, gt=2, description="Radius of the turns at intersections, measured on the street axis (right turns are a lane tighter, left turns a lane wider), m")
    lateral_acceleration_mps2: float = Field(2.0, gt=0, le=6, description="Largest lateral acceleration in turns (sets the turn speed), m/s^2")
    acceleration_mps2: float = Field(1.0, gt=0, le=5, description="Largest acceleration and deceleration along the path, m/s^2")
    body_lean_deg_per_mps2: float = Field(0.4, ge=0, le=3, description="Body roll per m/s^2 of lateral acceleration (outwards) and pitch per m/s^2 along the path (nose down when braking), deg")
    canyon: CanyonConfig | None = Field(None, description="A street canyon (tall buildings, weak GNSS while driving along it): give a [city.canyon] section")
    runs: list[CityRunConfig] = Field(default_factory=_default_city_runs, min_length=1, description="Runs in driving order; a run that does not start where the previous one ended is reached by the shortest transit (not scanned)")

    @model_validator(mode="after")
    def _grid(self) -> CityConfig:
        n_u, n_v = self.blocks
        if n_u < 1 or n_v < 1:
            raise ValueError("blocks must be at least [1, 1]")
        if min(self.block_size_m) < 2 * self.corner_clearance_m + 20.0:
            raise ValueError("block_size_m must leave at least 20 m of built-up street between "
                             "the corner clearances (2 corner_clearance_m + 20)")
        if self.turn_radius_m > self.corner_clearance_m - 1.0:
            raise ValueError("turn_radius_m must be at least 1 m below corner_clearance_m (the "
                             "turn must not reach the parked cars)")
        for k, run in enumerate(self.runs, start=1):
            for i, j in run.nodes:
                if not (0 <= i <= n_u and 0 <= j <= n_v):
                    raise ValueError(f"runs[{k}]: node [{i}, {j}] is outside the grid "
                                     f"(i in 0..{n_u}, j in 0..{n_v})")
        if self.canyon is not None:
            axis, index = self.canyon.street[0], int(self.canyon.street[1:])
            if index > (n_v if axis == "u" else n_u):
                raise ValueError(f"canyon.street {self.canyon.street} is not a street of the grid "
                                 f"(u0..u{n_v}, v0..v{n_u})")
        return self


class OutputSimConfig(_Section):
    laz: bool = Field(False, description="Write LAZ instead of LAS")
    scanner_frame: bool = Field(False, description="Also write each run in the scanner frame (run_<k>_socs.las)")
    intensity: bool = Field(True, description="Write an intensity from reflectance, incidence and range")
    scale_m: float = Field(0.001, gt=0, le=0.01, description="LAS coordinate scale, m")


class SimulationConfig(_Section):
    """Root of the simulation config (the sections of a simulation TOML file)."""

    seed: int = Field(1, ge=0, description="Seed of the world, the navigation errors and the range noise")
    site: SiteConfig = Field(default_factory=SiteConfig, description="Where the street is")
    world: WorldConfig = Field(default_factory=WorldConfig, description="Buildings, ground and clutter")
    drive: DriveConfig = Field(default_factory=DriveConfig, description="The true trajectory")
    navigation: NavigationConfig = Field(default_factory=NavigationConfig, description="Errors of the navigation solution")
    scanner: ScannerSimConfig = Field(default_factory=ScannerSimConfig, description="The VZ-400 in 2D line mode")
    runs: list[RunConfig] = Field(default_factory=_default_runs, min_length=1, description="Runs in driving order")
    output: OutputSimConfig = Field(default_factory=OutputSimConfig, description="Output files")
    lidar: SpinningLidarSimConfig | None = Field(None, description="A spinning lidar instead of the line scanner: PCD scans of the whole drive (graphcal.simulate.spinning)")
    city: CityConfig | None = Field(None, description="A street grid instead of one street (graphcal.simulate.city): the runs are [[city.runs]], site.street_azimuth_deg is the azimuth of the grid's u axis")

    @property
    def scan_runs(self) -> list[RunConfig] | list[CityRunConfig]:
        """The runs that are scanned, in driving order: ``city.runs`` in a city, else ``runs``."""
        return self.city.runs if self.city is not None else self.runs

    @model_validator(mode="after")
    def _weak_runs(self) -> SimulationConfig:
        nav = self.navigation
        n_runs = len(self.scan_runs)
        for key, windows in (("weak_gnss", nav.weak_gnss),
                             ("random_walk_windows", nav.random_walk_windows)):
            for seg in windows:
                if seg.run > n_runs:
                    raise ValueError(f"navigation.{key}: run {seg.run} does not exist "
                                     f"({n_runs} runs)")
        return self

    @model_validator(mode="after")
    def _city_keys(self) -> SimulationConfig:
        if self.city is None:
            return self
        unused = ["[[runs]]"] if "runs" in self.model_fields_set else []
        unused += [f"world.{k}" for k in ("street_length_m", "building_sides")
                   if k in self.world.model_fields_set]
        unused += [f"drive.{k}" for k in ("uturn_radius_m", "lane_changes", "lane_change_length_m",
                                          "turn_speed_mps")
                   if k in self.drive.model_fields_set]
        if unused:
            raise ValueError(f"{', '.join(unused)} do not apply to a [city] (its streets are "
                             "built up on both sides, its runs are [[city.runs]], its turns "
                             "follow [city]); remove them")
        if self.city.turn_radius_m - self.drive.lane_offset_m < 3.0:
            raise ValueError("city.turn_radius_m must exceed drive.lane_offset_m by 3 m (the "
                             "radius of a right turn)")
        return self


def parse_simulation_config(data: dict, *, source: str = "simulation config") -> SimulationConfig:
    """Validate a simulation config dictionary, raising ConfigError naming the key."""
    try:
        return SimulationConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None


def load_simulation_config(path: str | Path) -> SimulationConfig:
    """Read and validate a simulation TOML file (every key has a default: an empty file works)."""
    return parse_simulation_config(read_toml(path, "simulation config"), source=str(path))
