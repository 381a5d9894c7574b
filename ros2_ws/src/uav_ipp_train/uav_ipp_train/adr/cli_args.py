"""Argparse value types shared by the training-side CLIs (adr's and learning's; learning may import adr).

A bad value is refused at parse time, with argparse's usage line, ``PROG: error: argument --X: ...`` and exit
status 2, before any slow work - never a traceback later, nor a silent fallback to a default::

    parser.add_argument('--epochs', type=positive_int)
"""
from __future__ import annotations

import argparse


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
