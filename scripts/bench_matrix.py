"""A matrix of randomised drives: graphcal joint calibration against error processes, priors and
streets that are not the estimator's own model, with PASS/FAIL per drive.

    .venv/bin/python scripts/bench_matrix.py              # 14 cases x 3 seeds -> bench/matrix.json, .md
    .venv/bin/python scripts/bench_matrix.py --only weak_sinusoids perfect_a  # merged in
    .venv/bin/python scripts/bench_matrix.py --quick      # two short drives -> bench/matrix_quick.*
    .venv/bin/python scripts/bench_matrix.py --oracle     # told the truth -> bench/matrix_oracle.*
    .venv/bin/python scripts/bench_matrix.py --mode boresight-only  # the seed's method on the
                                                          # same drives -> bench/matrix_boresight-only.*

Each case is :func:`graphcal.simulate.variety.random_drive_config` of its seed with the
overrides that make the case (:data:`CASES`); everything not named by the case is drawn (street,
speed, boresight up to 1.5 deg, sway, wander) and the navigation is good GNSS, second-order
Gauss-Markov errors and an honest smrmsg unless the case says otherwise. A drive is simulated
into bench/out/matrix/<case>/ (reused while its config and graphcal/simulate/*.py are
unchanged) and calibrated with ``calibrate(load_project(...), "joint")``, each step in its own
child process so that the peak RSS is that drive's (``os.wait4``'s rusage of the child).

Targets per drive (all must hold for PASS):

- boresight within 0.005 / 0.005 / 0.02 deg (roll / pitch / yaw) of the truth, and
  |error| <= 3 sigma for each angle;
- corrected / navigation trajectory RMS <= 1.0 on every good run, and <= 0.5 over the weak-GNSS
  stretches (not for perfect navigation, where the ratio has no meaning);
- perfect navigation: the corrected trajectory stays within 0.5 cm RMS of the truth;
- the RMS of the last three iterations within 5 % of each other (converged, not oscillating).

``--oracle`` asks whether a perfect noise model would meet the targets. Its twelve drives have
first-order Gauss-Markov navigation errors with an honest smrmsg: the family of the estimator's
own prior chain. Each is calibrated twice, as the matrix does and told the truth (the truth's
correlation time, no variance components of the prior). Where both miss a target on the same
drives, the noise model is not what is missing; the data (the street's geometry, what 1 s nodes
can follow) are.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from bench import clean, code_identity, sha

ROOT = Path(__file__).resolve().parent.parent

BORESIGHT_TOLERANCE_DEG = (0.005, 0.005, 0.02)
MAX_SIGMA_RATIO = 3.0
MAX_GOOD_RUN_RATIO = 1.0
MAX_WEAK_RATIO = 0.5
MAX_PERFECT_DEVIATION_M = 0.005
MAX_LAST_THREE_SPREAD = 0.05

_GOOD = {"weak_gnss": [], "smrmsg_scale": 1.0, "error_model": "gauss_markov_2"}
_WEAK = [{"run": 2, "start_fraction": 0.2, "end_fraction": 0.6, "ramp_s": 2.5,
          "position_sigma_m": [0.2, 0.2, 0.26], "attitude_sigma_deg": [0.01, 0.01, 0.03]},
         {"run": 5, "start_fraction": 0.4, "end_fraction": 0.8, "ramp_s": 2.5,
          "position_sigma_m": [0.15, 0.15, 0.2], "attitude_sigma_deg": [0.01, 0.01, 0.03]}]


def _case(seed: int, what: str, navigation: dict | None = None, **sections: dict) -> dict:
    return {"seed": seed, "what": what,
            "overrides": {"navigation": {**_GOOD, **(navigation or {})}, **sections}}


#: name -> seed, description and overrides of random_drive_config
CASES: dict[str, dict] = {
    "good_gm2": _case(101, "good GNSS, second-order Gauss-Markov (the estimator's model)"),
    "good_gm1": _case(102, "good GNSS, first-order Gauss-Markov",
                      {"error_model": "gauss_markov_1"}),
    "good_sinusoids": _case(103, "good GNSS, sums of sinusoids (6-60 s)",
                            {"error_model": "sinusoids"}),
    "good_random_walk": _case(104, "good GNSS, random-walk stretches",
                              {"error_model": "random_walk"}),
    "smrmsg_optimistic": _case(105, "smrmsg says 0.67 x the true sigma", {"smrmsg_scale": 0.67}),
    "smrmsg_pessimistic": _case(106, "smrmsg says 1.7 x the true sigma", {"smrmsg_scale": 1.7}),
    "weak_sinusoids": _case(107, "weak GNSS in runs 2 and 5, sinusoids",
                            {"error_model": "sinusoids", "weak_gnss": _WEAK}),
    "weak_random_walk": _case(108, "weak GNSS in runs 2 and 5, random-walk stretches",
                              {"error_model": "random_walk", "weak_gnss": _WEAK}),
    "perfect_a": _case(109, "perfect navigation, smrmsg nominal", {"zero_errors": True}),
    "perfect_b": _case(110, "perfect navigation, another street", {"zero_errors": True}),
    "boresight_1p5": _case(111, "boresight 1.5 deg off in every angle",
                           scanner={"true_boresight_rpy_deg": [1.5, -1.5, 1.5]}),
    "slow_5mps": _case(112, "slow: 5 m/s", drive={"speed_mps": 5.0}),
    "fast_12mps": _case(113, "fast: 12 m/s", drive={"speed_mps": 12.0}),
    "heading_x3": _case(114, "heading error 3 x what the smrmsg says", {"heading_factor": 3.0}),
}

def replicated(cases: dict[str, dict], replicates: int) -> dict[str, dict]:
    """Each case, then each again on ``replicates - 1`` other seeds (another street, boresight,
    error realisation; named ``<case>_s<seed>``): fourteen drives say little about a failure
    rate, and a change that moves one drive's yaw by 10 mdeg moves another's the other way."""
    out = dict(cases)
    for k in range(1, replicates):
        for i, (name, case) in enumerate(cases.items()):
            seed = 100 * (k + 1) + i
            out[f"{name}_s{seed}"] = {**case, "seed": seed}
    return out


# --oracle: first-order Gauss-Markov drives, calibrated as usual and told the truth's error model
ORACLE_CASES = {
    f"oracle_gm1_s{seed}": {**_case(seed, "first-order Gauss-Markov, honest smrmsg",
                                    {"error_model": "gauss_markov_1"}), "oracle": True}
    for seed in range(401, 413)
}
ORACLE_SOLVER = {"select_correlation_time": False, "estimate_prior_variance": False}

# --quick: two short drives (a 50 m street, coarse scans), the smoke test
_SHORT = {"world": {"street_length_m": 50.0}, "drive": {"lead_m": 10.0},
          "scanner": {"line_rate_hz": 40.0, "angular_step_deg": 0.6}}
QUICK_CASES = {
    f"quick_{name}": {**CASES[name], "overrides": {
        **CASES[name]["overrides"],
        **{k: {**CASES[name]["overrides"].get(k, {}), **v} for k, v in _SHORT.items()}}}
    for name in ("good_gm2", "perfect_a")
}


def case_config(case: dict):
    from graphcal.simulate.variety import random_drive_config

    return random_drive_config(case["seed"], **case["overrides"])


# ================================================================================ children

def child_simulate(case: dict, out_dir: Path) -> dict:
    from graphcal.simulate import simulate

    t0 = time.perf_counter()
    out = simulate(case_config(case), out_dir)
    return {"n_points": out.n_points, "points_per_run": out.points_per_run,
            "simulate_s": time.perf_counter() - t0}


def told_the_truth(out_dir: Path) -> dict:
    """Project overrides that give the estimator the truth's error model (``--oracle``)."""
    tau = json.loads((out_dir / "truth.json").read_text())["navigation"]["correlation_time_s"]
    return {"solver": {**ORACLE_SOLVER, "correlation_time_s": tau}}


def child_calibrate(out_dir: Path, oracle: bool = False, mode: str = "joint") -> dict:
    from graphcal.config import load_project
    from graphcal.evaluation import compare_to_truth
    from graphcal.pipeline import calibrate

    overrides: dict = {"output": {"rerun": False}, **(told_the_truth(out_dir) if oracle else {})}
    project = load_project(out_dir / "project.toml", overrides)
    t0 = time.perf_counter()
    calib = calibrate(project, mode)
    wall = time.perf_counter() - t0
    res = calib.result
    cmp = compare_to_truth(calib, out_dir / "truth.json")
    (name, sc), = res.scanners.items()
    truth = json.loads((out_dir / "truth.json").read_text())
    rms = [h.rms_m for h in res.history if h.stage == res.history[-1].stage]  # final stage
    return {
        "n_points": res.n_points, "observations": res.observations,
        "boresight_deg": sc.boresight_rpy_deg,
        "boresight_true_deg": truth["scanner"]["true_boresight_rpy_deg"],
        "boresight_error_deg": cmp.boresight_error_deg[name],
        "boresight_sigma_deg": sc.boresight_sigma_deg,
        "formal_sigma_deg": (sc.formal_sigma_deg if sc.formal_sigma_deg is not None
                             else sc.boresight_sigma_deg),
        "error_over_sigma": cmp.sigma_ratio[name],
        "observability": [o.verdict for o in sc.observability],
        "good_rms_before_m": cmp.good_rms_before_m, "good_rms_after_m": cmp.good_rms_after_m,
        "weak_rms_before_m": cmp.weak_rms_before_m, "weak_rms_after_m": cmp.weak_rms_after_m,
        "trajectory_rms_before_m": cmp.trajectory_rms_before_m,
        "trajectory_rms_after_m": cmp.trajectory_rms_after_m,
        "runs": [r._asdict() for r in cmp.runs],
        "iterations": res.iterations, "rms_history_m": rms,  # the final stage's iterations
        "residual_std_before_m": res.residual_std_before_m,
        "residual_std_after_m": res.residual_std_after_m,
        "correlation_time_s": (res.noise_model.correlation_time_s
                               if res.noise_model is not None else None),
        "warnings": res.warnings, "calibrate_s": wall, "code": code_identity(),
    }


def child(args) -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "2")
    case = json.loads(args.case_json)
    out_dir = Path(args.dir)
    data = (child_simulate(case, out_dir) if args.child == "simulate"
            else child_calibrate(out_dir, case.get("oracle", False), case.get("mode", "joint")))
    (out_dir / f"{args.child}{_tag(case)}.json").write_text(json.dumps(clean(data), indent=1))


def _tag(case: dict) -> str:
    """The suffix of a child's files: a mode other than joint keeps the joint's files."""
    mode = case.get("mode", "joint")
    return "" if mode == "joint" else f"_{mode}"


# ================================================================================== parent

def spawn(step: str, case: dict, out_dir: Path) -> dict:
    """Run one child; its JSON plus wall time and peak RSS (from the child's own rusage)."""
    tag = _tag(case) if step == "calibrate" else ""
    log = out_dir / f"{step}{tag}.log"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", step,
           "--case-json", json.dumps(case), "--dir", str(out_dir)]
    t0 = time.perf_counter()
    with log.open("w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = log.read_text().strip().splitlines()[-12:]
        return {"error": "\n".join(tail), "wall_s": wall}
    data = json.loads((out_dir / f"{step}{tag}.json").read_text())
    data.update({"wall_s": wall, "peak_rss_mb": usage.ru_maxrss / 1024.0})
    return data


def run_case(name: str, case: dict, work: Path, calibrate: bool = True) -> dict:
    out_dir = work / name
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = out_dir / "simulation_config.json"
    cfg_text = json.dumps(case_config(case).model_dump(mode="json"), indent=1)
    if not cfg_path.is_file() or cfg_path.read_text() != cfg_text:
        cfg_path.write_text(cfg_text)
    stamp = out_dir / "config.sha256"
    entry: dict = {"what": case["what"], "seed": case["seed"], "dir": str(out_dir)}
    if stamp.is_file() and stamp.read_text() == sha(cfg_path) \
            and (out_dir / "truth.json").is_file():
        entry["simulate"] = {"cached": True}
        print(f"  {name}: simulation reused", flush=True)
    else:
        stamp.unlink(missing_ok=True)
        entry["simulate"] = spawn("simulate", case, out_dir)
        if "error" in entry["simulate"]:
            print(f"  {name}: simulation FAILED\n    {entry['simulate']['error']}", flush=True)
            return entry
        stamp.write_text(sha(cfg_path))
        print(f"  {name}: simulated {entry['simulate']['n_points'] / 1e6:.2f} M points in "
              f"{entry['simulate']['wall_s']:.0f} s", flush=True)
    if not calibrate:
        return entry
    entry["config"] = describe_config(json.loads(cfg_text))
    if case.get("oracle"):  # the matrix's calibration first, then the one told the truth
        default = spawn("calibrate", {**case, "oracle": False}, out_dir)
        entry["default"] = {"calibrate": default, **judge(default, entry["config"])}
    entry["calibrate"] = spawn("calibrate", case, out_dir)
    entry.update(judge(entry["calibrate"], entry["config"]))
    c = entry["calibrate"]
    print(f"  {name}: calibrated in {c.get('wall_s', 0):.0f} s -> "
          f"{'PASS' if entry['pass'] else 'FAIL ' + ', '.join(entry['failed'])}", flush=True)
    return entry


def describe_config(cfg: dict) -> dict:
    nav = cfg["navigation"]
    return {"error_model": nav["error_model"], "smrmsg_scale": nav["smrmsg_scale"],
            "heading_factor": nav["heading_factor"], "zero_errors": nav["zero_errors"],
            "weak_segments": len(nav["weak_gnss"]), "speed_mps": cfg["drive"]["speed_mps"],
            "street_length_m": cfg["world"]["street_length_m"],
            "street_azimuth_deg": cfg["site"]["street_azimuth_deg"],
            "line_rate_hz": cfg["scanner"]["line_rate_hz"],
            "true_boresight_rpy_deg": cfg["scanner"]["true_boresight_rpy_deg"]}


def judge(c: dict, config: dict) -> dict:
    """The derived figures of a drive and its verdict per target."""
    if "error" in c:
        return {"pass": False, "failed": ["calibration failed"], "checks": {}}
    err = np.abs(np.asarray(c["boresight_error_deg"], float))
    ratio = np.asarray(c["error_over_sigma"], float)
    perfect = config["zero_errors"]
    good_ratios = [r["rms_after_m"] / r["rms_before_m"] for r in c["runs"]
                   if r["kind"] == "good" and r["rms_before_m"] > 0]
    weak_ratio = (c["weak_rms_after_m"] / c["weak_rms_before_m"]
                  if c["weak_rms_before_m"] else None)
    rms = c["rms_history_m"][-3:]
    spread = (max(rms) - min(rms)) / min(rms) if rms and min(rms) > 0 else None
    derived = {
        "good_ratio": (c["good_rms_after_m"] / c["good_rms_before_m"]
                       if c["good_rms_before_m"] else None),
        "weak_ratio": weak_ratio,
        "good_run_ratio_max": max(good_ratios) if good_ratios else None,
        "perfect_deviation_cm": 100 * c["trajectory_rms_after_m"] if perfect else None,
        "last_three_spread": spread,
    }
    checks = {
        "boresight": bool(np.all(err <= BORESIGHT_TOLERANCE_DEG)),
        "within 3 sigma": bool(np.all(ratio <= MAX_SIGMA_RATIO)),
        "converged": spread is not None and spread <= MAX_LAST_THREE_SPREAD,
    }
    if perfect:
        checks["perfect stays"] = c["trajectory_rms_after_m"] <= MAX_PERFECT_DEVIATION_M
    else:
        checks["good runs"] = bool(good_ratios) and max(good_ratios) <= MAX_GOOD_RUN_RATIO
        if weak_ratio is not None:
            checks["weak stretches"] = weak_ratio <= MAX_WEAK_RATIO
    failed = [k for k, ok in checks.items() if not ok]
    return {**derived, "checks": checks, "pass": not failed, "failed": failed}


# ================================================================================ rendering

def _f(x, scale: float = 1.0, fmt: str = ".2f") -> str:
    return "-" if x is None else format(x * scale, fmt)


def _cm(before, after, ratio) -> str:
    return "-" if ratio is None else f"{_f(before, 100, '.1f')} -> {_f(after, 100, '.1f')} " \
        f"({ratio:.2f})"


def summary(drives: dict) -> list[str]:
    """Failure counts per target and the spread of the errors over all drives."""
    done = [d for d in drives.values() if "boresight_error_deg" in (d.get("calibrate") or {})]
    if not done:
        return []
    err = 1000 * np.array([d["calibrate"]["boresight_error_deg"] for d in done])
    ratio = np.array([d["calibrate"]["error_over_sigma"] for d in done])
    checks: dict[str, list[int]] = {}
    for d in done:
        for k, ok in d["checks"].items():
            checks.setdefault(k, [0, 0])[0 if ok else 1] += 1
    good = [d["good_run_ratio_max"] for d in done if d.get("good_run_ratio_max") is not None]
    z = [r["z_after"] for d in done for r in d["calibrate"].get("runs", [])
         if r.get("z_after") is not None]
    trajectory = ([] if not z else [
        "", "The corrected trajectory's a-posteriori sigma (smrmsg_adjusted.out) against its "
        "error: RMS of error / sigma east / north / up over the drives' runs "
        + " / ".join(f"{x:.2f}" for x in np.sqrt(np.mean(np.square(z), axis=0)))
        + f" (1 for honest sigmas; {len(z)} runs). After the adjustment the runs share one "
        "error, the block's (what the navigation's errors have in common where the runs meet): "
        "a run whose navigation was better than that comes out worse."])
    return [
        "Failures per target: " + "; ".join(f"{k} {bad} of {ok + bad}"
                                            for k, (ok, bad) in checks.items()) + ".",
        "",
        "Over the drives: RMS error roll / pitch / yaw "
        + " / ".join(f"{x:.1f}" for x in np.sqrt(np.mean(err ** 2, axis=0)))
        + " mdeg (largest |yaw| " + f"{np.abs(err[:, 2]).max():.1f}); RMS of error / sigma "
        + " / ".join(f"{x:.2f}" for x in np.sqrt(np.mean(ratio ** 2, axis=0)))
        + " (1 for honest sigmas); angles beyond 3 sigma "
        + f"{int((ratio > MAX_SIGMA_RATIO).sum())} of {ratio.size}"
        + (f"; worst good run after / before {max(good):.2f}, mean of the drives' worst "
           f"{np.mean(good):.2f}" if good else "") + ".",
        *trajectory,
    ]


def oracle_markdown(doc: dict) -> str:
    """--oracle: per drive, the matrix's calibration against the one told the truth."""
    drives = {k: d for k, d in doc["drives"].items()
              if "boresight_error_deg" in (d.get("calibrate") or {})
              and "boresight_error_deg" in (d.get("default", {}).get("calibrate") or {})}

    def stats(key):
        js = [d if key == "told" else d["default"] for d in drives.values()]
        cs = [j["calibrate"] for j in js]
        err = 1000 * np.abs([c["boresight_error_deg"] for c in cs])
        return (np.sqrt(np.mean(err ** 2, axis=0)),
                (err > 1000 * np.asarray(BORESIGHT_TOLERANCE_DEG)).sum(axis=0),
                sum(not j["checks"].get("good runs", True) for j in js),
                sum(j["pass"] for j in js))

    L = [f"# graphcal drive matrix told the truth (--oracle; {doc['meta']['date']}, "
         f"{doc['meta']['machine']}, commit {doc['meta']['commit']})", "",
         "Twelve drives with first-order Gauss-Markov navigation errors and an honest smrmsg (the "
         "family of the estimator's own prior chain), each calibrated twice: as the matrix does "
         "(the correlation times and the prior's variance components from the data), and told "
         "the truth (the truth's correlation time, no variance components). Targets as in "
         "matrix.md. Script: scripts/bench_matrix.py --oracle.", ""]
    for key, label in (("default", "As the matrix"), ("told", "Told the truth")):
        rms, beyond, good, n_pass = stats(key)
        L.append(f"- **{label}:** {n_pass} of {len(drives)} pass; RMS error roll / pitch / yaw "
                 + " / ".join(f"{x:.1f}" for x in rms) + " mdeg; beyond the tolerance "
                 + " / ".join(str(int(b)) for b in beyond)
                 + f"; a good run worse than the navigation on {good}.")
    L += ["", "| drive | yaw error [mdeg] (sigma): as the matrix | told the truth (formal sigma) "
          "| roll / pitch told [mdeg] | worst good run after / before: matrix / told "
          "| verdict: matrix / told |", "|---|---|---|---|---|---|"]
    for name, d in drives.items():
        c, dc = d["calibrate"], d["default"]["calibrate"]
        L.append(
            f"| {name} | {1000 * dc['boresight_error_deg'][2]:+.1f} "
            f"({1000 * dc['boresight_sigma_deg'][2]:.1f}) | "
            f"{1000 * c['boresight_error_deg'][2]:+.1f} ({1000 * c['boresight_sigma_deg'][2]:.1f}; "
            f"{1000 * c['formal_sigma_deg'][2]:.1f}) | "
            + " / ".join(f"{1000 * e:+.1f}" for e in c["boresight_error_deg"][:2]) + " | "
            f"{_f(d['default']['good_run_ratio_max'])} / {_f(d['good_run_ratio_max'])} | "
            + " / ".join("PASS" if j["pass"] else "FAIL: " + ", ".join(j["failed"])
                         for j in (d["default"], d)) + " |")
    return "\n".join(L) + "\n"


def markdown(doc: dict) -> str:
    drives = doc["drives"]
    n_pass = sum(d.get("pass", False) for d in drives.values())
    mode = doc["meta"].get("mode", "joint")
    what = "" if mode == "joint" else \
        f", {mode} (the seed's method: the navigation held as it is)"
    L = [f"# graphcal drive matrix{what} ({doc['meta']['date']}, {doc['meta']['machine']}, "
         f"commit {doc['meta']['commit']})", "",
         f"**{n_pass} of {len(drives)} drives pass.** Targets: boresight within "
         f"{' / '.join(f'{t:g}' for t in BORESIGHT_TOLERANCE_DEG)} deg and |error| <= "
         f"{MAX_SIGMA_RATIO:g} sigma; corrected / navigation RMS <= {MAX_GOOD_RUN_RATIO:g} on "
         f"every good run and <= {MAX_WEAK_RATIO:g} on weak stretches; perfect navigation within "
         f"{100 * MAX_PERFECT_DEVIATION_M:g} cm; last three iteration RMS within "
         f"{100 * MAX_LAST_THREE_SPREAD:g} %. Cases: scripts/bench_matrix.py.", "",
         *summary(drives), "",
         "| drive | what | points | roll / pitch / yaw error [mdeg] | error / sigma "
         "| observability | good before -> after [cm] (max run ratio) "
         "| weak before -> after [cm] (ratio) | perfect dev. [cm] | iter | last 3 RMS [mm] "
         "| calibrate [s] | RSS [MB] | verdict |",
         "|---|---|---:|---|---|---|---|---|---:|---:|---|---:|---:|---|"]
    for name, d in drives.items():
        c = d.get("calibrate") or {}
        if "boresight_error_deg" not in c:
            err = (c.get("error") or d["simulate"].get("error") or "?").splitlines()[-1]
            L.append(f"| {name} | {d['what']} | | | | | | | | | | | | FAIL: {err[:80]} |")
            continue
        good = _cm(c["good_rms_before_m"], c["good_rms_after_m"], d["good_run_ratio_max"])
        weak = _cm(c["weak_rms_before_m"], c["weak_rms_after_m"], d["weak_ratio"])
        L.append(
            f"| {name} | {d['what']} | {c['n_points'] / 1e6:.2f} M | "
            + " / ".join(f"{1000 * e:+.1f}" for e in c["boresight_error_deg"]) + " | "
            + " / ".join(f"{r:.1f}" for r in c["error_over_sigma"]) + " | "
            + " / ".join(c["observability"]) + " | "
            f"{good} | {weak} | {_f(d['perfect_deviation_cm'])} | "
            f"{c['iterations']} | " + ", ".join(f"{1000 * r:.1f}" for r in c["rms_history_m"][-3:])
            + f" | {c['wall_s']:.0f} | {c['peak_rss_mb']:.0f} | "
            + ("PASS" if d["pass"] else "FAIL: " + ", ".join(d["failed"])) + " |")
    L += ["", "Good / weak: RMS 3D position error of the navigation (before) and of the corrected "
          "trajectory (after) over the runs' shots outside / inside the weak-GNSS windows; max run "
          "ratio: the largest after / before of a run without a weak stretch. Drives (street, "
          "speed, boresight, error process) in matrix.json."]
    L += ["", "## Where the trajectory errors go", "",
          "Per drive, the good run with the largest after / before and every weak run: RMS "
          "position error before -> after [cm] along-track / cross-track / up (of the run's "
          "heading), the corrected trajectory's a-posteriori sigma (3D RMS) and its error / "
          "sigma per axis, and the prior's correlation times as the evidence chose them "
          "(tilt / heading / along / cross / vertical, s).", "",
          "| drive | run | kind | along [cm] | cross [cm] | up [cm] | ratio | sigma after [cm] "
          "| error / sigma E / N / U | correlation times [s] |",
          "|---|---|---|---|---|---|---:|---:|---|---|"]
    for name, d in drives.items():
        c = d.get("calibrate") or {}
        runs = [r for r in c.get("runs", []) if r.get("axes_before_m") and r["rms_before_m"] > 0]
        good = [r for r in runs if r["kind"] == "good"]
        shown = ([max(good, key=lambda r: r["rms_after_m"] / r["rms_before_m"])] if good else [])
        shown += [r for r in runs if r["kind"] == "weak"]
        tau = " / ".join(f"{t:g}" for t in c["correlation_time_s"]) \
            if c.get("correlation_time_s") else "-"
        for r in shown:
            axes = " | ".join(f"{100 * b:.1f} -> {100 * a:.1f}"
                              for b, a in zip(r["axes_before_m"], r["axes_after_m"]))
            sigma = "-" if r.get("sigma_after_m") is None else f"{100 * r['sigma_after_m']:.1f}"
            z = "-" if r.get("z_after") is None else " / ".join(f"{x:.2f}" for x in r["z_after"])
            L.append(f"| {name} | {r['name']} | {r['kind']} | {axes} | "
                     f"{r['rms_after_m'] / r['rms_before_m']:.2f} | {sigma} | {z} | {tau} |")
    return "\n".join(L) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two short drives, the smoke test")
    ap.add_argument("--oracle", action="store_true",
                    help="twelve drives calibrated as usual and told the truth's error model")
    ap.add_argument("--mode", choices=["joint", "boresight-only"], default="joint",
                    help="calibrate the drives in this mode (boresight-only: the seed's method, "
                    "the trajectory held; results to matrix_boresight-only.*)")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these cases "
                    f"(merged into an existing matrix.json): {', '.join(CASES)}")
    ap.add_argument("--replicates", type=int, default=3,
                    help="each case on this many seeds (default 3: 42 drives)")
    ap.add_argument("--jobs", type=int, default=1, help="drives at a time (default 1)")
    ap.add_argument("--simulate-only", action="store_true",
                    help="only simulate the drives (or find them up to date); no results")
    ap.add_argument("--out", default=str(ROOT / "bench"),
                    help="folder of matrix.json/.md; drives go to OUT/out/matrix/<case>/")
    ap.add_argument("--child", choices=["simulate", "calibrate"], help=argparse.SUPPRESS)
    ap.add_argument("--case-json", help=argparse.SUPPRESS)
    ap.add_argument("--dir", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return

    if args.oracle:
        cases = ORACLE_CASES
    else:
        cases = QUICK_CASES if args.quick else replicated(CASES, max(1, args.replicates))
    unknown = sorted(set(args.only or []) - set(cases))
    if unknown:
        ap.error(f"unknown case(s) {', '.join(unknown)}; cases: {', '.join(cases)}")
    if args.mode != "joint" and (args.oracle or args.quick):
        ap.error("--mode is for the matrix itself, not --oracle or --quick")
    selected = {k: {**v, "mode": args.mode} if args.mode != "joint" else v
                for k, v in cases.items() if not args.only or k in args.only}
    out = Path(args.out)
    work = out / "out" / "matrix"
    stem = ("matrix_oracle" if args.oracle else "matrix_quick" if args.quick
            else "matrix" if args.mode == "joint" else f"matrix_{args.mode}")
    # The children share the cores: two drives at a time with two BLAS threads each took twice
    # as long (weak_random_walk_s207: 206 s against 96 with one thread each).
    threads = str(max(1, (os.cpu_count() or 1) // max(1, args.jobs)))
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, threads)
    t0 = time.perf_counter()
    print(f"graphcal drive matrix: {len(selected)} drives -> {work}", flush=True)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {name: pool.submit(run_case, name, case, work, not args.simulate_only)
                   for name, case in selected.items()}
        results = {name: f.result() for name, f in futures.items()}
    if args.simulate_only:
        return
    previous = out / f"{stem}.json"
    drives = {}
    if args.only and previous.is_file():
        drives = json.loads(previous.read_text()).get("drives", {})
    drives.update(results)
    drives = {k: drives[k] for k in cases if k in drives}
    doc = clean({
        "meta": {"date": time.strftime("%Y-%m-%d %H:%M"), "quick": args.quick,
                 "oracle": args.oracle, "mode": args.mode,
                 "machine": f"{os.uname().machine}, {os.cpu_count()} cores",
                 "commit": code_identity()["commit"], "total_s": time.perf_counter() - t0,
                 "targets": {"boresight_deg": BORESIGHT_TOLERANCE_DEG,
                             "sigma_ratio": MAX_SIGMA_RATIO,
                             "good_run_ratio": MAX_GOOD_RUN_RATIO, "weak_ratio": MAX_WEAK_RATIO,
                             "perfect_deviation_m": MAX_PERFECT_DEVIATION_M,
                             "last_three_spread": MAX_LAST_THREE_SPREAD}},
        "drives": drives,
    })
    out.mkdir(parents=True, exist_ok=True)
    previous.write_text(json.dumps(doc, indent=1))
    md = oracle_markdown(doc) if args.oracle else markdown(doc)
    (out / f"{stem}.md").write_text(md)
    n_pass = sum(d.get("pass", False) for d in drives.values())
    print(md)
    print(f"{n_pass} of {len(drives)} drives pass; {time.perf_counter() - t0:.0f} s; wrote "
          f"{previous}, {out / f'{stem}.md'}")


if __name__ == "__main__":
    main()
