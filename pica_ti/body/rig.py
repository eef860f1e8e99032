"""The body layer: Anny (or a rigged mesh file), forward kinematics and linear blend skinning.

Conventions: metres, y up, the body faces +z, +x is the body's left; the feet touch y = 0
in the rest pose. A pose is one rotation per bone, expressed in the rest world axes and
applied about the bone's rest head (joint), composed parent before child:
``G_j = G_parent(j) @ T(h_j) @ R_j @ T(-h_j)``, then a root translation on top. Skinning
is ``x_v = sum_j w_vj G_j x_v^rest`` (paper Eq. 7 without the non-rigid term).
"""
from __future__ import annotations

import functools
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pica_ti.errors import SceneError


log = logging.getLogger(__name__)

#: Anny topologies from coarsest to finest, with their vertex counts after dropping the
#: eyes and tongue (measured on anny 0.6.2): see docs/scenes.md.
ANNY_TOPOLOGIES = ("notoes_collapse3pc", "notoes_collapse5pc", "notoes_collapse10pc", "notoes", "anny")
#: the phenotype values Anny's rig="anny" model takes (anny 0.6.2 refuses cupsize, firmness
#: and the ethnicity blends in phenotype_kwargs, so they are refused here, naming the scene)
PHENOTYPE_KEYS = ("gender", "age", "muscle", "weight", "height", "proportions")

#: body-part names; labels index this tuple
PART_NAMES = ("head", "torso", "pelvis", "upperarm_l", "upperarm_r", "lowerarm_l", "lowerarm_r",
              "hand_l", "hand_r", "upperleg_l", "upperleg_r", "lowerleg_l", "lowerleg_r",
              "foot_l", "foot_r")


def part_of_bone(name: str) -> str:
    """The body part (one of PART_NAMES) a bone of the MakeHuman/Anny rig belongs to."""
    side = "_l" if name.endswith(".L") else "_r" if name.endswith(".R") else ""
    base = name.split(".")[0]
    if base.startswith(("neck", "head", "eye", "jaw", "tongue")):
        return "head"
    if base.startswith(("spine", "clavicle", "shoulder", "breast")):
        return "torso"
    if base in ("root", "pelvis") or base.startswith("pelvis"):
        return "pelvis"
    for prefix, part in (("upperarm", "upperarm"), ("lowerarm", "lowerarm"), ("wrist", "hand"),
                         ("finger", "hand"), ("metacarpal", "hand"), ("thumb", "hand"),
                         ("upperleg", "upperleg"), ("lowerleg", "lowerleg"), ("foot", "foot"),
                         ("toe", "foot")):
        if base.startswith(prefix):
            return part + (side or "_l")
    return "torso"


@dataclass
class BodyModel:
    """A rigged body mesh in its rest pose.

    rest_vertices (V,3) float32 metres; faces (F,3) int64, outward-oriented;
    weights (V,J) float32, rows sum to 1; bone_names (J); parents (J,) int64 with
    parents[j] < j (-1 for the root); bone_heads (J,3) rest joint positions, metres;
    part_labels (V,) int64 indexing PART_NAMES.
    """

    rest_vertices: torch.Tensor
    faces: torch.Tensor
    weights: torch.Tensor
    bone_names: list[str]
    parents: torch.Tensor
    bone_heads: torch.Tensor
    part_labels: torch.Tensor = field(default=None)
    source: str = "anny"

    def __post_init__(self):
        if self.part_labels is None:
            bone_part = torch.tensor([PART_NAMES.index(part_of_bone(n)) for n in self.bone_names])
            self.part_labels = bone_part[self.weights.argmax(dim=1)]

    @property
    def num_bones(self) -> int:
        return len(self.bone_names)

    @property
    def height(self) -> float:
        return float(self.rest_vertices[:, 1].max() - self.rest_vertices[:, 1].min())

    def bone(self, name: str) -> int:
        """Index of bone ``name``; SceneError naming it if the rig lacks it."""
        try:
            return self.bone_names.index(name)
        except ValueError:
            raise SceneError(f"body ({self.source}): no bone named {name!r}") from None

    def part_mask(self, *parts: str) -> torch.Tensor:
        """(V,) bool: vertices whose label is one of ``parts``."""
        ids = torch.tensor([PART_NAMES.index(p) for p in parts])
        return torch.isin(self.part_labels, ids)

    def transforms(self, rotations: torch.Tensor, root_translation: torch.Tensor | None = None):
        """Skinning transforms (T,J,4,4) for rotations (T,J,3) rotvecs or (T,J,3,3) matrices."""
        if rotations.shape[-1] == 3 and rotations.dim() == 3:
            rotations = rotvec_to_matrix(rotations)
        return forward_kinematics(rotations, self.bone_heads.to(rotations.dtype), self.parents,
                                  root_translation)

    def pose(self, rotations: torch.Tensor, root_translation: torch.Tensor | None = None):
        """Posed vertices (T,V,3) for rotations (T,J,3) rotvecs or (T,J,3,3) matrices."""
        G = self.transforms(rotations, root_translation)
        return linear_blend_skinning(self.rest_vertices.to(G.dtype), self.weights.to(G.dtype), G)

    def save(self, path: str | os.PathLike) -> None:
        """Write the rigged mesh as ``.npz`` (the format :func:`load_body_file` reads)."""
        from pica_ti.io import atomic_path

        with atomic_path(path, ".npz") as tmp:
            np.savez(tmp, vertices=self.rest_vertices.numpy(), faces=self.faces.numpy(),
                     weights=self.weights.numpy(), bone_names=np.array(self.bone_names),
                     parents=self.parents.numpy(), bone_heads=self.bone_heads.numpy())


def rotvec_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, (...,3) radians -> (...,3,3); smooth and differentiable at 0."""
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]
    small = theta2 < 1e-12
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    # Taylor series below 1e-6 rad keeps the gradient finite at the rest pose
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    x, y, z = rotvec.unbind(-1)
    o = torch.zeros_like(x)
    K = torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*rotvec.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * K + b * (K @ K)


def forward_kinematics(rotmats: torch.Tensor, heads: torch.Tensor, parents: torch.Tensor,
                       root_translation: torch.Tensor | None = None) -> torch.Tensor:
    """Skinning transforms ``G`` (T,J,4,4) from local rotations (T,J,3,3) in rest-world axes.

    heads (J,3) rest joint positions; parents (J,) with parents[j] < j; root_translation
    (T,3) metres, applied last. ``G_j`` maps a rest-pose point rigidly attached to bone j
    to its posed position.
    """
    T, J = rotmats.shape[:2]
    dtype = rotmats.dtype
    # local transform about the joint: x -> h + R (x - h)
    trans = heads[None] - (rotmats @ heads[None, :, :, None])[..., 0]
    local = torch.zeros(T, J, 4, 4, dtype=dtype, device=rotmats.device)
    local[..., :3, :3] = rotmats
    local[..., :3, 3] = trans
    local[..., 3, 3] = 1
    par = parents.tolist()
    out = [None] * J
    for j in range(J):
        out[j] = local[:, j] if par[j] < 0 else out[par[j]] @ local[:, j]
    G = torch.stack(out, dim=1)
    if root_translation is not None:
        G = G.clone()
        G[..., :3, 3] += root_translation[:, None, :].to(dtype)
    return G


def linear_blend_skinning(rest: torch.Tensor, weights: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """Posed vertices (T,V,3) from rest (V,3), weights (V,J) and transforms (T,J,4,4).

    Differentiable with respect to all three inputs.
    """
    A = torch.einsum("vj,tjab->tvab", weights, G[..., :3, :])  # (T,V,3,4) blended transforms
    return (A[..., :3] @ rest[None, :, :, None])[..., 0] + A[..., 3]


def validate_phenotype(phenotype: dict, where: str) -> dict:
    """The phenotype mapping checked against Anny's keys and ranges; SceneError naming ``where``."""
    out = {}
    for k, v in (phenotype or {}).items():
        if k not in PHENOTYPE_KEYS:
            raise SceneError(f"{where}: unknown phenotype key {k!r} (expected one of {', '.join(PHENOTYPE_KEYS)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= float(v) <= 1.0):
            raise SceneError(f"{where}: phenotype {k!r} must be a number in [0, 1], got {v!r}")
        out[k] = float(v)
    return out


@functools.lru_cache(maxsize=8)
def _anny_cached(topology: str, pheno_items: tuple) -> BodyModel:
    try:  # anny pulls in NVIDIA Warp, whose start-up banner would clutter every tool's output
        import warp

        warp.config.log_level = warp.LOG_WARNING
    except Exception:  # noqa: BLE001 - warp is anny's business; carry on without silencing it
        pass
    import anny  # imported lazily: it builds a cache on first use (about a minute)

    from pica_ti.mesh.topology import largest_component

    model = anny.Anny(topology=topology, rig="anny")
    with torch.no_grad():
        out = model(pose_parameters=None, phenotype_kwargs=dict(pheno_items))
    # Anny is z-up with the body facing -y; rotate -90 deg about x to y-up, facing +z
    def conv(p):
        return torch.stack([p[..., 0], p[..., 2], -p[..., 1]], -1)

    rv = conv(out["rest_vertices"][0]).double()
    heads = conv(out["rest_bone_poses"][0, :, :3, 3]).double()
    faces = model.get_triangular_faces().long()
    J = model.bone_count
    dense = torch.zeros(rv.shape[0], J, dtype=torch.float64)
    dense.scatter_add_(1, model.vertex_bone_indices.long(), model.vertex_bone_weights.double())
    # keep the skin: the eyes and the tongue are separate components
    v_np, f_np, keep = largest_component(rv.numpy(), faces.numpy())
    keep = torch.from_numpy(keep)
    rv, dense = rv[keep], dense[keep]
    floor = rv[:, 1].min()
    rv[:, 1] -= floor
    heads[:, 1] -= floor
    dense = dense.clamp_min(0.0)  # Anny stores a few -1e-10 round-off weights
    dense /= dense.sum(1, keepdim=True).clamp_min(1e-12)
    parents = torch.tensor(model.bone_parents, dtype=torch.int64)
    if not all(p < j for j, p in enumerate(parents.tolist())):
        raise RuntimeError("Anny bone parents are not topologically ordered")  # not expected
    return BodyModel(rv.float(), torch.from_numpy(f_np).long(), dense.float(), list(model.bone_labels),
                     parents, heads.float(), source=f"anny:{topology}")


def load_anny(phenotype: dict | None = None, topology: str = "notoes_collapse10pc",
              where: str = "body") -> BodyModel:
    """The Anny body for a phenotype (values in [0, 1]) at a topology from ANNY_TOPOLOGIES.

    The first call on a machine builds Anny's cache (about a minute); later calls take
    about a second, and repeated calls in one process are free.
    """
    if topology not in ANNY_TOPOLOGIES:
        raise SceneError(f"{where}: topology {topology!r} is not one of {', '.join(ANNY_TOPOLOGIES)}")
    ph = validate_phenotype(phenotype or {}, where)
    return _anny_cached(topology, tuple(sorted(ph.items())))


def load_body_file(path: str | os.PathLike, where: str | None = None) -> BodyModel:
    """A rigged body from ``.npz`` with vertices (V,3), faces (F,3), weights (V,J),
    bone_names (J,), parents (J,) and bone_heads (J,3), metres, y up."""
    from pica_ti.mesh.topology import validate_mesh

    path = Path(path)
    where = where or str(path)
    if not path.is_file():
        raise SceneError(f"{where}: body mesh file {str(path)!r} does not exist")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise SceneError(f"{where}: cannot read {str(path)!r} as .npz ({e})") from None
    need = ("vertices", "faces", "weights", "bone_names", "parents", "bone_heads")
    for k in need:
        if k not in data:
            raise SceneError(f"{where}: {str(path)!r} lacks field {k!r} (needs {', '.join(need)})")
    v, f, w = data["vertices"], data["faces"], data["weights"]
    names, parents, heads = [str(x) for x in data["bone_names"]], data["parents"], data["bone_heads"]
    validate_mesh(v.astype(np.float64), f.astype(np.int64), where=f"{path}")
    J = len(names)
    if w.shape != (len(v), J):
        raise SceneError(f"{where}: field 'weights' has shape {w.shape}, expected ({len(v)}, {J})")
    if not np.isfinite(w).all() or (w < 0).any():
        raise SceneError(f"{where}: field 'weights' must be finite and non-negative")
    sums = w.sum(1)
    bad = np.nonzero(np.abs(sums - 1) > 1e-3)[0]
    if len(bad):
        raise SceneError(f"{where}: weights of vertex {bad[0]} sum to {sums[bad[0]]:.4f}, expected 1")
    if parents.shape != (J,) or heads.shape != (J, 3):
        raise SceneError(f"{where}: 'parents' must be ({J},) and 'bone_heads' ({J}, 3)")
    for j, p in enumerate(parents.tolist()):
        if p >= j:
            raise SceneError(f"{where}: parents[{j}] = {p}, expected a parent index below {j} (or -1)")
    return BodyModel(torch.tensor(v, dtype=torch.float32), torch.tensor(f, dtype=torch.int64),
                     torch.tensor(w, dtype=torch.float32), names, torch.tensor(parents, dtype=torch.int64),
                     torch.tensor(heads, dtype=torch.float32), source=str(path))
