"""Bags and datasets: rosbag2 (mcap) reading and writing without rosbag2, the recorder and player
nodes, mission analysis from a bag alone, training transitions rebuilt from a bag, episode datasets on
disk and the collector node.

May import uav_ipp_agent, uav_ipp_sim, uav_ipp_msgs and uav_ipp_train.plots; no other subpackage.
"""
