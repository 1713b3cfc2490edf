"""Host side of the jointsense drive bus: DBC codec, bus set-up, drive client, control loop."""
