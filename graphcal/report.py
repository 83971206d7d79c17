"""Render a calibration: the adjustment protocol (seed Table 3), calibration.json, residuals.png.

The protocol is rendered from the result file's dict, never from the live result, so
``graphcal report DIR`` prints exactly what ``graphcal calibrate`` printed, from calibration.json
alone: ``protocol_text(result) == protocol_from_json(result_json(result))``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from graphcal import __version__
from graphcal.errors import InputError
from graphcal.io.atomic import atomic_path, write_text_atomic
from graphcal.result import ANGLES, CalibrationResult

RESULT_FILE = "calibration.json"
PROTOCOL_FILE = "protocol.txt"
RESIDUALS_FILE = "residuals.png"

_MODE_TEXT = {
    "joint": "joint boresight + trajectory",
    "boresight-only": "boresight only",
    "strip": "strip adjustment (trajectory, boresight held)",
}
_OPTIMIZER_TEXT = {"isam2": "iSAM2", "lm": "Levenberg-Marquardt"}

# The matching thresholds, each on its own line, as (key, label, format). Where the seed's
# Table 3 has "Search active" and "Quadtree cells", the protocol says what graphcal does: a voxel
# grid of cell_size_m (patches.py), candidates in the same cell or the two cells beside it along
# the patch normal (matching.py), at most max_correspondences pairs per iteration.
_SETTING_LINES = (
    ("search_radius_m", "Search radius [m]", "{:.3f}"),
    ("angle_tolerance_deg", "Angle tolerance [deg]", "{:.3f}"),
    ("max_normal_distance_m", "Max. normal dist. [m]", "{:.3f}"),
)
_CANDIDATE_SEARCH = "same cell + the two neighbours along the normal"
# Named above, or not graphcal's behaviour (older result files carry "search_active": true).
_SHOWN_SETTINGS = {key for key, _, _ in _SETTING_LINES} | {
    "min_change_m", "cell_size_m", "max_correspondences", "search_active", "quadtree_active"}
_LABEL_WIDTH = 34


# --------------------------------------------------------------------------------------------
# The result file
# --------------------------------------------------------------------------------------------


def _f(x: Any) -> float | None:
    """A plain JSON float; NaN and infinities become null (strict JSON has no NaN)."""
    try:
        value = float(x)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _floats(a: ArrayLike | None) -> list[float | None] | None:
    if a is None:
        return None
    return [_f(v) for v in np.asarray(a, dtype=np.float64).reshape(-1)]


def _plain(value: Any) -> Any:
    """Settings values as plain JSON types."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _f(value)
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
        "mean": _f(r.mean()),
        "median": _f(np.median(r)),
        "rms": _f(np.sqrt(np.mean(r**2))),
        "p95_abs": _f(np.quantile(np.abs(r), 0.95)),
        "max_abs": _f(np.abs(r).max()),
    }


def result_json(result: CalibrationResult) -> dict[str, Any]:
    """The result file's dict: CONVENTIONS.md's keys first, then graphcal's own.

    Required (CONVENTIONS.md): mode, scanners{name: boresight_rpy_deg, boresight_sigma_deg,
    lever_arm_m}, observations, residual_std_m{before, after}, iterations, runtime_s. graphcal adds
    per scanner nominal_boresight_rpy_deg, lever_arm_sigma_m (when present), estimated and
    observability per angle; and optimizer, sigma0, observation_sigma_m, timings_s, n_patches,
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
        if s.nominal_boresight_rpy_deg is not None:
            entry["nominal_boresight_rpy_deg"] = _floats(s.nominal_boresight_rpy_deg)
        entry["estimated"] = bool(s.estimated)
        entry["observability"] = {
            o.angle: {
                "sigma_deg": _f(o.sigma_deg),
                "prior_sigma_deg": _f(o.prior_sigma_deg),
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
                "max_rotation_deg": _f(np.degrees(np.linalg.norm(rot, axis=1).max()))
                if len(rot)
                else None,
                "max_translation_m": _f(np.linalg.norm(tra, axis=1).max()) if len(tra) else None,
            }
        )

    return {
        "mode": str(result.mode),
        "scanners": scanners,
        "observations": int(result.observations),
        "residual_std_m": {
            "before": _f(result.residual_std_before_m),
            "after": _f(result.residual_std_after_m),
        },
        "iterations": int(result.iterations),
        "runtime_s": _f(result.runtime_s),
        "graphcal_version": __version__,
        "optimizer": str(result.optimizer),
        "sigma0": _f(result.sigma0),
        "observation_sigma_m": _f(result.observation_sigma_m),
        "timings_s": {str(k): _f(v) for k, v in result.timings_s.items()},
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
                "rms_m": _f(h.rms_m),
                "n_correspondences": int(h.n_correspondences),
                "boresight_rpy_deg": {str(k): _floats(v) for k, v in h.boresight_rpy_deg.items()},
                "sigma0": _f(h.sigma0),
                "runtime_s": _f(h.runtime_s),
                "stage": str(h.stage),
                "gate_m": _f(h.gate_m),
                "n_outliers": int(h.n_outliers),
                "prior_scale": None if h.prior_scale is None else _floats(h.prior_scale),
            }
            for h in result.history
        ],
        "noise_model": None if result.noise_model is None else {
            "observation_variance_factor": _f(result.noise_model.observation_variance_factor),
            "prior_components": ["tilt", "heading", "horizontal", "vertical"],
            "prior_scale": None if result.noise_model.prior_scale is None else {
                str(k): _floats(v) for k, v in result.noise_model.prior_scale.items()},
            "predicted_residual_std_m": _f(result.noise_model.predicted_residual_std_m),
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


def write_result(result: CalibrationResult, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write calibration.json, protocol.txt and residuals.png into out_dir, each atomically.

    Returns
    -------
    dict with keys "result", "protocol", "residuals" and the paths written.
    """
    out = Path(out_dir)
    data = result_json(result)
    paths = {
        "result": out / RESULT_FILE,
        "protocol": out / PROTOCOL_FILE,
        "residuals": out / RESIDUALS_FILE,
    }
    write_text_atomic(paths["result"], json.dumps(data, indent=2, allow_nan=False) + "\n")
    write_text_atomic(paths["protocol"], protocol_from_json(data))
    plot_residuals(result, paths["residuals"])
    return paths


# --------------------------------------------------------------------------------------------
# The protocol
# --------------------------------------------------------------------------------------------


def _num(value: Any, fmt: str, missing: str = "-") -> str:
    if value is None:
        return missing
    try:
        return fmt.format(value)
    except (ValueError, TypeError):
        return str(value)


def format_duration(seconds: float | None) -> str:
    """A duration as the seed's protocol writes it: "8 secs, 79 msec" (minutes first when long)."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "-"
    total_ms = int(round(seconds * 1000.0))
    minutes, rest_ms = divmod(total_ms, 60_000)
    secs, ms = divmod(rest_ms, 1000)
    text = f"{secs} secs, {ms} msec"
    return f"{minutes} min, {text}" if minutes else text


def calculation_mode(mode: str | None, optimizer: str | None) -> str:
    """The protocol's Calculation mode line, e.g. "Adjustment (least square fitting), joint ..."."""
    parts = ["Adjustment (least square fitting)"]
    if mode:
        parts.append(_MODE_TEXT.get(mode, str(mode)))
    if optimizer:
        parts.append(_OPTIMIZER_TEXT.get(optimizer, str(optimizer)))
    return ", ".join(parts)


def _header_rows(data: Mapping[str, Any]) -> list[tuple[str, str]]:
    settings = data.get("settings") or {}
    rows = [
        ("Calculation mode", calculation_mode(data.get("mode"), data.get("optimizer"))),
        ("Calculation time", format_duration(_f(data.get("runtime_s")))),
        ("Min. change of error [m]", _num(settings.get("min_change_m"), "{:.6f}")),
        ("Voxel cells [m]", _num(settings.get("cell_size_m"), "{:.3f}")),
        ("Plane patches", _patches(data)),
        ("Candidate search", _CANDIDATE_SEARCH),
    ]
    for key, label, fmt in _SETTING_LINES:
        rows.append((label, _num(settings.get(key), fmt)))
    cap = settings.get("max_correspondences")
    rows.append(("Max. correspondences", "-" if cap is None else
                 f"{_num(cap, '{:d}')} per iteration (a uniform random subset when more)"))
    return rows


def _patches(data: Mapping[str, Any]) -> str:
    """The patches of all runs, e.g. "629 (of 6 runs)" (one correction entry per run)."""
    text = _num(data.get("n_patches"), "{:d}")
    runs = len(data.get("corrections") or [])
    if runs:
        text += f" (of {runs} run{'s' if runs != 1 else ''})"
    return text


def _other_settings(data: Mapping[str, Any]) -> list[tuple[str, str]]:
    settings = data.get("settings") or {}
    return [(str(k), _num(v, "{}")) for k, v in sorted(settings.items())
            if k not in _SHOWN_SETTINGS]


def _results_rows(data: Mapping[str, Any]) -> list[tuple[str, str]]:
    std = data.get("residual_std_m") or {}
    before, after = _f(std.get("before")), _f(std.get("after"))
    rows = [
        ("Number of observations", _num(data.get("observations"), "{:d}")),
        ("Number of points", _num(data.get("n_points"), "{:d}")),
        ("Iterations", _num(data.get("iterations"), "{:d}")),
        ("Error (Std. deviation) [m]", _num(after, "{:.4f}")),
        ("Error before adjustment [m]", _num(before, "{:.4f}")),
    ]
    if before and after is not None:
        rows.append(("Error reduction [%]", f"{100.0 * (1.0 - after / before):.1f}"))
    rows += [
        ("Std. deviation of unit weight", _num(_f(data.get("sigma0")), "{:.3f}")),
        ("Observation sigma [m]", _num(_f(data.get("observation_sigma_m")), "{:.4f}")),
    ]
    return rows


def _scanner_rows(s: Mapping[str, Any]) -> list[tuple[str, str, str, str, str, str]]:
    """(angle, value, 1-sigma, nominal, prior sigma, observability) per angle."""
    rpy = s.get("boresight_rpy_deg") or [None] * 3
    sig = s.get("boresight_sigma_deg") or [None] * 3
    nominal = s.get("nominal_boresight_rpy_deg") or [None] * 3
    obs = s.get("observability") or {}
    rows = []
    for k, angle in enumerate(ANGLES):
        o = obs.get(angle) or {}
        verdict = str(o.get("verdict", "-"))
        rows.append(
            (
                angle.capitalize(),
                _num(_f(rpy[k]), "{:+.4f}"),
                _num(_f(sig[k]), "{:.4f}"),
                _num(_f(nominal[k]), "{:+.4f}"),
                _num(_f(o.get("prior_sigma_deg")), "{:.3f}"),
                verdict,
            )
        )
    return rows


def _vector(values: Any, fmt: str) -> str:
    if not values:
        return "-"
    return ", ".join(_num(_f(v), fmt) for v in values)


def _table(header: tuple[str, ...], rows: list[tuple[str, ...]], align: str) -> list[str]:
    """Plain-text columns, indented two spaces; align has one "l" or "r" per column."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def line(row: tuple[str, ...]) -> str:
        cells = [
            str(cell).ljust(w) if a == "l" else str(cell).rjust(w)
            for cell, w, a in zip(row, widths, align)
        ]
        return ("  " + "  ".join(cells)).rstrip()

    return [line(header), "  " + "  ".join("-" * w for w in widths), *map(line, rows)]


def _kv(rows: list[tuple[str, str]]) -> list[str]:
    return [f"{label + ':':<{_LABEL_WIDTH}}{value}" for label, value in rows]


def protocol_from_json(data: Mapping[str, Any]) -> str:
    """The adjustment protocol (seed Table 3 and more) as plain text, from a result file dict.

    Works on any dict with CONVENTIONS.md's keys; graphcal's extra keys are shown when present.
    """
    title = f"graphcal {data.get('graphcal_version', '')} scan data adjustment protocol".replace(
        "  ", " "
    )
    lines = [title, "=" * len(title), *_kv(_header_rows(data))]
    other = _other_settings(data)
    if other:
        lines += ["", "Other settings", *_kv(other)]

    lines += ["", "Calculation results", *_kv(_results_rows(data))]

    scanners = data.get("scanners") or {}
    if scanners:
        lines += ["", "Boresight [deg]"]
        summary = []
        for name, s in scanners.items():
            rpy = (s.get("boresight_rpy_deg") or [None] * 3)[:3]
            summary.append((str(name), *(_num(_f(v), "{:+.4f}") for v in rpy)))
        lines += _table(("Name", "Roll", "Pitch", "Yaw"), summary, "lrrr")

    for name, s in scanners.items():
        state = "estimated" if s.get("estimated", True) else "held, not estimated"
        lines += ["", f"Scanner {name} ({state})"]
        lines += _table(
            ("Angle", "Value [deg]", "1-sigma [deg]", "Nominal [deg]", "Prior [deg]",
             "Observability"),  # fmt: skip
            _scanner_rows(s),
            "lrrrrl",
        )
        obs = s.get("observability") or {}
        notes = [f"{a}: {obs[a]['note']}" for a in ANGLES if (obs.get(a) or {}).get("note")]
        lines += [f"  note  {n}" for n in notes]
        lever = f"  Lever arm [m]:  {_vector(s.get('lever_arm_m'), '{:+.4f}')}"
        if s.get("lever_arm_sigma_m"):
            lever += f"   (1-sigma {_vector(s.get('lever_arm_sigma_m'), '{:.4f}')})"
        lines.append(lever)

    history = data.get("history") or []
    if history:
        lines += ["", "Iterations"]
        rows = [
            (
                _num(h.get("iteration"), "{:d}"),
                str(h.get("stage", "")),
                _num(_f(h.get("rms_m")), "{:.4f}"),
                _num(h.get("n_correspondences"), "{:d}"),
                _num(_f(h.get("gate_m")), "{:.3f}"),
                _num(h.get("n_outliers"), "{:d}"),
                _num(_f(h.get("sigma0")), "{:.3f}"),
                " / ".join(f"{x:.2f}" for x in h["prior_scale"]) if h.get("prior_scale")
                else "-",
                _num(_f(h.get("runtime_s")), "{:.2f}"),
            )
            for h in history
        ]
        lines += _table(("#", "Stage", "RMS [m]", "Observations", "Gate [m]", "Outliers",
                         "sigma0", "Prior scale t/h/hz/v", "Time [s]"), rows, "rlrrrrrrr")
    noise = data.get("noise_model")
    if isinstance(noise, dict):
        lines += ["", NOISE_TITLE, *_kv(_noise_rows(noise))]
        scales = noise.get("prior_scale") or {}
        if scales:
            rows = [(str(k), *[_num(_f(x), "{:.2f}") for x in v]) for k, v in scales.items()]
            lines += ["  Navigation prior: estimated sigma / smrmsg sigma per run"]
            lines += _table(("Run", "Tilt", "Heading", "Horizontal", "Vertical"), rows, "lrrrr")

    timings = data.get("timings_s") or {}
    if timings:
        rows = [(str(k), _num(_f(v), "{:.2f}")) for k, v in timings.items()]
        lines += ["", "Timings [s]", *_kv(rows)]

    corrections = data.get("corrections") or []
    if corrections:
        lines += ["", "Trajectory corrections"]
        rows = [
            (
                str(c.get("name", "")),
                _num(c.get("n_nodes"), "{:d}"),
                _num(_f(c.get("max_rotation_deg")), "{:.4f}"),
                _num(_f(c.get("max_translation_m")), "{:.4f}"),
            )
            for c in corrections
        ]
        lines += _table(("Run", "Nodes", "Max rot. [deg]", "Max shift [m]"), rows, "lrrr")

    warnings = data.get("warnings") or []
    lines += ["", "Warnings", *([f"  - {w}" for w in warnings] or ["  none"])]
    return "\n".join(line.rstrip() for line in lines) + "\n"


NOISE_TITLE = "Noise model (variance components estimated from the data)"


def _noise_rows(noise: Mapping[str, Any]) -> list[tuple[str, str]]:
    rows = [
        ("Observation variance factor", _num(_f(noise.get("observation_variance_factor")),
                                             "{:.4f}")),
        ("Patch noise predicts [m]",
         _num(_f(noise.get("predicted_residual_std_m")), "{:.4f}")),
        ("Converged", str(noise.get("converged"))),
    ]
    scales = list((noise.get("prior_scale") or {}).values())
    if scales:
        a = np.array([[np.nan if x is None else x for x in v] for v in scales], float)
        rows.append(("Prior / smrmsg, horizontal",
                     f"{np.nanmin(a[:, 2]):.2f} - {np.nanmax(a[:, 2]):.2f}"))
        rows.append(("Prior / smrmsg, vertical",
                     f"{np.nanmin(a[:, 3]):.2f} - {np.nanmax(a[:, 3]):.2f}"))
    return rows


def protocol_text(result: CalibrationResult) -> str:
    """The adjustment protocol of a result as plain text (what protocol.txt holds)."""
    return protocol_from_json(result_json(result))


def render_protocol(result: CalibrationResult | Mapping[str, Any], console: Any) -> None:
    """Print the protocol to a rich Console with tables (the terminal twin of protocol.txt)."""
    from rich.markup import escape
    from rich.table import Table

    data = result_json(result) if isinstance(result, CalibrationResult) else result
    colors = {"determined": "green", "weak": "yellow", "not determined": "red"}

    def kv_table(title: str, rows: list[tuple[str, str]]) -> Table:
        table = Table(title=title, show_header=False, title_justify="left", box=None)
        table.add_column(style="bold")
        table.add_column()
        for label, value in rows:
            table.add_row(escape(label), escape(value))
        return table

    console.print(kv_table("Adjustment protocol", _header_rows(data)))
    other = _other_settings(data)
    if other:
        console.print(kv_table("Other settings", other))
    console.print(kv_table("Calculation results", _results_rows(data)))
    if isinstance(data.get("noise_model"), dict):
        console.print(kv_table(NOISE_TITLE, _noise_rows(data["noise_model"])))
    for name, s in (data.get("scanners") or {}).items():
        state = "estimated" if s.get("estimated", True) else "held"
        table = Table(title=escape(f"Scanner {name} ({state})"), title_justify="left")
        for column in ("Angle", "Value [deg]", "1-sigma [deg]", "Nominal [deg]", "Prior [deg]"):
            table.add_column(escape(column), justify="left" if column == "Angle" else "right")
        table.add_column("Observability")
        for row in _scanner_rows(s):
            color = colors.get(row[-1], "white")
            table.add_row(*row[:-1], f"[{color}]{escape(row[-1])}[/{color}]")
        console.print(table)
        lever = _vector(s.get("lever_arm_m"), "{:+.4f}")
        console.print(escape(f"  Lever arm [m]: {lever}"), highlight=False)
        obs = s.get("observability") or {}
        for angle in ANGLES:
            note = (obs.get(angle) or {}).get("note")
            if note:
                console.print(f"  [dim]{escape(f'{angle}: {note}')}[/dim]", highlight=False)
    for warning in data.get("warnings") or []:
        console.print(f"[yellow]warning:[/yellow] {escape(str(warning))}", highlight=False)


# --------------------------------------------------------------------------------------------
# Figure 9: histogram of residues and orientation chart of the observations
# --------------------------------------------------------------------------------------------


def _bin_edges_m(
    before: NDArray[np.float64], after: NDArray[np.float64], bins: int
) -> NDArray[np.float64]:
    both = np.abs(np.concatenate([before, after]))
    half = float(np.quantile(both, 0.99)) if both.size else 0.0
    return np.linspace(-(half or 0.01), half or 0.01, bins + 1)


def normal_orientation(normals: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Azimuth and inclination of normals, each flipped to point up (a normal's sign is arbitrary).

    Parameters
    ----------
    normals : (M, 3) float64, local ENU.

    Returns
    -------
    azimuth_rad (M,) clockwise from north; inclination_deg (M,) angle from the vertical (0 for a
    horizontal surface such as a road or flat roof, 90 for a facade).
    """
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    n = np.where(n[:, 2:3] < 0.0, -n, n)
    azimuth = np.mod(np.arctan2(n[:, 0], n[:, 1]), 2.0 * np.pi)
    inclination = np.degrees(np.arccos(np.clip(n[:, 2], -1.0, 1.0)))
    return azimuth, inclination


def plot_residuals(result: CalibrationResult, path: str | os.PathLike[str], bins: int = 41) -> None:
    """The seed's Figure 9 as a PNG, written atomically.

    Left: histograms of the residuals before and after, in mm, on common bins. Right: orientation
    chart of the observations, the correspondence normals (result.normals, ENU) as azimuth
    (clockwise from north) and inclination from the vertical (centre: horizontal surfaces,
    rim: facades), coloured by \\|residual after\\| when there is one per normal.
    """
    from matplotlib.figure import Figure  # the Agg canvas; no pyplot global state

    before = np.asarray(result.residuals_before_m, dtype=np.float64).reshape(-1)
    after = np.asarray(result.residuals_after_m, dtype=np.float64).reshape(-1)
    before, after = before[np.isfinite(before)], after[np.isfinite(after)]
    edges_mm = _bin_edges_m(before, after, bins) * 1000.0

    fig = Figure(figsize=(12.0, 5.0), dpi=100, layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    std_b, std_a = result.residual_std_before_m, result.residual_std_after_m
    ax.hist(before * 1000.0, bins=edges_mm, color="#E69F00", alpha=0.6,
            label=f"before (std {std_b * 1000.0:.1f} mm, n={before.size})")  # fmt: skip
    ax.hist(after * 1000.0, bins=edges_mm, color="#0072B2", alpha=0.6,
            label=f"after (std {std_a * 1000.0:.1f} mm, n={after.size})")  # fmt: skip
    ax.set_xlabel("residual [mm]")
    ax.set_ylabel("observations")
    ax.set_title("Histogram of residues")
    ax.legend(loc="upper right")

    polar = fig.add_subplot(1, 2, 2, projection="polar")
    polar.set_theta_zero_location("N")
    polar.set_theta_direction(-1)
    azimuth, inclination = normal_orientation(result.normals)
    if azimuth.size:
        keep = np.unique(np.linspace(0, azimuth.size - 1, min(azimuth.size, 20_000)).astype(int))
        per_normal = np.asarray(result.residuals_after_m, dtype=np.float64).reshape(-1)
        if per_normal.size == azimuth.size:
            artist = polar.scatter(azimuth[keep], inclination[keep], s=6, alpha=0.6,
                                   c=np.abs(per_normal[keep]) * 1000.0, cmap="viridis")  # fmt: skip
            fig.colorbar(artist, ax=polar, shrink=0.7, label="|residual after| [mm]")
        else:
            polar.scatter(azimuth[keep], inclination[keep], s=6, alpha=0.6, color="#0072B2")
    polar.set_rlim(0.0, 90.0)
    polar.set_rticks([30.0, 60.0, 90.0])
    polar.set_title(
        f"Orientation of the observations (n={azimuth.size})\n"
        "radius: inclination of the normal [deg]"
    )

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
