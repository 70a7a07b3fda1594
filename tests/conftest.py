"""Shared test fixtures: where the real captures live, and clean-up of threads."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data, or skip: the captures are read in place, never copied."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real captures not available: {SHARED_DATA} is absent")
    return SHARED_DATA


# Fixtures that start real ptys or loopback servers: a test using one is an integration
# test (make test runs it, make check does not).
REAL_IO_FIXTURES = frozenset({"receiver", "clients", "pty_rig"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the tests that use real ptys or sockets as ``integration``."""
    for item in items:
        if REAL_IO_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.integration)
