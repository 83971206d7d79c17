"""graphcal's Python API: what the command line does, for scripts that process many drives.

    import graphcal

    project = graphcal.load_project("drive_0412/project.toml")
    calib = graphcal.calibrate(project)                       # joint boresight + trajectory
    print(calib.result.scanners["VZ-400"].boresight_rpy_deg)   # degrees, CONVENTIONS.md
    graphcal.write_outputs(calib, "drive_0412/calibration")   # calibration.json, protocol, SBET

    strips = graphcal.adjust("drive_0413/project.toml", "drive_0412/calibration")
    graphcal.write_outputs(strips, "drive_0413/adjusted", export_points=True)

Every function raises a :class:`graphcal.errors.GraphcalError` (one line naming the file and the
fix) for bad input; nothing here prints, and nothing is written but by :func:`write_outputs` and
:func:`simulate_drive`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from graphcal.config import Project, parse_config
from graphcal.config import load_project as _load_project
from graphcal.drive import Progress, no_progress
from graphcal.errors import ConfigError

if TYPE_CHECKING:
    from graphcal.pipeline import Calibration
    from graphcal.recording import Recorder
    from graphcal.simulate.run import SimulationOutput

PathLike = str | os.PathLike[str]


def load_project(path: PathLike, overrides: dict[str, dict[str, Any]] | None = None) -> Project:
    """Read and validate a project file (TOML, ../shared/CONVENTIONS.md).

    ``overrides`` replace settings per section, e.g. ``{"solver": {"optimizer": "lm"}}``.
    """
    return _load_project(path, overrides)


def _project(project: Project | PathLike, **solver: Any) -> Project:
    """A project (loaded when given a path) with some [solver] settings replaced."""
    if not isinstance(project, Project):
        project = load_project(project)
    solver = {k: v for k, v in solver.items() if v is not None}
    if not solver:
        return project
    data = project.config.model_dump()
    data["solver"].update(solver)
    return Project(config=parse_config(data, source=str(project.path)), path=project.path)


def calibrate(project: Project | PathLike, mode: str | None = None, *,
              optimizer: str | None = None, recorder: Recorder | None = None,
              progress: Progress = no_progress) -> Calibration:
    """Estimate the boresight (and, in joint mode, the trajectory corrections) of a project.

    Parameters
    ----------
    project : a loaded project or the path of its file.
    mode : "joint", "boresight-only" or "strip"; default the project's [solver] mode.
    optimizer : "isam2" or "lm"; default the project's [solver] optimizer.
    recorder : where to record for rerun (graphcal.rerun_bridge.RerunRecorder); default none.
    progress : called with (message, fraction done).

    Returns
    -------
    Calibration: ``.result`` is the :class:`~graphcal.result.CalibrationResult` (boresight and
    sigmas per scanner, residuals, history, warnings); pass it to :func:`write_outputs`.
    """
    from graphcal.pipeline import calibrate as _calibrate

    project = _project(project, mode=mode, optimizer=optimizer)
    return _calibrate(project, project.config.solver.mode, recorder=recorder, progress=progress)


def mounting_from_result(result_file: PathLike, project: Project
                         ) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """Boresight (deg) and lever arm (m) per scanner name from a calibration.json (or its folder).

    Raises ConfigError when the file calibrates scanners the project does not have.
    """
    from graphcal.io.calibration_json import load_result_json

    data = load_result_json(result_file)
    boresight = {n: s["boresight_rpy_deg"] for n, s in data["scanners"].items()}
    lever = {n: s["lever_arm_m"] for n, s in data["scanners"].items() if "lever_arm_m" in s}
    unknown = set(boresight) - {s.name for s in project.config.scanner}
    if unknown:
        raise ConfigError(f"{result_file}: scanner(s) {sorted(unknown)} are not in "
                          f"{project.path}; use the calibration of this system")
    return boresight, lever


def adjust(project: Project | PathLike, calibration: PathLike, *, optimizer: str | None = None,
           recorder: Recorder | None = None, progress: Progress = no_progress,
           add: list[PathLike] | None = None) -> Calibration:
    """Strip adjustment with a fixed calibration: the trajectory corrections only.

    ``calibration`` is the calibration.json of an earlier :func:`calibrate` or :func:`adjust`
    (or its folder); its boresight and lever arm replace the project's for every scanner it
    names. With ``add`` (run files of the project) those runs are added to the adjustment stored
    beside it (graphcal.incremental): only they are read.
    """
    from graphcal.incremental import Added, load_state
    from graphcal.pipeline import calibrate as _calibrate

    project = _project(project, mode="strip", optimizer=optimizer)
    boresight, lever = mounting_from_result(calibration, project)
    added = Added(load_state(calibration), [Path(a) for a in add]) if add else None
    return _calibrate(project, "strip", recorder=recorder, progress=progress,
                      boresight_deg=boresight, lever_arm=lever, added=added)


def write_outputs(calib: Calibration, out_dir: PathLike, *, export_points: bool = False
                  ) -> list[Path]:
    """Write calibration.json, protocol.txt, residuals.png, cross_section.png (when the drive has
    a facade), config_effective.json, the corrected SBET and its accuracy (smrmsg_adjusted.out) into out_dir (created when missing), and with ``export_points`` the corrected
    LAS/LAZ of every run. A spinning lidar's drive also writes map.laz, its georeferenced map (the
    chunks' points; every scan point with ``export_points``). Each file is written whole or not at all; returns the paths written.
    """
    from graphcal.export import (
        write_corrected_accuracy,
        write_corrected_points,
        write_corrected_sbet,
        write_cross_section,
        write_map,
        write_result,
    )
    from graphcal.io.atomic import write_text_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = calib.drive.project.config
    paths = write_result(calib.result, out)
    effective = out / "config_effective.json"
    write_text_atomic(effective, json.dumps(json.loads(config.model_dump_json()), indent=2))
    written = [paths["result"], paths["protocol"], paths["residuals"], effective,
               write_corrected_sbet(calib, out)]
    accuracy = write_corrected_accuracy(calib, out)
    if accuracy is not None:
        written.append(accuracy)
    if calib.drive.spinning is None:  # what `adjust --add` needs to add runs to this one
        from graphcal.incremental import save_state

        written.append(save_state(calib.problem, calib.solution, calib.drive, out))
    section = write_cross_section(calib, out)
    if section is not None:
        written.append(section)
    if calib.drive.spinning is not None:  # the map of every chunk (every scan point: export_points)
        written.append(write_map(calib, out, all_points=export_points))
    elif export_points:
        written += write_corrected_points(calib, out, config.output.las_format)
    return written


def simulate_drive(config: PathLike, out_dir: PathLike) -> SimulationOutput:
    """Simulate a drive with known truth from a simulator config (configs/*.toml) into out_dir:
    SBET, smrmsg, one LAS/LAZ per run, project.toml, truth.json and truth.npz."""
    from graphcal.simulate.config import load_simulation_config
    from graphcal.simulate.run import simulate as _simulate

    return _simulate(load_simulation_config(config), out_dir)
