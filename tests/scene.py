"""A small street of rectangles, scanned in 2D line mode: known truth for solver tests.

Not the simulator (graphcal.simulate, which writes real files): this builds the adjustment's
inputs (graphcal.model.RunGeometry) directly in a local frame, so solver tests are fast and
independent of file formats.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graphcal.model import RunGeometry, node_times_for
from graphcal.rotations import rpy_to_matrix, so3_exp

C = np.diag([1.0, -1.0, -1.0])
LEVER = np.array([0.209, -0.008, -0.204])


def rectangles(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Origins, edge vectors e1 and e2 of the scene's faces (F, 3): ground, facades, walls, roofs."""
    rng = np.random.default_rng(seed)
    o, e1, e2 = [], [], []

    def face(origin, a, b):
        o.append(origin), e1.append(a), e2.append(b)

    face([-30, -25, 0.0], [200, 0, 0], [0, 60, 1.0])  # ground with a cross-slope
    x = -10.0
    while x < 130:
        width = rng.uniform(10, 16)
        y0 = rng.uniform(10, 16)
        h = rng.uniform(7, 13)
        turn = np.radians(rng.choice([0.0, 0.0, 12.0, -15.0]))
        along = np.array([np.cos(turn), np.sin(turn), 0.0]) * width
        depth = np.array([-np.sin(turn), np.cos(turn), 0.0]) * 9.0
        p0 = np.array([x, y0, 0.0])
        face(p0, along, [0, 0, h])  # front facade
        face(p0, depth, [0, 0, h])  # side walls
        face(p0 + along, depth, [0, 0, h])
        ridge = np.array([0, 0, 3.0])
        face(p0 + [0, 0, h], along, depth / 2 + ridge)  # gable roof, two tilted planes
        face(p0 + [0, 0, h] + depth, along, -depth / 2 + ridge)
        x += width + rng.uniform(3, 6)
    return np.array(o, float), np.array(e1, float), np.array(e2, float)


def cast(origins: np.ndarray, dirs: np.ndarray, faces) -> np.ndarray:
    """Range to the nearest face along each ray (inf for none), vectorised over rays x faces."""
    fo, f1, f2 = faces
    n = np.cross(f1, f2)
    g11, g12, g22 = (f1 * f1).sum(1), (f1 * f2).sum(1), (f2 * f2).sum(1)
    det = g11 * g22 - g12**2
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((fo * n).sum(1)[None, :] - origins @ n.T) / (dirs @ n.T)  # (R, F)
        # the hit point's coordinates in each face's (e1, e2) basis, by matrix products only
        b1 = origins @ f1.T + t * (dirs @ f1.T) - (fo * f1).sum(1)
        b2 = origins @ f2.T + t * (dirs @ f2.T) - (fo * f2).sum(1)
        s = (b1 * g22 - b2 * g12) / det
        u = (b2 * g11 - b1 * g12) / det
    ok = (t > 0.5) & (s >= 0) & (s <= 1) & (u >= 0) & (u <= 1) & np.isfinite(t)
    return np.where(ok, t, np.inf).min(axis=1)


@dataclass
class Drive:
    runs: list[RunGeometry]
    true_rpy: np.ndarray
    nav_error: list[np.ndarray]  # per run (N_nodes_fine, 6) true error [theta, d] at fine times
    error_times: list[np.ndarray]


def make_drive(true_rpy_deg=(0.05, -0.03, 0.12), frame_angles=(90, 270, 60, 240, 120, 300),
               speed=6.0, line_rate=40.0, step_deg=0.5, pos_sigma=0.01, att_sigma_deg=0.004,
               heading_sigma_deg=0.01, noise=0.005, seed=1, node_interval=2.0,
               directions=None, error_periods_s=(8.0, 30.0)) -> Drive:
    """Six runs along the street, alternating direction, each at a frame angle (deg)."""
    rng = np.random.default_rng(seed)
    faces = rectangles(seed)
    true_rpy = np.radians(true_rpy_deg)
    R_bs_true = rpy_to_matrix(*true_rpy) @ C
    el = np.radians(np.arange(-40, 60, step_deg))
    runs, errors, etimes = [], [], []
    t_start = 1000.0
    for i, phi_deg in enumerate(frame_angles):
        east = (i % 2 == 0) if directions is None else directions[i] > 0
        a = 0.0 if east else np.pi
        x0, x1 = (0.0, 120.0) if east else (120.0, 0.0)
        duration = 120.0 / speed
        t_line = t_start + np.arange(0, duration, 1.0 / line_rate)
        phi = np.radians(phi_deg)
        d_s = np.stack([np.cos(el) * np.cos(phi), np.cos(el) * np.sin(phi), np.sin(el)], -1)
        t = np.repeat(t_line, len(el)) + np.tile(np.arange(len(el)) / (len(el) * line_rate),
                                                len(t_line))
        d_s = np.tile(d_s, (len(t_line), 1))
        frac = (t - t_start) / duration
        p_true = np.stack([x0 + (x1 - x0) * frac, np.zeros_like(t) + 0.3 * np.sin(frac * 3),
                           np.full_like(t, 2.0)], -1)
        fwd = np.array([np.cos(a), np.sin(a), 0.0])
        right = np.array([np.sin(a), -np.cos(a), 0.0])
        R_true_0 = np.stack([fwd, right, [0, 0, -1.0]], -1)
        wobble = np.radians(0.3) * np.stack([np.sin(t * 0.7), np.cos(t * 0.5), 0 * t], -1)
        R_true = so3_exp(wobble) @ R_true_0
        # smooth navigation errors: a few sinusoids per axis, periods 8-30 s by default
        et = np.linspace(t[0] - 1, t[-1] + 1, 400)
        periods = rng.uniform(*error_periods_s, (6, 3))
        phases = rng.uniform(0, 2 * np.pi, (6, 3))
        sig = np.r_[[np.radians(att_sigma_deg)] * 2, np.radians(heading_sigma_deg),
                    [pos_sigma] * 3]

        def err_at(tt):
            waves = np.sin(2 * np.pi * tt[:, None, None] / periods[None] + phases[None])
            return waves.sum(-1) / np.sqrt(1.5) * sig  # std ~ sig

        e = err_at(t)
        # nav = Exp(-theta) true ... define error so that true = Exp(theta) nav, p_true = p_nav + d
        R_nav = np.swapaxes(so3_exp(e[:, :3]), -1, -2) @ R_true
        p_nav = p_true - e[:, 3:]
        origin = p_true + np.einsum("nij,j->ni", R_true, LEVER)
        dirs = np.einsum("nij,nj->ni", R_true, d_s @ R_bs_true.T)
        rng_ = cast(origin, dirs, faces)
        ok = np.isfinite(rng_) & (rng_ < 80)
        meas = rng_[ok] + rng.normal(0, noise, ok.sum())
        x_s = d_s[ok] * meas[:, None]
        tt = t[ok]
        runs.append(RunGeometry(
            name=f"run_{i + 1}", group=i, scanner=0, t=tt, u=x_s @ C.T, p_nav=p_nav[ok],
            R_nav=R_nav[ok], node_times=node_times_for(tt.min(), tt.max(), node_interval)))
        errors.append(err_at(et))
        etimes.append(et)
        t_start += duration + 30.0
    return Drive(runs, true_rpy, errors, etimes)
