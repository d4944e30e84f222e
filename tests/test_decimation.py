"""Decimation's outline fit: after the final collapse from an intermediate mesh, outline vertices
slide along the input's own outline where that brings the chords closer to it."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from fourdmesh.mesh import outline, samples
from fourdmesh.mesh.decimation import _boundary_polyline, _points_to_segments, decimate, outline_deviation_mm
from fourdmesh.mesh.surface import Surface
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


# In a fresh process, where Background forks (a test worker may have threads alive, and then the
# check rightly runs in turn): the open-disk check of a dense input beside its fast collapse.
_BESIDE = r"""
import pickle, sys
import numpy as np
from fourdmesh.errors import SurfaceError
from fourdmesh.mesh import samples
from fourdmesh.mesh.decimation import decimate
from fourdmesh.mesh.surface import Surface
from fourdmesh.overlap import Background

forks, init = [], Background.__init__

def counted(self, fn, *args):
    init(self, fn, *args)
    forks.append((fn.__name__, self.forked))

Background.__init__ = counted
out = {}
for name, s in pickle.loads(open(sys.argv[1], "rb").read()).items():
    try:
        mesh, info = decimate(s)
        out[name] = (mesh.vertices, mesh.faces)
    except SurfaceError as exc:
        out[name] = str(exc)
pickle.dump({"out": out, "forks": forks}, open(sys.argv[2], "wb"))
"""


def _dense_bad_surfaces():
    cap = samples.spherical_cap(100.0, 0.8, 60)  # 21,600 faces: dense enough for the fast collapse
    v, f = cap.vertices.copy(), cap.faces
    a, b, c = f[len(f) // 2]
    v[c] = 0.5 * (v[a] + v[b])  # one triangle of zero area
    tet_v = np.array([[500.0, 0, 0], [510, 0, 0], [500, 10, 0], [500, 0, 10]])
    tet_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]) + len(cap.vertices)
    return {
        "good": cap,
        "zero-area triangle": Surface(v, f, "flat.stl"),
        "a closed piece beside": Surface(np.vstack([cap.vertices, tet_v]), np.vstack([cap.faces, tet_f]), "two.stl"),
        "an unused vertex": Surface(np.vstack([cap.vertices, [[0.0, 0.0, 500.0]]]), cap.faces, "extra.stl"),
    }


@pytest.mark.skipif(not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2,
                    reason="a fresh process does not fork here")
def test_a_dense_input_is_checked_beside_its_fast_collapse_with_the_check_s_own_refusals(tmp_path):
    import pickle
    import subprocess

    from fourdmesh.errors import SurfaceError

    surfaces = _dense_bad_surfaces()
    (tmp_path / "in.pickle").write_bytes(pickle.dumps(surfaces))
    env = {k: v for k, v in os.environ.items() if k != "FOURDMESH_NO_FORK"}
    subprocess.run([sys.executable, "-c", _BESIDE, str(tmp_path / "in.pickle"), str(tmp_path / "out.pickle")],
                   env=env, check=True, timeout=240)
    got = pickle.loads((tmp_path / "out.pickle").read_bytes())
    assert got["forks"] == [("_checked", True)] * len(surfaces), got["forks"]  # each checked on the other core
    for name, s in surfaces.items():
        if name == "good":
            mesh, _ = decimate(s)  # the check in turn (FOURDMESH_NO_FORK in this process, or threads)
            assert np.array_equal(got["out"][name][0], mesh.vertices)
            assert np.array_equal(got["out"][name][1], mesh.faces)
            continue
        with pytest.raises(SurfaceError) as refusal:
            check_open_disk(s)
        assert got["out"][name] == str(refusal.value), name


def _collapse_one_at_a_time(v, f, min_len):
    """The short-edge pass as it was: every short edge tried again, shortest first, after every collapse."""
    from fourdmesh.mesh import decimation

    v, f, done = v.copy(), f.copy(), 0
    while True:
        topo = Topology(f, len(v))
        e = topo.edges
        lengths = np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1)
        on_boundary = np.zeros(len(v), dtype=bool)
        on_boundary[topo.boundary_edges.ravel()] = True
        step = None
        for k in np.argsort(lengths):
            if lengths[k] >= min_len:
                break
            step = decimation._try_collapse(v, f, int(e[k, 0]), int(e[k, 1]), on_boundary, topo.edge_face_count[k] == 1)
            if step is not None:
                break
        if step is None:
            return v, f, done
        v, f, _ = step
        done += 1


@pytest.mark.parametrize("seed", range(4))
def test_refused_short_edges_are_not_tried_again_and_the_collapses_are_the_same(seed, monkeypatch):
    from fourdmesh.mesh import decimation

    tries, real = [], decimation._try_collapse
    monkeypatch.setattr(decimation, "_try_collapse", lambda *a: tries.append(1) or real(*a))

    rng = np.random.default_rng(seed)
    s = [samples.plane(100.0, 14), samples.spherical_cap(80.0, 0.8, 10), samples.saddle(100.0, 20.0, 14),
         samples.lampshade(n=14)][seed]
    # A ragged mesh, as a scan decimated: corners moved up to 0.35 of an edge, many short edges.
    spacing = float(np.median(np.linalg.norm(s.vertices[s.faces[:, 1]] - s.vertices[s.faces[:, 0]], axis=1)))
    loop = Topology(s.faces, len(s.vertices)).boundary_loops()[0]
    inside = np.setdiff1d(np.arange(len(s.vertices)), loop)
    v = s.vertices.copy()
    v[inside] += rng.uniform(-0.35, 0.35, (len(inside), 3)) * spacing * np.array([1.0, 1.0, 0.2])
    ref_v, ref_f, done = _collapse_one_at_a_time(v, s.faces, 0.6 * spacing)
    before = len(tries)
    got = decimation._collapse_short_edges(v, s.faces, 0.6 * spacing)
    assert done >= 5 and len(tries) - before < before / 2, (done, before, len(tries) - before)  # refusals not retried
    # _collapse_short_edges drops the vertices the collapses left unused, then checks the disk.
    used = np.flatnonzero(np.bincount(ref_f.ravel(), minlength=len(ref_v)))
    remap = np.full(len(ref_v), -1)
    remap[used] = np.arange(len(used))
    assert got[2] == done
    assert np.array_equal(got[0], ref_v[used]) and np.array_equal(got[1], remap[ref_f])


@pytest.mark.parametrize("pinched", [1, 2])
def test_a_fast_collapse_that_pinches_the_disk_is_collapsed_less_before_qecd_takes_it_all(pinched, monkeypatch):
    """A scanned face's ragged outline pinched at the intermediate count (two bow-tie vertices)
    and kept one disk at three times it; when both pinch, QECD collapses the input itself."""
    from fourdmesh.mesh import decimation

    s = samples.spherical_cap(100.0, 0.8, 70)  # 29,400 faces: more than twice the retry's count
    seen, real, qecd_inputs, real_qecd = [], decimation._fast_collapse, [], decimation._qecd

    def fast(surface, target, loop=None):
        seen.append(target)
        if len(seen) <= pinched:  # as _fast_collapse answers when its result is not one disk
            return surface.vertices, surface.faces
        return real(surface, target, loop)

    monkeypatch.setattr(decimation, "_fast_collapse", fast)
    monkeypatch.setattr(decimation, "_qecd", lambda v, f, *a, **k: qecd_inputs.append(len(f)) or real_qecd(v, f, *a, **k))
    out, info = decimate(s, edge_length_mm=25.0)
    need = info.intermediate_faces
    assert seen[1] == decimation._FAST_RETRY * seen[0] and len(seen) == 2
    if pinched == 1:
        assert qecd_inputs[0] < len(s.faces) // 2  # QECD started from the gentler fast collapse
    else:
        assert qecd_inputs[0] == len(s.faces)  # from the input itself, as before the fast pass
    assert 0.9 * seen[0] <= need <= 1.1 * seen[0]
    check_open_disk(out)
