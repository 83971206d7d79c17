"""The association on tiles ([tiles], graphcal.tiles): the same patches and pairs as in one
process whatever the tiling, planned again when the estimate moves shots out of a tile's halo,
and the same calibration on a local Dask cluster and on a running scheduler (--scheduler)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sims import simulate_small, small_street

import graphcal
from graphcal.adjustment import Adjustment
from graphcal.config import TileConfig
from graphcal.drive import load_drive
from graphcal.problem import build_problem
from graphcal.protocol import protocol_text
from graphcal.tiles import TileEngine

SMALL_SIM = small_street(5, (0.06, -0.04, 0.15), 'error_model = "sinusoids"')
DASK = Path(sys.executable).parent / "dask"


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate_small(tmp_path_factory, "tiles", SMALL_SIM)


@pytest.fixture(scope="module")
def problem(sim):
    return build_problem(load_drive(graphcal.load_project(sim.project)), "joint")


@pytest.fixture(scope="module")
def in_process(sim):
    return graphcal.calibrate(graphcal.load_project(sim.project))


def assert_same_association(one, tiled):
    (pa, ca), (pb, cb) = one, tiled
    assert [len(p) for p in pa] == [len(p) for p in pb] and len(ca) == len(cb) > 500
    for a, b in zip(pa, pb):
        for field in ("key", "sample", "sample_mask", "count"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), field
        for field in ("centroid", "normal", "rms", "t_min", "t_max"):
            np.testing.assert_allclose(getattr(b, field), getattr(a, field), rtol=0, atol=1e-12)
    for field in ("run_a", "patch_a", "run_b", "patch_b", "priority"):
        assert np.array_equal(getattr(ca, field), getattr(cb, field)), field
    np.testing.assert_allclose(cb.residual, ca.residual, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cb.normal, ca.normal, rtol=0, atol=1e-12)


def test_tiles_give_the_association_of_one_process(problem):
    est = Adjustment(problem).initial_estimate()
    engine = TileEngine(None, TileConfig(enabled=True, size_m=25.0))
    tiled = Adjustment(problem, tiles=engine).associate(est)
    assert len(engine.tiles) >= 4  # a 70 m street in 25 m squares: pairs across tile edges
    assert_same_association(Adjustment(problem).associate(est), tiled)


def test_tiles_are_planned_again_when_shots_move_beyond_the_halo(problem):
    start = Adjustment(problem).initial_estimate()
    engine = TileEngine(None, TileConfig(enabled=True, size_m=25.0, halo_m=2.0))
    engine.load(problem.runs, start, problem.config.patches.cell_size_m)
    moved = start.copy()
    moved.lever_arm[0] += [0.0, 0.8, 0.0]  # every shot 0.8 m away: beyond 2 m less 1.5 cells
    tiled = Adjustment(problem, tiles=engine).associate(moved)
    assert engine.replans == 1
    assert_same_association(Adjustment(problem).associate(moved), tiled)


def test_a_local_cluster_calibrates_as_one_process(sim, in_process):
    project = graphcal.load_project(sim.project, {"tiles": {"enabled": True, "size_m": 30.0,
                                                            "workers": 2}})
    tiled = graphcal.calibrate(project)
    a = in_process.result.scanners["VZ-400"].boresight_rpy_deg
    b = tiled.result.scanners["VZ-400"].boresight_rpy_deg
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-4)
    truth = json.loads(sim.truth_json.read_text())["scanner"]["true_boresight_rpy_deg"]
    assert np.max(np.abs(np.asarray(b) - truth)) < 0.03  # a coarse 70 m street, 0.15 deg off
    where = tiled.result.settings["tiles"]
    assert "tiles of 30 m" in where and "local dask cluster of 2 processes" in where
    assert "tiles of 30 m" in protocol_text(tiled.result)


@pytest.fixture
def scheduler(tmp_path):
    """A `dask scheduler` and two `dask worker` processes, as a user would start them."""
    info = tmp_path / "scheduler.json"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    procs = [subprocess.Popen([str(DASK), "scheduler", "--scheduler-file", str(info),
                               "--port", "0", "--no-dashboard"], **quiet)]
    deadline = time.monotonic() + 60
    while not info.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert info.exists(), "dask scheduler did not start"
    procs += [subprocess.Popen([str(DASK), "worker", "--scheduler-file", str(info),
                                "--nthreads", "1", "--no-dashboard"], **quiet) for _ in range(2)]
    address = json.loads(info.read_text())["address"]
    from distributed import Client

    with Client(address) as client:
        client.wait_for_workers(2, timeout=60)
    yield address
    for p in procs[::-1]:
        p.terminate()
    for p in procs:
        p.wait(30)


def test_scheduler_address_calibrates_as_one_process(sim, in_process, scheduler, tmp_path):
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "graphcal.cli", "calibrate", str(sim.project),
                           "--out", str(out), "--no-rerun", "--quiet", "--scheduler", scheduler],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    data = json.loads((out / "calibration.json").read_text())
    b = data["scanners"]["VZ-400"]["boresight_rpy_deg"]
    np.testing.assert_allclose(b, in_process.result.scanners["VZ-400"].boresight_rpy_deg,
                               rtol=0, atol=1e-4)
    assert f"on the dask scheduler at {scheduler}" in data["settings"]["tiles"]
    effective = json.loads((out / "config_effective.json").read_text())
    assert effective["tiles"]["scheduler"] == scheduler and effective["tiles"]["enabled"]


def test_an_unreachable_scheduler_is_one_line_exit_1(sim, tmp_path):
    done = subprocess.run([sys.executable, "-m", "graphcal.cli", "calibrate", str(sim.project),
                           "--out", str(tmp_path / "out"), "--no-rerun", "--scheduler",
                           "tcp://127.0.0.1:9"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot connect" in lines[0] and "dask scheduler" in lines[0]
    assert not (tmp_path / "out" / "calibration.json").exists()


def test_a_halo_below_two_cells_is_named(sim, tmp_path):
    bad = tmp_path / "project.toml"
    bad.write_text(Path(sim.project).read_text() + "\n[tiles]\nhalo_m = 1.5\n")
    with pytest.raises(graphcal.GraphcalError, match=r"tiles.halo_m = 1.5 is below two patch"):
        graphcal.load_project(bad)
