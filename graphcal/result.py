"""What a calibration or strip adjustment returns: plain dataclasses, rendered by report/CLI."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

ANGLES = ("roll", "pitch", "yaw")


#: Variance components (and correlation times) of the navigation prior, in this order.
PRIOR_COMPONENTS = ("tilt", "heading", "along", "cross", "vertical")


@dataclass
class AngleObservability:
    """Whether the data determine one boresight angle.

    verdict is "determined", "weak" or "not determined"; note says why in one sentence.
    """

    angle: str
    sigma_deg: float
    prior_sigma_deg: float
    verdict: str
    note: str = ""


@dataclass
class ScannerResult:
    """The estimated mounting of one scanner (full boresight, not a change to the nominal)."""

    name: str
    boresight_rpy_deg: Array
    boresight_sigma_deg: Array
    lever_arm_m: Array
    lever_arm_sigma_m: Array | None = None
    nominal_boresight_rpy_deg: Array | None = None
    estimated: bool = True
    observability: list[AngleObservability] = field(default_factory=list)
    formal_sigma_deg: Array | None = None  # the covariance's, when a jackknife widened the sigma
    jackknife_sigma_deg: Array | None = None  # leave-one-run-out ([solver] jackknife)
    jackknife_groups: int | None = None  # groups of runs left out, when fewer than the runs
    block_jackknife_sigma_deg: Array | None = None  # bands of the drive left out (jackknife_blocks)
    jackknife_blocks: int | None = None
    lever_arm_formal_sigma_m: Array | None = None  # the covariance's, when the blocks widened it
    lever_arm_block_jackknife_sigma_m: Array | None = None
    # Spinning lidars (CONVENTIONS.md "Spinning lidars"); None for line scanners.
    rotation: Array | None = None  # (3, 3) full R_bs = R_bore C
    nominal_rotation: Array | None = None  # (3, 3) the C the boresight is against
    nominal_rotation_source: str | None = None  # "project" or "hand-eye" (rotation omitted)
    time_offset_s: float | None = None  # a point stamped t was measured at t - time_offset_s
    time_offset_sigma_s: float | None = None
    time_offset_formal_sigma_s: float | None = None  # the covariance's, when the blocks widened it
    time_offset_block_jackknife_sigma_s: float | None = None
    time_offset_rounds: list[dict] = field(default_factory=list)  # offset, step, sigma per round
    hand_eye: dict | None = None  # the peer: kiss-icp odometry + hand-eye alone, plain values
    spinning_notes: list[str] = field(default_factory=list)  # what is weak, why, what fixes it


@dataclass
class IterationStats:
    """One outer iteration: re-association, graph update, solve."""

    iteration: int
    rms_m: float
    n_correspondences: int
    boresight_rpy_deg: dict[str, list[float]]
    sigma0: float
    runtime_s: float
    stage: str = "joint"  # boresight (trajectory held), joint or strip
    gate_m: float = 0.0  # largest residual admitted into the association
    n_outliers: int = 0  # pairs beyond the gate after the solve
    prior_scale: list[float] | None = None  # median over runs of the prior sigma scales


@dataclass
class NoiseModel:
    """The noise model as estimated from the data (variance components).

    observation_variance_factor : s^2 applied to the a-priori observation sigmas.
    prior_scale : per run, the estimated scale of the navigation prior's sigmas (1 = as the
    smrmsg says) for tilt, heading, horizontal and vertical; None when the trajectory is held.
    predicted_residual_std_m : what the patch noise alone predicts for the residual std.
    converged : whether every stage settled within its iterations.
    correlation_time_s : the prior chain's correlation time per component (tilt, heading,
    horizontal, vertical), as chosen by the evidence or as configured; None when held.
    """

    observation_variance_factor: float
    prior_scale: dict[str, list[float]] | None
    predicted_residual_std_m: float
    converged: bool
    correlation_time_s: list[float] | None = None


@dataclass
class RunCorrection:
    """Trajectory corrections of one run at its nodes, local ENU.

    times (K,), rotation (K, 3) small-angle rotation vector (rad, local frame, applied on the left
    of R_local_body), translation (K, 3) metres added to the IMU position; the nodes are those
    of the run's group inside the run's time span.
    """

    name: str
    times: Array
    rotation: Array
    translation: Array
    # (K, 3) position RMS north / east / down at the nodes, metres: as the navigation's smrmsg
    # states it, and the corrected trajectory's a-posteriori one (None with the trajectory held)
    navigation_sigma_m: Array | None = None
    adjusted_sigma_m: Array | None = None


@dataclass
class CalibrationResult:
    """Everything a protocol, a result file or a rerun recording needs."""

    mode: str
    optimizer: str
    scanners: dict[str, ScannerResult]
    observations: int
    residual_std_before_m: float
    residual_std_after_m: float
    sigma0: float
    observation_sigma_m: float
    iterations: int
    runtime_s: float
    timings_s: dict[str, float]
    n_patches: int
    n_points: int
    settings: dict[str, float | bool | str]
    residuals_before_m: Array
    residuals_after_m: Array
    normals: Array  # (M, 3) local ENU normals of the final correspondences
    history: list[IterationStats] = field(default_factory=list)
    corrections: list[RunCorrection] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    noise_model: NoiseModel | None = None
