"""Protocol runs on a rig, offline or through the registry, and the calibrations they make."""
