"""The calibration pipeline, a table of contents: read, set up, adjust, summarise, record.

    drive = load_drive(project)                     # graphcal.drive: runs in the scanner frame
    problem = build_problem(drive, mode)            # graphcal.problem: geometry, node priors
    solution = Adjustment(problem).solve()          # graphcal.adjustment: patches, matches, graph
                                                    #   (the association on Dask tiles: graphcal.tiles)
    spread = jackknife_boresight(drive, problem, solution)  # graphcal.jackknife (optional)
    result = to_result(drive, problem, solution)    # graphcal.summary: sigmas, verdicts, history
    record_before / record_after(recorder, ...)     # graphcal.recording: what a developer sees

A spinning lidar (``scans``) takes graphcal.spinning.calibrate instead of build_problem and the
staged solve alone: the drive's chunks on one trajectory, the hand-eye as start and peer, the
clock offset between solves.

Writing the outputs is graphcal.export (calibration.json, protocol.txt, residuals.png, corrected
SBET and LAS); the text protocol is graphcal.protocol. Stage functions take data and config and
return dataclasses; they never print or exit.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from graphcal.adjustment import Adjustment, Problem, Solution
from graphcal.config import Project
from graphcal.drive import Drive, Progress, load_drive, no_progress
from graphcal.incremental import Added, build_added_problem
from graphcal.jackknife import Jackknife, jackknife_boresight, linear_jackknife, with_blocks
from graphcal.model import Estimate
from graphcal.problem import build_problem
from graphcal.recording import Recorder, record_after, record_before
from graphcal.result import CalibrationResult
from graphcal.summary import to_result
from graphcal.tiles import TileEngine

Array = NDArray[np.float64]


@dataclass
class Calibration:
    """What :func:`calibrate` returns: the result and what is needed to export corrected data."""

    result: CalibrationResult
    drive: Drive
    problem: Problem
    solution: Solution


def calibrate(project: Project, mode: str | None = None, *, recorder: Recorder | None = None,
              progress: Progress = no_progress, boresight_deg: dict[str, Array] | None = None,
              lever_arm: dict[str, Array] | None = None,
              added: Added | None = None) -> Calibration:
    """Calibrate (or strip-adjust) a project; nothing is written here.

    With ``added`` a strip adjustment of the added runs with a stored one (graphcal.incremental):
    only the added files are read.
    """
    start = time.perf_counter()
    recorder = recorder or Recorder()
    mode = mode or project.config.solver.mode
    if added is not None:
        drive = load_drive(project, progress, only=added.paths(project))
        problem = build_added_problem(drive, added.state, boresight_deg, lever_arm)
        calib = _solve(project, drive, problem, "strip", recorder, progress, start)
        calib.result.warnings.insert(0, added.note())
        return _untiled(calib, "runs added to a stored adjustment")
    cfg = project.config
    reference = [sc.reference for sc in cfg.scanner]
    two_stages = any(reference) and not all(reference) and mode != "strip"
    if any(sc.scans is not None for sc in cfg.scanner) or two_stages:
        drive = load_drive(project, progress)
        if drive.spinning is not None:  # a spinning lidar: chunks of scans on one trajectory
            from graphcal.spinning.calibrate import calibrate_spinning

            return _untiled(calibrate_spinning(project, drive, mode, recorder, progress, start),
                            "a spinning lidar's chunks")
        return _untiled(_calibrate_against_reference(project, drive, mode, recorder, progress,
                                                     boresight_deg, lever_arm, start),
                        "the two stages against a reference scanner")
    with _tile_engine(project) as tiles:  # the files are read on its workers too
        drive = load_drive(project, progress, workers=tiles)
        problem = build_problem(drive, mode, boresight_deg, lever_arm)
        return _solve(project, drive, problem, mode, recorder, progress, start,
                      rebuild=lambda finer: build_problem(finer, mode, boresight_deg, lever_arm),
                      tiles=tiles)


def _solve(project: Project, drive: Drive, problem: Problem, mode: str, recorder: Recorder,
           progress: Progress, start: float,
           rebuild: Callable[[Drive], Problem] | None = None,
           tiles: TileEngine | None = None) -> Calibration:
    """Adjust a problem, with the recording before and after and the leave-one-run-out sigmas;
    the association on ``tiles`` when given.

    With ``rebuild`` (the problem of a drive whose project has other node spacing) a solve
    whose residual is far above the patch noise's prediction is made again with finer nodes
    (``[solver] refine_nodes_ratio``).
    """
    output = project.config.output
    initial = Adjustment(problem).initial_estimate()
    before = record_before(recorder, problem, initial, drive, output.max_points_per_run)
    done = 0  # iterations of the solves before this one (the recording's timeline goes on)

    def on_iteration(rec, corr, patches) -> None:
        recorder.iteration(done + rec.iteration, rec.rms_m,
                           {sc.name: np.degrees(rec.boresight_rpy[s])
                            for s, sc in enumerate(problem.scanners)},
                           rec.n_correspondences, rec.sigma0)

    def adjust(problem: Problem) -> tuple[Adjustment, Solution, str | None]:
        engine = tiles if problem.frozen is None else None
        adjustment = Adjustment(problem, progress=progress, on_iteration=on_iteration,
                                tiles=engine)
        return adjustment, adjustment.solve(), engine.summary() if engine is not None else None

    adjustment, solution, tiling = adjust(problem)
    finer = _finer_nodes(drive, problem, solution) if rebuild is not None else None
    if finer is not None:
        drive, note = finer
        coarse, problem, done = problem, rebuild(drive), solution.iterations
        problem.start = Estimate(solution.estimate.boresight_rpy.copy(),
                                 solution.estimate.lever_arm.copy(),
                                 _nodes_at(solution.estimate.nodes, coarse.node_times,
                                           problem.node_times))
        progress(f"solving again with nodes {problem.config.solver.node_interval_s:g} s apart",
                 0.0)
        adjustment, solution, tiling = adjust(problem)
        solution.warnings.insert(0, note + f" ({1000 * solution.residual_std_m:.1f} mm then)")
    spread = _jackknife(adjustment, drive, problem, solution, mode, progress)
    solution.sums = None  # the drop-outs are done: the exports need no correspondence sums
    result = to_result(drive, problem, solution, time.perf_counter() - start, spread)
    if tiling:
        result.settings["tiles"] = tiling
    if drive.store.on_disk:
        result.settings["shots"] = drive.store.where
    record_after(recorder, problem, solution, before, output.cross_section_width_m,
                 output.max_points_per_run, drive)
    return Calibration(result, drive, problem, solution)


def _nodes_at(nodes: list[Array], times: list[Array], at: list[Array]) -> list[Array]:
    """Node corrections (per group, (K, 6)) at ``times``, linearly interpolated to ``at``."""
    t, v = np.concatenate(times), np.concatenate(nodes)
    return [np.stack([np.interp(ts, t, v[:, k]) for k in range(6)], -1) for ts in at]


def _finer_nodes(drive: Drive, problem: Problem, sol: Solution) -> tuple[Drive, str] | None:
    """The drive with finer trajectory nodes, and why, when the solve's residual says its nodes
    cannot follow the navigation's errors ([solver] refine_nodes_ratio); else None.

    Linear nodes a second apart follow a smooth navigation error to well below the patch
    noise; an error that is rough at short times (a first-order Gauss-Markov process, a random
    walk) leaves millimetres between them, correlated along the run, which the adjustment
    then explains with the directions the patches barely see: the yaw, the along-track.
    """
    solver = problem.config.solver
    fine = solver.refine_node_interval_s
    if (not problem.estimate_trajectory or solver.refine_nodes_ratio <= 0
            or solver.node_interval_s <= fine or sol.predicted_std_m <= 0):
        return None
    rms = sol.residual_std_m
    if rms <= solver.refine_nodes_ratio * sol.predicted_std_m:
        return None
    config = drive.project.config.model_copy(deep=True)
    config.solver.node_interval_s = fine
    finer = replace(drive, project=drive.project.model_copy(update={"config": config}))
    note = (f"trajectory nodes {fine:g} s apart instead of {solver.node_interval_s:g}: at "
            f"{solver.node_interval_s:g} s the residual std was {1000 * rms:.1f} mm, "
            f"{rms / sol.predicted_std_m:.1f}x what the patch noise predicts "
            f"({1000 * sol.predicted_std_m:.1f} mm; [solver] refine_nodes_ratio "
            f"{solver.refine_nodes_ratio:g}), so the nodes could not follow the navigation's "
            "errors")
    return finer, note


def _untiled(calib: Calibration, what: str) -> Calibration:
    """Say so when [tiles] is on for a calibration that does not use tiles yet."""
    if calib.drive.project.config.tiles.enabled:
        calib.result.warnings.append(f"[tiles] is on, but {what} are associated in one process "
                                     "in this graphcal version")
    return calib


@contextmanager
def _tile_engine(project: Project) -> Iterator[TileEngine | None]:
    """The Dask engine of the reading and the association ([tiles] enabled), closed
    afterwards; else None."""
    if not project.config.tiles.enabled:
        yield None
        return
    engine = TileEngine.start(project.config.tiles)
    try:
        yield engine
    finally:
        engine.close()


def _jackknife(adjustment: Adjustment, drive: Drive, problem: Problem, solution: Solution,
               mode: str, progress: Progress) -> Jackknife | None:
    """The leave-one-run-out and block sigmas ([solver] jackknife, jackknife_blocks) of a
    joint solve."""
    kind = problem.config.solver.jackknife
    if mode != "joint" or kind == "off":
        return None
    spread = (jackknife_boresight(drive, problem, solution, progress) if kind == "full"
              else linear_jackknife(adjustment, solution))
    return None if spread is None else with_blocks(spread, adjustment, solution)


def _calibrate_against_reference(project: Project, drive: Drive, mode: str, recorder: Recorder,
                                 progress: Progress, boresight_deg, lever_arm,
                                 start: float) -> Calibration:
    """The seed's extension to more scanners, in two stages.

    1. The reference scanner(s) alone, in ``mode``: their boresight and the trajectory
       corrections (the adjusted reference cloud).
    2. Every other scanner's boresight against that cloud: the reference boresight held at
       stage 1, the trajectory estimated again from stage 1's with every pair (the reference's
       own pairs keep it where stage 1 put it).
    """
    cfg = project.config
    ref_runs = [i for i, r in enumerate(drive.runs) if cfg.scanner[r.scanner].reference]
    stage1 = build_problem(drive, mode, boresight_deg, lever_arm, only=ref_runs)
    for s in stage1.scanners:  # in stage 1 the reference scanners are the ones calibrated
        s.estimate_boresight = True
        s.estimate_lever_arm = cfg.solver.estimate_lever_arm
    sol1 = Adjustment(stage1, progress=progress).solve()
    result1 = to_result(drive, stage1, sol1, time.perf_counter() - start)

    # Stage 2 frees the trajectory again (from stage 1's), with every pair, the reference's own
    # too, so that the trajectory stays pinned by the reference while the other scanners'
    # sigmas carry its uncertainty (held as known, they would be formal only).
    stage2 = build_problem(drive, mode, boresight_deg, lever_arm)
    stage2.run_pairs = None
    est = Adjustment(stage2).initial_estimate()
    for s, sc in enumerate(cfg.scanner):
        if sc.reference:
            stage2.scanners[s].boresight_rpy = sol1.estimate.boresight_rpy[s].copy()
            stage2.scanners[s].lever_arm = sol1.estimate.lever_arm[s].copy()
            est.boresight_rpy[s] = sol1.estimate.boresight_rpy[s]
            est.lever_arm[s] = sol1.estimate.lever_arm[s]
    est.nodes = _nodes_at(sol1.estimate.nodes, stage1.node_times, stage2.node_times)
    stage2.initial = est
    sol2 = Adjustment(stage2, progress=progress).solve()
    result = to_result(drive, stage2, sol2, time.perf_counter() - start)
    for s, sc in enumerate(cfg.scanner):
        if sc.reference:
            result.scanners[sc.name] = result1.scanners[sc.name]
    result.warnings.insert(0, "two stages: reference scanner(s) "
                           f"{[sc.name for sc in cfg.scanner if sc.reference]} calibrated with "
                           f"the trajectory ({result1.observations} observations), then the "
                           "others with the trajectory again and the reference's boresight "
                           "held; their sigmas carry the trajectory's uncertainty, not the "
                           "reference boresight's")
    result.corrections = result1.corrections
    return Calibration(result, drive, stage2, sol2)

