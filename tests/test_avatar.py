"""The double-layer avatar at initialisation against the body model's own skinning, Eq. 9's
view canonicalisation, and gradient flow to every learnable group."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pica_ti.avatar.model import build_avatar
from pica_ti.avatar.fit import FitConfig, _groups, step_losses
from pica_ti.cloth.garment import transfer_weights
from pica_ti.avatar.subject import load_subject


@pytest.fixture(scope="module")
def avatar(tiny_subject):
    s = load_subject(tiny_subject)
    torch.manual_seed(0)
    return build_avatar(s), s


def test_initial_avatar_is_the_posed_template(avatar):
    av, s = avatar
    body = av.body
    rot = torch.as_tensor(s.rotvec[2:3], dtype=torch.float32)
    tr = torch.as_tensor(s.root_translation[2:3], dtype=torch.float32)
    want_body = body.pose(rot, tr)[0]
    b, c = av.posed(2)
    assert torch.allclose(b, want_body, atol=1e-5)
    # clothing weights start at the nearest body point's weights (up to the 1e-5 floor)
    w0 = torch.from_numpy(transfer_weights(av.cloth_rest.numpy().astype(np.float64), body))
    assert torch.allclose(av.cloth_weights(), w0, atol=2e-3)
    from pica_ti.body.rig import linear_blend_skinning

    want_cloth = linear_blend_skinning(av.cloth_rest, w0, body.transforms(rot, tr))[0]
    assert (c - want_cloth).norm(dim=1).max() < 2e-3   # metres
    # the clothing layer starts outside the body (the template was pushed out)
    from pica_ti.avatar.penalty import collision_penalty

    assert float(collision_penalty(c.detach().double(), b.detach().double(), av.body_faces, eps=0.0)) == 0.0


def test_view_direction_is_canonicalised_by_each_gaussian_rotation(avatar):
    """Eq. 9 by hand: for a view direction along a Gaussian's own normal, d' = (1, 0, 0)."""
    av, s = avatar
    cam = s.cameras[0]
    with torch.no_grad():
        g = av.gaussians(0, cam.center)
        R = g["rotmats"]
        assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3).expand_as(R), atol=1e-4)  # f32 slivers
        seen = {"d": []}
        orig = av.colour.forward

        def spy(feats, pose, t, view_dir):  # called once per layer (body, then clothing)
            seen["d"].append(view_dir)
            return orig(feats, pose, t, view_dir)

        av.colour.forward = spy
        try:
            av.gaussians(0, cam.center)
        finally:
            av.colour.forward = orig
        seen["d"] = torch.cat(seen["d"])
        d = g["means"] - torch.as_tensor(cam.center, dtype=torch.float32)
        d = d / d.norm(dim=1, keepdim=True)
        want = torch.einsum("gij,gi->gj", R, d)
        assert torch.allclose(seen["d"], want, atol=1e-6)
        assert torch.allclose(seen["d"].norm(dim=1), torch.ones(len(d)), atol=1e-5)


def test_every_learnable_group_gets_a_gradient(tiny_subject):
    """Every optimiser group of the fit, including the shape correction and the smooth pose
    correction, gets a gradient; the per-frame pose correction only at the rendered frame
    (with the temporal smoothness term off: it couples neighbouring frames by design)."""
    from pica_ti.avatar.fit import start_avatar

    s = load_subject(tiny_subject)
    torch.manual_seed(0)
    cfg = FitConfig(lambda_collision=1e4, lambda_pose_smooth=0.0, pose_basis=2)
    av = start_avatar(s, cfg, s.split()[0])
    assert av.shape_delta.numel() == 6 and av.pose_coef.shape[0] == 2
    # move the deformation MLPs' output layers off zero so their inputs get gradients too
    with torch.no_grad():
        for m in (av.deform_body, av.deform_cloth):
            m.out.weight.normal_(0, 1e-3)
    with torch.no_grad():  # the shape correction's gradient is checked off its start too
        av.shape_delta.fill_(0.01)
    av.zero_grad()
    L = step_losses(av, s, 1, 0, cfg)
    L["total"].backward()
    for group in _groups(av, cfg):
        total = sum(float(p.grad.abs().sum()) for p in group["params"] if p.grad is not None)
        assert total > 0, group["name"]
    assert float(av.pose_delta.grad[1].abs().sum()) > 0 and float(av.pose_delta.grad[0].abs().sum()) == 0
    untracked = av.pose_mask == 0                      # bones an estimator does not give stay as given
    assert untracked.sum() == av.body.num_bones - 20 and float(av.pose_delta.grad[1][untracked].abs().sum()) == 0


def test_clothing_layer_from_a_given_mesh(avatar, tiny_subject, tmp_path):
    """--garment-mesh: the simulated skirt's rest mesh, written to OBJ, becomes the clothing
    layer unchanged (it already clears the body), matching the template-hint path."""
    import meshio

    av, s = avatar
    can = np.load(tiny_subject / "gt" / "canonical.npz")
    path = tmp_path / "skirt.obj"
    meshio.write(str(path), meshio.Mesh(can["skirt"].astype(np.float64), [("triangle", can["skirt_faces"])]))
    torch.manual_seed(0)
    av2 = build_avatar(s, garment_mesh=path)
    assert torch.allclose(av2.cloth_rest, torch.as_tensor(can["skirt"], dtype=torch.float32), atol=1e-6)
    assert torch.equal(av2.cloth_faces, torch.as_tensor(can["skirt_faces"], dtype=torch.int64))
    assert torch.allclose(av2.cloth_rest, av.cloth_rest, atol=1e-6)
