"""Fuzzing the readers and the project file: damaged input is one line naming the file, or works.

Random truncations and byte changes of SBET, smrmsg, CSV, LAS and LAZ files (mostly in their
headers) and random edits of the project file, through the readers and through `graphcal check`
in-process. Whatever the damage, the answer is a GraphcalError whose message is one line naming
the damaged file, or a valid result; a traceback, a warning or a changed input file fails.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from graphcal.cli import app
from graphcal.config import CsvTrajectoryConfig, load_project
from graphcal.errors import GraphcalError
from graphcal.geodesy import LocalFrame, PointCrs, parse_crs
from graphcal.io.csv_trajectory import read_csv_trajectory
from graphcal.io.las import read_points, stream_points, streamable, write_points
from graphcal.io.sbet import read_sbet, read_smrmsg, write_sbet, write_smrmsg
from graphcal.trajectory import Trajectory, TrajectoryAccuracy

# GRAPHCAL_FUZZ_EXAMPLES=5000 for a long hunt; 150 keeps the file well under a minute.
FUZZ = settings(max_examples=int(os.environ.get("GRAPHCAL_FUZZ_EXAMPLES", "150")), deadline=None,
                database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

PROJECT = """[trajectory]
path = "sbet.out"
accuracy = "smrmsg.out"

[frame]
crs = "EPSG:32633"

[[scanner]]
name = "VZ-400"
lever_arm_m = [0.2, 0.0, -0.2]
boresight_rpy_deg = [0.0, 0.0, 0.0]
runs = ["run_1.las", "run_2.laz"]

[solver]
mode = "joint"
node_interval_s = 1.0
"""


def write_tiny_project(folder: Path) -> Path:
    """A 10 s drive east at 5 m/s (SBET at 20 Hz, smrmsg at 1 Hz), two runs of 200 points."""
    folder.mkdir(parents=True, exist_ok=True)
    t = 302_400.0 + np.arange(0.0, 10.0, 0.05)
    n = len(t)
    frame = LocalFrame(np.radians(48.66), np.radians(15.65), 355.0)
    p_local = np.column_stack([5.0 * (t - t[0]), np.zeros(n), np.zeros(n)])
    lat, lon, h = frame.local_to_geodetic(p_local)
    write_sbet(folder / "sbet.out", Trajectory(t, lat, lon, h, np.zeros(n), np.zeros(n),
                                              np.full(n, np.pi / 2)))
    ts = t[::20]
    m = len(ts)
    write_smrmsg(folder / "smrmsg.out", TrajectoryAccuracy(
        ts, np.full((m, 3), 0.02), np.full((m, 3), 0.01), np.full((m, 3), 1e-4)))
    rng = np.random.default_rng(3)
    k = 200
    t_points = np.sort(rng.uniform(t[5], t[-5], k))
    p_points = np.column_stack([5.0 * (t_points - t[0]), rng.uniform(5, 10, k),
                                rng.uniform(-2, 5, k)])
    utm = PointCrs(parse_crs("EPSG:32633", source="test"))
    xyz = utm.from_ecef(frame.local_to_ecef(p_points))
    write_points(folder / "run_1.las", xyz, t_points, utm)
    write_points(folder / "run_2.laz", xyz[::-1], t_points[::-1], utm)
    degrees = np.degrees
    rows = [f"{ti:.3f},{degrees(a):.9f},{degrees(b):.9f},{c:.3f},0,0,90"
            for ti, a, b, c in zip(t, lat, lon, h)]
    (folder / "trajectory.csv").write_text("time,lat,lon,height,roll,pitch,heading\n"
                                           + "\n".join(rows) + "\n")
    (folder / "project.toml").write_text(PROJECT)
    return folder / "project.toml"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("tiny")
    write_tiny_project(folder)
    return folder


def digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@st.composite
def damaged(draw, data: bytes, header: int) -> bytes:
    """``data`` cut at a random byte, or with 1-8 bytes changed, three in four in the header."""
    if draw(st.booleans()):
        return data[:draw(st.integers(0, len(data) - 1))]
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 8))):
        end = min(header, len(data)) if draw(st.integers(0, 3)) else len(data)
        i = draw(st.integers(0, end - 1))
        if draw(st.booleans()):
            out[i] ^= 1 << draw(st.integers(0, 7))  # a flipped bit
        else:
            out[i] = draw(st.integers(0, 255))  # a random byte
    return bytes(out)


def header_size(path: Path) -> int:
    """Bytes before the points of a LAS/LAZ file; one record for the headerless SBET/smrmsg."""
    if path.suffix in (".las", ".laz"):
        return int.from_bytes(path.read_bytes()[96:100], "little")
    return {".out": 2 * 136, ".csv": 200}[path.suffix]


def assert_one_line_naming(exc: GraphcalError, name: str) -> None:
    message = str(exc)
    assert "\n" not in message and "\r" not in message, message
    assert name in message, message


def check_reader(tiny: Path, name: str, read: Callable[[Path], object], data) -> object:
    """Damage ``name`` as ``data`` draws, read it with ``read``: one line or a result."""
    original = (tiny / name).read_bytes()
    bad = data.draw(damaged(original, header_size(tiny / name)))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(bad)
        try:
            result = read(path)
        except GraphcalError as exc:
            assert_one_line_naming(exc, name)
            result = None
        assert path.read_bytes() == bad, "the reader modified its input"
    return result


@FUZZ
@given(data=st.data())
def test_damaged_sbet_is_one_line_or_a_valid_trajectory(tiny: Path, data) -> None:
    traj = check_reader(tiny, "sbet.out", read_sbet, data)
    if traj is not None:
        assert len(traj) >= 2 and np.all(np.diff(traj.time) > 0)
        assert np.all(np.isfinite(traj.lat)) and np.all(np.abs(traj.lat) <= np.pi / 2)


@FUZZ
@given(data=st.data())
def test_damaged_smrmsg_is_one_line_or_a_valid_accuracy(tiny: Path, data) -> None:
    acc = check_reader(tiny, "smrmsg.out", read_smrmsg, data)
    if acc is not None:
        assert len(acc.time) >= 2 and np.all(acc.position_rms >= 0)


@FUZZ
@given(data=st.data())
def test_damaged_csv_trajectory_is_one_line_or_a_valid_trajectory(tiny: Path, data) -> None:
    traj = check_reader(tiny, "trajectory.csv",
                        lambda p: read_csv_trajectory(p, CsvTrajectoryConfig()), data)
    if traj is not None:
        assert len(traj) >= 2 and np.all(np.isfinite(traj.height))


@FUZZ
@given(data=st.data(), name=st.sampled_from(["run_1.las", "run_2.laz"]))
def test_damaged_las_and_laz_are_one_line_or_valid_points(tiny: Path, data, name: str) -> None:
    cloud = check_reader(tiny, name, read_points, data)
    if cloud is not None:
        assert len(cloud) > 0 and np.all(np.isfinite(cloud.xyz))
        assert np.all(np.isfinite(cloud.gps_time))


def _streamed_as_read_whole(path: Path) -> np.ndarray:
    """The points of ``path`` as stream_points gives them in chunks of 37, which must be those
    read_points gives (a file that streams must read whole)."""
    week = None if streamable(path, None) else 2300  # adjusted times need a week to stream
    with stream_points(path, gps_week=week, chunk_size=37) as stream:
        chunks = list(stream.chunks)
    xyz, t = (np.concatenate([c[k] for c in chunks]) for k in (0, 1))
    try:
        whole = read_points(path, gps_week=week)
    except GraphcalError as exc:
        raise AssertionError(f"streamed, but not read whole: {exc}") from None
    assert np.array_equal(xyz, whole.xyz) and np.array_equal(t, whole.gps_time)
    return xyz


@FUZZ
@given(data=st.data(), name=st.sampled_from(["run_1.las", "run_2.laz"]))
def test_damaged_las_and_laz_streamed_are_one_line_or_the_points_read_whole(
        tiny: Path, data, name: str) -> None:
    check_reader(tiny, name, _streamed_as_read_whole, data)


# ------------------------------------------------------------------------ the project file

TRICKY_VALUES = [
    "0", "-1", "1e400", "nan", "-inf", "99999999999999999999999", "true", '""', '"x"',
    '"\\u0000"', "[]", "[1, 2]", "[[1, 0, 0], [0, 1, 0]]", '[[1, 0, 0], [0, 1, 0], [0, 0, "a"]]',
    "[[1, 0, 0], [0, 1]]", "{}", "{ a = 1 }", '"EPSG:4978"', '"EPSG:99999"', '"IAU_2015:49900"',
    '"."', '"sbet.out"', '"run_1.las"', '"smrmsg.out"', '"trajectory.csv"', '"csv"', '"strip"',
    "1979-05-27", '["run_1.las", "run_1.las"]', '["missing.las"]',
]


@st.composite
def edited(draw, text: str) -> str:
    """``text`` with 1-4 random line edits: a value replaced, a line deleted, duplicated or moved,
    a character changed, or random text inserted."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            lines.append("")
        j = draw(st.integers(0, len(lines) - 1))
        op = draw(st.integers(0, 4))
        if op == 0 and "=" in lines[j]:
            lines[j] = lines[j].split("=")[0] + "= " + draw(st.sampled_from(TRICKY_VALUES))
        elif op == 1:
            del lines[j]
        elif op == 2:
            lines.insert(j, lines[draw(st.integers(0, len(lines) - 1))])
        elif op == 3 and lines[j]:
            k = draw(st.integers(0, len(lines[j]) - 1))
            lines[j] = lines[j][:k] + draw(st.characters()) + lines[j][k + 1:]
        else:
            lines.insert(j, draw(st.text(max_size=20)))
    return "\n".join(lines) + "\n"


@FUZZ
@given(text=edited(PROJECT))
def test_edited_project_file_is_one_line_or_a_valid_project(tiny: Path, text: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "project.toml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            project = load_project(path)
        except GraphcalError as exc:
            assert_one_line_naming(exc, "project.toml")
            return
    assert len(project.config.scanner) >= 1


# --------------------------------------------------------------------- the command line


def check_command(folder: Path, name: str) -> None:
    """`graphcal check` of the project in ``folder``: exit 0, or 1 and one line naming ``name``."""
    before = digests(folder)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # a user would see every warning on stderr
        result = CliRunner().invoke(app, ["check", str(folder / "project.toml"), "--quiet"])
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        repr(result.exception)
    assert not caught, [str(w.message) for w in caught]
    assert result.exit_code in (0, 1), result.exit_code
    if result.exit_code == 1:
        lines = result.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
        assert name in lines[0], lines[0]
    else:
        assert result.stderr == ""
    assert digests(folder) == before, "an input file was modified"


@FUZZ
@given(data=st.data(),
       name=st.sampled_from(["sbet.out", "smrmsg.out", "run_1.las", "run_2.laz"]))
def test_check_of_a_project_with_a_damaged_file(tiny: Path, data, name: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "drive"
        shutil.copytree(tiny, folder)
        path = folder / name
        path.write_bytes(data.draw(damaged(path.read_bytes(), header_size(path))))
        check_command(folder, name)


@FUZZ
@given(text=edited(PROJECT))
def test_check_of_an_edited_project_file(tiny: Path, text: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "drive"
        shutil.copytree(tiny, folder)
        (folder / "project.toml").write_text(text, encoding="utf-8", errors="surrogatepass")
        check_command(folder, str(folder))  # an edit may point at any file of the folder


def test_check_of_the_undamaged_project_passes(tiny: Path) -> None:
    result = CliRunner().invoke(app, ["check", str(tiny / "project.toml")])
    assert result.exit_code == 0, result.stderr
    assert "2 runs" in result.stdout and "400 points" in result.stdout


def test_an_error_naming_a_section_prints_it(tiny: Path, tmp_path: Path) -> None:
    folder = tmp_path / "drive"
    shutil.copytree(tiny, folder)
    (folder / "project.toml").write_text(PROJECT.replace("[frame]", "[frame]\norigin_lat_deg = 48.7"))
    result = CliRunner().invoke(app, ["check", str(folder / "project.toml")])
    assert result.exit_code == 1
    assert "give all of [frame] origin_lat_deg" in result.stderr, result.stderr


@pytest.mark.parametrize("case", ["empty run", "run outside the trajectory", "other smrmsg"])
def test_check_names_the_file_of_a_bad_drive(tiny: Path, tmp_path: Path, case: str) -> None:
    """Issue 12: an empty LAS ended in a traceback of the node set-up; its siblings too."""
    folder = tmp_path / "drive"
    shutil.copytree(tiny, folder)
    utm = "EPSG:32633"
    if case == "empty run":
        name = "run_2.laz"
        write_points(folder / name, np.zeros((0, 3)), np.zeros(0), utm)
    elif case == "run outside the trajectory":
        name = "run_1.las"
        cloud = read_points(tiny / name)
        write_points(folder / name, cloud.xyz, cloud.gps_time + 3600.0, utm)
    else:  # the accuracy of a drive a minute later
        name = "smrmsg.out"
        acc = read_smrmsg(tiny / name)
        acc.time = acc.time + 60.0
        write_smrmsg(folder / name, acc)
    result = CliRunner().invoke(app, ["check", str(folder / "project.toml"), "--quiet"])
    assert result.exit_code == 1, result.stdout
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {folder / name}: "), result.stderr
