"""Tests of pica_ti.mesh.repair: a hand-made sheet with known defects read back from OBJ text
(every count and map checked exactly), unit and up-axis conversion, the errors that name
input indices or the path, and the other file formats."""

import json
import re
import time

import numpy as np
import pytest
import trimesh

from pica_ti.errors import MeshError, SceneError
from pica_ti.mesh.repair import UP_ROTATIONS, RepairReport, read_mesh, repair_mesh
from pica_ti.mesh.topology import face_normals, validate_mesh


@pytest.fixture(autouse=True)
def taichi_precision():
    """pica_ti.mesh.repair is plain numpy/scipy: this replaces conftest's autouse fixture of the
    same name so the file does not pay for a Taichi initialisation (3-6 s here)."""
    yield None


# ----------------------------------------------------------------------------
# builders
# ----------------------------------------------------------------------------

def grid(n=4, h=0.1):
    """(n+1)^2 vertices in the z=0 plane, 2n^2 faces wound counter-clockwise seen from +z."""
    j, i = np.meshgrid(np.arange(n + 1), np.arange(n + 1))
    v = np.stack([j.ravel() * h, i.ravel() * h, np.zeros(j.size)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f.astype(np.int64)


def write_obj(path, v, f):
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(v, dtype=float).tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(f).tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


def canon(faces):
    """Oriented faces as a set of tuples, each rotated to start at its smallest index."""
    out = set()
    for t in np.asarray(faces).tolist():
        k = t.index(min(t))
        out.add(tuple(t[k:] + t[:k]))
    return out


DUP_SRC = [6, 7, 8, 12, 18]   # grid vertices given a copy (each copy used by one face)
FLIPPED = 20                  # grid face stored with reversed winding
DUPLICATED = 10               # grid face stored a second time, reversed, at the end


def defective_sheet():
    """The 4x4 grid with known defects, vertices shuffled.

    Returns (v, f, grid_v, grid_f, pos): pos[g] is the input index of grid vertex g, and
    the defects are: 5 duplicated vertices, 2 zero-area faces (one collinear, one repeating
    an index), 1 duplicate face, 1 flipped face, 3 unreferenced vertices (one exactly at a
    grid vertex's position), 1 unreferenced NaN vertex.
    """
    gv, gf = grid()
    v = list(gv)
    f = gf.copy()
    used_faces = {FLIPPED, DUPLICATED}
    for src in DUP_SRC:
        v.append(gv[src].copy())
        k = next(k for k in range(len(f) - 1, -1, -1) if src in f[k] and k not in used_faces)
        used_faces.add(k)
        f[k][f[k] == src] = len(v) - 1
    v += [np.array([5.0, 5.0, 5.0]), np.array([6.0, 5.0, 5.0]), gv[24].copy()]  # unreferenced
    v.append(np.array([np.nan, 0.0, 0.0]))                                     # NaN, unreferenced
    f[FLIPPED] = f[FLIPPED][[0, 2, 1]]
    extra = np.array([[0, 1, 2],                     # collinear along the bottom row: area 0
                      [3, 9, 3],                     # repeats a vertex
                      gf[DUPLICATED][::-1]])         # same vertex set as face 10, either winding
    f = np.concatenate([f, extra])
    v = np.asarray(v)
    # shuffle the vertex list so the stray vertices sit in the middle of the file
    perm = np.random.default_rng(7).permutation(len(v))  # new position -> old index
    pos_of_old = np.empty(len(v), dtype=np.int64)
    pos_of_old[perm] = np.arange(len(v))
    return v[perm], pos_of_old[f], gv, gf, pos_of_old[: len(gv)], pos_of_old


# ----------------------------------------------------------------------------
# the defective sheet, through an OBJ file
# ----------------------------------------------------------------------------

def test_defective_sheet_counts_and_maps(tmp_path):
    v_in, f_in, gv, gf, pos, pos_of_old = defective_sheet()
    assert v_in.shape == (34, 3) and f_in.shape == (35, 3)
    path = write_obj(tmp_path / "sheet.obj", v_in, f_in)
    v, f, rep = read_mesh(path)

    assert isinstance(rep, RepairReport)
    assert (rep.n_input_vertices, rep.n_input_faces) == (34, 35)
    assert rep.merged_vertices == 5
    assert rep.dropped_degenerate_faces == 2
    assert rep.dropped_duplicate_faces == 1
    assert rep.flipped_faces == 1
    assert rep.dropped_unreferenced_vertices == 3
    assert rep.dropped_nonfinite_vertices == 1
    assert (rep.bowtie_vertices, rep.split_vertices) == (0, 0)
    assert (rep.n_output_vertices, rep.n_output_faces) == (25, 32) == (len(v), len(f))
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert rep.changed()
    assert rep.summary() == (
        "merged 5 duplicate vertices (within 1e-06 m), dropped 2 degenerate faces (zero area "
        "or a repeated vertex), dropped 1 duplicate face, flipped 1 face to a consistent "
        "orientation, dropped 3 unreferenced vertices, dropped 1 unreferenced non-finite vertex")
    j = rep.to_json()
    json.dumps(j)
    assert j["merged_vertices"] == 5 and j["changed"] is True and "vertex_map" not in j
    assert len(rep.to_json(include_maps=True)["vertex_map"]) == 34

    # vertex_map: every kept input vertex lands on an output vertex at its exact position
    vm = rep.vertex_map
    assert vm.dtype == np.int64 and vm.shape == (34,)
    dropped = pos_of_old[[30, 31, 32, 33]]  # the 3 stray vertices and the NaN one
    assert sorted(np.flatnonzero(vm < 0).tolist()) == sorted(dropped.tolist())
    kept = vm >= 0
    np.testing.assert_array_equal(v[vm[kept]], v_in[kept])
    # each copy and its original map to the same output vertex; the grid vertices to distinct ones
    copies = pos_of_old[25:30]
    np.testing.assert_array_equal(vm[copies], vm[pos[DUP_SRC]])
    assert len(set(vm[pos].tolist())) == 25

    # the output is the clean grid up to renumbering, with the grid's winding everywhere
    out_of_grid = vm[pos]
    assert canon(f) == canon(out_of_grid[gf])
    assert np.allclose(face_normals(v, f), [0, 0, 1])
    validate_mesh(v, f, "out")

    # face_map: grid faces keep their order, the 3 bad extra faces are dropped
    fmap = rep.face_map
    assert fmap.shape == (35,) and fmap.dtype == np.int64
    np.testing.assert_array_equal(fmap[:32], np.arange(32))
    np.testing.assert_array_equal(fmap[32:], [-1, -1, -1])
    for k in range(32):
        assert canon(f[[fmap[k]]]) == canon(out_of_grid[gf[[k]]]), k


def test_clean_sheet_is_untouched(tmp_path):
    gv, gf = grid()
    v, f, rep = read_mesh(write_obj(tmp_path / "g.obj", gv, gf))
    assert not rep.changed() and rep.summary() == "no repairs"
    np.testing.assert_array_equal(v, gv)
    np.testing.assert_array_equal(f, gf)
    np.testing.assert_array_equal(rep.vertex_map, np.arange(25))
    np.testing.assert_array_equal(rep.face_map, np.arange(32))


def test_merge_is_transitive_and_keeps_lowest_index():
    # a chain 0 - 4 - 5 of points 0.6 um apart: 0 and 5 are 1.2 um apart (more than merge_tol)
    # but join through 4
    gv, gf = grid(1)  # faces (0, 1, 3), (0, 3, 2)
    v = np.concatenate([gv, gv[[0]] + [0.6e-6, 0, 0], gv[[0]] + [1.2e-6, 0, 0]])
    f = np.array([[0, 1, 3], [5, 3, 2], [4, 1, 3]])  # the third is face 0 again after merging
    v2, f2, rep = repair_mesh(v, f, "chain", merge_tol=1e-6)
    assert rep.merged_vertices == 2 and rep.dropped_duplicate_faces == 1
    assert rep.vertex_map[4] == rep.vertex_map[5] == rep.vertex_map[0] == 0
    np.testing.assert_array_equal(v2[0], gv[0])  # the representative's position, not an average
    np.testing.assert_array_equal(f2, gf)
    np.testing.assert_array_equal(rep.face_map, [0, 1, -1])
    # without the link through 4, 5 stays apart
    _, _, rep = repair_mesh(v, f[:2], "pair", merge_tol=1e-6)
    assert rep.merged_vertices == 0


def test_bowtie_vertex_is_split():
    # two triangles touching only at vertex 0
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)
    f = np.array([[0, 1, 2], [0, 3, 4]])
    with pytest.raises(MeshError, match="bowtie"):
        validate_mesh(v, f, "b")
    v2, f2, rep = repair_mesh(v, f, "b")
    assert (rep.bowtie_vertices, rep.split_vertices) == (1, 1)
    assert len(v2) == 6 and rep.vertex_map[0] == 0
    np.testing.assert_array_equal(f2, [[0, 1, 2], [5, 3, 4]])
    np.testing.assert_array_equal(v2[5], v2[0])
    assert "split 1 bowtie vertex (1 copy added)" in rep.summary()


def test_orientation_majority_per_component():
    # two separate sheets: the first wound +z but for its face 0, the second all -z
    gv, gf = grid(2)
    f = np.concatenate([gf, gf[:, ::-1] + len(gv)])
    f[0] = f[0][::-1]  # the first face is the odd one out: the majority, not face 0, wins
    v = np.concatenate([gv, gv + [0, 0, 1]])
    v2, f2, rep = repair_mesh(v, f, "two")
    assert rep.flipped_faces == 1
    n = face_normals(v2, f2)
    assert np.allclose(n[:8], [0, 0, 1]) and np.allclose(n[8:], [0, 0, -1])


def test_moebius_strip_is_not_orientable():
    k = 12
    t = np.linspace(0, 2 * np.pi, k, endpoint=False)

    def side(s):  # one edge of the strip; after a full turn side(s) arrives where side(-s) began
        return np.stack([(1 + s * np.cos(t / 2)) * np.cos(t), (1 + s * np.cos(t / 2)) * np.sin(t),
                         s * np.sin(t / 2)], 1)

    v = np.concatenate([side(-0.2), side(0.2)])  # vertices i and i + k face each other
    f = []
    for i in range(k):
        a, c = i, i + k
        b, d = (i + 1, i + 1 + k) if i < k - 1 else (k, 0)  # the half twist swaps the sides
        f += [[a, b, d], [a, d, c]]
    with pytest.raises(MeshError, match=r"^moebius: .*not orientable"):
        repair_mesh(v, np.array(f), "moebius")
    # the same strip without the twist (an annulus) is fine
    ring = np.stack([np.cos(t), np.sin(t), np.zeros(k)], 1)
    v = np.concatenate([0.8 * ring, 1.2 * ring])
    f = [[i, (i + 1) % k, (i + 1) % k + k] for i in range(k)] + [[i, (i + 1) % k + k, i + k] for i in range(k)]
    _, _, rep = repair_mesh(v, np.array(f), "annulus")
    assert not rep.changed()


# ----------------------------------------------------------------------------
# units and up axis
# ----------------------------------------------------------------------------

def tetra():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])  # outward
    return v, f


def signed_volume(v, f):
    return np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6


def test_units_scale_to_metres(tmp_path):
    gv, gf = grid()
    p = write_obj(tmp_path / "cm.obj", gv * 100, gf)
    v, _, rep = read_mesh(p, units="cm")
    assert rep.scale == 0.01
    np.testing.assert_allclose(v, gv, rtol=0, atol=1e-15)
    assert "scaled by 0.01 to metres" in rep.summary() and not rep.changed()
    v, _, rep = read_mesh(p, units=0.5)
    np.testing.assert_allclose(v, gv * 50)
    assert read_mesh(p, units="mm")[2].scale == 0.001
    assert read_mesh(p, units="in")[2].scale == 0.0254
    # merge_tol is in metres after scaling: copies 0.5e-4 cm apart are merged
    v2 = np.concatenate([gv * 100, gv[[12]] * 100 + [0.5e-4, 0, 0]])
    f2 = gf.copy()
    k = np.flatnonzero((f2 == 12).any(axis=1))[0]
    f2[k][f2[k] == 12] = 25
    _, _, rep = read_mesh(write_obj(tmp_path / "cm2.obj", v2, f2), units="cm")
    assert rep.merged_vertices == 1


def test_up_z_is_a_proper_rotation(tmp_path):
    v, f = tetra()
    v = v + [1.0, 2.0, 3.0]
    p = write_obj(tmp_path / "t.obj", v, f)
    v2, f2, rep = read_mesh(p, up="z")
    assert rep.up == "z" and "rotated z-up to y-up" in rep.summary()
    np.testing.assert_array_equal(v2[0], [1.0, 3.0, -2.0])      # (x, y, z) -> (x, z, -y)
    np.testing.assert_array_equal(v2[3] - v2[0], [0, 1, 0])     # the +z edge now points +y
    np.testing.assert_array_equal(f2, f)
    r = rep.rotation
    assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1)
    np.testing.assert_allclose(face_normals(v2, f2), face_normals(v, f) @ r.T, atol=1e-12)
    assert signed_volume(v2, f2) > 0 and np.isclose(signed_volume(v2, f2), signed_volume(v, f))


@pytest.mark.parametrize("up", sorted(UP_ROTATIONS))
def test_every_up_axis_maps_to_plus_y(tmp_path, up):
    axis = np.zeros(3)
    axis["xyz".index(up[-1])] = -1.0 if up.startswith("-") else 1.0
    v = np.array([[0, 0, 0], [1, 1, 1], 2 * axis])
    f = np.array([[0, 1, 2]])
    given = up if up.startswith("-") else "+" + up.upper()
    v2, f2, rep = read_mesh(write_obj(tmp_path / "u.obj", v, f), up=given)
    assert rep.up == up
    np.testing.assert_array_equal(v2[2], [0, 2, 0])
    r = rep.rotation
    assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1)
    np.testing.assert_array_equal(v2, v @ r.T)
    np.testing.assert_allclose(face_normals(v2, f2), face_normals(v, f) @ r.T, atol=1e-12)
    if up[-1] != "z":
        np.testing.assert_array_equal(r[2], [0, 0, 1])  # the forward axis is left alone


def test_bad_units_and_up(tmp_path):
    gv, gf = grid(1)
    p = write_obj(tmp_path / "q.obj", gv, gf)
    for bad in ("furlong", -1.0, 0, float("nan"), True):
        with pytest.raises(SceneError, match=r"^garment\[0\]: units .* expected one of 'm', 'cm'"):
            read_mesh(p, units=bad, where="garment[0]")
    with pytest.raises(SceneError, match=rf"^{re.escape(str(p))}: up axis 'w'.*expected one of"):
        read_mesh(p, up="w")


# ----------------------------------------------------------------------------
# what cannot be repaired: errors name input indices
# ----------------------------------------------------------------------------

def test_nan_vertex_used_by_a_face(tmp_path):
    gv, gf = grid(2)
    gv[5, 1] = np.nan
    with pytest.raises(MeshError, match=r"q\.obj: vertex 5 has non-finite coordinates .* used by face \d+"):
        read_mesh(write_obj(tmp_path / "q.obj", gv, gf))


def test_non_manifold_edge_names_input_indices(tmp_path):
    # two stray vertices first, so input and output numbering differ; 3 fins on edge (2, 3)
    v = np.array([[9, 9, 9], [8, 8, 8], [0, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0], [-1, -1, 0]], float)
    f = np.array([[2, 3, 4], [3, 2, 5], [2, 3, 6]])
    with pytest.raises(MeshError, match=r"fins\.obj: edge between input vertices 2 and 3 is used "
                                        r"by 3 faces \(input faces \[0, 1, 2\]\).*expected at most 2"):
        read_mesh(write_obj(tmp_path / "fins.obj", v, f))


def test_non_manifold_edge_made_by_merging_says_so():
    gv, gf = grid(1)
    # three quads sharing the edge (0, 1), each panel with its own copy of that edge
    v = [gv]
    f = [gf]
    for z in (1.0, -1.0):
        w = gv.copy()
        w[2:, 1] = 0
        w[2:, 2] = z
        v.append(w)
        f.append(gf + 4 * len(f))
    with pytest.raises(MeshError, match=r"input vertices 0 and 1 is used by 3 faces .*after merging"):
        repair_mesh(np.concatenate(v), np.concatenate(f), "seam")


def test_nothing_left_and_bad_arrays():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    with pytest.raises(MeshError, match=r"^line: no faces left after dropping 1 degenerate"):
        repair_mesh(v, np.array([[0, 1, 2]]), "line")
    with pytest.raises(MeshError, match=r"^x: face 0 has vertex indices \[0, 1, 3\] out of range"):
        repair_mesh(v, np.array([[0, 1, 3]]), "x")
    with pytest.raises(MeshError, match=r"^x: faces have dtype float64"):
        repair_mesh(v, np.array([[0.0, 1, 2]]), "x")
    with pytest.raises(MeshError, match=r"^x: mesh has 0 faces"):
        repair_mesh(v, np.zeros((0, 3), int), "x")


# ----------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------

def test_missing_file_and_bad_suffix(tmp_path):
    missing = tmp_path / "nope.obj"
    m = re.escape(str(missing))
    with pytest.raises(SceneError, match=rf"^{m}: mesh file '{m}' does not exist"):
        read_mesh(missing)
    fbx = tmp_path / "shirt.fbx"
    fbx.write_text("x")
    with pytest.raises(SceneError, match=rf"^{re.escape(str(fbx))}: .*suffix '\.fbx'; expected one of \.obj, \.ply"):
        read_mesh(fbx)
    with pytest.raises(SceneError, match=r"^scene\.yaml garments\[1\]: mesh file"):
        read_mesh(missing, where="scene.yaml garments[1]")


def test_point_cloud_and_unreadable(tmp_path):
    pc = tmp_path / "pc.obj"
    pc.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshError, match=rf"^{re.escape(str(pc))}: .* contains 3 points but no triangles; expected a triangle mesh"):
        read_mesh(pc)
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"\x00\x01 not a ply \xff")
    with pytest.raises(SceneError, match=rf"^{re.escape(str(bad))}: cannot read .* as a \.ply mesh"):
        read_mesh(bad)


def test_obj_with_uv_seams_and_materials_keeps_file_numbering(tmp_path):
    # trimesh's default OBJ loading splits vertex 1 and 2 along the UV seam, drops the stray
    # vertex 3 and reorders the two material groups; pins by file index must still work
    text = ("mtllib missing.mtl\n"
            "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 7 7 7\nv 0 1 0\nv 2 0 0\n"
            "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0\nvt 0.5 1\n"
            "usemtl a\nf 1/1 2/2 3/3\nf 1/1 3/3 5/4\n"
            "usemtl b\nf 2/5 6/2 3/6\n")
    p = tmp_path / "seams.obj"
    p.write_text(text)
    v, f, rep = read_mesh(p)
    file_v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [7, 7, 7], [0, 1, 0], [2, 0, 0]], float)
    assert rep.n_input_vertices == 6 and rep.parts == 2
    assert rep.vertex_map[3] == -1 and rep.dropped_unreferenced_vertices == 1
    for i in (0, 1, 2, 4, 5):
        np.testing.assert_array_equal(v[rep.vertex_map[i]], file_v[i])
    assert rep.merged_vertices == 0 and len(v) == 5 and len(f) == 3
    assert canon(f) == canon(rep.vertex_map[[[0, 1, 2], [0, 2, 4], [1, 5, 2]]])


def test_stl_soup_and_glb_scene(tmp_path):
    gv, gf = grid()
    trimesh.Trimesh(gv, gf, process=False).export(tmp_path / "g.stl")
    v, f, rep = read_mesh(tmp_path / "g.stl")
    assert rep.n_input_vertices == 96 and rep.merged_vertices == 96 - 25
    assert len(v) == 25 and canon(f) == canon(rep.vertex_map[np.arange(96).reshape(-1, 3)])

    # two halves of the sheet as separate glTF meshes, the second placed by its node transform
    scene = trimesh.Scene()
    lower, upper = gf[gf.max(1) <= 14], gf[gf.min(1) >= 10]
    assert len(lower) + len(upper) == 32
    scene.add_geometry(trimesh.Trimesh(gv[:15], lower, process=False), geom_name="lower")
    shift = np.eye(4)
    shift[1, 3] = 0.2
    scene.add_geometry(trimesh.Trimesh(gv[10:] - [0, 0.2, 0], upper - 10, process=False),
                       geom_name="upper", transform=shift)
    scene.export(tmp_path / "g.glb")
    v, f, rep = read_mesh(tmp_path / "g.glb")
    assert rep.parts == 2 and "joined 2 meshes" in rep.summary()
    assert rep.merged_vertices == 5 and len(v) == 25 and len(f) == 32  # the shared row of 5
    assert np.allclose(np.sort(v, axis=0), np.sort(gv, axis=0), atol=1e-7)  # glb stores float32
    assert np.allclose(face_normals(v, f), [0, 0, 1])


def test_ply_and_off_keep_numbering(tmp_path):
    gv, gf = grid(2)
    v = np.concatenate([[[4.0, 4, 4]], gv])
    f = gf + 1
    for ext in ("ply", "off"):
        trimesh.Trimesh(v, f, process=False).export(tmp_path / f"m.{ext}")
        v2, f2, rep = read_mesh(tmp_path / f"m.{ext}")
        assert rep.vertex_map[0] == -1 and rep.dropped_unreferenced_vertices == 1
        np.testing.assert_array_equal(rep.vertex_map[1:], np.arange(9))
        np.testing.assert_array_equal(f2, gf)


def test_repair_speed_50k_faces():
    gv, gf = grid(158, h=0.005)
    soup_v = gv[gf].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    soup_f[::3] = soup_f[::3, ::-1]
    assert len(soup_f) == 49928
    t = time.perf_counter()
    v, f, rep = repair_mesh(soup_v, soup_f, "soup")
    dt = time.perf_counter() - t
    assert len(v) == len(gv) and rep.flipped_faces == len(soup_f[::3])
    assert dt < 2.0, dt
