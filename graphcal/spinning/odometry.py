"""Lidar odometry of a spinning lidar over its scans, with kiss-icp.

Each scan goes through ``kiss_icp.kiss_icp.KissICP.register_frame`` with its per-point times, so
kiss-icp removes the motion within the revolution (deskew) and registers the scan to its local map.
The result is the lidar pose ``T_odom_lidar`` at each scan's reference time: the odometry frame
is the lidar frame at the first scan's reference time.

Deskew and the scan interval. kiss-icp 1.3.0 stretches each scan's point times onto [0, 1] and
moves a point stamped s by ``exp((s - 1) log(last_delta))``: it assumes one scan spans the motion
between two consecutive scans, and refers the deskewed scan to its LAST point's time. When scans
were recorded sparsely (the Leo drive keeps one 0.1 s revolution every 0.7 s) that motion is
several times too large, so the relative motion handed to kiss-icp's own deskew is scaled to the
scan's duration (:class:`_DurationScaledDeskew`).

The reference time of a pose is the scan's mid-time, as measured: on the simulated spinning demo
(configs/spinning_demo.toml, the lidar clock 7 ms late) the hand-eye's clock offset comes out
+69.5 ms with the poses at the scans' last points and +19.6 ms (sigma 13.3) at their mid-times.
"""

from __future__ import annotations

import time as _time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP
from kiss_icp.voxelization import voxel_down_sample
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from graphcal.errors import InputError
from graphcal.io.scans import Scan
from graphcal.rotations import so3_exp, so3_left_jacobian, so3_log

Array = NDArray[np.float64]


class OdometryConfig(BaseModel):
    """kiss-icp settings for a 16- to 128-ring spinning lidar on a car or a small robot."""

    model_config = ConfigDict(extra="forbid")

    max_range_m: float = Field(100.0, gt=0, description="Points farther than this are dropped (VLP-16: 100 m rated)")
    min_range_m: float = Field(1.0, ge=0, description="Points nearer than this are dropped (the vehicle's own body)")
    voxel_size_m: float = Field(1.0, gt=0, description="Map voxel (kiss-icp: max range / 100; 0.5 in tight spaces); keypoints at 1.5x this")
    max_points_per_voxel: int = Field(20, gt=0, description="Map points kept per voxel")
    deskew: bool = Field(True, description="Remove the motion within each revolution from the per-point times")
    max_threads: int = Field(0, ge=0, description="Registration threads (0: all cores)")
    fitness_distance_m: float = Field(0.5, gt=0, description="A registered keypoint this near the previous scan's points counts as fitting")
    min_fitness: float = Field(0.3, ge=0, le=1, description="A registration with a smaller fraction of fitting keypoints is not ok")
    min_keypoints: int = Field(100, ge=0, description="A registration with fewer keypoints is not ok")

    def kiss_config(self) -> KISSConfig:
        """The equivalent kiss-icp configuration."""
        cfg = KISSConfig()
        cfg.data.max_range = self.max_range_m
        cfg.data.min_range = self.min_range_m
        cfg.data.deskew = self.deskew
        cfg.mapping.voxel_size = self.voxel_size_m
        cfg.mapping.max_points_per_voxel = self.max_points_per_voxel
        cfg.registration.max_num_threads = self.max_threads
        return cfg


@dataclass
class LidarOdometry:
    """kiss-icp poses of the lidar, one per scan, and how well each scan registered.

    Attributes
    ----------
    time : (K,) reference time of each pose, seconds on the lidar clock (the scans' ``t``).
    T_odom_lidar : (K, 4, 4) lidar pose in the odometry frame (the first scan's lidar frame).
    n_keypoints : (K,) keypoints kiss-icp registered.
    fitness : (K,) fraction of keypoints within ``fitness_distance_m`` of the previous scan's
        points after registration (1.0 for the first scan).
    threshold_m : (K,) kiss-icp's adaptive correspondence threshold (sigma) at that scan.
    deviation_m, deviation_deg : (K,) how far the registration moved the pose from kiss-icp's
        constant-velocity prediction.
    ok : (K,) bool, enough keypoints and fitness.
    sources : the scans' sources.
    seconds : wall time of the registration.
    """

    time: Array
    T_odom_lidar: Array
    n_keypoints: NDArray[np.int64]
    fitness: Array
    threshold_m: Array
    deviation_m: Array
    deviation_deg: Array
    ok: NDArray[np.bool_]
    sources: list[str]
    seconds: float

    def __len__(self) -> int:
        return len(self.time)

    @property
    def scans_per_second(self) -> float:
        return len(self) / self.seconds if self.seconds > 0 else float("inf")


def pose_matrix(R: Array, p: Array) -> Array:
    """Rigid motions (..., 4, 4) from rotations R (..., 3, 3) and translations p (..., 3)."""
    R, p = np.asarray(R, np.float64), np.asarray(p, np.float64)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], p.shape[:-1]) + (4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, p, 1.0
    return T


def odometry_in_local(T_odom_lidar: Array, T_body_lidar: Array, T_local_body_first: Array
                      ) -> Array:
    """The body poses kiss-icp's odometry implies in the local frame, aligned at the first scan.

    The lidar's motion since the first scan, carried to the body through the mounting
    ``X = T_body_lidar`` and started from the INS body pose at the first scan:

        T_local_body[k] = T_local_body_first X T_odom_lidar[0]^-1 T_odom_lidar[k] X^-1

    so where the odometry and the INS agree, so do these poses and the INS (drift, a GNSS
    outage and a wrong mounting part them).

    Parameters
    ----------
    T_odom_lidar : (K, 4, 4) lidar poses in the odometry frame (:class:`LidarOdometry`).
    T_body_lidar : (4, 4) the mounting: R_bs and the lever arm a_b (body frame, metres).
    T_local_body_first : (4, 4) the INS body pose at the first scan, local ENU.

    Returns
    -------
    (K, 4, 4) body poses in the local ENU frame; the first is ``T_local_body_first``.
    """
    T_local_odom = T_local_body_first @ T_body_lidar @ np.linalg.inv(T_odom_lidar[0])
    return T_local_odom @ np.asarray(T_odom_lidar, np.float64) @ np.linalg.inv(T_body_lidar)


def se3_power(T: Array, fraction: float) -> Array:
    """``exp(fraction * log(T))`` of one (4, 4) rigid motion: the same screw motion, scaled."""
    omega = so3_log(T[:3, :3])
    v = np.linalg.solve(so3_left_jacobian(omega), T[:3, 3])
    out = np.eye(4)
    out[:3, :3] = so3_exp(fraction * omega)
    out[:3, 3] = so3_left_jacobian(fraction * omega) @ (fraction * v)
    return out


class _DurationScaledDeskew:
    """Stands in for ``KissICP.preprocessor``: hands kiss-icp's own deskew the motion over the scan.

    kiss-icp passes the motion between the previous two scans; ``fraction`` (scan duration over
    the interval between the two scans' reference times) scales it to the scan's own span.
    """

    def __init__(self, inner) -> None:
        self.inner = inner
        self.fraction = 1.0

    def preprocess(self, frame: Array, timestamps: Array, relative_motion: Array) -> Array:
        motion = relative_motion if self.fraction == 1.0 else se3_power(relative_motion,
                                                                        self.fraction)
        return self.inner.preprocess(frame, timestamps, motion)


def _rotation_deg(T: Array) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(T[:3, :3]))))


def _fitness(source_odom: Array, previous_odom: Array | None, distance: float) -> float:
    """Fraction of registered keypoints within ``distance`` of the previous scan's points."""
    if previous_odom is None or len(source_odom) == 0:
        return 1.0
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source_odom))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(previous_odom))
    d = np.asarray(src.compute_point_cloud_distance(dst))
    return float(np.mean(d < distance))


def _transform(T: Array, x: Array) -> Array:
    return x @ T[:3, :3].T + T[:3, 3]


def run_odometry(scans: Sequence[Scan], config: OdometryConfig | None = None, *,
                 predicted_motion: Array | None = None) -> LidarOdometry:
    """Register every scan with kiss-icp and return the lidar poses and their quality.

    Parameters
    ----------
    scans
        Revolutions of one lidar in time order (``Scan.t`` per point, lidar frame).
    config
        kiss-icp settings; defaults suit a VLP-16 on a car or robot.
    predicted_motion
        (K, 4, 4) lidar motion from the previous scan's reference time to each scan's, e.g. from
        the INS and a first mounting (:func:`graphcal.spinning.handeye.predicted_lidar_motions`);
        it replaces kiss-icp's constant-velocity guess and deskew motion wherever it is finite.
        Without it, a sharp turn between sparse scans can send a registration astray.

    Returns
    -------
    LidarOdometry
        Pose of the lidar at each scan's reference time (its mid-time).

    Raises
    ------
    InputError
        Scans out of time order, or a scan without points.
    """
    config = config or OdometryConfig()
    if not scans:
        raise InputError("no scans to register; check the scans folder")
    t_first = np.array([s.t.min() if len(s) else np.nan for s in scans])
    t_last = np.array([s.t.max() if len(s) else np.nan for s in scans])
    empty = [s.source for s in scans if len(s) == 0]
    if empty:
        raise InputError(f"{empty[0]}: the scan holds no point; remove it or re-export the scans")
    t_ref = 0.5 * (t_first + t_last)
    if predicted_motion is not None and np.shape(predicted_motion) != (len(scans), 4, 4):
        raise InputError(f"predicted_motion has shape {np.shape(predicted_motion)}; expected "
                         f"({len(scans)}, 4, 4), one motion per scan")
    if np.any(np.diff(t_ref) <= 0):
        k = int(np.argmax(np.diff(t_ref) <= 0)) + 1
        raise InputError(f"{scans[k].source}: the scan is not later than the one before it; "
                         "give the scans in time order without duplicates")

    kiss = KissICP(config.kiss_config())
    deskew = _DurationScaledDeskew(kiss.preprocessor)
    kiss.preprocessor = deskew

    K = len(scans)
    T_odom_lidar = np.empty((K, 4, 4))
    n_keypoints = np.zeros(K, np.int64)
    fitness, threshold = np.ones(K), np.zeros(K)
    deviation_m, deviation_deg = np.zeros(K), np.zeros(K)
    previous_odom: Array | None = None
    start = _time.perf_counter()
    for k, scan in enumerate(scans):
        if k > 0:
            deskew.fraction = float((t_last[k] - t_first[k]) / (t_ref[k] - t_ref[k - 1]))
            if predicted_motion is not None and np.all(np.isfinite(predicted_motion[k])):
                kiss.last_delta = np.asarray(predicted_motion[k], np.float64)
        predicted = kiss.last_pose @ kiss.last_delta
        threshold[k] = kiss.adaptive_threshold.get_threshold()
        frame, source = kiss.register_frame(np.ascontiguousarray(scan.x_lidar, np.float64),
                                            scan.t - t_first[k])
        pose = kiss.last_pose.copy()
        T_odom_lidar[k] = pose
        n_keypoints[k] = len(source)
        deviation = np.linalg.inv(predicted) @ pose
        deviation_m[k] = float(np.linalg.norm(deviation[:3, 3]))
        deviation_deg[k] = _rotation_deg(deviation)
        fitness[k] = _fitness(_transform(pose, source), previous_odom, config.fitness_distance_m)
        previous_odom = _transform(pose, voxel_down_sample(frame, 0.5 * config.voxel_size_m))
    seconds = _time.perf_counter() - start
    ok = (n_keypoints >= config.min_keypoints) & (fitness >= config.min_fitness)
    return LidarOdometry(time=t_ref, T_odom_lidar=T_odom_lidar, n_keypoints=n_keypoints,
                         fitness=fitness, threshold_m=threshold, deviation_m=deviation_m,
                         deviation_deg=deviation_deg, ok=ok, sources=[s.source for s in scans],
                         seconds=seconds)
