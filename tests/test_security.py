"""SROS2 for full installs (uav_ipp_train.bringup.sros2_policy): the policy lists exactly the topics each node of
a live graph uses, every process runs in its own enclave, and on this PyPI toolchain (Fast DDS without security
plugins) a graph asked to enforce security refuses to start instead of running unprotected."""
import json
import pathlib
import subprocess
import sys
import xml.etree.ElementTree as ElementTree

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent / 'ros_processes'))
from mission_runs import finish, start_mission  # noqa: E402

from uav_ipp_train.bringup.sros2_policy import (  # noqa: E402
    COMMON_PUBLISH,
    COMMON_SUBSCRIBE,
    enclave_labels,
    graph_policy,
    graph_topics,
)

CENSUS = pathlib.Path(__file__).parent / 'ros_processes' / 'graph_census.py'
DRIVERS_ONLY = {'/clock'}   # agents and relay read /clock only with use_sim_time (drivers mode)


def test_the_policy_is_well_formed_and_gives_each_uav_its_own_topics_only():
    root = ElementTree.fromstring(graph_policy(3).encode())
    assert root.tag == 'policy' and root.get('version') == '0.2.0'
    enclaves = {e.get('path'): e for e in root.iter('enclave')}
    assert sorted(enclaves) == sorted(f'/uav_ipp/{label}' for label in enclave_labels(3))
    agent = enclaves['/uav_ipp/uav1'].find('profiles/profile')
    assert (agent.get('ns'), agent.get('node')) == ('/uav1', 'agent')
    published = [t.text for t in agent.findall("topics[@publish='ALLOW']/topic")]
    assert all(t.startswith('/uav1/') for t in published if t not in COMMON_PUBLISH), published
    everything = [t.text for t in agent.iter('topic')]
    assert not any(other in t for t in everything for other in ('/uav0/', '/uav2/', '/ground_truth/')), everything
    observer = enclaves['/uav_ipp/observer']
    assert {p.get('node') for p in observer.iter('profile')} == {'bag_recorder', 'trainer', 'collector'}
    assert all(t.text in COMMON_PUBLISH for p in observer.iter('profile')
               for t in p.findall("topics[@publish='ALLOW']/topic"))


@pytest.mark.ros
def test_the_policy_allows_what_each_node_of_a_live_graph_uses_and_nothing_more(tmp_path, ros_env):
    census = subprocess.Popen([sys.executable, str(CENSUS), '--n-agents', '2', '--timeout', '80'], env=ros_env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mission = start_mission(tmp_path / 'run', ros_env, ['seed=4', 'n_agents=2', 'budget=4'], '--min-step-period', '0.5',
                            '--no-report')
    output, _ = finish(mission, tmp_path / 'run')
    assert mission.returncode == 0, output
    out, err = census.communicate(timeout=60)
    assert census.returncode == 0, err
    live = json.loads(out.strip().splitlines()[-1])
    for label, access in graph_topics(2).items():
        allowed = {'publish': set(access['publish']) | {'/' + t.lstrip('/') for t in COMMON_PUBLISH},
                   'subscribe': set(access['subscribe']) | {'/' + t.lstrip('/') for t in COMMON_SUBSCRIBE}}
        for kind in ('publish', 'subscribe'):
            used = set(live[label][kind])
            assert used, (label, kind)
            assert used <= allowed[kind], (label, kind, sorted(used - allowed[kind]))       # the policy allows it
            assert set(access[kind]) - used <= DRIVERS_ONLY, (label, kind, sorted(set(access[kind]) - used))


@pytest.mark.ros
def test_an_enforced_graph_refuses_to_start_on_a_toolchain_without_dds_security(tmp_path, ros_env):
    """Every node looks for its own enclave (/uav_ipp/<label>) and fails closed: with an empty keystore the
    launcher reports the node's own security error instead of running an unprotected graph."""
    keystore = tmp_path / 'keystore'
    (keystore / 'enclaves').mkdir(parents=True)
    env = dict(ros_env, ROS_SECURITY_ENABLE='true', ROS_SECURITY_STRATEGY='Enforce',
               ROS_SECURITY_KEYSTORE=str(keystore))
    mission = start_mission(tmp_path / 'run', env, ['n_agents=1', 'budget=2'], '--no-report')
    output, _ = mission.communicate(timeout=120)
    assert mission.returncode != 0, output
    assert 'SECURITY ERROR' in output and 'enclaves/uav_ipp/' in output, output
