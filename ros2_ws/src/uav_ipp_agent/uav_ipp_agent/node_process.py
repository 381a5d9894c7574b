"""The process around a node, one function for every executable of the project: init rclpy, build the node,
run it, and end the same way whatever ends it.

- a start-up error the node names (`refusals`: exception type -> (exit code, what to print before it)) is one
  line on stderr and that exit code, never a traceback;
- Ctrl-C, SIGTERM (rclpy turns it into an ExternalShutdownException) or an external shutdown calls
  `interrupted(node)`, where a node keeps what it collected, and returns its code (default 0);
- then, with further SIGINT/SIGTERM ignored so that a second signal cannot cut a record or a bag short,
  `finish(node)` runs, the node is destroyed and rclpy shut down (the handlers are restored afterwards).
"""
from __future__ import annotations

import signal
import sys
import time
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def run_node(prog: str, argv: list[str], make_node: Callable[[], Node], run: Callable[[Node], int | None], *,
             refusals: dict[type, tuple[int, str]] | None = None,
             interrupted: Callable[[Node], int | None] | None = None,
             finish: Callable[[Node], None] | None = None) -> int:
    """Run one node in this process; returns the process's exit code (see the module doc)."""
    refusals = refusals or {}
    handlers = {}
    rclpy.init(args=argv)
    node = None
    try:
        node = make_node()
        return run(node) or 0
    except tuple(refusals) as error:
        code, prefix = next(value for kind, value in refusals.items() if isinstance(error, kind))
        print(f'{prog}: {prefix}{error}', file=sys.stderr)
        return code
    except (KeyboardInterrupt, ExternalShutdownException):
        handlers = _ignore_signals()
        return (interrupted(node) if interrupted is not None and node is not None else 0) or 0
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
