"""scripts/bench_spinning.py: each MISS follows from its figure against issue 10's targets, and the
table prints every drive and mode (the drives themselves run in `make bench`, not here)."""

from __future__ import annotations

import copy
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(ROOT / "scripts"))
    spec = importlib.util.spec_from_file_location("bench_spinning",
                                                  ROOT / "scripts" / "bench_spinning.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


GOOD = {  # the spinning demo as measured on d627802
    "rotation_error_mdeg": [-1.7, -1.1, 5.7], "rotation_sigma_mdeg": [3.9, 4.0, 13.3],
    "hand_eye_rotation_error_mdeg": [40.0, -150.0, 875.0],
    "lever_arm_error_mm": [-4.4, -0.5, 64.0], "lever_arm_sigma_mm": [6.5, 7.3, 47.5],
    "clock_error_ms": -0.24, "clock_sigma_ms": 0.20, "good_rms_m": [0.0344, 0.0131],
    "outage_rms_m": [None, None], "odometry_factors": 0, "wall_s": 41.0, "peak_rss_mb": 1270.0,
}


@pytest.mark.parametrize("key, index, value, miss", [
    ("rotation_error_mdeg", 0, 10.5, "rotation"),       # beyond 10 mdeg
    ("rotation_sigma_mdeg", 2, 1.5, "rotation"),        # within 10 mdeg but beyond 3 sigma
    ("hand_eye_rotation_error_mdeg", 2, 50.0, "yaw vs hand-eye"),
    ("lever_arm_error_mm", 0, -9.4, "lever arm"),
    ("clock_error_ms", None, 0.6, "clock"),
])
def test_each_miss_follows_from_its_figure(bench, key, index, value, miss):
    assert bench.verdicts(GOOD) == []
    bad = copy.deepcopy(GOOD)
    if index is None:
        bad[key] = value
    else:
        bad[key][index] = value
    assert bench.verdicts(bad) == [miss]


def test_the_height_of_the_lever_arm_is_not_a_target(bench):
    tall = copy.deepcopy(GOOD)
    tall["lever_arm_error_mm"][2] = 120.0
    assert bench.verdicts(tall) == []


def test_the_table_has_a_row_per_drive_and_mode(bench):
    doc = {"meta": {"date": "today", "machine": "x86_64, 2 cores", "commit": "abc"},
           "drives": {"demo": {"simulate": {"scans": 387, "points": 3.83e6},
                               "calibrate": {"weak": GOOD}},
                      "outage_s12": {"simulate": {"scans": 387, "points": 3.88e6},
                                     "calibrate": {"weak": {**GOOD, "outage_rms_m": [0.566, 0.028]},
                                                   "off": {"error": "boom\nSolverError: x",
                                                           "wall_s": 1.0}}}}}
    text = bench.markdown(doc)
    rows = [line for line in text.splitlines() if line.startswith("| demo") or
            line.startswith("| outage")]
    assert len(rows) == 3
    assert "56.6 -> 2.8" in rows[1] and rows[1].endswith("| PASS |")
    assert "SolverError: x" in rows[2] and rows[2].endswith("FAIL |")
