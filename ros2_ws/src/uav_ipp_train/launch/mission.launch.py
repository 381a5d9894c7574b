"""One simulated mission as a ROS 2 graph, for full ROS 2 installs (`ros2 launch uav_ipp_train mission.launch.py`).

The same graph as the `mission` launcher (uav_ipp_train.bringup.launcher.mission_graph): sim_node,
comms_relay and one agent_node per UAV in /uavN, all reading the same mission YAML. The launch ends
when the sim ends the mission. Pass output_dir:=<folder> to get the records; the launcher's report
is then `uav_ipp_train.bringup.mission_report.write_report(<folder>)`.

Arguments: mission (YAML, default: the shipped one), planner, policy_path, encoder_path,
drop_probability, latency, goal_timeout, min_step_period (e.g. 1.0 to follow it in RViz), output_dir.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from uav_ipp_agent.mission import load_mission
from uav_ipp_train.bringup.launcher import GraphOptions, mission_graph

ARGUMENTS = {
    'mission': os.path.join(get_package_share_directory('uav_ipp_agent'), 'config', 'mission.yaml'),
    'planner': GraphOptions.planner,
    'policy_path': GraphOptions.policy_path,
    'encoder_path': GraphOptions.encoder_path,
    'drop_probability': str(GraphOptions.drop_probability),
    'latency': str(GraphOptions.latency),
    'goal_timeout': str(GraphOptions.goal_timeout),
    'min_step_period': str(GraphOptions.min_step_period),
    'output_dir': GraphOptions.output_dir,
}


def _graph(context):
    value = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    mission_file = value['mission']
    config = load_mission(mission_file)
    options = GraphOptions(planner=value['planner'], policy_path=value['policy_path'],
                           encoder_path=value['encoder_path'], drop_probability=float(value['drop_probability']),
                           latency=float(value['latency']), goal_timeout=float(value['goal_timeout']),
                           min_step_period=float(value['min_step_period']), output_dir=value['output_dir'])
    actions = []
    for spec in mission_graph(config, options):
        node = Node(package=spec.package, executable=spec.executable, name=spec.node_name,
                    namespace=spec.namespace or None, parameters=[mission_file, spec.parameters], output='screen')
        actions.append(node)
        if spec.label == 'sim':  # the mission ends with the sim: stop the whole graph
            actions.append(RegisterEventHandler(OnProcessExit(
                target_action=node, on_exit=[EmitEvent(event=Shutdown(reason='mission over'))])))
    return actions


def generate_launch_description():
    return LaunchDescription([DeclareLaunchArgument(name, default_value=default) for name, default in ARGUMENTS.items()]
                             + [OpaqueFunction(function=_graph)])
