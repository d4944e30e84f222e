"""Decimation's outline fit: after the final collapse from an intermediate mesh, outline vertices
slide along the input's own outline where that brings the chords closer to it."""

from __future__ import annotations

import numpy as np
import pytest

from fourdmesh.mesh import outline, samples
from fourdmesh.mesh.decimation import _boundary_polyline, _points_to_segments, decimate, outline_deviation_mm
from fourdmesh.mesh.topology import Topology, check_open_disk


def _normals(s):
    v, f = s.vertices, s.faces
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


@pytest.mark.parametrize("waves,fraction", [(7, 0.04), (5, 0.06), (11, 0.03)])
def test_the_outline_fit_follows_a_wavy_outline_better_and_costs_no_angle(waves, fraction, monkeypatch):
    s = samples.lampshade(waves=waves, wave_fraction=fraction, n=60)  # ~21k faces: an intermediate first
    fitted, info = decimate(s)
    assert info.intermediate_faces is not None and info.outline_fitted is not None
    monkeypatch.setattr(outline, "_FIT_SWEEPS", 0)  # the same decimation, outline left as collapsed
    plain, info0 = decimate(s)
    assert info0.outline_fitted == 0
    check_open_disk(fitted)
    # Only outline vertices move, and only onto the input's outline; the triangles stay the same.
    assert np.array_equal(fitted.faces, plain.faces)
    moved = np.flatnonzero(np.abs(fitted.vertices - plain.vertices).max(axis=1) > 0)
    assert len(moved) == info.outline_fitted
    loop = set(Topology(plain.faces, len(plain.vertices)).boundary_loops()[0].tolist())
    assert set(moved.tolist()) <= loop
    on_outline = _points_to_segments(fitted.vertices[moved], _boundary_polyline(s))
    assert on_outline.max(initial=0.0) < 1e-9
    # Never worse: the outline deviation, the smallest angle, no triangle turned over.
    assert info.outline_deviation_mm <= info0.outline_deviation_mm + 1e-9
    assert info.quality.min_angle_deg >= info0.quality.min_angle_deg - 1e-9
    assert ((_normals(fitted) * _normals(plain)).sum(axis=1) > 0).all()
    assert info.outline_deviation_mm == pytest.approx(outline_deviation_mm(s, fitted))
    assert info.outline_deviation_mm < 0.1 * info.edge_length_target_mm


def test_a_coarse_input_is_decimated_as_before_without_the_fit():
    s = samples.lampshade(n=30)  # no intermediate: the final collapse starts from the input
    out, info = decimate(s)
    assert info.collapsed and info.intermediate_faces is None and info.outline_fitted is None


@pytest.mark.parametrize("make", [lambda: samples.lampshade(n=60), lambda: samples.saddle(150.0, 30.0, 90),
                                  lambda: samples.spherical_cap(150.0, 0.5, 70)])
def test_below_a_good_angle_the_collapse_goes_on_an_edge_a_try_and_the_best_is_kept(make, monkeypatch):
    from fourdmesh.mesh import decimation

    s = make()
    monkeypatch.setattr(decimation, "_GOOD_ANGLE", 0.0)  # every first try is good enough
    one, info1 = decimate(s)
    assert info1.final_tries == 1
    seen = []  # (faces QECD stopped at, smallest angle of the tidied copy)
    tidied = decimation._tidied

    def spy(ms, length):
        faces = ms.current_mesh().face_number()
        v, f, kept = tidied(ms, length)
        assert ms.current_mesh().face_number() == faces  # the tidy pass worked on a copy
        seen.append(faces)
        return v, f, kept

    monkeypatch.setattr(decimation, "_tidied", spy)
    monkeypatch.setattr(decimation, "_GOOD_ANGLE", 90.0)  # never good enough: every try is made
    best, info3 = decimate(s)
    assert info3.final_tries == decimation._FINAL_TRIES == len(seen)
    # Each try is one collapse more than the last (one face on the outline, two inside).
    assert all(1 <= a - b <= 2 for a, b in zip(seen, seen[1:])), seen
    assert seen[0] <= info3.target_faces
    # The first try is the one-try run's, so the best of them is never worse than it.
    assert info3.quality.min_angle_deg >= info1.quality.min_angle_deg - 1e-9
    check_open_disk(best)
    assert info3.outline_deviation_mm < 0.1 * info3.edge_length_target_mm
