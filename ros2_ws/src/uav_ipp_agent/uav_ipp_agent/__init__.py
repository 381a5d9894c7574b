"""uav_ipp_agent: what flies on the UAV, and all a real UAV installs.

Mission config, camera model, belief map, lattice motion, features, ADR encoders (`encoders.py`),
the actor, baseline planners, the per-step decision core (`onboard.py`), radio packets and their fusion
(`packets.py`), input rejections, the QoS contract (`qos.py`), message conversions (`ros_messages.py`)
and the agent node. Imports nothing of uav_ipp_sim or uav_ipp_train; only `*_node.py` and `qos.py`
import rclpy (tests/test_packages.py).
"""
