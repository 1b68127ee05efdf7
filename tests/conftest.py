"""Shared test fixtures."""

import logging

import pytest


@pytest.fixture(autouse=True)
def _restore_logging():
    """The CLI sets up handlers on the ``fem_contact`` logger (console, run.log); put them
    back after each test so that one test's handlers do not write into the next."""
    logger = logging.getLogger("fem_contact")
    handlers, level = logger.handlers[:], logger.level
    yield
    logger.handlers[:] = handlers
    logger.setLevel(level)
