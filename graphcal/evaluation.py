"""Accuracy against the truth of a simulated drive.

:func:`compare_to_truth` reads graphcal simulate's truth.json + truth.npz (per-epoch errors);
:func:`compare_to_independent_truth` the per-run truth.json of another simulator
(../shared/data/independent).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from graphcal.errors import InputError
from graphcal.model import Estimate, RunGeometry, interpolate_nodes, node_segments
from graphcal.pipeline import Calibration
from graphcal.problem import accuracy_between_nodes

Array = NDArray[np.float64]


class RunRms(NamedTuple):
    """RMS 3D position error of one run: navigation (before) and corrected trajectory (after).

    kind is "weak" when the run has a weak-GNSS stretch, "good" otherwise; rms_after_m is None
    where the truth does not say (:func:`compare_to_independent_truth`). axes_before_m /
    axes_after_m: the same RMS per axis along-track, cross-track (of the run's mean heading) and
    up, where the truth has per-epoch errors (the patches see the three very differently).
    """

    name: str
    kind: str
    rms_before_m: float
    rms_after_m: float | None
    axes_before_m: tuple[float, float, float] | None = None
    axes_after_m: tuple[float, float, float] | None = None
    # the corrected trajectory's a-posteriori position sigma (smrmsg_adjusted.out): its 3D RMS
    # over the run, and the RMS of error / sigma per axis east, north, up (1 for honest sigmas)
    sigma_after_m: float | None = None
    z_after: tuple[float, float, float] | None = None


@dataclass
class TruthComparison:
    """Errors of a calibration against the simulation's truth.

    boresight_error_deg : per scanner, estimated minus true (3,).  sigma_ratio : |error| / sigma.
    trajectory_rms_before_m / after_m : RMS 3D position error of the navigation solution and of
    the corrected trajectory over the runs' shots (good and weak segments apart).
    runs : the same per run.
    """

    boresight_error_deg: dict[str, Array]
    sigma_ratio: dict[str, Array]
    trajectory_rms_before_m: float
    trajectory_rms_after_m: float
    weak_rms_before_m: float | None
    weak_rms_after_m: float | None
    good_rms_before_m: float
    good_rms_after_m: float
    runs: list[RunRms] = field(default_factory=list)


def load_truth(truth_json: str | Path) -> tuple[dict, dict[str, Array]]:
    path = Path(truth_json)
    if not path.is_file():
        raise InputError(f"{path}: truth file not found (graphcal simulate writes truth.json)")
    truth = json.loads(path.read_text())
    arrays = np.load(path.parent / truth["trajectory"]["file"])
    return truth, {k: arrays[k] for k in arrays.files}


def compare_to_truth(calib: Calibration, truth_json: str | Path) -> TruthComparison:
    truth, arrays = load_truth(truth_json)
    result, problem, est = calib.result, calib.problem, calib.solution.estimate
    true_rpy = np.asarray(truth["scanner"]["true_boresight_rpy_deg"], float)
    errors, ratios = {}, {}
    for name, sc in result.scanners.items():
        errors[name] = sc.boresight_rpy_deg - true_rpy
        ratios[name] = np.abs(errors[name]) / sc.boresight_sigma_deg
    t_truth = arrays["time"]
    err_local = arrays["position_error_local_m"]
    weak = [tuple(w) for w in (truth["navigation"].get("weak_gnss_windows_s")
                               or _weak_windows(truth))]
    before, after, is_weak, runs = [], [], [], []
    for run in problem.runs:
        t = _sample_times(run)
        e = np.stack([np.interp(t, t_truth, err_local[:, k]) for k in range(3)], -1)
        w = (np.any([(t >= w0) & (t <= w1) for w0, w1 in weak], axis=0)
             if weak else np.zeros(len(t), bool))
        before.append(e)
        after.append(e + _correction_at(run, est, t))  # corrected = nav + d; error = nav + d - true
        is_weak.append(w)
        axes = _run_axes(run)
        sigma, z = None, None
        if problem.estimate_trajectory and calib.solution.node_cov:
            ned = accuracy_between_nodes(calib.drive.local, run.node_times,
                                         calib.solution.node_cov[run.group], t)[0]
            enu = np.maximum(ned[:, [1, 0, 2]], 1e-9)
            sigma = _rms(enu)
            z = _axis_rms(after[-1] / enu)
        runs.append(RunRms(run.name, "weak" if w.any() else "good", _rms(e), _rms(after[-1]),
                           _axis_rms(e @ axes.T), _axis_rms(after[-1] @ axes.T), sigma, z))
    b, a, w = np.concatenate(before), np.concatenate(after), np.concatenate(is_weak)
    return TruthComparison(
        errors, ratios, _rms(b), _rms(a),
        _rms(b[w]) if w.any() else None, _rms(a[w]) if w.any() else None, _rms(b[~w]),
        _rms(a[~w]), runs)


def _sample_times(run: RunGeometry) -> Array:
    return np.linspace(run.t.min(), run.t.max(), 400)


def _correction_at(run: RunGeometry, est: Estimate, t: Array) -> Array:
    """The run's position correction d (N, 3) at times t inside its span, local ENU metres."""
    return interpolate_nodes(est.nodes[run.group], *node_segments(run.node_times, t))[1]


def _run_axes(run: RunGeometry) -> Array:
    """Rows along-track, cross-track and up of a run's mean heading (local ENU)."""
    forward = np.asarray(run.R_nav[:, :2, 0], np.float64).mean(axis=0)
    a = forward / max(float(np.linalg.norm(forward)), 1e-12)
    return np.array([[a[0], a[1], 0.0], [a[1], -a[0], 0.0], [0.0, 0.0, 1.0]])


def _axis_rms(x: Array) -> tuple[float, float, float]:
    r = np.sqrt(np.mean(x**2, axis=0))
    return float(r[0]), float(r[1]), float(r[2])


def _rms(x: Array) -> float:
    """RMS length of (N, 3) vectors."""
    return float(np.sqrt(np.mean(np.sum(x**2, axis=1)))) if len(x) else float("nan")


@dataclass
class IndependentComparison:
    """A calibration against the truth.json of an independent simulator.

    boresight_error_deg : per scanner, estimated minus true (3,).  sigma_ratio : |error| / sigma.
    runs : per run, the truth's navigation error RMS (``nav_pos_error_rms_m``) as rms_before_m
    and, as rms_after_m, the RMS of the corrected trajectory's deviation from the truth when the
    navigation is perfect (then it is the correction d itself), else None.
    trajectory_rms_after_m : the same over all runs (None unless the navigation is perfect).
    correction_rms_m : RMS of the corrections d over all runs.
    """

    boresight_error_deg: dict[str, Array]
    sigma_ratio: dict[str, Array]
    runs: list[RunRms]
    trajectory_rms_after_m: float | None
    correction_rms_m: float


def compare_to_independent_truth(calib: Calibration,
                                 truth_json: str | Path) -> IndependentComparison:
    """Compare with a truth.json of the form of ../shared/data/independent/*/truth.json.

    That file holds ``boresight_rpy_deg`` (the true boresight of every scanner) and ``runs``
    (``run``, ``t0``, ``t1``, ``weak_gps``, ``nav_pos_error_rms_m`` per run), no per-epoch
    errors: the runs of the calibration are matched to the truth's by time.
    """
    path = Path(truth_json)
    if not path.is_file():
        raise InputError(f"{path}: truth file not found")
    truth = json.loads(path.read_text())
    if "boresight_rpy_deg" not in truth or "runs" not in truth:
        raise InputError(f"{path}: expected the keys boresight_rpy_deg and runs of an "
                         "independent truth.json")
    result, est = calib.result, calib.solution.estimate
    true_rpy = np.asarray(truth["boresight_rpy_deg"], float)
    errors = {name: sc.boresight_rpy_deg - true_rpy for name, sc in result.scanners.items()}
    ratios = {name: np.abs(errors[name]) / sc.boresight_sigma_deg
              for name, sc in result.scanners.items()}
    runs, corrections = [], []
    perfect = True
    for run in calib.problem.runs:
        t = _sample_times(run)
        mid = float(np.median(run.t))
        match = [r for r in truth["runs"] if r["t0"] <= mid <= r["t1"]]
        if not match:
            raise InputError(f"{path}: no run of the truth spans {run.name} (t = {mid:.1f} s)")
        nav_rms = float(match[0]["nav_pos_error_rms_m"])
        d = _correction_at(run, est, t)
        corrections.append(d)
        perfect &= nav_rms == 0.0
        runs.append(RunRms(run.name, "weak" if match[0].get("weak_gps") else "good", nav_rms,
                           _rms(d) if nav_rms == 0.0 else None))
    d_all = np.concatenate(corrections)
    return IndependentComparison(errors, ratios, runs, _rms(d_all) if perfect else None,
                                 _rms(d_all))


def _weak_windows(truth: dict) -> list[tuple[float, float]]:
    out = []
    for seg in truth["navigation"].get("weak_gnss", []):
        if isinstance(seg, dict):
            t0 = seg.get("start_time_s", seg.get("t0"))
            t1 = seg.get("end_time_s", seg.get("t1"))
            if t0 is not None and t1 is not None:
                out.append((float(t0), float(t1)))
    return out
