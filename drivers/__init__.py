"""Device interfaces and their CAN and serial implementations; the rig emulator."""
