"""hilctl: a real-time hardware-in-the-loop controller for muscle-driven virtual hopping."""


def __getattr__(name: str) -> str:
    """``__version__``, looked up when first asked for: importlib.metadata takes longer to
    import than the whole of ``hilctl --help`` needs."""
    if name != "__version__":
        raise AttributeError(f"module 'hilctl' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("hilctl")
    except PackageNotFoundError:  # running from a source tree that was never installed
        value = "0.0.0+unknown"
    globals()["__version__"] = value
    return value
