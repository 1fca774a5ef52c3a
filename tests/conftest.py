import signal
import sys
from pathlib import Path

import pytest
from hypothesis import settings

sys.path.insert(0, str(Path(__file__).parent))  # the oracle module tests/straightforward.py

# the same examples on every run: a property test fails on every machine or on none
settings.register_profile("deterministic", derandomize=True, deadline=None)
settings.load_profile("deterministic")


@pytest.fixture(autouse=True, scope="session")
def _sigint_as_from_a_terminal():
    """Several tests end a child with SIGINT (Ctrl-C, the service's stop). A shell starts its
    background jobs (``pytest &``) with SIGINT ignored, and an ignored signal stays ignored
    across exec, so those children would never see it. With a handler here instead, every
    child starts with SIGINT's default action, as from a terminal."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)
