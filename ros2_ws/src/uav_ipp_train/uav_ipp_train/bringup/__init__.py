"""Bring-up of a whole mission graph: the `mission` launcher (one OS process per node, no ros2 launch
needed), the node list it shares with `launch/mission.launch.py`, and the run folder's report.

May import uav_ipp_agent, uav_ipp_sim, uav_ipp_train.data and uav_ipp_train.plots.
"""
