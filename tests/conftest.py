"""Shared pytest setup.

- Every test under ``tests/integration`` is marked ``integration`` (real processes, real sockets):
  ``python -m pytest -m "not integration"`` runs the unit tests alone.
- ``--runslow`` enables tests marked ``slow`` (campaigns, long flights).
"""

from pathlib import Path

import pytest

INTEGRATION = Path(__file__).parent / "integration"


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if INTEGRATION in Path(item.fspath).parents:
            item.add_marker(pytest.mark.integration)
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
