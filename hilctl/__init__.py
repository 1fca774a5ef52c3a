"""hilctl: a real-time hardware-in-the-loop controller for muscle-driven virtual hopping."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hilctl")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
