"""What artifacts and run records say about where they were computed: the CPU and the code's git revision."""
import importlib.util
import shutil
import subprocess
from pathlib import Path

from uav_ipp_agent import provenance


def test_cpu_description_names_the_model_and_vector_extensions():
    description = provenance.cpu_description()
    assert description and description == provenance.cpu_description()
    flags = open('/proc/cpuinfo').read()
    if ' avx2' in flags:
        assert 'avx2' in description.split()


def test_source_revision_is_the_checkout_commit_and_none_outside_one(tmp_path):
    here = Path(provenance.__file__).resolve().parent
    head = subprocess.run(['git', '-C', str(here), 'rev-parse', 'HEAD'], capture_output=True, text=True)
    assert head.returncode == 0, 'the tests run from a git checkout'
    revision = provenance.source_revision()
    assert revision['commit'] == head.stdout.strip() and len(revision['commit']) == 40
    assert isinstance(revision['dirty'], bool)
    # the same module loaded from a folder outside any checkout names no revision
    copy = tmp_path / 'provenance_copy.py'
    shutil.copy(provenance.__file__, copy)
    spec = importlib.util.spec_from_file_location('provenance_copy', copy)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.source_revision() is None
