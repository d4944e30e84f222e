"""fourdmesh.fabrication.placement: the one home of orienting, extent, fit checks and translation."""

from __future__ import annotations

import numpy as np
import pytest
from test_toolpath import beam_blocks, make_pattern

from fourdmesh import design
from fourdmesh.fabrication import placement
from fourdmesh.errors import UserError
from fourdmesh.pattern.model import Toolpaths
from fourdmesh.profile import load_profile
from fourdmesh.fabrication.toolpath import plan_toolpaths


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def test_design_and_gcode_use_the_placement_functions():
    # One copy: the names design.py uses are placement's own objects.
    assert design.orient_for_bed is placement.orient_for_bed
    assert design.refuse_oversize is placement.refuse_oversize


@pytest.mark.parametrize("length_mm", [100.0, 300.0, 480.0, 495.0, 560.0])
def test_early_refusal_is_a_lower_bound_of_the_exact_check(profile, length_mm):
    """refuse_oversize (from the blocks) never refuses what check_fits (from the beads) accepts."""
    pat = make_pattern(beam_blocks(ends=(0.0, 20.0, length_mm - 20.0, length_mm)))
    local = plan_toolpaths(pat, profile)
    extent = placement.part_extent(local)
    try:
        placement.check_fits(extent, profile)
        exact_ok = True
    except UserError:
        exact_ok = False
    try:
        placement.refuse_oversize(pat, profile)
        early_ok = True
    except UserError as exc:
        early_ok = False
        assert "about" in str(exc) and "\n" not in str(exc)
    assert early_ok or not exact_ok
    px0, _, px1, _ = profile.printable_xy_mm
    assert exact_ok == (extent[2] - extent[0] <= px1 - px0 + 1e-9)


def test_translate_moves_every_point_and_keeps_sharing(profile):
    local = plan_toolpaths(make_pattern(beam_blocks()), profile)
    moved = placement.translate(local, (12.5, -3.25))
    a, b = placement.part_extent(local), placement.part_extent(moved)
    np.testing.assert_allclose(np.subtract(b, a), [12.5, -3.25, 12.5, -3.25, 0.0], atol=1e-12)
    ids = lambda tp: len({id(p) for l in tp.layers for p in l.paths})  # noqa: E731
    assert ids(moved) == ids(local)


def test_placed_part_is_centred_and_checked_on_bed(profile):
    placed = placement.place_on_bed(plan_toolpaths(make_pattern(beam_blocks()), profile), profile)
    x0, y0, x1, y1, _ = placement.part_extent(placed)
    v = profile.build_volume
    assert (x0 + x1) / 2 == pytest.approx(v.x_mm / 2) and (y0 + y1) / 2 == pytest.approx(v.y_mm / 2)
    placement.check_on_bed(placement.part_extent(placed), profile)
    off = placement.translate(placed, (v.x_mm, 0.0))
    with pytest.raises(UserError, match="not on the"):
        placement.check_on_bed(placement.part_extent(off), profile)
    assert placement.bed_extent(placed) == [float(x0), float(y0), float(x1), float(y1)]
    assert placement.bed_extent(Toolpaths([])) == [0.0, 0.0, 0.0, 0.0]
