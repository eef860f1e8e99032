"""The clothing material of a fitted avatar (PICA Eq. 18): the trajectory it is fitted to, and
the report tools/fit_material.py writes.

The reconstructed clothing p^r_t is the avatar's posed clothing at each training frame t
(Eq. 7: template + rest offsets + the frame's deformation, skinned by the fitted weights and
pose); the body is the avatar's posed body of the same frame. The cloth model is the one
:mod:`pica_ti.avatar.animate` simulates (rest shape, pins, weights), so the fitted material is
the one that animation runs with. The fit itself is :func:`pica_ti.cloth.material_fit.fit_material`.
"""
from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np
import torch

from pica_ti.avatar.animate import CLOTHING, avatar_layers
from pica_ti.cloth.contacts import body_proxy_faces
from pica_ti.cloth.material import Material
from pica_ti.cloth.model import BodyFrame, ClothModel
from pica_ti.errors import PicaError

TRAJECTORIES = ("fit", "truth")


@torch.no_grad()
def reconstructed_trajectory(av, frames: int, first: int = 0) -> tuple[np.ndarray, np.ndarray, torch.Tensor]:
    """The avatar's clothing (T,Nc,3) m, body (T,V,3) m and bone transforms (T,J,4,4) at
    training frames first..first+frames-1, float64."""
    cloth, body, G = [], [], []
    for t in range(first, first + frames):
        g = av.geometry(t)
        cloth.append(g["cloth"].double().numpy())
        body.append(g["body"].double().numpy())
        G.append(av.transforms(t).double())
    return np.stack(cloth), np.stack(body), torch.stack(G)


def true_trajectory(run, av, frames: int, first: int, garment_vertices: int) -> tuple[np.ndarray, np.ndarray,
                                                                                   torch.Tensor]:
    """The synthetic subject's true garment (T,Nc,3) and body (T,V,3) motion, m, and the true
    poses' bone transforms; PicaError unless the truth exists, its body shares the avatar's
    mesh and its garment has ``garment_vertices`` vertices (the true garment model's,
    :func:`true_garment_model`)."""
    sub_root = run.subject_root
    if sub_root is None:
        run.subject()  # raises, naming the missing folder
    f = sub_root / "gt" / "trajectory.npz"
    if not f.is_file():
        raise PicaError(f"{f}: missing: --trajectory truth needs a synthetic subject with ground truth")
    meta = run.subject_meta()
    g = (meta.get("garment") or {}).get("name")
    z = np.load(f)
    if g not in z or "body" not in z:
        raise PicaError(f"{f}: no trajectory for the garment {g!r} (or the body) that subject.json names")
    cloth, body = np.asarray(z[g], np.float64), np.asarray(z["body"], np.float64)
    nc = int(garment_vertices)
    if cloth.shape[1] != nc or body.shape[1] != av.body_rest.shape[0]:
        raise PicaError(f"{f}: the true meshes ({body.shape[1]} body, {cloth.shape[1]} garment vertices) are not the "
                        f"ones expected ({av.body_rest.shape[0]} body as the avatar's, {nc} garment): the fit used "
                        "another body topology, or the subject's template no longer makes its garment, so "
                        "--trajectory truth cannot be used")
    if first + frames > len(cloth):
        raise PicaError(f"{f}: has {len(cloth)} frames, {first + frames} were asked for")
    rv, tr = true_poses(run)
    with torch.no_grad():
        G = true_body(run, av).transforms(torch.as_tensor(rv[first:first + frames]).double(),
                                          torch.as_tensor(tr[first:first + frames]).double())
    return cloth[first:first + frames], body[first:first + frames], G


def true_garment_model(run, av, material: Material) -> ClothModel:
    """The synthetic subject's true garment as a ClothModel with ``material``: the subject's
    template on the true body (its own rest shape, weights, pins and waistband), the model the
    truth was simulated with."""
    from pica_ti.avatar.model import template_garment

    meta = dict(run.subject_meta())
    tb = true_body(run, av)
    if tb is not av.body:  # the true garment was made on the true body, not the estimate
        meta["body"] = {**(meta.get("body") or {}), "phenotype": load_truth_phenotype(run)}
    g = template_garment(meta, tb, run.subject_root / "subject.json")
    g.material = material
    return ClothModel.from_garment(g)


def load_truth_phenotype(run) -> dict:
    """gt/body.json's phenotype of the run's synthetic subject."""
    from pica_ti.avatar.synth import load_truth

    return load_truth(run.subject_root)["phenotype"]


def true_poses(run) -> tuple[np.ndarray, np.ndarray]:
    """The synthetic subject's true poses (T,J,3) rad and roots (T,3) m: gt/poses.npz, or the
    declared poses of a subject made before estimates (which declared the truth)."""
    from pica_ti.avatar.synth import load_truth

    truth = load_truth(run.subject_root)
    if truth is not None:
        return truth["rotvec"], truth["root_translation"]
    sub = run.subject()
    return sub.rotvec, sub.root_translation


def true_body(run, av):
    """The synthetic subject's true body (BodyModel, gt/body.json's phenotype), or the avatar's
    rig for a subject made before estimates."""
    from pica_ti.avatar.synth import load_truth
    from pica_ti.body.rig import load_anny

    truth = load_truth(run.subject_root)
    if truth is None or truth.get("phenotype") is None:
        return av.body
    return load_anny(truth["phenotype"], truth.get("topology") or "notoes_collapse10pc")


def material_window(run, frames: int | None, first: int) -> int:
    """The number of training frames a material fit of ``run`` uses from ``first`` on
    (``frames``, default all); PicaError naming the run's avatar.pt or the option when it has
    no clothing layer or the window does not fit in its 3..frames."""
    av = run.avatar
    ck = run.root / "avatar.pt"
    if av.cloth_faces.numel() == 0 or av.cloth_rest.shape[0] == 0:
        raise PicaError(f"{ck}: the avatar has no clothing layer, so there is no material to fit")
    if not 0 <= first <= av.frames - 3:
        raise PicaError(f"--first-frame: expected 0..{av.frames - 3} (the fit has {av.frames} frames), got {first}")
    n = frames or av.frames - first
    if not 3 <= n <= av.frames - first:
        raise PicaError(f"--frames: the material fit needs 3..{av.frames - first} frames from frame {first}, got {n}")
    return n


def fit_run_material(run, density: float | None = None, iters: int = 8, frames: int | None = None,
                     source: str = "fit", progress: bool = False, init: Material | None = None,
                     first: int = 0, prior_std="default") -> dict:
    """Fit the clothing material of the finished fit ``run`` (a FittedRun) to its reconstructed
    clothing (``source`` "fit") or to the subject's true garment motion ("truth"), with the
    areal ``density`` kg/m^2 held (default: the default material's). Returns the
    material.json contents: {'material', 'fit' (MaterialFit.to_json), 'trajectory',
    'frames', 'density_held', 'fps', 'prior'}. The trajectory is frames first..first+frames-1
    (default all the fit used). The fit is the MAP estimate with a prior on each log
    stiffness/density ratio centred on ``init`` (default the default Material) with std
    ``prior_std`` (log units; "default": :data:`pica_ti.cloth.material_fit.PRIOR_STD` = log 3;
    None or inf: no prior, the unregularised fit)."""
    from pica_ti.cloth.material_fit import PRIOR_STD, fit_material

    if source not in TRAJECTORIES:
        raise PicaError(f"--trajectory: expected one of {', '.join(TRAJECTORIES)}, got {source!r}")
    av = run.avatar
    ck = run.root / "avatar.pt"
    n = material_window(run, frames, first)
    base = init or Material()
    rho = float(density) if density is not None else base.density
    start = replace(base, density=rho, stretch=base.stretch / base.density * rho, shear=base.shear / base.density * rho,
                    bending=base.bending / base.density * rho)  # the same ratios at the held density
    L = avatar_layers(av, "rest")
    if source == "fit":
        model = ClothModel.from_mesh(CLOTHING, L.cloth_rest, L.cloth_faces, L.pinned, L.cloth_weights, start)
    else:  # the true garment: the subject's template, its own weights and pins
        model = true_garment_model(run, av, start)
    if model.pinned.all():
        raise PicaError(f"{ck}: every clothing vertex is pinned; nothing moves by physics, so no material to fit")
    if source == "fit":
        cloth, body, G = reconstructed_trajectory(av, n, first)
    else:
        cloth, body, G = true_trajectory(run, av, n, first, garment_vertices=model.num_vertices)
    faces = L.body_faces
    model.body_proxy = body_proxy_faces(model, G, body, faces)
    fps = float(run.subject_meta().get("fps", 30.0)) if run.subject_root is not None else 30.0
    bframes = [BodyFrame(body[t], faces, G[t]) for t in range(n)]
    if isinstance(prior_std, str) and prior_std == "default":
        prior_std = PRIOR_STD
    fit = fit_material(model, bframes, cloth, 1.0 / fps, density=rho, init=start, iters=iters, progress=progress,
                       prior_std=prior_std)
    rep = fit.to_json()
    return {"material": asdict(fit.material), "fit": rep, "trajectory": source, "frames": n,
            "first_frame": first,
            "density_held": rho, "fps": fps,
            "prior": {**rep["prior"], "note": "Gaussian prior on log(stiffness/density) per ratio, centred on the "
                                              "start material; std_log null: no prior (unregularised fit)"},
            "note": "the areal density is held, not fitted: scaling density and stiffness together leaves the "
                    "motion unchanged except through contact"}
