"""Fixtures for every test folder (the package tests and tests/): crashes injected where files are written."""
import os

import pytest


@pytest.fixture
def crash_on_replace(monkeypatch):
    """``arm(n)`` makes the n-th ``os.replace`` from then on raise OSError('simulated crash'), as a process killed
    between two renames would leave its files; it returns the list of target names renamed to (the crashing one
    included). ``monkeypatch.undo()`` or the end of the test disarms it."""
    def arm(crash_at: int) -> list[str]:
        renames, real_replace = [], os.replace

        def crashing_replace(src, dst):
            renames.append(os.path.basename(dst))
            if len(renames) == crash_at:
                raise OSError('simulated crash')
            return real_replace(src, dst)

        monkeypatch.setattr(os, 'replace', crashing_replace)
        return renames
    return arm
