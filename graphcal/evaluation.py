"""Accuracy against the truth of a simulated drive (truth.json + truth.npz from graphcal simulate)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from graphcal.errors import InputError
from graphcal.pipeline import Calibration

Array = NDArray[np.float64]


@dataclass
class TruthComparison:
    """Errors of a calibration against the simulation's truth.

    boresight_error_deg : per scanner, estimated minus true (3,).  sigma_ratio : |error| / sigma.
    trajectory_rms_before_m / after_m : RMS 3D position error of the navigation solution and of
    the corrected trajectory over the runs' shots (good and weak segments apart).
    """

    boresight_error_deg: dict[str, Array]
    sigma_ratio: dict[str, Array]
    trajectory_rms_before_m: float
    trajectory_rms_after_m: float
    weak_rms_before_m: float | None
    weak_rms_after_m: float | None
    good_rms_before_m: float
    good_rms_after_m: float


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
    before, after, is_weak = [], [], []
    for i, run in enumerate(problem.runs):
        t = np.linspace(run.t.min(), run.t.max(), 400)
        e = np.stack([np.interp(t, t_truth, err_local[:, k]) for k in range(3)], -1)
        k = np.clip(np.searchsorted(run.node_times, t, side="right") - 1, 0,
                    len(run.node_times) - 2)
        a = ((t - run.node_times[k]) / (run.node_times[k + 1] - run.node_times[k]))[:, None]
        d = est.nodes[run.group][k, 3:] * (1 - a) + est.nodes[run.group][k + 1, 3:] * a
        before.append(e)
        after.append(e + d)  # corrected = nav + d; error = nav + d - true
        is_weak.append(np.any([(t >= w0) & (t <= w1) for w0, w1 in weak], axis=0)
                       if weak else np.zeros(len(t), bool))
    b, a, w = np.concatenate(before), np.concatenate(after), np.concatenate(is_weak)

    def rms(x: Array) -> float:
        return float(np.sqrt(np.mean(np.sum(x**2, axis=1)))) if len(x) else float("nan")

    return TruthComparison(
        errors, ratios, rms(b), rms(a),
        rms(b[w]) if w.any() else None, rms(a[w]) if w.any() else None, rms(b[~w]), rms(a[~w]))


def _weak_windows(truth: dict) -> list[tuple[float, float]]:
    out = []
    for seg in truth["navigation"].get("weak_gnss", []):
        if isinstance(seg, dict):
            t0 = seg.get("start_time_s", seg.get("t0"))
            t1 = seg.get("end_time_s", seg.get("t1"))
            if t0 is not None and t1 is not None:
                out.append((float(t0), float(t1)))
    return out
