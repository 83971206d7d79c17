"""What a calibration or strip adjustment returns: plain dataclasses, rendered by report/CLI."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

ANGLES = ("roll", "pitch", "yaw")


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


@dataclass
class IterationStats:
    """One outer iteration: re-association, graph update, solve."""

    iteration: int
    rms_m: float
    n_correspondences: int
    boresight_rpy_deg: dict[str, list[float]]
    sigma0: float
    runtime_s: float


@dataclass
class RunCorrection:
    """Trajectory corrections of one run at its nodes, local ENU.

    times (K,), rotation (K, 3) small-angle rotation vector (rad, local frame, applied on the left
    of R_local_body), translation (K, 3) metres added to the IMU position.
    """

    name: str
    times: Array
    rotation: Array
    translation: Array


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
