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


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'invalid integer {text!r}') from None


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'invalid number {text!r}') from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f'must be a finite number, got {text!r}')
    return value


def _value_type(name: str, parse, accepts, requirement: str, doc: str):
    """An argparse type: ``parse(text)``, refused unless ``accepts(value)``, with 'must be <requirement>'."""
    def value_type(text: str):
        value = parse(text)
        if not accepts(value):
            raise argparse.ArgumentTypeError(f'must be {requirement}, got {text!r}')
        return value
    value_type.__name__ = value_type.__qualname__ = name
    value_type.__doc__ = doc
    return value_type


positive_int = _value_type('positive_int', _int, lambda v: v >= 1, 'a positive integer (>= 1)', 'An integer >= 1.')
nonnegative_int = _value_type('nonnegative_int', _int, lambda v: v >= 0, 'an integer >= 0', 'An integer >= 0.')
ros_domain_id = _value_type('ros_domain_id', _int, lambda v: 0 <= v <= 232, 'a ROS domain id in 0 .. 232',
                            'A ROS_DOMAIN_ID: 0 .. 232, the highest whose DDS ports fit in 16 bits.')
positive_float = _value_type('positive_float', _finite, lambda v: v > 0, 'a number > 0',
                             'A finite number > 0 (a period, a timeout, a rate).')
nonnegative_float = _value_type('nonnegative_float', _finite, lambda v: v >= 0, 'a number >= 0',
                                'A finite number >= 0 (a delay or a duration where 0 means none).')
fraction = _value_type('fraction', _finite, lambda v: 0 <= v <= 1, 'in [0, 1]',
                       'A number in [0, 1] (a probability, a share).')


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
