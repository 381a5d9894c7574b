"""The four packages are valid ROS 2 packages, and `ros2 run <pkg> <exe>` would find every executable."""
import ast
import importlib.metadata
import os
import pathlib
import subprocess

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory
from catkin_pkg.package import parse_package

SRC = pathlib.Path(__file__).resolve().parents[1] / 'ros2_ws/src'
PACKAGES = ['uav_ipp_msgs', 'uav_ipp_agent', 'uav_ipp_sim', 'uav_ipp_train']
PYTHON_PACKAGES = PACKAGES[1:]


@pytest.mark.parametrize('name', PACKAGES)
def test_package_xml_is_valid_and_installed(name):
    package = parse_package(str(SRC / name / 'package.xml'))
    package.validate()  # rejects malformed maintainers, missing licence, bad names
    assert package.name == name
    share = pathlib.Path(get_package_share_directory(name))
    assert (share / 'package.xml').is_file()


def console_scripts(name):
    return [ep.name for ep in importlib.metadata.distribution(name).entry_points if ep.group == 'console_scripts']


@pytest.mark.parametrize('name', PYTHON_PACKAGES)
def test_executables_resolve_where_ros2_run_looks(name):
    executables = console_scripts(name)
    assert executables, f'{name} declares no executables'
    lib_dir = pathlib.Path(get_package_prefix(name)) / 'lib' / name
    for exe in executables:
        path = lib_dir / exe
        assert path.is_file() and os.access(path, os.X_OK), f'{path} missing or not executable'


@pytest.mark.parametrize('name', PYTHON_PACKAGES)
def test_executables_start(name, ros_env):
    """Each executable at least parses its arguments (--help exits 0 without touching DDS)."""
    lib_dir = pathlib.Path(get_package_prefix(name)) / 'lib' / name
    for exe in console_scripts(name):
        result = subprocess.run([str(lib_dir / exe), '--help'], env=ros_env, capture_output=True, text=True,
                                timeout=120)
        assert result.returncode == 0, f'{exe} --help failed:\n{result.stdout}\n{result.stderr}'
        assert 'usage' in (result.stdout + result.stderr).lower(), f'{exe} --help printed no usage'


# The ROS adapters: node executables, the one QoS contract module every node imports and the process around
# every node (node_process.run_node).
ROS_ADAPTER_MODULES = {'qos.py', 'node_process.py'}


def imports_of(module: pathlib.Path) -> set[str]:
    """Top-level dotted names a module imports (absolute, at any indentation)."""
    names = set()
    for node in ast.walk(ast.parse(module.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def python_modules(package: str):
    return sorted((SRC / package / package).rglob('*.py'))


@pytest.mark.parametrize('name', PYTHON_PACKAGES)
def test_core_modules_do_not_import_rclpy(name):
    """The numerical core stays free of rclpy: only *_node.py modules and qos.py may use it."""
    for module in python_modules(name):
        if module.name.endswith('_node.py') or module.name in ROS_ADAPTER_MODULES:
            continue
        assert not any(n == 'rclpy' or n.startswith('rclpy.') for n in imports_of(module)), f'{module} imports rclpy'


def test_sim_package_does_not_import_train():
    for module in python_modules('uav_ipp_sim'):
        assert not any(n.startswith('uav_ipp_train') for n in imports_of(module)), f'{module} imports uav_ipp_train'


def test_agent_package_imports_neither_sim_nor_train():
    """A real UAV installs uav_ipp_agent alone: imports point train -> sim -> agent."""
    for module in python_modules('uav_ipp_agent'):
        for forbidden in ('uav_ipp_sim', 'uav_ipp_train'):
            assert not any(n.startswith(forbidden) for n in imports_of(module)), f'{module} imports {forbidden}'


# Which subpackage of uav_ipp_train may import which (uav_ipp_train/__init__.py says why).
TRAIN_SUBPACKAGE_IMPORTS = {
    'learning': {'adr', 'data'},
    'adr': set(),
    'data': set(),
    'bringup': {'data'},
}


def test_train_subpackages_import_only_what_their_docstring_allows():
    root = SRC / 'uav_ipp_train' / 'uav_ipp_train'
    found = {p.name for p in root.iterdir() if p.is_dir() and (p / '__init__.py').is_file()}
    assert found == set(TRAIN_SUBPACKAGE_IMPORTS), f'subpackages {sorted(found)} vs the rules'
    for sub, allowed in TRAIN_SUBPACKAGE_IMPORTS.items():
        assert (root / sub / '__init__.py').read_text().startswith('"""'), f'{sub}/__init__.py has no docstring'
        for module in (root / sub).rglob('*.py'):
            for name in imports_of(module):
                parts = name.split('.')
                if parts[0] == 'uav_ipp_train' and len(parts) > 1 and parts[1] in TRAIN_SUBPACKAGE_IMPORTS:
                    assert parts[1] == sub or parts[1] in allowed, f'{module} imports {name}'
    for module in root.glob('*.py'):  # shared top-level modules import no subpackage
        assert not any(n.split('.')[1:2] and n.split('.')[1] in TRAIN_SUBPACKAGE_IMPORTS
                       for n in imports_of(module) if n.startswith('uav_ipp_train.')), f'{module}'


@pytest.mark.parametrize('name', PYTHON_PACKAGES)
def test_one_naming_rule_for_executables(name):
    """Executables live in *_cli.py (tools) or *_node.py (ROS nodes); every other module is a library."""
    targets = {ep.value.split(':')[0] for ep in importlib.metadata.distribution(name).entry_points
               if ep.group == 'console_scripts'}
    for target in targets:
        assert target.rsplit('.', 1)[-1].endswith(('_cli', '_node')), f'executable module {target}'
    for module in python_modules(name):
        dotted = '.'.join(module.relative_to(SRC / name).with_suffix('').parts)
        is_executable = module.name.endswith(('_cli.py', '_node.py'))
        assert is_executable == (dotted in targets), f'{dotted}: executable name rule vs setup.py'


OUTSIDE = '..' + '/shared'  # the folder beside the repository (spelt so that this file does not cite it)


def test_repository_cites_no_file_outside_it():
    """Code and docs refer to docs/, never to files beside the repository."""
    repo = SRC.parents[1]
    for path in [*repo.glob('*.md'), *(repo / 'docs').rglob('*.md'), *(repo / 'ros2_ws/src').rglob('*.py'),
                 *(repo / 'tests').rglob('*.py'), *(repo / 'bench').rglob('*.py'), *(repo / 'scripts').glob('*')]:
        if path.is_file() and path != pathlib.Path(__file__):
            assert OUTSIDE not in path.read_text(errors='replace'), f'{path} cites {OUTSIDE}'
