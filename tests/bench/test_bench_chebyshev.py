"""Benchmark: the bending method's net + flat net, and the compass method's throughput.

Run: python3 -m pytest -m bench -s tests/bench/test_bench_chebyshev.py

1. ``flatten_bending`` on a 300 x 300 mm saddle at 15 mm spacing: wall time and stage split.
2. Nodes/s of the compass method on the mesh (closest-point queries, igl AABB) against a
   height-field reference of the same method, vectorised the same way along the net's
   anti-diagonals, on the same saddle and net size, measured in the same run.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from fourdmesh.mesh import samples
from fourdmesh.flatten import chebyshev as ch

SIZE_MM, HEIGHT_MM = 300.0, 40.0
C = HEIGHT_MM / (SIZE_MM / 2) ** 2  # z = C (x^2 - y^2)


def _height(x, y):
    return C * (x * x - y * y)


def _grad(x, y):
    return 2 * C * x, -2 * C * y


def _seed_hf(spacing: float, n: int, sign_x: float, sign_y: float) -> np.ndarray:
    """Nodes at chord ``spacing`` along the saddle's symmetry curve y = 0 (or x = 0), which
    are geodesics; 1D Newton per node."""
    out = np.zeros((n + 1, 3))
    for k in range(1, n + 1):
        p = out[k - 1]
        t = p[0] * sign_x + p[1] * sign_y + spacing  # coordinate along the axis, first guess
        for _ in range(20):
            x, y = sign_x * t, sign_y * t
            q = np.array([x, y, _height(x, y)])
            d = q - p
            g = d @ d - spacing**2
            dz = 2 * C * t * (1 if sign_x else -1)
            dg = 2 * (d[0] * sign_x + d[1] * sign_y + d[2] * dz)
            t -= g / dg
        out[k] = [sign_x * t, sign_y * t, _height(sign_x * t, sign_y * t)]
    return out


def height_field_net(spacing: float, n: int) -> np.ndarray:
    """The compass method on the analytic height field, one anti-diagonal per numpy batch."""
    m = 2 * n + 1
    pts = np.full((m, m, 3), np.nan)
    pts[n:, n] = _seed_hf(spacing, n, 1.0, 0.0)
    pts[n::-1, n] = _seed_hf(spacing, n, -1.0, 0.0)
    pts[n, n:] = _seed_hf(spacing, n, 0.0, 1.0)
    pts[n, n::-1] = _seed_hf(spacing, n, 0.0, -1.0)
    for k in range(2, 2 * n + 1):
        I, J, IA, JA, IB, JB, ID, JD = ch.anti_diagonal(k, n, n, m, m)
        A, B, D = pts[IA, JA], pts[IB, JB], pts[ID, JD]
        ab = B - A
        dist = np.linalg.norm(ab, axis=1)
        u = ab / dist[:, None]
        mid = 0.5 * (A + B)
        r = np.sqrt(np.maximum(spacing**2 - 0.25 * dist**2, 0.0))
        e1 = mid - D
        e1 -= np.einsum("ij,ij->i", e1, u)[:, None] * u
        e1 /= np.linalg.norm(e1, axis=1)[:, None]
        e2 = np.cross(u, e1)
        phi = np.zeros(len(I))
        for _ in range(6):  # Newton on g(phi) = z(phi) - f(x(phi), y(phi))
            c, s = np.cos(phi), np.sin(phi)
            X = mid + r[:, None] * (c[:, None] * e1 + s[:, None] * e2)
            dX = r[:, None] * (-s[:, None] * e1 + c[:, None] * e2)
            gx, gy = _grad(X[:, 0], X[:, 1])
            g = X[:, 2] - _height(X[:, 0], X[:, 1])
            dg = dX[:, 2] - gx * dX[:, 0] - gy * dX[:, 1]
            phi -= g / dg
        c, s = np.cos(phi), np.sin(phi)
        pts[I, J] = mid + r[:, None] * (c[:, None] * e1 + s[:, None] * e2)
    return pts


@pytest.mark.bench
def test_bench_bending_flatten_saddle_300mm_at_15mm():
    surface = samples.saddle(SIZE_MM, HEIGHT_MM, n=60)
    ch.flatten_bending(samples.saddle(100.0, 10.0, n=10), spacing_mm=10.0)  # warm imports / igl
    wall = float("inf")
    for _ in range(3):  # best of three on a shared machine
        t0 = time.perf_counter()
        run = ch.flatten_bending(surface, spacing_mm=15.0)
        if time.perf_counter() - t0 < wall:
            wall, flat = time.perf_counter() - t0, run
    st = flat.info
    tm = vars(st.timings)
    print(f"\nbending flatten, saddle {SIZE_MM:.0f} x {SIZE_MM:.0f} mm (h {HEIGHT_MM:.0f} mm, "
          f"{len(surface.faces)} faces), 15 mm net: {wall:.3f} s wall")
    print("  stages: " + ", ".join(f"{k[:-2]} {v * 1000:.0f} ms" for k, v in tm.items()))
    print(f"  net nodes {st.net.nodes} (grown on the extended surface), pattern nodes "
          f"{st.flat.nodes}, edges {len(flat.edges)} ({st.arcs.convex_edges} convex, "
          f"{st.arcs.concave_edges} concave), trimmed {st.trim.trimmed_edges}, unplaced "
          f"{st.flat.unplaced_nodes}, flat length error {st.flat.flat_length_max_rel_error:.1e}")
    assert st.flat.unplaced_nodes == 0 and st.flat.flat_length_max_rel_error < 1e-6


@pytest.mark.bench
def test_bench_compass_nodes_per_second_mesh_vs_height_field():
    spacing = 1.0
    surface = samples.saddle(SIZE_MM, HEIGHT_MM, n=60)
    query = ch.MeshQuery(surface.vertices, surface.faces)
    centre = np.array([0.0, 0.0, 0.0])
    dirs = (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    # Only the original surface, so the nets cover the same square of +-150 mm.
    n = int(np.ceil(0.5 * SIZE_MM * 1.02 / spacing)) + 2

    # Interleaved, best of three: the machine is shared, the ratio is what counts.
    t_hf = t_mesh = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        hf = height_field_net(spacing, n)
        t_hf = min(t_hf, time.perf_counter() - t0)
        t0 = time.perf_counter()
        net = ch.chebyshev_net(surface, spacing, centre, dirs, query=query, max_steps=n)
        t_mesh = min(t_mesh, time.perf_counter() - t0)
    inside_hf = np.isfinite(hf[..., 0]) & (np.abs(hf[..., 0]) <= 150) & (np.abs(hf[..., 1]) <= 150)
    placed = net.placed

    rate_hf = hf[..., 0].size / t_hf  # every grid node solved (the height field never ends)
    rate_mesh = placed.sum() / t_mesh
    both = placed & inside_hf
    dev = np.linalg.norm(net.points[both] - hf[both], axis=1)
    c = n
    core = np.zeros_like(both)
    core[c - 20:c + 21, c - 20:c + 21] = True
    print(f"\ncompass method, saddle {SIZE_MM:.0f} mm, {spacing:g} mm net ({hf[..., 0].size} grid nodes):")
    print(f"  height-field reference: {hf[..., 0].size} nodes in {t_hf:.2f} s = {rate_hf:,.0f} nodes/s")
    print(f"  mesh ({len(surface.faces)} faces, igl AABB): {placed.sum()} nodes in {t_mesh:.2f} s = "
          f"{rate_mesh:,.0f} nodes/s  (ratio mesh/reference {rate_mesh / rate_hf:.2f}; last run: "
          f"seeds {net.stats.seed_time_s:.2f} s, growth {net.stats.grow_time_s:.2f} s)")
    print(f"  mesh net vs height-field net: max node offset {dev.max():.3f} mm over the part, "
          f"{np.linalg.norm(net.points[both & core] - hf[both & core], axis=1).max():.4f} mm within 20 cells "
          f"of the centre (facets vs the smooth saddle)")
    assert placed.sum() > 0.9 * inside_hf.sum()
    assert np.linalg.norm(net.points[both & core] - hf[both & core], axis=1).max() < 0.5
