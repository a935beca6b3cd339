"""Calibration (docs/design.md §2): the model and its fits. PURE: no I/O, no state."""
