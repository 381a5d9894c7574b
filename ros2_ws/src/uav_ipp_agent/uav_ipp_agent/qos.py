"""The graph's QoS contract: one profile per kind of topic, imported by every node (and the tools).

This and the `*_node.py` modules are the only places in the packages that import rclpy.

| profile          | used for                                                         |
|------------------|------------------------------------------------------------------|
| SENSOR           | subscriptions to camera/image_raw, camera_info, pose (best effort, |
|                  | so any real driver's publisher matches)                          |
| SENSOR_RELIABLE  | the lock-step sim's camera and pose publishers (a lost frame would |
|                  | stall a step; compatible with SENSOR subscribers)                |
| COMMAND          | goal_pose subscriptions (the sim, a flight-controller bridge)     |
| COMMAND_OUT      | the agent's goal_pose publisher: keeps its last goals for readers |
|                  | that match late (recorder, trainer); volatile readers get none   |
| COMMS            | comms/out and comms/in, both ends (bursts of a whole team round)  |
| COMMS_OUT        | the relay's comms/in publishers, keeping history like COMMAND_OUT |
| OBSERVER_HISTORY | an observer's goal_pose / comms/in subscriptions: gets what was   |
|                  | sent before its reader matched the writer                        |
| LATCHED          | maps, paths, status, mission state, ground truth: late joiners    |
|                  | get the last message                                             |
| STATUS_WATCH     | subscriptions that must see every status change, not only the last |
| STATE_IN         | /mission/state readers that obey it (agents, relay): a deep queue, |
|                  | so a burst of forged states cannot push the sim's signed one out  |
|                  | before it is read (a reader keeps one history for all writers)   |
| CLOCK            | /clock                                                           |
| TRANSITIONS      | /train/transitions (a whole team step arrives at once)            |
| TF, TF_STATIC    | /tf and /tf_static, as tf2_ros broadcasters offer them            |
| matching(pubs)   | an observer's subscription to writers it did not choose (recorder, |
|                  | live trainer's camera and pose): reliable only if every writer is, |
|                  | so a reliable writer retransmits what a loaded observer lost, and  |
|                  | any writer matches; deep queue (rosbag2's adaptive choice)         |
"""
from __future__ import annotations

from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy, qos_profile_sensor_data


def _reliable(depth: int, latched: bool = False) -> QoSProfile:
    durability = QoSDurabilityPolicy.TRANSIENT_LOCAL if latched else QoSDurabilityPolicy.VOLATILE
    return QoSProfile(depth=depth, reliability=QoSReliabilityPolicy.RELIABLE, durability=durability,
                      history=QoSHistoryPolicy.KEEP_LAST)


SENSOR = qos_profile_sensor_data
SENSOR_RELIABLE = _reliable(10)
COMMAND = _reliable(10)
COMMAND_OUT = _reliable(10, latched=True)
COMMS = _reliable(100)
COMMS_OUT = _reliable(100, latched=True)
LATCHED = _reliable(1, latched=True)
STATUS_WATCH = _reliable(10, latched=True)
STATE_IN = _reliable(200, latched=True)
CLOCK = _reliable(10)
TRANSITIONS = _reliable(1000)
TF = _reliable(100)
TF_STATIC = _reliable(1, latched=True)
OBSERVER_HISTORY = _reliable(1000, latched=True)


def matching(publishers, depth: int = 1000) -> QoSProfile:
    """The subscription QoS that receives from every one of `publishers` (`Node.get_publishers_info_by_topic`):
    reliable only if all offer reliable, transient-local only if all do. A best-effort reader of a reliable
    writer gets no retransmission, so an observer that must not lose a frame under load asks for what is offered."""
    reliable = all(p.qos_profile.reliability == QoSReliabilityPolicy.RELIABLE for p in publishers)
    latched = all(p.qos_profile.durability == QoSDurabilityPolicy.TRANSIENT_LOCAL for p in publishers)
    return QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=QoSReliabilityPolicy.RELIABLE if reliable else QoSReliabilityPolicy.BEST_EFFORT,
                      durability=QoSDurabilityPolicy.TRANSIENT_LOCAL if latched else QoSDurabilityPolicy.VOLATILE)
