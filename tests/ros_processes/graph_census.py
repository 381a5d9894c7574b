"""Test helper process: while a mission runs, note every topic each node of the graph publishes and subscribes
(ROS graph introspection, by node), until /mission/state says the mission is over; print them as JSON.

    python graph_census.py --n-agents N [--timeout S]
"""
import argparse
import json
import time

import rclpy
from uav_ipp_msgs.msg import MissionState

from uav_ipp_agent import qos


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument('--n-agents', type=int, required=True)
    parser.add_argument('--timeout', type=float, default=60.0)
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node('graph_census')
    over = {'phase': None}
    node.create_subscription(MissionState, '/mission/state', lambda m: over.update(phase=m.phase), qos.LATCHED)
    nodes = {'sim': ('sim', '/'), 'comms_relay': ('comms_relay', '/'),
             **{f'uav{i}': ('agent', f'/uav{i}') for i in range(args.n_agents)}}
    seen = {label: {'publish': set(), 'subscribe': set()} for label in nodes}
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline and over['phase'] not in (MissionState.PHASE_FINISHED,
                                                                 MissionState.PHASE_ABORTED):
        rclpy.spin_once(node, timeout_sec=0.2)
        present = set(node.get_node_names_and_namespaces())
        for label, (name, namespace) in nodes.items():
            if (name, namespace) not in present:
                continue
            try:
                publishers = node.get_publisher_names_and_types_by_node(name, namespace)
                subscribers = node.get_subscriber_names_and_types_by_node(name, namespace)
            except Exception:  # noqa: BLE001 - the node left between the two queries
                continue
            seen[label]['publish'].update(topic for topic, _ in publishers)
            seen[label]['subscribe'].update(topic for topic, _ in subscribers)
    print(json.dumps({label: {kind: sorted(topics) for kind, topics in access.items()}
                      for label, access in seen.items()}))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
