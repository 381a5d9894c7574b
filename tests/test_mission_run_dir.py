"""A run folder holds one mission: `mission` never overwrites an earlier run's records (docs/conventions.md:
nothing already collected is lost). An existing --run-dir that is not empty is refused before anything starts."""
import os
import pathlib
import subprocess
import sys
import time

import pytest

from uav_ipp_agent.mission import MissionConfig, MissionConfigError


def earlier_run(run_dir: pathlib.Path) -> dict:
    """A folder as an earlier mission left it; returns {relative path: (bytes, mtime_ns)}."""
    files = {'mission.yaml': b'earlier mission\n', 'team.key': b'ab' * 32 + b'\n', 'logs/sim.log': b'sim said\n',
             'logs/uav0.log': b'uav0 said\n', 'agents/uav0.npz': b'belief', 'mission_record.npz': b'record',
             'comms.json': b'{}', 'processes.json': b'{}', 'metrics.json': b'{"global": {}}', 'report.png': b'png',
             'bag/metadata.yaml': b'bag', 'bag/bag_0.mcap': b'mcap'}
    for name, data in files.items():
        (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
        (run_dir / name).write_bytes(data)
    return snapshot(run_dir)


def snapshot(run_dir: pathlib.Path) -> dict:
    return {str(p.relative_to(run_dir)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(run_dir.rglob('*')) if p.is_file()}


def test_the_mission_cli_refuses_an_earlier_runs_folder_before_starting_anything(tmp_path, ros_env):
    run_dir = tmp_path / 'run'
    before = earlier_run(run_dir)
    start = time.monotonic()
    result = subprocess.run([sys.executable, '-m', 'uav_ipp_train.bringup.mission_cli', '--run-dir', str(run_dir),
                             '--record', '--planner', 'greedy', '--set', 'budget=2', '--timeout', '20'],
                            env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert 'already exists and is not empty' in result.stderr and str(run_dir) in result.stderr
    assert time.monotonic() - start < 30                        # no graph, no startup timeout
    assert 'ROS_DOMAIN_ID' not in result.stdout                 # the run never began
    assert snapshot(run_dir) == before                          # every earlier record untouched, nothing added


def test_a_run_dir_that_is_a_file_is_refused(tmp_path):
    from uav_ipp_train.bringup import mission_cli
    target = tmp_path / 'run'
    target.write_text('not a folder')
    assert mission_cli.main(['--run-dir', str(target), '--planner', 'greedy']) == 2
    assert target.read_text() == 'not a folder'


class Args:
    def __init__(self, run_dir='', runs_dir='runs', planner='greedy'):
        self.run_dir, self.runs_dir, self.planner = run_dir, runs_dir, planner


def test_a_new_or_empty_folder_is_claimed_once(tmp_path):
    from uav_ipp_train.bringup.mission_cli import _claim_run_dir, _run_dir_problem
    config = MissionConfig()
    empty = tmp_path / 'empty'
    empty.mkdir()
    assert _run_dir_problem(str(empty)) == '' and _run_dir_problem(str(tmp_path / 'new')) == ''
    assert _run_dir_problem('') == ''
    assert _claim_run_dir(Args(str(empty)), config) == empty.resolve()
    assert (empty / 'mission.yaml').is_file()
    assert 'not empty' in _run_dir_problem(str(empty))
    with pytest.raises(MissionConfigError, match='taken by another run'):   # a second run started at once
        _claim_run_dir(Args(str(empty)), config)
    # the default: a fresh timestamped folder, never an existing one
    runs = tmp_path / 'runs'
    first, second = (_claim_run_dir(Args(runs_dir=str(runs)), config) for _ in range(2))
    assert first != second and first.parent == second.parent == runs.resolve()
    assert first.name.endswith('-greedy') and (first / 'mission.yaml').is_file() and (second / 'mission.yaml').is_file()


def test_the_launcher_and_the_team_key_never_overwrite_an_earlier_run(tmp_path):
    from uav_ipp_train.bringup.launcher import MissionLauncher, team_key
    run_dir = tmp_path / 'run'
    before = earlier_run(run_dir)
    with pytest.raises(MissionConfigError, match='already exists'):
        team_key('', str(run_dir))
    launcher = MissionLauncher(run_dir, str(run_dir / 'mission.yaml'), [], domain_id=1, record=True)
    with pytest.raises(MissionConfigError, match='earlier run'):
        launcher.start()
    assert not launcher.processes and snapshot(run_dir) == before
    fresh = tmp_path / 'fresh'
    key = team_key('', str(fresh))
    assert os.stat(key).st_mode & 0o777 == 0o600
