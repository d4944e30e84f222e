"""Benchmarks for stages 1-3 (run: python -m pytest -m bench -s tests/bench/test_bench_scp.py).

SCP on a 100,000-face disk against igl.lscm (libigl's LSCM with two pinned vertices) on the
same mesh in the same run; and load + check + decimate of a 100,000-face STL.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from fourdmesh.mesh import samples
from fourdmesh.flatten.shrinkage import spectral_conformal_map
from fourdmesh.mesh.decimation import decimate
from fourdmesh.mesh.io import load_surface
from fourdmesh.mesh.surface import Surface
from fourdmesh.mesh.topology import Topology, check_open_disk

pytestmark = pytest.mark.bench

REPEATS = 3


def _best_of(fn, repeats=REPEATS):
    best, out = np.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _igl_lscm(V, F):
    import igl

    loop = igl.boundary_loop(F)
    pinned = np.array([loop[0], loop[len(loop) // 2]], dtype=np.int64)
    ok, uv = _call_lscm(igl, V, F, pinned)
    assert ok
    return uv


def _call_lscm(igl, V, F, pinned):
    # libigl >= 2.5 (nanobind): lscm(V, F, b, bc) -> (V_uv, Q); older bindings return (ok, V_uv).
    out = igl.lscm(V, F, pinned, np.array([[0.0, 0.0], [1.0, 0.0]]))
    if isinstance(out[0], (bool, np.bool_)):
        return bool(out[0]), out[1]
    return True, out[0]


def _spread(s: Surface, uv: np.ndarray) -> float:
    e = Topology(s.faces, len(s.vertices)).edges
    r = np.linalg.norm(uv[e[:, 1]] - uv[e[:, 0]], axis=1) / np.linalg.norm(
        s.vertices[e[:, 1]] - s.vertices[e[:, 0]], axis=1)
    return float(r.max() / r.min())


@pytest.mark.parametrize("name, make", [
    ("spherical cap 100k", lambda: samples.spherical_cap(100.0, 1.0, 129)),
    ("leaf lampshade 100k (irregular)", lambda: samples.leaf_lampshade(spacing_mm=0.7)),
])
def test_scp_vs_igl_lscm(name, make):
    s = make()
    V, F = s.vertices, s.faces
    assert 90_000 <= len(F) <= 110_000
    spectral_conformal_map(V, F)  # warm-up (imports, first-touch)
    _igl_lscm(V, F)
    t_ours, t_igl = np.inf, np.inf
    info: dict = {}
    for _ in range(REPEATS):  # interleaved, so machine load hits both alike
        t, uv = _best_of(lambda: spectral_conformal_map(V, F, info=info), 1)
        t_ours = min(t_ours, t)
        t, uv_igl = _best_of(lambda: _igl_lscm(V, F), 1)
        t_igl = min(t_igl, t)
    ratio = t_ours / t_igl
    print(f"\n[bench scp] {name}: {len(F)} faces, {len(V)} vertices | ours {t_ours:.3f} s | "
          f"igl.lscm {t_igl:.3f} s | ratio {ratio:.2f} (goal <= 1.0) | iterations {info['iterations']}, "
          f"residual {info['residual']:.1e} | worst edge ratio ours {_spread(s, uv):.4f} "
          f"igl {_spread(s, uv_igl):.4f}")
    # Both are conformal maps of the same mesh: their distortion agrees.
    assert _spread(s, uv) == pytest.approx(_spread(s, uv_igl), rel=0.05)
    assert ratio <= 1.0


def test_load_check_decimate_100k(tmp_path):
    import trimesh

    src = samples.leaf_lampshade(spacing_mm=0.7)
    path = tmp_path / "leaf_100k.stl"
    trimesh.Trimesh(src.vertices, src.faces, process=False).export(path)  # a binary STL soup
    t_load, s = _best_of(lambda: load_surface(path))
    t_check, _ = _best_of(lambda: check_open_disk(s))
    from fourdmesh.mesh.decimation import prepare_decimation

    t_dec, (out, info) = _best_of(lambda: decimate(s))  # no `prepared`: every call starts afresh
    # design's edge-length search: later calls on the same input, longer beams.
    prepared = prepare_decimation(s)
    decimate(s, prepared=prepared)
    t_warm, _ = _best_of(lambda: decimate(s, edge_length_mm=1.25 * info.edge_length_target_mm, prepared=prepared))
    t_trimesh, _ = _best_of(lambda: trimesh.load(path))  # reference: trimesh's own load + process
    print(f"\n[bench surface] {len(s.faces)} faces ({path.stat().st_size / 1e6:.1f} MB STL) | "
          f"load {t_load:.3f} s (trimesh.load alone {t_trimesh:.3f} s) | check {t_check:.3f} s | "
          f"decimate {t_dec:.3f} s (includes its two checks; again at 1.25x the edge length "
          f"{t_warm:.3f} s) -> {info.faces_after} faces, "
          f"min angle {info.quality.min_angle_deg:.1f} deg, outline deviation {info.outline_deviation_mm:.2f} mm | "
          f"total {t_load + t_check + t_dec:.3f} s")
    assert info.faces_after < 500
    assert t_load + t_check + t_dec < 10.0
