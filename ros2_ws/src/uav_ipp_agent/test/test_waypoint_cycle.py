"""The own-clock waypoint cycle (uav_ipp_agent.waypoint_cycle) and the OnboardAgent's drivers mode
(fuse_on_arrival): pose / image / packet streams in, one measurement per reached waypoint out."""
from __future__ import annotations

import math

import numpy as np
import pytest

from uav_ipp_agent.belief import quantize_increments
from uav_ipp_agent.camera import CameraModel, likelihood_to_logodds
from uav_ipp_agent.lattice import EAST, Lattice
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_agent.onboard import OnboardAgent, make_decider
from uav_ipp_agent.packets import RELAY_SENDER_ID, TeamPacket, encode_patch
from uav_ipp_agent.rejections import (
    DUPLICATE_PACKETS,
    FUSED_PACKETS,
    REJECTED_IMAGES,
    REJECTED_PACKETS,
    REJECTED_POSES,
    Rejected,
)
from uav_ipp_agent.waypoint_cycle import CYCLE_COUNTERS, CycleConfig, CycleState, WaypointCycle

START = np.array([1, 1, 0])                 # UAV 0 starts on this node
POSE_DT, IMAGE_DT = 1 / 20, 1 / 30


def small_config(**changes):
    return MissionConfig(**{'n_agents': 2, 'budget': 4, 'seed': 2, 'area_size': 20.0, 'grid_size': 40, **changes})


def image(config, value=0.8):
    return np.full((config.camera.pixels, config.camera.pixels), value, np.float32)


def make_cycle(planner='greedy', **cycle_changes):
    config = small_config()
    core = OnboardAgent(config, 0, make_decider(planner, config, 0), fuse_on_arrival=True)
    return WaypointCycle(core, CycleConfig(**cycle_changes)), config


def start_position(config):
    return Lattice.from_config(config).position(START)


def teammate_packet(config, node, sender=1, sequence=0, step=0, value=0.8):
    lattice, camera = Lattice.from_config(config), CameraModel(config)
    fp = camera.footprints(lattice.position(node))
    codes, scale, _ = quantize_increments(likelihood_to_logodds(image(config, value), config.belief.logodds_clip))
    return TeamPacket(sender, sequence, step, lattice.position(node), config.budget - step,
                      (encode_patch(fp, codes, scale),))


class Streams:
    """A 20 Hz pose stream and a 30 Hz image stream on one clock, fed to a cycle in stamp order."""

    def __init__(self, cycle, config):
        self.cycle, self.config = cycle, config
        self.k_pose = self.k_image = 0
        self.outputs = []

    def run(self, until: float, pose_at):
        while True:
            t_pose, t_image = self.k_pose * POSE_DT, self.k_image * IMAGE_DT
            t = min(t_pose, t_image)
            if t > until:
                return
            if t_pose <= t_image:
                out = self.cycle.on_pose(t_pose, pose_at(t_pose), 'map', now=t_pose)
                self.k_pose += 1
            else:
                out = self.cycle.on_image(t_image, image(self.config), now=t_image)
                self.k_image += 1
            self.cycle.on_tick(t)
            self.outputs.append((t, out))

    def goals(self):
        return [(t, out) for t, out in self.outputs if out.goal is not None]


def test_hover_and_streams_give_one_measurement_per_waypoint():
    cycle, config = make_cycle()
    core, streams = cycle.core, Streams(cycle, config)
    here = start_position(config)
    streams.run(1.0, lambda t: here)                          # hover on the start node
    assert cycle.counts['measurements'] == 1 and core.step == 0
    assert cycle.state == CycleState.FLYING                   # the step-0 decision's goal is commanded
    (t_goal, first), = streams.goals()
    assert first.packet is not None and first.packet.step == 0
    assert first.goal_stamp is not None and first.goal_stamp <= t_goal
    assert first.goal_stamp >= 0.3                            # not before the settle time ran out
    np.testing.assert_allclose(cycle.waypoint, first.goal)
    # Keep hovering on the old node: the UAV is away from the commanded waypoint, nothing is spent.
    in_flight = cycle.counts['images_in_flight']
    streams.run(3.0, lambda t: here)
    assert core.step == 0 and cycle.counts['measurements'] == 1
    assert cycle.counts['images_in_flight'] > in_flight + 50

    # Fly to every commanded goal in 1 s, then hover there.
    for _ in range(config.budget):
        t0 = streams.outputs[-1][0]
        start, goal = here.copy(), cycle.waypoint

        def pose_at(t, t0=t0, start=start, goal=goal):
            w = min(max((t - t0) / 1.0, 0.0), 1.0)
            return (1 - w) * start + w * goal

        before = len(streams.goals())
        streams.run(t0 + 2.0, pose_at)
        here = goal
        if cycle.state == CycleState.DONE:
            break
        assert len(streams.goals()) == before + 1
    assert cycle.state == CycleState.DONE and core.done
    assert cycle.counts['measurements'] == config.budget + 1 == core.step + 1
    assert cycle.counts['waypoints_reached'] == config.budget + 1
    assert sum(out.finished for _, out in streams.outputs) == 1
    assert sum(out.packet is not None for _, out in streams.outputs) == config.budget + 1
    assert len(core.decisions) == config.budget and len(core.node_history) == config.budget + 1
    # Every step measured on a distinct commanded node, each one a lattice move from the last.
    moves = np.abs(np.diff(np.asarray(core.node_history), axis=0)).sum(axis=1)
    assert (moves == 1).all()
    streams.run(streams.outputs[-1][0] + 0.5, lambda t: here)
    assert cycle.counts['images_after_mission'] > 0 and cycle.counts['measurements'] == config.budget + 1
    assert 0.0 < cycle.last_decision_latency_s < 5.0


def arrive(cycle, position, t_end=0.3, dt=0.1):
    """Hover at `position` from t=0 until CAPTURE (poses every dt up to t_end); returns the last stamp."""
    t = 0.0
    for k in range(int(round(t_end / dt)) + 1):
        t = k * dt
        cycle.on_pose(t, position, 'map', now=t)
    assert cycle.state == CycleState.CAPTURE
    return t


def test_skewed_images_are_dropped_and_a_pending_image_waits_for_the_next_pose():
    cycle, config = make_cycle()
    here = start_position(config)
    t = arrive(cycle, here)                                   # CAPTURE at t = 0.3
    assert cycle.on_image(t + 0.05, image(config), now=t + 0.05).packet is None   # pending: no pose after yet
    assert cycle.on_pose(t + 0.15, here, 'map', now=t + 0.15).packet is None      # 0.1 s after: too far
    assert cycle.counts['images_skewed'] == 1 and cycle.counts['measurements'] == 0
    assert cycle.on_image(t + 0.25, image(config), now=t + 0.25).packet is None   # 0.1 s after the pose
    assert cycle.counts['images_skewed'] == 2 and cycle.core.step == -1
    t = t + 0.15
    assert cycle.on_image(t + 0.04, image(config), now=t + 0.05).packet is None   # pending
    out = cycle.on_pose(t + 0.08, here + [0.0, 0.1, 0.0], 'map', now=t + 0.08)
    assert out.packet is not None and out.goal_stamp == pytest.approx(t + 0.04)
    assert cycle.counts['measurements'] == 1 and cycle.counts['images_skewed'] == 2
    # The packet carries the pose interpolated at the image stamp: 0.04 of the 0.08 s -> halfway.
    np.testing.assert_allclose(out.packet.position, here + [0.0, 0.05, 0.0])


def test_pose_is_interpolated_at_the_image_stamp():
    cycle, config = make_cycle()
    here = start_position(config)
    arrive(cycle, here, t_end=0.4)                            # poses 0.0 .. 0.4
    a, b = here + [0.1, 0.0, -0.1], here + [-0.1, 0.2, 0.1]
    cycle.on_pose(0.5, a, 'map', now=0.5)
    cycle.on_pose(0.6, b, 'map', now=0.6)
    out = cycle.on_image(0.55, image(config), now=0.6)
    assert out.packet is not None
    np.testing.assert_allclose(out.packet.position, (a + b) / 2)
    np.testing.assert_allclose(cycle.core.position, (a + b) / 2)
    assert cycle.state == CycleState.FLYING


def test_images_before_arrival_or_off_the_waypoint_are_not_measured():
    cycle, config = make_cycle()
    here = start_position(config)
    arrive(cycle, here)
    cycle.on_image(0.25, image(config), now=0.35)             # taken while still settling
    assert cycle.counts['images_before_arrival'] == 1
    for t in (0.4, 0.5, 0.6):                                 # drifted 0.4 m off the node
        cycle.on_pose(t, here + [0.4, 0.0, 0.0], 'map', now=t)
    cycle.on_image(0.55, image(config), now=0.6)
    assert cycle.counts['images_off_waypoint'] == 1
    assert cycle.counts['measurements'] == 0 and cycle.core.step == -1 and cycle.state == CycleState.CAPTURE


def test_unreached_waypoint_is_re_commanded_then_held():
    cycle, config = make_cycle(waypoint_timeout=1.0, max_waypoint_retries=2)
    here = start_position(config)
    out = cycle.on_pose(0.0, here + [1.0, 0.0, 0.0], 'map', now=0.0)  # 1 m off the start node
    np.testing.assert_allclose(out.goal, here)
    assert out.goal_stamp is None and cycle.state == CycleState.FLYING
    outputs = []
    for k in range(1, 60):                                    # stuck: same pose, 10 Hz, ticks in between
        t = k * 0.1
        cycle.on_pose(t, here + [1.0, 0.0, 0.0], 'map', now=t)
        outputs.append(cycle.on_tick(t + 0.05))
    recommands = [o for o in outputs if o.goal is not None]
    assert len(recommands) == 2 and all(np.allclose(o.goal, here) for o in recommands)
    assert 'retry 1 of 2' in recommands[0].event and 'retry 2 of 2' in recommands[1].event
    finished = [o for o in outputs if o.finished]
    assert len(finished) == 1 and 'holding' in finished[0].event and finished[0].goal is None
    assert cycle.state == CycleState.HOLDING and cycle.counts['waypoint_timeouts'] == 3
    assert cycle.on_tick(100.0) == type(out)()                # nothing happens any more
    cycle.on_image(5.9, image(config), now=5.9)
    assert cycle.counts['images_after_mission'] == 1 and cycle.core.step == -1


def test_rejected_poses_change_nothing():
    cycle, config = make_cycle()
    here = start_position(config)
    bad = {
        'frame': (0.0, here, 'odom'),
        'nan': (0.0, here + [np.nan, 0.0, 0.0], 'map'),
        '2d': (0.0, here[:2], 'map'),
        'stale': (-1.5, here, 'map'),
        'future': (1.5, here, 'map'),
        'outside': (0.0, np.array([config.area_size + 1.0, 5.0, 5.0]), 'map'),
        'too high': (0.0, np.array([5.0, 5.0, 40.0]), 'map'),
        'nan stamp': (math.nan, here, 'map'),
    }
    for phase in ('waiting', 'flying'):
        if phase == 'flying':
            cycle.on_pose(0.0, here + [1.0, 0.0, 0.0], 'map', now=0.0)
        state, waypoint, buffer = cycle.state, cycle.waypoint, cycle.pose_buffer
        for name, (stamp, position, frame) in bad.items():
            before = cycle.core.counts[REJECTED_POSES]
            with pytest.raises(Rejected) as caught:
                cycle.on_pose(stamp, position, frame, now=0.0)
            assert caught.value.counter == REJECTED_POSES, name
            assert cycle.core.counts[REJECTED_POSES] == before + 1, name
            assert cycle.core.last_rejection == str(caught.value)
            assert cycle.state == state, name
            assert (cycle.waypoint is None) == (waypoint is None), name
            if waypoint is not None:
                np.testing.assert_array_equal(cycle.waypoint, waypoint)
            assert len(cycle.pose_buffer) == len(buffer), name
    assert cycle.core.counts[REJECTED_POSES] == 2 * len(bad)
    # An older stamp than the newest buffered one is ignored (counted, not rejected).
    cycle.on_pose(-0.1, here, 'map', now=0.0)
    assert cycle.counts['out_of_order_poses'] == 1 and len(cycle.pose_buffer) == 1


def test_stale_and_future_images_are_rejected():
    cycle, config = make_cycle()
    here = start_position(config)
    arrive(cycle, here)
    for stamp in (-1.0, 1.5, math.inf):
        with pytest.raises(Rejected) as caught:
            cycle.on_image(stamp, image(config), now=0.35)
        assert caught.value.counter == REJECTED_IMAGES
    assert cycle.core.counts[REJECTED_IMAGES] == 3
    assert cycle.counts['measurements'] == 0 and cycle.state == CycleState.CAPTURE
    assert sum(cycle.counts[name] for name in CYCLE_COUNTERS if name.startswith('images')) == 0


def test_pose_buffer_keeps_only_the_recent_history():
    cycle, config = make_cycle(pose_history=0.5)
    here = start_position(config)
    for k in range(21):
        cycle.on_pose(k * 0.1, here, 'map', now=k * 0.1)
    stamps = [t for t, _ in cycle.pose_buffer]
    assert stamps[-1] == pytest.approx(2.0) and stamps[0] >= 1.5 - 1e-9 and len(stamps) == 6


def test_cycle_config_and_core_mode_are_checked():
    for field, value in (('settle_time', 0.0), ('arrival_tolerance', -1.0), ('max_stamp_age', math.inf),
                         ('waypoint_timeout', math.nan), ('max_waypoint_retries', -1)):
        with pytest.raises(ValueError, match=field):
            CycleConfig(**{field: value})
    config = small_config()
    with pytest.raises(ValueError, match='fuse_on_arrival'):
        WaypointCycle(OnboardAgent(config, 0, make_decider('greedy', config, 0)), CycleConfig())


# ---- OnboardAgent: fuse_on_arrival (drivers mode) against the default lock-step mode ---------------------

def measured_agent(config, fuse_on_arrival):
    agent = OnboardAgent(config, 0, make_decider('lawnmower', config, 0), fuse_on_arrival=fuse_on_arrival)
    agent.measure(Lattice.from_config(config).position(START), image(config))
    return agent


def test_lock_step_mode_is_unchanged():
    config = small_config()
    agent = measured_agent(config, False)
    entropy = agent.belief.total_entropy
    assert agent.receive(teammate_packet(config, START + [1, 0, 0]))
    assert agent.belief.total_entropy == entropy               # buffered, not fused before the round closes
    assert agent.receive(TeamPacket(RELAY_SENDER_ID, 0, 0, np.zeros(3), 0)) and agent.round_closed
    decision = agent.decide()
    assert decision.heard == (1,) and agent.counts[FUSED_PACKETS] == 1 and not decision.action_mask[EAST]
    assert agent.belief.total_entropy < entropy
    with pytest.raises(Rejected, match='stale'):
        agent.receive(teammate_packet(config, START + [1, 0, 0], sequence=1, step=0))


def test_fuse_on_arrival_fuses_at_once_and_masks_fresh_teammates():
    config = small_config()
    agent = measured_agent(config, True)
    entropy = agent.belief.total_entropy
    packet = teammate_packet(config, START + [1, 0, 0])
    assert agent.receive(packet) and agent.counts[FUSED_PACKETS] == 1
    assert agent.belief.total_entropy < entropy and agent.awaiting_round   # fused before decide
    fused = agent.belief.logodds.copy()
    assert not agent.receive(packet) and agent.counts[DUPLICATE_PACKETS] == 1
    np.testing.assert_array_equal(agent.belief.logodds, fused)            # a duplicate is not fused twice
    assert not agent.receive(TeamPacket(RELAY_SENDER_ID, 0, 0, np.zeros(3), 0))  # markers: ignored
    assert agent.counts[REJECTED_PACKETS] == 0 and not agent.round_closed
    for step in (-1, config.budget + 1):
        with pytest.raises(Rejected, match=r'outside the mission \(steps 0 \.\. 4\)'):
            agent.receive(teammate_packet(config, START + [1, 0, 0], sequence=5, step=step))
    assert agent.counts[REJECTED_PACKETS] == 2
    decision = agent.decide()
    assert decision.heard == (1,) and not decision.action_mask[EAST] and agent.counts[FUSED_PACKETS] == 1
    np.testing.assert_array_equal(agent.belief.logodds, fused)            # decide fuses nothing more
    assert len(agent.node_history) == len(agent.entropy_history) == len(agent.observations) == 1
    assert agent.entropy_history[0] == pytest.approx(agent.mean_entropy_nats())
    position = Lattice.from_config(config).position(START)
    agent.measure(position, image(config))
    assert agent.decide().heard == (1,)                        # step-0 packet is fresh at step 1
    agent.measure(position, image(config))
    decision = agent.decide()
    assert decision.heard == () and decision.action_mask[EAST]  # at step 2 it is not
    # A late packet of an older step is still fused, but never replaces the sender's latest one.
    assert agent.receive(teammate_packet(config, START + [1, 0, 0], sequence=7, step=2))
    assert agent.receive(teammate_packet(config, START + [0, 1, 0], sequence=6, step=1))
    assert agent.fresh_teammates()[1].step == 2 and agent.counts[FUSED_PACKETS] == 3


def test_no_usable_image_after_arrival_holds_instead_of_waiting_forever():
    cycle, config = make_cycle()
    t = arrive(cycle, start_position(config))
    assert cycle.on_tick(t).finished is False          # the capture clock starts
    out = cycle.on_tick(t + cycle.config.waypoint_timeout + 0.1)
    assert out.finished and cycle.state == CycleState.HOLDING and 'no usable image' in out.event
    assert cycle.counts['capture_timeouts'] == 1 and cycle.core.step == -1
