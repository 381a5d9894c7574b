"""Every package.xml resolves (`rosdep install` finds each key) and declares what the package imports.

Keys are checked against tests/fixtures/rosdistro/rosdistro_names.json: the rosdep keys that resolve on
Ubuntu noble and the packages released in ROS 2 Jazzy (see that folder's README.md for how it was made).
Python libraries without any rosdep key are not declared as keys; a package lists them in an XML comment

    <!-- pip-only: Python libraries with no rosdep key (pip, pinned in requirements/python.txt):
         name1
         name2
    -->

and requirements/python.txt pins them.
"""
import ast
import functools
import json
import pathlib
import re
import sys
import xml.etree.ElementTree as ET

import pytest
from catkin_pkg.package import parse_package

REPO = pathlib.Path(__file__).resolve().parents[1]
SRC = REPO / 'ros2_ws' / 'src'
WORKSPACE = ('uav_ipp_msgs', 'uav_ipp_agent', 'uav_ipp_sim', 'uav_ipp_train')
PYTHON_PACKAGES = WORKSPACE[1:]
ROSDISTRO = json.loads((REPO / 'tests' / 'fixtures' / 'rosdistro' / 'rosdistro_names.json').read_text())
ROSDEP_KEYS = frozenset(ROSDISTRO['rosdep_keys'])
ROSDEP_EOL_KEYS = frozenset(ROSDISTRO['rosdep_eol_keys'])
JAZZY_PACKAGES = frozenset(ROSDISTRO['jazzy_packages'])

# Imported Python library (dotted prefix) -> the rosdep key that installs it. A more specific prefix adds its
# key to the less specific ones: `torch.utils.tensorboard` needs python3-torch and the tensorboard package.
MODULE_KEYS = {
    'numpy': 'python3-numpy',
    'scipy': 'python3-scipy',
    'yaml': 'python3-yaml',
    'sklearn': 'python3-sklearn',
    'cv2': 'python3-opencv',
    'matplotlib': 'python3-matplotlib',
    'torch': 'python3-torch',              # python3-pytorch-pip is an end-of-life alias of it
    'torch.utils.tensorboard': 'python3-tensorboard-pip',
    'tensorboard': 'python3-tensorboard-pip',
    'tqdm': 'python3-tqdm',
    'numba': 'python3-numba',
    'gymnasium': 'python3-gymnasium-pip',
    'rosbags': 'python3-rosbags-pip',
    'mcap_ros2': 'mcap-ros2-support',
    'pytest': 'python3-pytest',
    'hypothesis': 'python3-hypothesis',
}
# Imported Python library -> its PyPI distribution, for libraries that have no rosdep key at all.
PIP_ONLY = {
    'llvmlite': 'llvmlite',
    'pettingzoo': 'pettingzoo',
    'mcap': 'mcap',
    'ray': 'ray',
    'threadpoolctl': 'threadpoolctl',   # scikit-learn's own dependency; rosdep has no key for it
}
# ROS packages (rclpy, launch, launch_ros, ament_index_python, *_msgs, rcl_interfaces, builtin_interfaces,
# this workspace's packages) are imported under their package name, which is their key.

# What only training uses: a UAV installs uav_ipp_agent alone, so the agent must not pull these in.
TRAINING_ONLY_MODULES = ('sklearn', 'tensorboard', 'torch.utils.tensorboard', 'pettingzoo', 'gymnasium',
                         'rosbags', 'mcap', 'mcap_ros2', 'ray', 'threadpoolctl')

REQUIREMENTS = REPO / 'requirements' / 'python.txt'
PIP_ONLY_HEADER = 'pip-only:'


def package_xml(name: str) -> pathlib.Path:
    return SRC / name / 'package.xml'


def declared_keys(name: str) -> dict[str, set[str]]:
    """'run' (depend/exec_depend) and 'all' (every kind of dependency) keys of a package.xml."""
    package = parse_package(str(package_xml(name)))
    run = {d.name for d in package.exec_depends}
    every = run | {d.name for d in (*package.build_depends, *package.buildtool_depends, *package.test_depends,
                                    *package.build_export_depends, *package.buildtool_export_depends,
                                    *package.doc_depends)}
    return {'run': run, 'all': every}


def pip_only_names(name: str) -> list[str]:
    """The names listed in the package.xml's `pip-only:` comment (empty when it has none)."""
    root = ET.parse(package_xml(name), parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))).getroot()
    comments = [c.text.strip() for c in root.iter(ET.Comment) if c.text.strip().startswith(PIP_ONLY_HEADER)]
    assert len(comments) <= 1, f'{name}/package.xml: more than one pip-only comment'
    if not comments:
        return []
    _header, _, body = comments[0].partition('\n')
    return [n for n in re.split(r'[\s,]+', body) if n]


def normalized(distribution: str) -> str:
    return re.sub(r'[-_.]+', '-', distribution).lower()


def pinned_requirements() -> set[str]:
    names = set()
    for line in REQUIREMENTS.read_text().splitlines():
        line = line.split('#', 1)[0].strip()
        if '==' in line:
            names.add(normalized(line.split('==', 1)[0].split('[', 1)[0]))
    return names


# ---------------------------------------------------------------------------------------------------------
# Imports
# ---------------------------------------------------------------------------------------------------------
def _catches_import_error(handler: ast.ExceptHandler) -> bool:
    if handler.type is None:
        return False
    types = handler.type.elts if isinstance(handler.type, ast.Tuple) else [handler.type]
    return any(isinstance(t, ast.Name) and t.id in ('ImportError', 'ModuleNotFoundError') for t in types)


def imports_of(path: pathlib.Path) -> dict[str, bool]:
    """Absolute dotted names a module imports (at any indentation) -> whether the import is optional
    (inside `try:` ... `except ImportError:`, or `pytest.importorskip('name')`)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    optional_nodes = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(_catches_import_error(h) for h in node.handlers):
            for statement in node.body:
                optional_nodes.update(id(n) for n in ast.walk(statement))
    found: dict[str, bool] = {}

    def add(dotted: str, optional: bool) -> None:
        found[dotted] = found.get(dotted, True) and optional

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, id(node) in optional_nodes)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            add(node.module, id(node) in optional_nodes)
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == 'importorskip' and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            add(node.args[0].value, True)
    return found


@functools.lru_cache(maxsize=None)
def helper_modules(test_folder: pathlib.Path) -> frozenset[str]:
    """Modules a test imports from beside itself or from the repository's tests/ (helpers it puts on sys.path)."""
    return frozenset(p.stem for p in [*test_folder.glob('*.py'), *(REPO / 'tests').rglob('*.py')])


def source_files(name: str) -> dict[str, list[pathlib.Path]]:
    """'run': the package's modules and launch files; 'test': its test/ folder. (setup.py is colcon's build
    input, run by setuptools, not an import of the installed package.)"""
    root = SRC / name
    return {'run': sorted([*(root / name).rglob('*.py'), *(root / 'launch').rglob('*.py')]),
            'test': sorted((root / 'test').rglob('*.py'))}


def needs_of(dotted: str, path: pathlib.Path, package: str, kind: str) -> list[tuple[str, str]]:
    """What one imported dotted name requires: [('key', key)] and/or [('pip', distribution)]; [] for the
    standard library, the package itself and (in tests) local helper modules."""
    top = dotted.split('.', 1)[0]
    if top in sys.stdlib_module_names or top == package:
        return []
    if kind == 'test' and top in helper_modules(path.parent):
        return []
    parts = dotted.split('.')
    prefixes = ['.'.join(parts[:i]) for i in range(1, len(parts) + 1)]
    needs = [('key', MODULE_KEYS[p]) for p in prefixes if p in MODULE_KEYS]
    needs += [('pip', PIP_ONLY[p]) for p in prefixes if p in PIP_ONLY]
    if not needs and (top in JAZZY_PACKAGES or top in WORKSPACE):
        needs = [('key', top)]
    assert needs, (f'{path}: imports {dotted!r}, which tests/test_package_dependencies.py does not map to a key: '
                   'add it to MODULE_KEYS (rosdep key) or PIP_ONLY (no rosdep key)')
    return needs


def required_imports(name: str, kind: str) -> list[tuple[pathlib.Path, str, bool]]:
    return [(path, dotted, optional) for path in source_files(name)[kind]
            for dotted, optional in sorted(imports_of(path).items())]


# ---------------------------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------------------------
def test_fixture_holds_the_keys_this_test_relies_on():
    assert 'python3-pytorch-pip' in ROSDEP_EOL_KEYS and 'python3-torch' in ROSDEP_KEYS
    assert {'rclpy', 'launch', 'launch_ros', 'tf2_msgs', 'rosidl_default_generators'} <= JAZZY_PACKAGES
    assert not set(WORKSPACE) & JAZZY_PACKAGES, 'a workspace package shadows a released Jazzy package'
    for module, key in MODULE_KEYS.items():
        assert key in ROSDEP_KEYS, f'MODULE_KEYS[{module!r}] = {key!r} is no rosdep key'


@pytest.mark.parametrize('name', WORKSPACE)
def test_package_xml_is_format_3_and_valid(name):
    package = parse_package(str(package_xml(name)))
    package.validate()
    assert package.package_format == 3
    assert package.name == name


@pytest.mark.parametrize('name', WORKSPACE)
def test_every_declared_key_resolves(name):
    """(a) `rosdep install --from-paths ros2_ws/src` finds every key: a rosdep key, a Jazzy package or ours."""
    for key in sorted(declared_keys(name)['all']):
        assert key not in ROSDEP_EOL_KEYS, f'{name}: {key} is an end-of-life rosdep alias, use its successor'
        assert key in ROSDEP_KEYS or key in JAZZY_PACKAGES or key in WORKSPACE, \
            f'{name}: <{key}> is neither a rosdep key (noble) nor a ROS 2 Jazzy package nor a workspace package'


@pytest.mark.parametrize('name', PYTHON_PACKAGES)
@pytest.mark.parametrize('kind', ['run', 'test'])
def test_every_import_is_declared(name, kind):
    """(b) An import of the package or its launch files needs a <depend>/<exec_depend>; an import of its
    tests needs any dependency (<test_depend> included); a library without rosdep key is listed pip-only."""
    keys = declared_keys(name)['run' if kind == 'run' else 'all']
    pip_only = {normalized(n) for n in pip_only_names(name)}
    missing = []
    for path, dotted, optional in required_imports(name, kind):
        if optional:
            continue
        for what, need in needs_of(dotted, path, name, kind):
            if (what == 'key' and need not in keys) or (what == 'pip' and normalized(need) not in pip_only):
                missing.append(f'{path.relative_to(SRC)}: import {dotted} needs '
                               + (f'<{"exec" if kind == "run" else "test"}_depend>{need}' if what == 'key'
                                  else f'{need} in the pip-only comment'))
    assert not missing, f'{name}/package.xml misses:\n' + '\n'.join(sorted(set(missing)))


@pytest.mark.parametrize('name', WORKSPACE)
def test_pip_only_list_is_needed_keyless_and_pinned(name):
    """A pip-only name is imported by the package, really has no rosdep key and is pinned in requirements."""
    listed = pip_only_names(name)
    pinned = pinned_requirements()
    imported = {normalized(need) for kind in ('run', 'test') if name in PYTHON_PACKAGES
                for path, dotted, _ in required_imports(name, kind)
                for what, need in needs_of(dotted, path, name, kind) if what == 'pip'}
    for distribution in listed:
        n = normalized(distribution)
        assert n in imported, f'{name}: pip-only {distribution} is not imported by the package'
        candidates = {n, f'{n}-pip', f'python3-{n}', f'python3-{n}-pip'}
        assert not candidates & ROSDEP_KEYS, f'{name}: {distribution} has rosdep key {candidates & ROSDEP_KEYS}'
        assert n in pinned, f'{name}: pip-only {distribution} is not pinned in requirements/python.txt'
        assert n not in declared_keys(name)['all'], f'{name}: {distribution} both pip-only and a key'


def test_agent_declares_no_training_only_library():
    """(c) A UAV installs uav_ipp_agent alone: it declares (and hard-imports) none of the training stack."""
    training_keys = {MODULE_KEYS[m] for m in TRAINING_ONLY_MODULES if m in MODULE_KEYS}
    training_pip = {normalized(PIP_ONLY[m]) for m in TRAINING_ONLY_MODULES if m in PIP_ONLY}
    declared = declared_keys('uav_ipp_agent')['all']
    assert not declared & training_keys, f'uav_ipp_agent declares {sorted(declared & training_keys)}'
    listed = {normalized(n) for n in pip_only_names('uav_ipp_agent')}
    assert not listed & training_pip, f'uav_ipp_agent lists pip-only {sorted(listed & training_pip)}'
    for path, dotted, optional in required_imports('uav_ipp_agent', 'run'):
        if any(dotted == m or dotted.startswith(m + '.') for m in TRAINING_ONLY_MODULES):
            assert optional, f'{path}: imports the training-only {dotted} (only inside try/except ImportError)'
