"""How the simulated UAVs move between waypoints: point masses with a speed and an acceleration limit.

The paper's UAVs fly at most 5 m/s and accelerate (or brake) at most 2 m/s^2 (`KinematicLimits`).
`FlightModel` moves n of them: each flies straight toward its commanded waypoint and stops there
(hovers) without overshoot. At every step |v| <= max_speed and |dv/dt| <= max_acceleration: the
acceleration is held constant within a step and the position integrates it exactly, so the limits
also hold between steps. A new command while moving is followed from the current state, within the
same limits (the UAV may then curve, or pass the new waypoint if it cannot stop in time, and comes
back). A rest-to-rest move takes `rest_to_rest_time` up to about two steps. Deterministic, pure numpy.

Tested by ros2_ws/src/uav_ipp_sim/test/test_kinematics.py.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, fields

import numpy as np

_SNAP_SLACK = 1e-9  # m: the remaining distance a last step may absorb on top of |v| dt


@dataclass(frozen=True)
class KinematicLimits:
    """Speed and acceleration limits of one UAV."""

    max_speed: float = 5.0  # m/s
    max_acceleration: float = 2.0  # m/s^2

    def __post_init__(self):
        for field in fields(self):
            value = getattr(self, field.name)
            try:
                ok = math.isfinite(float(value)) and float(value) > 0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f'KinematicLimits.{field.name} must be finite and > 0, got {value!r}')
            object.__setattr__(self, field.name, float(value))


def rest_to_rest_time(distance: float, limits: KinematicLimits) -> float:
    """Shortest time to fly `distance` metres from hover to hover (triangular or trapezoidal speed profile)."""
    distance = float(distance)
    if not (math.isfinite(distance) and distance >= 0):
        raise ValueError(f'rest_to_rest_time: distance must be finite and >= 0, got {distance!r}')
    v, a = limits.max_speed, limits.max_acceleration
    if distance >= v * v / a:  # reaches max_speed: accelerate, cruise, brake
        return distance / v + v / a
    return 2.0 * math.sqrt(distance / a)  # triangle: peak speed sqrt(a d) < max_speed


def _finite_array(value, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    array = np.array(value, dtype=np.float64)
    if array.ndim != len(shape) or any(s is not None and s != t for s, t in zip(shape, array.shape)):
        raise ValueError(f'{what}: expected shape {tuple("n" if s is None else s for s in shape)}, got {array.shape}')
    if not np.all(np.isfinite(array)):
        raise ValueError(f'{what}: must be finite')
    return array


def _read_only(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


class FlightModel:
    """n point-mass UAVs. Each flies toward its commanded waypoint along the straight line and stops there
    (hovers) without overshoot; |v| <= max_speed and |dv/dt| <= max_acceleration at every step; a new
    command while moving is followed from the current state (still within the limits)."""

    def __init__(self, positions, limits: KinematicLimits | None = None):
        self.limits = limits if limits is not None else KinematicLimits()
        self._p = _finite_array(positions, (None, 3), 'FlightModel positions')
        self._v = np.zeros_like(self._p)
        self._w = self._p.copy()  # starts hovering where it is

    @property
    def n(self) -> int:
        """Number of UAVs."""
        return self._p.shape[0]

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) metres, read-only (a later step does not change an array already returned)."""
        return _read_only(self._p)

    @property
    def velocities(self) -> np.ndarray:
        """(n, 3) m/s, read-only."""
        return _read_only(self._v)

    @property
    def waypoints(self) -> np.ndarray:
        """(n, 3) the commanded waypoints, read-only."""
        return _read_only(self._w)

    def command(self, i: int, waypoint) -> None:
        """Send UAV i toward `waypoint` (finite (3,)); it is followed from the UAV's current state."""
        i = operator.index(i)
        if not 0 <= i < self.n:
            raise IndexError(f'FlightModel.command: UAV {i} out of range (n = {self.n})')
        waypoints = self._w.copy()
        waypoints[i] = _finite_array(waypoint, (3,), 'FlightModel.command waypoint')
        self._w = waypoints

    def distance_to_waypoint(self) -> np.ndarray:
        """(n,) metres left to each UAV's waypoint."""
        return np.linalg.norm(self._w - self._p, axis=1)

    def hovering(self, tol: float = 1e-6) -> np.ndarray:
        """(n,) bool: at the waypoint (within tol metres) with zero velocity (within tol m/s)."""
        return (self.distance_to_waypoint() <= tol) & (np.linalg.norm(self._v, axis=1) <= tol)

    def step(self, dt: float) -> None:
        """Advance every UAV by dt seconds (dt > 0).

        The new velocity moves toward the desired one by at most max_acceleration * dt. The desired
        velocity points at the waypoint with the largest speed from which full braking (under this exact
        integration) still stops at the waypoint: v'^2 / (2 a) + v' dt / 2 <= d - v dt / 2, with v the
        current speed toward the waypoint. A UAV that can stop within this step (|v| <= a dt and
        d <= |v| dt) is placed on its waypoint at rest."""
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f'FlightModel.step: dt must be finite and > 0, got {dt!r}')
        v_max, a = self.limits.max_speed, self.limits.max_acceleration
        offset = self._w - self._p
        d = np.linalg.norm(offset, axis=1)
        direction = np.divide(offset, d[:, None], out=np.zeros_like(offset), where=d[:, None] > 0)
        speed = np.linalg.norm(self._v, axis=1)
        toward = np.einsum('ij,ij->i', self._v, direction)
        reserve = d - 0.5 * toward * dt
        brake_speed = 0.5 * (np.sqrt(np.maximum(a * a * dt * dt + 8.0 * a * reserve, 0.0)) - a * dt)
        desired = direction * np.clip(brake_speed, 0.0, v_max)[:, None]
        change = desired - self._v
        change_norm = np.linalg.norm(change, axis=1)
        scale = np.minimum(1.0, np.divide(a * dt, change_norm, out=np.ones_like(d), where=change_norm > 0))
        velocity = self._v + change * scale[:, None]
        position = self._p + 0.5 * (self._v + velocity) * dt
        snap = (speed <= a * dt) & (d <= speed * dt + _SNAP_SLACK)
        self._p = np.where(snap[:, None], self._w, position)
        self._v = np.where(snap[:, None], 0.0, velocity)
