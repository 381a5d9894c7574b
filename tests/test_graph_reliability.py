"""Reliability of the mission graph: real processes feed bad input to real nodes over DDS on loopback.

Each test runs a short mission with the `mission` launcher (sim_node, comms_relay, agent_node per UAV)
and a probe process (tests/ros_processes/graph_probe.py) that misbehaves on cue. Every bad input must
be logged and counted (AgentStatus counters), the nodes keep running, and the mission completes with
its records written."""
import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent / 'ros_processes'))
from graph_probe import INJECTED  # noqa: E402
from mission_runs import agent_record, finish, start_mission, start_probe  # noqa: E402
from uav_ipp_msgs.msg import AgentStatus, MissionState  # noqa: E402


def test_bad_images_poses_and_packets_are_counted_and_the_mission_completes(tmp_path, ros_env):
    run_dir = tmp_path / 'run'
    overrides = ['seed=3', 'n_agents=2', 'budget=5']
    # min_step_period keeps each step open long enough that the probe's inputs land where intended.
    probe = start_probe(ros_env, run_dir, 2, '--inject-uav', '0', '--inject-at', '1')
    mission = start_mission(run_dir, ros_env, overrides, '--min-step-period', '1.0')
    output, report = finish(mission, run_dir, probe)
    assert mission.returncode == 0, output
    assert report['phase'] == MissionState.PHASE_FINISHED and report['failed_agents'] == [], report
    status = report['statuses']['0']
    assert status['state'] == AgentStatus.STATE_DONE and status['mission_step'] == 5, status
    for counter in ('rejected_images', 'rejected_poses', 'rejected_packets', 'duplicate_packets'):
        assert status[counter] == INJECTED[counter], (counter, status)
    assert status['fused_packets'] >= INJECTED['fused_fake_packets']
    clean = report['statuses']['1']
    assert clean['state'] == AgentStatus.STATE_DONE
    assert clean['rejected_images'] == clean['rejected_poses'] == clean['rejected_packets'] == 0
    # The counters the node published are the ones it recorded, and each cause was logged.
    record = agent_record(run_dir, 0)
    for counter in ('rejected_images', 'rejected_poses', 'rejected_packets', 'fused_packets', 'duplicate_packets'):
        assert int(record[counter]) == status[counter]
    log = (run_dir / 'logs' / 'uav0.log').read_text()
    for cause in ('image is 10x10', "encoding 'mono8'", 'NaN or infinite pixels', 'outside [0, 1]',
                  'not a finite 3D position', 'outside the 50 m area', "frame 'odom'", 'from the nearest lattice node',
                  'stale packet', 'oversized patch', 'oversized packet', 'unknown sender', 'malformed packet',
                  'sender pose', 'too far ahead'):
        assert cause in log, f'{cause!r} not logged:\n{log}'
    assert np.asarray(record['nodes']).shape == (6, 3)


def test_killed_and_silent_agents_are_marked_failed_and_the_mission_goes_on(tmp_path, ros_env):
    run_dir = tmp_path / 'run'
    overrides = ['seed=5', 'n_agents=3', 'budget=6']
    # Steps are held open 0.5 s so the probe acts on its cue even on a loaded machine.
    probe = start_probe(ros_env, run_dir, 3, '--signal', 'uav1:1:KILL', '--signal', 'uav2:2:STOP')
    # generous for the live agent on a loaded machine; the killed and stopped ones fail either way
    mission = start_mission(run_dir, ros_env, overrides, '--goal-timeout', '4.0', '--round-timeout', '1.0',
                            '--comms-wait-timeout', '2.0', '--min-step-period', '0.5')
    output, report = finish(mission, run_dir, probe)
    assert mission.returncode == 0, output
    assert [s['label'] for s in report['signalled']] == ['uav1', 'uav2'], report
    assert report['phase'] == MissionState.PHASE_FINISHED and sorted(report['failed_agents']) == [1, 2], report
    assert report['statuses']['0']['state'] == AgentStatus.STATE_DONE
    assert 'marked failed' in (run_dir / 'logs' / 'sim.log').read_text()
    with np.load(run_dir / 'mission_record.npz') as record:
        assert int(record['steps']) == 6 and str(record['phase']) == 'finished'
        nodes, live = record['nodes'], record['live']
        assert nodes.shape == (7, 3, 3) and live.shape == (7, 3)
        assert live[:, 0].all() and not live[-1, 1] and not live[-1, 2]
        first_failed = int(np.flatnonzero(~live[:, 1])[0])
        assert (nodes[first_failed:, 1] == nodes[first_failed - 1, 1]).all()  # a failed UAV holds its node
    survivor = agent_record(run_dir, 0)
    assert int(survivor['steps']) == 6
    assert not (run_dir / 'agents' / 'uav1.npz').exists()  # killed before the end: nothing written, nothing torn
    processes = json.loads((run_dir / 'processes.json').read_text())['processes']
    assert processes['uav1']['exit_code'] == -9
    assert processes['uav0']['exit_code'] == 0 and processes['sim']['exit_code'] == 0


def test_thirty_percent_comms_drop_with_latency_still_completes(tmp_path, ros_env):
    run_dir = tmp_path / 'run'
    # With latency: the round-end marker must still come after the delayed packets.
    mission = start_mission(run_dir, ros_env, ['seed=11', 'n_agents=4', 'budget=4'], '--drop-probability', '0.3',
                            '--latency', '0.05', '--no-report')
    output, _ = finish(mission, run_dir)
    assert mission.returncode == 0, output
    comms = json.loads((run_dir / 'comms.json').read_text())
    counts = comms['counts']
    assert counts['dropped'] > 0 and counts['forwarded'] > 0, counts
    assert counts['rounds'] == 5 and counts['rounds_timed_out'] == 0, counts
    assert counts['markers'] == 5 * 4
    fused = 0
    for uav in range(4):
        record = agent_record(run_dir, uav)
        assert int(record['steps']) == 4
        fused += int(record['fused_packets'])
    assert fused == counts['forwarded']  # every delivered packet fused exactly once, none invented
    with np.load(run_dir / 'mission_record.npz') as record:
        assert record['failed_agents'].size == 0


@pytest.fixture
def policy_files(tmp_path):
    """A policy trained for another planning grid, and a path that does not exist (the corrupt file
    is the launcher test's)."""
    from uav_ipp_agent.actor import ActorInputSpec, ActorNetwork, save_policy
    mismatching = save_policy(tmp_path / 'grid9.pt', ActorNetwork(ActorInputSpec(grid_shape=(9, 9))))
    return {'planning grid': mismatching, 'does not exist': tmp_path / 'missing.pt'}


def test_agent_refuses_to_start_with_a_corrupt_or_mismatching_policy(policy_files, ros_env):
    from ament_index_python.packages import get_package_prefix
    exe = pathlib.Path(get_package_prefix('uav_ipp_agent')) / 'lib' / 'uav_ipp_agent' / 'agent_node'
    runs = {reason: subprocess.Popen([str(exe), '--ros-args', '-r', '__ns:=/uav0', '-p', 'uav_id:=0', '-p',
                                      'planner:=coma', '-p', f'policy_path:={path}'], env=ros_env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for reason, path in policy_files.items()}
    for reason, process in runs.items():
        try:
            out, err = process.communicate(timeout=60)
        finally:
            process.kill()
        assert process.returncode == 2, (reason, out, err)
        assert 'refusing to start' in err and str(policy_files[reason]) in err and reason in err, (reason, err)
        assert 'Traceback' not in err, err


def test_launcher_stops_at_once_when_an_agent_refuses_a_corrupt_policy(tmp_path, ros_env):
    corrupt = tmp_path / 'policy.pt'
    corrupt.write_bytes(b'PK\x03\x04 this is not a torch archive' * 10)
    run_dir = tmp_path / 'run'
    mission = start_mission(run_dir, ros_env, ['n_agents=1', 'budget=2'], '--planner', 'coma', '--policy', str(corrupt))
    output, _ = finish(mission, run_dir)
    assert mission.returncode == 1, output
    assert 'refusing to start' in output and str(corrupt) in output and 'corrupted' in output
    assert 'Traceback' not in output
    processes = json.loads((run_dir / 'processes.json').read_text())['processes']
    assert processes['uav0']['exit_code'] == 2
    assert all(p['exit_code'] is not None for p in processes.values())  # nothing left running
