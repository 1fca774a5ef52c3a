"""The simulated rig: plant, device nodes, fault injection, transports and ``hilctl rig-sim``."""
