"""Documented material defaults, used until the user calibrates their own printer.

They are read off the 4DMesh paper (``seed`` paper, Figures 5 and 13) for PolyMax PLA on a
Stacker S4 with a 0.8 mm nozzle. The paper warns that the curves differ from machine to
machine: every report says when these defaults, not a calibration, were used.
"""

from __future__ import annotations

import math

# Shrinkage ratio alpha = final / initial length of an actuator block, versus the
# actuator's layer thickness (mm). Thinner layers lock in more flow-induced residual
# stress and shrink more; the paper's best is 78 % (Discussion, "Maximum curvature").
DEFAULT_SHRINKAGE_RATIO: dict[float, float] = {
    0.10: 0.78,
    0.15: 0.81,
    0.20: 0.85,
    0.25: 0.89,
    0.30: 0.92,
}

# Bending performance theta (radians of bend per mm of bi-component length) versus the
# number of actuator layers under (or over) the constraint layers, for a 4 mm beam of
# 0.2 mm layers. The top value matches the paper's largest principal curvature, 0.022/mm.
DEFAULT_BENDING_RAD_PER_MM: dict[int, float] = {
    2: math.radians(0.20),
    4: math.radians(0.45),
    6: math.radians(0.75),
    8: math.radians(1.00),
    10: 0.022,
}
DEFAULT_BENDING_LAYER_HEIGHT_MM = 0.2

# Beam cross-section of the paper's examples (Beam design parameters).
BEAM_WIDTH_MM = 7.3
BEAM_HEIGHT_MM = 4.0

# The largest principal curvature the bending method achieves (paper: 0.022/mm).
MAX_BENDING_CURVATURE_PER_MM = 0.022
