"""The scanner: a RIEGL VZ-400 in 2D line mode (frame axis locked at one frame angle per run).

Scanner frame (SOCS, ../shared/CONVENTIONS.md): x towards frame angle 0, y left, z up along the
frame axis. With the frame locked at ``phi`` the line scan plane is the vertical plane (in SOCS)
that contains the z axis at azimuth ``phi``; a shot at line angle ``theta`` (elevation above the
SOCS x-y plane) has the direction

    d_s = (cos(theta) cos(phi), cos(theta) sin(phi), sin(theta)).

With the nominal mounting C = diag(1, -1, -1) (SOCS x forward, y left, z up), frame angle 90 deg
looks to the vehicle's left, 270 to its right, 60 left-forward, 120 left-backward, 240
right-backward and 300 right-forward.

Timing: lines start every 1 / line_rate; within a line the shots run from the lowest to the highest
line angle, 1 / pulse_rate apart (the beam sweeps at angular_step * pulse_rate). Each shot is cast
from the scanner origin at its own time (the vehicle moves during a line) with the TRUE trajectory
and the TRUE mounting. Returns: the first hit within [min_range, max_range] at an incidence angle
below ``_MAX_INCIDENCE_DEG``; the sky gives none. The measured range is the true range plus
Gaussian noise along the beam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from graphcal.georeference import Mounting
from graphcal.simulate.config import ScannerSimConfig
from graphcal.simulate.world import REFLECTANCE, World
from graphcal.trajectory import LocalTrajectory

Array = NDArray[np.float64]

_MAX_INCIDENCE_DEG = 87.0
_CHUNK_SHOTS = 1_000_000


def line_angles_deg(cfg: ScannerSimConfig) -> Array:
    """Line angles (elevations, deg) of the shots of one line, lowest first."""
    n = int(np.floor((cfg.line_angle_max_deg - cfg.line_angle_min_deg) / cfg.angular_step_deg
                     + 1e-9)) + 1
    return cfg.line_angle_min_deg + cfg.angular_step_deg * np.arange(n)


def shot_directions(frame_angle_deg: float, line_angle_deg: Array) -> Array:
    """Unit shot directions (N, 3) in SOCS for one frame angle and line angles (N,), degrees."""
    phi = np.radians(frame_angle_deg)
    theta = np.radians(np.asarray(line_angle_deg, np.float64))
    return np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], -1)


def point_spacing(speed_mps: float, line_rate_hz: float, angular_step_deg: float,
                  range_m: float, frame_angle_deg: float = 90.0) -> tuple[float, float]:
    """Point spacing on a surface facing the scanner at ``range_m``: (along the line, across).

    Along the line: range x angular step. Across lines: the distance driven between lines,
    projected perpendicular to the scan plane (speed / line rate x |sin(frame angle)|).
    """
    along = range_m * np.radians(angular_step_deg)
    across = speed_mps / line_rate_hz * abs(np.sin(np.radians(frame_angle_deg)))
    return float(along), float(across)


def return_intensity(world: World, triangle: NDArray[np.int64], cos_incidence: Array,
                     range_m: Array) -> NDArray[np.uint16]:
    """Simulated intensity (N,) uint16 from the surface's reflectance, incidence and range."""
    refl = REFLECTANCE[world.triangle_kind[triangle]]
    level = refl * cos_incidence * np.minimum(1.0, (20.0 / range_m) ** 2) ** 0.5
    return np.clip(np.round(level * 60000.0), 0, 65535).astype(np.uint16)


@dataclass
class Scan:
    """The returns of one run.

    Attributes
    ----------
    time : (N,) shot times, GPS seconds of week, increasing.
    x_scanner : (N, 3) measured points in SOCS, metres (range noise included).
    intensity : (N,) uint16 simulated intensity.
    triangle : (N,) int64 index of the world triangle hit.
    shots : number of shots fired (hits and misses).
    """

    time: Array
    x_scanner: Array
    intensity: NDArray[np.uint16]
    triangle: NDArray[np.int64]
    shots: int


def scan_run(world: World, trajectory: LocalTrajectory, mounting: Mounting,
             cfg: ScannerSimConfig, frame_angle_deg: float, window: tuple[float, float],
             rng: np.random.Generator) -> Scan:
    """Simulate the line scans of one run.

    Parameters
    ----------
    world : the scene.
    trajectory : the TRUE trajectory (local ENU).
    mounting : the TRUE mounting (true boresight).
    cfg : scanner settings.
    frame_angle_deg : the locked frame angle of the run.
    window : (start, end) of the run, GPS seconds of week.
    rng : random generator of the range noise.
    """
    theta = line_angles_deg(cfg)
    d_s = shot_directions(frame_angle_deg, theta)                 # (S, 3) SOCS
    d_b = d_s @ mounting.R_body_scanner.T                         # (S, 3) body
    n_shots = len(theta)
    dt_shot = 1.0 / cfg.pulse_rate_hz
    line_duration = (n_shots - 1) * dt_shot
    t0, t1 = window
    n_lines = int(np.floor((t1 - line_duration - t0) * cfg.line_rate_hz)) + 1
    lines_per_chunk = max(1, _CHUNK_SHOTS // n_shots)
    cos_max = np.cos(np.radians(_MAX_INCIDENCE_DEG))

    out_t, out_x, out_i, out_tri = [], [], [], []
    for first in range(0, n_lines, lines_per_chunk):
        lines = np.arange(first, min(first + lines_per_chunk, n_lines))
        t_line = t0 + lines / cfg.line_rate_hz
        t = (t_line[:, None] + dt_shot * np.arange(n_shots)[None, :]).reshape(-1)
        j = np.tile(np.arange(n_shots), len(lines))
        p, R = trajectory.interpolate(t, source="simulated shots")
        origin = p + np.einsum("nij,j->ni", R, mounting.lever_arm)
        direction = np.einsum("nij,nj->ni", R, d_b[j])
        t_hit, tri, normal = world.cast(origin, direction)
        cos_inc = np.abs(np.einsum("ij,ij->i", normal, direction))
        keep = (np.isfinite(t_hit) & (t_hit >= cfg.min_range_m) & (t_hit <= cfg.max_range_m)
                & (cos_inc >= cos_max))
        r = t_hit[keep] + rng.normal(0.0, cfg.range_noise_m, int(keep.sum()))
        out_t.append(t[keep])
        out_x.append(r[:, None] * d_s[j[keep]])
        out_tri.append(tri[keep])
        out_i.append(return_intensity(world, tri[keep], cos_inc[keep], r))
    return Scan(np.concatenate(out_t), np.concatenate(out_x), np.concatenate(out_i),
                np.concatenate(out_tri), n_lines * n_shots)
