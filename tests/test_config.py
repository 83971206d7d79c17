"""The project file: every problem of a file reported at once, in one line that names the file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from graphcal.config import load_project
from graphcal.errors import ConfigError

SCANNER = '[[scanner]]\nname = "VZ-400"\nlever_arm_m = [0.2, 0.0, -0.2]\nruns = ["run_1.las"]\n'
VALID = '[trajectory]\npath = "sbet.out"\n\n' + SCANNER


def problem(tmp_path: Path, text: str, overrides: dict | None = None) -> str:
    """The message of the ConfigError that loading ``text`` as a project raises."""
    path = tmp_path / "project.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_project(path, overrides)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}:"), message
    return message


def test_a_valid_project_loads(tmp_path: Path) -> None:
    (tmp_path / "project.toml").write_text(VALID)
    project = load_project(tmp_path / "project.toml")
    assert project.config.scanner[0].lever_arm_m == [0.2, 0.0, -0.2]
    assert project.resolve("run_1.las") == tmp_path.resolve() / "run_1.las"


def test_a_typo_is_an_unknown_key_with_its_probable_meaning(tmp_path: Path) -> None:
    message = problem(tmp_path, VALID.replace("lever_arm_m", "lever_arm_mm"))
    assert "unknown key scanner[0].lever_arm_mm (did you mean lever_arm_m?)" in message
    assert "missing" not in message  # the suggestion already explains the absent lever_arm_m


def test_an_unknown_section_names_the_probable_one(tmp_path: Path) -> None:
    message = problem(tmp_path, VALID + '\n[solvr]\nmode = "joint"\n')
    assert "[solvr]: unknown section; did you mean [solver]?" in message


def test_an_unknown_key_without_a_close_match_points_to_the_key_list(tmp_path: Path) -> None:
    message = problem(tmp_path, VALID.replace("[trajectory]", "[trajectory]\nbogus = 1"))
    assert "unknown key trajectory.bogus" in message and "graphcal config" in message
    assert "did you mean" not in message


def test_every_problem_of_the_file_is_reported_at_once(tmp_path: Path) -> None:
    text = ('[trajectory]\npth = "sbet.out"\ngap_factor = 0.5\n\n[frame]\norigin_lat_deg = nan\n\n'
            '[[scanner]]\nname = ""\nlever_arm_m = [0.2, 0.0]\nruns = []\n'
            'rotation = [[1, 0, 0], [0, 1, 0], [0, 0, 1.5]]\n')
    message = problem(tmp_path, text)
    parts = message.split(": ", 1)[1].split("; ")
    expected = ["unknown key trajectory.pth (did you mean path?)", "trajectory.gap_factor",
                "frame.origin_lat_deg", "scanner[0].name", "scanner[0].lever_arm_m",
                "scanner[0].runs", "scanner[0].rotation: must be orthonormal"]
    for key in expected:
        assert sum(p.startswith(key) for p in parts) == 1, (key, message)
    assert len(parts) == len(expected), message


def test_missing_sections_and_keys_are_named(tmp_path: Path) -> None:
    assert problem(tmp_path, "").endswith("missing section [trajectory]; missing section [[scanner]]")
    message = problem(tmp_path, SCANNER + '\n[trajectory]\naccuracy = "smrmsg.out"\n')
    assert message.endswith("missing key trajectory.path")


def test_a_scanner_written_as_a_table_asks_for_an_array_of_tables(tmp_path: Path) -> None:
    message = problem(tmp_path, VALID.replace("[[scanner]]", "[scanner]"))
    assert "[[scanner]]" in message


def test_nan_and_infinity_are_refused_everywhere(tmp_path: Path) -> None:
    message = problem(tmp_path, VALID.replace("[0.2, 0.0, -0.2]", "[0.2, inf, nan]"))
    assert "scanner[0].lever_arm_m[1]" in message and "scanner[0].lever_arm_m[2]" in message


@pytest.mark.parametrize(("text", "line", "column"), [
    (VALID.replace('path = "sbet.out"', "path sbet.out"), 2, 6),
    (VALID + "\n[trajectory]\n", 9, 12),  # declared twice, on line 9
    ('[trajectory]\npath = "sbet.out', 2, 17),  # the string never ends
])
def test_a_syntax_error_names_line_and_column(tmp_path: Path, text: str, line: int,
                                              column: int) -> None:
    message = problem(tmp_path, text)
    assert message.startswith(f"{tmp_path / 'project.toml'}:{line}:{column}: not valid TOML")


def test_a_binary_file_is_not_a_project(tmp_path: Path) -> None:
    path = tmp_path / "project.toml"
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match="not a text"):
        load_project(path)


def test_an_override_of_a_section_that_is_no_table_is_a_config_error(tmp_path: Path) -> None:
    message = problem(tmp_path, "solver = 3\n" + VALID, {"solver": {"mode": "joint"}})
    assert "solver: must be a table (got 3)" in message


def test_section_names_reach_the_terminal_literally(tmp_path: Path) -> None:
    """Through the real entry point: rich must not read "[frame]" in a message as markup."""
    path = tmp_path / "project.toml"
    path.write_text(VALID + '\n[frme]\ncrs = "EPSG:32633"\n')
    out = subprocess.run([sys.executable, "-m", "graphcal.cli", "check", str(path)],
                         capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 1
    assert out.stderr.splitlines() == [
        f"error: {path}: [frme]: unknown section; did you mean [frame]?"], out.stderr


def test_graphcal_config_prints_section_names_literally() -> None:
    from typer.testing import CliRunner

    from graphcal.cli import app

    result = CliRunner().invoke(app, ["config"])
    assert result.exit_code == 0
    assert "[[scanner]].lever_arm_m" in result.stdout
    assert "without it the [solver] default" in result.stdout
