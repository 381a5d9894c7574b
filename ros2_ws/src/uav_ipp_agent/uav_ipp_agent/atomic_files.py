"""Atomic file writes, free of torch and ROS: a crash leaves the old file or the new one, never a part.

The one atomic-write helper of the project: encoder / policy artifacts, datasets, checkpoints, figures,
reports, benchmark results, and the agent and sim nodes' mission records.

Pairs (a policy and its encoder, the live trainer's policy and critic): a *record* file names a *companion*
file by its SHA-256, and both may be replaced by one save. Two renames cannot be one atomic step, so the
companion's new bytes first wait under a name of their own (`companion_pending`: the companion's name plus the
digest), the record is then replaced atomically (the commit), and only then is the pending file renamed onto
the companion (`finish_companion`). A reader that finds the companion not matching the record's digest takes
the pending file and completes the rename (`resolve_companion`). So a crash at any point leaves the old pair
(before the commit) or the new one (after it), each loadable; a leftover pending file of a save that never
committed is ignored (a hidden ``.<name>.<digest>.pending`` file, safe to delete; not removed automatically,
since it may be another save's in progress).
"""

from __future__ import annotations

import contextlib
import hashlib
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
    _fsync_dir(path.parent)


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 hex digest of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            digest.update(block)
    return digest.hexdigest()


def companion_pending(path: str | os.PathLike, sha256: str) -> Path:
    """Where a companion file's new content with digest `sha256` waits for its record's commit (module doc)."""
    path = Path(path)
    return path.with_name(f'.{path.name}.{sha256[:16]}.pending')


def stage_companion(path: str | os.PathLike, data: bytes) -> tuple[str, Path | None]:
    """Step 1 of replacing a pair: ``(sha256 of data, pending file)``; the pending file holds `data`, or is
    None when `path` already holds exactly these bytes (nothing to replace). Writes atomically, never `path`."""
    path = Path(path)
    sha256 = hashlib.sha256(data).hexdigest()
    if path.is_file() and file_sha256(path) == sha256:
        return sha256, None
    pending = companion_pending(path, sha256)
    with atomic_write(pending) as f:
        f.write(data)
    return sha256, pending


def finish_companion(path: str | os.PathLike, sha256: str, pending: Path | None) -> None:
    """Step 3, after the record naming `sha256` was committed: the pending file becomes `path`."""
    path = Path(path)
    if pending is not None:
        try:
            os.replace(pending, path)
        except FileNotFoundError:   # a reader completed it first (resolve_companion)
            if not (path.is_file() and file_sha256(path) == sha256):
                raise
        _fsync_dir(path.parent)


def resolve_companion(path: str | os.PathLike, sha256: str) -> Path | None:
    """The file holding the companion with digest `sha256`: `path` when it does, else the pending file of an
    interrupted save (renamed onto `path` when the folder is writable: the save's last step), else None."""
    path = Path(path)
    if path.is_file() and file_sha256(path) == sha256:
        return path
    pending = companion_pending(path, sha256)
    if not (pending.is_file() and file_sha256(pending) == sha256):
        return None
    try:
        os.replace(pending, path)
    except OSError:                 # read-only folder, or another reader was first
        if path.is_file() and file_sha256(path) == sha256:
            return path
        return pending if pending.is_file() else None
    _fsync_dir(path.parent)
    return path


def _fsync_dir(folder: Path) -> None:
    """Persist a rename in `folder` (the directory entry); not supported on every platform."""
    with contextlib.suppress(OSError):
        dir_fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
