"""The geometry of the suite's marker objects: the cross-ratio bar, the 3-marker wand, the L-frame.

These are properties of physical objects, shared by the simulator (which
renders them), the calibration (which fits them) and the evaluation (which
measures them); they live here so that no production code takes them from
the simulator.
"""

from __future__ import annotations

__all__ = ["BAR_LABELS", "BAR_OFFSETS_M", "L_FRAME_BASE_M", "L_FRAME_M", "MARKER_DIAMETER_M",
           "THREE_WAND_LABELS", "THREE_WAND_OFFSETS_M"]

BAR_OFFSETS_M = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
"""Marker centres along the study's 1 m bar, metres: four equally spaced (cross-ratio 4/3)."""

BAR_LABELS = ("bar0", "bar1", "bar2", "bar3")
"""Names of the bar's markers, in the order of :data:`BAR_OFFSETS_M`."""

THREE_WAND_OFFSETS_M = (0.0, 0.15, 0.5)
"""Marker centres along the 3-marker calibration wand, metres (unequal: its ends are told apart)."""

THREE_WAND_LABELS = ("wand0", "wand1", "wand2")
"""Names of the 3-marker wand's markers, in the order of :data:`THREE_WAND_OFFSETS_M`."""

L_FRAME_M = ((0.0, 0.0), (0.2, 0.0), (0.5, 0.0), (0.0, 0.3))
"""Marker centres of the L-frame in its plane, metres: origin, two along +x, one along +y."""

L_FRAME_BASE_M = 0.005
"""Height of the L-frame's marker bases above the floor, metres (centres: this plus a radius)."""

MARKER_DIAMETER_M = 0.025
"""Diameter of the studio's markers by default, metres."""
