"""Bad configuration and bad input at the edges of the real node processes (real DDS on loopback): a parameter of
the wrong type or value is one line and exit code 2; the comms relay ignores and counts mission states, true
poses and packet steps it cannot follow and keeps relaying; a node that dies of an unexpected error still writes
its record."""
import json
import pathlib
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix

pytestmark = pytest.mark.ros

HELPERS = pathlib.Path(__file__).parent / 'ros_processes'


def executable(package: str, name: str) -> str:
    return str(pathlib.Path(get_package_prefix(package)) / 'lib' / package / name)


AGENT, SIM, RELAY = ('uav_ipp_agent', 'agent_node'), ('uav_ipp_sim', 'sim_node'), ('uav_ipp_sim', 'comms_relay')
REFUSED = [  # (executable, --ros-args, what the one line must name)
    (AGENT, ['-p', 'sim_timeout:=5'], "parameter 'sim_timeout' to '5' of type 'INTEGER', expecting type 'DOUBLE'"),
    (AGENT, ['-p', 'status_period:=-1.0'], 'status_period is -1'),
    (SIM, ['-p', 'goal_timeout:=5'], "parameter 'goal_timeout' to '5' of type 'INTEGER'"),
    (SIM, ['-p', 'step_duration:=0.0'], 'step_duration is 0'),
    (SIM, ['-p', 'goal_grace:=-0.5'], 'goal_grace is -0.5'),
    (SIM, ['-p', 'resend_period:=.inf'], 'resend_period is inf'),
    (SIM, ['-p', 'goal_timeout'], "cannot start: Failed to parse ROS arguments: Couldn't parse parameter override"),
    (RELAY, ['-p', 'mode:=drivers', '-p', 'latency:=.nan'], 'latency is nan'),
    (RELAY, ['-p', 'round_timeout:=abc'], "parameter 'round_timeout' to 'abc' of type 'STRING'"),
    *[(('uav_ipp_train', name), ['-p', 'regex'], 'cannot start: Failed to parse ROS arguments')
      for name in ('record', 'play', 'collector', 'trainer')],
]


def test_a_wrong_parameter_is_one_line_and_exit_code_2(ros_env):
    runs = [(expected, subprocess.Popen([executable(*exe), '--ros-args', *args], env=ros_env, text=True,
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE))
            for exe, args, expected in REFUSED]
    for (exe, args, _), (expected, process) in zip(REFUSED, runs):
        try:
            out, err = process.communicate(timeout=60)
        finally:
            process.kill()
        assert process.returncode == 2, (args, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f'{exe[1]}: ') and expected in lines[0], (args, err)


def relay_record(tmp_path, ros_env, mode: str) -> tuple[dict, str]:
    """Run the relay (2 UAVs) against bad_relay_inputs.py; its record and log once it is stopped."""
    record = tmp_path / 'comms.json'
    relay = subprocess.Popen([executable(*RELAY), '--ros-args', '-p', f'mode:={mode}', '-p', 'round_timeout:=0.3',
                              '-p', f'record_path:={record}', '-p', 'mission.n_agents:=2'],
                             env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        helper = subprocess.run([sys.executable, str(HELPERS / 'bad_relay_inputs.py'), '30', mode], env=ros_env,
                                capture_output=True, text=True, timeout=90)
        alive = relay.poll() is None
        relay.send_signal(signal.SIGINT)
        log, _ = relay.communicate(timeout=30)
    finally:
        relay.kill()
    assert alive and relay.returncode == 0, log
    assert helper.returncode == 0, (helper.stdout, helper.stderr, log)  # the good step after them got through
    return json.loads(record.read_text()), log


@pytest.mark.parametrize('mode', ['lockstep', 'drivers'])
def test_relay_ignores_and_counts_mission_states_and_poses_it_cannot_follow(tmp_path, ros_env, mode):
    record, log = relay_record(tmp_path, ros_env, mode)
    counts = record['counts']
    assert counts['rejected_states'] == 2 and counts['rejected_poses'] == 1, counts
    # a step past the budget, and in lock-step one too far ahead of the state, opens no round and is not relayed
    assert counts['off_step'] == (2 if mode == 'lockstep' else 1), counts
    assert 'for step 4000000000: outside the mission (steps 0 .. 14)' in log, log
    assert list(record['bytes_per_step']) == ['1', '2'], record   # nothing counted for the steps it dropped
    assert counts['forwarded'] >= 1, counts
    assert 'UAVs [5] are not in 0 .. 1' in log and "n_agents 9 is not the mission's 2" in log, log
    assert '3 poses for 2 UAVs' in log, log
    assert 'Traceback' not in log, log


CRASHING_SIM = textwrap.dedent('''
    import sys
    from uav_ipp_sim import sim_node

    def heartbeat(self):
        raise RuntimeError('injected fault')

    sim_node.SimNode._heartbeat = heartbeat   # the first heartbeat, 1 s after start, kills the node
    sys.exit(sim_node.main(['sim_node', *sys.argv[1:]]))
''')


def test_the_sim_writes_its_record_when_it_dies_of_an_unexpected_error(tmp_path, ros_env):
    script, record = tmp_path / 'crashing_sim.py', tmp_path / 'mission_record.npz'
    script.write_text(CRASHING_SIM)
    sim = subprocess.run([sys.executable, str(script), '--ros-args', '-p', 'mission.n_agents:=1',
                          '-p', f'record_path:={record}'], env=ros_env, capture_output=True, text=True, timeout=60)
    assert sim.returncode == 1 and 'RuntimeError: injected fault' in sim.stderr, sim.stderr
    with np.load(record) as saved:
        assert str(saved['phase']) == 'waiting' and saved['rejected_goals'].shape == (1,)
