"""The shrink-budget layout: from SCP to a flat mesh whose every edge fits its actuator room."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fourdmesh.pattern import actuate
from fourdmesh.mesh import samples
from fourdmesh.flatten import layout
from fourdmesh.flatten.shrinkage import flatten_shrinkage
from fourdmesh.profile import load_profile
from fourdmesh.mesh.decimation import decimate

ALPHA = 0.78
W = 7.3


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def _cap(deg, edge_mm=32.0, n=24):
    mesh, _ = decimate(samples.spherical_cap(100.0, math.radians(deg), n=n), edge_length_mm=edge_mm)
    return mesh, flatten_shrinkage(mesh)


def _ratios(xy, flat, profile):
    """Required / available shrink from the positions alone (beam geometry measured anew)."""
    from dataclasses import replace

    laid = replace(flat, vertices=xy)
    _, room = actuate.beam_room(laid, W, profile)
    l0, l1 = laid.flat_length_mm, flat.target_length_mm
    return (l0 - l1) / ((1 - ALPHA) * room), l0 / l1


@pytest.fixture(scope="module")
def cap55(profile):
    mesh, flat = _cap(55)
    laid, stats = layout.budget_layout(flat, mesh.faces, ALPHA, W, profile)
    return mesh, flat, laid, stats


def test_a_cap_the_conformal_map_cannot_make_is_laid_out_feasible(cap55, profile):
    mesh, flat, laid, stats = cap55
    before, _ = _ratios(flat.vertices, flat, profile)
    after, stretch = _ratios(laid.vertices, flat, profile)
    assert (before > 1).sum() > 5  # SCP spends the budget on the rim: infeasible there
    assert (after <= 1 + 1e-9).all()
    assert stats.conformal_infeasible == (before > 1 + 1e-9).sum() and stats.infeasible == 0
    assert stats.worst_ratio == pytest.approx(after.max(), rel=1e-3)
    assert stats.conformal_worst_ratio == pytest.approx(before.max(), rel=1e-6)
    # Every edge extended, the relatively shortest exactly as long as on the surface.
    assert stretch.min() >= 1.0 and stretch.min() == pytest.approx(1.0, abs=1e-12)


def test_the_layout_keeps_triangles_unflipped_and_joint_angles_within_the_bound(cap55):
    mesh, flat, laid, stats = cap55
    F = mesh.faces
    xy = laid.vertices
    a, b, c = xy[F[:, 0]], xy[F[:, 1]], xy[F[:, 2]]
    signed = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    assert (signed > 0).all()
    surface = layout.corner_angles(mesh.vertices, F)
    scp_err = np.abs(layout.corner_angles(flat.vertices, F) - surface).max(axis=1)
    err = np.abs(layout.corner_angles(xy, F) - surface).max(axis=1)
    allowed = np.maximum(math.radians(layout.ANGLE_BOUND_DEG), scp_err)
    assert (err <= allowed + 1e-9).all()
    assert stats.max_angle_change_deg == pytest.approx(math.degrees(err.max()), abs=1e-6)


def test_no_layout_beats_the_rim_bound_of_a_cap(profile):
    # Radial chains cannot be shorter flat than on the sphere, so the rim needs a stretch of
    # at least phi / sin(phi); SCP needs about sec^2(phi / 2). The layout lands in between.
    phi = math.radians(60)
    mesh, flat = _cap(60, edge_mm=40.0)
    laid, stats = layout.budget_layout(flat, mesh.faces, ALPHA, W, profile)
    stretch = laid.flat_length_mm / flat.target_length_mm
    scp = flat.flat_length_mm / flat.target_length_mm
    assert 0.95 * phi / math.sin(phi) <= stretch.max() < scp.max()
    assert stats.worst_ratio < stats.conformal_worst_ratio


def test_a_developable_surface_is_left_as_the_conformal_map_made_it(profile):
    mesh, _ = decimate(samples.cylinder_patch(n=16), edge_length_mm=30.0)
    flat = flatten_shrinkage(mesh)
    laid, stats = layout.budget_layout(flat, mesh.faces, ALPHA, W, profile)
    np.testing.assert_allclose(laid.flat_length_mm, flat.target_length_mm, rtol=5e-3)  # facets: nearly developable
    assert stats.worst_ratio < 0.05


@pytest.mark.parametrize("seed", range(5))
def test_the_upper_length_has_exactly_the_target_ratio(seed):
    rng = np.random.default_rng(seed)
    l1 = rng.uniform(10, 80, 50)
    lost = rng.uniform(0, 8, 50)
    alpha = rng.uniform(0.6, 0.9)
    rho = rng.uniform(0.3, 1.0)
    u = layout.upper_length(l1, lost, alpha, rho)
    room = u - lost
    ok = u > l1 + 1e-9  # where even rho leaves some stretch
    np.testing.assert_allclose(layout.edge_ratio(u, l1, lost, alpha)[ok], rho, rtol=1e-9)
    np.testing.assert_allclose(layout.margin_mm(u, l1, lost, alpha)[ok], (1 - rho) * (1 - alpha) * room[ok],
                               rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_on_varied_surfaces_the_layout_never_does_worse_than_the_conformal_map(seed, profile):
    rng = np.random.default_rng(100 + seed)
    kind = seed % 3
    if kind == 0:
        surface = samples.saddle(size_mm=rng.uniform(90, 160), height_mm=rng.uniform(5, 25), n=14)
    elif kind == 1:
        surface = samples.dome(radius_mm=rng.uniform(60, 110), height_mm=rng.uniform(10, 35), n=14)
    else:
        surface = samples.lampshade(length_mm=rng.uniform(200, 300), width_mm=rng.uniform(100, 150),
                                    rise_mm=rng.uniform(20, 45), waves=int(rng.integers(3, 9)), n=14)
    jitter = rng.normal(scale=0.3, size=surface.vertices.shape)
    surface = type(surface)(surface.vertices + jitter, surface.faces, "jittered")
    mesh, _ = decimate(surface, edge_length_mm=float(rng.uniform(25, 40)))
    flat = flatten_shrinkage(mesh)
    alpha = float(rng.uniform(0.75, 0.85))
    laid, stats = layout.budget_layout(flat, mesh.faces, alpha, W, profile)
    xy, F = laid.vertices, mesh.faces
    a, b, c = xy[F[:, 0]], xy[F[:, 1]], xy[F[:, 2]]
    assert (((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])) > 0).all()
    stretch = laid.flat_length_mm / flat.target_length_mm
    assert stretch.min() >= 1.0 and stretch.min() == pytest.approx(1.0, abs=1e-12)
    surface_angles = layout.corner_angles(mesh.vertices, F)
    allowed = np.maximum(math.radians(layout.ANGLE_BOUND_DEG),
                         np.abs(layout.corner_angles(flat.vertices, F) - surface_angles).max(axis=1))
    assert (np.abs(layout.corner_angles(xy, F) - surface_angles).max(axis=1) <= allowed + 1e-9).all()
    assert stats.worst_ratio <= stats.conformal_worst_ratio * 1.02  # joints re-measured: within 2 %
