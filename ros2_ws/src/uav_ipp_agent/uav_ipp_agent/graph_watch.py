"""Who publishes on the topics that must have exactly one publisher: a loud, counted alarm for any other.

In a mission graph each of these topics has one publisher: a UAV's goal_pose and status (its agent), its
pose and camera (its drivers or the sim), its comms/in (the radio or the relay), /mission/state (the sim).
A second one is an outside node, a duplicate agent or a second sim. The PyPI rclpy gives no publisher
identity per message, so this cannot tell which messages are whose and does not filter them (message
integrity tags would); it makes the intrusion visible: every publisher beyond the first on such a topic is
logged once with its node name and counted (AgentStatus.message, the nodes' records, metrics.json).
It imports no rclpy itself: it asks the node it is given (`get_publishers_info_by_topic`).
Tested by tests/test_graph_spoofing.py.
"""
from __future__ import annotations


class PublisherWatch:
    """Call `check()` periodically; `alarms` counts the extra publishers seen (each endpoint once)."""

    def __init__(self, node, topics):
        self.node = node
        self.topics = list(topics)
        self.alarms = 0
        self.last_alarm = ''
        self._seen: set[tuple[str, bytes]] = set()

    def check(self) -> list[str]:
        """New alarms since the last call, one line each (also logged as errors)."""
        lines = []
        for topic in self.topics:
            try:
                publishers = self.node.get_publishers_info_by_topic(topic)
            except Exception:  # noqa: BLE001 - the context is shutting down (a signal): nothing to watch any more
                return lines
            if len(publishers) <= 1:
                continue
            names = sorted(f'{p.node_namespace.rstrip("/")}/{p.node_name}' for p in publishers)
            for publisher in publishers:
                key = (topic, bytes(publisher.endpoint_gid))
                if key in self._seen:
                    continue
                self._seen.add(key)
                if len(self._seen & {(topic, bytes(p.endpoint_gid)) for p in publishers}) <= 1:
                    continue  # the first publisher seen on the topic is not an alarm by itself
                self.alarms += 1
                self.last_alarm = (f'{topic} has {len(publishers)} publishers ({", ".join(names)}), it must have '
                                   'one: an outside node, a duplicate agent or a second sim')
                lines.append(self.last_alarm)
                self.node.get_logger().error(f'ALARM ({self.alarms}): {self.last_alarm}')
        return lines
