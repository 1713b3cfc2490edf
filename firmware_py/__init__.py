"""The jointsense controller firmware: a pure, fixed-point-friendly 1 kHz step."""
