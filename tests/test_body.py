import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pica_ti.avatar.losses import vertex_normals
from pica_ti.body.rig import (PART_NAMES, BodyModel, forward_kinematics, linear_blend_skinning, load_anny,
                              load_body_file, rotvec_to_matrix)
from pica_ti.errors import SceneError
from pica_ti.mesh import topology as mesh_ops


def toy_rig():
    # root at the origin, child joint at (0,1,0); vertex 0 on the child, vertex 1 shared, vertex 2 on the root
    rest = torch.tensor([[0.0, 2.0, 0.0], [0.0, 2.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    w = torch.tensor([[0.0, 1.0], [0.5, 0.5], [1.0, 0.0]], dtype=torch.float64)
    heads = torch.tensor([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    parents = torch.tensor([-1, 0])
    return rest, w, heads, parents


def test_rodrigues_matches_scipy():
    rv = np.random.default_rng(0).normal(size=(50, 3))
    rv[0] = 0.0
    rv[1] = 1e-9
    R = rotvec_to_matrix(torch.from_numpy(rv)).numpy()
    assert np.abs(R - Rotation.from_rotvec(rv).as_matrix()).max() < 1e-12


def test_single_bone_rotation_hand_computed():
    rest, w, heads, parents = toy_rig()
    rot = torch.zeros(1, 2, 3, dtype=torch.float64)
    rot[0, 1, 2] = math.pi / 2  # child: +90 degrees about z
    G = forward_kinematics(rotvec_to_matrix(rot), heads, parents)
    x = linear_blend_skinning(rest, w, G)[0]
    # child vertex: (0,1,0) + Rz(90)(0,1,0) = (-1,1,0); shared: half of rest + half of that
    assert torch.allclose(x[0], torch.tensor([-1.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(x[1], torch.tensor([-0.5, 1.5, 0.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(x[2], rest[2], atol=1e-12)


def test_chain_composes_parent_first_and_translation():
    rest, w, heads, parents = toy_rig()
    rot = torch.zeros(1, 2, 3, dtype=torch.float64)
    rot[0, 0, 0] = math.pi / 2  # root +90 about x
    rot[0, 1, 2] = math.pi / 2  # child +90 about z (rest axes)
    tr = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64)
    G = forward_kinematics(rotvec_to_matrix(rot), heads, parents, tr)
    x = linear_blend_skinning(rest, w, G)[0]
    Rx = torch.tensor(Rotation.from_rotvec([math.pi / 2, 0, 0]).as_matrix())
    child_local = torch.tensor([-1.0, 1.0, 0.0], dtype=torch.float64)  # from the test above
    assert torch.allclose(x[0], Rx @ child_local + tr[0], atol=1e-12)
    assert torch.allclose(x[2], Rx @ rest[2] + tr[0], atol=1e-12)


def test_lbs_gradcheck_rest_weights_pose():
    rest, w, heads, parents = toy_rig()
    rot = torch.tensor([[[0.1, -0.2, 0.3], [0.4, 0.1, -0.2]]], dtype=torch.float64, requires_grad=True)
    rest = rest.clone().requires_grad_(True)
    w = w.clone().requires_grad_(True)

    def f(rest, w, rot):
        return linear_blend_skinning(rest, w, forward_kinematics(rotvec_to_matrix(rot), heads, parents))

    assert torch.autograd.gradcheck(f, (rest, w, rot))
    # gradient at exactly the rest pose is finite (Rodrigues' Taylor branch)
    rot0 = torch.zeros(1, 2, 3, dtype=torch.float64, requires_grad=True)
    f(rest, w, rot0).sum().backward()
    assert torch.isfinite(rot0.grad).all()


def test_anny_body_conventions(body):
    v = body.rest_vertices.numpy()
    f = body.faces.numpy()
    assert v.shape[0] > 1000 and f.shape[1] == 3
    assert abs(v[:, 1].min()) < 1e-6  # feet on the floor
    assert 1.4 < body.height < 2.0  # metres
    mesh_ops.validate_mesh(v.astype(np.float64), f, where="anny body")
    # outward orientation: positive enclosed volume
    tri = v[f].astype(np.float64)
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert 0.03 < vol < 0.15  # m^3: an adult body is about 0.06-0.08
    assert torch.allclose(body.weights.sum(1), torch.ones(len(v)), atol=1e-5)
    lab = body.part_labels.numpy()
    mean_y = {p: v[lab == i, 1].mean() for i, p in enumerate(PART_NAMES) if (lab == i).any()}
    assert mean_y["head"] == max(mean_y.values())
    assert min(mean_y["foot_l"], mean_y["foot_r"]) == min(mean_y.values())
    assert v[lab == PART_NAMES.index("hand_l"), 0].mean() > 0.2  # left is +x
    # the nose is in front (+z) of the back of the head
    head = v[lab == PART_NAMES.index("head")]
    assert head[:, 2].max() > -head[:, 2].min()


def test_anny_pose_moves_only_the_subtree(body):
    j = body.bone("upperarm01.L")
    rot = torch.zeros(1, body.num_bones, 3)
    rot[0, j, 2] = 0.8
    x = body.pose(rot)[0]
    moved = (x - body.rest_vertices).norm(dim=1) > 1e-6
    # bones in the subtree of upperarm01.L
    sub = {j}
    for k, p in enumerate(body.parents.tolist()):
        if p in sub:
            sub.add(k)
    influenced = body.weights[:, sorted(sub)].sum(1) > 1e-6
    assert torch.equal(moved, influenced)
    # a vertex fully on the subtree rotates rigidly about the shoulder: distance to the joint is kept
    full = body.weights[:, sorted(sub)].sum(1) > 1 - 1e-6
    h = body.bone_heads[j]
    d0 = (body.rest_vertices[full] - h).norm(dim=1)
    d1 = (x[full] - h).norm(dim=1)
    assert full.sum() > 10 and torch.allclose(d0, d1, atol=1e-5)


def test_vertex_normals_equal_volume_gradient(body):
    # for a closed mesh, d(volume)/dx_i = sum of adjacent A_f n_f / 3: the area-weighted normal
    x = body.rest_vertices.double().clone().requires_grad_(True)
    f = body.faces
    tri = x[f]
    vol = torch.einsum("fi,fi->f", tri[:, 0], torch.cross(tri[:, 1], tri[:, 2], dim=-1)).sum() / 6
    vol.backward()
    g = x.grad / x.grad.norm(dim=1, keepdim=True)
    n = vertex_normals(body.rest_vertices.double(), f)
    assert (g - n).norm(dim=1).max() < 1e-9
    # and batched input gives the same per frame
    nb = vertex_normals(torch.stack([body.rest_vertices, body.rest_vertices + 1.0]), f)
    assert torch.allclose(nb[0], nb[1], atol=1e-4)


def test_body_file_round_trip_and_errors(body, tmp_path):
    p = tmp_path / "body.npz"
    body.save(p)
    b2 = load_body_file(p)
    assert torch.equal(b2.rest_vertices, body.rest_vertices) and b2.bone_names == body.bone_names
    with pytest.raises(SceneError, match="does not exist"):
        load_body_file(tmp_path / "missing.npz")
    d = dict(np.load(p))
    d["weights"] = d["weights"][:, :-1]
    np.savez(tmp_path / "bad.npz", **d)
    with pytest.raises(SceneError, match="weights"):
        load_body_file(tmp_path / "bad.npz")
    with pytest.raises(SceneError, match="topology"):
        load_anny({}, "nonsense")
    with pytest.raises(SceneError, match="phenotype 'height'"):
        load_anny({"height": 2.0})
