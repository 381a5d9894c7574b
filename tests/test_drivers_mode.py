"""Drivers mode over real DDS on loopback: the sim streams like real drivers, agents run on their own clock.

* whole 4-UAV missions in drivers mode against the lock-step missions of the same seeds and planner
  (the lock-step graph equals the in-process batched world bit for bit: test_graph_parity.py);
* one agent_node against stand-in drivers (tests/ros_processes/fake_drivers.py): a hovering UAV with a
  30 Hz camera spends no budget until it arrives; skewed image / pose stamps give no measurement; a
  waypoint never reached ends in the documented fallback (hold, FAILED status, record written);
* an agent killed mid-mission: the others finish.
"""
import json
import pathlib
import signal
import subprocess
import sys

import numpy as np
import pytest
from uav_ipp_msgs.msg import AgentStatus, MissionState

from uav_ipp_agent.lattice import Lattice
from uav_ipp_sim.team_policies import make_team_policy
from uav_ipp_train.bringup.launcher import default_mission_file, executable_path, prepare_mission
from uav_ipp_train.learning.evaluation import run_missions

sys.path.insert(0, str(pathlib.Path(__file__).parent / 'ros_processes'))
from mission_runs import PROBE, agent_record, finish  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
FAKE_DRIVERS = pathlib.Path(__file__).parent / 'ros_processes' / 'fake_drivers.py'
SEEDS = (1, 2, 3, 4, 5)
BUDGET = 6


def drivers_mission(run_dir, ros_env, overrides, *extra, timeout=120):
    command = [sys.executable, '-m', 'uav_ipp_train.bringup.mission_cli', '--run-dir', str(run_dir), '--mode',
               'drivers', '--domain-id', ros_env['ROS_DOMAIN_ID'], '--timeout', str(timeout), *extra]
    for item in overrides:
        command += ['--set', item]
    return subprocess.Popen(command, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_drivers_missions_match_lockstep_within_the_bar(tmp_path, ros_env):
    """Five seeds, 4 UAVs, greedy: every drivers-mode mission completes with every UAV's budget flown, and the
    mean final ROI entropy and F1 are within 0.05 of the lock-step missions of the same seeds."""
    drivers = {'roi_entropy': [], 'f1': []}
    for seed in SEEDS:
        run_dir = tmp_path / f'seed{seed}'
        mission = drivers_mission(run_dir, ros_env, [f'seed={seed}', 'n_agents=4', f'budget={BUDGET}'],
                                  '--planner', 'greedy')
        output, _ = finish(mission, run_dir)
        assert mission.returncode == 0, output
        metrics = json.loads((run_dir / 'metrics.json').read_text())
        assert metrics['mission']['phase'] == 'finished' and metrics['mission']['failed_agents'] == [], metrics
        for uav in range(4):
            record = agent_record(run_dir, uav)
            assert int(record['steps']) == BUDGET and bool(record['complete'])
            assert int(record['measurements']) == BUDGET + 1            # one per waypoint, never per frame
            assert int(record['images_in_flight']) > 0                  # the camera streamed while flying
            # a clean run: nothing refused, but for stamps a heavily loaded machine delivers more than the
            # tolerance late (counted, dropped, harmless): at most 1 % of what the agent handled
            rejected = int(record['rejected_poses']) + int(record['rejected_images'])
            assert rejected <= 0.01 * (int(record['handled_poses']) + int(record['handled_images'])), rejected
        with np.load(run_dir / 'mission_record.npz') as sim:
            assert str(sim['mode']) == 'drivers' and int(sim['rejected_goals'].sum()) == 0
            speeds = np.linalg.norm(np.diff(sim['trajectory'], axis=0), axis=-1) / \
                np.diff(sim['trajectory_t'])[:, None]
            assert speeds.max() <= 5.0 + 1e-6                           # the paper's kinematics
        for name in ('roi_entropy', 'f1'):
            drivers[name].append(metrics['global'][name])
    config, _ = prepare_mission(default_mission_file(), ['n_agents=4', f'budget={BUDGET}'])
    lockstep = run_missions(config, make_team_policy('greedy', config), list(SEEDS), n_envs=len(SEEDS))
    for name in ('roi_entropy', 'f1'):
        gap = abs(float(np.mean(drivers[name])) - float(np.mean(lockstep.final(name))))
        assert gap <= 0.05, (name, drivers[name], lockstep.final(name).tolist())


def start_agent(ros_env, run_dir, *params):
    mission = run_dir / 'mission.yaml'
    command = [str(executable_path('uav_ipp_agent', 'agent_node')), '--ros-args', '-r', '__ns:=/uav0',
               '--params-file', str(mission), '-p', 'uav_id:=0', '-p', 'mode:=drivers', '-p', 'planner:=greedy',
               '-p', 'wait_for_comms:=false', '-p', f'output_dir:={run_dir}', *params]
    return subprocess.Popen(command, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def fly_fake_drivers(tmp_path, ros_env, scenario, agent_params=(), **options):
    """One agent_node in drivers mode against fake_drivers.py; returns (drivers report, agent record, agent log)."""
    import yaml
    run_dir = tmp_path / scenario
    run_dir.mkdir()
    config, parameters = prepare_mission(default_mission_file(), ['n_agents=1', 'budget=4', 'start_policy=fixed',
                                                                  'start_nodes=[2, 2, 0]'])
    (run_dir / 'mission.yaml').write_text(yaml.safe_dump(parameters))
    start = Lattice.from_config(config).position(np.array([2, 2, 0]))
    agent = start_agent(ros_env, run_dir, *agent_params)
    args = [sys.executable, str(FAKE_DRIVERS), '--scenario', scenario, '--start', *map(str, start)]
    for key, value in options.items():
        args += [f'--{key.replace("_", "-")}', str(value)]
    try:
        drivers = subprocess.run(args, env=ros_env, capture_output=True, text=True, timeout=90)
        assert drivers.returncode == 0, drivers.stderr
        report = json.loads(drivers.stdout.strip().splitlines()[-1])
        agent.send_signal(signal.SIGINT)                 # a stopped agent keeps what it collected
        log, _ = agent.communicate(timeout=20)
    finally:
        if agent.poll() is None:
            agent.kill()
    record = dict(np.load(run_dir / 'uav0.npz'))
    return report, record, log


def test_hovering_uav_with_a_30hz_camera_spends_nothing_until_it_arrives(tmp_path, ros_env):
    report, record, log = fly_fake_drivers(tmp_path, ros_env, 'hover', hover_s=2.0, waypoints=2, duration=25)
    assert report['moves'] == 2 and report['images'] > 150, report       # ~6 s of a 30 Hz camera
    # step 0 at the start node, then one measurement at each of the two waypoints reached, none while the
    # UAV hovered away from its commanded waypoint for 2 s each time
    assert int(record['measurements']) == 3 and int(record['steps']) == 2, log
    assert len(report['goals']) == 3                                      # one goal per measurement
    assert int(record['images_in_flight']) > 100
    np.testing.assert_array_equal(record['nodes'][0], [2, 2, 0])


def test_skewed_image_and_pose_stamps_give_no_measurement(tmp_path, ros_env):
    report, record, log = fly_fake_drivers(tmp_path, ros_env, 'skew', duration=4)
    assert report['images'] > 60 and report['poses'] >= 6, report
    assert int(record['measurements']) == 0 and int(record['steps']) == -1 and record['nodes'].shape[0] == 0
    assert int(record['images_skewed']) > 0, log


def test_a_waypoint_never_reached_ends_in_the_documented_fallback(tmp_path, ros_env):
    report, record, log = fly_fake_drivers(tmp_path, ros_env, 'never',
                                           ['-p', 'waypoint_timeout:=1.5', '-p', 'max_waypoint_retries:=1'],
                                           duration=20)
    assert report['last']['state'] == AgentStatus.STATE_FAILED, report
    assert 'holding' in report['last']['message'] and 'not reached' in report['last']['message']
    assert len(report['goals']) == 2                                      # the goal, then one re-command
    assert int(record['waypoint_timeouts']) == 2 and int(record['measurements']) == 1
    assert bool(record['complete']) and 'holding' in str(record['final_message'])


def test_an_agent_killed_mid_mission_does_not_stop_the_others(tmp_path, ros_env):
    run_dir = tmp_path / 'run'
    probe = subprocess.Popen([sys.executable, str(PROBE), '--n-agents', '3', '--run-dir', str(run_dir), '--timeout',
                              '100', '--signal', 'uav1:2:KILL'], env=ros_env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    mission = drivers_mission(run_dir, ros_env, ['seed=7', 'n_agents=3', 'budget=5'], '--planner', 'lawnmower')
    output, report = finish(mission, run_dir, probe)
    assert mission.returncode == 0, output
    assert [s['label'] for s in report['signalled']] == ['uav1'], report
    assert report['phase'] == MissionState.PHASE_FINISHED and report['failed_agents'] == [1], report
    for uav in (0, 2):
        record = agent_record(run_dir, uav)
        assert int(record['steps']) == 5 and bool(record['complete'])
    assert 'marked failed' in (run_dir / 'logs' / 'sim.log').read_text()
    with np.load(run_dir / 'mission_record.npz') as sim:
        assert sim['failed_agents'].tolist() == [1] and str(sim['phase']) == 'finished'
    assert json.loads((run_dir / 'processes.json').read_text())['processes']['uav1']['exit_code'] == -9
