"""Outside nodes on the mission's domain, and what they cannot do. The lock-step mission flies exactly the
trajectories and builds exactly the maps of a clean run with the same seed, and every intrusion is counted:
- tests/ros_processes/spoofer.py sends a UAV bad poses and goals (wrong frame, stale stamp, NaN, off-lattice)
  and a second goal for the step after the agent's own;
- tests/ros_processes/forger.py sends well-formed team messages without the team key (forged markers,
  packets claiming teammates' next sequence numbers before theirs, packets on comms/out, a MissionState
  declaring every UAV failed, goals before the agent's own, all-1.0 images and poses stamped for the step,
  a stamp flood), while a second sim_node (another seed) and a keyless duplicate agent for uav1 run."""
import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(pathlib.Path(__file__).parent / 'ros_processes'))
from mission_runs import agent_record, finish, start_mission  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
SPOOFER = pathlib.Path(__file__).parent / 'ros_processes' / 'spoofer.py'
FORGER = pathlib.Path(__file__).parent / 'ros_processes' / 'forger.py'
OVERRIDES = ['seed=11', 'n_agents=2', 'budget=5', 'comms.range=1000']   # in range: packets are shared


def records(run_dir):
    with np.load(run_dir / 'mission_record.npz') as record:
        sim = {name: record[name].copy() for name in record.files}
    return sim, [agent_record(run_dir, uav) for uav in range(2)]


@pytest.fixture(scope='module')
def clean_run(tmp_path_factory, module_ros_env):
    run_dir = tmp_path_factory.mktemp('clean')
    mission = start_mission(run_dir, module_ros_env, OVERRIDES, '--planner', 'greedy')
    output, _ = finish(mission, run_dir)
    assert mission.returncode == 0, output
    return (*records(run_dir), json.loads((run_dir / 'comms.json').read_text()))


def assert_same_mission(sim, agents, clean):
    clean_sim, clean_agents = clean[:2]
    np.testing.assert_array_equal(sim['nodes'], clean_sim['nodes'])
    np.testing.assert_array_equal(sim['global_logodds'], clean_sim['global_logodds'])
    for spoofed, clean_agent in zip(agents, clean_agents):
        np.testing.assert_array_equal(spoofed['nodes'], clean_agent['nodes'])
        np.testing.assert_array_equal(spoofed['logodds'], clean_agent['logodds'])


def fly(run_dir, ros_env):
    spoofer = subprocess.Popen([sys.executable, str(SPOOFER), '--uav', '0', '--timeout', '80', '--n-agents', '2'],
                               env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # a step a second, so that the spoofer acts on every step however fast the agents decide (they decide in
    # ~0.5 ms since the torch-free path; the trajectories do not depend on the pace)
    mission = start_mission(run_dir, ros_env, OVERRIDES, '--planner', 'greedy', '--observers', '1',
                            '--min-step-period', '1.0')
    output, _ = finish(mission, run_dir)
    assert mission.returncode == 0, output
    out, err = spoofer.communicate(timeout=30)
    assert spoofer.returncode == 0, err
    return (*records(run_dir), json.loads(out.strip().splitlines()[-1]))


def test_spoofed_poses_and_goals_change_nothing_and_are_counted(tmp_path, ros_env, clean_run):
    clean_sim, clean_agents = clean_run[:2]
    sim, agents, sent = fly(tmp_path / 'spoofed', ros_env)
    assert sent['poses'] >= 10 and sent['goals'] >= 20 and sent['duplicates'] >= 3, sent
    assert_same_mission(sim, agents, clean_run)
    # every spoofed goal is counted, as rejected or as a duplicate (the last few may land after the record)
    counted = int(sim['rejected_goals'][0]) + int(sim['duplicate_goals'][0])
    assert sent['goals'] - 6 <= counted <= sent['goals'], (counted, sent)
    assert int(sim['rejected_goals'][1]) == int(sim['duplicate_goals'][1]) == 0 and int(sim['invalid_goals'][0]) == 0
    assert int(agents[0]['rejected_poses']) >= 10 and int(agents[1]['rejected_poses']) == 0
    assert int(clean_sim['rejected_goals'].sum()) == int(clean_agents[0]['rejected_poses']) == 0
    # the outside publisher on /uav0/pose and /uav0/goal_pose is seen and counted, not only its messages
    assert int(sim['publisher_alarms']) >= 1 and int(agents[0]['publisher_alarms']) >= 2
    assert int(clean_sim['publisher_alarms']) == 0 and all(int(a['publisher_alarms']) == 0 for a in clean_agents)
    assert 'ALARM' in (tmp_path / 'spoofed' / 'logs' / 'uav0.log').read_text()


def test_forged_team_messages_a_second_sim_and_a_duplicate_agent_change_nothing_and_are_counted(
        tmp_path, ros_env, clean_run):
    from uav_ipp_train.bringup.launcher import default_mission_file, executable_path, prepare_mission
    run_dir = tmp_path / 'forged'
    _, other = prepare_mission(default_mission_file(), ['seed=12', 'n_agents=2', 'budget=5', 'comms.range=1000'])
    other_file = tmp_path / 'other_mission.yaml'
    other_file.write_text(yaml.safe_dump(other))
    logs = tmp_path / 'outsiders'
    logs.mkdir()
    outsiders = {
        'forger': [sys.executable, str(FORGER), '--n-agents', '2', '--timeout', '80', '--seed', '11'],
        'second_sim': [str(executable_path('uav_ipp_sim', 'sim_node')), '--ros-args', '--params-file', str(other_file),
                       '-p', 'startup_timeout:=20.0', '-p', 'goal_timeout:=3.0'],
        'duplicate_uav1': [str(executable_path('uav_ipp_agent', 'agent_node')), '--ros-args', '-r', '__ns:=/uav1',
                           '--params-file', str(other_file), '-p', 'uav_id:=1', '-p', 'planner:=lawnmower'],
    }
    processes = {name: subprocess.Popen(command, env=ros_env, stdout=open(logs / f'{name}.out', 'w'),
                                        stderr=subprocess.STDOUT, text=True) for name, command in outsiders.items()}
    try:
        # a step a second, so that the outsiders act on every step (the trajectories do not depend on it)
        mission = start_mission(run_dir, ros_env, OVERRIDES, '--planner', 'greedy', '--observers', '1',
                                '--min-step-period', '1.0')
        output, _ = finish(mission, run_dir)
        assert mission.returncode == 0, output
        processes['forger'].wait(timeout=30)
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.terminate()
                process.wait(timeout=20)
    assert processes['forger'].returncode == 0, (logs / 'forger.out').read_text()
    sent = json.loads((logs / 'forger.out').read_text().strip().splitlines()[-1])
    assert sent['mission_states'] == 2 and sent['markers'] >= 24 and sent['goals'] >= 8, sent   # at 4+ steps
    sim, agents = records(run_dir)
    assert_same_mission(sim, agents, clean_run)
    assert str(sim['phase']) == 'finished' and sim['failed_agents'].size == 0 and bool(sim['authenticated'])
    # every kind of intrusion is counted where the operator sees it
    comms = json.loads((run_dir / 'comms.json').read_text())
    assert comms['counts']['unauthenticated'] >= 4 and comms['authenticated'], comms    # forged comms/out packets
    assert comms['counts']['forwarded'] == clean_run[2]['counts']['forwarded'] > 0      # nothing forged got through
    for uav, agent in enumerate(agents):
        assert int(agent['unauthenticated_messages']) >= 8, uav    # markers, packets, the forged mission states
        # frames the sim did not attest, counted whether they arrive before the sim's (held until the signed
        # state), after it, or after the step was measured (the forger sends 2 of each per step and UAV)
        assert int(agent['rejected_images']) >= 4 and int(agent['rejected_poses']) >= 4, (uav, agent)
        assert int(agent['publisher_alarms']) >= 1 and int(agent['conflicting_packets']) == 0, uav
        assert int(agent['fused_packets']) == int(clean_run[1][uav]['fused_packets']) > 0, uav   # all shared
    assert int(sim['rejected_goals'].sum()) >= 4                   # goals their agents did not confirm
    assert int(sim['unauthenticated_messages']) >= 1                # the duplicate agent's statuses
    assert int(sim['publisher_alarms']) >= 2                        # a second /mission/state, /uav1/status, goal_pose
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    assert metrics['mission']['authenticated'] and metrics['agents']['uav0']['unauthenticated_messages'] >= 8
    assert 'ALARM' in (run_dir / 'logs' / 'sim.log').read_text()
    assert 'UNAUTHENTICATED' in (logs / 'second_sim.out').read_text()
