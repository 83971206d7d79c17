"""Trajectory readers: SBET/smrmsg (leeward, round trips, corrupt files) and CSV (leo_vlp16)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from data_paths import LEEWARD, LEO_VLP16, require

from graphcal.config import CsvTrajectoryConfig, TrajectoryConfig
from graphcal.errors import ConfigError, GeoreferenceError, InputError
from graphcal.geodesy import LocalFrame, R_ecef_ned
from graphcal.io.csv_trajectory import read_csv_trajectory, read_trajectory
from graphcal.io.sbet import read_sbet, read_smrmsg, write_sbet, write_smrmsg
from graphcal.rotations import matrix_to_quaternion, rpy_to_matrix
from graphcal.trajectory import TrajectoryAccuracy

SBET = LEEWARD / "sbet.out"
LEO_POSES = LEO_VLP16 / "poses_ecef_rpy.csv"

LEO_CFG = CsvTrajectoryConfig(
    time_column="t_ns", time_scale=1e-9, position="ecef",
    position_columns=["ecef_x", "ecef_y", "ecef_z"], angle_unit="rad", attitude="rpy_ecef",
    attitude_columns=["roll_rad", "pitch_rad", "yaw_rad"],
)


# ---------------------------------------------------------------------------------------- SBET


def test_leeward_sbet_first_record() -> None:
    traj = read_sbet(SBET)
    assert len(traj) == 200
    assert traj.time[0] == pytest.approx(400825.001, abs=5e-4)
    assert traj.lat[0] == pytest.approx(0.659119304, abs=1e-9)
    assert traj.lon[0] == pytest.approx(-2.07735761, abs=1e-8)
    assert traj.height[0] == pytest.approx(6991.647, abs=1e-3)
    assert traj.roll[0] == pytest.approx(-0.00157, abs=1e-5)
    assert traj.pitch[0] == pytest.approx(0.0507, abs=1e-4)
    assert traj.wander[0] == pytest.approx(0.01783, abs=1e-5)
    assert traj.heading[0] == pytest.approx(2.87995 - 0.01783, abs=2e-5)


def test_sbet_round_trip_is_bit_exact(tmp_path: Path) -> None:
    traj = read_sbet(SBET)
    write_sbet(tmp_path / "copy.out", traj)
    assert (tmp_path / "copy.out").read_bytes() == SBET.read_bytes()


def test_truncated_sbet_names_file_and_record(tmp_path: Path) -> None:
    cut = tmp_path / "cut.out"
    cut.write_bytes(SBET.read_bytes()[:-5])
    with pytest.raises(InputError, match=r"cut\.out.*record 199"):
        read_sbet(cut)


def _sbet_records() -> np.ndarray:
    return np.fromfile(SBET, dtype="<f8").reshape(-1, 17)


def test_non_monotonic_sbet_time_names_the_record(tmp_path: Path) -> None:
    rec = _sbet_records()
    rec[57, 0] = rec[55, 0]
    path = tmp_path / "back.out"
    rec.tofile(path)
    with pytest.raises(InputError, match=r"back\.out.*record 57"):
        read_sbet(path)


def test_nan_in_sbet_is_refused(tmp_path: Path) -> None:
    rec = _sbet_records()
    rec[12, 8] = np.nan
    path = tmp_path / "nan.out"
    rec.tofile(path)
    with pytest.raises(InputError, match=r"nan\.out.*record 12"):
        read_sbet(path)


def test_smrmsg_round_trip_converts_arc_minutes(tmp_path: Path) -> None:
    t = 400825.0 + np.arange(10) * 0.5
    acc = TrajectoryAccuracy(time=t, position_rms=np.full((10, 3), 0.02),
                             velocity_rms=np.full((10, 3), 0.005),
                             attitude_rms=np.tile(np.radians([0.005, 0.005, 0.015]), (10, 1)))
    path = tmp_path / "smrmsg.out"
    write_smrmsg(path, acc)
    raw = np.fromfile(path, dtype="<f8").reshape(-1, 10)
    np.testing.assert_allclose(raw[0, 7:10], [0.3, 0.3, 0.9], rtol=1e-12)  # arc-minutes on disk
    back = read_smrmsg(path)
    np.testing.assert_allclose(back.attitude_rms, acc.attitude_rms, rtol=1e-14)
    np.testing.assert_array_equal(back.position_rms, acc.position_rms)


def test_read_trajectory_dispatches_on_format() -> None:
    sbet = read_trajectory(SBET, TrajectoryConfig(path=str(SBET), gps_week=2100))
    assert len(sbet) == 200 and sbet.gps_week == 2100
    require(LEO_POSES)
    csv = read_trajectory(LEO_POSES, TrajectoryConfig(path=str(LEO_POSES), format="csv",
                                                      csv=LEO_CFG))
    assert len(csv) == 14330


# ----------------------------------------------------------------------------------- CSV (leo)


@pytest.fixture(scope="module")
def leo():
    return read_csv_trajectory(require(LEO_POSES), LEO_CFG)


def test_leo_csv_epochs_and_position(leo) -> None:
    assert len(leo) == 14330
    assert np.degrees(leo.lat).mean() == pytest.approx(52.3758, abs=5e-4)
    assert np.degrees(leo.lon).mean() == pytest.approx(20.9356, abs=5e-4)
    assert leo.height.mean() == pytest.approx(111.5, abs=1.0)
    assert leo.time[-1] - leo.time[0] == pytest.approx(161.66, abs=0.01)


def test_leo_csv_attitude_reproduces_the_ecef_rotation(leo) -> None:
    """R_ecef_ned(lat, lon) R_ned_body must give back R_ecef_body = Rz(yaw) Ry(pitch) Rx(roll)."""
    raw = np.loadtxt(LEO_POSES, delimiter=",", skiprows=1, max_rows=50)
    R_ecef_body = rpy_to_matrix(raw[:, 4], raw[:, 5], raw[:, 6])
    back = R_ecef_ned(leo.lat[:50], leo.lon[:50]) @ leo.R_ned_body[:50]
    np.testing.assert_allclose(back, R_ecef_body, atol=1e-12)


def test_leo_body_z_axis_points_up(leo) -> None:
    """The recording's body frame is z-up (ROS), so body z is within 3 deg of UP (NED -down)."""
    z_body_ned = leo.R_ned_body[:, :, 2]
    angle_from_up = np.degrees(np.arccos(np.clip(-z_body_ned[:, 2], -1.0, 1.0)))
    assert angle_from_up.max() < 3.0
    assert np.median(angle_from_up) < 2.0


@pytest.fixture(scope="module")
def leo_local(leo):
    frame = LocalFrame(float(leo.lat[0]), float(leo.lon[0]), float(leo.height[0]))
    return leo.in_frame(frame)


def test_leo_gap_of_287_seconds_is_found(leo_local) -> None:
    t0 = leo_local.time[0]
    long_gaps = [(a - t0, b - a) for a, b in leo_local.gaps() if b - a > 0.5]
    assert len(long_gaps) == 2
    start, length = long_gaps[0]
    assert start == pytest.approx(149.66, abs=0.05) and length == pytest.approx(2.87, abs=0.01)
    assert long_gaps[1][0] == pytest.approx(152.64, abs=0.05)


def test_leo_interpolation_inside_the_gap_is_refused(leo_local) -> None:
    a, b = next((a, b) for a, b in leo_local.gaps() if b - a > 2.0)
    with pytest.raises(GeoreferenceError, match="gap"):
        leo_local.interpolate(np.array([(a + b) / 2.0]))


def test_leo_interpolation_before_the_start_is_refused(leo_local) -> None:
    with pytest.raises(GeoreferenceError, match="outside the trajectory"):
        leo_local.interpolate(np.array([leo_local.time[0] - 0.001]))


def _write_csv(path: Path, header: str, rows: list[str]) -> Path:
    path.write_text(header + "\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return path


GOOD_ROWS = [f"{100 + 0.01 * i:.2f},52.0,21.0,{110 + i},1.0,2.0,{30 + i}" for i in range(5)]


def test_csv_missing_column_is_named(tmp_path: Path) -> None:
    path = _write_csv(tmp_path / "t.csv", "time,lat,lon,height,roll,pitch,yaw", GOOD_ROWS)
    with pytest.raises(InputError, match=r"t\.csv.*'heading'"):
        read_csv_trajectory(path, CsvTrajectoryConfig())


def test_csv_geodetic_rph_in_degrees_with_wander(tmp_path: Path) -> None:
    path = _write_csv(tmp_path / "t.csv", "time,lat,lon,height,roll,pitch,heading,wander",
                      [r + ",10.0" for r in GOOD_ROWS])
    traj = read_csv_trajectory(path, CsvTrajectoryConfig(wander_column="wander"), gps_week=2345)
    assert traj.gps_week == 2345
    np.testing.assert_allclose(np.degrees(traj.lat), 52.0)
    np.testing.assert_allclose(np.degrees(traj.roll), 1.0)
    np.testing.assert_allclose(np.degrees(traj.heading), np.arange(5) + 30 - 10.0)
    np.testing.assert_allclose(np.degrees(traj.wander), 10.0)


def test_csv_quaternion_ned_matches_angles(tmp_path: Path) -> None:
    rpy = np.radians([3.0, -2.0, 120.0])
    q = matrix_to_quaternion(rpy_to_matrix(*rpy))
    rows = [f"{i},52.0,21.0,100.0," + ",".join(repr(float(c)) for c in q) for i in range(3)]
    path = _write_csv(tmp_path / "q.csv", "time,lat,lon,height,qw,qx,qy,qz", rows)
    cfg = CsvTrajectoryConfig(attitude="quaternion_ned", attitude_columns=["qw", "qx", "qy", "qz"])
    traj = read_csv_trajectory(path, cfg)
    np.testing.assert_allclose([traj.roll[0], traj.pitch[0], traj.heading[0]], rpy, atol=1e-12)


def test_csv_non_numeric_value_names_line_and_column(tmp_path: Path) -> None:
    rows = list(GOOD_ROWS)
    rows[2] = rows[2].replace(",110", ",abc", 1).replace("112", "abc")
    path = _write_csv(tmp_path / "bad.csv", "time,lat,lon,height,roll,pitch,heading", rows)
    with pytest.raises(InputError, match=r"bad\.csv.*line 4.*'height'"):
        read_csv_trajectory(path, CsvTrajectoryConfig())


def test_csv_nan_is_refused(tmp_path: Path) -> None:
    rows = list(GOOD_ROWS)
    rows[3] = rows[3].replace(",1.0,", ",nan,")
    path = _write_csv(tmp_path / "nan.csv", "time,lat,lon,height,roll,pitch,heading", rows)
    with pytest.raises(InputError, match=r"nan\.csv.*record 3.*'roll'"):
        read_csv_trajectory(path, CsvTrajectoryConfig())


def test_csv_non_increasing_time_names_the_record(tmp_path: Path) -> None:
    rows = list(GOOD_ROWS)
    rows[3] = rows[3].replace("100.03", "100.01", 1)
    path = _write_csv(tmp_path / "back.csv", "time,lat,lon,height,roll,pitch,heading", rows)
    with pytest.raises(InputError, match=r"back\.csv.*record 3 \(line 5"):
        read_csv_trajectory(path, CsvTrajectoryConfig())


def test_csv_local_positions_are_refused(tmp_path: Path) -> None:
    path = _write_csv(tmp_path / "t.csv", "time,lat,lon,height,roll,pitch,heading", GOOD_ROWS)
    with pytest.raises(ConfigError, match="local"):
        read_csv_trajectory(path, CsvTrajectoryConfig(position="local"))


# ------------------------------------------------------------- implausible and short files


def test_an_sbet_of_one_record_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "one.out"
    _sbet_records()[:1].tofile(path)
    with pytest.raises(InputError, match=r"one\.out: holds 1 record\(s\); a trajectory needs"):
        read_sbet(path)


@pytest.mark.parametrize(("column", "value", "what"), [
    (3, 1e30, "ellipsoidal height"),  # a flipped exponent bit
    (7, 40.0, "roll of 40 rad"),
    (1, 0.66, "m from the one before"),  # a jump of ~7 km in 5 ms
])
def test_an_implausible_sbet_record_is_named(tmp_path: Path, column: int, value: float,
                                             what: str) -> None:
    rec = _sbet_records()
    rec[42, column] = value
    path = tmp_path / "odd.out"
    rec.tofile(path)
    with pytest.raises(InputError, match=rf"odd\.out: record 42 .*{what}"):
        read_sbet(path)


def test_an_smrmsg_that_does_not_cover_the_runs_is_named(tmp_path: Path) -> None:
    t = 400825.0 + np.arange(10.0)
    acc = TrajectoryAccuracy(t, np.full((10, 3), 0.02), np.full((10, 3), 0.005),
                             np.full((10, 3), 1e-4), source=str(tmp_path / "smrmsg.out"))
    pos, _ = acc.at(np.array([t[0] - 0.5, t[-1] + 0.5]))  # held just beyond its ends
    np.testing.assert_array_equal(pos, 0.02)
    with pytest.raises(InputError, match=r"smrmsg\.out: the accuracy file covers .* but the "
                                         r"runs need .*; use the smrmsg of this trajectory"):
        acc.at(np.array([t[0], t[-1] + 60.0]))


def test_csv_with_a_byte_order_mark_and_quotes_reads(tmp_path: Path) -> None:
    rows = [f'"{r.split(",", 1)[0]}",{r.split(",", 1)[1]}' for r in GOOD_ROWS]
    path = _write_csv(tmp_path / "t.csv", "\ufefftime,lat,lon,height,roll,pitch,heading", rows)
    traj = read_csv_trajectory(path, CsvTrajectoryConfig())
    np.testing.assert_allclose(traj.time, 100 + 0.01 * np.arange(5))


def test_csv_with_another_delimiter_says_which(tmp_path: Path) -> None:
    path = _write_csv(tmp_path / "semi.csv", "time;lat;lon;height;roll;pitch;heading",
                      [r.replace(",", ";") for r in GOOD_ROWS])
    with pytest.raises(InputError, match=r"semi\.csv: .*set \[trajectory.csv\] delimiter = ';'"):
        read_csv_trajectory(path, CsvTrajectoryConfig())


def test_csv_numbers_numpy_cannot_read_are_named(tmp_path: Path) -> None:
    rows = list(GOOD_ROWS)
    rows[1] = rows[1].replace("100.01", "100_01", 1)
    path = _write_csv(tmp_path / "u.csv", "time,lat,lon,height,roll,pitch,heading", rows)
    with pytest.raises(InputError, match=r"u\.csv: line 3, column 'time': '100_01' is not a"):
        read_csv_trajectory(path, CsvTrajectoryConfig())


def test_an_implausible_smrmsg_rms_is_named(tmp_path: Path) -> None:
    t = 400825.0 + np.arange(10.0)
    acc = TrajectoryAccuracy(t, np.full((10, 3), 0.02), np.full((10, 3), 0.005),
                             np.full((10, 3), 1e-4))
    acc.position_rms[4, 1] = 1e300  # a flipped exponent bit: squared, it overflows the priors
    write_smrmsg(tmp_path / "odd.out", acc)
    with pytest.raises(InputError, match=r"odd\.out: record 4 has a position rms of 1e\+300"):
        read_smrmsg(tmp_path / "odd.out")
