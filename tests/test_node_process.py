"""`node_process.run_node`, the process around every node, in a real process with a real rclpy node: a start-up
error is one line and its exit code; after Ctrl-C the node's interrupted() and finish() run to the end even when
more signals arrive meanwhile, and the process exits with interrupted()'s code."""
import signal
import subprocess
import sys
import textwrap
import time

import pytest

pytestmark = pytest.mark.ros

CHILD = textwrap.dedent('''
    import pathlib, sys, time
    from rclpy.node import Node
    from uav_ipp_agent.node_process import run_node, spin

    out, mode = pathlib.Path(sys.argv[1]), sys.argv[2]

    class Writer(Node):
        def __init__(self):
            super().__init__('node_process_probe')
            if mode == 'refuse':
                raise ValueError('the mission has no UAVs')
            (out / 'ready').write_text('yes')

    def interrupted(node):
        (out / 'record').write_text('started')
        time.sleep(1.5)                        # more signals arrive while the record is written
        (out / 'record').write_text('complete')
        return 3

    def finish(node):
        (out / 'finished').write_text(node.get_name())

    sys.exit(run_node('probe', sys.argv, Writer, spin, refusals={ValueError: (2, 'invalid mission: ')},
                      interrupted=interrupted, finish=finish))
''')


def wait_for(path, text=None, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and (text is None or path.read_text() == text):
            return
        time.sleep(0.05)
    raise AssertionError(f'{path} never appeared' + (f' with {text!r}' if text else ''))


def start(tmp_path, ros_env, mode):
    script = tmp_path / 'child.py'
    script.write_text(CHILD)
    return subprocess.Popen([sys.executable, str(script), str(tmp_path), mode], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_refusal_is_one_line_and_its_exit_code(tmp_path, ros_env):
    child = start(tmp_path, ros_env, 'refuse')
    out, err = child.communicate(timeout=60)
    assert child.returncode == 2, err
    assert err.strip().splitlines() == ['probe: invalid mission: the mission has no UAVs'], err
    assert not (tmp_path / 'finished').exists()   # there was no node to finish


def test_signals_during_the_interrupt_handler_do_not_cut_the_record_short(tmp_path, ros_env):
    child = start(tmp_path, ros_env, 'run')
    try:
        wait_for(tmp_path / 'ready')
        child.send_signal(signal.SIGINT)
        wait_for(tmp_path / 'record', 'started')
        child.send_signal(signal.SIGINT)
        child.send_signal(signal.SIGTERM)
        out, err = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 3, err
    assert (tmp_path / 'record').read_text() == 'complete'
    assert (tmp_path / 'finished').read_text() == 'node_process_probe'
    assert 'Traceback' not in err, err
