"""Hardware layer: the serial wire protocol, the port reader, recording,
live tracking and the microcontroller emulator (FORMAT section 2)."""
