"""hilctl: a real-time hardware-in-the-loop controller for muscle-driven virtual hopping."""

from typing import Any

#: What ``hilctl.NAME`` gives for notebooks, imported when first asked for (pandas, numpy).
_NOTEBOOK_API = ("open_trial", "open_run")


def __getattr__(name: str) -> Any:
    """``__version__`` and the notebook API, looked up when first asked for: importlib.metadata
    takes longer to import than the whole of ``hilctl --help`` needs, the notebook API longer
    still."""
    if name in _NOTEBOOK_API:
        from hilctl import notebooks

        return getattr(notebooks, name)
    if name != "__version__":
        raise AttributeError(f"module 'hilctl' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("hilctl")
    except PackageNotFoundError:  # running from a source tree that was never installed
        value = "0.0.0+unknown"
    globals()["__version__"] = value
    return value
