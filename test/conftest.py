"""Shared fixtures: where the real data lives and how to skip when it is absent."""

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'


def shared_data(sub: str) -> Path:
    """Return ``../shared/data/<sub>``, skipping the test with a clear message when absent."""
    path = SHARED_DATA / sub
    if not path.exists():
        pytest.skip(f'real data not found at {path} (../shared/data is not part of the project)')
    return path
