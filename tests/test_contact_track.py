"""The per-step contact kernels (pica_ti/kernels/contact_track.py) against the numpy and scipy
code they replaced, kept here as the reference: proxy growth (cKDTree), whole-body vertex
normals (bincount), and the tracked contact set (gathers and einsums)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pica_ti.cloth.contacts import BodyContacts, ContactSettings
from pica_ti.cloth.energy import ContactSet
from pica_ti.kernels.contact_track import PointProximity, VertexNormals
from pica_ti.mesh.topology import vertex_normals


def reference_contacts(bc: BodyContacts, x, body_now, body_next, s: ContactSettings, free, track=True):
    """The numpy contact set of session 12's BodyContacts.contacts (without growth)."""
    bc.collider.update(body_now if track else body_next)
    q = bc.collider.query(x, s.radius)
    act = (q["face"] >= 0) & free
    tri = bc.faces[np.maximum(q["face"], 0)]
    p0 = np.einsum("nk,nkj->nj", q["bary"], body_now[tri])
    p1 = np.einsum("nk,nkj->nj", q["bary"], body_next[tri])
    if track:
        vn = vertex_normals(body_next, bc.all_faces)
        normal = np.einsum("nk,nkj->nj", q["bary"], vn[tri])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    else:
        normal = q["normal"]
    point = np.where(act[:, None], p1, 0.0)
    normal = np.where(act[:, None], normal, 0.0)
    motion = np.where(act[:, None], p1 - p0, 0.0)
    gap = np.einsum("ij,ij->i", x - point, normal)
    lam = np.where(act, 3.0 * s.kappa * np.maximum(s.eps - gap, 0.0) ** 2, 0.0)
    return ContactSet(point, normal, act, lam, motion)


@pytest.mark.parametrize("n,spread,reach", [(787, 1.0, 0.14), (5000, 0.6, 0.05), (300, 40.0, 0.01), (1, 1.0, 0.3)])
def test_point_proximity_matches_a_kd_tree(n, spread, reach):
    rng = np.random.default_rng(n)
    cloud = rng.uniform(0, spread, (n, 3))
    q = rng.uniform(-0.3 * spread, 1.3 * spread, (1500, 3))
    q[:50] = cloud[rng.integers(0, n, 50)] + rng.normal(0, reach, (50, 3))  # some near misses and hits
    want = np.isfinite(cKDTree(cloud).query(q, distance_upper_bound=reach)[0])
    got = PointProximity(reach).near(cloud, q)
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() or n == 1  # the comparison is not vacuous
    # a grid far larger than the cell budget (the third case: 40 m at 1 cm) grows its cells
    np.testing.assert_array_equal(PointProximity(reach, max_cells=64).near(cloud, q), want)


def test_vertex_normals_match_numpy(tiny_body):
    v, f = tiny_body
    rng = np.random.default_rng(1)
    moved = v + rng.normal(0, 0.002, v.shape)
    vn = VertexNormals(f, len(v))
    np.testing.assert_allclose(vn(moved), vertex_normals(moved, f), atol=1e-12)
    # a vertex no face uses gets a zero normal, as in numpy
    f2 = f[~(f == 0).any(1)]
    np.testing.assert_allclose(VertexNormals(f2, len(v))(moved), vertex_normals(moved, f2), atol=1e-12)
    assert not VertexNormals(f2, len(v))(moved)[0].any()


@pytest.fixture
def tiny_body(tiny_setup):
    _, frames = tiny_setup
    return frames[0].vertices, frames[0].faces


def test_contact_set_and_growth_match_the_numpy_code(tiny_setup):
    from pica_ti.cloth.classical import garment_solver_data

    model, frames = tiny_setup
    s, free = ContactSettings(), ~model.pinned
    _, bc = garment_solver_data(model, frames[0])
    rng = np.random.default_rng(2)
    for t in range(len(frames) - 1):
        b0, b1 = frames[t].vertices, frames[t + 1].vertices
        x = model.skinned(frames[t].transforms) + rng.normal(0, 0.01, (model.num_vertices, 3))
        for track in (True, False):
            got = bc.contacts(x, b0, b1, s, free, track=track, grow=False)
            want = reference_contacts(bc, x, b0, b1, s, free, track)
            np.testing.assert_array_equal(got.active, want.active)
            assert want.active.sum() > 10  # contacts exist to compare
            for k in ("point", "normal", "motion"):
                np.testing.assert_allclose(getattr(got, k), getattr(want, k), atol=1e-9, err_msg=k)
            np.testing.assert_allclose(got.lam, want.lam, rtol=1e-6, atol=1e-9)
    # growth: cloth pulled towards the uncovered body vertices adds exactly the faces the
    # kd-tree finds near them
    import copy

    proxied = copy.copy(model)
    proxied.body_proxy = np.flatnonzero(frames[0].vertices[frames[0].faces].mean(1)[:, 1] > 0.9)  # the torso up
    bc = BodyContacts(proxied, frames[0].faces, len(frames[0].vertices))
    x = model.skinned(frames[0].transforms)
    b = frames[0].vertices
    far = bc.uncovered
    assert len(far) > 100
    x = x.copy()
    x[: len(far) // 4] = b[far[: len(far) // 4]] + 0.05
    before = bc.in_proxy.copy()
    d, _ = cKDTree(x).query(b[far], distance_upper_bound=s.radius + bc.PROXY_GUARD)
    near = np.zeros(len(b), bool)
    near[far[np.isfinite(d)]] = True
    want = before | near[bc.all_faces].any(1)
    bc.grow(x, b, s.radius)
    assert want.sum() > before.sum()
    np.testing.assert_array_equal(bc.in_proxy, want)
