"""kiss-icp's lidar motions between trajectory nodes, as relative-pose factors of the graph.

    motions = relative_motions(time, T_odom_lidar, ok, node_times, offset, C, R_nav, p_nav)
    motions = weighted(motions, R_body_lidar, lever_arm, good, gate)   # the data's sigmas, gated
    r0, J = motion_residual_rows(motions, R_body_lidar, lever_arm)     # 6 linear rows a step

Where GNSS is weak, the navigation prior lets the trajectory wander by decimetres; the lidar's own
odometry knows how the vehicle moved from one node to the next. The lidar pose is interpolated
at every node time (on the lidar clock: node time + clock offset) between the two registered
scans around it, and the motion from node k to node k+1 becomes a 6-row factor on the two nodes'
corrections [theta, d]: the body's rotation and translation from k to k+1 (node k's body frame)
as the corrected navigation has them, against the lidar's motion carried to the body through
the mounting X = (R_bs, a),

    dT_body = X dT_lidar X^-1.

Linear in the corrections (they are far below a degree; theta on the left of R_nav, d added):

    rotation:     Log(R_k^T R_k+1 dR_body^T) + R_k^T (theta_k+1 - theta_k)
    translation:  R_k^T dp - dt_body + R_k^T (d_k+1 - d_k) + R_k^T [dp]x theta_k

with dp = p_k+1 - p_k of the navigation. The mounting is held at the estimate the factors are
made at (they are made again at every outer iteration): the factors shape the trajectory and
leave the mounting to the patches.

Their sigmas are the data's: the robust spread of the residuals at the start, per body axis,
over the node steps where the navigation is good (GNSS steady, the smrmsg low), so a corridor
where kiss-icp slides along the track weighs its along-track motions accordingly. Steps more
than ``gate`` sigmas out there are left out (a registration that failed without saying so).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from graphcal.rotations import skew, so3_exp, so3_log

Array = NDArray[np.float64]

# A node between two registered scans further apart than this gets no lidar pose.
MAX_SCAN_GAP_S = 0.5
# The sigmas' floor: rotation (rad) and translation (m) per node step.
MIN_SIGMA = np.r_[np.full(3, np.radians(0.002)), np.full(3, 0.002)]


@dataclass
class RelativeMotions:
    """kiss-icp's lidar motion over each node step k -> k+1 that two registered scans bracket.

    Attributes
    ----------
    step : (M,) node index k (within the node group) of each motion k -> k+1.
    R, t : (M, 3, 3), (M, 3) the lidar's motion from node k's time to node k+1's, in the lidar
        frame at node k (x_k = R x_k+1 + t).
    C : (3, 3) the rotation the boresight is against (x_scanner = C x_lidar).
    R_nav, p_nav : (K, 3, 3), (K, 3) the navigation at every node of the group, local frame.
    sigma : (6,) rotation (rad) and translation (m) sigma per body axis over a step of the
        usual length (:func:`weighted`).
    scale : (M,) each step's sigma over ``sigma``: sqrt(its length / the usual step's), as
        for errors independent from scan to scan (nodes closer together where GNSS is weak).
    """

    step: NDArray[np.int64]
    R: Array
    t: Array
    C: Array
    R_nav: Array
    p_nav: Array
    sigma: Array = field(default_factory=lambda: np.ones(6))
    scale: Array | None = None

    def __post_init__(self) -> None:
        if self.scale is None:
            self.scale = np.ones(len(self.step))

    def __len__(self) -> int:
        return len(self.step)

    @property
    def step_sigma(self) -> Array:
        """(M, 6) every step's sigmas."""
        return self.scale[:, None] * self.sigma[None, :]

    def subset(self, keep: NDArray[np.bool_]) -> RelativeMotions:
        return RelativeMotions(self.step[keep], self.R[keep], self.t[keep], self.C, self.R_nav,
                               self.p_nav, self.sigma, self.scale[keep])


def lidar_poses_at(time: Array, T_odom_lidar: Array, ok: NDArray[np.bool_], at: Array
                   ) -> tuple[Array, NDArray[np.bool_]]:
    """Lidar poses (N, 4, 4) at times ``at``, between the two registered scans around each.

    Rotation along the geodesic, translation linear. ``valid`` is False where a bracketing scan
    did not register or the two are more than MAX_SCAN_GAP_S apart.
    """
    i = np.clip(np.searchsorted(time, at, side="right") - 1, 0, len(time) - 2)
    t0, t1 = time[i], time[i + 1]
    valid = (at >= time[0]) & (at <= time[-1]) & ok[i] & ok[i + 1] & (t1 - t0 <= MAX_SCAN_GAP_S)
    alpha = np.clip((at - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)
    A, B = T_odom_lidar[i], T_odom_lidar[i + 1]
    dR = np.swapaxes(A[:, :3, :3], 1, 2) @ B[:, :3, :3]
    T = np.zeros((len(at), 4, 4))
    T[:, :3, :3] = A[:, :3, :3] @ so3_exp(alpha[:, None] * so3_log(dR))
    T[:, :3, 3] = (1.0 - alpha)[:, None] * A[:, :3, 3] + alpha[:, None] * B[:, :3, 3]
    T[:, 3, 3] = 1.0
    return T, valid


def relative_motions(time: Array, T_odom_lidar: Array, ok: NDArray[np.bool_],
                     node_times: Array, time_offset_s: float, C: Array, R_nav: Array,
                     p_nav: Array) -> RelativeMotions:
    """The lidar's motion over every node step both of whose ends have a lidar pose.

    ``time``, ``T_odom_lidar``, ``ok``: the odometry (lidar clock); a node at ``t`` is at
    ``t + time_offset_s`` on it. ``R_nav``, ``p_nav``: the navigation at the nodes.
    """
    T, valid = lidar_poses_at(time, T_odom_lidar, ok, node_times + time_offset_s)
    step = np.flatnonzero(valid[:-1] & valid[1:])
    dT = np.linalg.inv(T[step]) @ T[step + 1]
    length = np.diff(node_times)  # the usual step is the longest (shorter where GNSS is weak)
    scale = np.sqrt(length[step] / length.max()) if len(step) else np.zeros(0)
    return RelativeMotions(step.astype(np.int64), dT[:, :3, :3], dT[:, :3, 3],
                           np.asarray(C, float), np.asarray(R_nav, float),
                           np.asarray(p_nav, float), scale=scale)


def motion_residual_rows(motions: RelativeMotions, R_bl: Array, lever_arm: Array
                         ) -> tuple[Array, Array]:
    """The residual at zero correction (M, 6) and its coefficients (M, 6, 12) on
    [theta_k, d_k, theta_k+1, d_k+1], before the sigmas (see the module docstring).

    ``R_bl`` (3, 3): the rotation lidar -> body (R_bore C); ``lever_arm`` (3,): body frame.
    """
    k = motions.step
    Rk, Rk1 = motions.R_nav[k], motions.R_nav[k + 1]
    dp = motions.p_nav[k + 1] - motions.p_nav[k]
    dR_body = R_bl @ motions.R @ R_bl.T
    dt_body = motions.t @ R_bl.T + lever_arm - dR_body @ lever_arm
    RkT = np.swapaxes(Rk, 1, 2)
    r0 = np.zeros((len(k), 6))
    r0[:, :3] = so3_log(RkT @ Rk1 @ np.swapaxes(dR_body, 1, 2))
    r0[:, 3:] = np.einsum("mij,mj->mi", RkT, dp) - dt_body
    J = np.zeros((len(k), 6, 12))
    J[:, :3, 0:3] = -RkT
    J[:, :3, 6:9] = RkT
    J[:, 3:, 0:3] = RkT @ skew(dp)
    J[:, 3:, 3:6] = -RkT
    J[:, 3:, 9:12] = RkT
    return r0, J


def robust_sigmas(r0: Array, good: NDArray[np.bool_]) -> Array:
    """Per channel, 1.4826 x the median absolute residual over the good steps (floored)."""
    use = r0[good] if good.sum() >= 10 else r0
    return np.maximum(1.4826 * np.median(np.abs(use), axis=0), MIN_SIGMA)


def weighted(motions: RelativeMotions, R_bl: Array, lever_arm: Array, good: NDArray[np.bool_],
             gate: float, sigma: Array | None = None) -> RelativeMotions:
    """The motions with the data's sigmas (``good``: per step, the navigation is good there),
    or with ``sigma``, without the steps more than ``gate`` sigmas out in any channel."""
    if not len(motions):
        return motions
    r0, _ = motion_residual_rows(motions, R_bl, lever_arm)
    r0 = r0 / motions.scale[:, None]  # as over a step of the usual length
    sigma = robust_sigmas(r0, good) if sigma is None else np.asarray(sigma, float)
    keep = np.all(np.abs(r0) <= gate * sigma, axis=1)
    return replace(motions.subset(keep), sigma=sigma)
