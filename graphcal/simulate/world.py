"""The simulated world: a street with buildings and clutter, as triangle meshes, ray-cast in C++.

Everything is built in the street frame (u along the street, v to its left, z up; see
:mod:`graphcal.simulate.config`) and then rotated once into the local ENU frame of the site. The
ground is one tilted plane (``z = grade * u + cross_slope * v``). A street is built in its own
segment frame and placed anywhere in the site frame with any direction (:class:`StreetPlacement`):
one street through the site origin (:func:`build_world`), or the many street segments of a city
grid (:func:`build_streets`, :mod:`graphcal.simulate.city`). Buildings are boxes with facades
at varying set-backs, some turned in plan, with flat or gable roofs; their planar faces are listed
in a plane table so that tests can measure how far a point lies from the surface it hit. Clutter
(trees, parked cars, poles) is not planar: jittered spheres and cones, rounded boxes, cylinders.

Ray casting goes through :class:`open3d.t.geometry.RaycastingScene` (Embree, float32): origins are
local coordinates near the site origin, so float32 costs micrometres at most.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from graphcal.simulate.config import WorldConfig

Array = NDArray[np.float64]


class Surface(IntEnum):
    """Kind of surface a triangle belongs to."""

    GROUND = 0
    FACADE = 1
    SIDE_WALL = 2
    BACK_WALL = 3
    ROOF = 4
    TREE = 5
    CAR = 6
    POLE = 7


#: Reflectance (0..1) per surface kind, for the simulated intensity.
REFLECTANCE = np.array([0.25, 0.6, 0.55, 0.55, 0.3, 0.45, 0.7, 0.5])


def R_local_street(street_azimuth_deg: float) -> Array:
    """Rotation street frame (u along the street, v left, z up) -> local ENU, (3, 3)."""
    a = np.radians(street_azimuth_deg)
    u = np.array([np.sin(a), np.cos(a), 0.0])
    v = np.array([-np.cos(a), np.sin(a), 0.0])
    return np.stack([u, v, np.array([0.0, 0.0, 1.0])], axis=1)


class _MeshBuilder:
    """Collects triangles (street frame) with their surface kind and plane index."""

    def __init__(self) -> None:
        self.vertices: list[Array] = []
        self.triangles: list[NDArray[np.int64]] = []
        self.kind: list[NDArray[np.int8]] = []
        self.plane: list[NDArray[np.int64]] = []
        self.plane_points: list[Array] = []
        self.plane_normals: list[Array] = []
        self.plane_kinds: list[int] = []
        self.n_vertices = 0

    def new_plane(self, p0: Array, p1: Array, p2: Array, kind: Surface) -> int:
        n = np.cross(p1 - p0, p2 - p0)
        self.plane_points.append(np.asarray(p0, np.float64))
        self.plane_normals.append(n / np.linalg.norm(n))
        self.plane_kinds.append(int(kind))
        return len(self.plane_kinds) - 1

    def add(self, vertices: Array, triangles: NDArray[np.int64], kind: Surface,
            plane: int = -1) -> None:
        vertices = np.asarray(vertices, np.float64)
        triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
        self.vertices.append(vertices)
        self.triangles.append(triangles + self.n_vertices)
        self.kind.append(np.full(len(triangles), int(kind), np.int8))
        self.plane.append(np.full(len(triangles), plane, np.int64))
        self.n_vertices += len(vertices)

    def polygon(self, corners: Array, kind: Surface, plane: int | None = None) -> int:
        """A planar convex polygon (K, 3), fan-triangulated; returns its plane index."""
        corners = np.asarray(corners, np.float64)
        if plane is None:
            plane = self.new_plane(corners[0], corners[1], corners[2], kind)
        k = len(corners)
        tri = np.stack([np.zeros(k - 2, np.int64), np.arange(1, k - 1), np.arange(2, k)], -1)
        self.add(corners, tri, kind, plane)
        return plane

    def mesh(self, mesh: o3d.geometry.TriangleMesh, kind: Surface) -> None:
        self.add(np.asarray(mesh.vertices), np.asarray(mesh.triangles), kind)

    def extend(self, other: _MeshBuilder, R_site_segment: Array, origin_site: Array) -> None:
        """Append ``other``'s triangles and planes, mapped by x_site = R x_segment + origin."""
        first_plane = len(self.plane_kinds)
        for vertices, triangles, kind, plane in zip(other.vertices, other.triangles, other.kind,
                                                    other.plane):
            self.vertices.append(vertices @ R_site_segment.T + origin_site)
            self.triangles.append(triangles + self.n_vertices)
            self.kind.append(kind)
            self.plane.append(np.where(plane >= 0, plane + first_plane, plane))
        self.n_vertices += other.n_vertices
        self.plane_points += [p @ R_site_segment.T + origin_site for p in other.plane_points]
        self.plane_normals += [n @ R_site_segment.T for n in other.plane_normals]
        self.plane_kinds += other.plane_kinds


@dataclass(frozen=True)
class StreetPlacement:
    """Where one street (segment) lies in the site frame, and how it is built up.

    Attributes
    ----------
    origin_uv : (2,) site-frame position of the segment frame's origin, metres.
    direction_deg : angle from the site frame's +u to the segment's +u, counter-clockwise
        (towards +v), deg.
    u_range : (u_min, u_max) of the built-up stretch along the segment's u, metres.
    sides : street sides with buildings and clutter: +1 left (+v of the segment), -1 right.
    world : the street's settings (buildings, clutter, and the site-wide grade and cross slope).
    name : a label (the city's street name), for the truth.
    """

    origin_uv: tuple[float, float]
    direction_deg: float
    u_range: tuple[float, float]
    sides: tuple[int, ...]
    world: WorldConfig
    name: str = "street"

    @property
    def R_site_segment(self) -> Array:
        """Rotation segment frame -> site frame (about z), (3, 3)."""
        a = np.radians(self.direction_deg)
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def origin_site(self) -> Array:
        return np.array([self.origin_uv[0], self.origin_uv[1], 0.0])

    def ground(self) -> _Ground:
        """The site's ground plane z = grade u + cross_slope v, in the segment frame."""
        R, o = self.R_site_segment, self.origin_uv
        g, c = self.world.grade, self.world.cross_slope
        return _Ground(g * R[0, 0] + c * R[1, 0], g * R[0, 1] + c * R[1, 1],
                       g * o[0] + c * o[1])


@dataclass(frozen=True)
class _Ground:
    """A ground plane z = grade u + cross v + z0 in some street frame."""

    grade: float
    cross: float
    z0: float = 0.0

    def at(self, u, v):
        return self.grade * u + self.cross * v + self.z0


_SIDES = {"left": (1,), "right": (-1,), "both": (1, -1)}


@dataclass
class Building:
    """One building, site frame: footprint corners (4, 2) facade-first, heights, roof type, the
    street side (+1 left, -1 right of its street's +u) and the street it stands on."""

    corners_uv: Array
    z_bottom: float
    z_eave: float
    z_ridge: float
    roof: str
    side: int
    turn_deg: float
    street: str = "street"


@dataclass
class World:
    """Triangle meshes of the street(s) in the local ENU frame, with a plane table.

    Attributes
    ----------
    vertices : (V, 3) float64, local ENU metres.
    triangles : (T, 3) int64 vertex indices.
    triangle_kind : (T,) int8, :class:`Surface` of each triangle.
    triangle_plane : (T,) int64 index into the plane table, -1 for clutter (not planar).
    plane_normal : (P, 3) unit normals, local ENU.
    plane_offset : (P,) offsets d of the planes n . p = d, metres.
    plane_kind : (P,) int8 :class:`Surface` of each plane.
    R_local_street : (3, 3) street (site) frame -> local ENU.
    ground_coefficients : (grade, cross_slope): site-frame ground z = grade u + cross_slope v.
    buildings : the buildings, street (site) frame.
    """

    vertices: Array
    triangles: NDArray[np.int64]
    triangle_kind: NDArray[np.int8]
    triangle_plane: NDArray[np.int64]
    plane_normal: Array
    plane_offset: Array
    plane_kind: NDArray[np.int8]
    R_local_street: Array
    ground_coefficients: tuple[float, float]
    buildings: list[Building]
    _scene: o3d.t.geometry.RaycastingScene | None = field(default=None, init=False, repr=False)

    @property
    def scene(self) -> o3d.t.geometry.RaycastingScene:
        if self._scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._scene = scene
        return self._scene

    def ground_height(self, p_local: Array) -> Array:
        """Height (N,) of the ground below local ENU positions (N, 3) (or (N, 2)), metres."""
        uv = np.asarray(p_local, np.float64)[:, :2] @ self.R_local_street[:2, :2]
        grade, cross = self.ground_coefficients
        return grade * uv[:, 0] + cross * uv[:, 1]

    def cast(self, origins: Array, directions: Array) -> tuple[Array, NDArray[np.int64], Array]:
        """Cast rays (local ENU, unit directions (N, 3)).

        Returns
        -------
        t_hit : (N,) float64 distance to the first hit, metres; inf where the ray hits nothing.
        triangle : (N,) int64 index of the triangle hit, -1 where nothing is hit.
        normal : (N, 3) float64 unit normal of the triangle hit (arbitrary sign), local ENU.
        """
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy().astype(np.float64)
        triangle = ans["primitive_ids"].numpy().astype(np.int64)
        miss = ~np.isfinite(t_hit)
        triangle[miss] = -1
        normal = ans["primitive_normals"].numpy().astype(np.float64)
        return t_hit, triangle, normal

    def plane_distance(self, p_local: Array) -> tuple[Array, NDArray[np.int64]]:
        """Signed distance of points (N, 3) to the plane of their closest triangle.

        Returns (distance (N,) metres, NaN where the closest triangle is clutter; plane index (N,),
        -1 for clutter).
        """
        p_local = np.asarray(p_local, np.float64)
        ans = self.scene.compute_closest_points(o3d.core.Tensor(p_local.astype(np.float32)))
        tri = ans["primitive_ids"].numpy().astype(np.int64)
        plane = self.triangle_plane[tri]
        safe = np.maximum(plane, 0)
        d = np.einsum("ij,ij->i", p_local, self.plane_normal[safe]) - self.plane_offset[safe]
        return np.where(plane >= 0, d, np.nan), plane


def _uniform(rng: np.random.Generator, value_range: list[float]) -> float:
    return float(rng.uniform(value_range[0], value_range[1]))


def _buildings(street: StreetPlacement, rng: np.random.Generator) -> list[Building]:
    """The building rows of a street, segment frame, in the order the generator draws them."""
    cfg, ground = street.world, street.ground()
    street_start, street_end = street.u_range
    out: list[Building] = []
    for side in street.sides:
        cursor = street_start + _uniform(rng, cfg.building_gap_m)
        while True:
            width = _uniform(rng, cfg.building_width_m)
            depth = _uniform(rng, cfg.building_depth_m)
            turn = 0.0
            if rng.uniform() < cfg.turned_fraction and cfg.max_turn_deg > 0:
                turn = float(rng.uniform(3.0, max(cfg.max_turn_deg, 3.0)) * rng.choice([-1, 1]))
            psi = np.radians(turn)
            e_a = np.array([np.cos(psi), np.sin(psi)])
            e_b = side * np.array([-e_a[1], e_a[0]])
            # facade-first corners relative to the facade centre: F0, F1, B1, B0
            rel = np.array([-width / 2 * e_a, width / 2 * e_a,
                            width / 2 * e_a + depth * e_b, -width / 2 * e_a + depth * e_b])
            setback = _uniform(rng, cfg.setback_m)
            # a turned facade must not come closer to the street than the range allows
            setback = max(setback, cfg.setback_m[0] - float((side * rel[:, 1]).min()))
            u_lo = cursor - rel[:, 0].min()
            corners = rel + np.array([u_lo, side * setback])
            if corners[:, 0].max() > street_end:
                break
            height = _uniform(rng, cfg.eave_height_m)
            roof = str(rng.choice(cfg.roof_types))
            pitch = np.tan(np.radians(_uniform(rng, cfg.roof_pitch_deg)))
            g = ground.at(corners[:, 0], corners[:, 1])
            z_eave = float(ground.at(corners[:, 0].mean(), corners[:, 1].mean()) + height)
            if roof == "gable_parallel":
                z_ridge = z_eave + depth / 2 * pitch
            elif roof == "gable_perpendicular":
                z_ridge = z_eave + min(width / 2 * pitch, 7.0)
            else:
                z_ridge = z_eave
            out.append(Building(corners, float(g.min() - 0.5), z_eave, z_ridge, roof, side, turn))
            cursor = corners[:, 0].max() + _uniform(rng, cfg.building_gap_m)
    return out


def _add_building(mb: _MeshBuilder, b: Building) -> None:
    f0, f1, b1, b0 = (np.asarray(c) for c in b.corners_uv)

    def at(p: Array, z: float) -> Array:
        return np.array([p[0], p[1], z])

    walls = ((f0, f1, Surface.FACADE), (f1, b1, Surface.SIDE_WALL),
             (b1, b0, Surface.BACK_WALL), (b0, f0, Surface.SIDE_WALL))
    planes = []
    for p, q, kind in walls:
        planes.append(mb.polygon(np.array([at(p, b.z_bottom), at(q, b.z_bottom),
                                           at(q, b.z_eave), at(p, b.z_eave)]), kind))
    facade, side_1, back, side_0 = planes
    if b.roof == "flat":
        mb.polygon(np.array([at(f0, b.z_eave), at(f1, b.z_eave), at(b1, b.z_eave),
                             at(b0, b.z_eave)]), Surface.ROOF)
    elif b.roof == "gable_parallel":
        r0, r1 = (f0 + b0) / 2, (f1 + b1) / 2
        mb.polygon(np.array([at(f0, b.z_eave), at(f1, b.z_eave), at(r1, b.z_ridge),
                             at(r0, b.z_ridge)]), Surface.ROOF)
        mb.polygon(np.array([at(r0, b.z_ridge), at(r1, b.z_ridge), at(b1, b.z_eave),
                             at(b0, b.z_eave)]), Surface.ROOF)
        mb.polygon(np.array([at(f1, b.z_eave), at(b1, b.z_eave), at(r1, b.z_ridge)]),
                   Surface.SIDE_WALL, side_1)
        mb.polygon(np.array([at(b0, b.z_eave), at(f0, b.z_eave), at(r0, b.z_ridge)]),
                   Surface.SIDE_WALL, side_0)
    else:  # gable_perpendicular: ridge across the street, gables on facade and back
        rf, rb = (f0 + f1) / 2, (b0 + b1) / 2
        mb.polygon(np.array([at(f0, b.z_eave), at(rf, b.z_ridge), at(rb, b.z_ridge),
                             at(b0, b.z_eave)]), Surface.ROOF)
        mb.polygon(np.array([at(rf, b.z_ridge), at(f1, b.z_eave), at(b1, b.z_eave),
                             at(rb, b.z_ridge)]), Surface.ROOF)
        mb.polygon(np.array([at(f0, b.z_eave), at(f1, b.z_eave), at(rf, b.z_ridge)]),
                   Surface.FACADE, facade)
        mb.polygon(np.array([at(b1, b.z_eave), at(b0, b.z_eave), at(rb, b.z_ridge)]),
                   Surface.BACK_WALL, back)


def _jitter(vertices: Array, rng: np.random.Generator, sigma: float) -> Array:
    """Scale each vertex's distance from the centroid by 1 + N(0, sigma) (clipped)."""
    c = vertices.mean(axis=0)
    f = 1.0 + np.clip(rng.normal(0.0, sigma, len(vertices)), -2 * sigma, 2 * sigma)
    return c + (vertices - c) * f[:, None]


def _add_clutter(mb: _MeshBuilder, street: StreetPlacement, rng: np.random.Generator) -> None:
    """Trees, parked cars and poles along a street, segment frame."""
    cfg, ground = street.world, street.ground().at
    u_lo, u_hi = street.u_range
    n_per = {k: round(getattr(cfg, f"{k}_per_100m") * (u_hi - u_lo) / 100)
             for k in ("trees", "cars", "poles")}
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=8)
    unit_sphere = np.asarray(sphere.vertices)
    sphere_tri = np.asarray(sphere.triangles)

    for side in street.sides:
        for _ in range(n_per["trees"]):
            u = float(rng.uniform(u_lo, u_hi))
            v = side * (cfg.sidewalk_offset_m + float(rng.uniform(-0.4, 0.4)))
            z0 = ground(u, v)
            trunk_h = float(rng.uniform(1.8, 3.0))
            r = float(rng.uniform(1.2, 2.6))
            trunk = o3d.geometry.TriangleMesh.create_cylinder(radius=0.15, height=trunk_h + r,
                                                              resolution=10, split=1)
            tv = np.asarray(trunk.vertices) + np.array([u, v, z0 + (trunk_h + r) / 2])
            mb.add(tv, np.asarray(trunk.triangles), Surface.TREE)
            if rng.uniform() < 0.7:  # deciduous: a lumpy sphere
                scale = np.array([r, r, r * float(rng.uniform(0.8, 1.3))])
                cv = _jitter(unit_sphere * scale, rng, 0.12) + np.array([u, v, z0 + trunk_h + r])
                mb.add(cv, sphere_tri, Surface.TREE)
            else:  # conifer: a jittered cone
                cone = o3d.geometry.TriangleMesh.create_cone(radius=r, height=3.0 * r,
                                                             resolution=12, split=2)
                cv = _jitter(np.asarray(cone.vertices), rng, 0.08) + np.array([u, v, z0 + trunk_h])
                mb.add(cv, np.asarray(cone.triangles), Surface.TREE)
        for _ in range(n_per["cars"]):
            u = float(rng.uniform(u_lo, u_hi))
            v = side * (cfg.parking_offset_m + float(rng.uniform(-0.2, 0.2)))
            length, width, height = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.7)
            rounded = np.sign(unit_sphere) * np.abs(unit_sphere) ** 0.45  # superellipsoid
            body = rounded * np.array([length / 2, width / 2, height / 2])
            a = np.radians(rng.uniform(-4, 4))
            body = body @ np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0],
                                    [0, 0, 1]])
            body = _jitter(body, rng, 0.01) + np.array([u, v, ground(u, v) + 0.15 + height / 2])
            mb.add(body, sphere_tri, Surface.CAR)
        for _ in range(n_per["poles"]):
            u = float(rng.uniform(u_lo, u_hi))
            v = side * (cfg.sidewalk_offset_m + float(rng.uniform(-0.3, 0.3)))
            h = float(rng.uniform(5.0, 8.0))
            pole = o3d.geometry.TriangleMesh.create_cylinder(radius=float(rng.uniform(0.07, 0.12)),
                                                             height=h, resolution=12, split=1)
            pv = np.asarray(pole.vertices) + np.array([u, v, ground(u, v) + h / 2 - 0.2])
            mb.add(pv, np.asarray(pole.triangles), Surface.POLE)


def single_street(cfg: WorldConfig) -> StreetPlacement:
    """The one street of a single-street world: through the site origin along +u."""
    half = cfg.street_length_m / 2
    return StreetPlacement((0.0, 0.0), 0.0, (-half, half), _SIDES[cfg.building_sides], cfg)


def build_world(cfg: WorldConfig, street_azimuth_deg: float, rng: np.random.Generator,
                *, ground_extent_m: float = 300.0) -> World:
    """Build the street deterministically from ``rng``.

    Parameters
    ----------
    cfg : the world section of the simulation config.
    street_azimuth_deg : azimuth of the street axis +u, deg clockwise from north.
    rng : random generator (its state decides every building and every tree).
    ground_extent_m : half-size of the ground plane around the street, metres.
    """
    half = cfg.street_length_m / 2
    return build_streets([single_street(cfg)], cfg, street_azimuth_deg, rng,
                         ground_half_size_m=(ground_extent_m + half, ground_extent_m + half))


def build_streets(streets: list[StreetPlacement], cfg: WorldConfig, azimuth_deg: float,
                  rng: np.random.Generator, *, ground_half_size_m: tuple[float, float]) -> World:
    """Build the streets (buildings and clutter of each, in order) on one ground plane.

    Parameters
    ----------
    streets : where each street lies and how it is built up.
    cfg : the site-wide settings (the ground's grade and cross slope).
    azimuth_deg : azimuth of the site frame's +u axis, deg clockwise from north.
    rng : random generator (its state decides every building and every tree).
    ground_half_size_m : half-size of the ground rectangle about the site origin, (u, v) metres.
    """
    mb = _MeshBuilder()
    eu, ev = ground_half_size_m
    uv = np.array([[-eu, -ev], [eu, -ev], [eu, ev], [-eu, ev]])
    ground = np.column_stack([uv, cfg.grade * uv[:, 0] + cfg.cross_slope * uv[:, 1]])
    mb.polygon(ground, Surface.GROUND)
    buildings = []
    for street in streets:
        segment = _MeshBuilder()
        R, origin = street.R_site_segment, street.origin_site
        for b in _buildings(street, rng):
            _add_building(segment, b)
            buildings.append(Building(b.corners_uv @ R[:2, :2].T + origin[:2], b.z_bottom,
                                      b.z_eave, b.z_ridge, b.roof, b.side, b.turn_deg,
                                      street.name))
        _add_clutter(segment, street, rng)
        mb.extend(segment, R, origin)

    R = R_local_street(azimuth_deg)
    vertices = np.concatenate(mb.vertices) @ R.T
    normals = np.asarray(mb.plane_normals) @ R.T
    points = np.asarray(mb.plane_points) @ R.T
    return World(
        vertices=vertices,
        triangles=np.concatenate(mb.triangles),
        triangle_kind=np.concatenate(mb.kind),
        triangle_plane=np.concatenate(mb.plane),
        plane_normal=normals,
        plane_offset=np.einsum("ij,ij->i", normals, points),
        plane_kind=np.asarray(mb.plane_kinds, np.int8),
        R_local_street=R,
        ground_coefficients=(cfg.grade, cfg.cross_slope),
        buildings=buildings,
    )
