"""Runs added to a finished adjustment without reading, georeferencing or re-associating the old
ones: ``graphcal adjust PROJECT -c OLD/calibration.json --add run_7.las --out NEW``.

Every calibrate and adjust writes ``adjustment_state.npz`` beside its calibration.json: each run's
file, node times and final corrections, its patches of the last association and, for each patch,
the geometry of the points its factors sum (shot time, scanner point, navigation pose), and the
pairs between the runs. Adding runs reads the new files only; the old runs come back as those
patch points (a few percent of their shots), so that

- the old runs' patches are the stored ones, carried along with the estimate (a patch moves by the
  mean move of its points), never extracted again, and the pairs between two old runs are the
  stored ones;
- the new runs' patches are extracted and matched against the old runs' and each other's at
  every outer iteration, as in a full solve;
- the graph is the same graph: the old runs' nodes start from their stored corrections and stay
  free, so the new runs' pairs may still move them; the navigation priors come from the
  trajectory file as before.

The new output folder holds the state of all runs, so drives can be added again and again.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from graphcal.errors import ConfigError, InputError
from graphcal.io.atomic import atomic_path
from graphcal.matching import Correspondences, match_patches
from graphcal.model import Estimate, RunGeometry, georeference_run
from graphcal.patches import PATCH_ARRAYS, Patches, extract_patches

Array = NDArray[np.float64]

STATE_FILE = "adjustment_state.npz"
_FORMAT = 1
_PAIR_FIELDS = tuple(f.name for f in fields(Correspondences))


@dataclass
class StoredRun:
    """One run of a stored adjustment: its patch points as a run of its own, and its patches."""

    path: str  # the run's file, absolute
    geometry: RunGeometry  # the points of its patches only (``patches.sample`` indexes them)
    patches: Patches
    nodes: Array  # (K, 6) final corrections of its node group
    associated_nodes: Array  # (K, 6) the corrections its patches were made under


@dataclass
class StoredAdjustment:
    """What ``adjustment_state.npz`` holds: the runs, their estimate and the pairs between them."""

    source: Path
    runs: list[StoredRun]
    boresight_rpy: Array  # (S, 3) rad
    lever_arm: Array  # (S, 3) m
    associated_boresight_rpy: Array  # (S, 3) rad, which the patches were made under
    associated_lever_arm: Array  # (S, 3) m
    pairs: Correspondences  # between stored runs (indices into ``runs``)

    def paths(self) -> list[str]:
        return [r.path for r in self.runs]


def save_state(problem, sol, drive, out_dir: str | os.PathLike[str]) -> Path:
    """Write the state of a solved line-scanner adjustment into out_dir (whole or not at all)."""
    out = Path(out_dir) / STATE_FILE
    arrays: dict[str, np.ndarray] = {"format": np.array(_FORMAT)}
    for i, (geom, pt) in enumerate(zip(problem.runs, sol.patches)):
        used = np.unique(pt.sample)
        local = np.searchsorted(used, pt.sample)
        prefix = f"run{i}_"
        arrays[prefix + "path"] = np.array(_run_path(problem, drive, i))
        arrays[prefix + "meta"] = np.array([geom.group, geom.scanner])
        arrays[prefix + "name"] = np.array(geom.name)
        arrays[prefix + "node_times"] = geom.node_times
        arrays[prefix + "nodes"] = sol.estimate.nodes[geom.group]
        arrays[prefix + "t"] = geom.t[used]
        arrays[prefix + "u"] = geom.u_at(used)
        arrays[prefix + "p_nav"] = geom.p_nav_at(used)
        arrays[prefix + "R_nav"] = geom.R_nav[used]
        for name in PATCH_ARRAYS:
            arrays[prefix + "patch_" + name] = local if name == "sample" else getattr(pt, name)
    corr = sol.correspondences
    for name in _PAIR_FIELDS:
        value = getattr(corr, name)
        arrays["pair_" + name] = value if value is not None else np.zeros(len(corr), np.uint64)
    arrays["runs"] = np.array(len(problem.runs))
    at = sol.associated_at or sol.estimate
    arrays["boresight_rpy"] = sol.estimate.boresight_rpy
    arrays["lever_arm"] = sol.estimate.lever_arm
    arrays["associated_boresight_rpy"] = at.boresight_rpy
    arrays["associated_lever_arm"] = at.lever_arm
    for i, geom in enumerate(problem.runs):
        arrays[f"run{i}_associated_nodes"] = at.nodes[geom.group]
    with atomic_path(out) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return out


def _run_path(problem, drive, i: int) -> str:
    """The file of problem run i: a stored run's own, or the drive's run of that name."""
    stored = getattr(problem, "stored_paths", None)
    if stored and i in stored:
        return stored[i]
    name = problem.runs[i].name
    run = next(r for r in drive.runs if r.name == name)
    return str(Path(run.path).resolve())  # a file split by point_source_id: each of its runs


def load_state(calibration: str | os.PathLike[str]) -> StoredAdjustment:
    """The stored adjustment beside a calibration.json (or in its folder)."""
    where = Path(calibration)
    path = (where if where.is_dir() else where.parent) / STATE_FILE
    if not path.is_file():
        raise InputError(f"{path}: no stored adjustment to add runs to; run `graphcal calibrate` "
                         "or `graphcal adjust` with this graphcal version first")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable adjustment state ({exc}); run the adjustment "
                         "again to rewrite it") from None
    if int(data.get("format", -1)) != _FORMAT:
        raise InputError(f"{path}: adjustment state of another graphcal version; run the "
                         "adjustment again to rewrite it")
    runs = []
    for i in range(int(data["runs"])):
        p = f"run{i}_"
        group, scanner = (int(v) for v in data[p + "meta"])
        geom = RunGeometry(str(data[p + "name"]), group, scanner, data[p + "t"], data[p + "u"],
                           data[p + "p_nav"], data[p + "R_nav"], data[p + "node_times"])
        patches = Patches(i, *(data[p + "patch_" + name] for name in PATCH_ARRAYS))
        runs.append(StoredRun(str(data[p + "path"]), geom, patches, data[p + "nodes"],
                              data[p + "associated_nodes"]))
    pairs = Correspondences(*(data["pair_" + name] for name in _PAIR_FIELDS))
    return StoredAdjustment(path, runs, data["boresight_rpy"], data["lever_arm"],
                            data["associated_boresight_rpy"], data["associated_lever_arm"],
                            pairs)


@dataclass
class FrozenRuns:
    """The stored runs inside a problem: their patches and pairs, carried with the estimate.

    ``runs`` are the problem's indices of the stored runs (``patches[k]`` and ``start`` belong
    to ``runs[k]``); ``pairs`` are the stored pairs in those indices.
    """

    runs: NDArray[np.int64]
    patches: list[Patches]
    pairs: Correspondences
    start: Estimate  # the estimate the stored patches were extracted under
    _start_points: list[Array] = field(default_factory=list)

    def associate(self, problem, est: Estimate, cfg, allowed: NDArray[np.bool_] | None
                  ) -> tuple[list[Patches], Correspondences]:
        """Patches of every run (stored ones moved, new ones extracted) and all their pairs."""
        if not self._start_points:
            self._start_points = [georeference_run(problem.runs[r], self.start)
                                  for r in self.runs]
        patches: list[Patches | None] = [None] * len(problem.runs)
        moves: dict[int, Array] = {}
        for k, r in enumerate(self.runs):
            move = georeference_run(problem.runs[r], est) - self._start_points[k]
            pt = self.patches[k]
            mean = np.einsum("msk,ms->mk", move[pt.sample], pt.sample_mask) \
                / pt.sample_mask.sum(axis=1, keepdims=True)
            moves[int(r)] = mean
            patches[r] = replace(pt, run=int(r), centroid=pt.centroid + mean)
        for i, geom in enumerate(problem.runs):
            if patches[i] is None:
                patches[i] = extract_patches(georeference_run(geom, est), geom.t, cfg.patches, i)
        stored = np.zeros(len(problem.runs), bool)
        stored[self.runs] = True
        fresh = ~(stored[:, None] & stored[None, :])  # pairs of two stored runs are stored
        corr = match_patches(patches, cfg.matching, thin=False,
                             allowed=fresh if allowed is None else allowed & fresh)
        old = self.pairs
        shift = np.zeros((len(old), 3))
        for side, sign in (("a", -1.0), ("b", 1.0)):
            run, patch = getattr(old, f"run_{side}"), getattr(old, f"patch_{side}")
            for r in np.unique(run):
                sel = run == r
                shift[sel] += sign * moves[int(r)][patch[sel]]
        moved = Correspondences(old.run_a, old.patch_a, old.run_b, old.patch_b, old.normal,
                                old.residual + np.einsum("mk,mk->m", shift, old.normal),
                                old.priority)
        if allowed is not None:
            moved = moved.subset(allowed[moved.run_a, moved.run_b])
        return patches, _concat(corr, moved)


def _concat(a: Correspondences, b: Correspondences) -> Correspondences:
    """The pairs of a then b (both carry priorities: match_patches and the state set them)."""
    return Correspondences(*(np.concatenate([getattr(a, f), getattr(b, f)])
                             for f in _PAIR_FIELDS))


def build_added_problem(drive, state: StoredAdjustment, boresight_deg, lever_arm):
    """The strip adjustment of the drive's runs (the added ones) with the stored runs.

    The drive's runs come first (their indices are the drive's, for the corrected LAS), the
    stored runs after them, each node group of theirs after the drive's groups.
    """
    from graphcal.adjustment import Problem
    from graphcal.problem import build_problem, node_priors, preceding_groups

    cfg = drive.project.config
    if len(state.boresight_rpy) != len(cfg.scanner):
        raise ConfigError(f"{state.source}: stored for {len(state.boresight_rpy)} scanner(s), "
                          f"{drive.project.path} has {len(cfg.scanner)}; add runs with the "
                          "project the adjustment was made with")
    new = build_problem(drive, "strip", boresight_deg, lever_arm)
    n_new, g_new = len(new.runs), len(new.node_priors)
    spans = [(t[0], t[-1]) for t in new.node_times]
    groups: dict[int, int] = {}
    runs, nodes, start_nodes, priors = list(new.runs), [], [], list(new.node_priors)
    group_times = list(new.node_times)
    for stored in state.runs:
        geom = stored.geometry
        if geom.group not in groups:
            t = geom.node_times
            for g, (a, b) in enumerate(spans):
                if a <= t[-1] and t[0] <= b:
                    run = next(r for r in new.runs if r.group == g)
                    raise ConfigError(f"{run.name}: overlaps in time with the stored run "
                                      f"{geom.name}; runs of one drive (one trajectory) are "
                                      "adjusted together, not added to each other")
            groups[geom.group] = g_new + len(groups)
            nodes.append(stored.nodes.copy())
            start_nodes.append(stored.associated_nodes.copy())
            group_times.append(t)
            priors.append(node_priors(drive.local, drive.accuracy, t,
                                      cfg.solver.default_position_sigma_m,
                                      cfg.solver.default_attitude_sigma_deg))
        runs.append(RunGeometry(geom.name, groups[geom.group], geom.scanner, geom.t, geom.x,
                                geom.p_nav, geom.R_nav, geom.node_times, C=geom.C))
    taken = {r.name for r in runs[n_new:]}
    for r, run in zip(runs[:n_new], drive.runs):
        if r.name in taken:  # run_1.las of another drive's folder
            r.name = run.name = f"{Path(run.path).parent.name}/{r.name}"
    zeros = [np.zeros((len(t), 6)) for t in new.node_times]
    bore = np.array([s.boresight_rpy for s in new.scanners], float)
    lever = np.array([s.lever_arm for s in new.scanners], float)
    stored_index = np.arange(n_new, len(runs))
    patches = [replace(s.patches, run=int(i)) for i, s in zip(stored_index, state.runs)]
    old = state.pairs
    pairs = Correspondences(stored_index[old.run_a], old.patch_a, stored_index[old.run_b],
                            old.patch_b, old.normal, old.residual, old.priority)
    frozen = FrozenRuns(stored_index, patches, pairs,
                        Estimate(state.associated_boresight_rpy.copy(),
                                 state.associated_lever_arm.copy(),
                                 [z.copy() for z in zeros] + start_nodes))
    return Problem(runs, new.scanners, priors, new.config, estimate_trajectory=True,
                   initial=Estimate(bore, lever, zeros + nodes), frozen=frozen,
                   stored_paths={int(i): s.path for i, s in zip(stored_index, state.runs)},
                   notes=new.notes, preceding_group=preceding_groups(group_times))


@dataclass
class Added:
    """Run files added (``--add``) to the stored adjustment ``state``."""

    state: StoredAdjustment
    files: list[Path]

    def paths(self, project) -> set[Path]:
        """The added files, resolved; every run of the project is either added or stored."""
        listed = {project.resolve(rel).resolve() for sc in project.config.scanner
                  for rel in (sc.runs or [])}
        added = {Path(f).resolve() for f in self.files}
        stored = {Path(p) for p in self.state.paths()}
        problems = [
            (added - listed, f"--add names a file that is not a run of {project.path}; list "
             "it under [[scanner]] runs first"),
            (added & stored, f"already in the stored adjustment {self.state.source}; add only "
             "new runs"),
            (listed - added - stored, f"a run of {project.path} that is neither stored in "
             f"{self.state.source} nor given with --add; add it too"),
            (stored - listed, f"stored in {self.state.source} but not a run of "
             f"{project.path}; keep the stored runs in the project"),
        ]
        for files, why in problems:
            if files:
                raise ConfigError(f"{min(files)}: {why}")
        return added

    def note(self) -> str:
        return (f"{len(self.files)} run(s) added to the stored adjustment in "
                f"{self.state.source.parent}: its {len(self.state.runs)} run(s) enter as their "
                "patches' points and pairs (not read again), their corrections free")
