"""Hand-eye initialisation of a spinning lidar on an INS: rotation, lever arm and clock offset.

The lidar odometry (kiss-icp) gives the lidar's relative motions ``B_k``, the trajectory the body's
relative motions ``A_k`` over the same intervals; the mounting ``X = T_body_lidar`` links them:
``A_k X = X B_k``. Split into its parts, with rotation vectors ``alpha = log(R)``:

- rotation axes: ``alpha_A = R_X alpha_B`` (exact);
- translations: ``t_A + (R_A - I) t_X = R_X t_B``.

Both are vector alignments, so a weighted SVD (Wahba / Kabsch) of all of them at once gives R_X in
closed form for ANY mounting, with no initial guess (turned 90 or 180 deg included); a
Gauss-Newton refinement of (R_X, t_X) together then gives sigmas from the residuals, pairs whose
residual is several sigma are dropped and the solve repeated. The translation directions matter:
on planar driving every rotation axis is the vertical and the rotation vectors alone leave the
rotation about it free; the directions of travel pin it. What no motion of that kind can pin is
reported, never guessed: the lever arm along the rotation axis of planar motion, everything
translational on a straight line.

The sigmas are residual-based and treat the disjoint pairs as independent, with one variance
per residual kind and body axis: about right when the odometry's error adds up scan by scan (on
synthetic drift the yaw sigma is up to 1.5x small), conservative when each pose errs on its own
(then consecutive pairs' errors cancel and the sigmas are several times too large).

The clock offset comes first, as it needs no mounting: the rotation-rate magnitude of the lidar
odometry must match that of the INS; the lag that aligns them is found on a fine grid of lags
(each interval's INS rotation recomputed, not resampled) with a parabolic refinement.

Conventions: ``T_local_body`` from the trajectory (graphcal.trajectory.LocalTrajectory), body
axes as the trajectory defines them; rotation perturbations ``R_X = exp(dtheta) R_X`` are about
BODY axes; a point stamped t by the lidar was measured at ``t - time_offset_s``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from graphcal.errors import SolverError
from graphcal.rotations import skew, so3_exp, so3_log
from graphcal.trajectory import LocalTrajectory

Array = NDArray[np.float64]

_AXES = ("x", "y", "z")
# Median of the norm of a 3-vector of unit normal components (chi with 3 degrees of freedom).
_MEDIAN_CHI3 = 1.5382


class HandEyeConfig(BaseModel):
    """How motion pairs are chosen and when an estimated part counts as determined."""

    model_config = ConfigDict(extra="forbid")

    min_rotation_deg: float = Field(2.0, ge=0, description="A pair ends once the body turned this much ...")
    min_translation_m: float = Field(1.0, ge=0, description="... or moved this far ...")
    max_interval_s: float = Field(5.0, gt=0, description="... or this much time passed")
    outlier_sigma: float = Field(4.0, gt=1, description="Pairs whose residual exceeds this many sigma are dropped")
    max_rotation_sigma_deg: float = Field(1.0, gt=0, description="A rotation angle with a larger sigma is not determined (enough to start the factor graph)")
    max_lever_arm_sigma_m: float = Field(0.05, gt=0, description="A lever-arm component with a larger sigma is not determined")
    prior_rotation_sigma_rad: float = Field(3.0, gt=0, description="Weak prior that keeps unobservable directions at the closed form")
    prior_lever_arm_sigma_m: float = Field(10.0, gt=0, description="Weak prior on the lever arm around zero")
    max_lag_s: float = Field(0.5, gt=0, description="Clock offsets searched within +/- this")
    lag_step_s: float = Field(0.002, gt=0, description="Grid step of the clock-offset search")
    max_gap_s: float = Field(0.2, gt=0, description="The clock-offset search interpolates the INS across dropouts up to this long")


@dataclass
class MotionPairs:
    """Relative motions over disjoint intervals [t0, t1] (lidar clock), body and lidar.

    ``R_A, t_A``: body motion ``T_local_body(t0)^-1 T_local_body(t1)``; ``R_B, t_B``: lidar motion
    from the odometry. Shapes (M, 3, 3) and (M, 3).
    """

    t0: Array
    t1: Array
    R_A: Array
    t_A: Array
    R_B: Array
    t_B: Array

    def __len__(self) -> int:
        return len(self.t0)

    def select(self, keep: NDArray[np.bool_]) -> MotionPairs:
        return MotionPairs(self.t0[keep], self.t1[keep], self.R_A[keep], self.t_A[keep],
                           self.R_B[keep], self.t_B[keep])


@dataclass
class TimeOffsetEstimate:
    """Clock offset of the lidar against the INS (a point stamped t was measured at t - offset).

    Attributes
    ----------
    time_offset_s, sigma_s : the offset and its residual-based sigma.
    correlation : Pearson correlation of lidar and INS rotation rates at the offset.
    plausible : False when the search cannot be trusted; ``reason`` says why.
    lags_s, cost : the searched lags and the mean squared rate mismatch at each, (rad/s)^2.
    n_intervals : intervals compared.
    halves_s : the offset found on the first and the second half of the intervals alone; the
        sigma is at least half their difference.
    """

    time_offset_s: float
    sigma_s: float
    correlation: float
    plausible: bool
    reason: str
    lags_s: Array
    cost: Array
    n_intervals: int
    halves_s: tuple[float, float] = (float("nan"), float("nan"))


@dataclass
class HandEyeResult:
    """Mounting of the lidar on the body from A X = X B, with what the motion could determine.

    Attributes
    ----------
    R_body_lidar : (3, 3) rotation lidar -> body.
    lever_arm_m : (3,) lidar origin in the body frame, metres (0 along undetermined directions).
    rotation_sigma_deg : (3,) sigma of small rotations about the body x, y, z axes.
    lever_arm_sigma_m : (3,) sigma of the lever arm's body x, y, z components.
    rotation_determined, lever_arm_determined : (3,) bool, sigma within the config's limits.
    rotation_singular_values : (3,) singular values (rad) of the stacked rotation-vector system
        ``[alpha_A]x``: how much each body direction's rotation was excited by turning alone.
    rotation_directions : (3, 3) rows: the body directions of those singular values.
    lever_arm_singular_values, lever_arm_directions : the same for the stacked ``R_A - I``.
    sigma_rotation_deg, sigma_translation_m : residual sigma of one component of a pair's
        rotation vector and translation (RMS over the body axes of variance components
        estimated per axis from the inliers).
    n_pairs, n_inliers : pairs formed and kept.
    notes : what is not determined, why, and what manoeuvre would fix it.
    time_offset : the clock offset used to pair the motions, when estimated.
    """

    R_body_lidar: Array
    lever_arm_m: Array
    rotation_sigma_deg: Array
    lever_arm_sigma_m: Array
    rotation_determined: NDArray[np.bool_]
    lever_arm_determined: NDArray[np.bool_]
    rotation_singular_values: Array
    rotation_directions: Array
    lever_arm_singular_values: Array
    lever_arm_directions: Array
    sigma_rotation_deg: float
    sigma_translation_m: float
    n_pairs: int
    n_inliers: int
    notes: list[str] = field(default_factory=list)
    time_offset: TimeOffsetEstimate | None = None

    @property
    def T_body_lidar(self) -> Array:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_body_lidar, self.lever_arm_m
        return T


def axis_angle_deg(R_body_lidar: Array, lidar_axis: int = 2, body_axis: int = 2) -> float:
    """Angle (deg, 0..90) between a lidar axis and a body axis as lines (sign ignored)."""
    c = abs(float(R_body_lidar[body_axis, lidar_axis]))
    return float(np.degrees(np.arccos(np.clip(c, 0.0, 1.0))))


# ----------------------------------------------------------------------------- motion pairs


def _relative_motion(R0: Array, p0: Array, R1: Array, p1: Array) -> tuple[Array, Array]:
    """Relative motion T0^-1 T1 of stacks of poses given as rotations and translations."""
    R0T = np.swapaxes(R0, -1, -2)
    return R0T @ R1, np.einsum("kij,kj->ki", R0T, p1 - p0)


def _angle(R: Array) -> Array:
    return np.linalg.norm(so3_log(R), axis=-1)


def _body_poses(trajectory: LocalTrajectory, t_body: Array,
                usable: NDArray[np.bool_]) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Body positions and rotations at the times the trajectory serves (and ``usable``), NaN
    elsewhere; and which those are."""
    served = usable & trajectory.coverage(t_body).inside
    p = np.full((len(t_body), 3), np.nan)
    R = np.full((len(t_body), 3, 3), np.nan)
    if served.any():
        p[served], R[served] = trajectory.interpolate(t_body[served])
    return p, R, served


def relative_motions(time: Array, T_odom_lidar: Array, trajectory: LocalTrajectory, *,
                     ok: NDArray[np.bool_] | None = None, time_offset_s: float = 0.0,
                     config: HandEyeConfig | None = None) -> MotionPairs:
    """Pair lidar and body relative motions over disjoint intervals between scans.

    Walking through the scans, an interval starts at a well-registered scan and ends at the first
    one after which the body turned ``min_rotation_deg``, moved ``min_translation_m`` or
    ``max_interval_s`` passed. Intervals touching a badly registered scan, or with an end the
    trajectory cannot serve (beyond its ends, inside a gap), are skipped; a gap between the ends
    does not matter, only the two end poses are used. Disjoint intervals keep the pairs'
    odometry errors independent, so the residual-based sigmas mean something.

    Parameters
    ----------
    time : (K,) pose reference times on the lidar clock.
    T_odom_lidar : (K, 4, 4) lidar odometry poses.
    trajectory : the INS trajectory in a local frame.
    ok : (K,) registrations to use (all by default).
    time_offset_s : the body pose for lidar time t is taken at ``t - time_offset_s``.
    """
    config = config or HandEyeConfig()
    time = np.asarray(time, np.float64)
    ok = np.ones(len(time), bool) if ok is None else np.asarray(ok, bool)
    p_body, R_body, usable = _body_poses(trajectory, time - time_offset_s, ok)
    starts, ends = [], []
    i, K = 0, len(time)
    while i < K - 1:
        if not usable[i]:
            i += 1
            continue
        j, found = i + 1, False
        while j < K and usable[j]:
            R_rel, t_rel = _relative_motion(R_body[i:i + 1], p_body[i:i + 1],
                                           R_body[j:j + 1], p_body[j:j + 1])
            if (np.degrees(_angle(R_rel)[0]) >= config.min_rotation_deg
                    or np.linalg.norm(t_rel) >= config.min_translation_m
                    or time[j] - time[i] >= config.max_interval_s):
                found = True
                break
            j += 1
        if found:
            starts.append(i)
            ends.append(j)
        i = j
    s, e = np.asarray(starts, int), np.asarray(ends, int)
    R_A, t_A = _relative_motion(R_body[s], p_body[s], R_body[e], p_body[e])
    R_B, t_B = _relative_motion(T_odom_lidar[s, :3, :3], T_odom_lidar[s, :3, 3],
                               T_odom_lidar[e, :3, :3], T_odom_lidar[e, :3, 3])
    return MotionPairs(time[s], time[e], R_A, t_A, R_B, t_B)


def predicted_lidar_motions(time: Array, trajectory: LocalTrajectory, T_body_lidar: Array, *,
                            time_offset_s: float = 0.0) -> Array:
    """Lidar motion from each scan's previous reference time to its own, from the INS.

    ``X^-1 A_k X`` with the body motion ``A_k`` over [time[k-1], time[k]] (shifted by the clock
    offset) and ``X = T_body_lidar``: a prediction for the odometry
    (:func:`graphcal.spinning.odometry.run_odometry`'s ``predicted_motion``). (K, 4, 4); NaN for
    the first scan and wherever the trajectory cannot serve a time.
    """
    time = np.asarray(time, np.float64)
    p, R, _ = _body_poses(trajectory, time - time_offset_s, np.ones(len(time), bool))
    out = np.full((len(time), 4, 4), np.nan)
    R_A, t_A = _relative_motion(R[:-1], p[:-1], R[1:], p[1:])
    A = np.tile(np.eye(4), (len(time) - 1, 1, 1))
    A[:, :3, :3], A[:, :3, 3] = R_A, t_A
    out[1:] = np.linalg.inv(T_body_lidar) @ A @ T_body_lidar
    return out


# ----------------------------------------------------------------------------- the solve


def _wahba(a: Array, b: Array, w: Array) -> Array:
    """The rotation R minimising sum w |a - R b|^2 (closed form by SVD, det +1)."""
    M = np.einsum("k,ki,kj->ij", w, a, b)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def _residuals(pairs: MotionPairs, R_X: Array, t_X: Array) -> tuple[Array, Array]:
    alpha_A, alpha_B = so3_log(pairs.R_A), so3_log(pairs.R_B)
    r_rot = alpha_A - alpha_B @ R_X.T
    r_trans = pairs.t_A + np.einsum("kij,j->ki", pairs.R_A - np.eye(3), t_X) - pairs.t_B @ R_X.T
    return r_rot, r_trans


def _normal_equations(pairs: MotionPairs, R_X: Array, t_X: Array, w_rot: Array, w_trans: Array,
                      config: HandEyeConfig) -> tuple[Array, Array]:
    """Gauss-Newton normal equations in x = (dtheta, t_X) with R = exp(dtheta) R_X, t_X absolute.

    ``w_rot``, ``w_trans`` (M, 3): weights of each residual component (body axes).
    """
    beta = so3_log(pairs.R_B) @ R_X.T
    gamma = pairs.t_B @ R_X.T
    r_rot, r_trans = _residuals(pairs, R_X, t_X)
    M = len(pairs)
    J_rot = np.zeros((M, 3, 6))
    J_rot[:, :, :3] = skew(beta)
    J_trans = np.zeros((M, 3, 6))
    J_trans[:, :, :3] = skew(gamma)
    J_trans[:, :, 3:] = pairs.R_A - np.eye(3)
    # Residuals at (dtheta = 0, t_X = 0) so that the solution is t_X itself.
    r0_trans = r_trans - np.einsum("kij,j->ki", J_trans[:, :, 3:], t_X)
    H = (np.einsum("ka,kai,kaj->ij", w_rot, J_rot, J_rot)
         + np.einsum("ka,kai,kaj->ij", w_trans, J_trans, J_trans))
    g = (np.einsum("ka,kai,ka->i", w_rot, J_rot, r_rot)
         + np.einsum("ka,kai,ka->i", w_trans, J_trans, r0_trans))
    H += np.diag([config.prior_rotation_sigma_rad**-2] * 3 + [config.prior_lever_arm_sigma_m**-2] * 3)
    return H, g


def _gauss_newton(pairs: MotionPairs, R_X: Array, t_X: Array, w_rot: Array, w_trans: Array,
                  config: HandEyeConfig, iterations: int = 10) -> tuple[Array, Array, Array]:
    H = np.eye(6)
    for _ in range(iterations):
        H, g = _normal_equations(pairs, R_X, t_X, w_rot, w_trans, config)
        x = -np.linalg.solve(H, g)
        R_X = so3_exp(x[:3]) @ R_X
        step = np.linalg.norm(x[:3]) + np.linalg.norm(x[3:] - t_X)
        t_X = x[3:]
        if step < 1e-10:
            break
    H, _ = _normal_equations(pairs, R_X, t_X, w_rot, w_trans, config)
    return R_X, t_X, H


def _robust_sigma(r: Array, floor: float) -> Array:
    """Per-component sigma (3,) of residuals (M, 3) from their median absolute value."""
    return np.maximum(1.4826 * np.median(np.abs(r), axis=0), floor)


def _rms_sigma(r: Array, floor: float) -> Array:
    """Per-component RMS sigma (3,) of residuals (M, 3)."""
    return np.maximum(np.sqrt(np.sum(r * r, axis=0) / max(len(r) - 1, 1)), floor)


def _stacked_singular(blocks: Array, weights: Array) -> tuple[Array, Array]:
    """Singular values and right singular vectors (rows) of the stacked, weighted blocks (M, 3, 3)."""
    A = (np.sqrt(weights)[:, None, None] * blocks).reshape(-1, 3)
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    return s, Vt


def _direction(u: Array) -> str:
    u = u * np.sign(u[np.argmax(np.abs(u))])
    return "(" + ", ".join(f"{v:+.2f}" for v in u) + ")"


def _notes(result: HandEyeResult, pairs: MotionPairs) -> list[str]:
    notes = []
    alpha_A = so3_log(pairs.R_A)
    turning = np.linalg.norm(alpha_A, axis=1) > np.radians(0.5)
    if turning.sum() >= 1:
        axis = np.linalg.svd(alpha_A[turning], full_matrices=False)[2][0]
        cos = np.abs(alpha_A[turning] @ axis) / np.linalg.norm(alpha_A[turning], axis=1)
        spread = float(np.degrees(np.arccos(np.clip(cos.min(), -1.0, 1.0))))
        axes_text = (f"the body turned about axes within {spread:.1f} deg of body "
                     f"{_direction(axis)}")
    else:
        axes_text = "the body hardly turned (straight driving)"
    s = result.rotation_singular_values
    if s[0] > 0 and s[2] < 0.1 * s[0] and result.rotation_determined.all():
        notes.append(f"rotation about body {_direction(result.rotation_directions[2])} rests on "
                     f"the directions of travel alone ({axes_text}); its sigma "
                     "assumes the odometry's translations are as good as its turns")
    for k in np.flatnonzero(~result.rotation_determined):
        notes.append(f"rotation about body {_AXES[k]} not determined (sigma "
                     f"{result.rotation_sigma_deg[k]:.2g} deg): {axes_text}; the directions of "
                     "travel did not pin it either; drive turns and a figure-eight")
    for k in np.flatnonzero(~result.lever_arm_determined):
        notes.append(f"lever arm along body {_AXES[k]} not determined (sigma "
                     f"{result.lever_arm_sigma_m[k]:.2g} m): {axes_text}; a lever arm shows only "
                     "across the rotation axes: turn both ways, and pitch or roll (ramps, "
                     "kerbs) for the component along the vertical")
    return notes


def solve_hand_eye(pairs: MotionPairs, config: HandEyeConfig | None = None) -> HandEyeResult:
    """R_body_lidar and the lever arm from paired relative motions, with their observability.

    Closed form first (one weighted SVD of rotation vectors and translations, lever arm ignored),
    then Gauss-Newton on rotation and lever arm together, with variance components for the two
    kinds of residual and rejection of pairs beyond ``outlier_sigma``.

    Raises
    ------
    SolverError
        Fewer than 3 motion pairs.
    """
    config = config or HandEyeConfig()
    M = len(pairs)
    if M < 3:
        raise SolverError(f"hand-eye: only {M} motion pair(s) between scans the trajectory covers; "
                          "the lidar odometry and the trajectory must overlap over a longer drive")
    alpha_A, alpha_B = so3_log(pairs.R_A), so3_log(pairs.R_B)
    # Residual sigmas per body axis: the odometry's errors are not isotropic (a turn error
    # grows into a lateral error of travel, none along it).
    sigma_rot, sigma_trans = np.full(3, np.radians(0.2)), np.full(3, 0.05)
    inlier = np.ones(M, bool)
    a = np.concatenate([alpha_A, pairs.t_A])
    b = np.concatenate([alpha_B, pairs.t_B])
    w = np.concatenate([np.full(M, sigma_rot[0]**-2), np.full(M, sigma_trans[0]**-2)])
    R_X, t_X = _wahba(a, b, w), np.zeros(3)
    # One weight per pair: over the few scans of a pair, kiss-icp's error (each pose registered
    # to the local map) hardly grows with the pair's length (measured on the Leo drive).
    for _ in range(8):
        sub = pairs.select(inlier)
        w_rot = np.tile(sigma_rot**-2, (len(sub), 1))
        w_trans = np.tile(sigma_trans**-2, (len(sub), 1))
        R_X, t_X, H = _gauss_newton(sub, R_X, t_X, w_rot, w_trans, config)
        r_rot, r_trans = _residuals(pairs, R_X, t_X)
        robust_rot = _robust_sigma(r_rot[inlier], 1e-7)
        robust_trans = _robust_sigma(r_trans[inlier], 1e-6)
        new_inlier = ((np.linalg.norm(r_rot / robust_rot, axis=1) <= config.outlier_sigma)
                      & (np.linalg.norm(r_trans / robust_trans, axis=1) <= config.outlier_sigma))
        if new_inlier.sum() < 3:
            new_inlier = inlier
        new_rot = _rms_sigma(r_rot[new_inlier], 1e-7)
        new_trans = _rms_sigma(r_trans[new_inlier], 1e-6)
        converged = (np.array_equal(new_inlier, inlier)
                     and np.allclose(new_rot / sigma_rot, 1, atol=0.01)
                     and np.allclose(new_trans / sigma_trans, 1, atol=0.01))
        inlier, sigma_rot, sigma_trans = new_inlier, new_rot, new_trans
        if converged:
            break
    sub = pairs.select(inlier)
    w_rot = np.tile(sigma_rot**-2, (len(sub), 1))
    w_trans = np.tile(sigma_trans**-2, (len(sub), 1))
    R_X, t_X, H = _gauss_newton(sub, R_X, t_X, w_rot, w_trans, config)

    covariance = np.linalg.inv(H)
    sigma = np.sqrt(np.diag(covariance))
    rotation_sigma_deg = np.degrees(sigma[:3])
    lever_arm_sigma_m = sigma[3:]
    lever_arm_determined = lever_arm_sigma_m <= config.max_lever_arm_sigma_m
    rot_sv, rot_dirs = _stacked_singular(skew(so3_log(sub.R_A)), np.ones(len(sub)))
    lever_sv, lever_dirs = _stacked_singular(sub.R_A - np.eye(3), np.ones(len(sub)))
    result = HandEyeResult(
        R_body_lidar=R_X,
        lever_arm_m=np.where(lever_arm_determined, t_X, 0.0),
        rotation_sigma_deg=rotation_sigma_deg,
        lever_arm_sigma_m=lever_arm_sigma_m,
        rotation_determined=rotation_sigma_deg <= config.max_rotation_sigma_deg,
        lever_arm_determined=lever_arm_determined,
        rotation_singular_values=rot_sv,
        rotation_directions=rot_dirs,
        lever_arm_singular_values=lever_sv,
        lever_arm_directions=lever_dirs,
        sigma_rotation_deg=float(np.degrees(np.sqrt(np.mean(sigma_rot**2)))),
        sigma_translation_m=float(np.sqrt(np.mean(sigma_trans**2))),
        n_pairs=M,
        n_inliers=int(inlier.sum()),
    )
    result.notes = _notes(result, sub)
    return result


# ----------------------------------------------------------------------------- clock offset


def _best_lag(lags: Array, rate_ins: Array, rate_lidar: Array) -> tuple[float, int, float, Array]:
    """Lag minimising the mean squared rate mismatch, refined by a parabola; its sigma; the cost.

    ``rate_ins`` (L, n) holds the INS rates of the n intervals at each of the L lags.
    """
    step = float(lags[1] - lags[0])
    cost = np.mean((rate_ins - rate_lidar) ** 2, axis=1)
    best = int(np.argmin(cost))
    lag, curvature = float(lags[best]), np.nan
    if 0 < best < len(lags) - 1:
        c_m, c_0, c_p = cost[best - 1], cost[best], cost[best + 1]
        denom = c_m - 2 * c_0 + c_p
        if denom > 0:
            lag += 0.5 * step * (c_m - c_p) / denom
            curvature = denom / step**2
    n = rate_ins.shape[1]
    residual = rate_ins[best] - rate_lidar
    sigma_r2 = float(np.sum(residual**2) / max(n - 1, 1))
    # cost = mean(r^2): d2cost/dlag2 = 2 mean((dr/dlag)^2), var(lag) = sigma_r^2 / sum (dr/dlag)^2
    sigma = (float(np.sqrt(sigma_r2 / (0.5 * curvature * n)))
             if np.isfinite(curvature) and curvature > 0 else float("inf"))
    return lag, best, sigma, cost


def estimate_time_offset(time: Array, T_odom_lidar: Array, trajectory: LocalTrajectory, *,
                         ok: NDArray[np.bool_] | None = None,
                         config: HandEyeConfig | None = None) -> TimeOffsetEstimate:
    """The lidar clock offset that best aligns odometry and INS rotation rates.

    For each lag on a grid of ``lag_step_s`` within ``max_lag_s``, the INS rotation over every
    interval between consecutive well-registered scans (shifted by the lag) is compared with the
    odometry's; the mean squared mismatch of the rates is minimised and refined by a parabola
    through the best three lags. Rate magnitudes do not depend on the mounting, so this needs no
    rotation. The sigma follows from the curvature of the mismatch and the residual at its
    minimum, widened to half the difference of the offsets the two halves of the drive give.
    """
    config = config or HandEyeConfig()
    time = np.asarray(time, np.float64)
    ok = np.ones(len(time), bool) if ok is None else np.asarray(ok, bool)
    lags = np.arange(-config.max_lag_s, config.max_lag_s + 0.5 * config.lag_step_s,
                     config.lag_step_s)
    i = np.flatnonzero(ok[:-1] & ok[1:])
    t0, t1 = time[i], time[i + 1]
    # Only the interval ends are interpolated: short dropouts of the INS do not matter here.
    trajectory = LocalTrajectory(
        trajectory.time, trajectory.p_local, trajectory.R_local_body, source=trajectory.source,
        gap_factor=max(trajectory.gap_factor, config.max_gap_s / trajectory.sample_interval))
    ends = np.concatenate([t0[:, None] - lags, t1[:, None] - lags], axis=1)
    served = trajectory.coverage(ends.ravel()).inside.reshape(ends.shape).all(axis=1)
    i, t0, t1 = i[served], t0[served], t1[served]
    nan = TimeOffsetEstimate(0.0, float("inf"), float("nan"), False, "", lags,
                             np.full(len(lags), np.nan), len(i))
    if len(i) < 10:
        nan.reason = f"only {len(i)} scan intervals inside the trajectory; at least 10 are needed"
        return nan
    dt = t1 - t0
    rate_lidar = _angle(np.swapaxes(T_odom_lidar[i, :3, :3], -1, -2) @ T_odom_lidar[i + 1, :3, :3]) / dt

    L = len(lags)
    _, R0 = trajectory.interpolate((t0[None, :] - lags[:, None]).ravel())
    _, R1 = trajectory.interpolate((t1[None, :] - lags[:, None]).ravel())
    rate_ins = (_angle(np.swapaxes(R0, -1, -2) @ R1) / np.tile(dt, L)).reshape(L, -1)
    lag, best, sigma, cost = _best_lag(lags, rate_ins, rate_lidar)
    # Its two halves in time, found separately: a spread the formal sigma does not cover (a
    # drifting clock, latency that changes) widens the sigma.
    first = t0 < np.median(t0)
    halves = tuple(_best_lag(lags, rate_ins[:, part], rate_lidar[part])[0]
                   for part in (first, ~first))
    sigma = max(sigma, 0.5 * abs(halves[1] - halves[0]))
    spread = float(np.std(rate_ins[best]))
    correlation = (float(np.corrcoef(rate_ins[best], rate_lidar)[0, 1]) if spread > 0
                   else float("nan"))
    reasons = []
    if best in (0, L - 1):
        reasons.append(f"the best lag is at the edge of the +/- {config.max_lag_s} s search")
    if not np.isfinite(sigma) or sigma > 0.25 * dt.mean():
        reasons.append(f"the rate mismatch hardly changes with the lag (sigma {sigma:.3g} s); "
                       "the drive needs turns that start and stop")
    if not correlation > 0.5:
        reasons.append(f"lidar and INS rotation rates correlate only {correlation:.2f}")
    return TimeOffsetEstimate(
        time_offset_s=lag, sigma_s=sigma, correlation=correlation,
        plausible=not reasons, reason="; ".join(reasons), lags_s=lags, cost=cost,
        n_intervals=len(i), halves_s=halves,
    )


def hand_eye(time: Array, T_odom_lidar: Array, trajectory: LocalTrajectory, *,
             ok: NDArray[np.bool_] | None = None, config: HandEyeConfig | None = None,
             estimate_offset: bool = True) -> HandEyeResult:
    """Clock offset (when plausible), then rotation and lever arm, from lidar odometry and INS.

    Parameters
    ----------
    time, T_odom_lidar, ok : the lidar odometry (graphcal.spinning.odometry.LidarOdometry's
        ``time``, ``T_odom_lidar``, ``ok``).
    trajectory : the INS trajectory in a local frame.
    estimate_offset : search the clock offset first; pairs use it only when it is plausible.
    """
    config = config or HandEyeConfig()
    offset = (estimate_time_offset(time, T_odom_lidar, trajectory, ok=ok, config=config)
              if estimate_offset else None)
    used = offset.time_offset_s if offset is not None and offset.plausible else 0.0
    pairs = relative_motions(time, T_odom_lidar, trajectory, ok=ok, time_offset_s=used,
                             config=config)
    result = solve_hand_eye(pairs, config)
    result.time_offset = offset
    if offset is not None and not offset.plausible:
        result.notes.append(f"clock offset not determined ({offset.reason}); motions paired "
                            "with no offset")
    return result
