"""The install path the Docker image takes is the one this run took: scripts/setup.sh into an isolated venv,
ROS from the pinned wheels, colcon under the venv's Python. Checked on the result of this run's own setup
(CI runs it on a fresh clone), since no container engine runs here."""
import os
import pathlib
import re
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
VENV = REPO / '.venv'


def test_dockerfile_runs_the_setup_script_on_python_311():
    text = (REPO / 'docker' / 'Dockerfile').read_text()
    base = re.search(r'^FROM\s+(\S+)', text, re.M).group(1)
    assert base.startswith('python:3.11'), base                 # the ROS wheels are cp311
    runs = ' '.join(re.findall(r'^RUN\s+(.*(?:\\\n.*)*)', text, re.M))
    assert 'scripts/setup.sh' in runs and 'pip install' not in runs and 'colcon' not in runs
    for source in ('requirements', 'scripts', 'ros2_ws/src', 'ros2_ws/compat'):
        assert re.search(rf'^COPY\s+{re.escape(source)}\s', text, re.M), source
    entry = (REPO / 'docker' / 'entrypoint.sh').read_text()
    assert 'scripts/env.sh' in entry and 'install/*/lib/*/' in entry


def test_the_venv_sees_no_system_packages_and_holds_the_pinned_stack():
    config = (VENV / 'pyvenv.cfg').read_text()
    assert re.search(r'include-system-site-packages\s*=\s*false', config), config
    assert pathlib.Path(sys.prefix).resolve() == VENV.resolve()
    import numpy
    import rclpy
    pins = dict(line.split('==') for line in (REPO / 'requirements' / 'python.txt').read_text().splitlines()
                if '==' in line and not line.startswith('#'))
    assert numpy.__version__ == pins['numpy']
    for module in (numpy, rclpy):
        assert pathlib.Path(module.__file__).resolve().is_relative_to(VENV.resolve()), module.__file__


def test_every_executable_starts_the_venv_python():
    scripts = sorted(p for p in (REPO / 'ros2_ws' / 'install').glob('*/lib/*/*')
                     if p.is_file() and os.access(p, os.X_OK))
    assert len(scripts) >= 15, scripts
    for script in scripts:
        first = script.read_text(errors='replace').splitlines()[0]
        interpreter = pathlib.Path(first[2:].split()[0])
        # the venv's own entry, not what it links to: a shebang of the base interpreter would lose the venv
        assert first.startswith('#!') and interpreter == VENV / 'bin' / 'python', (script, first)
