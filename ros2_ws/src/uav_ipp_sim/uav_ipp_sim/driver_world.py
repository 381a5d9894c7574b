"""One mission as real drivers would present it, free of ROS: the core of `sim_node` in drivers mode.

Lock-step (`world.World`) teleports UAVs between lattice nodes and hands each agent one image per step.
Here time is continuous and nothing waits for the agents:

* UAVs fly to their commanded waypoints under the paper's kinematics (`kinematics.FlightModel`: at most
  5 m/s and 2 m/s^2 by default) and hover there; physics advances in fixed steps of 1 / physics_rate;
* every UAV's localization publishes a pose at `pose_rate`, the true position plus Gaussian noise of
  `pose_noise` metres per axis, stamped with the sample time;
* every UAV's camera runs on its own clock at `camera_rate` (a random phase per UAV): each frame is the
  sim's noisy classifier image of the footprint under the UAV's *true* position at the exposure time
  (`sensor.CameraSensor.measure_poses`), stamped with the exposure time plus Gaussian jitter of
  `camera_jitter` seconds; frames come whether the UAV hovers or flies;
* commanded goals are checked at the boundary (`check_goal`): finite, inside the area and the altitude
  band, else refused with the reason.

Terrain, start nodes and sensor noise come from the same seeded streams as lock-step
(`world.mission_rngs`); pose noise, camera phases and jitter from a stream of their own, so a seed fixes
the sim's side. What the agents do depends on when their messages arrive, so a drivers-mode mission is
repeatable in distribution, not bit for bit (lock-step is the bit-exact mode).
Tested by uav_ipp_sim/test/test_driver_world.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from uav_ipp_agent.mission import MissionConfig

from .kinematics import FlightModel, KinematicLimits
from .world import World

_DRIVERS_STREAM = 101   # spawn_key of the drivers' noise stream (pose noise, camera phases, jitter)


@dataclass(frozen=True)
class DriverConfig:
    """Rates (Hz of sim time), noise and kinematics of the simulated drivers."""

    physics_rate: float = 50.0
    pose_rate: float = 25.0
    pose_noise: float = 0.02        # m, std per axis of the localization estimate
    camera_rate: float = 12.0
    camera_jitter: float = 0.004    # s, std of an image stamp around its exposure time
    limits: KinematicLimits = field(default_factory=KinematicLimits)

    def __post_init__(self):
        for name in ('physics_rate', 'pose_rate', 'camera_rate'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'{name}: {value} must be a positive rate')
        for name in ('pose_noise', 'camera_jitter'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f'{name}: {value} must be >= 0')
        if self.pose_rate > self.physics_rate or self.camera_rate > self.physics_rate:
            raise ValueError('pose_rate and camera_rate must not exceed physics_rate')


@dataclass
class PoseSample:
    uav: int
    stamp: float                    # s of sim time
    position: np.ndarray            # (3,) m in `map`: true position + localization noise


@dataclass
class CameraFrame:
    uav: int
    stamp: float                    # s: exposure time + jitter
    likelihood: np.ndarray          # (P, P) float32


@dataclass
class DriverEvents:
    """What the drivers emitted during one physics step."""

    poses: list[PoseSample] = field(default_factory=list)
    frames: list[CameraFrame] = field(default_factory=list)


class DriverWorld:
    """Truth, true flight and driver streams of one mission (module doc)."""

    def __init__(self, config: MissionConfig, drivers: DriverConfig | None = None):
        self.config = config
        self.drivers = drivers or DriverConfig()
        self.world = World(config)          # truth, interest, start nodes, sensor and its noise stream
        n = config.n_agents
        self.flight = FlightModel(self.world.positions(), self.drivers.limits)
        self.rng = np.random.default_rng(np.random.SeedSequence(int(config.seed), spawn_key=(_DRIVERS_STREAM,)))
        self.dt = 1.0 / self.drivers.physics_rate
        self.tick = 0
        self.live = np.ones(n, dtype=bool)
        self._next_pose = self.rng.uniform(0.0, 1.0 / self.drivers.pose_rate, n)
        self._next_frame = self.rng.uniform(0.0, 1.0 / self.drivers.camera_rate, n)
        altitudes = np.asarray(config.altitudes, dtype=np.float64)
        self.altitude_band = (float(altitudes.min()), float(altitudes.max()))
        self.trajectory_t: list[float] = [0.0]
        self.trajectory: list[np.ndarray] = [self.flight.positions.copy()]
        self.goals_accepted = np.zeros(n, dtype=np.int64)

    @property
    def time(self) -> float:
        """Sim time (s) of the current physics state."""
        return self.tick * self.dt

    def positions(self) -> np.ndarray:
        """(n, 3) true positions now."""
        return self.flight.positions.copy()

    def fail(self, uav: int) -> None:
        """A UAV whose agent died: it hovers where it is and its drivers stop."""
        self.live[uav] = False
        self.flight.command(uav, self.flight.positions[uav])

    def check_goal(self, goal, tolerance: float = 0.5) -> str:
        """Why a commanded goal (3,) m cannot be flown ('' when it can)."""
        g = np.asarray(goal, dtype=np.float64).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            return f'goal {g.tolist()} is not a finite 3D position'
        area = self.config.area_size
        if not (-tolerance <= g[0] <= area + tolerance and -tolerance <= g[1] <= area + tolerance):
            return f'goal ({g[0]:.2f}, {g[1]:.2f}) m is outside the {area:g} m area'
        low, high = self.altitude_band
        if not low - tolerance <= g[2] <= high + tolerance:
            return f'goal altitude {g[2]:.2f} m is outside {low:g} .. {high:g} m'
        return ''

    def command(self, uav: int, goal) -> str:
        """Send UAV `uav` to `goal` (m); returns the refusal reason, '' when accepted."""
        problem = self.check_goal(goal)
        if not problem and not self.live[uav]:
            problem = f'uav{uav} is not live'
        if problem:
            return problem
        self.flight.command(uav, np.asarray(goal, dtype=np.float64))
        self.goals_accepted[uav] += 1
        return ''

    def step(self) -> DriverEvents:
        """Advance one physics step; the pose samples and camera frames due in it."""
        self.flight.step(self.dt)
        self.tick += 1
        t = self.time
        events = DriverEvents()
        d = self.drivers
        pose_due = np.flatnonzero(self.live & (self._next_pose <= t + 1e-9))
        for uav in pose_due:
            noise = self.rng.normal(0.0, d.pose_noise, 3) if d.pose_noise > 0 else np.zeros(3)
            events.poses.append(PoseSample(int(uav), t, self.flight.positions[uav] + noise))
            self._next_pose[uav] += 1.0 / d.pose_rate
        frame_due = np.flatnonzero(self.live & (self._next_frame <= t + 1e-9))
        if frame_due.size:
            _, images = self.world.sensor.measure_poses(self.world.truth, self.flight.positions[frame_due],
                                                        self.world.rngs['sensor'])
            jitter = self.rng.normal(0.0, d.camera_jitter, frame_due.size) if d.camera_jitter > 0 else \
                np.zeros(frame_due.size)
            for k, uav in enumerate(frame_due):
                events.frames.append(CameraFrame(int(uav), max(t + float(jitter[k]), 0.0), images[k]))
                self._next_frame[uav] += 1.0 / d.camera_rate
        if pose_due.size:
            self.trajectory_t.append(t)
            self.trajectory.append(self.flight.positions.copy())
        return events

    def record(self) -> dict:
        """Arrays describing the mission's sim side (what the sim node writes to its record)."""
        return {
            'mode': np.str_('drivers'), 'seed': np.int64(self.config.seed), 'scenario': np.str_(self.world.scenario),
            'n_agents': np.int64(self.config.n_agents), 'budget': np.int64(self.config.budget),
            'truth': self.world.truth, 'interest': self.world.interest,
            'trajectory_t': np.asarray(self.trajectory_t, dtype=np.float64),
            'trajectory': np.asarray(self.trajectory, dtype=np.float64),            # (K, N, 3) true positions
            'start_positions': self.world.positions(),
            'goals_accepted': self.goals_accepted.copy(),
            'failed_agents': np.flatnonzero(~self.live).astype(np.int64),
            'sim_time_s': np.float64(self.time),
            'area_size': np.float64(self.config.area_size),
        }
