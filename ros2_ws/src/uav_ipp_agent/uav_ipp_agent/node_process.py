"""The process around a node, one function for every executable of the project: init rclpy, build the node,
run it, and end the same way whatever ends it.

- a start-up error the node names (`refusals`: exception type -> (exit code, what to print before it)) is one
  line on stderr and that exit code, never a traceback; so is, with exit code 2, a parameter of the wrong type
  (rclpy's ParameterException), one the node refuses (`ParameterRefused`, see `require_positive`) and an
  argument rcl rejects while the node starts (RCLError; `parse_node_args` does the same for a malformed
  --ros-args);
- Ctrl-C, SIGTERM (rclpy turns it into an ExternalShutdownException) or an external shutdown calls
  `interrupted(node)`, where a node keeps what it collected, and returns its code (default 0);
- an unexpected error (a bug) calls `interrupted(node)` too, so that nothing collected is lost, and then
  propagates with its traceback (exit code 1);
- then, with further SIGINT/SIGTERM ignored so that a second signal cannot cut a record or a bag short,
  `finish(node)` runs, the node is destroyed and rclpy shut down (the handlers are restored afterwards).
"""
from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from typing import Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node


class ParameterRefused(Exception):
    """A node parameter whose value the node cannot run with; the message names it."""


def require_positive(values: dict, *names: str, zero: bool = False) -> None:
    """Refuse (ParameterRefused) any of `names` whose value is not a finite number > 0 (>= 0 with zero=True)."""
    for name in names:
        value = float(values[name])
        if not (math.isfinite(value) and (value > 0 or zero and value == 0)):
            raise ParameterRefused(f'{name} is {value:g}, it must be a finite number {">=" if zero else ">"} 0')


def parse_node_args(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """Parse the arguments of `argv` that are not ROS arguments; malformed --ros-args are one line, exit code 2."""
    try:
        others = rclpy.utilities.remove_ros_args(argv)
    except _rclpy.RCLError as error:
        print(f'{parser.prog}: cannot start: {error}', file=sys.stderr)
        sys.exit(2)
    return parser.parse_args(others[1:])


def run_node(prog: str, argv: list[str], make_node: Callable[[], Node], run: Callable[[Node], int | None], *,
             refusals: dict[type, tuple[int, str]] | None = None,
             interrupted: Callable[[Node], int | None] | None = None,
             finish: Callable[[Node], None] | None = None) -> int:
    """Run one node in this process; returns the process's exit code (see the module doc)."""
    refusals = {ParameterException: (2, 'invalid parameter: '), ParameterRefused: (2, 'invalid parameter: '),
                **(refusals or {})}
    handlers = {}
    node = None
    try:
        try:
            rclpy.init(args=argv)
            node = make_node()
        except _rclpy.RCLError as error:  # later, an rcl error is no start-up refusal: it propagates
            print(f'{prog}: cannot start: {error}', file=sys.stderr)
            return 2
        return run(node) or 0
    except tuple(refusals) as error:
        code, prefix = next(value for kind, value in refusals.items() if isinstance(error, kind))
        print(f'{prog}: {prefix}{error}', file=sys.stderr)
        return code
    except (KeyboardInterrupt, ExternalShutdownException):
        handlers = _ignore_signals()
        return (interrupted(node) if interrupted is not None and node is not None else 0) or 0
    except Exception:
        handlers = _ignore_signals()
        if interrupted is not None and node is not None:
            interrupted(node)
        raise
    finally:
        handlers = handlers or _ignore_signals()
        try:
            if node is not None:
                if finish is not None:
                    finish(node)
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            for sig, handler in handlers.items():
                if handler is not None:  # None: set outside Python (rclpy's own), which rclpy restores itself
                    signal.signal(sig, handler)


def _ignore_signals() -> dict:
    """Ignore SIGINT and SIGTERM; returns the handlers they had."""
    return {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}


def spin_until(node: Node, done: Callable[[], bool], period: float = 0.1) -> None:
    """Spin `node` until done() or rclpy shuts down."""
    while rclpy.ok() and not done():
        rclpy.spin_once(node, timeout_sec=period)


def spin_for(node: Node, seconds: float, period: float = 0.05) -> None:
    """Spin `node` for `seconds` (or until rclpy shuts down)."""
    deadline = time.monotonic() + seconds
    spin_until(node, lambda: time.monotonic() >= deadline, period)


def spin(node: Node) -> None:
    """Spin `node` until rclpy shuts down (the nodes that run until stopped)."""
    rclpy.spin(node)
