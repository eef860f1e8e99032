"""The double-layer avatar (PICA Sec. 3.2): a body mesh and a clothing mesh, both carrying
mesh-aligned Gaussians, driven by LBS plus per-layer deformation MLPs, coloured by a
pose- and view-dependent colour MLP.

Canonical vertices are template + learnable offsets + f_part(p, t) (Eq. 7); the body uses
Anny's weights, the clothing learnable weights (softmax of logits initialised from the nearest
body point); the body pose of each frame gets a learnable correction.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from pica_ti.body.rig import BodyModel, forward_kinematics, linear_blend_skinning, load_anny, rotvec_to_matrix
from pica_ti.errors import PicaError
from pica_ti.splat.gaussians import K_MAX, MeshGaussians, gaussians_per_face, mesh_gaussians
from pica_ti.avatar.colour import ColourMLP
from pica_ti.avatar.deform import DeformMLP
from pica_ti.splat.render import RenderOutput, render


@dataclass
class AvatarConfig:
    """Sizes and initial values; px_per_gaussian sets how many Gaussians a face gets (its
    projected area in the training views over this many pixels^2, at most k_max)."""

    feat: int = 16
    px_per_gaussian: float = 3.0
    k_max: int = K_MAX
    opacity_init: float = 4.0
    deform_width: int = 64
    deform_embed: int = 16
    colour_width: int = 64
    weight_floor: float = 1e-5


class Avatar(nn.Module):
    """Learnable avatar. body: the BodyModel (rest mesh, Anny weights, rig); cloth_rest (Nc,3)
    m and cloth_faces (Fc,3): the clothing template in the body's rest pose; cloth_weights
    (Nc,J) initial LBS weights; rotvec (T,J,3) rad and root_translation (T,3) m: the given
    per-frame body pose; k_body (Fb,), k_cloth (Fc,) Gaussians per face."""

    def __init__(self, body: BodyModel, cloth_rest, cloth_faces, cloth_weights, rotvec, root_translation,
                 k_body, k_cloth, cfg: AvatarConfig | None = None):
        super().__init__()
        cfg = cfg or AvatarConfig()
        self.cfg = cfg
        self.body = body
        self.phenotype: dict = {}  # the Anny phenotype the body was built with (saved, for rebuilding)
        #: clothing vertices that follow the body by skinning when the layer is simulated (the
        #: garment template's pins, e.g. a waistband); saved with the avatar
        self.cloth_pinned = np.zeros(0, np.int64)
        f32 = torch.float32
        T, J = np.asarray(rotvec).shape[:2]
        if J != body.num_bones:
            raise PicaError(f"rotvec: the pose has {J} bones, the body rig {body.num_bones}")
        self.frames = T
        self.register_buffer("body_rest", body.rest_vertices.to(f32).clone())
        self.register_buffer("body_faces", body.faces.long().clone())
        self.register_buffer("body_weights", body.weights.to(f32).clone())
        self.register_buffer("cloth_rest", torch.as_tensor(np.asarray(cloth_rest), dtype=f32).clone())
        self.register_buffer("cloth_faces", torch.as_tensor(np.asarray(cloth_faces), dtype=torch.int64).clone())
        self.register_buffer("rotvec0", torch.as_tensor(np.asarray(rotvec), dtype=f32).clone())
        self.register_buffer("root0", torch.as_tensor(np.asarray(root_translation), dtype=f32).clone())
        self.layout_b = MeshGaussians.build(np.asarray(k_body, np.int64))
        self.layout_c = MeshGaussians.build(np.asarray(k_cloth, np.int64))
        self.register_buffer("k_body", torch.as_tensor(np.asarray(k_body), dtype=torch.int64))
        self.register_buffer("k_cloth", torch.as_tensor(np.asarray(k_cloth), dtype=torch.int64))
        Nc = self.cloth_rest.shape[0]
        w = torch.as_tensor(np.asarray(cloth_weights), dtype=f32).clamp_min(cfg.weight_floor)
        self.cloth_logits = nn.Parameter((w / w.sum(1, keepdim=True)).log())
        self.body_offset = nn.Parameter(torch.zeros_like(self.body_rest))
        self.cloth_offset = nn.Parameter(torch.zeros(Nc, 3))
        self.pose_delta = nn.Parameter(torch.zeros(T, J, 3))
        self.root_delta = nn.Parameter(torch.zeros(T, 3))
        # a smooth part of the pose correction, K temporal cosine components shared by all
        # frames (K = 0 until set_pose_basis): every step's gradient reaches every frame
        self.register_buffer("pose_basis", torch.zeros(T, 0))
        #: (J,) 1 for the bones the pose correction may turn, 0 for those it leaves as given
        self.register_buffer("pose_mask", torch.ones(J))
        self.pose_coef = nn.Parameter(torch.zeros(0, J, 3))
        self.root_coef = nn.Parameter(torch.zeros(0, 3))
        #: the body-shape correction: phenotype steps (K,) along a linearised Anny
        #: (pica_ti.body.shape); K = 0 (no correction) until set_shape_basis
        self.shape_keys: list[str] = []
        self.register_buffer("shape_dv", torch.zeros(0, self.body_rest.shape[0], 3))
        self.register_buffer("shape_dh", torch.zeros(0, J, 3))
        #: (K,3) m per unit: how the clothing template moves with each phenotype step, a
        #: translation (see :func:`garment_shape_translation`); zero rows leave it in place
        self.register_buffer("shape_dc", torch.zeros(0, 3))
        self.register_buffer("bone_heads", body.bone_heads.to(f32).clone())
        self.shape_delta = nn.Parameter(torch.zeros(0))
        self.deform_body = DeformMLP(T, cfg.deform_embed, cfg.deform_width)
        self.deform_cloth = DeformMLP(T, cfg.deform_embed, cfg.deform_width)
        G = self.layout_b.count + self.layout_c.count
        ib, ic = self.layout_b.init_params(f32), self.layout_c.init_params(f32)
        # log-parametrised so the in-plane scales stay positive under any step
        self.log_s2 = nn.Parameter(torch.cat([ib["s2"], ic["s2"]]).log())
        self.log_s3 = nn.Parameter(torch.cat([ib["s3"], ic["s3"]]).log())
        self.offset_n = nn.Parameter(torch.zeros(G))
        self.opacity_logits = nn.Parameter(torch.full((G,), cfg.opacity_init))
        self.features = nn.Parameter(0.1 * torch.randn(G, cfg.feat))
        self.colour = ColourMLP(cfg.feat, J * 3, T, width=cfg.colour_width)
        self.register_buffer("labels", torch.cat([torch.zeros(self.layout_b.count), torch.ones(self.layout_c.count)]))

    @property
    def num_gaussians(self) -> tuple[int, int]:
        """(body, clothing) Gaussian counts."""
        return self.layout_b.count, self.layout_c.count

    # ------------------------------------------------------------------ pose correction
    def set_pose_basis(self, components: int) -> None:
        """Add a smooth pose correction: ``components`` DCT-II cosines over the frames
        (orthonormal, (T,K)), with coefficients (K,J,3) rad and (K,3) m starting at zero."""
        T = self.frames
        K = max(0, min(int(components), T))
        t = torch.arange(T, dtype=torch.float64)[:, None] + 0.5
        k = torch.arange(K, dtype=torch.float64)[None]
        B = torch.cos(torch.pi * t * k / T) * (2.0 / T) ** 0.5
        if K:
            B[:, 0] /= 2 ** 0.5
        self.pose_basis = B.float()
        self.pose_coef = nn.Parameter(torch.zeros(K, self.pose_delta.shape[1], 3))
        self.root_coef = nn.Parameter(torch.zeros(K, 3))

    def set_corrected_bones(self, names) -> None:
        """Let the pose correction turn only the bones ``names`` (the ones a pose estimator
        estimates; the others keep the given pose): the correction of a bone chain is
        otherwise redundant, and the fit turns bones the estimate got right."""
        have = list(self.body.bone_names)
        m = torch.zeros(len(have))
        for n in names:
            if n not in have:
                raise PicaError(f"corrected bones: the rig has no bone {n!r}")
            m[have.index(n)] = 1.0
        self.pose_mask = m

    def pose_correction(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The fitted corrections of every frame's pose (T,J,3) rad and root (T,3) m."""
        dp, dr = self.pose_delta, self.root_delta
        if self.pose_coef.shape[0]:
            dp = dp + torch.einsum("tk,kjc->tjc", self.pose_basis, self.pose_coef)
            dr = dr + self.pose_basis @ self.root_coef
        return dp * self.pose_mask[:, None], dr

    def corrected_poses(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every frame's corrected pose (T,J,3) rad and root translation (T,3) m."""
        dp, dr = self.pose_correction()
        return self.rotvec0 + dp, self.root0 + dr

    # ------------------------------------------------------------------ shape
    def set_shape_basis(self, keys, dv, dh, dc=None) -> None:
        """Let the fit correct the body shape along phenotype ``keys`` (K,): dv (K,V,3) and
        dh (K,J,3) m per unit are the rest vertices' and bone heads' derivatives
        (pica_ti.body.shape.PhenotypeBasis); dc (K,3) m per unit the clothing template's
        translation (:func:`garment_shape_translation`; None: the garment stays where it
        was placed). The correction starts at zero."""
        dv, dh = torch.as_tensor(dv, dtype=torch.float32), torch.as_tensor(dh, dtype=torch.float32)
        K = len(keys)
        if dv.shape != (K,) + tuple(self.body_rest.shape) or dh.shape != (K,) + tuple(self.bone_heads.shape):
            raise PicaError(f"shape basis: expected dv {(K,) + tuple(self.body_rest.shape)} and dh "
                            f"{(K,) + tuple(self.bone_heads.shape)}, got {tuple(dv.shape)} and {tuple(dh.shape)}")
        self.shape_keys = list(keys)
        self.shape_dv = dv.clone()
        self.shape_dh = dh.clone()
        dc = torch.zeros(K, 3) if dc is None else torch.as_tensor(dc, dtype=torch.float32)
        if dc.shape != (K, 3):
            raise PicaError(f"shape basis: expected dc {(K, 3)}, got {tuple(dc.shape)}")
        self.shape_dc = dc.clone()
        self.shape_delta = nn.Parameter(torch.zeros(K))

    def rest_shape(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The shape-corrected rest body (V,3) and bone heads (J,3), m (no per-vertex offsets)."""
        if self.shape_delta.numel() == 0:
            return self.body_rest, self.bone_heads
        d = self.shape_delta
        return (self.body_rest + torch.einsum("k,kvc->vc", d, self.shape_dv),
                self.bone_heads + torch.einsum("k,kjc->jc", d, self.shape_dh))

    def cloth_rest_shape(self) -> torch.Tensor:
        """The clothing template (Nc,3) m placed on the shape-corrected body (no per-vertex
        offsets): moved by the shape correction's translation, its pattern unchanged."""
        if self.shape_delta.numel() == 0:
            return self.cloth_rest
        return self.cloth_rest + (self.shape_delta @ self.shape_dc)[None]

    def fitted_phenotype(self) -> dict:
        """The Anny phenotype {key: value} of the corrected shape (the estimate when the fit
        corrected none): values outside [0, 1] are clipped."""
        ph = dict(self.phenotype)
        for k, x in zip(self.shape_keys, self.shape_delta.detach().tolist()):
            ph[k] = float(min(1.0, max(0.0, ph.get(k, 0.5) + x)))
        return ph

    # ------------------------------------------------------------------ geometry
    def canonical(self, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Canonical body (V,3) and clothing (Nc,3) vertices at frame t, m (Eq. 7's p + dp)."""
        b = self.rest_shape()[0] + self.body_offset
        c = self.cloth_rest_shape() + self.cloth_offset
        return b + self.deform_body(b, t), c + self.deform_cloth(c, t)

    def pose(self, t: int) -> torch.Tensor:
        """Corrected pose rotvecs (J,3) rad of frame t."""
        d = self.pose_delta[t]
        if self.pose_coef.shape[0]:
            d = d + torch.einsum("k,kjc->jc", self.pose_basis[t], self.pose_coef)
        return self.rotvec0[t] + d * self.pose_mask[:, None]

    def root(self, t: int) -> torch.Tensor:
        """Corrected root translation (3,) m of frame t."""
        r = self.root0[t] + self.root_delta[t]
        if self.root_coef.shape[0]:
            r = r + self.pose_basis[t] @ self.root_coef
        return r

    def body_transforms(self, rotvec: torch.Tensor, root_translation: torch.Tensor) -> torch.Tensor:
        """Skinning transforms (T,J,4,4) of poses rotvec (T,J,3) rad and root_translation
        (T,3) m on this avatar's shape-corrected skeleton (in the dtype of rotvec)."""
        heads = self.rest_shape()[1].to(rotvec.dtype)
        return forward_kinematics(rotvec_to_matrix(rotvec), heads, self.body.parents, root_translation)

    def transforms(self, t: int) -> torch.Tensor:
        """Bone transforms (J,4,4) of frame t (corrected pose and shape)."""
        return self.body_transforms(self.pose(t)[None], self.root(t)[None])[0]

    def cloth_weights(self) -> torch.Tensor:
        """Current clothing LBS weights (Nc,J), rows sum to 1."""
        return torch.softmax(self.cloth_logits, 1)

    def geometry(self, t: int) -> dict:
        """Frame t's meshes, m: canonical body_c (V,3), cloth_c (Nc,3) and posed body (V,3),
        cloth (Nc,3)."""
        b, c = self.canonical(t)
        G = self.transforms(t)[None]
        return {"body_c": b, "cloth_c": c, "body": linear_blend_skinning(b, self.body_weights, G)[0],
                "cloth": linear_blend_skinning(c, self.cloth_weights(), G)[0]}

    def clothing_on_held_body(self, t: int) -> torch.Tensor:
        """Posed clothing (Nc,3) m of frame t as :meth:`geometry` gives it, but with the body's
        pose and shape as constants: its gradient reaches only the clothing's own parameters
        (rest offsets, deformation MLP, weights). The physics term's view, where the body is
        the given boundary the cloth responds to, not something to move so the cloth looks
        physical."""
        c = self.cloth_rest_shape().detach() + self.cloth_offset
        c = c + self.deform_cloth(c, t)
        return linear_blend_skinning(c, self.cloth_weights(), self.transforms(t).detach()[None])[0]

    def posed(self, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Posed body (V,3) and clothing (Nc,3) vertices at frame t, m."""
        g = self.geometry(t)
        return g["body"], g["cloth"]

    # ------------------------------------------------------------------ appearance
    def gaussians(self, t: int, camera_center, posed=None) -> dict:
        """Gaussians of frame t seen from camera_center (3,) m: means (G,3), scales (G,3),
        rotmats (G,3,3), opacity_logits (G,), colours (G,3), labels (G,) (1 = clothing)."""
        body_v, cloth_v = posed if posed is not None else self.posed(t)
        return self.gaussians_at(body_v, cloth_v, self.pose(t), camera_center, t)

    def gaussians_at(self, body_v, cloth_v, pose, camera_center, frame: int | None = None) -> dict:
        """Gaussians on posed meshes body_v (V,3), cloth_v (Nc,3) m for body pose (J,3) rad seen
        from camera_center (3,) m (Eq. 4-6, 8-9); ``frame``: the training frame whose embedding
        the colour MLP gets, or None for a frame it never saw (the mean embedding). Keys as
        :meth:`gaussians`."""
        return concat_gaussians([self.layer_gaussians("body", body_v, pose, camera_center, frame),
                                 self.layer_gaussians("clothing", cloth_v, pose, camera_center, frame)])

    def layer_gaussians(self, layer: str, verts, pose, camera_center, frame: int | None = None) -> dict:
        """The Gaussians of one layer ("body" on (V,3) or "clothing" on (Nc,3) posed vertices,
        m), coloured by this avatar's colour MLP: keys as :meth:`gaussians`. Virtual try-on
        puts one avatar's clothing layer beside another's body layer (pica_ti.avatar.tryon)."""
        Gb = self.layout_b.count
        if layer == "body":
            sl, faces, layout = slice(0, Gb), self.body_faces, self.layout_b
        elif layer == "clothing":
            sl, faces, layout = slice(Gb, None), self.cloth_faces, self.layout_c
        else:
            raise PicaError(f"layer: expected 'body' or 'clothing', got {layer!r}")
        s2, s3 = self.log_s2[sl].exp(), self.log_s3[sl].exp()
        verts = torch.as_tensor(verts, dtype=s2.dtype)
        means, scales, R = mesh_gaussians(verts, faces, layout, s2, s3, self.offset_n[sl])
        d = means - torch.as_tensor(np.asarray(camera_center), dtype=means.dtype)
        d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)
        d_local = torch.einsum("gji,gj->gi", R, d)     # Eq. 9: R_i^T d
        col = self.colour(self.features[sl], torch.as_tensor(pose, dtype=means.dtype), frame, d_local)
        return {"means": means, "scales": scales, "rotmats": R, "opacity_logits": self.opacity_logits[sl],
                "colours": col, "labels": self.labels[sl]}

    def render(self, t: int, camera, background=None, posed=None) -> RenderOutput:
        """Splat frame t into one camera (pica_ti.cameras.Camera); see pica_ti.splat.render."""
        return self.render_gaussians(self.gaussians(t, camera.center, posed), camera, background)

    @staticmethod
    def render_gaussians(g: dict, camera, background=None) -> RenderOutput:
        """Splat the Gaussians ``g`` (a :meth:`gaussians_at` dict) into one camera."""
        bg = None if background is None else torch.as_tensor(background, dtype=torch.float32)
        return render(g["means"], g["scales"], g["opacity_logits"], g["colours"], camera, rotmats=g["rotmats"],
                      labels=g["labels"], background=bg)

    # ------------------------------------------------------------------ saving
    def init_args(self) -> dict:
        """What :func:`avatar_from_checkpoint` needs besides the state dict."""
        return {"config": asdict(self.cfg), "body_source": self.body.source, "phenotype": self.phenotype, "frames": self.frames,
                "k_body": self.k_body.numpy(), "k_cloth": self.k_cloth.numpy(),
                "cloth_pinned": np.asarray(self.cloth_pinned, np.int64), "shape_keys": list(self.shape_keys)}


def concat_gaussians(parts: list[dict]) -> dict:
    """One Gaussian set from several :meth:`Avatar.layer_gaussians` dicts (same keys)."""
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def build_avatar(subject, cfg: AvatarConfig | None = None, garment_mesh=None, train_views=None,
                 topology: str | None = None, fit_shape: bool = False, garment_template=None) -> Avatar:
    """An avatar for a loaded :class:`pica_ti.avatar.subject.Subject`: Anny with the subject's body
    description (``topology`` overrides its mesh resolution), the clothing layer from
    ``garment_mesh`` (OBJ/PLY in the rest pose), or ``garment_template`` = (name, params) of
    a procedural template, or the garment template named in subject.json; Gaussians per face
    from the frame-0 pose at the training cameras (``train_views`` indices; default the
    subject's split). ``fit_shape``: give the avatar a phenotype correction along a
    linearised Anny (pica_ti.body.shape) that the fit can move."""
    from pica_ti.cloth.garment import load_garment_mesh, make_template

    cfg = cfg or AvatarConfig()
    bd = subject.meta.get("body") or {}
    where = f"{subject.root / 'subject.json'}: body"
    body = load_anny(bd.get("phenotype") or {}, topology or bd.get("topology", "notoes_collapse10pc"), where=where)
    if list(body.bone_names) != list(subject.bone_names):
        raise PicaError(f"{subject.root / 'poses.npz'}: bone_names do not match the Anny rig "
                        f"({len(subject.bone_names)} names against {body.num_bones})")
    if garment_mesh is not None:
        g = load_garment_mesh(garment_mesh, body, "top")
    elif garment_template is not None:
        g = make_template(garment_template[0], body, garment_template[1] or {},
                          name=(subject.meta.get("garment") or {}).get("name") or garment_template[0],
                          phenotype=bd.get("phenotype") or {}, where="--garment-template")
    else:
        g = template_garment(subject.meta, body, subject.root / "subject.json")
    train = train_views if train_views is not None else subject.split()[0]
    cams = [subject.cameras[i] for i in train]
    with torch.no_grad():
        G = body.transforms(torch.as_tensor(subject.rotvec[:1], dtype=torch.float32),
                            torch.as_tensor(subject.root_translation[:1], dtype=torch.float32))
        bv = linear_blend_skinning(body.rest_vertices, body.weights, G)[0].numpy()
        cv = linear_blend_skinning(torch.as_tensor(g.rest_vertices, dtype=torch.float32),
                                   torch.as_tensor(g.skin_weights), G)[0].numpy()
    kb = gaussians_per_face(bv, body.faces.numpy(), cams, cfg.px_per_gaussian, cfg.k_max)
    kc = gaussians_per_face(cv, g.faces, cams, cfg.px_per_gaussian, cfg.k_max)
    av = Avatar(body, g.rest_vertices, g.faces, g.skin_weights, subject.rotvec, subject.root_translation,
                kb, kc, cfg)
    av.phenotype = dict(bd.get("phenotype") or {})
    av.cloth_pinned = np.asarray(g.pinned, np.int64)
    if fit_shape and str(body.source).startswith("anny"):
        from pica_ti.body.shape import phenotype_basis

        basis = phenotype_basis(av.phenotype, topology or bd.get("topology", "notoes_collapse10pc"), where=where)
        av.phenotype = dict(basis.base)
        dc = garment_shape_translation(av.cloth_rest.numpy(), av.cloth_pinned, av.body_rest.numpy(),
                                       av.body_faces.numpy(), basis.dv.numpy())
        av.set_shape_basis(basis.keys, basis.dv, basis.dh, dc)
    return av


def garment_shape_translation(cloth: np.ndarray, anchor: np.ndarray, body: np.ndarray, body_faces: np.ndarray,
                              dv: np.ndarray) -> np.ndarray:
    """(K,3) m per unit: how a clothing template placed on a body moves when the body's rest
    shape changes by dv (K,V,3) m per unit. cloth (Nc,3) and body (V,3) m in the rest pose;
    anchor: the clothing vertices it hangs from (its pins; all vertices when empty).

    The garment is translated by the mean displacement of the body surface points nearest
    its anchor vertices, so that a waistband stays on the waist while the pattern (every
    rest length) is kept: a person's height or build changes where a skirt sits, not the
    skirt. Without this the fit's frame-tied deformation carried the whole correction (8.4 cm
    on the demo subject), and nothing that leaves that deformation out (animation, the
    material fit's pins) saw it."""
    from pica_ti.mesh.query import TriangleMeshQuery

    idx = np.asarray(anchor, np.int64).reshape(-1)
    pts = np.asarray(cloth, np.float64)[idx] if len(idx) else np.asarray(cloth, np.float64)
    res = TriangleMeshQuery(np.asarray(body, np.float64), np.asarray(body_faces)).closest(pts)
    tri = np.asarray(body_faces)[res["face"]]
    d = np.einsum("nk,Knkc->Knc", res["bary"], np.asarray(dv, np.float64)[:, tri])  # (K, anchors, 3)
    return d.mean(1)


def template_garment(meta: dict, body: BodyModel, where):
    """The clothing template a subject.json's 'garment' hint names (pica_ti.cloth.garment.Garment,
    rest pose of ``body``); PicaError naming ``where`` when there is none."""
    from pica_ti.cloth.garment import make_template

    gd = meta.get("garment")
    if not gd or not gd.get("template"):
        raise PicaError(f"{where}: no 'garment' template hint; pass a clothing template mesh (fit.py --garment-mesh FILE)")
    return make_template(gd["template"], body, gd.get("params"), name=gd.get("name"),
                         phenotype=(meta.get("body") or {}).get("phenotype") or {}, where=f"{where}: garment")


#: state entries older avatar.pt files lack (they load with the fresh avatar's)
LATER_STATE = ("bone_heads", "shape_dv", "shape_dh", "shape_dc", "shape_delta", "pose_basis", "pose_coef", "root_coef",
               "pose_mask")


def avatar_from_checkpoint(path) -> Avatar:
    """Rebuild an avatar saved by tools/fit.py (DIR/avatar.pt)."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    a = ck["avatar"]
    topo = a["body_source"].split(":", 1)[1] if ":" in a["body_source"] else "notoes_collapse10pc"
    body = load_anny(a.get("phenotype") or {}, topo)
    st = ck["state"]
    if st["cloth_rest"].numel() == 0 or st["cloth_faces"].numel() == 0:
        raise PicaError(f"{path}: the avatar has no clothing layer (pica_ti avatars are double-layer: body and "
                        "clothing)")
    J = body.num_bones
    av = Avatar(body, st["cloth_rest"].numpy(), st["cloth_faces"].numpy(), np.full((st["cloth_rest"].shape[0], J), 1.0 / J),
                st["rotvec0"].numpy(), st["root0"].numpy(), a["k_body"], a["k_cloth"], AvatarConfig(**a["config"]))
    if st.get("shape_dv") is not None and st["shape_dv"].shape[0] > 0:
        av.set_shape_basis(a.get("shape_keys") or [f"k{i}" for i in range(st["shape_dv"].shape[0])],
                           st["shape_dv"], st["shape_dh"], st.get("shape_dc"))
    if st.get("pose_basis") is not None and st["pose_basis"].shape[1] > 0:
        av.set_pose_basis(st["pose_basis"].shape[1])
    # checkpoints saved before the shape and smooth pose corrections: those start at none
    st = {**{k: x.detach() for k, x in av.state_dict().items() if k in LATER_STATE}, **st}
    av.load_state_dict(st)
    av.phenotype = dict(a.get("phenotype") or {})
    av.cloth_pinned = np.asarray(a.get("cloth_pinned", np.zeros(0, np.int64)), np.int64)
    return av
