"""Helpers of the tests that start node processes: stop one the way a user does (test helper, not a process)."""
import signal
import subprocess


def stop(process: subprocess.Popen, sig=signal.SIGINT, timeout: float = 20.0) -> int:
    """Send ``sig`` (Ctrl-C by default) if it still runs and return its exit status; one that is not gone within
    ``timeout`` s is killed and the test fails with TimeoutExpired (a node must end on a signal by itself)."""
    if process.poll() is None:
        process.send_signal(sig)
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        raise
