"""Report: protocol text (seed Table 3), calibration.json per CONVENTIONS.md, residuals.png."""

from __future__ import annotations

import io
import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from graphcal.errors import InputError
from graphcal.export import write_result
from graphcal.io.calibration_json import load_result_json, result_json
from graphcal.plots import normal_orientation, plot_cross_section, plot_residuals
from graphcal.protocol import calculation_mode, format_duration, protocol_from_json, protocol_text
from graphcal.result import (
    AngleObservability,
    CalibrationResult,
    IterationStats,
    NoiseModel,
    RunCorrection,
    ScannerResult,
)
from graphcal.sections import SectionPlane
from graphcal.terminal import render_protocol

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def make_result() -> CalibrationResult:
    """A result like the seed's: 471 observations, 14.3 mm after; a VZ-400 and a held scanner."""
    rng = np.random.default_rng(7)
    m = 471
    normals = rng.normal(size=(m, 3))
    normals[: m // 2, 2] *= 0.05  # facades
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    vz = ScannerResult(
        name="VZ-400",
        boresight_rpy_deg=np.array([-0.032, 0.209, -0.868]),
        boresight_sigma_deg=np.array([0.0011, 0.0023, 0.0045]),
        lever_arm_m=np.array([0.209, -0.008, -0.204]),
        lever_arm_sigma_m=np.array([0.002, 0.003, 0.004]),
        nominal_boresight_rpy_deg=np.zeros(3),
        observability=[
            AngleObservability("roll", 0.0011, 1.0, "determined"),
            AngleObservability("pitch", 0.0023, 1.0, "determined"),
            AngleObservability("yaw", 0.0045, 1.0, "weak", "few facades across the drive"),
        ],
    )
    held = ScannerResult(
        name="Q120",
        boresight_rpy_deg=np.array([0.1, 0.0, 0.0]),
        boresight_sigma_deg=np.array([np.nan, np.nan, np.nan]),
        lever_arm_m=np.array([0.5, 0.0, -0.3]),
        estimated=False,
    )
    history = [
        IterationStats(i, 0.05 / (i + 1), 400 + i, {"VZ-400": [-0.03, 0.2, -0.8 - i / 100]}, 1.1, 0.9)  # noqa: E501
        for i in range(7)
    ]
    return CalibrationResult(
        mode="joint",
        optimizer="isam2",
        scanners={"VZ-400": vz, "Q120": held},
        observations=m,
        residual_std_before_m=0.051,
        residual_std_after_m=0.0143,
        sigma0=1.04,
        observation_sigma_m=0.0121,
        iterations=7,
        runtime_s=8.079,
        timings_s={"read": 1.5, "patches": 2.0, "solve": 4.5},
        n_patches=629,
        n_points=1_234_567,
        settings={
            "min_change_m": 0.0001,
            "search_radius_m": 1.0,
            "angle_tolerance_deg": 5.0,
            "max_normal_distance_m": 1.0,
            "max_correspondences": 12000,
            "cell_size_m": 1.0,
            "robust_kernel": "huber",
            "estimate_variance": True,
        },
        residuals_before_m=rng.normal(0.0, 0.051, m),
        residuals_after_m=rng.normal(0.0, 0.0143, m),
        normals=normals,
        history=history,
        corrections=[
            RunCorrection("run_1", np.arange(5.0), np.full((5, 3), 1e-5), np.full((5, 3), 0.01))
        ],
        warnings=["yaw of VZ-400 is weakly determined"],
        noise_model=NoiseModel(0.0144, {"run_1": [1.0, 1.0, 0.81, 0.42, 0.17]}, 0.0011, True,
                               [60.0, 60.0, 60.0, 5.0, 15.0]),
    )


@pytest.fixture
def result() -> CalibrationResult:
    return make_result()


def test_protocol_has_the_seed_table_3_fields_and_numbers(result: CalibrationResult) -> None:
    text = protocol_text(result)
    for label in (
        "Calculation mode:",
        "Calculation time:",
        "Min. change of error [m]:",
        "Voxel cells [m]:",
        "Plane patches:",
        "Candidate search:",
        "Search radius [m]:",
        "Angle tolerance [deg]:",
        "Max. normal dist. [m]:",
        "Max. correspondences:",
        "Number of observations:",
        "Error (Std. deviation) [m]:",
        "Std. deviation of unit weight:",
        "Observation sigma [m]:",
        "Iterations",
        "Lever arm [m]:",
        "Warnings",
    ):
        assert label in text, label
    assert "Adjustment (least square fitting), joint boresight + trajectory, iSAM2" in text
    assert "8 secs, 79 msec" in text
    assert "0.000100" in text
    assert "629" in text and "471" in text
    assert re.search(r"^Plane patches: +629 \(of 1 run\)$", text, re.M)
    assert "same cell + the two neighbours along the normal" in text
    assert "12000 per iteration" in text
    for seed_only in ("Quadtree", "Search active", "search_active"):  # not graphcal's behaviour
        assert seed_only not in text, seed_only
    assert "0.0143" in text and "0.0510" in text
    assert "-0.0320" in text and "+0.2090" in text and "-0.8680" in text
    assert "0.0045" in text  # yaw 1-sigma
    assert "weak" in text and "few facades across the drive" in text
    assert "Scanner Q120 (held, not estimated)" in text
    assert "robust_kernel" in text and "huber" in text  # settings beyond the named ones
    assert "yaw of VZ-400 is weakly determined" in text
    assert "[" not in text.replace("[m]", "").replace("[deg]", "").replace("[s]", "").replace(
        "[%]", "").replace("[cm]", ""
    ), "no rich markup in the plain protocol"


def test_protocol_columns_are_aligned(result: CalibrationResult) -> None:
    lines = protocol_text(result).splitlines()
    value_columns = {line.index(":") for line in lines if line.startswith("Search radius [m]:")}
    labels = ("Calculation mode:", "Search radius [m]:", "Number of observations:")
    start = [len(line) - len(line.split(":", 1)[1].lstrip()) for line in lines
             if line.startswith(labels)]  # fmt: skip
    assert value_columns and len(set(start)) == 1
    header = next(i for i, line in enumerate(lines) if line.strip().startswith("Angle  Value"))
    rows = lines[header + 2 : header + 5]
    assert [r.strip().split()[0] for r in rows] == ["Roll", "Pitch", "Yaw"]
    assert len({len(r.split("  determined")[0]) for r in rows[:2]}) == 1


def test_result_json_has_the_conventions_keys_with_plain_types(result: CalibrationResult) -> None:
    data = result_json(result)
    assert data["mode"] == "joint"
    assert isinstance(data["observations"], int) and data["observations"] == 471
    assert isinstance(data["iterations"], int) and data["iterations"] == 7
    assert isinstance(data["runtime_s"], float)
    assert set(data["residual_std_m"]) == {"before", "after"}
    assert data["residual_std_m"]["after"] == pytest.approx(0.0143)
    vz = data["scanners"]["VZ-400"]
    for key in ("boresight_rpy_deg", "boresight_sigma_deg", "lever_arm_m"):
        assert isinstance(vz[key], list) and len(vz[key]) == 3
        assert all(isinstance(v, float) for v in vz[key])
    assert vz["boresight_rpy_deg"] == pytest.approx([-0.032, 0.209, -0.868])
    assert vz["lever_arm_sigma_m"] == pytest.approx([0.002, 0.003, 0.004])
    assert vz["nominal_boresight_rpy_deg"] == [0.0, 0.0, 0.0]
    assert vz["observability"]["yaw"]["verdict"] == "weak"
    assert data["scanners"]["Q120"]["boresight_sigma_deg"] == [None, None, None]  # NaN -> null
    assert "lever_arm_sigma_m" not in data["scanners"]["Q120"]
    for key in ("optimizer", "sigma0", "observation_sigma_m", "timings_s", "n_patches", "n_points",
                "history", "warnings", "settings", "residual_summary_m"):  # fmt: skip
        assert key in data, key
    assert len(data["history"]) == 7 and isinstance(data["history"][0]["rms_m"], float)
    text = json.dumps(data, allow_nan=False)  # strict JSON: no NaN, no numpy types
    assert json.loads(text) == data


def test_stored_protocol_equals_the_live_one(result: CalibrationResult, tmp_path: Path) -> None:
    paths = write_result(result, tmp_path / "out")
    assert {p.name for p in (tmp_path / "out").iterdir()} == {
        "calibration.json",
        "protocol.txt",
        "residuals.png",
    }
    assert protocol_from_json(load_result_json(paths["result"])) == protocol_text(result)
    assert paths["protocol"].read_text(encoding="utf-8") == protocol_text(result)
    assert load_result_json(tmp_path / "out") == result_json(result)  # a folder works too


def test_protocol_from_minimal_conventions_json() -> None:
    minimal = {
        "mode": "joint",
        "scanners": {"VZ-400": {"boresight_rpy_deg": [-0.032, 0.209, -0.868],
                                "boresight_sigma_deg": [0.001, 0.002, 0.004],
                                "lever_arm_m": [0.209, -0.008, -0.204]}},  # fmt: skip
        "observations": 471,
        "residual_std_m": {"before": 0.051, "after": 0.0143},
        "iterations": 7,
        "runtime_s": 8.1,
    }
    text = protocol_from_json(minimal)
    assert "471" in text and "0.0143" in text and "-0.8680" in text and "8 secs, 100 msec" in text
    assert "Max. correspondences:" in text  # "-" without settings


def test_protocol_of_an_older_result_file_hides_search_active(result: CalibrationResult) -> None:
    data = result_json(result)
    data["settings"]["search_active"] = True  # what graphcal wrote before issue 9
    del data["settings"]["max_correspondences"]
    text = protocol_from_json(data)
    assert "search_active" not in text and "Search active" not in text
    assert "Max. correspondences:" in text and "Voxel cells [m]:" in text


def test_residuals_png_is_valid(result: CalibrationResult, tmp_path: Path) -> None:
    path = tmp_path / "residuals.png"
    plot_residuals(result, path)
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR"
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width == 1200 and height == 500
    assert [p.name for p in tmp_path.iterdir()] == ["residuals.png"]  # no temporary left


def test_residuals_png_without_observations(tmp_path: Path) -> None:
    empty = make_result()
    empty.residuals_before_m = np.zeros(0)
    empty.residuals_after_m = np.zeros(0)
    empty.normals = np.zeros((0, 3))
    plot_residuals(empty, tmp_path / "r.png")
    assert (tmp_path / "r.png").read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize("n_runs", [3, 40])
def test_cross_section_png_of_many_runs_keeps_its_layout(tmp_path: Path, n_runs: int) -> None:
    """A spinning drive's dozens of chunks: no legend that outgrows its axes, so constrained
    layout raises no warning (it collapsed the axes at 40 runs)."""
    rng = np.random.default_rng(2)
    plane = SectionPlane(np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), 1000)
    runs = {f"VLP-16_{i:03d}": np.column_stack([rng.uniform(-0.25, 0.25, 50),
                                                rng.uniform(-10, 10, 50), rng.uniform(0, 8, 50)])
            for i in range(n_runs)}
    runs["VLP-16_empty"] = np.zeros((0, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plot_cross_section(runs, runs, plane, tmp_path / "cross_section.png")
    assert (tmp_path / "cross_section.png").read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize(
    "content",
    ["{not json", "[1, 2]", '{"mode": "joint"}', "", '{"mode": "joint", "scanners": {"a": {}}, '
     '"observations": 1, "residual_std_m": {}, "iterations": 1, "runtime_s": 1}'],  # fmt: skip
)
def test_corrupt_calibration_json_is_an_input_error_naming_the_file(
    tmp_path: Path, content: str
) -> None:
    path = tmp_path / "calibration.json"
    path.write_text(content, encoding="utf-8")
    with pytest.raises(InputError, match="calibration.json") as info:
        load_result_json(path)
    assert "\n" not in str(info.value)


def test_missing_calibration_json_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"calibration\.json"):
        load_result_json(tmp_path)


def test_render_protocol_prints_tables(result: CalibrationResult) -> None:
    buffer = io.StringIO()
    console = Console(file=buffer, width=140, color_system=None)
    render_protocol(result, console)
    out = buffer.getvalue()
    assert "Calculation mode" in out and "VZ-400" in out and "determined" in out
    assert "-0.8680" in out and "warning" in out
    assert "Search radius [m]" in out and "Value [deg]" in out  # brackets are not eaten as markup


def test_helpers() -> None:
    assert format_duration(8.079) == "8 secs, 79 msec"
    assert format_duration(125.5) == "2 min, 5 secs, 500 msec"
    assert calculation_mode("strip", "lm").endswith("Levenberg-Marquardt")
    az, inc = normal_orientation(np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
    assert inc == pytest.approx([0.0, 90.0, 90.0])
    assert np.degrees(az[1:]) == pytest.approx([90.0, 180.0])


def test_protocol_and_json_state_the_estimated_noise_model(result: CalibrationResult) -> None:
    data = result_json(result)
    noise = data["noise_model"]
    assert noise["prior_components"] == ["tilt", "heading", "along", "cross", "vertical"]
    assert noise["prior_scale"] == {"run_1": [1.0, 1.0, 0.81, 0.42, 0.17]}
    assert noise["correlation_time_s"] == [60.0, 60.0, 60.0, 5.0, 15.0]
    assert noise["converged"] is True
    text = protocol_text(result)
    assert "Noise model (variance components estimated from the data)" in text
    assert re.search(r"run_1\s+1\.00\s+1\.00\s+0\.81\s+0\.42\s+0\.17", text)
    assert re.search(r"Correlation time t/h/a/c/v \[s\]:\s+60 / 60 / 60 / 5 / 15", text)
    assert re.search(r"Patch noise predicts \[m\]:\s+0\.0011", text)
    console = Console(file=io.StringIO(), width=120)
    render_protocol(result, console)
    assert "0.42 - 0.42" in console.file.getvalue()
