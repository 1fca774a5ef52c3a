import sys
from pathlib import Path

from hypothesis import settings

sys.path.insert(0, str(Path(__file__).parent))  # the oracle module tests/straightforward.py

# the same examples on every run: a property test fails on every machine or on none
settings.register_profile("deterministic", derandomize=True, deadline=None)
settings.load_profile("deterministic")
