"""Generated surfaces for tests and demos, all open disks in millimetres.

Faces are counter-clockwise seen from +z (normals point up, away from the centre of
curvature for the cap and the dome). ``n`` sets the resolution; defaults stay small so
that tests are fast.
"""

from __future__ import annotations

import numpy as np

from fourdmesh.mesh.surface import Surface


def _ring_disk(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit disk: a centre and ``n`` rings, ring k holding 6k vertices (near-equilateral).

    Returns polar coordinates (r, theta) per vertex and CCW faces.
    """
    if n < 1:
        raise ValueError("a disk needs at least one ring")
    r = [0.0]
    th = [0.0]
    faces = []
    prev = [0]  # indices of ring k-1
    prev_th = np.array([0.0])
    for k in range(1, n + 1):
        m = 6 * k
        t = 2 * np.pi * np.arange(m) / m
        start = len(r)
        cur = list(range(start, start + m))
        r.extend([k / n] * m)
        th.extend(t)
        faces.extend(_stitch(prev, prev_th, cur, t))
        prev, prev_th = cur, t
    return np.column_stack([r, th]), np.asarray(faces, dtype=np.int64)


def _stitch(inner, inner_th, outer, outer_th) -> list[tuple[int, int, int]]:
    """Triangulate the strip between two concentric rings by merging their angles."""
    if len(inner) == 1:
        c = inner[0]
        return [(c, outer[j], outer[(j + 1) % len(outer)]) for j in range(len(outer))]
    faces = []
    i = j = 0
    ni, no = len(inner), len(outer)
    # Advance on whichever ring's next vertex comes first in angle (an advancing front).
    while i < ni or j < no:
        next_i = inner_th[i + 1] if i + 1 < ni else 2 * np.pi
        next_o = outer_th[j + 1] if j + 1 < no else 2 * np.pi
        a, b = inner[i % ni], outer[j % no]
        if j < no and (i >= ni or next_o <= next_i):
            faces.append((a, b, outer[(j + 1) % no]))
            j += 1
        else:
            faces.append((a, b, inner[(i + 1) % ni]))
            i += 1
    return faces


def _grid(n_u: int, n_v: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit square [0,1]^2 in (n_u x n_v) cells, diagonals alternating (no preferred direction)."""
    u, v = np.meshgrid(np.linspace(0, 1, n_u + 1), np.linspace(0, 1, n_v + 1), indexing="ij")
    idx = np.arange((n_u + 1) * (n_v + 1)).reshape(n_u + 1, n_v + 1)
    faces = []
    for i in range(n_u):
        for j in range(n_v):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            if (i + j) % 2 == 0:
                faces += [(a, b, c), (a, c, d)]
            else:
                faces += [(a, b, d), (b, c, d)]
    return np.column_stack([u.ravel(), v.ravel()]), np.asarray(faces, dtype=np.int64)


def spherical_cap(radius_mm: float = 100.0, half_angle_rad: float = 0.6, n: int = 12) -> Surface:
    """A cap of a sphere: polar angle up to ``half_angle_rad`` from the pole, ``n`` rings."""
    if not 0 < half_angle_rad < np.pi:
        raise ValueError("half_angle_rad must be in (0, pi)")
    polar, faces = _ring_disk(n)
    phi = polar[:, 0] * half_angle_rad
    th = polar[:, 1]
    s = np.sin(phi)
    v = radius_mm * np.column_stack([s * np.cos(th), s * np.sin(th), np.cos(phi) - 1.0])
    return Surface(v, faces, f"spherical_cap(R={radius_mm:g} mm, phi={half_angle_rad:g} rad)")


def dome(radius_mm: float = 80.0, height_mm: float = 25.0, n: int = 12) -> Surface:
    """A paraboloid dome over a disk: Gaussian curvature that falls off towards the rim."""
    polar, faces = _ring_disk(n)
    r = polar[:, 0] * radius_mm
    th = polar[:, 1]
    z = height_mm * (1.0 - (r / radius_mm) ** 2)
    v = np.column_stack([r * np.cos(th), r * np.sin(th), z])
    return Surface(v, faces, f"dome(R={radius_mm:g} mm, h={height_mm:g} mm)")


def lampshade(length_mm: float = 300.0, width_mm: float = 140.0, rise_mm: float = 45.0, waves: int = 7,
              wave_fraction: float = 0.04, n: int = 30) -> Surface:
    """An elliptic dome with a wavy outline: a lampshade panel (the issue-15 test surface).

    Over the ellipse with axes ``length_mm`` x ``width_mm`` (a paraboloid rising ``rise_mm`` at
    its centre and meeting z = 0 all round the outline), the outline undulates ``waves`` times
    by ``wave_fraction`` of the radius. Curvature up to 2 rise / (width/2)^2 across (1/54 mm at
    the defaults), ten times less along.
    """
    polar, faces = _ring_disk(n)
    r, th = polar[:, 0], polar[:, 1]
    wobble = 1.0 + wave_fraction * np.sin(waves * th)
    x = 0.5 * length_mm * r * wobble * np.cos(th)
    y = 0.5 * width_mm * r * wobble * np.sin(th)
    z = rise_mm * (1.0 - r ** 2)
    return Surface(np.column_stack([x, y, z]), faces,
                   f"lampshade({length_mm:g} x {width_mm:g} mm, rise {rise_mm:g} mm, {waves} waves)")


def saddle(size_mm: float = 120.0, height_mm: float = 20.0, n: int = 12) -> Surface:
    """A hyperbolic paraboloid z = h (x^2 - y^2) / (size/2)^2 over a square (negative curvature)."""
    uv, faces = _grid(n, n)
    x = (uv[:, 0] - 0.5) * size_mm
    y = (uv[:, 1] - 0.5) * size_mm
    z = height_mm * (x**2 - y**2) / (size_mm / 2) ** 2
    return Surface(np.column_stack([x, y, z]), faces, f"saddle({size_mm:g} mm, h={height_mm:g} mm)")


def plane(size_mm: float = 100.0, n: int = 10) -> Surface:
    """A flat square in z = 0 (developable: the flattening must be an isometry)."""
    uv, faces = _grid(n, n)
    v = np.column_stack([(uv - 0.5) * size_mm, np.zeros(len(uv))])
    return Surface(v, faces, f"plane({size_mm:g} mm)")


def cylinder_patch(radius_mm: float = 80.0, angle_rad: float = 1.5, length_mm: float = 120.0,
                   n: int = 12) -> Surface:
    """Part of a cylinder around the y axis (developable, but curved)."""
    uv, faces = _grid(n, n)
    a = (uv[:, 0] - 0.5) * angle_rad
    y = (uv[:, 1] - 0.5) * length_mm
    v = np.column_stack([radius_mm * np.sin(a), y, radius_mm * (np.cos(a) - 1.0)])
    return Surface(v, faces, f"cylinder_patch(R={radius_mm:g} mm, {angle_rad:g} rad, {length_mm:g} mm)")


def _leaf_half_width(t: np.ndarray, half_width_mm: float) -> np.ndarray:
    # Widest a little behind the middle, a sharper tip than stem: sin of a warped parameter.
    return half_width_mm * np.sin(np.pi * t ** 0.85)


def leaf_lampshade(length_mm: float = 300.0, width_mm: float = 150.0, spacing_mm: float = 9.0,
                   seed: int = 7) -> Surface:
    """The demo surface: a leaf-shaped lampshade panel (the paper's Figure 7a), about 300 x 150 mm.

    Doubly curved (radii about 420 mm along and 230 mm across, plus a slight twist), so it is
    gently non-developable. Triangulated like a CAD export: a Delaunay triangulation of
    jittered points whose density varies across the part, so triangles are irregular.
    """
    from matplotlib.path import Path
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    hw = width_mm / 2
    # Outline: upper edge left to right, lower edge back, points about `spacing_mm` apart.
    n_out = max(8, int(np.ceil(2.2 * length_mm / spacing_mm)))
    u = np.linspace(0, 1, n_out)
    t = 0.7 * u + 0.3 * (0.5 - 0.5 * np.cos(np.pi * u))  # a little denser at the tips
    upper = np.column_stack([t * length_mm, _leaf_half_width(t, hw)])
    lower = np.column_stack([t[-2:0:-1] * length_mm, -_leaf_half_width(t[-2:0:-1], hw)])
    outline = np.vstack([upper, lower])
    path = Path(np.vstack([outline, outline[:1]]))

    # Interior: jittered grid, finer towards the stem end (a CAD mesher's curvature refinement).
    xs = np.arange(spacing_mm / 2, length_mm, spacing_mm)
    ys = np.arange(-hw, hw, spacing_mm)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-0.35, 0.35, (gx.size, 2)) * spacing_mm
    keep = rng.uniform(size=len(pts)) < 0.55 + 0.45 * (1 - pts[:, 0] / length_mm)
    pts = pts[keep & path.contains_points(pts, radius=-spacing_mm * 0.6)]
    inner = _inset_ok(pts, outline, 0.45 * spacing_mm)
    xy = np.vstack([outline, inner])

    tri = Delaunay(xy).simplices
    cen = xy[tri].mean(axis=1)
    tri = tri[path.contains_points(cen)]
    tri = _ccw(xy, tri)

    x, y = xy[:, 0], xy[:, 1]
    xc = length_mm * 0.5
    z = -((x - xc) ** 2) / (2 * 420.0) - y**2 / (2 * 230.0) + 2.0e-4 * (x - xc) * y
    z -= z.min()
    v = np.column_stack([x - xc, y, z])
    return Surface(v, tri, "leaf_lampshade (built-in sample)")


def _inset_ok(pts: np.ndarray, outline: np.ndarray, min_gap_mm: float) -> np.ndarray:
    """Drop interior points closer than ``min_gap_mm`` to an outline vertex (no slivers there)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(outline).query(pts)
    return pts[d >= min_gap_mm]


def _ccw(xy: np.ndarray, tri: np.ndarray) -> np.ndarray:
    a, b, c = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = tri.copy()
    flip = cross < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri[np.abs(cross) > 1e-9]
