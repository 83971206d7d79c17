"""The platform: the true drive along the street, and the errors of its navigation solution.

True trajectory
    Back-and-forth passes along the street axis on the right-hand lane, joined by U-turns beyond
    the street ends (an S-curve out, a semicircle of ``uturn_radius_m``). Speed is
    ``speed_mps`` over the built-up street and eases smoothly (raised cosine) down to
    ``turn_speed_mps`` in the turns. The body follows the road plane (roll and pitch from the
    cross-slope and grade) plus a small suspension sway; heading is along the path. The IMU is
    ``imu_height_m`` above the road along its normal. Each run is the time window of one pass while
    the vehicle is over the built-up street, |u| <= street_length / 2. A city's drive through a
    street grid (:mod:`graphcal.simulate.city`) plans its own path and speed
    (:class:`PathPlan`) and shares the rest (:func:`drive_along_path`).

Navigation errors (an Applanix POS LV 420-like post-processed solution, and variations on it)
    Six independent correlated processes (north, east, down position; roll, pitch, heading),
    each ``x(t) = f * sigma(t) * g(t)`` with a unit-RMS process ``g`` chosen by
    ``error_model`` and ``f`` = ``heading_factor`` for heading, 1 otherwise (0 everywhere with
    ``zero_errors``: perfect navigation). The unit processes (:func:`unit_error_process`):

    ``gauss_markov_2`` (default)
        a critically damped second-order Gauss-Markov process (:func:`smooth_gauss_markov`) of
        correlation time about ``tau``: smooth like the error of an integrated, smoothed
        INS/GNSS solution (a first-order process would jitter by millimetres within a patch's
        tenth of a second, which no navigation solution does), with standard deviation exactly 1
        at each epoch;
    ``gauss_markov_1``
        a first-order Gauss-Markov process of time constant ``tau`` (:func:`gauss_markov`, exact
        discretisation): continuous, but rough at the sample rate;
    ``sinusoids``
        per axis a sum of ``sinusoid_count`` sinusoids with random phases, random weights and
        periods drawn log-uniformly from ``sinusoid_period_s`` (:func:`sinusoid_process`),
        scaled to unit RMS: deterministic, slowly varying, not a Gauss-Markov process at all;
    ``random_walk``
        the default process with random-walk stretches (:func:`add_random_walks`): inside
        ``random_walk_windows`` (or, without them, one window of ``random_walk_fraction`` of
        each run at a random place) the error integrates white noise (low-passed with
        a quarter-second time constant, so that it stays smooth) and drifts. The walk is pinned
        to zero at both window edges (a Brownian bridge) and the Gauss-Markov part fades out
        towards the middle as the walk's variance grows, so the sum is continuous, has
        variance 1 at every epoch and stays bounded.

    ``sigma(t)`` is the nominal sigma, raised smoothly (raised-cosine ramps) to the weak-GNSS
    plateau inside weak segments (``weak_gnss``, and a city's canyon passages: :class:`WeakWindow`), sampled at the smrmsg records and linearly interpolated between
    them (so that interpolating the smrmsg file gives the process sigma exactly; ramps shorter
    than a few smrmsg intervals are therefore smoothed).
    The smrmsg reports ``smrmsg_scale * sigma(t)`` (``smrmsg_scale`` < 1: optimistic, it claims
    less than the truth; > 1: pessimistic); with ``smrmsg_constant_in_weak`` it reports the
    nominal sigma inside weak segments too (an INS that does not admit its weak GNSS).
    ``heading_factor`` and ``zero_errors`` change the true error only, never the smrmsg.
    Navigation = truth + error: positions offset along the local north/east/down axes at the true
    position, attitude angles (roll, pitch, heading) offset directly. The SBET velocity is the
    true velocity; the smrmsg velocity RMS is the RMS rate of change of the unit position
    process times the reported position RMS.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from graphcal.geodesy import LocalFrame
from graphcal.io.sbet import velocity_ned_to_wander
from graphcal.rotations import matrix_to_rpy, rpy_to_matrix, so3_log
from graphcal.simulate.config import DriveConfig, NavigationConfig, RunConfig, WorldConfig
from graphcal.simulate.world import R_local_street
from graphcal.trajectory import LocalTrajectory, Trajectory, TrajectoryAccuracy

Array = NDArray[np.float64]

_PATH_STEP_M = 0.05


@dataclass
class Drive:
    """The true drive.

    Attributes
    ----------
    time : (N,) GPS seconds of week, uniform at the drive's rate.
    p_local : (N, 3) true IMU positions, local ENU metres.
    R_local_body : (N, 3, 3) true body-to-local rotations.
    v_local : (N, 3) true velocity, local ENU m/s.
    u : (N,) position along the street axis, metres (street frame).
    run_windows : (R, 2) start and end time of each run, GPS seconds of week.
    run_heading_deg : (R,) driving azimuth of each run, deg clockwise from north.
    """

    time: Array
    p_local: Array
    R_local_body: Array
    v_local: Array
    u: Array
    run_windows: Array
    run_heading_deg: Array

    def local_trajectory(self) -> LocalTrajectory:
        return LocalTrajectory(self.time, self.p_local, self.R_local_body, source="truth")


def _passes(runs: list[RunConfig]) -> tuple[list[int], list[int]]:
    """Directions (+1 forward, -1 reverse) of all passes, and the pass index of each run.

    Passes alternate; a run in the same direction as the previous pass gets a transit pass
    (driven without scanning) in between.
    """
    directions: list[int] = []
    run_pass: list[int] = []
    for run in runs:
        d = 1 if run.direction == "forward" else -1
        if directions and directions[-1] == d:
            directions.append(-d)
        directions.append(d)
        run_pass.append(len(directions) - 1)
    return directions, run_pass


def _path(directions: list[int], half_length: float, cfg: DriveConfig
          ) -> tuple[Array, NDArray[np.int64], NDArray[np.bool_]]:
    """Dense street-frame path (M, 2), pass index per sample, and whether it is on a run stretch."""
    lane, R = cfg.lane_offset_m, cfg.uturn_radius_m
    U = half_length + cfg.lead_m
    v_swing = lane - 2 * R                     # start of the semicircle (forward canonical)
    s_len = max(15.0, 3.0 * abs(v_swing + lane))
    pieces: list[Array] = []
    pass_id: list[NDArray[np.int64]] = []
    on_run: list[NDArray[np.bool_]] = []
    for k, d in enumerate(directions):
        u0 = -U if k == 0 else -(U + s_len)
        n = int(np.ceil((U - u0) / _PATH_STEP_M)) + 1
        u = np.linspace(u0, U, n)
        seg = np.stack([u, -lane + _lane_changes(u, half_length, cfg)], -1)  # canonical forward
        parts = [seg]
        run_part = [np.abs(u) <= half_length]
        if k < len(directions) - 1:
            n_s = int(np.ceil(s_len / _PATH_STEP_M)) + 1
            x = np.linspace(0.0, s_len, n_s)[1:]
            v = -lane + (v_swing + lane) * (1 - np.cos(np.pi * x / s_len)) / 2
            parts.append(np.stack([U + x, v], -1))
            n_c = int(np.ceil(np.pi * R / _PATH_STEP_M)) + 1
            a = np.linspace(-np.pi / 2, np.pi / 2, n_c)[1:-1]
            parts.append(np.stack([U + s_len + R * np.cos(a), v_swing + R + R * np.sin(a)], -1))
            run_part += [np.zeros(n_s - 1, bool), np.zeros(n_c - 2, bool)]
        piece = np.concatenate(parts) * d              # mirror (u, v) -> (-u, -v) for reverse
        pieces.append(piece)
        pass_id.append(np.full(len(piece), k))
        on_run.append(np.concatenate(run_part))
    return np.concatenate(pieces), np.concatenate(pass_id), np.concatenate(on_run)


def _lane_changes(u: Array, half_length: float, cfg: DriveConfig) -> Array:
    """Lateral offset (towards +v) of a pass with ``cfg.lane_changes`` lane changes, metres.

    The changes are evenly spaced over the built-up street, alternately to the other lane
    (2 x lane_offset_m to the left) and back, each a raised cosine over lane_change_length_m.
    """
    offset = np.zeros_like(u)
    n = cfg.lane_changes
    for k in range(n):
        u_k = -half_length + (k + 1) * 2.0 * half_length / (n + 1)
        step = _smooth_step((u - u_k) / cfg.lane_change_length_m + 0.5)
        offset += (1.0 if k % 2 == 0 else -1.0) * 2.0 * cfg.lane_offset_m * step
    return offset


def _smooth_step(x: Array) -> Array:
    """Raised cosine: 0 for x <= 0, 1 for x >= 1."""
    return (1.0 - np.cos(np.pi * np.clip(x, 0.0, 1.0))) / 2.0


def simulate_drive(drive: DriveConfig, world: WorldConfig, street_azimuth_deg: float,
                   runs: list[RunConfig], rng: np.random.Generator) -> Drive:
    """The true trajectory at ``drive.rate_hz`` (see the module docstring)."""
    half = world.street_length_m / 2
    directions, run_pass = _passes(runs)
    uv, pass_id, on_run = _path(directions, half, drive)
    step = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])

    # speed: cruise on the run stretches, easing to the turn speed within lead_m of them
    s_run = s[on_run]
    idx = np.clip(np.searchsorted(s_run, s), 1, len(s_run) - 1)
    dist = np.minimum(np.abs(s - s_run[idx - 1]), np.abs(s - s_run[idx]))
    dist[on_run] = 0.0
    w = 1.0 - _smooth_step(dist / (0.9 * drive.lead_m))
    speed = drive.turn_speed_mps + (drive.speed_mps - drive.turn_speed_mps) * w
    headings = np.mod([street_azimuth_deg + (0.0 if directions[p] > 0 else 180.0)
                       for p in run_pass], 360.0)
    return drive_along_path(PathPlan(uv, s, speed, pass_id, on_run, run_pass), drive, world,
                            street_azimuth_deg, rng, run_heading_deg=headings)


@dataclass
class PathPlan:
    """A planned drive: the path in the street (site) frame and the speed along it.

    Attributes
    ----------
    uv : (M, 2) dense path of the vehicle (lane centre), street frame metres.
    s : (M,) distance along the path, metres.
    speed : (M,) speed at each path sample, m/s.
    pass_id : (M,) pass (leg) each sample belongs to.
    on_run : (M,) whether the sample lies on a run stretch of its pass.
    run_pass : pass (leg) index of each run, in run order.
    curvature : (M,) signed curvature (1/m, positive turning left), or None: no body lean.
    lean_deg_per_mps2 : body roll per lateral and pitch per longitudinal acceleration, deg.
    """

    uv: Array
    s: Array
    speed: Array
    pass_id: NDArray[np.int64]
    on_run: NDArray[np.bool_]
    run_pass: list[int]
    curvature: Array | None = None
    lean_deg_per_mps2: float = 0.0


_LEAN_TIME_CONSTANT_S = 0.3


def drive_along_path(plan: PathPlan, drive: DriveConfig, world: WorldConfig,
                     street_azimuth_deg: float, rng: np.random.Generator, *,
                     run_heading_deg: Array | None = None) -> Drive:
    """The true trajectory along a planned path, sampled at ``drive.rate_hz``.

    The body follows the road plane and the path's tangent, sways on its suspension and (with a
    curvature) leans out of turns and pitches with the acceleration, through a first-order lag of
    ``_LEAN_TIME_CONSTANT_S``. Run windows are the time spans of each run's on-run samples;
    ``run_heading_deg`` defaults to the driving azimuth at each run's start.
    """
    uv, s, speed = plan.uv, plan.s, plan.speed
    step = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    t_path = np.concatenate([[0.0], np.cumsum(step * 2.0 / (speed[1:] + speed[:-1]))])

    dt = 1.0 / drive.rate_hz
    t_rel = np.arange(0.0, t_path[-1], dt)
    s_k = np.interp(t_rel, t_path, s)
    u = np.interp(s_k, s, uv[:, 0])
    v = np.interp(s_k, s, uv[:, 1])
    tangent = np.gradient(uv, s, axis=0)
    tu, tv = np.interp(s_k, s, tangent[:, 0]), np.interp(s_k, s, tangent[:, 1])

    grade, cross = world.grade, world.cross_slope
    n_road = np.array([-grade, -cross, 1.0]) / np.sqrt(1 + grade**2 + cross**2)
    p_street = np.stack([u, v, grade * u + cross * v], -1) + drive.imu_height_m * n_road
    x_b = np.stack([tu, tv, grade * tu + cross * tv], -1)
    x_b /= np.linalg.norm(x_b, axis=1, keepdims=True)
    z_b = np.broadcast_to(-n_road, x_b.shape)
    y_b = np.cross(z_b, x_b)
    R_street_road = np.stack([x_b, y_b, z_b], axis=-1)

    # suspension sway: two sinusoids per axis with random phases and periods
    amp = np.radians(drive.suspension_deg)
    periods = rng.uniform([1.1, 2.3, 0.9, 1.9], [1.6, 3.4, 1.4, 2.8])
    phases = rng.uniform(0, 2 * np.pi, 4)
    sway = np.sin(2 * np.pi * t_rel[:, None] / periods + phases)
    d_roll = amp[0] * (0.7 * sway[:, 0] + 0.3 * sway[:, 1])
    d_pitch = amp[1] * (0.7 * sway[:, 2] + 0.3 * sway[:, 3])
    if plan.curvature is not None and plan.lean_deg_per_mps2 > 0:
        d_roll, d_pitch = _lean(plan, s_k, dt, d_roll, d_pitch)
    R_street_body = R_street_road @ rpy_to_matrix(d_roll, d_pitch, 0.0)

    R_ls = R_local_street(street_azimuth_deg)
    p_local = p_street @ R_ls.T
    R_local_body = R_ls @ R_street_body
    time = drive.start_time_s + t_rel
    v_local = np.gradient(p_local, time, axis=0)

    pass_k = np.interp(s_k, s, plan.pass_id.astype(float))
    run_k = np.interp(s_k, s, plan.on_run.astype(float)) > 0.5
    windows, starts = [], []
    for p in plan.run_pass:
        sel = np.flatnonzero(run_k & (np.round(pass_k) == p))
        windows.append((time[sel[0]], time[sel[-1]]))
        starts.append(sel[0])
    if run_heading_deg is None:
        v0 = v_local[starts]
        run_heading_deg = np.mod(np.degrees(np.arctan2(v0[:, 0], v0[:, 1])), 360.0)
    return Drive(time, p_local, R_local_body, v_local, u, np.asarray(windows),
                 np.asarray(run_heading_deg, np.float64))


def _lean(plan: PathPlan, s_k: Array, dt: float, d_roll: Array, d_pitch: Array
          ) -> tuple[Array, Array]:
    """Sway plus the body's lean: roll out of turns, pitch down when braking (lagged)."""
    speed_k = np.interp(s_k, plan.s, plan.speed)
    a_lateral = speed_k**2 * np.interp(s_k, plan.s, plan.curvature)      # towards the left
    a_along = np.interp(s_k, plan.s, np.gradient(0.5 * plan.speed**2, plan.s))
    phi = np.exp(-dt / _LEAN_TIME_CONSTANT_S)
    a = np.stack([a_lateral, a_along], -1)
    lagged = _ar1((1.0 - phi) * a, phi, a[0])
    gain = np.radians(plan.lean_deg_per_mps2)
    # body y is right and z down: positive roll lowers the right side, the outside of a left turn
    return d_roll + gain * lagged[:, 0], d_pitch + gain * lagged[:, 1]


def _ar1(u: Array, phi: float, state: Array, block: int = 1024) -> Array:
    """y[k] = phi y[k-1] + u[k] (y[-1] = state), (n, dims), vectorised in blocks.

    Within a block the recursion is a scaled cumulative sum, with factors ``phi**-k`` that stay
    well inside float64 range.
    """
    n, dims = u.shape
    y = np.empty((n, dims))
    log_phi = np.log(phi)
    for start in range(0, n, block):
        m = min(block, n - start)
        grow = np.exp(log_phi * (np.arange(m) + 1))[:, None]
        y_block = grow * (state + np.cumsum(u[start:start + m] / grow, axis=0))
        y[start:start + m] = y_block
        state = y_block[-1]
    return y


def gauss_markov(n: int, dt: float, tau: float, dims: int, rng: np.random.Generator) -> Array:
    """Unit-variance first-order Gauss-Markov processes, (n, dims), exact discretisation."""
    phi = np.exp(-dt / tau)
    noise = rng.standard_normal((n, dims)) * np.sqrt(1.0 - phi * phi)
    state = rng.standard_normal(dims) / phi  # so that g[0] = phi * state + noise[0] ~ N(0, 1)
    noise[0] = 0.0
    return _ar1(noise, phi, state)


def smooth_gauss_markov(n: int, dt: float, tau: float, dims: int, rng: np.random.Generator
                        ) -> Array:
    """Unit-variance smooth (differentiable) correlated processes, (n, dims).

    A first-order Gauss-Markov process of time constant tau / 2 low-passed once more with the
    same time constant (a critically damped second-order process): its correlation time is about
    tau, and unlike a first-order process it has a derivative, as the error of an integrated and
    smoothed INS/GNSS solution has. A burn-in of 10 time constants makes it stationary from the
    first epoch; it is scaled by the exact stationary standard deviation
    sqrt((1 - phi)^2 (1 + phi^2) / (1 - phi^2)^2).
    """
    tau_s = tau / 2.0
    burn = int(np.ceil(10.0 * tau_s / dt))
    phi = np.exp(-dt / tau_s)
    first = gauss_markov(n + burn, dt, tau_s, dims, rng)
    second = _ar1((1.0 - phi) * first, phi, np.zeros(dims))
    std = np.sqrt((1.0 - phi) ** 2 * (1.0 + phi * phi) / (1.0 - phi * phi) ** 2)
    return second[burn:] / std


def sinusoid_process(t: Array, period_range_s: list[float], count: int, dims: int,
                     rng: np.random.Generator) -> tuple[Array, Array]:
    """Unit-RMS sums of ``count`` sinusoids per axis, and their periods.

    Periods are log-uniform in ``period_range_s``, phases uniform, weights uniform in [0.5, 1]
    and scaled so that the squared amplitudes sum to 2 (unit RMS over a long time, and unit
    variance at each epoch over the random phases).

    Returns
    -------
    values : (N, dims) at the times ``t`` (s).
    periods : (count, dims) s.
    """
    log_lo, log_hi = np.log(period_range_s)
    periods = np.exp(rng.uniform(log_lo, log_hi, (count, dims)))
    phases = rng.uniform(0.0, 2 * np.pi, (count, dims))
    weights = rng.uniform(0.5, 1.0, (count, dims))
    amplitudes = weights * np.sqrt(2.0 / np.sum(weights**2, axis=0))
    values = np.zeros((len(t), dims))
    for k in range(count):
        values += amplitudes[k] * np.sin(2 * np.pi * t[:, None] / periods[k] + phases[k])
    return values, periods


_WALK_SMOOTHING_S = 0.25


def add_random_walks(g: Array, time: Array, windows: list[tuple[float, float]],
                     rng: np.random.Generator) -> Array:
    """A unit-variance process ``g`` (N, dims) with a random walk inside each window.

    In a window [t0, t1] of length T the result is ``sqrt(1 - v) g + b``: ``b`` integrates white
    noise (low-passed with a time constant of ``_WALK_SMOOTHING_S``), pinned to zero at both
    edges (a Brownian bridge) and scaled to the variance ``v(t) = 4 (t - t0)(t1 - t) / T^2``,
    which reaches 1 in the middle. The variance stays 1 at every epoch, and the result is
    continuous at the edges.
    """
    out = g.copy()
    dims = g.shape[1]
    for t0, t1 in windows:
        sel = np.flatnonzero((time >= t0) & (time <= t1))
        if len(sel) < 3:
            continue
        t = time[sel]
        dt = float(np.median(np.diff(t)))
        walk = np.cumsum(gauss_markov(len(sel), dt, _WALK_SMOOTHING_S, dims, rng), axis=0) * dt
        s = ((t - t[0]) / (t[-1] - t[0]))[:, None]
        bridge = walk - walk[0] - s * (walk[-1] - walk[0])
        span = t[-1] - t[0]
        # the integral of a unit first-order process diffuses at 2 tau per second; the bridge's
        # variance is 2 tau (t - t0)(t1 - t) / T, scaled here to 4 (t - t0)(t1 - t) / T^2
        bridge *= np.sqrt(2.0 / (span * _WALK_SMOOTHING_S))
        v = np.clip(4.0 * s * (1.0 - s), 0.0, 1.0)
        out[sel] = np.sqrt(1.0 - v) * out[sel] + bridge
    return out


def random_walk_windows(cfg: NavigationConfig, run_windows: Array,
                        rng: np.random.Generator) -> list[tuple[float, float]]:
    """Absolute windows (GPS s of week) of the random-walk stretches of ``error_model`` random_walk."""
    if cfg.random_walk_windows:
        return [weak_window(w.run, w.start_fraction, w.end_fraction, run_windows)
                for w in cfg.random_walk_windows]
    f = cfg.random_walk_fraction
    starts = rng.uniform(0.0, 1.0 - f, len(run_windows))
    return [weak_window(k, a, a + f, run_windows) for k, a in enumerate(starts, start=1)]


def unit_error_process(time: Array, cfg: NavigationConfig, run_windows: Array, rate_hz: float,
                       rng: np.random.Generator) -> tuple[Array, dict]:
    """The unit-RMS process g (N, 6) of ``cfg.error_model``, and what was drawn for it.

    The second value holds ``sinusoid_periods_s`` (count, 6) or ``random_walk_windows_s``
    (list of (t0, t1)) for those models, for the truth file.
    """
    n, dt, tau = len(time), 1.0 / rate_hz, cfg.correlation_time_s
    if cfg.error_model == "gauss_markov_1":
        return gauss_markov(n, dt, tau, 6, rng), {}
    if cfg.error_model == "sinusoids":
        g, periods = sinusoid_process(time - time[0], cfg.sinusoid_period_s, cfg.sinusoid_count,
                                      6, rng)
        return g, {"sinusoid_periods_s": periods}
    g = smooth_gauss_markov(n, dt, tau, 6, rng)
    if cfg.error_model == "random_walk":
        windows = random_walk_windows(cfg, run_windows, rng)
        return add_random_walks(g, time, windows, rng), {"random_walk_windows_s": windows}
    return g, {}


@dataclass(frozen=True)
class WeakWindow:
    """One weak-GNSS stretch in absolute time: the sigma ramps up to its plateau and back down.

    Attributes
    ----------
    start_s, end_s : the stretch, GPS seconds of week.
    ramp_s : time over which the sigma ramps up (after start) and down (before end), s.
    position_sigma_m : (3,) north/east/down sigma on the plateau, m.
    attitude_sigma_deg : (3,) roll/pitch/heading sigma on the plateau, deg.
    run : the (1-based) run the stretch lies in, None outside the runs.
    where : what caused it ("config", or the street canyon's name).
    """

    start_s: float
    end_s: float
    ramp_s: float
    position_sigma_m: tuple[float, float, float]
    attitude_sigma_deg: tuple[float, float, float]
    run: int | None = None
    where: str = "config"


def weak_windows(cfg: NavigationConfig, run_windows: Array) -> list[WeakWindow]:
    """The ``weak_gnss`` segments of a navigation config as absolute windows."""
    out = []
    for seg in cfg.weak_gnss:
        t0, t1 = weak_window(seg.run, seg.start_fraction, seg.end_fraction, run_windows)
        out.append(WeakWindow(t0, t1, seg.ramp_s, tuple(seg.position_sigma_m),
                              tuple(seg.attitude_sigma_deg), seg.run))
    return out


def sigma_profile(time: Array, cfg: NavigationConfig, windows: list[WeakWindow]) -> Array:
    """Per-epoch sigma (N, 6): north, east, down (m), roll, pitch, heading (rad)."""
    nominal = np.concatenate([cfg.position_sigma_m, np.radians(cfg.attitude_sigma_deg)])
    sigma = np.broadcast_to(nominal, (len(time), 6)).copy()
    for seg in windows:
        t0, t1 = seg.start_s, seg.end_s
        ramp = max(min(seg.ramp_s, (t1 - t0) / 2), 1e-9)
        w = np.minimum(_smooth_step((time - t0) / ramp), _smooth_step((t1 - time) / ramp))
        weak = np.concatenate([seg.position_sigma_m, np.radians(seg.attitude_sigma_deg)])
        sigma = np.maximum(sigma, nominal + (weak - nominal) * w[:, None])
    return sigma


def weak_window(run: int, start_fraction: float, end_fraction: float,
                run_windows: Array) -> tuple[float, float]:
    """Absolute time window (GPS s of week) of a weak-GNSS segment of a (1-based) run."""
    a, b = run_windows[run - 1]
    return float(a + start_fraction * (b - a)), float(a + end_fraction * (b - a))


@dataclass
class Navigation:
    """The navigation solution and what was injected.

    Attributes
    ----------
    trajectory : the navigation solution (what the SBET holds), geodetic / NED angles.
    accuracy : its smrmsg accuracy (what the INS reports: see the module docstring).
    truth : the true trajectory in the same geodetic / NED-angle form (wander zero).
    error : (N, 6) injected error at each epoch: north, east, down (m), roll, pitch, heading (rad).
    sigma : (N, 6) true sigma of the error process at each epoch (heading_factor
        applied, zero with zero_errors), same units.
    position_error_local : (N, 3) navigation minus true IMU position, local ENU metres.
    attitude_error_local : (N, 3) rotation vector of R_nav R_true^T, local ENU axes, radians.
    drawn : what the error model drew (:func:`unit_error_process`).
    weak : the weak-GNSS stretches (config segments, then a city's canyon passages).
    """

    trajectory: Trajectory
    accuracy: TrajectoryAccuracy
    truth: Trajectory
    error: Array
    sigma: Array
    position_error_local: Array
    attitude_error_local: Array
    drawn: dict = field(default_factory=dict)
    weak: list[WeakWindow] = field(default_factory=list)


def simulate_navigation(drive: Drive, frame: LocalFrame, cfg: NavigationConfig, rate_hz: float,
                        gps_week: int, wander_angle_deg: float,
                        rng: np.random.Generator,
                        extra_weak: list[WeakWindow] | None = None) -> Navigation:
    """Truth + errors of ``cfg.error_model``, and the smrmsg (see the module docstring).

    The weak-GNSS stretches are ``cfg.weak_gnss`` and ``extra_weak`` (a city's street canyon);
    all of them are in :attr:`Navigation.weak`.
    """
    weak = weak_windows(cfg, drive.run_windows) + list(extra_weak or [])
    time = drive.time
    n = len(time)
    lat, lon, h = frame.local_to_geodetic(drive.p_local)
    R_local_ned = frame.R_local_ned(lat, lon)
    R_ned_body = np.swapaxes(R_local_ned, -1, -2) @ drive.R_local_body
    rph = matrix_to_rpy(R_ned_body)

    # sigma at the smrmsg records, linearly interpolated in between: a reader that interpolates
    # the smrmsg file (TrajectoryAccuracy.at) gets exactly the sigma of the injected process.
    t_acc = np.arange(time[0], time[-1], 1.0 / cfg.smrmsg_rate_hz)
    t_acc = np.append(t_acc, time[-1]) if time[-1] - t_acc[-1] > 1e-6 else t_acc
    sigma_acc = sigma_profile(t_acc, cfg, weak)
    sigma_nominal = np.stack([np.interp(time, t_acc, sigma_acc[:, k]) for k in range(6)], -1)
    g, drawn = unit_error_process(time, cfg, drive.run_windows, rate_hz, rng)
    error_nominal = sigma_nominal * g
    factor = np.array([1.0, 1.0, 1.0, 1.0, 1.0, cfg.heading_factor])
    if cfg.zero_errors:
        factor[:] = 0.0
    error = error_nominal * factor
    sigma = sigma_nominal * factor

    p_local_nav = drive.p_local + np.einsum("nij,nj->ni", R_local_ned, error[:, :3])
    lat_n, lon_n, h_n = frame.local_to_geodetic(p_local_nav)
    rph_nav = rph + error[:, 3:]
    rph_nav[:, 2] = np.angle(np.exp(1j * rph_nav[:, 2]))
    R_local_body_nav = frame.R_local_ned(lat_n, lon_n) @ rpy_to_matrix(*rph_nav.T)
    att_err_local = so3_log(R_local_body_nav @ np.swapaxes(drive.R_local_body, -1, -2))

    if wander_angle_deg != 0.0:  # wander-azimuth mechanisation: d(alpha) = -sin(lat) d(lon)
        wander = np.radians(wander_angle_deg) - np.sin(lat_n) * (lon_n - frame.lon_rad)
    else:
        wander = np.zeros(n)
    v_ned = np.einsum("nji,nj->ni", R_local_ned, drive.v_local)
    # body acceleration (kinematic, gravity not included) and angular rate by finite differences
    a_local = np.gradient(drive.v_local, time, axis=0)
    acceleration = np.einsum("nji,nj->ni", drive.R_local_body, a_local)
    dR = np.swapaxes(drive.R_local_body[:-1], -1, -2) @ drive.R_local_body[1:]
    omega = so3_log(dR) / np.diff(time)[:, None]
    angular_rate = np.vstack([omega, omega[-1:]])

    nav = Trajectory(time=time.copy(), lat=lat_n, lon=lon_n, height=h_n, roll=rph_nav[:, 0],
                     pitch=rph_nav[:, 1], heading=rph_nav[:, 2], wander=wander,
                     velocity=velocity_ned_to_wander(v_ned, wander), acceleration=acceleration,
                     angular_rate=angular_rate, source="navigation", gps_week=gps_week)
    truth = Trajectory(time=time.copy(), lat=lat, lon=lon, height=h, roll=rph[:, 0],
                       pitch=rph[:, 1], heading=rph[:, 2], velocity=v_ned, source="truth",
                       gps_week=gps_week)

    # what the INS reports: the nominal-sigma profile (or the nominal sigma throughout), scaled
    reported = sigma_profile(t_acc, cfg, []) if cfg.smrmsg_constant_in_weak else sigma_acc
    if cfg.smrmsg_scale != 1.0:
        reported = reported * cfg.smrmsg_scale
    # velocity RMS: the RMS rate of change of the unit process, times the position RMS
    unit_rate = np.std(np.diff(error_nominal[:, :3] / sigma_nominal[:, :3], axis=0),
                       axis=0) * rate_hz
    velocity_rms = reported[:, :3] * unit_rate
    accuracy = TrajectoryAccuracy(t_acc, reported[:, :3], velocity_rms, reported[:, 3:],
                                  source="smrmsg")
    return Navigation(nav, accuracy, truth, error, sigma, p_local_nav - drive.p_local,
                      att_err_local, drawn, weak)
