"""calibration.json: the result file of ../shared/CONVENTIONS.md, written and read back.

The file holds at least the keys CONVENTIONS.md requires (mode, scanners with boresight_rpy_deg,
boresight_sigma_deg and lever_arm_m, observations, residual_std_m, iterations, runtime_s); graphcal
adds its protocol's settings, the noise model, the iteration history and per-run corrections.
Strict JSON: NaN and infinities are written as null.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from graphcal import __version__
from graphcal.errors import InputError
from graphcal.result import PRIOR_COMPONENTS, CalibrationResult

RESULT_FILE = "calibration.json"


def json_float(x: Any) -> float | None:
    """A plain JSON float; NaN and infinities become null (strict JSON has no NaN)."""
    try:
        value = float(x)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _floats(a: ArrayLike | None) -> list[float | None] | None:
    if a is None:
        return None
    return [json_float(v) for v in np.asarray(a, dtype=np.float64).reshape(-1)]


def _plain(value: Any) -> Any:
    """Settings values as plain JSON types."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return json_float(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    return value if value is None or isinstance(value, str) else str(value)


def _summary(residuals_m: ArrayLike) -> dict[str, float | int | None]:
    r = np.asarray(residuals_m, dtype=np.float64).reshape(-1)
    r = r[np.isfinite(r)]
    if r.size == 0:
        return {"n": 0, "mean": None, "median": None, "rms": None, "p95_abs": None, "max_abs": None}
    return {
        "n": int(r.size),
        "mean": json_float(r.mean()),
        "median": json_float(np.median(r)),
        "rms": json_float(np.sqrt(np.mean(r**2))),
        "p95_abs": json_float(np.quantile(np.abs(r), 0.95)),
        "max_abs": json_float(np.abs(r).max()),
    }


def result_json(result: CalibrationResult) -> dict[str, Any]:
    """The result file's dict: CONVENTIONS.md's keys first, then graphcal's own.

    Required (CONVENTIONS.md): mode, scanners{name: boresight_rpy_deg, boresight_sigma_deg,
    lever_arm_m}, observations, residual_std_m{before, after}, iterations, runtime_s. graphcal adds
    per scanner nominal_boresight_rpy_deg, lever_arm_sigma_m (when present), estimated and
    observability per angle; for a spinning lidar rotation (R_bs), nominal_rotation (C) and its
    source, time_offset_s and time_offset_sigma_s (when estimated), hand_eye (the peer) and
    spinning_notes (observability); and optimizer, sigma0, observation_sigma_m, timings_s, n_patches,
    n_points, settings, residual_summary_m, history, corrections (a summary per run), warnings.
    Every value is a plain JSON type; non-finite numbers are null.
    """
    scanners: dict[str, Any] = {}
    for name, s in result.scanners.items():
        entry: dict[str, Any] = {
            "boresight_rpy_deg": _floats(s.boresight_rpy_deg),
            "boresight_sigma_deg": _floats(s.boresight_sigma_deg),
            "lever_arm_m": _floats(s.lever_arm_m),
        }
        if s.lever_arm_sigma_m is not None:
            entry["lever_arm_sigma_m"] = _floats(s.lever_arm_sigma_m)
        if s.formal_sigma_deg is not None:
            entry["boresight_sigma_formal_deg"] = _floats(s.formal_sigma_deg)
        if s.jackknife_sigma_deg is not None:
            entry["boresight_sigma_jackknife_deg"] = _floats(s.jackknife_sigma_deg)
            if s.jackknife_groups is not None:
                entry["jackknife_groups"] = s.jackknife_groups
        if s.block_jackknife_sigma_deg is not None:
            entry["boresight_sigma_block_jackknife_deg"] = _floats(s.block_jackknife_sigma_deg)
            entry["jackknife_blocks"] = s.jackknife_blocks
        if s.lever_arm_block_jackknife_sigma_m is not None:
            entry["lever_arm_sigma_formal_m"] = _floats(s.lever_arm_formal_sigma_m)
            entry["lever_arm_sigma_block_jackknife_m"] = _floats(
                s.lever_arm_block_jackknife_sigma_m)
        if s.nominal_boresight_rpy_deg is not None:
            entry["nominal_boresight_rpy_deg"] = _floats(s.nominal_boresight_rpy_deg)
        if s.rotation is not None:
            entry["rotation"] = [_floats(row) for row in np.asarray(s.rotation)]
            entry["nominal_rotation"] = [_floats(row) for row in np.asarray(s.nominal_rotation)]
            entry["nominal_rotation_source"] = str(s.nominal_rotation_source)
        if s.time_offset_s is not None:
            entry["time_offset_s"] = json_float(s.time_offset_s)
            entry["time_offset_sigma_s"] = json_float(s.time_offset_sigma_s)
            if s.time_offset_block_jackknife_sigma_s is not None:
                entry["time_offset_sigma_formal_s"] = json_float(s.time_offset_formal_sigma_s)
                entry["time_offset_sigma_block_jackknife_s"] = json_float(
                    s.time_offset_block_jackknife_sigma_s)
            entry["time_offset_rounds"] = _plain(s.time_offset_rounds)
        if s.hand_eye is not None:
            entry["hand_eye"] = _plain(s.hand_eye)
        if s.spinning_notes:
            entry["spinning_notes"] = [str(n) for n in s.spinning_notes]
        entry["estimated"] = bool(s.estimated)
        entry["observability"] = {
            o.angle: {
                "sigma_deg": json_float(o.sigma_deg),
                "prior_sigma_deg": json_float(o.prior_sigma_deg),
                "verdict": str(o.verdict),
                "note": str(o.note),
            }
            for o in s.observability
        }
        scanners[str(name)] = entry

    corrections = []
    for c in result.corrections:
        rot = np.asarray(c.rotation, dtype=np.float64).reshape(-1, 3)
        tra = np.asarray(c.translation, dtype=np.float64).reshape(-1, 3)
        corrections.append(
            {
                "name": str(c.name),
                "n_nodes": int(len(np.asarray(c.times).reshape(-1))),
                "max_rotation_deg": json_float(np.degrees(np.linalg.norm(rot, axis=1).max()))
                if len(rot)
                else None,
                "max_translation_m": json_float(np.linalg.norm(tra, axis=1).max()) if len(tra) else None,
            }
        )
        sigmas = {kind: _floats(np.sqrt(np.mean(np.asarray(v, float) ** 2, axis=0)))
                  for kind, v in (("navigation", c.navigation_sigma_m),
                                  ("adjusted", c.adjusted_sigma_m))
                  if v is not None and len(v)}
        if sigmas:  # RMS over the run's nodes, north / east / down
            corrections[-1]["position_sigma_m"] = sigmas

    return {
        "mode": str(result.mode),
        "scanners": scanners,
        "observations": int(result.observations),
        "residual_std_m": {
            "before": json_float(result.residual_std_before_m),
            "after": json_float(result.residual_std_after_m),
        },
        "iterations": int(result.iterations),
        "runtime_s": json_float(result.runtime_s),
        "graphcal_version": __version__,
        "optimizer": str(result.optimizer),
        "sigma0": json_float(result.sigma0),
        "observation_sigma_m": json_float(result.observation_sigma_m),
        "timings_s": {str(k): json_float(v) for k, v in result.timings_s.items()},
        "n_patches": int(result.n_patches),
        "n_points": int(result.n_points),
        "settings": {str(k): _plain(v) for k, v in result.settings.items()},
        "residual_summary_m": {
            "before": _summary(result.residuals_before_m),
            "after": _summary(result.residuals_after_m),
        },
        "history": [
            {
                "iteration": int(h.iteration),
                "rms_m": json_float(h.rms_m),
                "n_correspondences": int(h.n_correspondences),
                "boresight_rpy_deg": {str(k): _floats(v) for k, v in h.boresight_rpy_deg.items()},
                "sigma0": json_float(h.sigma0),
                "runtime_s": json_float(h.runtime_s),
                "stage": str(h.stage),
                "gate_m": json_float(h.gate_m),
                "n_outliers": int(h.n_outliers),
                "prior_scale": None if h.prior_scale is None else _floats(h.prior_scale),
            }
            for h in result.history
        ],
        "noise_model": None if result.noise_model is None else {
            "observation_variance_factor": json_float(result.noise_model.observation_variance_factor),
            "prior_components": list(PRIOR_COMPONENTS),
            "prior_scale": None if result.noise_model.prior_scale is None else {
                str(k): _floats(v) for k, v in result.noise_model.prior_scale.items()},
            "correlation_time_s": None if result.noise_model.correlation_time_s is None
            else _floats(result.noise_model.correlation_time_s),
            "predicted_residual_std_m": json_float(result.noise_model.predicted_residual_std_m),
            "converged": bool(result.noise_model.converged),
        },
        "corrections": corrections,
        "warnings": [str(w) for w in result.warnings],
    }


def _require(data: Any, path: Path) -> dict[str, Any]:
    """Check the keys every result file has; InputError naming the file and key otherwise."""
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object (a graphcal result file)")
    for key in ("mode", "scanners", "observations", "residual_std_m", "iterations", "runtime_s"):
        if key not in data:
            raise InputError(f"{path}: missing key {key!r}; is this a graphcal calibration.json?")
    if not isinstance(data["scanners"], dict):
        raise InputError(f"{path}: 'scanners' must be an object of scanner name -> mounting")
    for name, s in data["scanners"].items():
        rpy = s.get("boresight_rpy_deg") if isinstance(s, dict) else None
        if not (isinstance(rpy, list) and len(rpy) == 3):
            raise InputError(f"{path}: scanners.{name}.boresight_rpy_deg must be 3 numbers")
    if not isinstance(data["residual_std_m"], dict):
        raise InputError(f"{path}: 'residual_std_m' must be an object with before and after")
    return data


def load_result_json(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a result file (or DIR/calibration.json when given a folder).

    Raises
    ------
    InputError
        The file is missing, unreadable, not JSON, or lacks the keys CONVENTIONS.md requires; the
        one-line message names the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / RESULT_FILE
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(
            f"{path}: no result file here; run graphcal calibrate PROJECT --out DIR first"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the result file ({exc})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None
    return _require(data, path)

