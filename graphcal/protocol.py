"""The adjustment protocol (the seed's Table 3) as plain text: what protocol.txt holds.

The protocol is rendered from the result file's dict, never from the live result, so
``graphcal report DIR`` prints exactly what ``graphcal calibrate`` printed, from calibration.json
alone: ``protocol_text(result) == protocol_from_json(result_json(result))``. The rows are shared
with the terminal's rich tables (graphcal.terminal).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from graphcal.io.calibration_json import json_float, result_json
from graphcal.result import ANGLES, CalibrationResult

PROTOCOL_FILE = "protocol.txt"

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
    "min_change_m", "cell_size_m", "max_correspondences", "search_active", "quadtree_active",
    "chunks"}
_LABEL_WIDTH = 34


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


def header_rows(data: Mapping[str, Any]) -> list[tuple[str, str]]:
    settings = data.get("settings") or {}
    rows = [
        ("Calculation mode", calculation_mode(data.get("mode"), data.get("optimizer"))),
        ("Calculation time", format_duration(json_float(data.get("runtime_s")))),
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
    """The patches of all runs, e.g. "629 (of 6 runs)" (one correction entry per run), or of a
    spinning lidar's chunks on its one trajectory, e.g. "4120 (of 84 chunks)"."""
    text = _num(data.get("n_patches"), "{:d}")
    runs = len(data.get("corrections") or [])
    chunks = (data.get("settings") or {}).get("chunks")
    if isinstance(chunks, int) and chunks > 0:
        text += f" (of {chunks} chunks)"
    elif runs:
        text += f" (of {runs} run{'s' if runs != 1 else ''})"
    return text


def other_settings_rows(data: Mapping[str, Any]) -> list[tuple[str, str]]:
    settings = data.get("settings") or {}
    return [(str(k), _num(v, "{}")) for k, v in sorted(settings.items())
            if k not in _SHOWN_SETTINGS]


def results_rows(data: Mapping[str, Any]) -> list[tuple[str, str]]:
    std = data.get("residual_std_m") or {}
    before, after = json_float(std.get("before")), json_float(std.get("after"))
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
        ("Std. deviation of unit weight", _num(json_float(data.get("sigma0")), "{:.3f}")),
        ("Observation sigma [m]", _num(json_float(data.get("observation_sigma_m")), "{:.4f}")),
    ]
    return rows


def scanner_rows(s: Mapping[str, Any]) -> list[tuple[str, str, str, str, str, str]]:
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
                _num(json_float(rpy[k]), "{:+.4f}"),
                _num(json_float(sig[k]), "{:.4f}"),
                _num(json_float(nominal[k]), "{:+.4f}"),
                _num(json_float(o.get("prior_sigma_deg")), "{:.3f}"),
                verdict,
            )
        )
    return rows


def sigma_origin(s: Mapping[str, Any]) -> str | None:
    """Where the 1-sigma column comes from, when a jackknife ran ([solver] jackknife,
    jackknife_blocks) or the trajectory was held (the navigation's errors added)."""
    runs, blocks = s.get("boresight_sigma_jackknife_deg"), s.get(
        "boresight_sigma_block_jackknife_deg")
    if not runs and not blocks:
        if s.get("boresight_sigma_formal_deg"):  # the trajectory held (boresight-only)
            return ("1-sigma: the data's formal ("
                    f"{format_vector(s.get('boresight_sigma_formal_deg'), '{:.4f}')}) with what "
                    "the held navigation's stated errors (smrmsg, the prior chain) move the "
                    "boresight by, deg")
        return None
    parts = [f"the formal ({format_vector(s.get('boresight_sigma_formal_deg'), '{:.4f}')})"]
    if runs:
        groups = s.get("jackknife_groups")
        left_out = (f"leave-one-group-out ({groups} groups of runs)" if groups
                    else "leave-one-run-out")
        parts.append(f"the {left_out} ({format_vector(runs, '{:.4f}')})")
    if blocks:
        parts.append(f"the {s.get('jackknife_blocks')} bands of the drive left out in turn "
                     f"({format_vector(blocks, '{:.4f}')})")
    which = "larger" if len(parts) == 2 else "largest"
    listed = " and ".join(parts) if len(parts) == 2 else ", ".join(parts[:-1]) + " and " + \
        parts[-1]
    line = f"1-sigma: the {which} of {listed} per angle, deg"
    if s.get("lever_arm_sigma_block_jackknife_m"):
        line += (f"; lever arm: the larger of the formal ("
                 f"{format_vector(s.get('lever_arm_sigma_formal_m'), '{:.4f}')}) and the bands' ("
                 f"{format_vector(s.get('lever_arm_sigma_block_jackknife_m'), '{:.4f}')}), m")
    formal_dt = json_float(s.get("time_offset_sigma_formal_s"))
    block_dt = json_float(s.get("time_offset_sigma_block_jackknife_s"))
    if formal_dt is not None and block_dt is not None:
        line += (f"; clock offset: the larger of the formal ({1e3 * formal_dt:.3f}) and the "
                 f"bands' ({1e3 * block_dt:.3f}), ms")
    return line


def format_vector(values: Any, fmt: str) -> str:
    if not values:
        return "-"
    return ", ".join(_num(json_float(v), fmt) for v in values)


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
    lines = [title, "=" * len(title), *_kv(header_rows(data))]
    other = other_settings_rows(data)
    if other:
        lines += ["", "Other settings", *_kv(other)]

    lines += ["", "Calculation results", *_kv(results_rows(data))]

    scanners = data.get("scanners") or {}
    if scanners:
        lines += ["", "Boresight [deg]"]
        summary = []
        for name, s in scanners.items():
            rpy = (s.get("boresight_rpy_deg") or [None] * 3)[:3]
            summary.append((str(name), *(_num(json_float(v), "{:+.4f}") for v in rpy)))
        lines += _table(("Name", "Roll", "Pitch", "Yaw"), summary, "lrrr")

    for name, s in scanners.items():
        state = "estimated" if s.get("estimated", True) else "held, not estimated"
        lines += ["", f"Scanner {name} ({state})"]
        lines += _table(
            ("Angle", "Value [deg]", "1-sigma [deg]", "Nominal [deg]", "Prior [deg]",
             "Observability"),  # fmt: skip
            scanner_rows(s),
            "lrrrrl",
        )
        obs = s.get("observability") or {}
        notes = [f"{a}: {obs[a]['note']}" for a in ANGLES if (obs.get(a) or {}).get("note")]
        lines += [f"  note  {n}" for n in notes]
        origin = sigma_origin(s)
        if origin:
            lines.append(f"  {origin}")
        lever = f"  Lever arm [m]:  {format_vector(s.get('lever_arm_m'), '{:+.4f}')}"
        if s.get("lever_arm_sigma_m"):
            lever += f"   (1-sigma {format_vector(s.get('lever_arm_sigma_m'), '{:.4f}')})"
        lines.append(lever)
        lines += spinning_lines(s)

    history = data.get("history") or []
    if history:
        lines += ["", "Iterations"]
        rows = [
            (
                _num(h.get("iteration"), "{:d}"),
                str(h.get("stage", "")),
                _num(json_float(h.get("rms_m")), "{:.4f}"),
                _num(h.get("n_correspondences"), "{:d}"),
                _num(json_float(h.get("gate_m")), "{:.3f}"),
                _num(h.get("n_outliers"), "{:d}"),
                _num(json_float(h.get("sigma0")), "{:.3f}"),
                " / ".join(f"{x:.2f}" for x in h["prior_scale"]) if h.get("prior_scale")
                else "-",
                _num(json_float(h.get("runtime_s")), "{:.2f}"),
            )
            for h in history
        ]
    noise = data.get("noise_model")
    names = _prior_components(noise)
    if history:
        lines += _table(("#", "Stage", "RMS [m]", "Observations", "Gate [m]", "Outliers",
                         "sigma0", "Prior scale " + "/".join(n[0] for n in names), "Time [s]"),
                        rows, "rlrrrrrrr")
    if isinstance(noise, dict):
        lines += ["", NOISE_TITLE, *_kv(noise_rows(noise))]
        scales = noise.get("prior_scale") or {}
        if scales:
            rows = [(str(k), *[_num(json_float(x), "{:.2f}") for x in v]) for k, v in scales.items()]
            lines += ["  Navigation prior: estimated sigma / smrmsg sigma per run"]
            lines += _table(("Run", *[n.capitalize() for n in names]), rows,
                            "l" + "r" * len(names))

    timings = data.get("timings_s") or {}
    if timings:
        rows = [(str(k), _num(json_float(v), "{:.2f}")) for k, v in timings.items()]
        lines += ["", "Timings [s]", *_kv(rows)]

    corrections = data.get("corrections") or []
    if corrections:
        lines += ["", "Trajectory corrections"]

        def sigma_cm(c: dict, kind: str) -> str:
            v = (c.get("position_sigma_m") or {}).get(kind)
            if not v:
                return "-"
            return " / ".join(_num(None if x is None else 100 * x, "{:.1f}") for x in v)

        rows = [
            (
                str(c.get("name", "")),
                _num(c.get("n_nodes"), "{:d}"),
                _num(json_float(c.get("max_rotation_deg")), "{:.4f}"),
                _num(json_float(c.get("max_translation_m")), "{:.4f}"),
                sigma_cm(c, "navigation"),
                sigma_cm(c, "adjusted"),
            )
            for c in corrections
        ]
        lines += _table(("Run", "Nodes", "Max rot. [deg]", "Max shift [m]",
                         "smrmsg N/E/D [cm]", "Adjusted N/E/D [cm]"), rows, "lrrrrr")
        if any("adjusted" in (c.get("position_sigma_m") or {}) for c in corrections):
            lines.append("  position sigma (RMS over the run's nodes): the navigation's smrmsg, "
                         "and the corrected trajectory's a-posteriori one (smrmsg_adjusted.out)")

    warnings = data.get("warnings") or []
    lines += ["", "Warnings", *([f"  - {w}" for w in warnings] or ["  none"])]
    return "\n".join(line.rstrip() for line in lines) + "\n"


def _rpy_of(R: Any) -> list[float] | None:
    """Roll, pitch, yaw (deg) of a 3x3 rotation given as nested lists (None when absent)."""
    if not R:
        return None
    from graphcal.rotations import matrix_to_rpy

    M = np.array([[np.nan if v is None else v for v in row] for row in R], float)
    return np.degrees(matrix_to_rpy(M)).tolist() if np.all(np.isfinite(M)) else None


def spinning_lines(s: Mapping[str, Any]) -> list[str]:
    """A spinning lidar's full rotation, clock offset, the hand-eye peer beside graphcal's answer
    and the observability notes; nothing for a line scanner."""
    if not s.get("rotation"):
        return []
    source = s.get("nominal_rotation_source")
    lines = [f"  Nominal rotation C (lidar -> body): {source}"
             + (" (rotation omitted in the project: the boresight above is against the "
                "hand-eye's rotation)" if source == "hand-eye" else "")]
    lines += ["  Rotation R_bs = R_bore C:"]
    lines += ["    " + "  ".join(_num(json_float(v), "{:+.6f}") for v in row)
              for row in s["rotation"]]
    he = s.get("hand_eye") or {}
    ours_rpy = _rpy_of(s["rotation"])
    peer_rpy = _rpy_of(he.get("rotation"))
    rows = [("R_bs roll/pitch/yaw [deg]", format_vector(ours_rpy, "{:+.4f}"),
             format_vector(peer_rpy, "{:+.4f}")),
            ("Rotation 1-sigma [deg]", format_vector(s.get("boresight_sigma_deg"), "{:.4f}"),
             format_vector(he.get("rotation_sigma_deg"), "{:.4f}")),
            ("Lever arm [m]", format_vector(s.get("lever_arm_m"), "{:+.4f}"),
             format_vector(he.get("lever_arm_m"), "{:+.4f}")),
            ("Lever arm 1-sigma [m]", format_vector(s.get("lever_arm_sigma_m"), "{:.4f}"),
             format_vector(he.get("lever_arm_sigma_m"), "{:.4f}"))]
    ours_dt, peer_dt = json_float(s.get("time_offset_s")), json_float(he.get("time_offset_s"))
    if ours_dt is not None or peer_dt is not None:
        rows.append(("Clock offset [ms]", _num(None if ours_dt is None else 1e3 * ours_dt,
                                                "{:+.3f}"),
                     _num(None if peer_dt is None else 1e3 * peer_dt, "{:+.3f}")))
        sig, peer_sig = json_float(s.get("time_offset_sigma_s")), json_float(
            he.get("time_offset_sigma_s"))
        rows.append(("Clock offset 1-sigma [ms]",
                     _num(None if sig is None else 1e3 * sig, "{:.3f}"),
                     _num(None if peer_sig is None else 1e3 * peer_sig, "{:.3f}")))
    lines += ["  graphcal (factor graph) beside the peer (kiss-icp odometry + hand-eye alone)"]
    lines += _table(("Quantity", "graphcal", "hand-eye"), rows, "lrr")
    lines += [f"  {'odometry' if n.startswith('odometry factors') else 'observability':13s}  {n}"
              for n in s.get("spinning_notes") or []]
    return lines


NOISE_TITLE = "Noise model (variance components estimated from the data)"


def _prior_components(noise: Any) -> list[str]:
    """The prior components a result names (results before the along/cross split had four)."""
    names = noise.get("prior_components") if isinstance(noise, dict) else None
    return [str(n) for n in names] if names else ["tilt", "heading", "horizontal", "vertical"]


def noise_rows(noise: Mapping[str, Any]) -> list[tuple[str, str]]:
    rows = [
        ("Observation variance factor", _num(json_float(noise.get("observation_variance_factor")),
                                             "{:.4f}")),
        ("Patch noise predicts [m]",
         _num(json_float(noise.get("predicted_residual_std_m")), "{:.4f}")),
        ("Converged", str(noise.get("converged"))),
    ]
    names = _prior_components(noise)
    tau = noise.get("correlation_time_s")
    if tau:
        rows.append(("Correlation time " + "/".join(n[0] for n in names) + " [s]",
                     " / ".join(_num(json_float(t), "{:.0f}") for t in tau)))
    scales = list((noise.get("prior_scale") or {}).values())
    if scales:
        a = np.array([[np.nan if x is None else x for x in v] for v in scales], float)
        for c, name in enumerate(names):
            if name not in ("tilt", "heading") and c < a.shape[1]:
                rows.append((f"Prior / smrmsg, {name}",
                             f"{np.nanmin(a[:, c]):.2f} - {np.nanmax(a[:, c]):.2f}"))
    return rows


def protocol_text(result: CalibrationResult) -> str:
    """The adjustment protocol of a result as plain text (what protocol.txt holds)."""
    return protocol_from_json(result_json(result))

