"""The experiment grid on a real Ray: a tiny grid (one scenario, one encoder, two seeds) run as Ray tasks gives
the same runs and the same evaluation table as the serial path, a re-run reuses the finished cells, and the local
Ray that `--ray auto` starts listens on loopback only."""
import csv
import json
import os
from pathlib import Path

import pytest

from uav_ipp_train.learning import experiments_cli as experiments
from uav_ipp_train.learning.training import without_timings

_LOOPBACK = {'0100007F',                                        # 127.0.0.1 in /proc/net/tcp
             '00000000000000000000000001000000',                # ::1 in /proc/net/tcp6
             '0000000000000000FFFF00000100007F'}                # ::ffff:127.0.0.1


def _descendants(pid: int) -> set[int]:
    parents = {}
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            fields = stat.read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def _listening_addresses(pids: set[int]) -> set[str]:
    """The local addresses (hex, as /proc/net shows them) of the TCP sockets these processes listen on."""
    inodes = set()
    for pid in pids:
        try:
            links = [os.readlink(fd) for fd in Path(f'/proc/{pid}/fd').iterdir()]
        except OSError:
            continue
        inodes |= {link[8:-1] for link in links if link.startswith('socket:[')}
    addresses = set()
    for table in ('/proc/net/tcp', '/proc/net/tcp6'):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == '0A' and fields[9] in inodes:   # 0A = LISTEN
                addresses.add(fields[1].split(':')[0])
    return addresses


@pytest.mark.slow
def test_ray_and_serial_grids_give_the_same_table_and_reuse_finished_cells(tmp_path):
    ray = pytest.importorskip('ray')
    common = ['--preset', 'smoke', '--cycles', '1', '--scenarios', 'strip', '--encoders', 'none', '--seeds', '0', '1',
              '--threads', '1', '--smooth', '1', '--eval-missions', '2', '--no-progress']
    try:
        assert experiments.main(common + ['--out', str(tmp_path / 'serial')]) == 0
        assert experiments.main(common + ['--out', str(tmp_path / 'ray'), '--ray', 'auto']) == 0
        assert ray.is_initialized()
        listening = _listening_addresses(_descendants(os.getpid()) | {os.getpid()})   # driver, GCS, raylet, workers
        assert listening and listening <= _LOOPBACK, listening
        runs = tmp_path / 'ray' / 'runs'
        stamps = {p: p.stat().st_mtime_ns for p in runs.glob('*/checkpoint.pt')}
        assert len(stamps) == 2
        assert experiments.main(common + ['--out', str(tmp_path / 'ray'), '--ray', 'auto', '--no-evaluation']) == 0
        assert {p: p.stat().st_mtime_ns for p in runs.glob('*/checkpoint.pt')} == stamps   # reused, not retrained
    finally:
        ray.shutdown()
    serial, distributed = (json.loads((tmp_path / name / 'evaluation.json').read_text()) for name in ('serial', 'ray'))
    assert serial['rows'] == distributed['rows'] and serial['paired'] == distributed['paired']
    assert {r['policy'] for r in serial['paired']} == {'coma-none-s0', 'coma-none-s1'}
    learned = without_timings(serial['across_seeds'])
    assert learned == without_timings(distributed['across_seeds'])
    assert [(r['scenario'], r['encoder'], r['seeds']) for r in learned] == [('strip', 'none', [0, 1])]
    assert '## Across seeds' in (tmp_path / 'ray' / 'experiments.md').read_text()
    for seed in (0, 1):   # every learning figure of every cycle equal; only the wall times may differ
        histories = []
        for name in ('serial', 'ray'):
            with open(tmp_path / name / 'runs' / f'strip_none_s{seed}' / 'history.csv', newline='') as f:
                histories.append(without_timings(csv.DictReader(f)))
        assert histories[0] == histories[1] and len(histories[0]) == 1
