"""The repository's Python passes the linter configured in ruff.toml (pyflakes, import order, single quotes,
120-column lines): the role ament_flake8's generated package test plays in a ROS 2 Python package."""
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]


def ruff(*args: str, cwd: pathlib.Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'ruff', 'check', '--no-cache', '--output-format', 'concise', *args],
                          cwd=cwd, capture_output=True, text=True, timeout=120)


def test_every_python_file_passes_the_linter():
    result = ruff('.')
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_linter_reports_each_rule_the_project_keeps(tmp_path):
    # The same configuration on a file that breaks each rule once: a silent linter would pass the test above.
    bad = tmp_path / 'bad.py'
    bad.write_text('import sys\nimport os\n\nname = "double"\n'
                   f"line = '{'x' * 120}'\n\n\ndef f():\n    return undefined_name\n")
    result = ruff('--config', str(REPO / 'ruff.toml'), str(bad), cwd=tmp_path)
    assert result.returncode == 1
    for rule in ('I001', 'F401', 'Q000', 'E501', 'F821'):
        assert f' {rule} ' in result.stdout, (rule, result.stdout)
