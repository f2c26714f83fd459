"""Fixtures shared by the test modules."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from control_helpers import FakeHand


@pytest.fixture
def sock_dir() -> Iterator[Path]:
    # Unix socket paths are limited to 108 bytes: pytest's tmp_path can be longer than that. Mode 0755 lets
    # a non-root handctl reach the socket inside.
    path = Path(tempfile.mkdtemp(prefix="hc", dir="/tmp"))
    path.chmod(0o755)
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def hand() -> FakeHand:
    return FakeHand()
