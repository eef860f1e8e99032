"""The Newton side-by-side builds the same cloth in Newton as pica_ti's ClothModel (optional:
skipped without the ``newton`` package, the ``bench`` extra)."""
import numpy as np
import pytest

pytest.importorskip("newton")

from pica_ti.bench.newton import body_free, build_newton_model, newton_arrays  # noqa: E402
from pica_ti.cloth.model import ClothModel  # noqa: E402
from pica_ti.cloth.material import Material  # noqa: E402


def _sheet(n=5, h=0.05):
    """A small n x n grid sheet (two triangles per cell), pinned along its top row."""
    ij = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    rest = np.c_[ij[:, 0] * h, 1.0 - ij[:, 1] * h * 0.9, 0.01 * np.sin(ij[:, 0])]
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            faces += [(a, b, c), (a, c, d)]
    pinned = [i * n for i in range(n)]
    mat = Material(density=0.3, stretch=70.0, shear=12.0, bending=3e-6, damping=0.01)
    return body_free(ClothModel.from_mesh("sheet", rest, np.array(faces), pinned, material=mat))


@pytest.mark.parametrize("solver", ["vbd", "xpbd"])
def test_newton_model_matches_cloth_model(solver):
    m = _sheet()
    M = build_newton_model(m, solver)
    a = newton_arrays(m, solver)
    # particles: rest positions, masses from the areal density, pins kinematic (inverse mass 0)
    np.testing.assert_allclose(M.particle_q.numpy(), m.rest, atol=1e-6)
    mass = M.particle_mass.numpy()
    inv = M.particle_inv_mass.numpy()
    free = ~m.pinned
    np.testing.assert_allclose(mass[free], m.masses()[free], rtol=1e-6)
    assert np.all(mass[m.pinned] == 0) and np.all(inv[m.pinned] == 0)
    np.testing.assert_allclose(inv[free], 1 / m.masses()[free], rtol=1e-5)
    assert abs(mass.sum() - m.masses()[free].sum()) < 1e-6
    # springs: the stretch edges then the shear pairs, with pica_ti's rest lengths and stiffness
    E, S = len(m.edges), len(m.shear)
    assert M.spring_count == E + S
    idx = M.spring_indices.numpy().reshape(-1, 2)
    np.testing.assert_array_equal(idx[:E], m.edges)
    np.testing.assert_array_equal(idx[E:], m.shear)
    np.testing.assert_allclose(M.spring_rest_length.numpy(), np.r_[m.rest_lengths, m.shear_lengths], rtol=1e-5)
    ke = M.spring_stiffness.numpy()
    np.testing.assert_allclose(ke[:E], m.k_edge * 70.0, rtol=1e-5)
    np.testing.assert_allclose(ke[E:], m.k_shear * 12.0, rtol=1e-5)
    kd = M.spring_damping.numpy()
    np.testing.assert_allclose(kd[:E], 0.01 * m.k_edge * 70.0, rtol=1e-5)
    assert np.all(kd[E:] == 0)
    # hinges: (a, b, c, d) -> Newton (c, d, a, b); |rest angle| and stiffness per solver
    assert M.edge_count == len(m.hinges)
    ei = M.edge_indices.numpy()
    np.testing.assert_array_equal(ei, m.hinges[:, [2, 3, 0, 1]])
    np.testing.assert_allclose(np.abs(M.edge_rest_angle.numpy()), np.abs(m.rest_angles), atol=1e-5)
    np.testing.assert_allclose(M.edge_rest_length.numpy(), a["hinge_len"], rtol=1e-5)
    kb = M.edge_bending_properties.numpy()
    kh = m.k_hinge * 3e-6
    want = kh / a["hinge_len"] if solver == "vbd" else kh
    np.testing.assert_allclose(kb[:, 0], want, rtol=1e-5)
    assert np.all(kb[:, 1] == 0)
    g = M.gravity.numpy().reshape(-1, 3)[0]
    np.testing.assert_allclose(g, [0.0, -9.81, 0.0], rtol=1e-6)
    if solver == "vbd":  # colouring: no two coupled vertices share a colour
        colour = np.full(m.num_vertices, -1)
        for c, grp in enumerate(M.particle_color_groups):
            colour[grp.numpy()] = c
        assert np.all(colour >= 0)
        pairs = np.r_[m.edges, m.shear]
        assert np.all(colour[pairs[:, 0]] != colour[pairs[:, 1]])


def test_newton_frame_moves_pins_and_falls():
    """One frame: pins land on their targets; a free vertex falls by about g dt^2 (implicit
    Euler from rest) and no further."""
    from pica_ti.bench.newton import NewtonCloth

    m = _sheet()
    m.material.stretch = 1e-3  # nearly free particles
    m.material.shear = 0.0
    m.material.bending = 0.0
    sim = NewtonCloth(m, "vbd", iterations=4, substeps=1)
    dt = 1 / 30
    x0 = m.rest.copy()
    pin1 = m.rest + np.array([0.01, 0.0, 0.0])
    x, v = sim.frame(x0, np.zeros_like(x0), m.rest, pin1, dt)
    np.testing.assert_allclose(x[m.pinned], pin1[m.pinned], atol=1e-6)
    drop = x0[~m.pinned, 1] - x[~m.pinned, 1]
    np.testing.assert_allclose(drop, 9.81 * dt * dt, rtol=5e-3)  # the row next to the pins feels its springs
