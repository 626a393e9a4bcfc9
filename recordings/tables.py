"""The row layouts of the table payloads (SPEC section 4): ``loc`` and ``truth`` frames
carry float32 [N, columns] in these orders. Every reader and writer of them indexes by
these names, so a layout change is one line here (and the SPEC).
"""

from __future__ import annotations

# loc: a localized bubble, in the volume's probe frame and mapped to the reference frame
LOC_COLUMNS = ("x_probe", "y_probe", "z_probe", "x_ref", "y_ref", "z_ref", "amplitude")
LOC_UNITS = ("m", "m", "m", "m", "m", "m", "1")
LOC_PROBE = slice(0, 3)  # x, y, z in the volume's probe frame
LOC_REF = slice(3, 6)  # x, y, z in the reference frame
LOC_AMPLITUDE = 6

# truth: a simulated bubble in the reference frame (what drivers/sim renders)
TRUTH_COLUMNS = ("x_ref", "y_ref", "z_ref", "bubble_id", "vessel_id")
TRUTH_UNITS = ("m", "m", "m", "1", "1")
TRUTH_REF = slice(0, 3)
TRUTH_BUBBLE = 3
TRUTH_VESSEL = 4
