"""The HIL: BLDC drive, Wolfrom gearbox, link and human contact, as a process on a CAN bus."""
