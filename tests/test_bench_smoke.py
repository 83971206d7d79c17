"""scripts/bench.py --quick --only quick: what the benchmark promises, on its smallest real case.

The case is a simulated 40 m street (4 runs, weak GNSS in run 2, true boresight 0.05 / -0.03 /
0.12 deg against a nominal of zero) with every method run on it (about 25 s; the 80 m street of
the scaling target is left out, its verdict is checked on figures fed to the verdict function). Checked: the joint recovers the known boresight within stated tolerances and
beats boresight-only under weak GNSS; the truth-based evaluation tells good clouds from bad ones;
every PASS/MISS verdict follows from its measured figure and flips when the figure is wrong. No
timing assertions on the real run: the machine is shared; the timing verdicts are checked on
figures fed to the verdict function.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from graphcal.adjustment import ITERATION_PARTS

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "scripts" / "bench.py"
NAMES = ("quick", "quick_long", "quick", "quick")  # small, large, weak, micro_from in --quick
# joint, measured: -0.0014 / +0.0021 / +0.0557 deg (sigma 0.003 / 0.005 / 0.019); on the 80 m
# street -0.0004 / +0.0098 / +0.0203 (sigma 0.002 / 0.004 / 0.043). Each tolerance is at most
# two thirds of the 0.05 / 0.03 / 0.12 deg the solve starts away from the truth.
TOLERANCE_DEG = np.array([0.015, 0.015, 0.08])
SIGMA_RATIO = 3.5  # and the error inside 3.5 reported sigmas (measured at most 2.9)


def finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def load_bench():
    spec = importlib.util.spec_from_file_location("graphcal_bench", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run([sys.executable, str(BENCH), "--quick", "--only", "quick", "--out",
                           str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "results.md").is_file()
    assert "## Targets" in proc.stdout
    return json.loads((out / "results.json").read_text())


def test_top_level_keys(results):
    assert {"meta", "scenarios", "scaling", "targets"} <= set(results)
    assert results["meta"]["quick"] is True
    assert set(results["scenarios"]) == {"quick"}


def test_joint_recovers_the_known_boresight(results):
    truth = np.array([0.05, -0.03, 0.12])  # bench.QUICK_TOML's true boresight
    joint = results["scenarios"]["quick"]["methods"]["joint"]
    assert "error" not in joint, joint.get("error")
    np.testing.assert_allclose(joint["boresight_true_deg"], truth)
    err = np.subtract(joint["boresight_deg"], truth)
    np.testing.assert_allclose(joint["boresight_error_deg"], err, atol=1e-9)
    sigma = np.asarray(joint["boresight_sigma_deg"])
    print("joint error [deg]", np.round(err, 4), "sigma", np.round(sigma, 4))
    assert np.all(np.abs(err) <= TOLERANCE_DEG), err
    assert np.all(np.abs(err) <= SIGMA_RATIO * sigma), (err, sigma)
    # under weak GNSS the seed's boresight-only is bent by the bad stretch; the joint is not
    methods = results["scenarios"]["quick"]["methods"]
    ej = np.abs(methods["joint"]["boresight_error_deg"])
    eb = np.abs(methods["boresight-only"]["boresight_error_deg"])
    assert np.all(ej[:2] < eb[:2]), (ej, eb)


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
        assert m["residual_std_after_m"] < 0.5 * m["residual_std_before_m"], mode


def test_truth_evaluation_tells_good_clouds_from_bad(results):
    methods = results["scenarios"]["quick"]["methods"]
    ev = {mode: methods[mode]["evaluation"] for mode in
          ("truth", "before", "icp", "strip", "joint", "boresight-only")}
    for mode, e in ev.items():
        assert e["discrepancy_pairs"] > 100, mode
        for key in ("discrepancy_rms_m", "discrepancy_robust_m", "point_rms_m"):
            assert finite(e[key]), (mode, key)
    # the true clouds agree to the noise (measured 0.7 mm); as exported they do not (160 mm)
    assert ev["truth"]["discrepancy_rms_m"] < 0.002
    assert ev["before"]["discrepancy_rms_m"] > 20 * ev["truth"]["discrepancy_rms_m"]
    # two computations agree: the exported points are off by about the navigation error
    # (point error from the truth clouds; trajectory error from compare_to_truth)
    before, joint = ev["before"], methods["joint"]
    assert before["point_rms_weak_m"] == pytest.approx(joint["weak_rms_before_m"], rel=0.3)
    assert before["point_rms_good_m"] == pytest.approx(joint["good_rms_before_m"], rel=0.3)
    # with the true boresight held, strip mode mends the weak run (measured 42 -> 7 cm)
    assert ev["strip"]["point_rms_weak_m"] < 0.5 * before["point_rms_weak_m"]
    assert ev["strip"]["discrepancy_robust_m"] < 0.2 * before["discrepancy_robust_m"]
    icp = methods["icp"]
    assert finite(icp["runtime_s"]) and finite(icp["icp_only_s"])
    assert len(icp["translation_m"]) == icp["n_runs"] == 4


def test_micro_benchmarks_and_targets(results):
    micro = results["scenarios"]["quick"]["micro"]
    for key in ("read_ungeoreference_points_per_s", "extract_patches_points_per_s",
                "iteration_median_s", "peak_rss_mb"):
        assert finite(micro[key]), key
    assert results["scaling"] is None  # the 80 m street is not run here
    # the stored verdicts are those of the verdict function on the stored figures
    again = load_bench().summarise(results["scenarios"], *NAMES)["targets"]
    assert [(t["name"], t["pass"]) for t in again] == \
        [(t["name"], t["pass"]) for t in results["targets"]]
    assert len(results["targets"]) == 6
    rules = {"reading": lambda m, t: m >= t, "patch extraction": lambda m, t: m >= t,
             "outer iteration (association": lambda m, t: m <= t,
             "outer iteration with the noise model": lambda m, t: m <= t,
             "runtime growth": lambda m, t: m <= t, "strip discrepancy": lambda m, t: m <= t}
    # the parts of every joint iteration are measured, and add up to at most its runtime
    joint = [(sp, s) for sp, st, s in zip(micro["iteration_split_s"], micro["iteration_stage"],
                                          micro["iteration_s"]) if st != "boresight"]
    assert joint and all(set(sp) == set(ITERATION_PARTS) for sp, _ in joint)
    assert all(0 < sum(sp.values()) <= s for sp, s in joint)
    for t, (name, rule) in zip(results["targets"], rules.items()):
        assert t["name"].startswith(name)
        if name == "runtime growth":
            assert t["measured"] is None and t["pass"] is False, t  # not measured is a MISS
            continue
        assert finite(t["measured"]) and finite(t["threshold"]), t
        assert t["pass"] is rule(t["measured"], t["threshold"]), t

def verdict(scenarios: dict, name: str) -> bool:
    targets = load_bench().summarise(scenarios, *NAMES)["targets"]
    return next(t["pass"] for t in targets if t["name"].startswith(name))


@pytest.mark.parametrize("name, edit, expected", [
    ("reading", lambda s: s["quick"]["micro"].update(read_ungeoreference_points_per_s=2e6), True),
    ("reading", lambda s: s["quick"]["micro"].update(read_ungeoreference_points_per_s=5e5), False),
    ("patch extraction", lambda s: s["quick"]["micro"].update(extract_patches_points_per_s=3e6),
     True),
    ("patch extraction", lambda s: s["quick"]["micro"].update(extract_patches_points_per_s=9e5),
     False),
    ("outer iteration (association", lambda s: set_split(s, association=0.5), True),
    ("outer iteration (association", lambda s: set_split(s, association=0.8), False),
    ("outer iteration with the noise model", lambda s: set_split(s, correlation_time=0.1), True),
    ("outer iteration with the noise model", lambda s: set_split(s, correlation_time=0.5),
     False),
    ("runtime growth", lambda s: scale_long_runtime(s, 0.9), True),
    ("runtime growth", lambda s: scale_long_runtime(s, 1.2), False),
    ("strip discrepancy", lambda s: set_joint_discrepancy(s, 0.4), True),
    ("strip discrepancy", lambda s: set_joint_discrepancy(s, 0.6), False),
    ("strip discrepancy", lambda s: s["quick"]["methods"]["joint"].pop("evaluation"), False),
])
def test_verdict_flips_with_the_figure(results, name, edit, expected):
    scenarios = copy.deepcopy(results["scenarios"])
    edit(scenarios)
    assert verdict(scenarios, name) is expected


def set_split(scenarios: dict, **seconds: float) -> None:
    """A boresight iteration (not counted) and two joint ones of 0.8 s (0.5 s association,
    factors and solve), the second with ``seconds`` instead."""
    parts = dict.fromkeys(ITERATION_PARTS, 0.2) | {"factors": 0.1, "variance_components": 0.1}
    micro = scenarios["quick"]["micro"]
    micro["iteration_stage"] = ["boresight", "joint", "joint"]
    micro["iteration_split_s"] = [dict(parts, association=5.0), parts, parts | seconds]


def scale_long_runtime(scenarios: dict, per_point: float) -> None:
    """A long street whose joint takes ``per_point`` x the short one's runtime per point."""
    a = scenarios["quick"]["methods"]["joint"]
    b = dict(a, n_points=2 * a["n_points"], runtime_s=per_point * 2 * a["runtime_s"])
    scenarios["quick_long"] = {"methods": {"joint": b}}


def set_joint_discrepancy(scenarios: dict, ratio: float) -> None:
    """Make the joint's strip discrepancy ``ratio`` x the rigid ICP's."""
    methods = scenarios["quick"]["methods"]
    methods["joint"]["evaluation"]["discrepancy_rms_m"] = \
        ratio * methods["icp"]["evaluation"]["discrepancy_rms_m"]
