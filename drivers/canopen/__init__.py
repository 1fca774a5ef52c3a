"""The CANopen rig: hilctl as the CANopen master of bought CiA 402 drives and CiA 401 I/O."""
