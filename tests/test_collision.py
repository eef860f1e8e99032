"""Tests of pica_ti.kernels.collision against independent numpy answers."""


import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from pica_ti import runtime  # noqa: E402
from pica_ti.errors import PicaError  # noqa: E402
from pica_ti.mesh.query import TriangleMeshQuery  # noqa: E402
from pica_ti.avatar import penalty as penalty_mod  # noqa: E402
from pica_ti.avatar.penalty import CollisionPenalty, collision_penalty  # noqa: E402
from pica_ti.kernels.collision import BodyCollider, collision_energy  # noqa: E402

pytestmark = pytest.mark.f64  # gradient and parity checks to 1e-10


def _f64() -> bool:
    return runtime.ensure().precision == "f64"


def _tol() -> float:
    """Distance tolerance in metres for the active precision."""
    return 1e-6 if _f64() else 1e-5


# ----------------------------------------------------------------------------------------
# meshes
# ----------------------------------------------------------------------------------------
def icosphere(subdiv: int, radius: float = 1.0):
    t = (1.0 + 5 ** 0.5) / 2.0
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
         (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
         (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = list(f)
    for _ in range(subdiv):
        cache = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    V = np.array(verts) * radius
    F = np.array(faces, np.int64)
    assert _signed_volume(V, F) > 0
    return V, F


def subdivided_cube(n: int, half: float):
    """Closed axis-aligned cube [-half, half]^3, each side an n x n grid of quads (2 tris each)."""
    verts, index, faces = [], {}, []

    def vid(p):
        key = tuple(np.round(np.asarray(p) / half * n).astype(int))
        if key not in index:
            index[key] = len(verts)
            verts.append(np.asarray(p, float))
        return index[key]

    g = np.linspace(-half, half, n + 1)
    for axis in range(3):
        for side in (-1.0, 1.0):
            u, w = [a for a in range(3) if a != axis]
            for i in range(n):
                for j in range(n):
                    quad = []
                    for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        p = np.zeros(3)
                        p[axis] = side * half
                        p[u], p[w] = g[i + di], g[j + dj]
                        quad.append(vid(p))
                    a, b, c, d = quad
                    faces += [(a, b, c), (a, c, d)]
    V, F = np.array(verts), np.array(faces, np.int64)
    # orient outward: each triangle's normal must point away from the centre
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flip = np.einsum("ij,ij->i", fn, V[F].mean(1)) < 0
    F[flip] = F[flip][:, ::-1]
    return V, F


def _signed_volume(V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


def perturbed_sphere(seed=0, subdiv=3, radius=0.3, amp=0.15):
    V, F = icosphere(subdiv, radius)
    rng = np.random.default_rng(seed)
    return V * (1.0 + amp * rng.uniform(-1, 1, (len(V), 1))), F


def thin_mesh(seed=1):
    """A thin closed slab: an ellipsoid 2 cm thick with random radial bumps."""
    V, F = icosphere(3, 1.0)
    rng = np.random.default_rng(seed)
    V = V * (1.0 + 0.1 * rng.uniform(-1, 1, (len(V), 1)))
    return V * np.array([0.3, 0.01, 0.2]), F


# ----------------------------------------------------------------------------------------
# independent references
# ----------------------------------------------------------------------------------------
def brute_force_distances(P, V, F, chunk=64):
    """(M,F) distances of points to every triangle: plane projection if it falls inside the
    triangle, else the nearest of the three edge segments (independent of Ericson's method)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    out = np.empty((len(P), len(F)))
    for s in range(0, len(P), chunk):
        p = P[s:s + chunk, None, :]
        # plane projection and inside test via signed sub-areas
        h = np.einsum("mfj,fj->mf", p - a, n) / nn
        q = p - h[..., None] * n
        inside = np.ones(h.shape, bool)
        for u, w in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("mfj,fj->mf", np.cross(w - u, q - u), n) >= 0
        dplane = np.abs(h) * np.sqrt(nn)
        dedge = np.full(h.shape, np.inf)
        for u, w in ((a, b), (b, c), (c, a)):
            e = w - u
            t = np.clip(np.einsum("mfj,fj->mf", p - u, e) / np.einsum("fj,fj->f", e, e), 0.0, 1.0)
            d = np.linalg.norm(p - (u + t[..., None] * e), axis=2)
            dedge = np.minimum(dedge, d)
        out[s:s + chunk] = np.where(inside, dplane, dedge)
    return out


def winding_number(P, V, F):
    """Generalised winding number (solid angles, van Oosterom & Strackee): 1 inside, 0 outside."""
    w = np.zeros(len(P))
    for s in range(0, len(P), 128):
        A = V[F[:, 0]][None] - P[s:s + 128, None]
        B = V[F[:, 1]][None] - P[s:s + 128, None]
        C = V[F[:, 2]][None] - P[s:s + 128, None]
        la, lb, lc = (np.linalg.norm(X, axis=2) for X in (A, B, C))
        num = np.einsum("mfj,mfj->mf", A, np.cross(B, C))
        den = (la * lb * lc + np.einsum("mfj,mfj->mf", A, B) * lc + np.einsum("mfj,mfj->mf", A, C) * lb
               + np.einsum("mfj,mfj->mf", B, C) * la)
        w[s:s + 128] = (2.0 * np.arctan2(num, den)).sum(1) / (4 * np.pi)
    return w


def query_points(V, F, seed, n_box=240):
    """Random points in and around the mesh, near vertices, edges and faces (both sides)."""
    rng = np.random.default_rng(seed)
    lo, hi = V.min(0), V.max(0)
    pad = 0.1 * (hi - lo).max()
    box = rng.uniform(lo - pad, hi + pad, (n_box, 3))
    near_v = V[rng.integers(0, len(V), 80)] + rng.normal(0, 1e-3, (80, 3))
    e = rng.integers(0, len(F), 80)
    k = rng.integers(0, 3, 80)
    mid = 0.5 * (V[F[e, k]] + V[F[e, (k + 1) % 3]])
    near_e = mid + rng.normal(0, 1e-3, (80, 3))
    f = rng.integers(0, len(F), 80)
    w = rng.dirichlet([2, 2, 2], 80)
    fp = np.einsum("ij,ijk->ik", w, V[F[f]])
    fn = np.cross(V[F[f, 1]] - V[F[f, 0]], V[F[f, 2]] - V[F[f, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    near_f = fp + fn * rng.uniform(-0.02, 0.02, (80, 1))
    on_v = V[rng.integers(0, len(V), 10)]
    return np.concatenate([box, near_v, near_e, near_f, on_v])


MESHES = {"perturbed_sphere": perturbed_sphere, "thin": thin_mesh}


@pytest.fixture(scope="module", params=sorted(MESHES))
def mesh_case(request):
    V, F = MESHES[request.param]()
    P = query_points(V, F, seed=7)
    D = brute_force_distances(P, V, F)
    return request.param, V, F, P, D


# ----------------------------------------------------------------------------------------
# nearest point
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("cell_size", [None, 0.004, 0.5])
@pytest.mark.parametrize("radius", [0.05, 0.2, 5.0])
def test_nearest_point_matches_brute_force(mesh_case, cell_size, radius):
    name, V, F, P, D = mesh_case
    tol = _tol()
    col = BodyCollider(F, len(V), cell_size=cell_size)
    col.update(V)
    res = col.query(P, radius)
    order = np.argsort(D, axis=1)
    best = D[np.arange(len(P)), order[:, 0]]
    second = D[np.arange(len(P)), order[:, 1]]
    # face -1 exactly where the true distance exceeds the radius
    clear = np.abs(best - radius) > tol
    assert np.array_equal((res["face"] >= 0)[clear], (best <= radius)[clear]), name
    found = res["face"] >= 0
    assert np.all(np.isinf(res["distance"][~found])) and np.all(np.isnan(res["point"][~found]))
    assert np.allclose(res["distance"][found], best[found], atol=tol, rtol=0)
    unique = found & (second - best > 1e-4)
    assert unique.sum() > 50
    assert np.array_equal(res["face"][unique], order[unique, 0])
    # point, barycentrics and distance are consistent
    fb = res["face"][found]
    q = np.einsum("ij,ijk->ik", res["bary"][found].astype(float), V[F[fb]])
    assert np.allclose(q, res["point"][found], atol=tol)
    assert np.allclose(np.linalg.norm(P[found] - q, axis=1), res["distance"][found], atol=tol)
    assert np.all(res["bary"][found] >= -1e-6) and np.allclose(res["bary"][found].sum(1), 1.0, atol=1e-5)
    assert np.allclose(np.abs(res["signed"][found]), res["distance"][found], atol=tol)


@pytest.mark.parametrize("cell_size", [None, 0.004])
def test_serial_and_parallel_grid_builds_answer_alike(monkeypatch, cell_size):
    """The one-launch serial build (small bodies) and the parallel passes (large ones) give
    the same answers, both exact against brute force; 4 mm cells on a 0.3 m sphere overflow
    the initial entry list, so both paths also grow it."""
    from pica_ti.kernels import collision as C

    V, F = perturbed_sphere(seed=6)
    P = query_points(V, F, seed=8)
    best = brute_force_distances(P, V, F).min(1)
    out = {}
    for name, limit in (("serial", 10 ** 9), ("parallel", 0)):
        monkeypatch.setattr(C, "SERIAL_BUILD_MAX_FACES", limit)
        col = BodyCollider(F, len(V), cell_size=cell_size)
        cap = col.entries_capacity
        col.update(V)
        if cell_size is not None:
            assert col.entries_capacity > cap, name  # the growth path ran
        out[name] = col.query(P, 0.2)
        found = out[name]["face"] >= 0
        assert 50 < found.sum() < len(P)  # some points lie beyond the radius
        np.testing.assert_allclose(out[name]["distance"][found], best[found], atol=_tol(), rtol=0)
        clear = np.abs(best - 0.2) > _tol()  # face -1 exactly where the true distance exceeds the radius
        assert np.array_equal(found[clear], (best <= 0.2)[clear]), name
    for k in out["serial"]:
        np.testing.assert_array_equal(out["serial"][k], out["parallel"][k], err_msg=k)


def test_nearest_point_matches_triangle_mesh_query():
    V, F = perturbed_sphere(seed=3)
    far = np.random.default_rng(1).normal(size=(40, 3))
    P = np.concatenate([query_points(V, F, seed=11), far / np.linalg.norm(far, axis=1, keepdims=True) * 3.0])
    ref = TriangleMeshQuery(V, F).closest(P)
    col = BodyCollider(F, len(V))
    col.update(V)
    res = col.query(P, 10.0)
    assert np.all(res["face"] >= 0)
    assert np.allclose(res["distance"], ref["distance"], atol=_tol(), rtol=0)
    assert np.allclose(res["point"], ref["point"], atol=10 * _tol())


def test_update_follows_a_moving_body():
    V, F = perturbed_sphere(seed=4)
    P = query_points(V, F, seed=5)
    col = BodyCollider(F, len(V))
    col.update(V)
    r0 = col.query(P, 0.1)
    th = 0.7
    R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    t = np.array([0.4, -1.2, 0.25])
    col.update(torch.from_numpy(V @ R.T + t))  # torch input, moved and turned
    r1 = col.query(P @ R.T + t, 0.1)
    f = r0["face"] >= 0
    assert np.array_equal(f, r1["face"] >= 0)
    assert np.allclose(r0["distance"][f], r1["distance"][f], atol=_tol())
    assert np.allclose(r0["signed"][f], r1["signed"][f], atol=_tol())
    assert np.allclose(r0["normal"][f] @ R.T, r1["normal"][f], atol=1e-4)


def test_an_update_to_the_same_vertices_keeps_the_grid_and_a_new_one_rebuilds():
    # a step starts on the body the previous step ended on: that update is skipped, and only
    # that one (the moved body after it must still be rebuilt, also when the array the
    # caller passed was changed in place)
    V, F = perturbed_sphere(seed=4)
    P = query_points(V, F, seed=5)
    col = BodyCollider(F, len(V))
    W = V.copy()
    col.update(W)
    col.update(V.copy())
    assert col.builds == 1
    W += np.array([0.05, -0.02, 0.03])  # in place: the collider kept its own copy
    col.update(W)
    assert col.builds == 2
    fresh = BodyCollider(F, len(V))
    fresh.update(W)
    a, b = col.query(P, 0.1), fresh.query(P, 0.1)
    assert np.array_equal(a["face"], b["face"]) and (a["face"] >= 0).any()
    assert np.array_equal(a["point"], b["point"], equal_nan=True)


def test_query_grows_buffers_and_handles_empty():
    V, F = icosphere(2, 0.3)
    col = BodyCollider(F, len(V))
    col.update(V)
    empty = col.query(np.zeros((0, 3)), 0.05)
    assert empty["face"].shape == (0,) and empty["point"].shape == (0, 3)
    rng = np.random.default_rng(0)
    for n in (3, 1000, 10):
        P = rng.normal(size=(n, 3)) * 0.3
        res = col.query(P, 0.5)
        D = brute_force_distances(P, V, F).min(1)
        assert res["face"].shape == (n,)
        ok = D < 0.5 - 1e-4
        assert np.allclose(res["distance"][ok], D[ok], atol=_tol())


# ----------------------------------------------------------------------------------------
# signed distance and normals
# ----------------------------------------------------------------------------------------
def test_signed_distance_icosphere():
    R = 0.3
    V, F = icosphere(3, R)
    rng = np.random.default_rng(2)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.5 * R, 1.5 * R, (2000, 1))
    P = d * r
    P = P[np.abs(r[:, 0] - R) > 0.005]
    col = BodyCollider(F, len(V))
    col.update(V)
    res = col.query(P, 1.0)
    inside = np.linalg.norm(P, axis=1) < R
    assert np.all((res["signed"] < 0) == inside)
    assert np.allclose(np.abs(res["signed"]), res["distance"], atol=_tol())


@pytest.mark.parametrize("name", sorted(MESHES))
def test_signed_distance_matches_winding_number(name):
    """Sign from the pseudo-normals vs an independent inside test, including points whose
    nearest feature is a vertex or an edge."""
    V, F = MESHES[name]()
    P = query_points(V, F, seed=21)
    D = brute_force_distances(P, V, F).min(1)
    keep = D > 2e-4
    P = P[keep]
    col = BodyCollider(F, len(V))
    col.update(V)
    res = col.query(P, 10.0)
    inside = winding_number(P, V, F) > 0.5
    assert inside.sum() > 30 and (~inside).sum() > 30
    assert np.array_equal(res["signed"] < 0, inside)
    # and agrees with the numpy reference implementation's signed distance
    sd, _ = TriangleMeshQuery(V, F).signed_distance(P)
    assert np.allclose(res["signed"], sd, atol=_tol())


def test_interpolated_normals_are_radial_on_icosphere():
    R = 0.3
    V, F = icosphere(3, R)
    rng = np.random.default_rng(3)
    d = rng.normal(size=(1000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = d * rng.uniform(0.8 * R, 1.2 * R, (1000, 1))
    col = BodyCollider(F, len(V))
    col.update(V)
    res = col.query(P, 1.0)
    n = res["normal"].astype(float)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    radial = res["point"] / np.linalg.norm(res["point"], axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n, radial), -1, 1)))
    assert ang.max() < 5.0


# ----------------------------------------------------------------------------------------
# push out
# ----------------------------------------------------------------------------------------
def test_push_out():
    V, F = perturbed_sphere(seed=6)
    rng = np.random.default_rng(8)
    f = rng.integers(0, len(F), 600)
    w = rng.dirichlet([1, 1, 1], 600)
    sp = np.einsum("ij,ijk->ik", w, V[F[f]])
    fn = np.cross(V[F[f, 1]] - V[F[f, 0]], V[F[f, 2]] - V[F[f, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    off = np.concatenate([rng.uniform(-0.03, 0.0, 300), rng.uniform(0.0, 0.005, 200), rng.uniform(0.01, 0.04, 100)])
    P = sp + fn * off[:, None]
    far = rng.normal(size=(50, 3))
    far = far / np.linalg.norm(far, axis=1, keepdims=True) * 0.8
    P = np.concatenate([P, far])
    eps, radius = 0.005, 0.05
    col = BodyCollider(F, len(V))
    col.update(V)
    before = col.query(P, radius)
    X = col.push_out(P, eps, radius)
    assert X.shape == P.shape
    sd, _ = TriangleMeshQuery(V, F).signed_distance(X)
    within = before["face"] >= 0
    assert within[:600].all()
    assert np.all(sd[within] >= eps * 0.999)
    untouched = ~within | (before["signed"] >= eps)
    assert np.array_equal(X[untouched], P.astype(X.dtype)[untouched])
    assert not within[600:].any()
    # moved points went to nearest point + eps * normal wherever one pass was enough
    moved = within & (before["signed"] < eps)
    assert moved.sum() > 300


# ----------------------------------------------------------------------------------------
# collision energy
# ----------------------------------------------------------------------------------------
def _energy_np(x, p, n, eps, kappa):
    act = np.isfinite(p).all(1)
    gap = np.zeros(len(x))
    gap[act] = eps - np.einsum("ij,ij->i", x[act] - p[act], n[act])
    gap = np.maximum(gap, 0.0) * act
    return kappa * (gap ** 3).sum(), -3 * kappa * (gap ** 2)[:, None] * n * act[:, None]


def test_collision_energy_matches_numpy_and_finite_differences():
    rng = np.random.default_rng(9)
    N, eps, kappa = 200, 0.01, 1e3
    p = rng.uniform(-0.5, 0.5, (N, 3))
    n = rng.normal(size=(N, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # gaps either clearly active (0.003..0.02) or clearly inactive (<= -0.003)
    gap = np.where(rng.random(N) < 0.6, rng.uniform(0.003, 0.02, N), rng.uniform(-0.05, -0.003, N))
    tangent = np.cross(n, rng.normal(size=(N, 3)))
    x = p + (eps - gap)[:, None] * n + 0.01 * tangent
    p[::17] = np.nan  # inactive contacts
    dt = runtime.ensure().numpy_dtype
    x, p, n = x.astype(dt).astype(float), p.astype(dt).astype(float), n.astype(dt).astype(float)
    E, G = collision_energy(x, p, n, eps, kappa)
    E_ref, G_ref = _energy_np(x, p, n, eps, kappa)
    rtol = 1e-10 if _f64() else 1e-5
    assert E == pytest.approx(E_ref, rel=rtol)
    assert np.allclose(G, G_ref, rtol=rtol, atol=1e-12)
    # central finite differences of the kernel's own energy
    h = 1e-6 if _f64() else 1e-4
    fd_tol = 1e-6 if _f64() else 2e-3
    rows = np.flatnonzero(np.isfinite(p).all(1))[:12]
    for i in rows:
        for j in range(3):
            xp, xm = x.copy(), x.copy()
            xp[i, j] = float(dt(x[i, j] + h))
            xm[i, j] = float(dt(x[i, j] - h))
            fd = (collision_energy(xp, p, n, eps, kappa)[0] - collision_energy(xm, p, n, eps, kappa)[0]) \
                / (xp[i, j] - xm[i, j])
            assert fd == pytest.approx(G[i, j], rel=fd_tol, abs=1e-9)
    # outside eps: zero energy and gradient; inside: positive
    act = np.isfinite(p).all(1)
    outside = act & (gap < 0)
    E_out, G_out = collision_energy(x[outside], p[outside], n[outside], eps, kappa)
    assert E_out == 0.0 and np.all(G_out == 0)
    inside = act & (gap > 0)
    E_in, _ = collision_energy(x[inside], p[inside], n[inside], eps, kappa)
    assert E_in > 0
    assert collision_energy(x[~act], p[~act], n[~act], eps, kappa)[0] == 0.0


def test_collision_energy_on_query_results():
    """Query rows with no face (point = NaN) are inactive contacts."""
    V, F = perturbed_sphere(seed=10)
    P = query_points(V, F, seed=12)
    col = BodyCollider(F, len(V))
    col.update(V)
    res = col.query(P, 0.05)
    E, G = collision_energy(P, res["point"], res["normal"], 0.01, 2.0)
    E_ref, G_ref = _energy_np(P, res["point"].astype(float), res["normal"].astype(float), 0.01, 2.0)
    assert (res["face"] < 0).any()
    assert E == pytest.approx(E_ref, rel=1e-5)
    assert np.allclose(G, G_ref, atol=1e-6)


# ----------------------------------------------------------------------------------------
# torch
# ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cube_case():
    half = 0.1
    V, F = subdivided_cube(4, half)
    rng = np.random.default_rng(13)
    pts = []
    # points above (and slightly inside) the flat centre of the +y, -x and +z sides,
    # projected well inside single triangles
    for axis, side in ((1, 1.0), (0, -1.0), (2, 1.0)):
        u, w = [a for a in range(3) if a != axis]
        for _ in range(6):
            while True:
                a, b = rng.uniform(-0.045, 0.045, 2)
                fa, fb = (a / 0.05) % 1.0, (b / 0.05) % 1.0
                if min(fa, fb, 1 - fa, 1 - fb) > 0.1 and abs(fa - fb) > 0.1:
                    break
            p = np.zeros(3)
            p[u], p[w] = a, b
            p[axis] = side * (half + rng.uniform(-0.001, 0.0012))
            pts.append(p)
    return V, F, np.array(pts)


def _cube_reference(V, F, X, eps, kappa):
    half = 0.1
    axis = np.argmax(np.abs(X), axis=1)
    d = np.abs(X[np.arange(len(X)), axis]) - half
    gap = np.maximum(eps - d, 0.0)
    return kappa * (gap ** 3).sum(), gap


@pytest.mark.parametrize("mean", [True, False])
def test_collision_penalty_value_and_mean(cube_case, mean):
    V, F, X = cube_case
    eps, kappa = 0.002, 1e5
    col = BodyCollider(F, len(V))
    x = torch.tensor(X, dtype=torch.float64)
    v = torch.tensor(V, dtype=torch.float64)
    E = CollisionPenalty.apply(x, v, col, eps, kappa, 0.05, mean)
    E_ref, gap = _cube_reference(V, F, X, eps, kappa)
    assert np.all(gap > 3e-4)
    expect = E_ref / len(X) if mean else E_ref
    assert float(E) == pytest.approx(expect, rel=1e-4)


def test_collision_penalty_gradcheck(cube_case):
    V, F, X = cube_case
    eps, kappa, radius = 0.002, 1e5, 0.05
    col = BodyCollider(F, len(V))
    x = torch.tensor(X, dtype=torch.float64, requires_grad=True)
    v = torch.tensor(V, dtype=torch.float64, requires_grad=True)
    kw = {} if _f64() else {"atol": 1e-3, "rtol": 1e-2}
    for mean in (False, True):
        assert torch.autograd.gradcheck(
            lambda a, b: CollisionPenalty.apply(a, b, col, eps, kappa, radius, mean), (x, v), eps=1e-6, **kw)


def test_collision_penalty_wrapper_caches_and_backprops(cube_case):
    V, F, X = cube_case
    eps, kappa = 0.002, 1e5
    x = torch.tensor(X, dtype=torch.float64, requires_grad=True)
    v = torch.tensor(V, dtype=torch.float64, requires_grad=True)
    E = collision_penalty(x, v, torch.from_numpy(F), eps=eps, kappa=kappa, radius=0.05, mean=True)
    cached = dict(penalty_mod.COLLIDER_CACHE)
    E.backward()
    E2 = collision_penalty(x.detach(), v.detach(), F, eps=eps, kappa=kappa, radius=0.05, mean=True)
    assert dict(penalty_mod.COLLIDER_CACHE) == cached  # same collider reused for the same faces
    assert float(E2) == pytest.approx(float(E.detach()), rel=1e-12)
    _, gap = _cube_reference(V, F, X, eps, kappa)
    axis = np.argmax(np.abs(X), axis=1)
    normal = np.zeros_like(X)
    normal[np.arange(len(X)), axis] = np.sign(X[np.arange(len(X)), axis])
    gx = -3 * kappa * gap[:, None] ** 2 * normal / len(X)
    assert np.allclose(x.grad.numpy(), gx, rtol=1e-4, atol=1e-8)
    # the body gradient balances the cloth gradient (translation invariance)
    assert np.allclose(v.grad.numpy().sum(0), -gx.sum(0), rtol=1e-4, atol=1e-8)
    # no contact: zero loss, zero gradients
    far = torch.tensor(X * 3.0, requires_grad=True)
    E3 = collision_penalty(far, v.detach(), F, eps=eps, kappa=kappa)
    E3.backward()
    assert float(E3) == 0.0 and torch.all(far.grad == 0)


# ----------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------
def test_bad_inputs_raise_pica_error():
    V, F = icosphere(1, 0.3)
    with pytest.raises(PicaError, match="faces"):
        BodyCollider(F.astype(float), len(V))
    with pytest.raises(PicaError, match="faces"):
        BodyCollider(F[:, :2], len(V))
    bad = F.copy()
    bad[3, 1] = len(V)
    with pytest.raises(PicaError, match="faces: face 3"):
        BodyCollider(bad, len(V))
    with pytest.raises(PicaError, match="num_vertices"):
        BodyCollider(F, 0)
    with pytest.raises(PicaError, match="cell_size"):
        BodyCollider(F, len(V), cell_size=-1.0)
    col = BodyCollider(F, len(V))
    with pytest.raises(PicaError, match="update"):
        col.query(V, 0.05)
    with pytest.raises(PicaError, match="vertices"):
        col.update(V[:-1])
    Vn = V.copy()
    Vn[5, 2] = np.nan
    with pytest.raises(PicaError, match="vertices: row 5"):
        col.update(Vn)
    col.update(V)
    with pytest.raises(PicaError, match="radius"):
        col.query(V, 0.0)
    with pytest.raises(PicaError, match="radius"):
        col.query(V, float("nan"))
    Pi = V.copy()
    Pi[2, 0] = np.inf
    with pytest.raises(PicaError, match="points: row 2"):
        col.query(Pi, 0.05)
    with pytest.raises(PicaError, match="points"):
        col.query(V.reshape(-1), 0.05)
    with pytest.raises(PicaError, match="points"):
        col.query(V.astype(complex), 0.05)
    with pytest.raises(PicaError, match="eps"):
        col.push_out(V, -0.001, 0.05)
    with pytest.raises(PicaError, match="eps"):
        col.push_out(V, 0.1, 0.05)
    x = np.zeros((4, 3))
    with pytest.raises(PicaError, match="p"):
        collision_energy(x, np.zeros((3, 3)), np.zeros((4, 3)), 0.01, 1.0)
    with pytest.raises(PicaError, match="eps"):
        collision_energy(x, x, x, -0.01, 1.0)
    xn = x.copy()
    xn[1, 1] = np.nan
    with pytest.raises(PicaError, match="x: row 1"):
        collision_energy(xn, x, x, 0.01, 1.0)
    nn = x.copy()
    nn[2] = np.nan
    with pytest.raises(PicaError, match=r"n: row 2"):
        collision_energy(x, x, nn, 0.01, 1.0)
    cx = torch.zeros(4, 3, dtype=torch.float64)
    bv = torch.tensor(V)
    with pytest.raises(PicaError, match="cloth_x"):
        collision_penalty(torch.zeros(4, 3, dtype=torch.int64), bv, F)
    with pytest.raises(PicaError, match="body_v"):
        collision_penalty(cx, bv[:, :2], F)
    with pytest.raises(PicaError, match="faces"):
        collision_penalty(cx, bv, bad)
    with pytest.raises(PicaError, match="eps"):
        collision_penalty(cx, bv, F, eps=-1.0)
    with pytest.raises(PicaError, match="radius"):
        collision_penalty(cx, bv, F, radius=0.0)
    with pytest.raises(PicaError, match="body_v"):
        CollisionPenalty.apply(cx, bv[:-1], col, 0.002, 1.0, 0.05, True)


def test_face_subset_of_a_larger_vertex_array():
    """A collider over part of the body's faces (a proxy), indexing the full vertex array."""
    V, F = perturbed_sphere(seed=14)
    keep = np.flatnonzero(V[F].mean(1)[:, 1] > 0.05)  # an open cap of the sphere
    sub = F[keep]
    extra = np.random.default_rng(0).uniform(-5, 5, (30, 3))  # vertices no face uses
    Vall = np.concatenate([V, extra])
    col = BodyCollider(sub, len(Vall))
    col.update(Vall)
    P = query_points(V, sub, seed=15)
    res = col.query(P, 0.08)
    D = brute_force_distances(P, V, sub).min(1)
    ok = np.abs(D - 0.08) > _tol()
    assert np.array_equal((res["face"] >= 0)[ok], (D <= 0.08)[ok])
    f = res["face"] >= 0
    assert np.allclose(res["distance"][f], D[f], atol=_tol())
    assert col._grid[0].min() > -1.0  # the grid covers the used vertices only


def test_body_signed_distance_follows_the_body_and_matches_the_numpy_query():
    """The rollouts' penetration metric (sim.metrics.BodySignedDistance, the Taichi grid,
    refitted per frame) against the scipy/numpy TriangleMeshQuery it replaced: the same
    signed distances on a moving body, points deep inside included; beyond REACH, outside."""
    from pica_ti.sim.metrics import BodySignedDistance, frame_metrics

    V, F = perturbed_sphere(seed=3)
    sdf = BodySignedDistance(F, len(V))
    rng = np.random.default_rng(0)
    for shift in ((0.0, 0.0, 0.0), (0.05, -0.02, 0.1)):
        Vt = V + np.array(shift)
        P = Vt.mean(0) + rng.uniform(-0.5, 0.5, (400, 3))  # inside (to the centre) and outside
        ref, _ = TriangleMeshQuery(Vt, F).signed_distance(P)
        got = sdf(Vt, P)
        assert (ref < 0).sum() > 20 and ref.min() < -0.1  # deep points are tested
        assert np.array_equal(got < 0, ref < 0)
        np.testing.assert_allclose(got, ref, atol=_tol())
        m_ref = frame_metrics(P, P, 0.1, np.array([[0, 1]]), np.array([1.0]), Vt, F)
        m_got = frame_metrics(P, P, 0.1, np.array([[0, 1]]), np.array([1.0]), Vt, F, sdf)
        assert m_got["penetration_fraction"] == m_ref["penetration_fraction"] > 0
        assert m_got["penetration_depth_max"] == pytest.approx(m_ref["penetration_depth_max"], abs=_tol())
    far = sdf(V, np.array([[5.0, 0.0, 0.0]]))
    assert far[0] == np.inf
