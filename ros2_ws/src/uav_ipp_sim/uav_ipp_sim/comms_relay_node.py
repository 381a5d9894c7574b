"""The simulated radio: forwards /uavN/comms/out packets to /uavM/comms/in of teammates in range.

Range is decided on the TRUE poses (/ground_truth/poses from the sim) by the mission's comms model
(`comms_model.CommsModel`: 3D distance <= comms.range, seeded link failures with comms.failure_rate,
one draw per step as in the in-process env). On top, `drop_probability` drops each (sender, receiver)
delivery independently (seeded from the mission seed) and `latency` delays it. On hardware this node
is not run: the radio delivers comms/in directly.

Rounds: packets are grouped by mission step. A round closes once a packet from every live UAV of
that step (/mission/state) has arrived, or `round_timeout` after its first packet. Closing forwards
the round's packets (sender order) and then sends every live UAV a round-end marker (a CommsPacket
with sender_id 0xFFFF, no patches) on the same topic through the same writer, so reliable in-order
delivery puts it after every forwarded packet of the round: the agent then knows it has all of them
(uav_ipp_agent.onboard). Packets forwarded as raw CDR bytes, unchanged. Packets for a closed round
(late), from a UAV that is not live, or whose sender_id does not match their topic are dropped and
counted, as are packets whose mission_step is outside the mission (0 .. budget) or, in lock-step, more than
`STEP_LEAD` steps ahead of the latest mission state (`off_step`): a packet can open a round only for a step
the mission can be at, so the relay's bookkeeping stays bounded by the budget whatever it is sent. A mission
state for another team size or naming UAVs outside it (`rejected_states`) and true poses that are not one
finite position per UAV (`rejected_poses`) are ignored, logged and counted.
Counters and packet sizes are written to record_path (JSON) when the mission ends.

With `mode:=drivers` (the sim in drivers mode, where UAVs are at different steps at any moment) there
are no rounds and no markers: every packet is forwarded as it arrives, to the live teammates in range of
the latest /ground_truth/poses (one link-failure draw per packet), with the same drop and latency.

Team key (`team_key_file`, uav_ipp_agent.team_auth): the relay forwards only packets that carry the team's
tag and whose sender matches their topic, counts the others (`unauthenticated`), signs its markers, and
follows only a signed /mission/state: an outside node can neither inject packets nor close rounds.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from geometry_msgs.msg import PoseArray
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from uav_ipp_msgs.msg import CommsPacket, MissionState

from uav_ipp_agent import qos
from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.graph_watch import PublisherWatch
from uav_ipp_agent.mission import MissionConfigError
from uav_ipp_agent.node_process import parse_node_args, require_positive, run_node, spin_until
from uav_ipp_agent.packets import step_problem
from uav_ipp_agent.ros_messages import declare_mission, declare_parameters, marker_msg, position_of, stamp_ns, time_msg
from uav_ipp_agent.team_auth import TeamKeyError, node_team_auth

from .comms_model import CommsModel
from .world import mission_rngs, relay_drop_rng

# Timers run on the steady clock: with use_sim_time the ROS clock stands still until the sim starts it.
WALL_CLOCK = RosClock(clock_type=ClockType.STEADY_TIME)

PARAMETERS = (
    ('drop_probability', 0.0, 'probability that one (sender, receiver) delivery is lost, on top of the range model'),
    ('latency', 0.0, 's each forwarded packet is delayed'),
    ('round_timeout', 2.0, 's after the first packet of a step after which its round closes anyway'),
    ('record_path', '', 'if set, write the relay counters and packet sizes there (JSON) at the end'),
    ('mode', 'lockstep', 'lockstep: per-step rounds closed by a marker | drivers: forward every packet at once'),
    ('sim_timeout', 10.0, 's (wall) without /mission/state, once a sim was seen, before the relay writes its '
                          'record and exits (code 3)'),
    ('team_key_file', '', "team key (hex): forward only signed packets, sign the markers; '' = unauthenticated"),
)


STEP_LEAD = 2   # a UAV's packet for step t follows the sim's state of step t - 1 (its round closed on it)


@dataclass
class Round:
    """The packets of one mission step."""

    step: int
    stamp: int
    first_arrival: float
    packets: list = field(default_factory=list)   # (sender, raw bytes, arrival time), arrival order
    closed: bool = False


class CommsRelayNode(Node):
    """The sim's radio (module doc)."""

    def __init__(self):
        super().__init__('comms_relay')
        p = declare_parameters(self, PARAMETERS)
        require_positive(p, 'round_timeout', 'sim_timeout')
        require_positive(p, 'latency', zero=True)
        self.mission = declare_mission(self)
        self.drop_probability = float(p['drop_probability'])
        if not 0.0 <= self.drop_probability <= 1.0:
            raise MissionConfigError(f'drop_probability: {self.drop_probability} is not in [0, 1]')
        self.latency = float(p['latency'])
        self.round_timeout = float(p['round_timeout'])
        self.record_path = p['record_path']
        self.mode = p['mode']
        if self.mode not in ('lockstep', 'drivers'):
            raise MissionConfigError(f"mode: {self.mode!r} is not 'lockstep' or 'drivers'")
        self.latest_poses: np.ndarray | None = None
        self.latest_state: MissionState | None = None
        self.sim_timeout = float(p['sim_timeout'])
        self._last_sim_wall: float | None = None
        self.exit_code: int | None = None
        self.comms = CommsModel(self.mission, mission_rngs(self.mission.seed)['comms'])
        self.drop_rng = relay_drop_rng(self.mission.seed)
        n = self.mission.n_agents
        self.states: dict[int, MissionState] = {}      # stamp ns -> mission state of that step
        self.poses: dict[int, np.ndarray] = {}         # stamp ns -> (n, 3) true positions
        self.rounds: dict[int, Round] = {}
        self.closed_steps: set[int] = set()
        self.queue: list[tuple[float, int, int, object]] = []   # (due, order, receiver, msg or bytes)
        self._order = 0
        self.counts = {'received': 0, 'forwarded': 0, 'markers': 0, 'out_of_range': 0, 'dropped': 0,
                       'late': 0, 'not_live': 0, 'spoofed': 0, 'malformed': 0, 'unauthenticated': 0, 'rounds': 0,
                       'rounds_timed_out': 0, 'rejected_states': 0, 'rejected_poses': 0, 'off_step': 0}
        try:
            self.auth = node_team_auth(p['team_key_file'], self.get_logger(),
                                       'the relay forwards forged packets and obeys forged mission state')
        except TeamKeyError as error:
            raise MissionConfigError(str(error)) from error
        self.packet_sizes = {'count': 0, 'sum': 0, 'max': 0}   # running: a flood cannot grow a list
        self.step_bytes: dict[int, int] = {}
        self.record_written = False
        self.in_pubs = [self.create_publisher(CommsPacket, f'uav{i}/comms/in', qos.COMMS_OUT) for i in range(n)]
        for i in range(n):
            self.create_subscription(CommsPacket, f'uav{i}/comms/out', lambda data, i=i: self.on_packet(i, data),
                                     qos.COMMS, raw=True)
        self.create_subscription(MissionState, 'mission/state', self.on_state, qos.STATE_IN)
        self.create_subscription(PoseArray, 'ground_truth/poses', self.on_poses, qos.LATCHED)
        self.create_timer(0.02, self.on_tick, clock=WALL_CLOCK)
        self.watch = PublisherWatch(self, [f'/uav{i}/comms/out' for i in range(n)])
        self.create_timer(1.0, self.watch.check, clock=WALL_CLOCK)
        self.get_logger().info(f'relaying {n} UAVs: range {self.mission.comms.range:g} m, link failure '
                               f'{self.mission.comms.failure_rate:g}, drop {self.drop_probability:g}, '
                               f'latency {self.latency:g} s')

    # ---- inputs ---------------------------------------------------------------------------------
    def _rejected(self, counter: str, text: str):
        """Count a dropped input; log the first ten, then every hundredth."""
        self.counts[counter] += 1
        if self.counts[counter] <= 10 or self.counts[counter] % 100 == 0:
            self.get_logger().warning(f'{text}: dropped ({self.counts[counter]} {counter} so far)')

    def _authentic(self, topic: str, msg) -> bool:
        problem = self.auth.problem(msg)
        if problem:
            self._rejected('unauthenticated', f'{topic}: {problem}')
        return not problem

    def _state_problem(self, msg: MissionState) -> str:
        """Why the relay cannot follow a mission state ('' when it can)."""
        n = self.mission.n_agents
        if msg.n_agents != n:
            return f'n_agents {msg.n_agents} is not the mission\'s {n}'
        outside = sorted({int(i) for i in (*msg.live_agents, *msg.failed_agents) if i >= n})
        return f'UAVs {outside} are not in 0 .. {n - 1}' if outside else ''

    def on_state(self, msg: MissionState):
        if not self._authentic('/mission/state', msg):
            return
        problem = self._state_problem(msg)
        if problem:
            return self._rejected('rejected_states', f'/mission/state: {problem}')
        self.latest_state = msg
        self._last_sim_wall = time.monotonic()
        if msg.phase in (MissionState.PHASE_FINISHED, MissionState.PHASE_ABORTED):
            self._last_sim_wall = None  # the mission is over: silence from now on is expected
        if self.mode == 'drivers':
            if msg.phase in (MissionState.PHASE_FINISHED, MissionState.PHASE_ABORTED):
                self.write_record()
            return
        stamp = stamp_ns(msg.header.stamp)
        self.states[stamp] = msg
        self._try_close_stamp(stamp)
        if msg.phase in (MissionState.PHASE_FINISHED, MissionState.PHASE_ABORTED):
            self.write_record()

    def on_poses(self, msg: PoseArray):
        positions = np.array([position_of(p) for p in msg.poses], dtype=np.float64).reshape(-1, 3)
        n = self.mission.n_agents
        if positions.shape[0] != n or not np.isfinite(positions).all():  # keep the last good poses instead
            problem = f'{positions.shape[0]} poses for {n} UAVs' if positions.shape[0] != n else 'a pose is not finite'
            return self._rejected('rejected_poses', f'/ground_truth/poses: {problem}')
        self.latest_poses = positions
        if self.mode == 'drivers':
            return
        stamp = stamp_ns(msg.header.stamp)
        self.poses[stamp] = positions
        self._try_close_stamp(stamp)

    def on_packet(self, topic_sender: int, data: bytes):
        now = time.monotonic()
        self.counts['received'] += 1
        try:
            msg = deserialize_message(data, CommsPacket)
        except Exception as error:  # undecodable bytes: count and drop
            self.counts['malformed'] += 1
            self.get_logger().warning(f'undecodable packet on /uav{topic_sender}/comms/out: {error}')
            return
        if not self._authentic(f'/uav{topic_sender}/comms/out', msg):
            return
        if msg.sender_id != topic_sender:
            self.counts['spoofed'] += 1
            self.get_logger().warning(f'packet on /uav{topic_sender}/comms/out claims sender {msg.sender_id}: dropped')
            return
        step = int(msg.mission_step)
        problem = self._off_step(step)
        if problem:
            return self._rejected('off_step', f'packet from uav{topic_sender} for step {step}: {problem}')
        if self.mode == 'drivers':
            self._count_bytes(step, len(data))
            self._forward_now(topic_sender, data, now)
            return
        if step in self.closed_steps:
            self.counts['late'] += 1
            self.get_logger().warning(f'late packet from uav{topic_sender} for closed step {step}: dropped')
            return
        self._count_bytes(step, len(data))
        rnd = self.rounds.get(step)
        if rnd is None:
            rnd = self.rounds[step] = Round(step, stamp_ns(msg.header.stamp), now)
        rnd.packets.append((topic_sender, data, now))
        self._try_close(rnd)

    def _off_step(self, step: int) -> str:
        """Why a packet's mission step cannot be one the mission is at ('' when it can)."""
        problem = step_problem(step, self.mission.budget)
        if problem:
            return problem
        current = self.latest_state.step if self.latest_state is not None else 0
        if self.mode == 'lockstep' and step > current + STEP_LEAD:
            return f'more than {STEP_LEAD} steps ahead of the mission state (step {current})'
        return ''

    def _count_bytes(self, step: int, size: int):
        sizes = self.packet_sizes
        sizes['count'] += 1
        sizes['sum'] += size
        sizes['max'] = max(sizes['max'], size)
        self.step_bytes[step] = self.step_bytes.get(step, 0) + size

    def _forward_now(self, sender: int, data: bytes, arrival: float):
        """Drivers mode: forward one packet to the live teammates in range now (no rounds, no markers)."""
        n = self.mission.n_agents
        positions = self.latest_poses
        live = sorted(self.latest_state.live_agents) if self.latest_state is not None else list(range(n))
        if sender not in live:
            self.counts['not_live'] += 1
            return
        if positions is None or positions.shape[0] != n:
            self.counts['out_of_range'] += n - 1
            self._warn_no_poses()
            return
        links = self.comms.links(positions)
        for receiver in live:
            if receiver == sender:
                continue
            if not links[sender, receiver]:
                self.counts['out_of_range'] += 1
            elif self.drop_probability > 0 and self.drop_rng.random() < self.drop_probability:
                self.counts['dropped'] += 1
            else:
                self._enqueue(arrival + self.latency, receiver, data)
        self._deliver()

    def _warn_no_poses(self):
        if not getattr(self, '_warned_no_poses', False):
            self._warned_no_poses = True
            self.get_logger().error('no /ground_truth/poses yet: packets cannot be range-checked and are dropped')

    # ---- rounds ---------------------------------------------------------------------------------
    def _try_close_stamp(self, stamp: int):
        for rnd in list(self.rounds.values()):
            if rnd.stamp == stamp:
                self._try_close(rnd)

    def _try_close(self, rnd: Round):
        state = self.states.get(rnd.stamp)
        if rnd.closed or state is None or rnd.stamp not in self.poses:
            return
        senders = {s for s, _, _ in rnd.packets}
        if set(state.live_agents) <= senders:
            self._close(rnd)

    def _close(self, rnd: Round, timed_out: bool = False):
        rnd.closed = True
        self.closed_steps.add(rnd.step)
        self.counts['rounds'] += 1
        self.counts['rounds_timed_out'] += int(timed_out)
        now = time.monotonic()
        state = self.states.get(rnd.stamp)
        positions = self.poses.get(rnd.stamp)
        n = self.mission.n_agents
        live = sorted(state.live_agents) if state is not None else sorted({s for s, _, _ in rnd.packets})
        last_due = {r: now for r in live}
        if positions is None or positions.shape[0] != n:
            self.get_logger().error(f'step {rnd.step}: no true poses, nothing forwarded')
        else:
            links = self.comms.links(positions)  # once per step, like the env: same link-failure draws
            drops = (self.drop_rng.random((n, n)) < self.drop_probability) if self.drop_probability > 0 else \
                np.zeros((n, n), bool)
            for sender, data, arrival in sorted(rnd.packets, key=lambda p: (p[0], p[2])):
                if sender not in live:
                    self.counts['not_live'] += 1
                    continue
                for receiver in live:
                    if receiver == sender:
                        continue
                    if not links[sender, receiver]:
                        self.counts['out_of_range'] += 1
                    elif drops[sender, receiver]:
                        self.counts['dropped'] += 1
                    else:
                        due = max(now, arrival + self.latency)
                        last_due[receiver] = max(last_due[receiver], due)
                        self._enqueue(due, receiver, data)
        marker = self.auth.sign(marker_msg(rnd.step, time_msg(rnd.stamp)))
        for receiver in live:
            self._enqueue(last_due[receiver], receiver, marker)
        self._deliver()
        for step in [s for s in self.rounds if s < rnd.step - 2]:
            del self.rounds[step]
        for table in (self.states, self.poses):
            for stamp in sorted(table)[:-8]:
                del table[stamp]

    def _enqueue(self, due: float, receiver: int, msg):
        self.queue.append((due, self._order, receiver, msg))
        self._order += 1

    def _deliver(self):
        now = time.monotonic()
        due_now = sorted(item for item in self.queue if item[0] <= now)
        if not due_now:
            return
        self.queue = [item for item in self.queue if item[0] > now]
        for _, _, receiver, msg in due_now:
            self.in_pubs[receiver].publish(msg)
            if isinstance(msg, CommsPacket):
                self.counts['markers'] += 1
            else:
                self.counts['forwarded'] += 1

    def on_tick(self):
        now = time.monotonic()
        if self._last_sim_wall is not None and now - self._last_sim_wall > self.sim_timeout:
            self.get_logger().error(f'the sim is gone: no /mission/state for {self.sim_timeout:g} s; '
                                    'record written, exiting')
            self.write_record()
            self.exit_code = 3
            return
        for rnd in list(self.rounds.values()):
            if not rnd.closed and now - rnd.first_arrival > self.round_timeout:
                missing = sorted(set(self.states[rnd.stamp].live_agents) - {s for s, _, _ in rnd.packets}) \
                    if rnd.stamp in self.states else '?'
                self.get_logger().warning(f'step {rnd.step}: round timeout, no packet from {missing}')
                self._close(rnd, timed_out=True)
        if self.queue:
            self._deliver()

    # ---- record ---------------------------------------------------------------------------------
    def write_record(self):
        """Counters and sizes (JSON, atomic); called at the mission end and at shutdown."""
        if not self.record_path:
            return
        sizes = self.packet_sizes
        record = {'counts': self.counts, 'publisher_alarms': self.watch.alarms, 'authenticated': self.auth.enabled,
                  'drop_probability': self.drop_probability, 'latency_s': self.latency,
                  'packet_bytes_mean': sizes['sum'] / sizes['count'] if sizes['count'] else 0.0,
                  'packet_bytes_max': sizes['max'],
                  'bytes_per_step': {str(k): v for k, v in sorted(self.step_bytes.items())},
                  'full_map_bytes_int8': int(self.mission.grid_size ** 2),
                  'full_map_bytes_float32': int(4 * self.mission.grid_size ** 2)}
        try:
            with atomic_write(self.record_path, 'w') as f:
                json.dump(record, f, indent=2)
            self.record_written = True
        except OSError as error:
            self.get_logger().error(f'cannot write {self.record_path}: {error}')


def main(args=None):
    argv = sys.argv if args is None else args
    parser = argparse.ArgumentParser(prog='comms_relay', description='Simulated radio between the UAVs (ROS 2 '
                                     'node). Run with --ros-args --params-file mission.yaml '
                                     '[-p drop_probability:=0.3 -p latency:=0.05].')
    parse_node_args(parser, argv)

    def run(node: CommsRelayNode):
        spin_until(node, lambda: node.exit_code is not None)
        return node.exit_code

    return run_node('comms_relay', argv, CommsRelayNode, run,
                    refusals={MissionConfigError: (2, 'invalid configuration: ')}, finish=CommsRelayNode.write_record)


if __name__ == '__main__':
    sys.exit(main())
