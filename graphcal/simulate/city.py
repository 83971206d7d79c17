"""A city: a street grid built up on both sides of every street, and a drive through it.

Grid (site frame of :mod:`graphcal.simulate.config`: u along the grid's first street direction,
v to its left, origin at the grid's centre)
    ``blocks = [n_u, n_v]`` blocks of ``block_size_m`` between street axes. Intersection [i, j]
    (i = 0..n_u, j = 0..n_v) lies at u = (i - n_u / 2) b_u, v = (j - n_v / 2) b_v. Street ``u<j>``
    runs along u through the intersections [*, j], street ``v<i>`` along v through [i, *]. Every
    street segment between two intersections is one :class:`~graphcal.simulate.world.
    StreetPlacement` with building rows and clutter on both sides, kept ``corner_clearance_m``
    away from the crossing streets' axes; the canyon street's segments take the canyon's
    building keys (tall, close, closed rows). The buildings and clutter are those of the single
    street (:func:`graphcal.simulate.world.build_streets`), one ground plane for the whole grid.

Drive
    The runs (``[[city.runs]]``, each a list of intersections) are driven in order; a run that
    does not start where the previous one ended, or would turn back there, is reached by the
    shortest transit through the grid that never turns back (breadth first over intersection and
    heading), driven but not scanned. The vehicle keeps to the right-hand lane,
    ``drive.lane_offset_m`` from the street axis; at an intersection where the route turns it
    follows a circular arc of ``turn_radius_m`` on the street axis (a lane less for right turns, a
    lane more for left turns); where it goes straight on it crosses the other street at a right
    angle. The speed is ``drive.speed_mps`` where it can be, at most sqrt(a_lat / curvature) in
    the turns, and changes by at most ``acceleration_mps2`` (a forward and a backward pass of
    v^2 <= v0^2 + 2 a s). The body leans out of turns and pitches with the acceleration
    (``body_lean_deg_per_mps2``). The drive starts ``drive.lead_m`` before the first run and ends
    that far after the last. A run's window is its stretch of the route, split from the
    neighbouring legs in the middle of the turn at the shared intersection.

GNSS in the canyon
    Each time the vehicle drives along the canyon street, the navigation sigma ramps up to the
    canyon's sigma for that passage (:class:`~graphcal.simulate.navigation.WeakWindow`, through
    the same machinery as ``[[navigation.weak_gnss]]``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from graphcal.simulate.config import CityConfig, CityRunConfig, DriveConfig, WorldConfig
from graphcal.simulate.navigation import Drive, PathPlan, WeakWindow, drive_along_path
from graphcal.simulate.world import R_local_street, StreetPlacement, World, build_streets

Array = NDArray[np.float64]

_PATH_STEP_M = 0.05
_DIRECTIONS = ((1, 0), (0, 1), (-1, 0), (0, -1))


def node_uv(city: CityConfig, node: tuple[int, int] | list[int]) -> Array:
    """Site-frame position (2,) of intersection [i, j], metres."""
    (n_u, n_v), (b_u, b_v) = city.blocks, city.block_size_m
    return np.array([(node[0] - n_u / 2) * b_u, (node[1] - n_v / 2) * b_v])


def street_placements(world: WorldConfig, city: CityConfig) -> list[StreetPlacement]:
    """Every street segment of the grid: u-streets first (u0 segment by segment), then v-streets."""
    (n_u, n_v), (b_u, b_v) = city.blocks, city.block_size_m
    canyon = city.canyon.world(world) if city.canyon is not None else None
    clear = city.corner_clearance_m
    out = []
    for axis, n_along, n_across, block, direction in (("u", n_u, n_v, b_u, 0.0),
                                                      ("v", n_v, n_u, b_v, 90.0)):
        for k in range(n_across + 1):
            name = f"{axis}{k}"
            cfg = canyon if city.canyon is not None and city.canyon.street == name else world
            for m in range(n_along):
                origin = node_uv(city, (m, k) if axis == "u" else (k, m))
                out.append(StreetPlacement((float(origin[0]), float(origin[1])), direction,
                                           (clear, block - clear), (1, -1), cfg, name))
    return out


def build_city(world: WorldConfig, city: CityConfig, azimuth_deg: float,
               rng: np.random.Generator, *, ground_margin_m: float = 300.0) -> World:
    """The city's world: every street segment built up, on one ground plane.

    Parameters
    ----------
    world : the street settings shared by all streets (and the ground's grade and cross slope).
    city : the grid.
    azimuth_deg : azimuth of the grid's +u axis, deg clockwise from north.
    rng : random generator (its state decides every building and every tree).
    ground_margin_m : the ground reaches this far beyond the grid's outer streets, metres.
    """
    half = np.multiply(city.blocks, city.block_size_m) / 2 + ground_margin_m
    return build_streets(street_placements(world, city), world, azimuth_deg, rng,
                         ground_half_size_m=(float(half[0]), float(half[1])))


# ------------------------------------------------------------------------------------ route


@dataclass
class Leg:
    """A stretch of the route: intersections [i, j] in driving order; run is 1-based, None = transit."""

    nodes: list[tuple[int, int]]
    run: int | None


def _step(a: tuple[int, int], b: tuple[int, int]) -> tuple[int, int]:
    """Unit direction from intersection a to b (on one street)."""
    return (int(np.sign(b[0] - a[0])), int(np.sign(b[1] - a[1])))


def _transit(city: CityConfig, start: tuple[int, int], heading: tuple[int, int],
             goal: tuple[int, int], goal_heading: tuple[int, int]) -> list[tuple[int, int]]:
    """Shortest node path from ``start`` (arrived with ``heading``) to ``goal``, never turning
    back, arriving so that ``goal_heading`` does not turn back either; [] if none is needed."""
    n_u, n_v = city.blocks
    reverse_goal = (-goal_heading[0], -goal_heading[1])
    if start == goal and heading != reverse_goal:
        return []
    first = (start, heading)
    parent: dict = {first: None}
    queue = deque([first])
    while queue:
        state = queue.popleft()
        node, came = state
        for d in _DIRECTIONS:
            if d == (-came[0], -came[1]):
                continue
            nxt = (node[0] + d[0], node[1] + d[1])
            if not (0 <= nxt[0] <= n_u and 0 <= nxt[1] <= n_v) or (nxt, d) in parent:
                continue
            parent[(nxt, d)] = state
            if nxt == goal and d != reverse_goal:
                path, s = [], (nxt, d)
                while s is not None:
                    path.append(s[0])
                    s = parent[s]
                return path[::-1]
            queue.append((nxt, d))
    raise ValueError(f"no transit from {start} to {goal} in a {n_u} x {n_v} grid")


def plan_route(city: CityConfig) -> list[Leg]:
    """The runs in order, with the transits that join them."""
    legs: list[Leg] = []
    for k, run in enumerate(city.runs, start=1):
        nodes = [tuple(n) for n in run.nodes]
        if legs:
            last = legs[-1].nodes
            transit = _transit(city, last[-1], _step(last[-2], last[-1]), nodes[0],
                               _step(nodes[0], nodes[1]))
            if transit:
                legs.append(Leg(transit, None))
        legs.append(Leg(nodes, k))
    return legs


def _route_polyline(city: CityConfig, legs: list[Leg]) -> tuple[Array, NDArray[np.int64]]:
    """Street-axis polyline (M, 2) of the whole route and the leg index of each of its segments."""
    nodes = [legs[0].nodes[0]]
    seg_leg = []
    for k, leg in enumerate(legs):
        nodes += leg.nodes[1:]
        seg_leg += [k] * (len(leg.nodes) - 1)
    return np.array([node_uv(city, n) for n in nodes]), np.asarray(seg_leg, np.int64)


def lane_path(centre: Array, seg_label: NDArray[np.int64], lane_m: float, radius_m: float,
              lead_m: float, step_m: float = _PATH_STEP_M
              ) -> tuple[Array, NDArray[np.int64], Array]:
    """The vehicle's path along a street-axis polyline with right-angle turns.

    Parameters
    ----------
    centre : (M, 2) street-axis polyline (intersections), site frame metres; consecutive
        segments straight on or at right angles.
    seg_label : (M - 1,) label of each segment (a turn is split between its two segments in the
        middle); the lead-in and lead-out are labelled -1.
    lane_m : offset of the lane centre to the right of the street axis, metres.
    radius_m : turn radius on the street axis, metres.
    lead_m : straight drive before the first and after the last intersection, metres.

    Returns
    -------
    uv : (K, 2) dense path, site frame metres (about ``step_m`` apart).
    label : (K,) label of each path sample.
    curvature : (K,) signed curvature, 1/m, positive turning left (towards +v of +u).
    """
    d = np.diff(centre, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.vstack([centre[0] - lead_m * d[0], centre, centre[-1] + lead_m * d[-1]])
    dd = np.vstack([d[0], d, d[-1]])
    labels = np.concatenate([[-1], seg_label, [-1]])
    right = np.stack([dd[:, 1], -dd[:, 0]], -1)
    turn = np.rint(dd[:-1, 0] * dd[1:, 1] - dd[:-1, 1] * dd[1:, 0])   # +1 left, -1 right
    uv, label, kappa = [], [], []
    start = c[0] + lane_m * right[0]
    for e in range(len(dd)):
        turning = e < len(turn) and turn[e] != 0
        if turning:
            rho = radius_m + turn[e] * lane_m
            corner = c[e + 1] + lane_m * (right[e] + right[e + 1])
            end = corner - rho * dd[e]
        else:
            end = c[e + 1] + lane_m * right[e]
        n = max(2, int(np.ceil(np.linalg.norm(end - start) / step_m)) + 1)
        x = np.linspace(0.0, 1.0, n)[:-1, None]
        uv.append(start + x * (end - start))
        label.append(np.full(n - 1, labels[e]))
        kappa.append(np.zeros(n - 1))
        if turning:
            centre_arc = end - turn[e] * rho * right[e]
            a0 = np.arctan2(*(end - centre_arc)[::-1])
            n = max(3, int(np.ceil(rho * np.pi / 2 / step_m)) + 1)
            a = a0 + turn[e] * np.pi / 2 * np.linspace(0.0, 1.0, n)[:-1]
            uv.append(centre_arc + rho * np.stack([np.cos(a), np.sin(a)], -1))
            half = (n - 1) // 2
            label.append(np.r_[np.full(half, labels[e]), np.full(n - 1 - half, labels[e + 1])])
            kappa.append(np.full(n - 1, turn[e] / rho))
            start = corner + rho * dd[e + 1]
        else:
            start = end
    uv.append(start[None])
    label.append(np.array([-1]))
    kappa.append(np.zeros(1))
    return np.concatenate(uv), np.concatenate(label).astype(np.int64), np.concatenate(kappa)


def speed_profile(s: Array, curvature: Array, cruise_mps: float, lateral_mps2: float,
                  acceleration_mps2: float, end_mps: float) -> Array:
    """Speed (K,) along a path: cruise, curvature-limited in turns, acceleration-limited.

    ``v^2 <= min(cruise^2, a_lat / |kappa|)``, ``end_mps`` at both ends, and v^2 changes by at
    most 2 a per metre: a forward and a backward running minimum, no loop.
    """
    with np.errstate(divide="ignore"):
        v2 = np.minimum(cruise_mps**2, lateral_mps2 / np.abs(curvature))
    v2[[0, -1]] = min(end_mps**2, cruise_mps**2)
    two_a = 2.0 * acceleration_mps2
    forward = two_a * s + np.minimum.accumulate(v2 - two_a * s)
    backward = -two_a * s + np.minimum.accumulate((v2 + two_a * s)[::-1])[::-1]
    return np.sqrt(np.minimum(forward, backward))


def simulate_city_drive(drive: DriveConfig, world: WorldConfig, city: CityConfig,
                        azimuth_deg: float, rng: np.random.Generator) -> Drive:
    """The true trajectory through the city (see the module docstring)."""
    legs = plan_route(city)
    centre, seg_leg = _route_polyline(city, legs)
    uv, label, kappa = lane_path(centre, seg_leg, drive.lane_offset_m, city.turn_radius_m,
                                 drive.lead_m)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])
    right_turn_mps = np.sqrt(city.lateral_acceleration_mps2
                             * (city.turn_radius_m - drive.lane_offset_m))
    speed = speed_profile(s, kappa, drive.speed_mps, city.lateral_acceleration_mps2,
                          city.acceleration_mps2, right_turn_mps)
    is_run = np.array([leg.run is not None for leg in legs])
    run_leg = [k for k, leg in enumerate(legs) if leg.run is not None]
    # the lead-in belongs to the first leg, the lead-out to the last (consecutive pass ids),
    # neither is scanned
    lead = label < 0
    pass_id = np.maximum.accumulate(np.where(lead, 0, label))
    plan = PathPlan(uv, s, speed, pass_id, is_run[pass_id] & ~lead, run_leg, kappa,
                    city.body_lean_deg_per_mps2)
    return drive_along_path(plan, drive, world, azimuth_deg, rng)


# ------------------------------------------------------------------------------------ canyon


def canyon_windows(drive: Drive, city: CityConfig, azimuth_deg: float, lane_m: float,
                   min_duration_s: float = 4.0) -> list[WeakWindow]:
    """The weak-GNSS stretches of the drive: each passage along the canyon street.

    A passage is a stretch where the vehicle is within a lane (plus 0.75 m) of the canyon
    street's axis, between its end intersections, driving along it (within 25 deg); stretches
    shorter than ``min_duration_s`` (crossing it) are left out. Each window names the run that
    holds its middle (None: a transit).
    """
    if city.canyon is None:
        return []
    canyon = city.canyon
    axis, index = canyon.street[0], int(canyon.street[1:])
    along, across = (0, 1) if axis == "u" else (1, 0)      # site-frame columns
    R_ls = R_local_street(azimuth_deg)
    p_site = drive.p_local @ R_ls
    v_site = drive.v_local @ R_ls
    axis_at = node_uv(city, (0, index) if axis == "u" else (index, 0))[across]
    lo, hi = node_uv(city, (0, 0))[along], node_uv(city, city.blocks)[along]
    speed = np.linalg.norm(v_site[:, :2], axis=1)
    on = ((np.abs(p_site[:, across] - axis_at) <= lane_m + 0.75)
          & (p_site[:, along] >= lo) & (p_site[:, along] <= hi)
          & (np.abs(v_site[:, along]) >= np.cos(np.radians(25.0)) * speed))
    edges = np.diff(on.astype(np.int8), prepend=0, append=0)
    out = []
    for i0, i1 in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1):
        t0, t1 = float(drive.time[i0]), float(drive.time[i1])
        if t1 - t0 < min_duration_s:
            continue
        mid = 0.5 * (t0 + t1)
        inside = np.flatnonzero((drive.run_windows[:, 0] <= mid) & (mid <= drive.run_windows[:, 1]))
        out.append(WeakWindow(t0, t1, canyon.ramp_s, tuple(canyon.position_sigma_m),
                              tuple(canyon.attitude_sigma_deg),
                              int(inside[0]) + 1 if len(inside) else None,
                              f"canyon {canyon.street}"))
    return out


# ------------------------------------------------------------------------------------ truth


def turning(nodes: list[list[int]] | list[tuple[int, int]]) -> str | None:
    """'clockwise' or 'counter-clockwise' for a loop (first node = last), None for a pass."""
    if len(nodes) < 4 or tuple(nodes[0]) != tuple(nodes[-1]):
        return None
    p = np.asarray(nodes, float)
    area = 0.5 * np.sum(p[:-1, 0] * p[1:, 1] - p[1:, 0] * p[:-1, 1])
    return "counter-clockwise" if area > 0 else "clockwise"


def describe_run(run: CityRunConfig) -> dict:
    """Truth fields of a city run: kind, turning, the side it looks at, its intersections."""
    turn = turning(run.nodes)
    lateral = np.sin(np.radians(run.frame_angle_deg))
    looking = "left" if lateral > 1e-9 else "right" if lateral < -1e-9 else "ahead or behind"
    if turn is None:
        side = looking
    else:   # a counter-clockwise loop has its block on the left
        inside = "left" if turn == "counter-clockwise" else "right"
        side = "block" if looking == inside else "outside"
    return {"kind": "loop" if turn else "pass", "turning": turn, "looks_at": side,
            "nodes": [list(n) for n in run.nodes]}
