"""Trajectories of the IMU: the navigation solution, its accuracy, and interpolation at shot times.

A :class:`Trajectory` holds what an SBET holds, geodetic and in NED attitude angles. For the
estimation it is expressed once in a :class:`~graphcal.geodesy.LocalFrame` as a
:class:`LocalTrajectory`: IMU positions ``p_local`` and body-to-local rotations ``R_local_body``,
which interpolate at millions of shot times at once (positions linearly, rotations by slerp) and
never across a gap or beyond the ends.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from graphcal.errors import GeoreferenceError, InputError
from graphcal.geodesy import R_ENU_NED, LocalFrame
from graphcal.rotations import (
    SlerpPairs,
    matrix_to_quaternion,
    matrix_to_rpy,
    quaternion_to_matrix,
    rpy_to_matrix,
    so3_log,
)
from graphcal.store import mapped_dict, restored_dict

Array = NDArray[np.float64]

DEFAULT_GAP_FACTOR = 5.0
# Plausibility limits of a navigation solution: beyond them a record is corrupt, not a vehicle.
MAX_SPEED_MPS = 1000.0  # faster than any aircraft that carries a scanner
HEIGHT_RANGE_M = (-2000.0, 100_000.0)  # ellipsoidal
EARTH_RADIUS_M = 6_371_000.0
# Largest RMS an smrmsg record can plausibly hold (position m, velocity m/s, attitude rad).
MAX_RMS = {"position_rms": 1e5, "velocity_rms": 1e4, "attitude_rms": 2 * np.pi}


@dataclass
class Trajectory:
    """A navigation solution as an SBET holds it. Angles in radians, times GPS seconds of week.

    Attributes
    ----------
    time : (N,) strictly increasing GPS seconds of the week.
    lat, lon : (N,) WGS84 geodetic latitude and longitude, radians.
    height : (N,) ellipsoidal height, metres.
    roll, pitch, heading : (N,) attitude of body w.r.t. NED, ``R_ned_body = Rz(h) Ry(p) Rx(r)``,
        heading is the TRUE heading (platform heading minus wander angle).
    wander : (N,) wander angle, radians (zero where the source has none).
    velocity : (N, 3) velocity in the wander frame (x, y, z), m/s.
    acceleration, angular_rate : (N, 3) body-frame acceleration (m/s^2) and angular rate (rad/s).
    source : name of the file it came from, for messages.
    gps_week : GPS week of ``time`` when known (project file or data), else None.
    """

    time: Array
    lat: Array
    lon: Array
    height: Array
    roll: Array
    pitch: Array
    heading: Array
    wander: Array = None  # type: ignore[assignment]
    velocity: Array = None  # type: ignore[assignment]
    acceleration: Array = None  # type: ignore[assignment]
    angular_rate: Array = None  # type: ignore[assignment]
    source: str = "trajectory"
    gps_week: int | None = None

    def __post_init__(self) -> None:
        n = len(self.time)
        for name in ("wander",):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(n))
        for name in ("velocity", "acceleration", "angular_rate"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros((n, 3)))

    def __len__(self) -> int:
        return len(self.time)

    @property
    def R_ned_body(self) -> Array:
        """(N, 3, 3) body-to-NED rotations."""
        return rpy_to_matrix(self.roll, self.pitch, self.heading)

    def in_frame(self, frame: LocalFrame, gap_factor: float = DEFAULT_GAP_FACTOR) -> LocalTrajectory:
        """Express this trajectory in a local ENU frame (positions and body-to-local rotations)."""
        p_local = frame.geodetic_to_local(self.lat, self.lon, self.height)
        R_local_body = frame.R_local_ned(self.lat, self.lon) @ self.R_ned_body
        return LocalTrajectory(self.time, p_local, R_local_body, source=self.source,
                               gap_factor=gap_factor)

    def slice_time(self, t0: float, t1: float) -> Trajectory:
        """The epochs with t0 <= time <= t1."""
        keep = (self.time >= t0) & (self.time <= t1)
        return self.select(keep)

    def select(self, keep: NDArray[np.bool_]) -> Trajectory:
        """A trajectory of the chosen epochs (boolean or index array)."""
        fields = ("time", "lat", "lon", "height", "roll", "pitch", "heading", "wander",
                  "velocity", "acceleration", "angular_rate")
        return Trajectory(**{k: getattr(self, k)[keep] for k in fields}, source=self.source,
                          gps_week=self.gps_week)

    def validate(self) -> None:
        """Refuse NaN, non-increasing times and impossible latitudes/longitudes, naming the record."""
        validate_epochs(self.time, self.source)
        for name in ("lat", "lon", "height", "roll", "pitch", "heading", "wander"):
            bad = ~np.isfinite(getattr(self, name))
            if bad.any():
                i = int(np.argmax(bad))
                raise InputError(f"{self.source}: record {i} has a non-finite {name}; "
                                 "the trajectory file is corrupt, export it again")
        bad = (np.abs(self.lat) > np.pi / 2) | (np.abs(self.lon) > 2 * np.pi)
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(
                f"{self.source}: record {i} has latitude {self.lat[i]:.6g} / longitude "
                f"{self.lon[i]:.6g} outside the valid range (radians expected)"
            )
        fix = "the trajectory file is corrupt, export it again"
        bad = (self.height < HEIGHT_RANGE_M[0]) | (self.height > HEIGHT_RANGE_M[1])
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"{self.source}: record {i} has an ellipsoidal height of "
                             f"{self.height[i]:.6g} m; {fix}")
        for name in ("roll", "pitch", "heading", "wander"):
            bad = np.abs(getattr(self, name)) > 2 * np.pi + 1e-9
            if bad.any():
                i = int(np.argmax(bad))
                raise InputError(f"{self.source}: record {i} has a {name} of "
                                 f"{getattr(self, name)[i]:.6g} rad, beyond a full turn; {fix}")
        self._check_speed(fix)

    def _check_speed(self, fix: str) -> None:
        """Refuse a step between records faster than MAX_SPEED_MPS (a corrupt position)."""
        # Great-circle distance on a sphere and the height change: a bound, not geodesy.
        dlat, dlon = np.diff(self.lat), np.angle(np.exp(1j * np.diff(self.lon)))
        mid = (self.lat[1:] + self.lat[:-1]) / 2
        step = np.hypot(EARTH_RADIUS_M * np.hypot(dlat, dlon * np.cos(mid)), np.diff(self.height))
        speed = step / np.diff(self.time)
        bad = speed > MAX_SPEED_MPS
        if bad.any():
            i = int(np.argmax(bad)) + 1
            raise InputError(f"{self.source}: record {i} is {step[i - 1]:.6g} m from the one before "
                             f"({speed[i - 1]:.6g} m/s); {fix}")


def validate_epochs(time: Array, source: str) -> None:
    """Times must be finite and strictly increasing; the message names the first bad record."""
    bad = ~np.isfinite(time)
    if bad.any():
        raise InputError(f"{source}: record {int(np.argmax(bad))} has a non-finite time")
    if len(time) < 2:
        raise InputError(f"{source}: holds {len(time)} record(s); a trajectory needs at least 2")
    step = np.diff(time)
    if np.any(step <= 0):
        i = int(np.argmax(step <= 0)) + 1
        raise InputError(
            f"{source}: time is not increasing at record {i} ({time[i - 1]:.6f} -> {time[i]:.6f}); "
            "sort the file or remove duplicate epochs"
        )


@dataclass
class TrajectoryAccuracy:
    """RMS accuracy of a navigation solution, as an smrmsg file holds it (SI units here).

    Attributes
    ----------
    time : (M,) GPS seconds of the week.
    position_rms : (M, 3) north, east, down position RMS, metres.
    velocity_rms : (M, 3) north, east, down velocity RMS, m/s.
    attitude_rms : (M, 3) roll, pitch, heading RMS, RADIANS (smrmsg stores arc-minutes).
    """

    time: Array
    position_rms: Array
    velocity_rms: Array
    attitude_rms: Array
    source: str = "accuracy"

    def at(self, t: Array) -> tuple[Array, Array]:
        """Position RMS (N, 3, NED m) and attitude RMS (N, 3, rad) at times t, held at the ends.

        Held for at most ``max(1 s, 10 sample steps)`` beyond either end: times further out mean
        that the file does not cover the drive, an InputError naming it.
        """
        t = np.asarray(t, np.float64)
        self.check_covers(t)
        pos = np.stack([np.interp(t, self.time, self.position_rms[:, k]) for k in range(3)], -1)
        att = np.stack([np.interp(t, self.time, self.attitude_rms[:, k]) for k in range(3)], -1)
        return pos, att

    def check_covers(self, t: Array) -> None:
        """Raise an InputError naming the file if the times t reach beyond its ends (see at)."""
        if t.size == 0:
            return
        reach = max(1.0, 10.0 * float(np.median(np.diff(self.time))))
        if t.min() < self.time[0] - reach or t.max() > self.time[-1] + reach:
            raise InputError(
                f"{self.source}: the accuracy file covers {self.time[0]:.3f} .. "
                f"{self.time[-1]:.3f} s but the runs need {t.min():.3f} .. {t.max():.3f} s; use "
                "the smrmsg of this trajectory or remove [trajectory] accuracy"
            )

    def validate(self) -> None:
        """Refuse too few, non-increasing or non-finite epochs and negative or non-finite RMS."""
        validate_epochs(self.time, self.source)
        for name, largest in MAX_RMS.items():
            values = getattr(self, name)
            bad = ~np.isfinite(values).all(axis=1) | (values < 0).any(axis=1)
            if bad.any():
                raise InputError(f"{self.source}: record {int(np.argmax(bad))} has a negative or "
                                 f"non-finite {name.replace('_', ' ')}")
            bad = (values > largest).any(axis=1)
            if bad.any():
                i = int(np.argmax(bad))
                raise InputError(f"{self.source}: record {i} has a {name.replace('_', ' ')} of "
                                 f"{values[i].max():.6g} (SI units), more than any navigation "
                                 "solution; the accuracy file is corrupt, export it again")


@dataclass
class Coverage:
    """Which shot times a trajectory can serve: inside its span and not inside a gap."""

    inside: NDArray[np.bool_]
    before: int
    after: int
    in_gap: int

    @property
    def ok(self) -> bool:
        return bool(self.inside.all())


@dataclass
class ShotNavigation:
    """The navigation at each shot of a run, as the adjustment keeps it.

    IMU positions are float32 offsets from their mean (within 0.03 mm for a run 1 km long), and
    the body-to-local rotations float32 (6e-8 rad, 3 um at 50 m): 48 B a shot instead of 96.
    Un-georeferencing keeps what it interpolated, so that the trajectory is interpolated at
    every shot once (twice took 1.3 s of a 2.3 M-point drive's 13 s).
    """

    origin: Array  # (3,) float64, local ENU
    offset: NDArray[np.float32]  # (N, 3)
    R: NDArray[np.float32]  # (N, 3, 3) body to local

    @classmethod
    def of(cls, p: Array, R: Array) -> ShotNavigation:
        """From positions (N, 3) and rotations (N, 3, 3) in float64 (or R in float32)."""
        p = np.asarray(p, np.float64)
        origin = p.mean(axis=0) if len(p) else np.zeros(3)
        return cls(origin, (p - origin).astype(np.float32), np.asarray(R, np.float32))

    def __len__(self) -> int:
        return len(self.offset)

    def __getstate__(self) -> dict:  # a store's memory maps as their files' names
        return mapped_dict(self.__dict__)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(restored_dict(state))

    def kept(self, keep) -> ShotNavigation:
        """The same with its per-shot arrays passed through ``keep`` (a ShotStore's)."""
        return ShotNavigation(self.origin, keep(self.offset), keep(self.R))


@dataclass
class LocalTrajectory:
    """A trajectory in a local ENU frame, ready for vectorised interpolation.

    Attributes
    ----------
    time : (N,) GPS seconds of week, strictly increasing.
    p_local : (N, 3) IMU positions, local ENU metres.
    R_local_body : (N, 3, 3) body-to-local rotations.
    gap_factor : a step longer than ``gap_factor`` times the median step is a gap, never interpolated.
    """

    time: Array
    p_local: Array
    R_local_body: Array
    source: str = "trajectory"
    gap_factor: float = DEFAULT_GAP_FACTOR
    q_local_body: Array = field(init=False, repr=False)
    gap_after: NDArray[np.bool_] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        validate_epochs(self.time, self.source)
        self.q_local_body = matrix_to_quaternion(self.R_local_body)
        step = np.diff(self.time)
        self.gap_after = step > self.gap_factor * np.median(step)

    @property
    def sample_interval(self) -> float:
        return float(np.median(np.diff(self.time)))

    def gaps(self) -> list[tuple[float, float]]:
        """(start, end) times of every gap."""
        idx = np.flatnonzero(self.gap_after)
        return [(float(self.time[i]), float(self.time[i + 1])) for i in idx]

    def coverage(self, t: Array) -> Coverage:
        """Which of the times t (N,) can be interpolated."""
        t = np.asarray(t, np.float64)
        before = t < self.time[0]
        after = t > self.time[-1]
        seg = np.clip(np.searchsorted(self.time, t, side="right") - 1, 0, len(self.time) - 2)
        in_gap = self.gap_after[seg] & ~before & ~after
        inside = ~(before | after | in_gap)
        return Coverage(inside, int(before.sum()), int(after.sum()), int(in_gap.sum()))

    def served_within(self, t: Array, margin_s: float) -> NDArray[np.bool_]:
        """Which times t (N,) can be interpolated at every time within ``margin_s`` of them:
        their window inside the trajectory's span and meeting no gap (a gap's step counts from
        its first epoch on, as in :meth:`coverage`)."""
        t = np.asarray(t, np.float64)
        lo, hi = t - margin_s, t + margin_s
        ok = (lo >= self.time[0]) & (hi <= self.time[-1])
        gap = np.flatnonzero(self.gap_after)
        if len(gap):
            g0, g1 = self.time[gap], self.time[gap + 1]
            first = np.searchsorted(g1, lo, side="right")  # the first gap ending after lo
            meets = first < len(gap)
            meets[meets] = g0[first[meets]] <= hi[meets]
            ok &= ~meets
        return ok

    def check_coverage(self, t: Array, *, source: str) -> None:
        """Raise a GeoreferenceError naming ``source`` if any time cannot be interpolated."""
        cov = self.coverage(t)
        if cov.ok:
            return
        parts = []
        if cov.before or cov.after:
            parts.append(f"{cov.before + cov.after} shot(s) outside the trajectory "
                         f"{self.time[0]:.3f} .. {self.time[-1]:.3f} s")
        if cov.in_gap:
            parts.append(f"{cov.in_gap} shot(s) inside trajectory gaps")
        tt = np.asarray(t)
        raise GeoreferenceError(
            f"{source}: {' and '.join(parts)} (shots span {tt.min():.3f} .. {tt.max():.3f} s); "
            f"use a trajectory ({self.source}) that covers the run, or check the GPS week/time "
            "encoding"
        )

    def interpolate(self, t: Array, *, source: str = "points", check: bool = True
                    ) -> tuple[Array, Array]:
        """IMU position (N, 3) and body-to-local rotation (N, 3, 3) at times t (N,).

        Raises a GeoreferenceError for any time outside the trajectory or inside a gap (unless
        ``check`` is False: the caller has checked the times, e.g. a whole run before its chunks).
        """
        t = np.asarray(t, np.float64)
        if check:
            self.check_coverage(t, source=source)
        seg = np.clip(np.searchsorted(self.time, t, side="right") - 1, 0, len(self.time) - 2)
        t0, t1 = self.time[seg], self.time[seg + 1]
        alpha = (t - t0) / (t1 - t0)
        p = self.p_local[seg] + alpha[:, None] * self._steps[seg]
        return p, quaternion_to_matrix(self._slerp.at(seg, alpha))

    # What interpolation needs of each epoch step, formed once (about 70 B an epoch; a
    # trajectory's arrays are not changed once it is made).
    @cached_property
    def _steps(self) -> Array:
        return np.diff(self.p_local, axis=0)

    @cached_property
    def _slerp(self) -> SlerpPairs:
        return SlerpPairs.of(self.q_local_body[:-1], self.q_local_body[1:])

    def rates(self, t: Array, *, source: str = "points") -> tuple[Array, Array]:
        """Velocity (N, 3, m/s) and angular rate (N, 3, rad/s, local frame: dR/dt = [w]x R) of
        the interpolation at times t (N,): the derivatives of :meth:`interpolate`, constant
        over each epoch step (linear positions, slerp between the attitudes)."""
        t = np.asarray(t, np.float64)
        self.check_coverage(t, source=source)
        seg = np.clip(np.searchsorted(self.time, t, side="right") - 1, 0, len(self.time) - 2)
        v, w = self._rates
        return v[seg], w[seg]

    @cached_property
    def _rates(self) -> tuple[Array, Array]:
        """Each epoch step's velocity and angular rate (formed once, not at every call)."""
        step = np.diff(self.time)[:, None]
        R = self.R_local_body
        return (self._steps / step, so3_log(R[1:] @ np.swapaxes(R[:-1], -1, -2)) / step)

    def to_trajectory(self, frame: LocalFrame, template: Trajectory) -> Trajectory:
        """Back to geodetic/NED form at the same epochs, keeping ``template``'s other columns."""
        lat, lon, h = frame.local_to_geodetic(self.p_local)
        R_ned_body = np.swapaxes(frame.R_local_ned(lat, lon), -1, -2) @ self.R_local_body
        rpy = matrix_to_rpy(R_ned_body)
        return Trajectory(
            time=self.time.copy(), lat=lat, lon=lon, height=h,
            roll=rpy[:, 0], pitch=rpy[:, 1], heading=rpy[:, 2],
            wander=template.wander.copy(), velocity=template.velocity.copy(),
            acceleration=template.acceleration.copy(), angular_rate=template.angular_rate.copy(),
            source=template.source, gps_week=template.gps_week,
        )


def ned_to_enu(v_ned: Array) -> Array:
    """Reorder (..., 3) vectors from north-east-down to east-north-up."""
    return np.asarray(v_ned) @ R_ENU_NED.T
