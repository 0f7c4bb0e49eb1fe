"""Shared fixtures. Test doubles live in tests/ only (see tests/fakes.py)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # tests import `tests.fakes` and run from the root
    sys.path.insert(0, str(ROOT))

# one thread per numba engine in tests: the machine has 2 cores shared by all
os.environ.setdefault("NUMBA_NUM_THREADS", "2")


@pytest.fixture
def seed() -> int:
    return 12345


@pytest.fixture
def analytic_backend():
    """The closed-form backend double registered for one test (tests/fakes.py), its call log cleared."""
    from tests import fakes

    undo = fakes.register_analytic()
    fakes.CALLS.clear()
    yield
    undo()
