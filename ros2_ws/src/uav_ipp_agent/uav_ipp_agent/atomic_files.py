"""Atomic file writes, free of torch and ROS: a crash leaves the old file or the new one, never a part.

The one atomic-write helper of the project: encoder / policy artifacts, datasets, checkpoints, figures,
reports, benchmark results, and the agent and sim nodes' mission records.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = 'wb', **open_kwargs) -> Iterator[Any]:
    """Open a temp file next to ``path``; on clean exit fsync it and ``os.replace`` it onto ``path``.

    A crash at any point leaves either the old file or the new one, never a partial file. `open_kwargs`
    go to `open` (e.g. ``newline=''`` for csv).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp creates 0600; artifacts and datasets are shared read-only files
        with os.fdopen(fd, mode, **open_kwargs) as tmp_file:
            yield tmp_file
            tmp_file.flush()
            os.fsync(tmp_file.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise
    # Persist the rename itself (the directory entry); not supported on every platform.
    with contextlib.suppress(OSError):
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
