"""Test helper process: watches a running mission graph, misbehaves on cue, reports what the agents said.

    python graph_probe.py --n-agents N [--run-dir RUN] [--inject-uav K --inject-at STEP]
                          [--signal LABEL:STEP:SIGNAL ...] [--timeout S]

--inject-uav K: once /mission/state reaches step STEP, publish bad inputs straight to UAV K's topics
(camera/image_raw, pose, comms/in), as a faulty driver or a faulty teammate's radio would (its packets
carry the run's team tag, RUN/team.key: they test the checks behind the tag); the numbers of each kind
are in INJECTED. --signal uav1:1:KILL sends SIGKILL to process uav1 of the run (pid from
RUN/processes.json) once the mission reaches step 1; processes stopped with STOP are continued
after the mission ends. Prints one JSON line: the last AgentStatus of every UAV, the final mission
phase, what was injected and signalled.
"""
import argparse
import json
import math
import os
import pathlib
import signal
import sys
import time

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image
from uav_ipp_msgs.msg import AgentStatus, CommsPacket, MeasurementPatch, MissionState

from uav_ipp_agent.team_auth import TeamAuth

LATCHED = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE,
                     durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE, durability=QoSDurabilityPolicy.VOLATILE)
PIXELS = 57
BEST_EFFORT_COUNTERS = {'image': 'rejected_images', 'pose': 'rejected_poses'}
# What --inject-uav sends, by the AgentStatus counter it must land in.
INJECTED = {'rejected_images': 4, 'rejected_poses': 5, 'rejected_packets': 8, 'duplicate_packets': 1,
            'fused_fake_packets': 3}


def image(width, height, encoding, value, step=None):
    msg = Image(width=width, height=height, encoding=encoding, is_bigendian=0)
    bpp = 4 if encoding == '32FC1' else 1
    msg.step = step if step is not None else width * bpp
    if bpp == 4:
        import numpy as np
        msg.data = np.full((height, width), value, dtype='<f4').tobytes()
    else:
        msg.data = bytes([int(value)] * (width * height))
    return msg


def pose(x, y, z, frame='map'):
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
    msg.pose.orientation.w = 1.0
    return msg


def packet(sender, sequence, step, patches=None, position=(0.0, 0.0, 5.0)):
    msg = CommsPacket(sender_id=sender, sequence=sequence, mission_step=step, remaining_budget=1)
    msg.header.frame_id = 'map'
    msg.sender_pose.position.x, msg.sender_pose.position.y, msg.sender_pose.position.z = position
    msg.sender_pose.orientation.w = 1.0
    msg.patches = patches if patches is not None else [MeasurementPatch(origin_row=0, origin_col=0, rows=3, cols=3,
                                                                        scale=0.01, data=[0] * 9)]
    return msg


def bad_inputs(own_id: int, n_agents: int, step: int):
    """(topic kind, message) pairs; the good fake packets are for step + 1 (inside the agent's window)."""
    ahead = step + 1
    teammate = (own_id + 1) % n_agents
    yield 'packet', packet(teammate, 1_000_000, ahead)                  # accepted ...
    yield 'packet', packet(teammate, 1_000_000, ahead)                  # ... and its duplicate
    yield 'packet', packet(teammate, 1_000_002, ahead)                  # reordered: later sequence first
    yield 'packet', packet(teammate, 1_000_001, ahead)
    yield 'packet', packet(teammate, 1_000_010, 0)                      # stale
    yield 'packet', packet(teammate, 1_000_011, ahead, [MeasurementPatch(origin_row=0, origin_col=0, rows=400,
                                                                         cols=400, scale=0.01, data=[0] * 160_000)])
    yield 'packet', packet(teammate, 1_000_012, ahead, [MeasurementPatch(origin_row=0, origin_col=0, rows=1, cols=1,
                                                                         scale=0.01, data=[0])] * 10)
    yield 'packet', packet(n_agents + 5, 7, ahead)                      # unknown sender
    yield 'packet', packet(own_id, 1_000_013, ahead)                    # its own id echoed back
    yield 'packet', packet(teammate, 1_000_014, ahead, [MeasurementPatch(origin_row=0, origin_col=0, rows=3, cols=3,
                                                                         scale=0.01, data=[0] * 5)])  # malformed
    yield 'packet', packet(teammate, 1_000_015, ahead, position=(math.nan, 0.0, 5.0))  # NaN sender pose
    yield 'packet', packet(teammate, 1_000_016, step + 50)              # far in the future
    # Best-effort topics last (one at a time, until counted): the packets above go out in one burst.
    yield 'image', image(10, 10, '32FC1', 0.5)                          # wrong size
    yield 'image', image(PIXELS, PIXELS, 'mono8', 128)                  # wrong encoding
    yield 'image', image(PIXELS, PIXELS, '32FC1', float('nan'))         # NaN pixels
    yield 'image', image(PIXELS, PIXELS, '32FC1', 1.5)                  # not a likelihood
    yield 'pose', pose(float('nan'), 10.0, 5.0)
    yield 'pose', pose(10.0, math.inf, 5.0)
    yield 'pose', pose(500.0, 10.0, 5.0)                                # outside the area
    yield 'pose', pose(10.0, 10.0, 5.0, frame='odom')                   # wrong frame
    yield 'pose', pose(12.5, 12.5, 5.0)                                 # between lattice nodes


def status_dict(msg: AgentStatus) -> dict:
    return {name: getattr(msg, name) for name in ('state', 'mission_step', 'remaining_budget', 'rejected_images',
                                                  'rejected_poses', 'rejected_packets', 'fused_packets',
                                                  'duplicate_packets', 'message')}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument('--n-agents', type=int, required=True)
    parser.add_argument('--run-dir', default='')
    parser.add_argument('--inject-uav', type=int, default=None)
    parser.add_argument('--inject-at', type=int, default=1)
    parser.add_argument('--signal', action='append', default=[])
    parser.add_argument('--timeout', type=float, default=60.0)
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node('graph_probe')
    state = {'msg': None}
    statuses = {}
    node.create_subscription(MissionState, '/mission/state', lambda m: state.update(msg=m), LATCHED)
    for i in range(args.n_agents):
        node.create_subscription(AgentStatus, f'/uav{i}/status', lambda m, i=i: statuses.update({i: status_dict(m)}),
                                 LATCHED)
    pubs = {}
    key_file = pathlib.Path(args.run_dir) / 'team.key' if args.run_dir else None
    if args.inject_uav is not None:
        k = args.inject_uav
        pubs = {'image': node.create_publisher(Image, f'/uav{k}/camera/image_raw', qos_profile_sensor_data),
                'pose': node.create_publisher(PoseStamped, f'/uav{k}/pose', qos_profile_sensor_data),
                'packet': node.create_publisher(CommsPacket, f'/uav{k}/comms/in', RELIABLE)}
    pending_signals = []
    for item in args.signal:
        label, step, name = item.split(':')
        pending_signals.append((label, int(step), getattr(signal, f'SIG{name}')))
    stopped, signalled, injected_at, matched_since = [], [], None, None
    deadline = time.monotonic() + args.timeout
    finished_at = None
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.02)
        msg = state['msg']
        if msg is None:
            continue
        running = msg.phase == MissionState.PHASE_RUNNING
        if pubs and matched_since is None and all(p.get_subscription_count() > 0 for p in pubs.values()):
            matched_since = time.monotonic()
        # Best effort loses what is sent before the reader's side of the match completes: give it time.
        if pubs and injected_at is None and running and msg.step >= args.inject_at and \
                matched_since is not None and time.monotonic() - matched_since > 1.0:
            injected_at = int(msg.step)
            auth = TeamAuth.from_file(str(key_file) if key_file is not None and key_file.exists() else '')
            for kind, bad in bad_inputs(args.inject_uav, args.n_agents, injected_at):
                if kind == 'packet':  # reliable: one burst, signed like a faulty teammate's (it holds the key)
                    pubs[kind].publish(auth.sign(bad))
                    continue
                # Best effort may lose a sample (a busy reader's queue overflows): resend until the agent's
                # status shows it counted, like a real driver on a lossy link.
                counter = BEST_EFFORT_COUNTERS[kind]
                target = statuses.get(args.inject_uav, {}).get(counter, 0) + 1
                for _ in range(10):
                    pubs[kind].publish(bad)
                    end = time.monotonic() + 1.0
                    while time.monotonic() < end and statuses.get(args.inject_uav, {}).get(counter, 0) < target:
                        rclpy.spin_once(node, timeout_sec=0.01)
                    if statuses.get(args.inject_uav, {}).get(counter, 0) >= target:
                        break
        for entry in list(pending_signals):
            label, step, sig = entry
            if running and msg.step >= step:
                pid = json.loads((pathlib.Path(args.run_dir) / 'processes.json').read_text())['processes'][label]['pid']
                os.kill(pid, sig)
                signalled.append({'label': label, 'step': int(msg.step), 'signal': sig.name})
                if sig == signal.SIGSTOP:
                    stopped.append(pid)
                pending_signals.remove(entry)
        if msg.phase in (MissionState.PHASE_FINISHED, MissionState.PHASE_ABORTED):
            if finished_at is None:
                finished_at = time.monotonic()
                for pid in stopped:
                    os.kill(pid, signal.SIGCONT)
            elif time.monotonic() - finished_at > 1.0:
                break
    msg = state['msg']
    report = {'phase': None if msg is None else int(msg.phase), 'step': None if msg is None else int(msg.step),
              'failed_agents': [] if msg is None else list(msg.failed_agents),
              'statuses': {str(k): v for k, v in statuses.items()}, 'injected_at': injected_at,
              'signalled': signalled, 'timed_out': finished_at is None}
    print(json.dumps(report), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if finished_at is not None else 1


if __name__ == '__main__':
    sys.exit(main())
