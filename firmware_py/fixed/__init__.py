"""Fixed-point twin of the controller step: integer words with stated Q formats, saturating
arithmetic, lookup tables; selected by ``[loop] arithmetic = "fixed"`` (docs/fixed-point.md)."""

from firmware_py.fixed.step import FixedController

__all__ = ["FixedController"]
