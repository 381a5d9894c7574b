"""The drivers-mode world: streams at their rates, images of the true footprint, flight within the limits."""
import numpy as np
import pytest

from uav_ipp_agent.camera import CameraModel
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_sim.driver_world import DriverConfig, DriverWorld
from uav_ipp_sim.kinematics import KinematicLimits
from uav_ipp_sim.sensor import CameraSensor

CONFIG = MissionConfig(n_agents=2, budget=3, seed=5)


def run(world: DriverWorld, seconds: float):
    poses, frames = [], []
    for _ in range(int(round(seconds / world.dt))):
        events = world.step()
        poses += events.poses
        frames += events.frames
    return poses, frames


def test_streams_come_at_their_rates_with_noise_and_jitter():
    drivers = DriverConfig(pose_rate=25.0, camera_rate=12.0, pose_noise=0.05, camera_jitter=0.004)
    world = DriverWorld(CONFIG, drivers)
    poses, frames = run(world, 4.0)
    for uav in range(2):
        stamps = np.array([p.stamp for p in poses if p.uav == uav])
        assert len(stamps) == pytest.approx(4.0 * 25, abs=2)
        assert np.all(np.diff(stamps) > 0)
        errors = np.array([p.position - world.flight.positions[uav] for p in poses if p.uav == uav])
        assert 0.02 < errors.std() < 0.08           # localization noise around the (hovering) truth
        frame_stamps = np.array([f.stamp for f in frames if f.uav == uav])
        assert len(frame_stamps) == pytest.approx(4.0 * 12, abs=2)
        period = np.diff(frame_stamps)
        assert abs(period.mean() - 1 / 12) < 2e-3 and period.std() > 1e-3   # own clock, jittered stamps


def test_frames_are_the_sensor_image_of_the_true_footprint():
    world = DriverWorld(CONFIG, DriverConfig(camera_jitter=0.0, pose_noise=0.0))
    _, frames = run(world, 0.2)
    frame = frames[0]
    # Same truth and footprint through the sensor's own model; the noise draw differs, the covered
    # cells and the accuracy values do not.
    camera, sensor = CameraModel(CONFIG), CameraSensor(CONFIG)
    position = world.flight.positions[frame.uav]
    accuracy = float(camera.accuracy(position[2]))
    values = set(np.unique(frame.likelihood).round(6))
    assert values <= {round(accuracy, 6), round(1 - accuracy, 6), 0.5}
    truth_pixels = sensor.pixel_truth(world.world.truth, camera.footprints(position))[0]
    agree = np.mean((frame.likelihood > 0.5) == (truth_pixels == 1))
    assert agree > accuracy - 0.1


def test_commanded_flight_respects_the_limits_and_hovers_at_the_goal():
    limits = KinematicLimits(max_speed=5.0, max_acceleration=2.0)
    world = DriverWorld(CONFIG, DriverConfig(limits=limits))
    start = world.positions()[0]
    goal = start + np.array([5.0 if start[0] <= 45 else -5.0, 0.0, 0.0])
    assert world.command(0, goal) == ''
    speeds = []
    for _ in range(int(5.0 / world.dt)):
        world.step()
        speeds.append(np.linalg.norm(world.flight.velocities[0]))
    assert max(speeds) <= 5.0 + 1e-9
    assert np.allclose(world.positions()[0], goal, atol=1e-6)
    arrival = np.argmax(np.isclose(speeds, 0.0) & (np.arange(len(speeds)) > 10)) * world.dt
    assert 2.9 < arrival < 3.5   # 5 m hover to hover at 2 m/s^2: 2 sqrt(5 / 2) = 3.16 s


@pytest.mark.parametrize('goal, reason', [((np.nan, 1.0, 5.0), 'finite'), ((80.0, 1.0, 5.0), 'outside'),
                                          ((5.0, 5.0, 40.0), 'altitude'), ((1.0, 2.0), 'finite')])
def test_bad_goals_are_refused_with_a_reason_and_change_nothing(goal, reason):
    world = DriverWorld(CONFIG)
    before = world.flight.waypoints.copy()
    assert reason in world.command(0, goal)
    np.testing.assert_array_equal(world.flight.waypoints, before)
    assert world.goals_accepted[0] == 0


def test_a_failed_uav_hovers_and_its_drivers_stop():
    world = DriverWorld(CONFIG)
    world.fail(1)
    poses, frames = run(world, 1.0)
    assert {p.uav for p in poses} == {0} and {f.uav for f in frames} == {0}
    assert world.command(1, world.positions()[1]) != ''


def test_the_same_seed_gives_the_same_streams():
    a, b = DriverWorld(CONFIG), DriverWorld(CONFIG)
    (pa, fa), (pb, fb) = run(a, 1.0), run(b, 1.0)
    assert [p.stamp for p in pa] == [p.stamp for p in pb]
    assert all(np.array_equal(x.likelihood, y.likelihood) for x, y in zip(fa, fb))
    np.testing.assert_array_equal(a.world.truth, b.world.truth)
