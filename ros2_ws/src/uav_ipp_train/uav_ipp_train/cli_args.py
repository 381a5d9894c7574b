"""Argparse value types and checks shared by every uav_ipp_train command line (learning, adr, data, bringup).

A bad value is refused at parse time, with argparse's usage line, ``PROG: error: argument --X: ...`` and exit
status 2, before a node starts, a bag is read or any slow work - never a traceback later, a silent fallback to
a default, nor a NaN that a node refuses after the graph has started::

    parser.add_argument('--epochs', type=positive_int)
    parser.add_argument('--latency', type=nonnegative_float)
    parser.add_argument('--exclude', type=regex)
    problem = output_folder_problem(args.output)   # None, or why the folder cannot be written
"""
from __future__ import annotations

import argparse
import math
import os
import re
import tempfile
from pathlib import Path


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be a positive integer (>= 1), got {text!r}')
    return value


def nonnegative_int(text: str) -> int:
    """An integer >= 0."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f'must be an integer >= 0, got {text!r}')
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'invalid integer {text!r}') from None


def ros_domain_id(text: str) -> int:
    """A ROS_DOMAIN_ID: an integer in 0 .. 232 (the highest whose DDS ports fit in 16 bits)."""
    value = _int(text)
    if not 0 <= value <= 232:
        raise argparse.ArgumentTypeError(f'must be a ROS domain id in 0 .. 232, got {text!r}')
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (a period, a timeout, a rate)."""
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f'must be a number > 0, got {text!r}')
    return value


def nonnegative_float(text: str) -> float:
    """A finite number >= 0 (a delay or a duration where 0 means none)."""
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f'must be a number >= 0, got {text!r}')
    return value


def fraction(text: str) -> float:
    """A number in [0, 1] (a probability, a share)."""
    value = _finite(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f'must be in [0, 1], got {text!r}')
    return value


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'invalid number {text!r}') from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f'must be a finite number, got {text!r}')
    return value


def compile_regex(text: str, what: str = 'regex') -> re.Pattern:
    """``re.compile(text)``; a ValueError naming ``what`` and the pattern when it is not a regex."""
    try:
        return re.compile(text)
    except re.error as error:
        raise ValueError(f'{what} {text!r} is not a regular expression: {error}') from None


def regex(text: str) -> str:
    """Argparse type: a valid regular expression, kept as its text ('' allowed: none)."""
    try:
        compile_regex(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text


def output_folder_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be (created and) written as an output folder, or None. Creates nothing: it probes
    the folder, or its nearest existing ancestor, with an anonymous temporary file."""
    path = Path(path)
    existing = path
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        return f'cannot write to {path}: {existing} is not a folder'
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as error:
        return f'cannot write to {path}: {error.strerror or error}'
    return None
