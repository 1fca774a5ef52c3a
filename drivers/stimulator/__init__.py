"""The serial nerve stimulator: its binary protocol and its driver."""
