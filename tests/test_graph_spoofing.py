"""An outside node sends a UAV bad poses and goals (tests/ros_processes/spoofer.py): wrong frame, stale
stamp, NaN, off-lattice, and a second goal for the step after the agent's own. The lock-step mission with
the spoofer flies exactly the trajectories and builds exactly the maps of a clean run with the same seed;
every spoofed input is counted."""
import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent / 'ros_processes'))
from mission_runs import agent_record, finish, start_mission  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
SPOOFER = pathlib.Path(__file__).parent / 'ros_processes' / 'spoofer.py'
OVERRIDES = ['seed=11', 'n_agents=2', 'budget=5']


def fly(run_dir, ros_env, spoof: bool):
    spoofer = subprocess.Popen([sys.executable, str(SPOOFER), '--uav', '0', '--timeout', '80', '--n-agents', '2'],
                               env=ros_env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) if spoof else None
    mission = start_mission(run_dir, ros_env, OVERRIDES, '--planner', 'greedy', *(('--observers', '1') if spoof else ()))
    output, _ = finish(mission, run_dir)
    assert mission.returncode == 0, output
    sent = None
    if spoofer is not None:
        out, err = spoofer.communicate(timeout=30)
        assert spoofer.returncode == 0, err
        sent = json.loads(out.strip().splitlines()[-1])
    with np.load(run_dir / 'mission_record.npz') as record:
        sim = {name: record[name].copy() for name in record.files}
    return sim, [agent_record(run_dir, uav) for uav in range(2)], sent


def test_spoofed_poses_and_goals_change_nothing_and_are_counted(tmp_path, ros_env):
    clean_sim, clean_agents, _ = fly(tmp_path / 'clean', ros_env, spoof=False)
    sim, agents, sent = fly(tmp_path / 'spoofed', ros_env, spoof=True)
    assert sent['poses'] >= 10 and sent['goals'] >= 20 and sent['duplicates'] >= 3, sent
    np.testing.assert_array_equal(sim['nodes'], clean_sim['nodes'])
    np.testing.assert_array_equal(sim['global_logodds'], clean_sim['global_logodds'])
    for spoofed, clean in zip(agents, clean_agents):
        np.testing.assert_array_equal(spoofed['nodes'], clean['nodes'])
        np.testing.assert_array_equal(spoofed['logodds'], clean['logodds'])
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
