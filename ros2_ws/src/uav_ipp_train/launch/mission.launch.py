"""One simulated mission as a ROS 2 graph, for full ROS 2 installs (`ros2 launch uav_ipp_train mission.launch.py`).

The same graph as the `mission` launcher (uav_ipp_train.bringup.launcher.mission_graph): sim_node,
comms_relay and one agent_node per UAV in /uavN, all reading the same mission YAML. The launch ends
when the sim ends the mission. Pass output_dir:=<folder> to get the records; the launcher's report
is then `uav_ipp_train.bringup.mission_report.write_report(<folder>)`.

Arguments (`uav_ipp_train.bringup.launcher.LAUNCH_ARGUMENTS`, defaults as the `mission` launcher's):
mission (YAML, default: the shipped one), planner (coma), policy_path, encoder_path, drop_probability,
latency, goal_timeout, round_timeout, comms_wait_timeout, startup_timeout, min_step_period (e.g. 1.0 to
follow it in RViz), output_dir, mode (lockstep | drivers), real_time_factor, sim_timeout, team_key_file (''
= a fresh key for this launch, in output_dir or a private temporary folder; 'none' = unauthenticated, which
every node reports as an error). With the SROS2 keystore of docs/security.md, set ROS_SECURITY_KEYSTORE,
ROS_SECURITY_ENABLE=true and ROS_SECURITY_STRATEGY=Enforce before launching: each node then runs in its
enclave (/uav_ipp/sim, /uav_ipp/comms_relay, /uav_ipp/uavN) with DDS authentication and access control.
This file runs only on a full ROS 2 install (`launch`, `launch_ros`); without one, the `mission` launcher starts the
same processes.
"""
import dataclasses
import os
import tempfile

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from uav_ipp_agent.mission import load_mission
from uav_ipp_train.bringup.launcher import (
    default_mission_file,
    enclave,
    graph_options_from_arguments,
    launch_argument_defaults,
    mission_graph,
    team_key,
)

ARGUMENTS = launch_argument_defaults()   # the `mission` launcher's defaults: one definition for both
ARGUMENTS['mission'] = os.path.join(get_package_share_directory('uav_ipp_agent'), 'config', 'mission.yaml')


def _graph(context):
    value = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    mission_file = value['mission'] or default_mission_file()
    config = load_mission(mission_file)
    options = graph_options_from_arguments(value)
    key_folder = options.output_dir or tempfile.mkdtemp(prefix='uav_ipp_team_key_')
    options = dataclasses.replace(options, team_key_file=team_key(options.team_key_file, key_folder))
    actions = []
    for spec in mission_graph(config, options):
        node = Node(package=spec.package, executable=spec.executable, name=spec.node_name,
                    namespace=spec.namespace or None, parameters=[mission_file, spec.parameters], output='screen',
                    ros_arguments=['--enclave', enclave(spec.label)])
        actions.append(node)
        if spec.label == 'sim':  # the mission ends with the sim: stop the whole graph
            actions.append(RegisterEventHandler(OnProcessExit(
                target_action=node, on_exit=[EmitEvent(event=Shutdown(reason='mission over'))])))
    return actions


def generate_launch_description():
    return LaunchDescription([DeclareLaunchArgument(name, default_value=default) for name, default in ARGUMENTS.items()]
                             + [OpaqueFunction(function=_graph)])
