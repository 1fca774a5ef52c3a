"""Trials without a rig: the model run offline, the compiled batch engine, sweeps."""
