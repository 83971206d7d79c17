"""Observability verdicts: which boresight angles the data determined, which are weak, and why.

An angle is "not determined" when its posterior sigma is above NOT_DETERMINED_RATIO of its prior
(the data add little), "weak" when it is above WEAK_SIGMA_DEG, or above WEAK_INFLATED_SIGMA_DEG
while the trajectory unknowns inflate it more than WEAK_INFLATION times (it trades with them).
With the trajectory held (boresight-only) the sigma includes what the navigation's stated errors
move the boresight by, and a weak angle says so.
Roll is never determined when every run drives the same way (the seed's protocol needs opposite
directions): a geometry rule on top of the covariance, which is formal there, and the reported
sigma is then the prior's. The covariance does not see the degeneracy: a roll about the track
turns every run alike, and what separates it from the trajectory is second order (the body's
sway tilts the axis a little, run by run); on configs/degenerate.toml it said 0.011 deg where
the roll came out 0.052 deg off.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from graphcal.model import RunGeometry
from graphcal.result import ANGLES, AngleObservability

Array = NDArray[np.float64]

NOT_DETERMINED_RATIO = 0.5
WEAK_SIGMA_DEG = 0.01
WEAK_INFLATION = 30.0
WEAK_INFLATED_SIGMA_DEG = 0.005


def observability(sigma_deg: Array, cond_sigma_deg: Array, prior_deg: float, mode: str,
                  spinning: bool = False) -> list[AngleObservability]:
    out = []
    for k, angle in enumerate(ANGLES):
        sigma, cond = float(sigma_deg[k]), float(cond_sigma_deg[k])
        inflation = sigma / cond if cond > 0 else 1.0
        if sigma > NOT_DETERMINED_RATIO * prior_deg:
            verdict = "not determined"
            note = (f"the data add little to the {prior_deg:g} deg prior: no pair of runs sees "
                    f"a {angle} error differently (one driving direction, or parallel planes)")
        elif sigma > WEAK_SIGMA_DEG or (mode == "joint" and inflation > WEAK_INFLATION
                                         and sigma > WEAK_INFLATED_SIGMA_DEG):
            verdict = "weak"
            if mode == "boresight-only":
                note = (f"sigma {sigma:.4f} deg, {inflation:.0f}x the value were the "
                        "navigation exact: the held trajectory's own errors (as its smrmsg "
                        "states them) move it; the joint mode estimates them")
                out.append(AngleObservability(angle, sigma, prior_deg, verdict, note))
                continue
            trades = ("lateral shifts of the trajectory nodes" if angle == "yaw"
                      else f"the nodes' {angle} corrections")
            manoeuvre = ("pass the same walls at other headings (turns both ways, loops)"
                         if spinning else
                         "add runs at forward/backward frame angles, turned facades or side walls")
            note = (f"sigma {sigma:.4f} deg, {inflation:.0f}x the value with the trajectory held: "
                    f"it trades with {trades}; {manoeuvre}")
        else:
            verdict = "determined"
            note = ""
        out.append(AngleObservability(angle, sigma, prior_deg, verdict, note))
    return out


def one_driving_direction(runs: list[RunGeometry]) -> bool:
    """True when every run's mean forward direction is within 90 deg of every other's."""
    forward = np.array([r.R_nav[:, :2, 0].mean(axis=0) for r in runs])
    if len(forward) < 2:
        return True
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    return bool(np.all(forward @ forward.T > 0.0))



def boresight_verdicts(sigma_deg: Array, cond_sigma_deg: Array, prior_deg: float, mode: str,
                       runs: list[RunGeometry], spinning: bool = False
                       ) -> list[AngleObservability]:
    """The verdicts of one scanner's roll, pitch and yaw, with the driving-direction rule.

    ``sigma_deg`` are the posterior sigmas, ``cond_sigma_deg`` the sigmas with the trajectory
    held (their ratio is how much the angle trades with the trajectory), ``runs`` the scanner's
    (a spinning lidar's chunks: the driving-direction rule is a line scanner's, and the advice
    names a robot's manoeuvres).
    """
    verdicts = observability(sigma_deg, cond_sigma_deg, prior_deg, mode, spinning)
    if not spinning and one_driving_direction(runs):
        roll = verdicts[0]
        formal = roll.sigma_deg
        roll.verdict = "not determined"
        roll.sigma_deg = max(formal, prior_deg)
        roll.note = ("every run drives the same way: a roll error turns all runs alike about "
                     "the track, so nothing separates it (the seed's protocol needs opposite "
                     f"directions); the sigma is the prior's (the covariance's {formal:.4f} deg "
                     "rests on the vehicle's sway alone)")
    return verdicts
