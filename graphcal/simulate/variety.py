"""Randomised drives: a varied but valid simulation config from a seed.

:func:`random_drive_config` draws a street and a survey of it, so that the estimator can be
tested on streets, speeds, boresights, navigation error processes and smrmsg lies it was not
tuned on. What is drawn (uniformly unless said otherwise):

- street: azimuth 0-360 deg, length 120-200 m, facade setbacks (nearest 7-12 m, farthest 3-8 m
  beyond), buildings on the left or on both sides (every run of the protocol looks at the left
  side), grade +-3 %, cross-slope +-2 %, trees, cars and poles per 100 m;
- drive: speed 5-12 m/s, suspension sway 0.05-0.3 deg in roll and in pitch, wander angle
  +-30 deg;
- scanner: true boresight up to +-1.5 deg per angle (nominal zero); the line rate is chosen so
  that the drive has 1.7-2.3 M points (the scan of the demo's street at its settings);
- navigation: the error model (any of :data:`ERROR_MODELS`), the smrmsg scale (0.67, 1 or 1.7)
  and, for half the seeds, 1-3 weak-GNSS segments in distinct runs (position sigma 0.1-0.3 m);
- six runs at frame angles 90/270/120/300/60/240 deg in alternating directions (the seed
  paper's protocol, as in configs/demo.toml).

Every value is drawn whatever the overrides, in a fixed order, so that an override changes only
its own key (and the line rate, which follows speed and street length unless it is overridden
itself).
"""

from __future__ import annotations

import copy
from typing import get_args

import numpy as np

from graphcal.simulate.config import NavigationConfig, SimulationConfig, parse_simulation_config

ERROR_MODELS: tuple[str, ...] = get_args(NavigationConfig.model_fields["error_model"].annotation)
SMRMSG_SCALES = (0.67, 1.0, 1.7)
PROTOCOL = ((90.0, "forward"), (270.0, "reverse"), (120.0, "forward"), (300.0, "reverse"),
            (60.0, "forward"), (240.0, "reverse"))

# Points of one scan line hitting something at the demo's scanner settings (0.3 deg steps from
# -40 to 60 deg, buildings on one side): 2.3 M points from 6 runs of 18 s at 100 lines/s.
_HITS_PER_LINE = 213.0


def random_drive_config(seed: int, **overrides: dict) -> SimulationConfig:
    """A randomised six-run drive (see the module docstring for what is drawn).

    Parameters
    ----------
    seed : draws the config, and is the config's own seed (world, errors, range noise).
    **overrides : config sections merged over what is drawn, key by key, e.g.
        ``navigation={"error_model": "sinusoids"}``, ``drive={"speed_mps": 5.0}``; a list
        (``weak_gnss``, ``runs``) replaces the drawn one.

    Returns
    -------
    SimulationConfig
        Validated; the same seed and overrides give the same config.
    """
    rng = np.random.default_rng([seed, 0x76617269])
    length = rng.uniform(120.0, 200.0)
    setback = rng.uniform(7.0, 12.0)
    setback_far = setback + rng.uniform(3.0, 8.0)
    world = {
        "street_length_m": round(length, 1),
        "building_sides": str(rng.choice(["left", "both"])),
        "setback_m": [round(setback, 2), round(setback_far, 2)],
        "grade": round(rng.uniform(-0.03, 0.03), 4),
        "cross_slope": round(rng.uniform(-0.02, 0.02), 4),
        "trees_per_100m": round(rng.uniform(0.0, 10.0), 1),
        "cars_per_100m": round(rng.uniform(0.0, 8.0), 1),
        "poles_per_100m": round(rng.uniform(0.0, 6.0), 1),
    }
    drive = {
        "speed_mps": round(rng.uniform(5.0, 12.0), 2),
        "suspension_deg": [round(x, 3) for x in rng.uniform(0.05, 0.3, 2)],
        "wander_angle_deg": round(rng.uniform(-30.0, 30.0), 2),
    }
    boresight = [round(x, 4) for x in rng.uniform(-1.5, 1.5, 3)]
    target_points = rng.uniform(1.7e6, 2.3e6)
    navigation: dict = {
        "error_model": str(rng.choice(ERROR_MODELS)),
        "smrmsg_scale": float(rng.choice(SMRMSG_SCALES)),
        "weak_gnss": [],
    }
    n_weak = int(rng.integers(1, 4)) if rng.uniform() < 0.5 else 0
    weak_runs = rng.choice(len(PROTOCOL), 3, replace=False) + 1
    for run in weak_runs[:n_weak]:
        start = rng.uniform(0.1, 0.5)
        sigma = rng.uniform(0.1, 0.3)
        navigation["weak_gnss"].append({
            "run": int(run), "start_fraction": round(start, 3),
            "end_fraction": round(start + rng.uniform(0.25, 0.45), 3), "ramp_s": 2.5,
            "position_sigma_m": [round(sigma, 3), round(sigma, 3), round(1.3 * sigma, 3)],
            "attitude_sigma_deg": [0.01, 0.01, 0.03],
        })
    data = {
        "seed": seed,
        "site": {"street_azimuth_deg": round(rng.uniform(0.0, 360.0), 2)},
        "world": world,
        "drive": drive,
        "navigation": navigation,
        "scanner": {"true_boresight_rpy_deg": boresight,
                    "nominal_boresight_rpy_deg": [0.0, 0.0, 0.0]},
        "runs": [{"direction": d, "frame_angle_deg": a} for a, d in PROTOCOL],
    }
    merged = _merge(data, overrides)
    if "line_rate_hz" not in overrides.get("scanner", {}):
        run_s = merged["world"]["street_length_m"] / merged["drive"]["speed_mps"]
        rate = target_points / (len(merged["runs"]) * run_s * _HITS_PER_LINE)
        merged["scanner"]["line_rate_hz"] = round(rate, 1)
    return parse_simulation_config(merged, source=f"random drive config (seed {seed})")


def _merge(base: dict, overrides: dict) -> dict:
    """``base`` with ``overrides`` merged in: dicts key by key, anything else replaced."""
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out
