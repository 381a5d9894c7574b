"""FlightModel keeps the paper's limits (5 m/s, 2 m/s^2), stops on its waypoint, and is near time-optimal."""
from __future__ import annotations

import math

import numpy as np
import pytest

from uav_ipp_sim.kinematics import FlightModel, KinematicLimits, rest_to_rest_time

DT = 0.01
LIMITS = KinematicLimits()
TOL = 1e-9


def fly(model: FlightModel, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Step `steps` times; (positions, velocities) after each step, shapes (steps + 1, n, 3) with the start."""
    positions, velocities = [model.positions.copy()], [model.velocities.copy()]
    for _ in range(steps):
        model.step(DT)
        positions.append(model.positions.copy())
        velocities.append(model.velocities.copy())
    return np.array(positions), np.array(velocities)


def assert_within_limits(positions: np.ndarray, velocities: np.ndarray, limits: KinematicLimits = LIMITS):
    speed = np.linalg.norm(velocities, axis=-1)
    accel = np.linalg.norm(np.diff(velocities, axis=0), axis=-1) / DT
    travelled = np.linalg.norm(np.diff(positions, axis=0), axis=-1) / DT
    assert speed.max() <= limits.max_speed + TOL
    assert accel.max() <= limits.max_acceleration + TOL
    assert travelled.max() <= limits.max_speed + TOL  # no jumps: the positions move no faster either


def rest_to_rest(distance: float, direction=(1.0, 0.0, 0.0)):
    """Fly one UAV `distance` along `direction` from hover: (time until it hovers on the waypoint, positions,
    velocities, distance along the direction), the arrays per step from the start."""
    direction = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    start = np.array([3.0, -4.0, 15.0])
    target = start + distance * direction
    model = FlightModel(start[None], LIMITS)
    model.command(0, target)
    positions, velocities = fly(model, math.ceil((rest_to_rest_time(distance, LIMITS) + 1.0) / DT))
    positions, velocities = positions[:, 0], velocities[:, 0]
    arrived = np.flatnonzero(np.all(positions == target, axis=1) & ~velocities.any(axis=1))
    assert arrived.size and model.hovering()[0]
    assert np.all(np.all(positions[arrived[0]:] == target, axis=1))  # and stays there
    return arrived[0] * DT, positions, velocities, (positions - start) @ direction


def test_rest_to_rest_time():
    assert rest_to_rest_time(5.0, LIMITS) == pytest.approx(2 * math.sqrt(5 / 2))
    assert rest_to_rest_time(50.0, LIMITS) == pytest.approx(50 / 5 + 5 / 2)
    assert rest_to_rest_time(12.5, LIMITS) == pytest.approx(5.0)  # just reaches 5 m/s
    assert rest_to_rest_time(0.0, LIMITS) == 0.0
    with pytest.raises(ValueError, match='distance'):
        rest_to_rest_time(-1.0, LIMITS)


def test_short_move_is_a_triangle():
    duration, _, velocities, along = rest_to_rest(5.0)
    assert duration == pytest.approx(2 * math.sqrt(5 / 2), abs=2 * DT)
    peak = np.linalg.norm(velocities, axis=-1).max()
    assert peak < LIMITS.max_speed and peak == pytest.approx(math.sqrt(2 * 5), abs=0.05)  # sqrt(a d)
    assert along.max() <= 5.0 + 1e-6 and np.all(np.diff(along) >= -1e-12)  # no overshoot, never backs up


def test_long_move_cruises_at_max_speed():
    duration, _, velocities, along = rest_to_rest(50.0, direction=(1.0, 2.0, -0.5))
    assert duration == pytest.approx(50 / 5 + 5 / 2, abs=2 * DT)
    speed = np.linalg.norm(velocities, axis=-1)
    assert speed.max() == pytest.approx(LIMITS.max_speed, abs=1e-9)
    assert (speed > LIMITS.max_speed - 1e-9).sum() * DT == pytest.approx(50 / 5 - 5 / 2, abs=3 * DT)
    assert along.max() <= 50.0 + 1e-6


@pytest.mark.parametrize('distance', [1e-5, 3e-3, 0.2, 1.0, 12.5, 20.0])
def test_any_distance_is_near_optimal_without_overshoot(distance):
    duration, positions, velocities, along = rest_to_rest(distance, direction=(0.0, -1.0, 1.0))
    assert rest_to_rest_time(distance, LIMITS) - 1e-9 <= duration <= rest_to_rest_time(distance, LIMITS) + 2 * DT
    assert along.max() <= distance + 1e-6
    assert_within_limits(positions[:, None], velocities[:, None])


def test_limits_hold_over_random_commands_and_re_commands():
    rng = np.random.default_rng(7)
    n = 6
    model = FlightModel(rng.uniform(0, 100, (n, 3)), LIMITS)
    positions, velocities = [model.positions.copy()], [model.velocities.copy()]
    for _ in range(40):  # a new waypoint for some UAVs every 0.5 s, mostly mid-flight
        for i in np.flatnonzero(rng.random(n) < 0.5):
            model.command(int(i), model.positions[i] + rng.uniform(-30, 30, 3))
        p, v = fly(model, 50)
        positions.extend(p[1:])
        velocities.extend(v[1:])
    positions, velocities = np.array(positions), np.array(velocities)
    assert_within_limits(positions, velocities)
    assert np.linalg.norm(velocities, axis=-1).max() > 4.0  # the test did exercise fast flight
    fly(model, 3000)  # and everyone settles on the last command
    assert model.hovering().all()
    np.testing.assert_array_equal(model.positions, model.waypoints)


def test_other_limits_are_respected():
    limits = KinematicLimits(max_speed=1.5, max_acceleration=0.5)
    model = FlightModel([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]], limits)
    model.command(0, [10.0, -3.0, 2.0])
    model.command(1, [5.0, 5.0, 9.0])
    p, v = fly(model, 400)
    model.command(0, [0.0, 0.0, 0.0])  # turn back mid-flight
    p2, v2 = fly(model, 3000)
    assert_within_limits(np.concatenate([p, p2[1:]]), np.concatenate([v, v2[1:]]), limits)
    assert model.hovering().all()


def test_hovering_uavs_stay_put():
    start = np.array([[1.0, 2.0, 3.0], [-4.0, 5.5, 15.0], [0.0, 0.0, 0.0]])
    model = FlightModel(start, LIMITS)
    assert model.hovering().all()
    model.command(2, [40.0, 0.0, 0.0])
    positions, velocities = fly(model, 200)
    np.testing.assert_array_equal(positions[:, :2], np.broadcast_to(start[:2], (201, 2, 3)))
    assert not velocities[:, :2].any()
    assert model.hovering().tolist() == [True, True, False]
    np.testing.assert_array_equal(model.distance_to_waypoint()[:2], [0.0, 0.0])


def test_state_arrays_are_snapshots():
    model = FlightModel(np.zeros((1, 3)), LIMITS)
    before = model.positions
    model.command(0, [1.0, 0.0, 0.0])
    model.step(DT)
    assert not before.any() and model.positions[0, 0] > 0
    with pytest.raises(ValueError):
        model.positions[0, 0] = 1.0  # read-only


@pytest.mark.parametrize('field, value', [('max_speed', 0.0), ('max_speed', -5.0), ('max_acceleration', math.nan),
                                          ('max_acceleration', math.inf), ('max_speed', 'fast')])
def test_invalid_limits_raise(field, value):
    with pytest.raises(ValueError, match=field):
        KinematicLimits(**{field: value})


def test_invalid_commands_and_steps_raise():
    model = FlightModel(np.zeros((2, 3)), LIMITS)
    for bad in ([1.0, 2.0], [1.0, 2.0, math.nan], [[1.0, 2.0, 3.0]], [1.0, math.inf, 0.0]):
        with pytest.raises(ValueError):
            model.command(0, bad)
    with pytest.raises(IndexError):
        model.command(2, [0.0, 0.0, 0.0])
    for dt in (0.0, -0.01, math.nan):
        with pytest.raises(ValueError, match='dt'):
            model.step(dt)
    with pytest.raises(ValueError):
        FlightModel(np.zeros((2, 2)), LIMITS)
    with pytest.raises(ValueError):
        FlightModel([[0.0, math.nan, 0.0]], LIMITS)
    np.testing.assert_array_equal(model.waypoints, np.zeros((2, 3)))  # failed commands changed nothing
