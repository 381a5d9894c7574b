"""Nothing collected is lost when the sim dies: agents and relay notice its silence, write their records and
end with a clear status; the launcher then stops the graph within seconds (no process is left behind)."""
import json
import pathlib
import subprocess
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent / 'ros_processes'))
from mission_runs import PROBE, start_mission  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_a_frozen_sim_leaves_every_record_on_disk_and_the_graph_ends(tmp_path, ros_env):
    run_dir = tmp_path / 'run'
    probe = subprocess.Popen([sys.executable, str(PROBE), '--n-agents', '2', '--run-dir', str(run_dir), '--timeout',
                              '40', '--signal', 'sim:2:STOP'], env=ros_env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    started = time.monotonic()
    mission = start_mission(run_dir, ros_env, ['seed=2', 'n_agents=2', 'budget=8'], '--min-step-period', '0.5',
                            '--sim-timeout', '3', '--no-report')
    try:
        output, _ = mission.communicate(timeout=120)
    finally:
        for process in (mission, probe):
            if process.poll() is None:
                process.kill()
    elapsed = time.monotonic() - started
    assert mission.returncode == 1 and 'every agent has ended while the sim has not' in output, output
    assert elapsed < 60, elapsed                                   # not the launcher's 90 s mission timeout
    processes = json.loads((run_dir / 'processes.json').read_text())['processes']
    for uav in (0, 1):
        assert processes[f'uav{uav}']['exit_code'] == 3, processes
        with np.load(run_dir / 'agents' / f'uav{uav}.npz') as record:
            assert not bool(record['complete']) and 1 <= int(record['steps']) < 8   # frozen at step 2
            assert 'the sim is gone' in str(record['final_message'])
        assert 'the sim is gone' in (run_dir / 'logs' / f'uav{uav}.log').read_text()
    assert processes['comms_relay']['exit_code'] == 3
    assert json.loads((run_dir / 'comms.json').read_text())['counts']['forwarded'] > 0
    assert all(info['exit_code'] is not None for info in processes.values()), processes


def test_a_node_that_cannot_start_is_reported_with_its_own_error_line(tmp_path, ros_env):
    """A terrain image that exists but does not decode passes the file checks and fails in the sim: the launcher
    prints the sim's own error line and ends, instead of a bare exit code."""
    corrupt = tmp_path / 'terrain.png'
    corrupt.write_bytes(b'\x89PNG\r\n\x1a\nnot really a png')
    mission = start_mission(tmp_path / 'run', ros_env, ['n_agents=1', 'budget=2', 'scenario.name=image',
                                                         f'scenario.image_path={corrupt}'], '--no-report')
    output, _ = mission.communicate(timeout=120)
    assert mission.returncode == 1, output
    assert 'mission: sim:' in output and 'not a readable image' in output, output


def test_a_team_larger_than_the_free_memory_is_refused_before_anything_starts(capsys):
    from uav_ipp_train.bringup import mission_cli
    from uav_ipp_train.bringup.launcher import team_fits
    assert team_fits(1) == ''
    assert 'MiB' in team_fits(10 ** 6)
    assert mission_cli.main(['--set', 'n_agents=300', '--run-dir', '/nonexistent/never-created']) == 2
    assert 'n_agents' in capsys.readouterr().err and not pathlib.Path('/nonexistent/never-created').exists()


def test_sigint_to_the_launcher_stops_every_child_within_seconds_and_keeps_the_records(tmp_path, ros_env):
    """Ctrl-C on a running mission: each node gets SIGINT and ends by itself (no SIGTERM / SIGKILL needed), the
    agents write their records first (complete False), and nothing is left running."""
    import signal as signals
    run_dir = tmp_path / 'run'
    mission = start_mission(run_dir, ros_env, ['seed=2', 'n_agents=2', 'budget=30'], '--min-step-period', '0.5',
                            '--no-report')
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not list((run_dir / 'logs').glob('sim.log')):
            time.sleep(0.2)
        while time.monotonic() < deadline and 'starting' not in (run_dir / 'logs' / 'sim.log').read_text():
            time.sleep(0.2)
        time.sleep(2.0)                                         # a few steps into the mission
        mission.send_signal(signals.SIGINT)
        sent = time.monotonic()
        output, _ = mission.communicate(timeout=30)
        stopped_in = time.monotonic() - sent
    finally:
        if mission.poll() is None:
            mission.kill()
    assert stopped_in < 10, (stopped_in, output)
    assert 'ignored SIGINT' not in output and 'interrupted' in output, output
    processes = json.loads((run_dir / 'processes.json').read_text())['processes']
    assert all(info['exit_code'] is not None for info in processes.values()), processes
    for uav in (0, 1):
        with np.load(run_dir / 'agents' / f'uav{uav}.npz') as record:
            assert not bool(record['complete']) and 1 <= int(record['steps']) < 30
