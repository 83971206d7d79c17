"""Runs added to a finished adjustment (`graphcal adjust --add`, graphcal.incremental): only the
added files are read, the result agrees with adjusting every run again, the new folder can be
added to in turn, and a wrong --add is one line with exit code 1."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sims import simulate_small, small_street

import graphcal
from graphcal.evaluation import compare_to_truth
from graphcal.incremental import STATE_FILE, load_state

SMALL_SIM = small_street(9, (0.05, -0.03, 0.1), 'error_model = "sinusoids"')
RUNS = [f"run_{i}.las" for i in range(1, 7)]


def assert_agree(calib, reference, k: float = 1.5) -> None:
    """Every node correction of every run within k of the reference's sigmas of it (the
    navigation's prior and the pairs make them about a centimetre on this street)."""
    by_name = {r.name: r.group for r in reference.problem.runs}
    for r in calib.problem.runs:
        g = by_name[r.name]
        diff = np.abs(calib.solution.estimate.nodes[r.group] - reference.solution.estimate.nodes[g])
        assert np.all(diff <= k * reference.solution.node_sigma[g]), (
            r.name, np.max(diff / reference.solution.node_sigma[g]))


def graphcal_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "graphcal.cli", *args], capture_output=True,
                          text=True, timeout=300)


def project_with(sim, runs: list[str], name: str) -> Path:
    """The simulated project with only ``runs`` listed, written beside it."""
    text = Path(sim.project).read_text()
    listed = ", ".join(f'"{r}"' for r in RUNS)
    assert listed in text
    path = Path(sim.project).with_name(name)
    path.write_text(text.replace(listed, ", ".join(f'"{r}"' for r in runs)))
    return path


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate_small(tmp_path_factory, "incremental", SMALL_SIM)


@pytest.fixture(scope="module")
def calibration(sim, tmp_path_factory):
    out = tmp_path_factory.mktemp("incremental_calibration")
    graphcal.write_outputs(graphcal.calibrate(sim.project), out)
    return out / "calibration.json"


@pytest.fixture(scope="module")
def first_four(sim, calibration, tmp_path_factory):
    """`graphcal adjust` of runs 1-4: the stored adjustment the others are added to."""
    out = tmp_path_factory.mktemp("first_four")
    done = graphcal_cli("adjust", str(project_with(sim, RUNS[:4], "first_four.toml")), "-c",
                        str(calibration), "--out", str(out), "--force", "--no-rerun", "-q")
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def added(sim, first_four, tmp_path_factory):
    out = tmp_path_factory.mktemp("added")
    before = {r: hashlib.sha256((Path(sim.project).parent / r).read_bytes()).hexdigest()
              for r in RUNS}
    done = graphcal_cli("adjust", str(sim.project), "-c", str(first_four / "calibration.json"),
                        "--add", str(Path(sim.project).parent / "run_5.las"), "--add",
                        str(Path(sim.project).parent / "run_6.las"), "--out", str(out),
                        "--no-rerun", "-q")
    assert done.returncode == 0, done.stderr
    after = {r: hashlib.sha256((Path(sim.project).parent / r).read_bytes()).hexdigest()
             for r in RUNS}
    assert before == after  # input files never modified
    return out


def test_added_runs_agree_with_adjusting_every_run_again(sim, calibration, first_four):
    full = graphcal.adjust(sim.project, calibration)
    inc = graphcal.adjust(sim.project, first_four / "calibration.json",
                          add=[Path(sim.project).parent / r for r in RUNS[4:]])
    assert [r.name for r in inc.problem.runs] == ["run_5", "run_6", *[r[:-4] for r in RUNS[:4]]]
    assert_agree(inc, full)
    # Both are as far from the truth, within what the data tell apart: half the run's RMS
    # position sigma (1.6-1.8 cm here). The full solve's noise model may differ from the added
    # one's (each its own converged variance components: run_2's along-track 1.40-1.48 against
    # 1.25, 3.1 against 2.6 cm from the truth).
    truth = sim.truth_json
    errors = {label: {r.name: r.rms_after_m for r in compare_to_truth(c, truth).runs}
              for label, c in (("full", full), ("added", inc))}
    sigma = {r.name: np.sqrt(np.mean(np.sum(full.solution.node_sigma[r.group][:, 3:] ** 2, 1)))
             for r in full.problem.runs}
    for name, err in errors["added"].items():
        assert abs(err - errors["full"][name]) < 0.5 * sigma[name], (name, err, sigma[name])
    assert "added to the stored adjustment" in inc.result.warnings[0]


def test_only_the_added_runs_are_read_and_written(added, first_four):
    data = json.loads((added / "calibration.json").read_text())
    assert [c["name"] for c in data["corrections"]] == ["run_5", "run_6", "run_1", "run_2",
                                                        "run_3", "run_4"]
    assert sorted(p.name for p in added.glob("*_adjusted.las")) == ["run_5_adjusted.las",
                                                                     "run_6_adjusted.las"]
    state = load_state(added)
    assert [Path(p).name for p in state.paths()] == ["run_5.las", "run_6.las", "run_1.las",
                                                     "run_2.las", "run_3.las", "run_4.las"]
    stored = load_state(first_four)
    n_stored = sum(len(r.geometry.t) for r in stored.runs)
    n_runs = json.loads((first_four / "calibration.json").read_text())["n_points"]
    assert n_stored < 0.5 * n_runs  # the patches' points are stored, not the runs'


def test_a_stored_adjustment_can_be_added_to_again(sim, first_four, added, tmp_path):
    folder = Path(sim.project).parent
    five = tmp_path / "five"
    done = graphcal_cli("adjust", str(project_with(sim, RUNS[:5], "first_five.toml")), "-c",
                        str(first_four / "calibration.json"), "--add", str(folder / "run_5.las"),
                        "--out", str(five), "--no-rerun", "-q")
    assert done.returncode == 0, done.stderr
    six = graphcal.adjust(sim.project, five / "calibration.json", add=[folder / "run_6.las"])
    once = graphcal.adjust(sim.project, first_four / "calibration.json",
                           add=[folder / "run_5.las", folder / "run_6.las"])
    assert_agree(six, once)  # 5 then 6 as 5 and 6 at once


def test_a_stored_run_is_not_added_twice(sim, added, tmp_path):
    done = graphcal_cli("adjust", str(sim.project), "-c", str(added / "calibration.json"),
                        "--add", str(Path(sim.project).parent / "run_5.las"),
                        "--out", str(tmp_path / "again"), "-q")
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "already in the stored adjustment" in lines[0]


@pytest.mark.parametrize("case, expected", [
    ("not_in_project", "is not a run of"),
    ("neither", "neither stored in"),
    ("no_state", "no stored adjustment to add runs to"),
])
def test_a_wrong_add_is_one_line_exit_1(sim, calibration, first_four, tmp_path, case, expected):
    folder = Path(sim.project).parent
    project, calib, add = str(sim.project), first_four / "calibration.json", ["run_5.las"]
    if case == "not_in_project":
        project = str(project_with(sim, RUNS[:5], "first_five.toml"))
        add = ["run_5.las", "run_6.las"]
    elif case == "no_state":
        calib = tmp_path / "calibration.json"
        calib.write_text(Path(calibration).read_text())
    args = [a for r in add for a in ("--add", str(folder / r))]
    done = graphcal_cli("adjust", project, "-c", str(calib), *args, "--out",
                        str(tmp_path / "out"), "-q")
    assert done.returncode == 1, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], lines
    assert not (tmp_path / "out" / STATE_FILE).exists()
