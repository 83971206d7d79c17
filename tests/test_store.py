"""The shot store ([memory], graphcal.store): a drive whose shots are memory-mapped scratch files
calibrates as one held in memory, its tiles go to workers as file names, the files go at the
end, and a scratch folder that cannot take them is a one-line error."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sims import simulate_small, small_street

import graphcal
from graphcal.adjustment import Adjustment
from graphcal.config import TileConfig
from graphcal.drive import load_drive
from graphcal.io.las import read_points, write_points
from graphcal.problem import build_problem
from graphcal.store import ShotStore
from graphcal.tiles import TileEngine, plan_tiles

SMALL_SIM = small_street(6, (0.05, -0.03, 0.12)) + "[output]\nscanner_frame = true\n"


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate_small(tmp_path_factory, "store", SMALL_SIM)


@pytest.fixture(scope="module")
def in_memory(sim):
    return graphcal.calibrate(graphcal.load_project(sim.project))


def on_disk(sim, scratch: Path, **memory):
    return graphcal.load_project(sim.project, {"memory": {"shots": "disk",
                                                          "scratch_dir": str(scratch),
                                                          **memory}})


def test_a_drive_on_disk_calibrates_as_in_memory(sim, in_memory, tmp_path):
    calib = graphcal.calibrate(on_disk(sim, tmp_path))
    store = calib.drive.store
    assert store.on_disk and not in_memory.drive.store.on_disk
    folders = list(tmp_path.glob("graphcal-shots-*"))
    assert len(folders) == 1 and len(list(folders[0].glob("*.npy"))) == store.files > 0
    n = sum(len(r.t) for r in calib.drive.runs)
    assert store.bytes > 80 * n  # points, times, the navigation at each shot, node fractions
    for run, geom in zip(calib.drive.runs, calib.problem.runs):
        assert isinstance(run.x_scanner, np.memmap) and not run.x_scanner.flags.writeable
        assert geom.mapped and geom.x is run.x_scanner
    for a, b in zip(in_memory.problem.runs, calib.problem.runs):
        for name in ("t", "x", "p_offset", "R_nav", "seg", "alpha"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    a, b = (c.result.scanners["VZ-400"] for c in (in_memory, calib))
    assert np.array_equal(a.boresight_rpy_deg, b.boresight_rpy_deg)
    assert np.array_equal(a.boresight_sigma_deg, b.boresight_sigma_deg)
    assert str(tmp_path) in calib.result.settings["shots"]
    assert "shots" not in in_memory.result.settings
    store.close()
    assert not folders[0].exists()


@pytest.mark.parametrize("frame", ["world", "scanner"])
def test_a_run_is_streamed_into_the_store_as_it_is_read_whole(sim, tmp_path, frame):
    project = sim.project if frame == "world" else Path(sim.project).with_name("project_socs.toml")
    ram = build_problem(load_drive(graphcal.load_project(project)), "joint")
    disk_project = graphcal.load_project(project, {"memory": {"shots": "disk",
                                                              "scratch_dir": str(tmp_path)}})
    drive = load_drive(disk_project)
    disk = build_problem(drive, "joint")
    assert all(r.navigation is not None for r in drive.runs)  # interpolated as it was read
    for a, b in zip(ram.runs, disk.runs):
        assert b.mapped and a.name == b.name
        for name in ("t", "x", "p_origin", "p_offset", "R_nav", "seg", "alpha"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_auto_keeps_small_drives_in_memory_and_large_ones_on_disk(sim, tmp_path):
    small = load_drive(graphcal.load_project(sim.project))
    assert not small.store.on_disk  # auto, a few hundred thousand points
    large = load_drive(on_disk(sim, tmp_path, shots="auto", auto_disk_points=1000))
    assert large.store.on_disk and large.runs[0].navigation.R.dtype == np.float32
    large.store.close()


def test_a_mapped_run_goes_to_a_tile_worker_as_file_names(sim, tmp_path):
    ram = build_problem(load_drive(graphcal.load_project(sim.project)), "joint")
    disk = build_problem(load_drive(on_disk(sim, tmp_path)), "joint")
    run = disk.runs[0]
    sent = pickle.dumps(run)
    assert len(sent) < 20_000 < 80 * len(run)  # names and node times, not 92 B a shot
    back = pickle.loads(sent)
    assert back.mapped and np.array_equal(back.R_nav, run.R_nav)
    assert len(pickle.dumps(ram.runs[0])) > 80 * len(run)

    est = Adjustment(ram).initial_estimate()
    cfg = TileConfig(enabled=True, size_m=25.0)
    for a, b in zip(plan_tiles(ram.runs, est, cfg, 1.0), plan_tiles(disk.runs, est, cfg, 1.0)):
        for ta, tb in zip(a.runs, b.runs):
            assert tb.source is disk.runs[tb.run]  # its index and plan: 16 B a shot, not 92
            assert len(pickle.dumps(tb)) < 4000 + 20 * len(tb.index)
            assert np.array_equal(ta.geometry.x, tb.geometry.x)
            assert np.array_equal(ta.geometry.alpha, tb.geometry.alpha)
    (pa, ca) = Adjustment(ram).associate(est)
    (pb, cb) = Adjustment(disk, tiles=TileEngine(None, cfg)).associate(est)
    assert len(ca) == len(cb) > 500
    assert all(np.array_equal(x.sample, y.sample) for x, y in zip(pa, pb))


def test_a_store_that_cannot_be_made_is_one_line_exit_1(sim, tmp_path):
    not_a_folder = tmp_path / "file.txt"
    not_a_folder.write_text("a file, not a folder")
    bad = Path(sim.project).with_name("project_bad_store.toml")  # its paths are relative
    bad.write_text(Path(sim.project).read_text()
                   + f'\n[memory]\nshots = "disk"\nscratch_dir = "{not_a_folder}"\n')
    done = subprocess.run([sys.executable, "-m", "graphcal.cli", "calibrate", str(bad), "--out",
                           str(tmp_path / "out"), "--no-rerun"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "[memory] scratch_dir" in lines[0] and 'shots = "ram"' in lines[0]
    assert not (tmp_path / "out" / "calibration.json").exists()


def test_the_store_keeps_arrays_as_they_are_in_memory():
    store = ShotStore()
    a = np.arange(12.0).reshape(4, 3)
    assert store.keep(a) is a and store.where == "in memory"


def test_a_local_cluster_maps_the_store_and_calibrates_as_in_memory(sim, in_memory, tmp_path):
    project = on_disk(sim, tmp_path)
    project.config.tiles.enabled, project.config.tiles.size_m = True, 30.0
    project.config.tiles.workers = 2
    tiled = graphcal.calibrate(project)
    np.testing.assert_allclose(tiled.result.scanners["VZ-400"].boresight_rpy_deg,
                               in_memory.result.scanners["VZ-400"].boresight_rpy_deg,
                               rtol=0, atol=1e-9)
    assert "local dask cluster of 2 processes" in tiled.result.settings["tiles"]
    assert "memory-mapped" in tiled.result.settings["shots"]
    for run in tiled.drive.runs:  # read on the workers, each file into the store by its writer
        assert Path(run.x_scanner.filename).name.startswith("r")
        assert run.x_scanner.graphcal_store is tiled.drive.store


def test_a_truncated_file_read_on_a_worker_is_one_line_exit_1(sim, tmp_path):
    # a LAZ cut short: its header cannot tell, the worker finds out while reading
    cloud = read_points(Path(sim.project).with_name("run_1.las"))
    cut = Path(sim.project).with_name("cut_run.laz")
    write_points(cut, cloud.xyz, cloud.gps_time, cloud.crs.crs)
    cut.write_bytes(cut.read_bytes()[:-4000])
    bad = Path(sim.project).with_name("project_cut_on_workers.toml")
    bad.write_text(Path(sim.project).read_text().replace('"run_1.las"', '"cut_run.laz"')
                   + '\n[memory]\nshots = "disk"\n[tiles]\nenabled = true\nworkers = 2\n')
    done = subprocess.run([sys.executable, "-m", "graphcal.cli", "calibrate", str(bad), "--out",
                           str(tmp_path / "out"), "--no-rerun"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "cut_run.laz" in lines[0] and "truncated" in lines[0], lines


class _BlindWorkers:
    """A stand-in dask client of a cluster on other machines: no worker sees this one's files."""

    def run(self, fn, *args):
        return {"tcp://10.0.0.7:40001": False, "tcp://10.0.0.8:40001": False}


def test_a_store_the_workers_cannot_see_is_named(tmp_path):
    engine = TileEngine(_BlindWorkers(), TileConfig(enabled=True, scheduler="tcp://10.0.0.7:8786"))
    with pytest.raises(graphcal.GraphcalError, match=r"\[memory\] scratch_dir .*: 2 of the 2 "
                                                     r"dask workers at tcp://10.0.0.7:8786 cannot "
                                                     r"see the shot store"):
        engine.check_shared(str(tmp_path))
    assert not list(tmp_path.iterdir())  # the probe is gone
    TileEngine(None, TileConfig(enabled=True)).check_shared(str(tmp_path / "absent"))  # here


def test_runs_added_from_the_store_agree_with_runs_added_from_memory(sim, in_memory, tmp_path):
    graphcal.write_outputs(in_memory, tmp_path / "all")
    text = Path(sim.project).read_text()
    listed = ", ".join(f'"run_{k}.las"' for k in range(1, 7))
    four = Path(sim.project).with_name("project_store_four.toml")
    four.write_text(text.replace(listed, ", ".join(f'"run_{k}.las"' for k in range(1, 5))))
    graphcal.write_outputs(graphcal.adjust(four, tmp_path / "all" / "calibration.json"),
                           tmp_path / "four")
    runs = [Path(sim.project).with_name(f"run_{k}.las") for k in (5, 6)]
    added = {}
    for shots in ("ram", "disk"):
        project = graphcal.load_project(sim.project, {"memory": {"shots": shots}})
        added[shots] = graphcal.adjust(project, tmp_path / "four" / "calibration.json",
                                       add=runs)
    ram, disk = added["ram"], added["disk"]
    assert disk.drive.store.on_disk and [r.name for r in disk.drive.runs] == ["run_5", "run_6"]
    for a, b in zip(ram.solution.estimate.nodes, disk.solution.estimate.nodes):
        assert np.array_equal(a, b)


def test_a_laz_header_counting_a_trillion_points_is_named_not_stored(sim):
    """The count makes `auto` choose the disk; the store refuses it before it writes a byte."""
    cloud = read_points(Path(sim.project).with_name("run_1.las"))
    big = Path(sim.project).with_name("trillion.laz")
    write_points(big, cloud.xyz, cloud.gps_time, cloud.crs.crs)
    data = bytearray(big.read_bytes())
    data[247:255] = (2**40).to_bytes(8, "little")  # LAS 1.4's 64-bit point count
    big.write_bytes(bytes(data))
    bad = Path(sim.project).with_name("project_trillion.toml")
    bad.write_text(Path(sim.project).read_text().replace('"run_1.las"', '"trillion.laz"'))
    with pytest.raises(graphcal.GraphcalError, match=r"trillion\.laz: its header counts "
                                                     r"1,099,511,627,776 points") as info:
        load_drive(graphcal.load_project(bad))
    assert "\n" not in str(info.value) and "corrupt" in str(info.value)
