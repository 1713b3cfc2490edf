"""Commissioning: calibrations run on the joint before use (detection floors)."""
