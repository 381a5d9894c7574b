"""Inputs the agent refuses, and the AgentStatus counters they are charged to (no ROS, no decision core).

Every rejection is counted and logged by whoever caught it; none stops the node or the mission.
"""
from __future__ import annotations

REJECTED_IMAGES, REJECTED_POSES, REJECTED_PACKETS = 'rejected_images', 'rejected_poses', 'rejected_packets'
FUSED_PACKETS, DUPLICATE_PACKETS = 'fused_packets', 'duplicate_packets'
# Alarms: a second, different packet under a (sender, sequence) already seen; a message without a valid team tag.
CONFLICTING_PACKETS, UNAUTHENTICATED = 'conflicting_packets', 'unauthenticated_messages'
COUNTERS = (REJECTED_IMAGES, REJECTED_POSES, REJECTED_PACKETS, FUSED_PACKETS, DUPLICATE_PACKETS, CONFLICTING_PACKETS,
            UNAUTHENTICATED)


class Rejected(ValueError):
    """An input the agent refuses; `counter` names the AgentStatus counter it was charged to."""

    def __init__(self, counter: str, message: str):
        super().__init__(message)
        self.counter = counter
