"""Smoke test of scripts/bench.py: the --quick matrix runs and writes complete, finite results.

No timing assertions: the machine is shared; the figures are checked for presence and finiteness.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "scripts" / "bench.py"


def finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run([sys.executable, str(BENCH), "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "results.md").is_file()
    assert "## Targets" in proc.stdout
    return json.loads((out / "results.json").read_text())


def test_top_level_keys(results):
    assert {"meta", "scenarios", "scaling", "targets"} <= set(results)
    assert results["meta"]["quick"] is True
    assert set(results["scenarios"]) == {"quick", "quick_long"}


def test_calibration_modes_are_complete_and_finite(results):
    methods = results["scenarios"]["quick"]["methods"]
    assert {"joint", "boresight-only", "strip", "icp", "before", "truth"} <= set(methods)
    for mode in ("joint", "boresight-only", "strip"):
        m = methods[mode]
        assert "error" not in m, m.get("error")
        for key in ("observations", "residual_std_before_m", "residual_std_after_m",
                    "trajectory_rms_before_m", "trajectory_rms_after_m", "good_rms_before_m",
                    "good_rms_after_m", "weak_rms_before_m", "weak_rms_after_m", "runtime_s",
                    "points_per_s", "peak_rss_mb"):
            assert finite(m[key]), (mode, key, m[key])
        for key in ("read", "ungeoreference", "georeference", "patches", "matching", "solve"):
            assert finite(m["timings_s"][key]), (mode, key)
        if mode != "strip":
            assert len(m["boresight_error_deg"]) == 3
            assert all(finite(v) for v in m["boresight_error_deg"] + m["boresight_sigma_deg"])


def test_strip_comparison_is_finite(results):
    methods = results["scenarios"]["quick"]["methods"]
    for mode in ("truth", "before", "icp", "strip", "joint", "boresight-only"):
        e = methods[mode]["evaluation"]
        assert e["discrepancy_pairs"] > 0, mode
        for key in ("discrepancy_rms_m", "discrepancy_robust_m", "point_rms_m"):
            assert finite(e[key]), (mode, key)
    icp = methods["icp"]
    assert finite(icp["runtime_s"]) and finite(icp["icp_only_s"])
    assert len(icp["translation_m"]) == icp["n_runs"]
    assert methods["truth"]["evaluation"]["point_rms_m"] < 1e-6  # truth against itself


def test_micro_benchmarks_and_targets(results):
    micro = results["scenarios"]["quick"]["micro"]
    for key in ("read_ungeoreference_points_per_s", "extract_patches_points_per_s",
                "iteration_median_s", "peak_rss_mb"):
        assert finite(micro[key]), key
    assert results["scaling"] is not None and finite(results["scaling"]["ratio_per_mpoint"])
    targets = results["targets"]
    assert len(targets) == 5
    for t in targets:
        assert finite(t["measured"]), t
        assert finite(t["threshold"]) and isinstance(t["pass"], bool)
