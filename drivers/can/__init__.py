"""CAN: the DBC, its compiled codecs, the bus budget, the fast SLCAN interface, the rig node."""
