"""Feed the comms relay (2 UAVs) mission states and true poses it cannot follow, then a good step (test helper).

Usage: bad_relay_inputs.py WAIT_S lockstep|drivers

Each bad state (a UAV index outside the team, another team size) is followed by a packet from uav0, which
a relay that followed the state would route to the missing UAV. Packets for steps the mission cannot be at
follow: one past the budget (4,000,000,000) and, in lock-step, one 7 steps ahead of the state (step 8).
Then one step with a good state, poses and a packet from uav0: the helper exits 0 once that packet reaches
/uav1/comms/in, 1 if it never does.
"""
import sys
import time

import rclpy
from geometry_msgs.msg import Pose, PoseArray
from uav_ipp_msgs.msg import CommsPacket, MissionState

from uav_ipp_agent import qos


def state(step: int, n_agents: int, live: list[int]) -> MissionState:
    msg = MissionState(phase=MissionState.PHASE_RUNNING, step=step, n_agents=n_agents, live_agents=live,
                       remaining_budget=[5] * n_agents, seed=1, scenario='strip')
    msg.header.stamp.sec = step
    msg.header.frame_id = 'map'
    return msg


def poses(step: int, count: int = 2) -> PoseArray:
    msg = PoseArray(poses=[Pose() for _ in range(count)])
    for k, p in enumerate(msg.poses):
        p.position.x, p.position.y, p.position.z = 5.0 + k, 5.0, 5.0
        p.orientation.w = 1.0
    msg.header.stamp.sec = step
    msg.header.frame_id = 'map'
    return msg


def packet(step: int) -> CommsPacket:
    msg = CommsPacket(sender_id=0, sequence=step, mission_step=step, remaining_budget=5)
    msg.header.stamp.sec = min(step, 2**31 - 1)
    msg.header.frame_id = 'map'
    msg.sender_pose.orientation.w = 1.0
    return msg


def main() -> int:
    wait, mode = float(sys.argv[1]), sys.argv[2]
    rclpy.init()
    node = rclpy.create_node('bad_relay_inputs')
    heard = []
    node.create_subscription(CommsPacket, '/uav1/comms/in', lambda msg: heard.append(msg.sender_id), qos.COMMS)
    pubs = {'state': node.create_publisher(MissionState, '/mission/state', qos.STATE_IN),  # deep: none is lost
            'poses': node.create_publisher(PoseArray, '/ground_truth/poses', qos.STATE_IN),
            'packet': node.create_publisher(CommsPacket, '/uav0/comms/out', qos.COMMS)}
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline and not all(p.get_subscription_count() for p in pubs.values()):
        rclpy.spin_once(node, timeout_sec=0.05)

    def send(kind, msg):
        pubs[kind].publish(msg)
        rclpy.spin_once(node, timeout_sec=0.3)  # one topic after the other reaches the relay in this order

    send('poses', poses(1))
    send('state', state(1, 2, [0, 5]))        # a UAV index outside the team of 2
    send('packet', packet(1))
    send('state', state(1, 9, [0, 1]))        # another team size
    send('packet', packet(1))
    send('poses', poses(1, count=3))          # three true poses for two UAVs
    send('packet', packet(4_000_000_000))     # past the mission's budget
    if mode == 'lockstep':
        send('packet', packet(8))             # 7 steps ahead of the state (step 1)
    send('poses', poses(2))
    send('state', state(2, 2, [0, 1]))
    send('packet', packet(2))
    while time.monotonic() < deadline and 0 not in heard:
        rclpy.spin_once(node, timeout_sec=0.05)
    print('heard', heard, flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if 0 in heard else 1


if __name__ == '__main__':
    sys.exit(main())
