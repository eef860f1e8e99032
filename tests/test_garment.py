import numpy as np
import pytest
import trimesh

from pica_ti.mesh import topology as mesh_ops
from pica_ti.errors import MeshError, SceneError
from pica_ti.cloth.garment import MIN_CLEARANCE, TEMPLATES, load_garment_mesh, make_template, transfer_weights
from pica_ti.mesh.query import TriangleMeshQuery

# boundary loops each template must have: skirt/dress waist+hem; pants waist+2 ankles;
# t-shirt collar+hem+2 sleeves
LOOPS = {"skirt": 2, "dress": 2, "pants": 3, "tshirt": 4}


@pytest.fixture(scope="module")
def garments(body):
    return {t: make_template(t, body) for t in TEMPLATES}


@pytest.mark.parametrize("template", TEMPLATES)
def test_template_is_clean_manifold_with_even_edges(garments, template):
    g = garments[template]
    mesh_ops.validate_mesh(g.rest_vertices, g.faces, where=template)
    assert len(mesh_ops.boundary_loops(g.faces)) == LOOPS[template]
    e = mesh_ops.edge_lengths(g.rest_vertices, g.faces)
    L = g.edge_length
    assert abs(np.median(e) / L - 1) < 0.15
    assert ((e > 0.5 * L) & (e < 1.6 * L)).mean() > 0.95
    assert mesh_ops.aspect_ratios(g.rest_vertices, g.faces).max() < 6
    # independent check of manifoldness and orientation with trimesh
    tm = trimesh.Trimesh(g.rest_vertices, g.faces, process=False)
    assert tm.is_winding_consistent


@pytest.mark.parametrize("template", TEMPLATES)
def test_template_clears_the_body_and_pins_the_top(garments, body, template):
    g = garments[template]
    q = TriangleMeshQuery(body.rest_vertices.numpy(), body.faces.numpy())
    sd, _ = q.signed_distance(g.rest_vertices)
    assert sd.min() >= MIN_CLEARANCE * 0.99
    # pins are exactly the highest boundary loop (waistband or collar)
    loops = mesh_ops.boundary_loops(g.faces)
    top = max(loops, key=lambda L: g.rest_vertices[L, 1].mean())
    assert set(g.pinned.tolist()) == set(top.tolist())
    # outward orientation: face normals point away from the nearest body point
    c = g.rest_vertices[g.faces].mean(1)
    _, res = q.signed_distance(c)
    away = c - res["point"]
    n = mesh_ops.face_normals(g.rest_vertices, g.faces)
    assert (np.einsum("ij,ij->i", n, away) > 0).mean() > 0.9


def test_weight_transfer_matches_nearest_body_point(body):
    # a point right on a body vertex inherits exactly that vertex's weights
    v = body.rest_vertices.numpy().astype(np.float64)
    w = transfer_weights(v[[10, 200, 800]], body)
    assert np.allclose(w, body.weights.numpy()[[10, 200, 800]], atol=1e-6)
    assert np.allclose(w.sum(1), 1, atol=1e-6)


def test_skirt_follows_its_parameters(body):
    short = make_template("skirt", body, {"length": 0.3, "edge_length": 0.04})
    long = make_template("skirt", body, {"length": 0.6, "edge_length": 0.04})
    ext = lambda g: g.rest_vertices[:, 1].max() - g.rest_vertices[:, 1].min()
    assert abs(ext(short) - 0.3) < 0.04 and abs(ext(long) - 0.6) < 0.04
    assert np.median(mesh_ops.edge_lengths(long.rest_vertices, long.faces)) == pytest.approx(0.04, rel=0.15)


def _write_obj(path, v, f):
    trimesh.Trimesh(v, f, process=False).export(path)


def test_garment_mesh_file_stands_in(body, tmp_path, garments):
    g = garments["skirt"]
    p = tmp_path / "skirt.obj"
    _write_obj(p, g.rest_vertices, g.faces)
    g2 = load_garment_mesh(p, body, pins="top")
    assert np.allclose(g2.rest_vertices, g.rest_vertices, atol=1e-6)
    assert set(g2.pinned.tolist()) == set(g.pinned.tolist())
    g3 = load_garment_mesh(p, body, pins=[0, 1, 2])
    assert g3.pinned.tolist() == [0, 1, 2]
    with pytest.raises(SceneError, match=r"pins\[1\] = 99999"):
        load_garment_mesh(p, body, pins=[0, 99999])


def test_bad_garment_meshes(body, tmp_path):
    v = np.array([[0, 1, 0], [1, 1, 0], [0, 1, 1], [1, 1, 1], [0.5, 1, 0.5]], float)
    # NaN coordinate
    f = np.array([[0, 1, 2], [1, 3, 2]])
    vn = v.copy()
    vn[2, 0] = np.nan
    p = tmp_path / "nan.obj"
    p.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in vn) + "".join(f"f {a+1} {b+1} {c+1}\n" for a, b, c in f))
    with pytest.raises(MeshError, match="nan.obj.*vertex 2"):
        load_garment_mesh(p, body, pins="top")
    # a zero-area face is repaired (dropped) and reported, not refused (a sheet beside the body)
    p = tmp_path / "zero.obj"
    _write_obj(p, v + [2.0, 0, 0], np.array([[0, 1, 2], [0, 4, 3]]))  # 0, 4, 3 are collinear
    g = load_garment_mesh(p, body, pins="top")
    assert len(g.faces) == 1 and g.repair.dropped_degenerate_faces == 1
    assert "1 zero-area" in g.repair.summary() or "degenerate" in g.repair.summary()
    # non-manifold: an edge shared by three faces
    v3 = np.vstack([v, [[0.5, 2.0, 0.0]]])
    p = tmp_path / "nonmanifold.obj"
    _write_obj(p, v3, np.array([[0, 1, 2], [1, 0, 4], [0, 1, 5]]))
    with pytest.raises(MeshError, match="nonmanifold.obj.*edge"):
        load_garment_mesh(p, body, pins="top")
    with pytest.raises(SceneError, match="does not exist"):
        load_garment_mesh(tmp_path / "none.obj", body, pins="top")


def test_bad_template_parameters(body):
    with pytest.raises(SceneError, match="unknown garment template 'cape'"):
        make_template("cape", body)
    with pytest.raises(SceneError, match="params.flare"):
        make_template("skirt", body, {"flare": -1})
    with pytest.raises(SceneError, match="unknown key 'colour'"):
        make_template("skirt", body, {"colour": 1})


def test_cut_garment_starting_inside_is_pushed_out(body):
    # ease -5 mm: the pants are cut 5 mm inside the skin, then pushed out before simulation
    g = make_template("pants", body, {"ease": -0.005})
    q = TriangleMeshQuery(body.rest_vertices.numpy(), body.faces.numpy())
    sd, _ = q.signed_distance(g.rest_vertices)
    assert sd.min() >= MIN_CLEARANCE * 0.99
    mesh_ops.validate_mesh(g.rest_vertices, g.faces, where="pants inside")
    with pytest.raises(SceneError, match=r"params.ease: expected a number in \[-0.02, 0.1\]"):
        make_template("pants", body, {"ease": -0.05})
