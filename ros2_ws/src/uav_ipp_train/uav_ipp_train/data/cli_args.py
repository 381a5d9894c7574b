"""Argument checks shared by the data CLIs (record, play, collector, analyze).

A bad value is refused at parse time (``PROG: error: ...``, exit status 2) before a node starts or a bag is
read, never a traceback later::

    parser.add_argument('--exclude', type=regex)
    problem = output_folder_problem(args.output)   # None, or why the folder cannot be written
"""
from __future__ import annotations

import argparse
import os
import re
import tempfile
from pathlib import Path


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
