"""Tests of pica_ti.mesh.topology and pica_ti.mesh.remesh against hand counts, analytic surfaces and trimesh."""

import time

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pica_ti.errors import MeshError
from pica_ti.mesh.remesh import remesh_isotropic
from pica_ti.mesh.topology import (
    aspect_ratios,
    boundary_loops,
    clean_submesh,
    edge_face_counts,
    edge_lengths,
    face_areas,
    face_normals,
    largest_component,
    unique_edges,
    validate_mesh,
    vertex_normals,
)


# ----------------------------------------------------------------------------
# fixtures / builders
# ----------------------------------------------------------------------------

def open_cylinder(radius, height, rings, cols):
    """Open tube along +z with outward-facing faces: rings x cols vertices."""
    th = np.arange(cols) * 2.0 * np.pi / cols
    z = np.linspace(0.0, height, rings)
    tt, zz = np.meshgrid(th, z)
    v = np.stack([radius * np.cos(tt), radius * np.sin(tt), zz], -1).reshape(-1, 3)
    f = []
    for i in range(rings - 1):
        for j in range(cols):
            a = i * cols + j
            b = i * cols + (j + 1) % cols
            f += [[a, b, b + cols], [a, b + cols, a + cols]]
    return v, np.asarray(f, dtype=np.int64)


def quad():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return v, f


def icosphere(sub=2, radius=1.0):
    s = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    return np.asarray(s.vertices, dtype=float), np.asarray(s.faces, dtype=np.int64)


def cyclic_equal(loop, expected):
    loop = list(loop)
    k = loop.index(expected[0])
    return loop[k:] + loop[:k] == list(expected)


def dist_to_triangles(points, v, f, k=40):
    """Distance of points to the triangle soup (v, f), with trimesh's closest point."""
    cen = v[f].mean(1)
    _, cand = cKDTree(cen).query(points, k=min(k, len(f)))
    tri = v[f[cand.ravel()]]
    pts = np.repeat(points, cand.shape[1], axis=0)
    cp = trimesh.triangles.closest_point(tri, pts)
    return np.linalg.norm(cp - pts, axis=1).reshape(cand.shape).min(1)


# ----------------------------------------------------------------------------
# topology
# ----------------------------------------------------------------------------

def test_quad_edges_counts_and_loop():
    v, f = quad()
    e = unique_edges(f)
    assert e.dtype == np.int64
    np.testing.assert_array_equal(e, [[0, 1], [0, 2], [0, 3], [1, 2], [2, 3]])
    e2, c = edge_face_counts(f)
    np.testing.assert_array_equal(e2, e)
    np.testing.assert_array_equal(c, [1, 2, 1, 1, 1])
    loops = boundary_loops(f)
    assert len(loops) == 1 and len(loops[0]) == 4
    assert loops[0].dtype == np.int64
    # faces are counter-clockwise seen from +z: boundary runs 0 -> 1 -> 2 -> 3
    assert cyclic_equal(loops[0], [0, 1, 2, 3])


def test_cylinder_has_two_loops_of_rings():
    rings, cols = 5, 12
    v, f = open_cylinder(0.15, 0.5, rings, cols)
    e = unique_edges(f)
    # per column: 1 ring edge per ring, 1 vertical + 1 diagonal per band
    assert len(e) == cols * rings + 2 * cols * (rings - 1)
    loops = boundary_loops(f)
    assert len(loops) == 2
    got = sorted(sorted(lp.tolist()) for lp in loops)
    assert got == [list(range(cols)), list(range((rings - 1) * cols, rings * cols))]
    for lp in loops:  # consecutive loop vertices are joined by ring edges
        nxt = np.roll(lp, -1)
        assert np.all((np.abs(lp - nxt) == 1) | (np.abs(lp - nxt) == cols - 1))


def test_closed_sphere_edges_match_trimesh():
    v, f = icosphere(2)
    e = unique_edges(f)
    ref = np.unique(np.sort(trimesh.Trimesh(v, f, process=False).edges_unique, axis=1), axis=0)
    np.testing.assert_array_equal(e, ref)
    assert len(e) == 3 * len(f) // 2
    _, c = edge_face_counts(f)
    assert np.all(c == 2)
    assert boundary_loops(f) == []


# ----------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------

def test_geometry_against_trimesh_and_hand_values():
    v, f = icosphere(2, radius=0.3)
    tm = trimesh.Trimesh(v, f, process=False)
    np.testing.assert_allclose(face_areas(v, f), tm.area_faces, rtol=1e-12)
    np.testing.assert_allclose(face_normals(v, f), tm.face_normals, atol=1e-12)
    np.testing.assert_allclose(edge_lengths(v, f), np.linalg.norm(
        v[unique_edges(f)[:, 0]] - v[unique_edges(f)[:, 1]], axis=1))
    np.testing.assert_allclose(np.sort(edge_lengths(v, f)), np.sort(tm.edges_unique_length))
    vn = vertex_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1.0)
    assert np.min((vn * v / 0.3).sum(1)) > 0.999  # sphere: normals are radial

    tri = np.array([[0, 1, 2]])
    eq = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]])
    np.testing.assert_allclose(aspect_ratios(eq, tri), 2 / np.sqrt(3))
    right = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    # longest edge sqrt(2), shortest altitude 1/sqrt(2)
    np.testing.assert_allclose(aspect_ratios(right, tri), 2.0)
    np.testing.assert_allclose(face_areas(right, tri), 0.5)
    np.testing.assert_allclose(face_normals(right, tri), [[0, 0, 1]])
    flat = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    assert np.isinf(aspect_ratios(flat, tri)[0])


# ----------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------

def test_validate_accepts_good_meshes():
    validate_mesh(*icosphere(3), "sphere")
    validate_mesh(*open_cylinder(0.15, 0.5, 7, 64), "tube")
    validate_mesh(*quad(), "quad")


def _raises(v, f, *needles, where="garment 'skirt'"):
    with pytest.raises(MeshError) as ei:
        validate_mesh(v, f, where)
    msg = str(ei.value)
    assert msg.startswith(where), msg
    for n in needles:
        assert n in msg, msg
    return msg


def test_validate_shapes_and_dtypes():
    v, f = quad()
    _raises(v[:, :2], f, "(N, 3)")
    _raises(v.astype(np.int64), f, "float")
    _raises(v, f.astype(float), "integer")
    _raises(v, f[:, :2], "(F, 3)")
    _raises(v[:0], f, "0 vertices")
    _raises(v, f[:0], "0 faces")
    assert issubclass(MeshError, ValueError)


def test_validate_nan_vertex():
    v, f = icosphere(1)
    v[5, 1] = np.nan
    _raises(v, f, "vertex 5", "non-finite")


def test_validate_out_of_range():
    v, f = icosphere(1)
    f[3, 2] = len(v) + 7
    _raises(v, f, "face 3", "out of range")
    f[3, 2] = -1
    _raises(v, f, "face 3")


def test_validate_order_nan_before_range():
    v, f = icosphere(1)
    v[2] = np.inf
    f[0, 0] = 10**6
    _raises(v, f, "vertex 2")


def test_validate_repeated_vertex():
    v, f = icosphere(1)
    f[9] = [4, 4, 6]
    _raises(v, f, "face 9", "repeats")


def test_validate_zero_area_face():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0]], float)
    f = np.array([[0, 1, 3], [1, 2, 3], [0, 2, 1]])
    msg = _raises(v, f, "face 2", "area")
    assert "0.000e+00" in msg
    # a small but legal face passes with a lower threshold, fails with a higher one
    v2 = np.array([[0, 0, 0], [1e-3, 0, 0], [0, 1e-3, 0]])
    validate_mesh(v2, [[0, 1, 2]], "tiny", min_area=1e-7)
    with pytest.raises(MeshError, match="face 0 .* 5.000e-07"):
        validate_mesh(v2, [[0, 1, 2]], "tiny", min_area=1e-6)


def test_validate_edge_with_three_faces():
    v, f = quad()
    v = np.vstack([v, [0.5, 0.5, 1.0]])
    f = np.vstack([f, [[0, 2, 4]]])
    _raises(v, f, "edge (0, 2)", "3 faces")


def test_validate_bowtie_vertex():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)
    f = np.array([[0, 1, 2], [0, 3, 4]])
    _raises(v, f, "vertex 0", "fans")
    # the same on a real mesh: two spheres' caps touching at one vertex
    a, fa = icosphere(1)
    top = int(np.argmax(a[:, 2]))
    b = a.copy()
    b[:, 2] = 2 * a[top, 2] - b[:, 2]  # mirror: b's bottom vertex coincides with top
    fb = fa[:, ::-1] + len(a)
    fb[fb == int(np.argmin(b[:, 2])) + len(a)] = top  # weld the touching vertex
    _raises(np.vstack([a, b]), np.vstack([fa, fb]), f"vertex {top}")


def test_validate_flipped_face():
    v, f = icosphere(2)
    f[17] = f[17, ::-1]
    msg = _raises(v, f, "orientation")
    a, b, c = sorted(f[17].tolist())
    assert any(f"edge ({p}, {q})" in msg for p, q in [(a, b), (a, c), (b, c)]), msg


def test_validate_speed_30k_faces():
    v, f = open_cylinder(0.15, 0.5, 101, 150)
    assert len(f) == 30000
    validate_mesh(v, f, "warm-up")
    t = time.perf_counter()
    validate_mesh(v, f, "tube")
    assert time.perf_counter() - t < 0.5


# ----------------------------------------------------------------------------
# components and cleaning
# ----------------------------------------------------------------------------

def test_largest_component_picks_bigger_and_maps_indices():
    vq, fq = quad()
    vs, fs = icosphere(1, 0.2)
    vs = vs + [5.0, 0, 0]
    # small component first, an unreferenced vertex in between, then the sphere
    v = np.vstack([vq, [[9, 9, 9]], vs])
    f = np.vstack([fq, fs + len(vq) + 1])
    v2, f2, old = largest_component(v, f)
    assert old.dtype == np.int64 and f2.dtype == np.int64
    assert len(f2) == len(fs) and len(v2) == len(vs)
    np.testing.assert_array_equal(old, np.arange(len(vs)) + len(vq) + 1)
    np.testing.assert_array_equal(v2, v[old])
    np.testing.assert_array_equal(old[f2], fs + len(vq) + 1)
    validate_mesh(v2, f2, "sphere")
    # the other way round: the quad wins when it is bigger
    v3, f3, old3 = largest_component(v, np.vstack([fq, fs[:1] + len(vq) + 1]))
    np.testing.assert_array_equal(old3, [0, 1, 2, 3])
    np.testing.assert_array_equal(f3, fq)


def test_clean_submesh_removes_bowtie_and_ears():
    v, f = icosphere(3, radius=0.3)
    c = v[f].mean(1)
    inside = c[:, 2] > 0.1
    patch = np.flatnonzero(inside)
    # a face outside the patch touching it at exactly one vertex -> bowtie
    pv = set(f[patch].ravel().tolist())
    pe = set(map(tuple, unique_edges(f[patch]).tolist()))
    extra = None
    for i in np.flatnonzero(~inside):
        shared = [x for x in f[i] if x in pv]
        edges = {tuple(sorted(e)) for e in [(f[i, 0], f[i, 1]), (f[i, 1], f[i, 2]),
                                           (f[i, 2], f[i, 0])]}
        if len(shared) == 1 and not (edges & pe):
            extra = i
            break
    assert extra is not None
    sub = np.vstack([f[patch], f[extra:extra + 1]])
    with pytest.raises(MeshError, match=r"vertex \d+ is non-manifold"):
        validate_mesh(v, sub, "raw")
    far = np.flatnonzero(c[:, 2] < -0.25)[:3]  # a detached little island
    sub = np.vstack([sub, f[far]])

    v2, f2, old = clean_submesh(v, sub, "garment 'shirt'")
    validate_mesh(v2, f2, "cleaned")
    np.testing.assert_array_equal(v2, v[old])
    assert len(boundary_loops(f2)) == 1
    # faces kept are original patch faces (by their original vertex ids)
    orig = {tuple(sorted(t)) for t in f[patch].tolist()}
    kept = {tuple(sorted(t)) for t in old[f2].tolist()}
    assert kept <= orig
    assert len(kept) >= 0.85 * len(orig)
    # no ears left: every face has at most one boundary edge
    e, cnt = edge_face_counts(f2)
    bset = set(map(tuple, e[cnt == 1].tolist()))
    for t in f2.tolist():
        n_b = sum(tuple(sorted(p)) in bset for p in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])])
        assert n_b <= 1


def test_clean_submesh_errors_name_where():
    v, f = icosphere(1)
    v[0] = np.nan
    with pytest.raises(MeshError, match="^garment 'skirt': vertex 0"):
        clean_submesh(v, f, "garment 'skirt'")


# ----------------------------------------------------------------------------
# remeshing
# ----------------------------------------------------------------------------

def _check_remesh_common(v0, f0, v, f, target):
    validate_mesh(v, f, "remeshed")
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert v.shape[1] == 3 and f.shape[1] == 3
    assert len(boundary_loops(f)) == len(boundary_loops(f0))
    el = edge_lengths(v, f)
    assert abs(np.median(el) / target - 1) < 0.15, np.median(el) / target
    frac = np.mean((el >= 0.5 * target) & (el <= 1.6 * target))
    assert frac >= 0.9, frac
    assert aspect_ratios(v, f).max() <= 10
    a0, a1 = face_areas(v0, f0).sum(), face_areas(v, f).sum()
    assert abs(a1 / a0 - 1) < 0.02, a1 / a0
    assert dist_to_triangles(v, v0, f0).max() < 1e-3


def test_remesh_anisotropic_open_cylinder():
    r, h, target = 0.15, 0.5, 0.02
    v0, f0 = open_cylinder(r, h, 7, 64)  # 0.083 m x 0.0147 m slivers
    assert aspect_ratios(v0, f0).max() > 5
    v, f = remesh_isotropic(v0, f0, target, where="tube")
    _check_remesh_common(v0, f0, v, f, target)
    # on the (faceted) cylinder: 64 columns -> faceting error 1.8e-4 m
    rad = np.linalg.norm(v[:, :2], axis=1)
    assert np.abs(rad - r).max() < 1e-3
    # boundary vertices stay on the two rims
    bv = np.concatenate(boundary_loops(f))
    zb = v[bv, 2]
    assert np.all((np.abs(zb) < 1e-9) | (np.abs(zb - h) < 1e-9))
    # orientation kept: outward normals
    n = face_normals(v, f)
    c = v[f].mean(1)
    radial = c.copy()
    radial[:, 2] = 0
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    dots = (n * radial).sum(1)
    assert dots.mean() > 0.9 and dots.min() > 0
    # much more uniform than the input
    assert len(v) > 2 * len(v0)


def test_remesh_sphere_cap():
    R, target = 0.2, 0.02
    vs, fs = icosphere(4, radius=R)
    keep = vs[fs].mean(1)[:, 2] > -0.05
    v0, f0, _ = clean_submesh(vs, fs[keep], "cap")
    assert len(boundary_loops(f0)) == 1
    v, f = remesh_isotropic(v0, f0, target, iterations=8, where="cap")
    _check_remesh_common(v0, f0, v, f, target)
    assert np.abs(np.linalg.norm(v, axis=1) - R).max() < 1e-3
    n = face_normals(v, f)
    c = v[f].mean(1)
    dots = (n * c / np.linalg.norm(c, axis=1, keepdims=True)).sum(1)
    assert dots.mean() > 0.9 and dots.min() > 0
    # coarser than the input: edges grew from ~0.0145 m
    assert np.median(edge_lengths(v0, f0)) < 0.75 * target


def test_remesh_flat_sheet_keeps_corners_and_area():
    n, side, target = 21, 0.4, 0.03
    x = np.linspace(0.0, side, n)
    xx, yy = np.meshgrid(x, x)
    v0 = np.stack([xx.ravel(), yy.ravel(), np.zeros(n * n)], 1)
    f0 = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            f0 += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    f0 = np.asarray(f0, dtype=np.int32)
    v, f = remesh_isotropic(v0, f0, target, where="sheet")
    _check_remesh_common(v0, f0, v, f, target)
    assert np.abs(v[:, 2]).max() < 1e-12
    assert abs(face_areas(v, f).sum() - side * side) < 1e-3 * side * side
    for corner in [(0, 0), (side, 0), (side, side), (0, side)]:
        assert np.linalg.norm(v[:, :2] - corner, axis=1).min() < 1e-9
    assert np.all(face_normals(v, f)[:, 2] > 0.999)  # still facing +z
    # boundary vertices lie on the square's sides
    bv = np.concatenate(boundary_loops(f))
    on_side = np.minimum(np.abs(v[bv, :2]), np.abs(v[bv, :2] - side)).min(1)
    assert on_side.max() < 1e-9


def test_remesh_12k_vertices_speed():
    v0, f0 = open_cylinder(0.15, 0.5, 100, 120)
    assert len(v0) == 12000
    t = time.perf_counter()
    v, f = remesh_isotropic(v0, f0, 0.0135, where="tube12k")
    dt = time.perf_counter() - t
    assert 2000 < len(v) < 4500
    assert dt < 20.0
    validate_mesh(v, f, "tube12k")
    assert len(boundary_loops(f)) == 2


def test_remesh_rejects_bad_input():
    v, f = open_cylinder(0.15, 0.5, 4, 16)
    bad = v.copy()
    bad[7] = np.nan
    with pytest.raises(MeshError, match="^garment 'skirt': vertex 7"):
        remesh_isotropic(bad, f, 0.02, where="garment 'skirt'")
    ff = f.copy()
    ff[2] = ff[2, ::-1]
    with pytest.raises(MeshError, match="^sleeve: .*orientation"):
        remesh_isotropic(v, ff, 0.02, where="sleeve")
    for t in (0.0, -1.0, np.nan):
        with pytest.raises(MeshError, match="^tube: target_edge"):
            remesh_isotropic(v, f, t, where="tube")
