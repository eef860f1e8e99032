"""Virtual try-on (PICA Sec. 4.4): avatar B's clothing layer (mesh, Gaussians with their
features, colour MLP, material) on avatar A's body, animated through the same path as
:func:`pica_ti.avatar.animate.animate`.

1. B's clothing (its rest shape, the springs' rest plus learned offsets) is carried from B's
   body to A's: when both bodies share a mesh (Anny bodies of any phenotype at one
   resolution do), every clothing vertex moves with the displacement of its nearest point
   on B's body (same face, same barycentric coordinates on A's), so a garment cut for a
   larger or smaller body arrives roughly fitted; otherwise it starts where it is;
2. :func:`pica_ti.cloth.placement.place_on_body` resolves what is left inside A's body; the
   placed mesh is the rest shape (the documented grading rule);
3. skinning weights come from A's body (nearest point, barycentric blend), pins are B's;
4. A's own clothing layer is dropped. Its body Gaussians that A's garment hid while fitting
   were never seen by a camera: where B's garment leaves them visible, their colours are
   guesses (the paper's stated limitation). :func:`exposed_body` measures that area.

A garment mesh without an avatar (:func:`try_on_mesh`) goes on the same way, rendered as
mesh-aligned Gaussians of one colour (:class:`MeshClothing`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pica_ti.avatar.animate import AvatarLayers, avatar_layers
from pica_ti.avatar.model import Avatar, concat_gaussians
from pica_ti.cloth.garment import MIN_CLEARANCE
from pica_ti.cloth.placement import PlacementReport, place_on_body
from pica_ti.errors import PicaError
from pica_ti.mesh.query import TriangleMeshQuery


def carry_with_body(points: np.ndarray, src_body: np.ndarray, dst_body: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """points (N,3) m near body src_body (V,3) moved by the displacement (dst_body - src_body)
    of their nearest surface point (same face and barycentric coordinates); faces (F,3) are
    both bodies' faces."""
    res = TriangleMeshQuery(src_body, faces).closest(points)
    tri = faces[res["face"]]
    disp = np.einsum("nk,nkj->nj", res["bary"], (dst_body - src_body)[tri])
    return points + disp


def carry_garment(points: np.ndarray, src_body: np.ndarray, src_faces: np.ndarray, dst_body: np.ndarray,
                  dst_faces: np.ndarray) -> tuple[np.ndarray, bool]:
    """Garment points (N,3) m made for the body (src_body (V,3), src_faces) moved onto the body
    (dst_body, dst_faces) by :func:`carry_with_body` when the two share a mesh (same vertex
    count and faces: Anny bodies of one topology), else unchanged; and whether they were."""
    same = src_body.shape == dst_body.shape and np.array_equal(src_faces, dst_faces)
    return (carry_with_body(points, src_body, dst_body, dst_faces) if same else points.copy()), bool(same)


def blend_weights(points: np.ndarray, body_v: np.ndarray, body_f: np.ndarray, body_w: np.ndarray) -> np.ndarray:
    """Skinning weights (N,J) for points (N,3) from their nearest point on the body (V,3),
    barycentric blend of its triangle's weights body_w (V,J); rows sum to 1."""
    res = TriangleMeshQuery(body_v, body_f).closest(points)
    w = np.einsum("nk,nkj->nj", res["bary"], body_w[body_f[res["face"]]])
    return w / w.sum(1, keepdims=True)


@dataclass
class TryOn:
    """A's body layer with B's clothing layer. layers: the AvatarLayers that
    :func:`pica_ti.avatar.animate.avatar_setup` simulates; placement: what placing B's
    garment on A's body did; carried: whether the garment was carried from B's body mesh to
    A's (same body mesh) or started where it was. Renders like an Avatar (duck-typed for
    :func:`pica_ti.avatar.animate.render_frames`): A colours its body, B its clothing."""

    body_avatar: Avatar
    cloth_avatar: Avatar
    layers: AvatarLayers
    placement: PlacementReport
    carried: bool

    def gaussians_at(self, body_v, cloth_v, pose, camera_center, frame=None) -> dict:
        """Gaussians of A's body on body_v (V,3) and B's clothing on cloth_v (Nc,3), m, for pose
        (J,3) rad from camera_center (3,) m; ``frame`` is ignored (a novel motion: the colour
        MLPs get their mean frame embedding)."""
        return concat_gaussians([self.body_avatar.layer_gaussians("body", body_v, pose, camera_center, None),
                                 self.cloth_avatar.layer_gaussians("clothing", cloth_v, pose, camera_center, None)])

    render_gaussians = staticmethod(Avatar.render_gaussians)

    @property
    def body(self):
        return self.body_avatar.body


class MeshClothing:
    """A clothing layer from a bare mesh: mesh-aligned flat Gaussians (Eq. 4-6; ``k`` (F,) per
    face, the starting sizes a fit would start from) of one ``colour`` (3,) in [0, 1],
    opaque, labelled clothing. Stands in for an avatar's clothing layer in :class:`TryOn`."""

    OPACITY_LOGIT = 6.0  # sigmoid 0.998: an opaque garment

    def __init__(self, faces: np.ndarray, k: np.ndarray, colour):
        from pica_ti.splat.gaussians import MeshGaussians

        c = np.asarray(colour, np.float64).reshape(-1)
        if c.shape != (3,) or not np.all((c >= 0) & (c <= 1)):
            raise PicaError(f"--colour: expected three numbers in [0, 1] (r,g,b), got {colour!r}")
        self.faces = torch.as_tensor(np.asarray(faces), dtype=torch.int64)
        self.layout = MeshGaussians.build(np.asarray(k, np.int64))
        p = self.layout.init_params(torch.float32)
        self.s2, self.s3 = p["s2"], p["s3"]
        self.colour = torch.as_tensor(c, dtype=torch.float32)

    def layer_gaussians(self, layer: str, verts, pose, camera_center, frame=None) -> dict:
        """The clothing Gaussians on posed vertices verts (Nc,3) m (keys as Avatar.gaussians)."""
        from pica_ti.splat.gaussians import mesh_gaussians

        if layer != "clothing":
            raise PicaError(f"a mesh garment has only a clothing layer, not {layer!r}")
        means, scales, R = mesh_gaussians(torch.as_tensor(verts, dtype=torch.float32), self.faces, self.layout,
                                          self.s2, self.s3)
        n = len(means)
        return {"means": means, "scales": scales, "rotmats": R,
                "opacity_logits": torch.full((n,), self.OPACITY_LOGIT), "colours": self.colour.expand(n, 3).clone(),
                "labels": torch.ones(n)}


def check_same_rig(a: Avatar, b: Avatar, where_a: str, where_b: str) -> None:
    """PicaError unless the two avatars' bodies have the same bones in the same order."""
    if list(a.body.bone_names) != list(b.body.bone_names):
        raise PicaError(f"{where_b}: its body rig ({b.body.num_bones} bones) is not {where_a}'s "
                        f"({a.body.num_bones} bones); try-on needs one rig for both")


@torch.no_grad()
def try_on(av_a: Avatar, av_b: Avatar, material=None, where_a: str = "avatar A", where_b: str = "avatar B") -> TryOn:
    """B's clothing layer on A's body (module docstring). material: the one that holds the
    garment's shape while placing it (pica_ti.cloth.material.Material; default the default)."""
    check_same_rig(av_a, av_b, where_a, where_b)
    La, Lb = avatar_layers(av_a, "rest"), avatar_layers(av_b, "rest")
    cloth, carried = carry_garment(Lb.cloth_rest, Lb.body_rest, Lb.body_faces, La.body_rest, La.body_faces)
    heads = av_a.rest_shape()[1].double().numpy()
    placed, rep = place_on_body(cloth, Lb.cloth_faces, La.body_rest, La.body_faces, heads,
                                av_a.body.parents.numpy(), MIN_CLEARANCE, material,
                                where=f"{where_b}'s clothing on {where_a}'s body")
    w = blend_weights(placed, La.body_rest, La.body_faces, La.body_weights)
    layers = AvatarLayers(La.body_rest, La.body_faces, La.body_weights, placed, placed.copy(), Lb.cloth_faces, w,
                          Lb.pinned.copy())
    return TryOn(av_a, av_b, layers, rep, carried)


@torch.no_grad()
def exposed_body(own: Avatar, tryon: TryOn, body_x: np.ndarray, own_cloth_x: np.ndarray, cloth_x: np.ndarray,
                 pose: np.ndarray, cam, threshold: float = 0.5) -> dict:
    """Where the try-on shows A's body that A's own garment covered, in one frame and camera:
    body_x (V,3), A's own clothing own_cloth_x (Na,3) and B's clothing cloth_x (Nb,3), m,
    pose (J,3) rad. A pixel is foreground where alpha > threshold and clothing where its
    label > threshold. Returns {'exposed_pixels', 'foreground_pixels', 'exposed_fraction'
    (of the try-on's foreground), 'mask' (H,W) bool}."""
    a = own.render_gaussians(own.gaussians_at(body_x, own_cloth_x, pose, cam.center, None), cam)
    b = tryon.render_gaussians(tryon.gaussians_at(body_x, cloth_x, pose, cam.center), cam)
    fg_a, fg_b = a.alpha[0] > threshold, b.alpha[0] > threshold
    was_cloth = fg_a & (a.label[0] / a.alpha[0].clamp_min(1e-6) > threshold)
    now_body = fg_b & (b.label[0] / b.alpha[0].clamp_min(1e-6) <= threshold)
    mask = (was_cloth & now_body).numpy()
    fg = int(fg_b.sum())
    return {"exposed_pixels": int(mask.sum()), "foreground_pixels": fg,
            "exposed_fraction": float(mask.sum() / fg) if fg else 0.0, "mask": mask}


@torch.no_grad()
def try_on_mesh(av_a: Avatar, path, colour, cams, material=None, units="m", up: str = "y", pose: str = "rest",
                pins="top", where: str | None = None) -> TryOn:
    """A garment mesh file (in the rest pose of A's body, or ``pose``; ``units`` and ``up`` as
    pica_ti.mesh.repair.read_mesh) on A's body, rendered in one ``colour`` with as many
    Gaussians per face as the cameras ``cams`` ask for (the fit's rule); pins "top", "none"
    or file vertex indices."""
    from pica_ti.cloth.garment import PIN_MODES, top_loop, unpose_garment
    from pica_ti.mesh.repair import read_mesh
    from pica_ti.splat.gaussians import gaussians_per_face

    where = where or str(path)
    La = avatar_layers(av_a, "rest")
    v, f, rep = read_mesh(path, units=units, up=up, where=where)
    v = unpose_garment(v, av_a.body, pose, where)
    placed, prep = place_on_body(v, f, La.body_rest, La.body_faces, av_a.rest_shape()[1].double().numpy(),
                                 av_a.body.parents.numpy(), MIN_CLEARANCE, material, where=where)
    if isinstance(pins, str):
        if pins not in PIN_MODES:
            raise PicaError(f"{where}: pins: expected 'top', 'none' or vertex indices, got {pins!r}")
        pinned = top_loop(placed, f, av_a.body, where) if pins == "top" else np.zeros(0, np.int64)
    else:
        pinned = rep.vertex_map[np.asarray(pins, np.int64)]
    w = blend_weights(placed, La.body_rest, La.body_faces, La.body_weights)
    k = gaussians_per_face(placed, f, cams, av_a.cfg.px_per_gaussian, av_a.cfg.k_max)
    layers = AvatarLayers(La.body_rest, La.body_faces, La.body_weights, placed, placed.copy(), f, w,
                          np.unique(pinned))
    return TryOn(av_a, MeshClothing(f, k, colour), layers, prep, False)


@torch.no_grad()
def exposure_report(tryon: TryOn, sim: dict, motion, cams: list, names: list[str], frames=None) -> tuple[list, list]:
    """:func:`exposed_body` of an animated try-on (``sim``: the
    :func:`pica_ti.avatar.animate.simulate_avatar` dict of ``tryon.layers``) at ``frames``
    (default the first and the last) in every camera, against A's own clothing skinned from
    its rest shape. Returns (rows {'frame', 'view', 'exposed_pixels', 'foreground_pixels',
    'exposed_fraction'}, masks (H,W) bool in the same order)."""
    from pica_ti.body.rig import linear_blend_skinning

    own_av = tryon.body_avatar
    own = avatar_layers(own_av, "rest")
    n = len(sim["body_x"])
    frames = sorted({0, n - 1}) if frames is None else frames
    G = sim["setup"].transforms[frames]
    own_x = linear_blend_skinning(torch.from_numpy(own.cloth_rest), torch.from_numpy(own.cloth_weights), G).numpy()
    rows, masks = [], []
    for k, f in enumerate(frames):
        for name, cam in zip(names, cams):
            e = exposed_body(own_av, tryon, sim["body_x"][f], own_x[k], sim["cloth_x"][f], motion.rotvec[f], cam)
            masks.append(e.pop("mask"))
            rows.append({"frame": int(f), "view": name, **e})
    return rows, masks
