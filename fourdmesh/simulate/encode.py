"""What a pattern would form if its beams also encoded the target's curvature (a design study).

A shrinkage pattern encodes only its edge lengths -- the target's metric, which fixes the
Gaussian curvature but not the shape: the net's flex modes are then set by the bending and twist
of its flat-rest beams, which prefer the least-bent shape of that metric (a rounder dome, a saddle
turned to lie along its beams). The target's second fundamental form along each beam is its
*bend* (the turn of the surface normal in the beam's plane, what constraint layers give a bending
actuator) and its *twist* (the turn of the normal about the beam: geodesic torsion, zero along
principal directions). Giving the model's beams a share of each shows what the design would
gain by encoding them; nothing here changes a printed pattern.
"""

from __future__ import annotations

import numpy as np

from .fit import vertex_normals
from .model import PatternInput, RodModel


def target_bends_and_twists(pat: PatternInput) -> tuple[np.ndarray, np.ndarray]:
    """Per pattern edge, the target's bend (rad, + convex seen from the flat net's top) and twist
    (rad, the normal's turn about the chord from the first vertex to the second)."""
    v3, e = np.asarray(pat.vertices_3d, float), np.asarray(pat.edges, int)
    nrm = vertex_normals(pat.vertices, v3, e)
    chord = v3[e[:, 1]] - v3[e[:, 0]]
    chord /= np.maximum(np.linalg.norm(chord, axis=1), 1e-300)[:, None]
    bend = np.einsum("ij,ij->i", nrm[e[:, 1]] - nrm[e[:, 0]], chord)
    twist = np.einsum("ij,ij->i", np.cross(nrm[e[:, 0]], nrm[e[:, 1]]), chord)
    return bend, twist


def with_target_curvature(model: RodModel, pat: PatternInput, *, bend_share: float = 1.0,
                          twist_share: float = 0.0) -> RodModel:
    """``model`` with each beam's rest bend and twist set to those shares of the target's, spread
    along the beam by length (the beam's own rest bend, if any, is replaced)."""
    if pat.vertices_3d is None:
        raise ValueError("the pattern has no target (vertices_3d)")
    bend, twist = target_bends_and_twists(pat)
    has = model.edge >= 0
    beam_len = np.bincount(model.edge[has], weights=model.arc_mm[has], minlength=len(pat.edges))
    share = np.zeros(len(model.arc_mm))
    share[has] = model.arc_mm[has] / beam_len[model.edge[has]]
    edge = np.maximum(model.edge, 0)
    model.rest_bend_rad = np.where(has, bend_share * bend[edge] * share, 0.0)
    model.rest_twist_rad = np.where(has, twist_share * twist[edge] * share, 0.0)
    return model
