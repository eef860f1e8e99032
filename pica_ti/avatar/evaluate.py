"""Novel-motion evaluation against the truth of a synthetic subject.

A subject made with ``tools/make_subject.py --test-motion NAME`` holds, in ``test/NAME/``,
the images, masks and true garment meshes of a motion the fit never saw. The avatar is
animated through that motion three ways and each is scored per frame:

* ``physics``: the clothing simulated from its reconstruction (:mod:`pica_ti.avatar.animate`);
* ``lbs``: the clothing moved by LBS alone from the same start (what a pose-driven avatar
  without a deformation model does);
* ``nearest``: the avatar's own frame-conditioned deformation (Eq. 7) and colour embedding of
  the training frame whose body pose is nearest (joint rotations, the root's left out),
  posed by LBS (what a pose-conditioned avatar does, at best, with the frames it has);
* ``oracle`` (only when asked for): the true garment surface carrying the avatar's clothing
  Gaussians, each clothing vertex bound at frame 0 to its nearest point of the true garment
  (barycentric) and moved with it; the body by LBS. It bounds what better clothing geometry
  alone can buy in the image scores: what is left is the avatar's appearance and body. Its
  clothing error is the surface (chamfer) distance, as its vertices have no counterpart.

Scores: masked PSNR and SSIM (over the union of the true mask and the rendered alpha, both
> 0.5), the clothing's vertex error (mm, mean distance to the true garment: per vertex when
the meshes share a topology, else the two-sided mean distance to the other surface), the
share of clothing vertices inside the body and the largest edge stretch. Where the subject has
clothing labels, the masked squared error is also split by where the truth puts each pixel
(:func:`region_errors`): true clothing, true body, and spill (rendered alpha over the true
background); ``psnr_cloth`` is the PSNR over the true clothing pixels alone.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from pica_ti.avatar.animate import CLOTHING, AvatarLayers, avatar_layers, body_frames, check_motion, render_frames, \
    simulate_avatar
from pica_ti.avatar.losses import ssim_map
from pica_ti.body.motion import Motion
from pica_ti.body.rig import linear_blend_skinning
from pica_ti.cloth.model import ClothModel
from pica_ti.errors import PicaError
from pica_ti.mesh.query import TriangleMeshQuery
from pica_ti.sim.metrics import BodySignedDistance, frame_metrics

METHODS = ("physics", "lbs", "nearest", "oracle")
#: the methods evaluate runs unless told otherwise (the oracle is a diagnostic bound)
DEFAULT_METHODS = ("physics", "lbs", "nearest")
#: the region split of :func:`region_errors`
REGIONS = ("cloth", "body", "spill")
#: alpha / mask level above which a pixel belongs to the person in the masked scores
MASK_LEVEL = 0.5


# ----------------------------------------------------------------------------- scores
def union_mask(mask: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(H,W) bool: the true mask (H,W in [0,1]) or the rendered alpha above MASK_LEVEL."""
    return (np.asarray(mask) > MASK_LEVEL) | (np.asarray(alpha) > MASK_LEVEL)


def masked_psnr(img: np.ndarray, gt: np.ndarray, region: np.ndarray) -> float:
    """PSNR (dB) of img against gt, (H,W,3) in [0,1], over the pixels of region (H,W) bool
    (every channel); inf when they agree there, nan for an empty region."""
    if not region.any():
        return math.nan
    d = (np.asarray(img, np.float64) - np.asarray(gt, np.float64))[region]
    mse = float((d * d).mean())
    return math.inf if mse == 0 else -10.0 * math.log10(mse)


def region_errors(img: np.ndarray, gt: np.ndarray, mask: np.ndarray, label: np.ndarray,
                  alpha: np.ndarray) -> dict:
    """Squared error of img against gt (H,W,3) in [0,1] summed over the channels and pixels of
    each region, and the region's pixel count: 'cloth' (true mask and true clothing label,
    both (H,W) in [0,1], above MASK_LEVEL), 'body' (true mask, not clothing) and 'spill'
    (rendered alpha (H,W) above MASK_LEVEL where the true mask is not). The three regions
    partition :func:`union_mask`. Returns {region: (sum of squared error, pixels)}."""
    m = np.asarray(mask) > MASK_LEVEL
    lab = np.asarray(label) > MASK_LEVEL
    se = ((np.asarray(img, np.float64) - np.asarray(gt, np.float64)) ** 2).sum(-1)
    out = {}
    for name, r in (("cloth", m & lab), ("body", m & ~lab), ("spill", (np.asarray(alpha) > MASK_LEVEL) & ~m)):
        out[name] = (float(se[r].sum()), int(r.sum()))
    return out


def psnr_of(sse: float, pixels: int, channels: int = 3) -> float:
    """PSNR (dB) of a summed squared error over ``pixels`` pixels of ``channels`` channels
    (values in [0,1]); nan for no pixels, inf for no error."""
    if pixels == 0:
        return math.nan
    mse = sse / (pixels * channels)
    return math.inf if mse == 0 else -10.0 * math.log10(mse)


def masked_ssim(img: np.ndarray, gt: np.ndarray, region: np.ndarray) -> float:
    """Mean SSIM (pica_ti.avatar.losses.ssim_map: 11-px Gaussian window, valid region) of img
    against gt (H,W,3) over the window centres that lie in region (H,W) bool; nan if none."""
    s = ssim_map(torch.as_tensor(np.asarray(img, np.float64)), torch.as_tensor(np.asarray(gt, np.float64)))
    s = s.numpy().mean(-1)
    h0 = (region.shape[0] - s.shape[0]) // 2
    w0 = (region.shape[1] - s.shape[1]) // 2
    r = region[h0:h0 + s.shape[0], w0:w0 + s.shape[1]]
    return float(s[r].mean()) if r.any() else math.nan


def surface_error_mm(x: np.ndarray, faces: np.ndarray, x_gt: np.ndarray, faces_gt: np.ndarray) -> float:
    """Clothing error in mm of mesh (x (N,3) m, faces) against the true mesh (x_gt, faces_gt):
    the mean vertex distance when both have the same vertices and faces, else the mean of
    the two one-sided mean point-to-surface distances."""
    if x.shape == x_gt.shape and np.array_equal(faces, faces_gt):
        return 1e3 * float(np.linalg.norm(x - x_gt, axis=1).mean())
    return chamfer_mm(x, faces, x_gt, faces_gt)


def chamfer_mm(x: np.ndarray, faces: np.ndarray, x_gt: np.ndarray, faces_gt: np.ndarray) -> float:
    """Two-sided chamfer distance in mm between meshes (x (N,3) m, faces) and (x_gt, faces_gt):
    the mean of the two one-sided mean vertex-to-surface distances (each vertex to the
    nearest point of the other surface, not only its vertices)."""
    a = np.abs(TriangleMeshQuery(x_gt, faces_gt).signed_distance(np.asarray(x, np.float64))[0]).mean()
    b = np.abs(TriangleMeshQuery(x, faces).signed_distance(np.asarray(x_gt, np.float64))[0]).mean()
    return 1e3 * float(0.5 * (a + b))


# ----------------------------------------------------------------------------- inputs
def load_test_motion(subject_root, name: str, frames: int | None = None):
    """(Subject of ``subject_root/test/NAME``, its Motion, the true garment trajectory (T,N,3)
    m, the true garment faces). PicaError naming what is missing."""
    from pica_ti.avatar.subject import load_subject

    root = Path(subject_root)
    tdir = root / "test" / name
    if not tdir.is_dir():
        have = sorted(p.name for p in (root / "test").iterdir() if p.is_dir()) if (root / "test").is_dir() else []
        raise PicaError(f"{tdir}: the subject has no test motion {name!r} (it has: {', '.join(have) or 'none'}; "
                        "make one with tools/make_subject.py --test-motion NAME)")
    sub = load_subject(tdir, frames=frames)
    traj = tdir / "gt" / "trajectory.npz"
    can = tdir / "gt" / "canonical.npz"
    for f in (traj, can):
        if not f.is_file():
            raise PicaError(f"{f}: missing (the test motion's ground truth)")
    g = (sub.meta.get("garment") or {}).get("name")
    z, c = np.load(traj), np.load(can)
    if g not in z or f"{g}_faces" not in c:
        raise PicaError(f"{traj}: no trajectory for the garment {g!r} that subject.json names")
    motion = Motion(sub.bone_names, sub.rotvec, sub.root_translation, float(sub.meta.get("fps", 30.0)), name)
    return sub, motion, np.asarray(z[g][:sub.frames], np.float64), np.asarray(c[f"{g}_faces"], np.int64)


def nearest_training_frames(av, motion: Motion, n: int) -> np.ndarray:
    """(n,) index of the training frame whose fitted pose is nearest each motion frame's
    (Euclidean over the joint rotation vectors, the root bone left out)."""
    train = av.corrected_poses()[0].detach().double().numpy()[:, 1:].reshape(av.frames, -1)
    test = np.asarray(motion.rotvec[:n], np.float64)[:, 1:].reshape(n, -1)
    d = ((test[:, None, :] - train[None]) ** 2).sum(-1)
    return d.argmin(1)


def oracle_geometry(start: np.ndarray, gt: np.ndarray, gt_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The true garment trajectory gt (T,M,3) m with faces gt_faces (F,3) sampled at the
    clothing vertices: each vertex of ``start`` (N,3), the avatar's clothing at frame 0, bound
    to its nearest point of gt[0] by face and barycentric coordinates. Returns the samples
    (T,N,3) m and each vertex's binding distance (N,) m (large where the avatar's clothing lies
    off the true garment, and several vertices may then bind to one border)."""
    c = TriangleMeshQuery(gt[0], gt_faces).closest(np.asarray(start, np.float64))
    return np.einsum("nk,tnkd->tnd", c["bary"], gt[:, gt_faces[c["face"]]]), c["distance"]


@torch.no_grad()
def baseline_geometry(av, layers: AvatarLayers, motion: Motion, n: int, method: str):
    """(body_x (n,V,3), cloth_x (n,Nc,3) m, frame_of) of baseline ``method`` ('lbs' or
    'nearest'); frame_of(t) the training frame whose colour embedding frame t uses."""
    G, body_x = body_frames(layers, av, motion, n)
    w = torch.from_numpy(layers.cloth_weights)
    if method == "lbs":
        cloth = linear_blend_skinning(torch.from_numpy(layers.cloth_start), w, G).numpy()
        return body_x, cloth, None
    near = nearest_training_frames(av, motion, n)
    bw = torch.from_numpy(layers.body_weights)
    bx, cx = [], []
    for t in range(n):
        b, c = av.canonical(int(near[t]))
        bx.append(linear_blend_skinning(b.double(), bw, G[t:t + 1])[0].numpy())
        cx.append(linear_blend_skinning(c.double(), w, G[t:t + 1])[0].numpy())
    return np.stack(bx), np.stack(cx), lambda t: int(near[t])


# ----------------------------------------------------------------------------- the evaluation
def evaluate_motion(av, subject_root, name: str, material, stepper: str = "classical", frames: int | None = None,
                    views: list[str] | None = None, methods=DEFAULT_METHODS, out=None, progress: bool = False,
                    start: str = "reconstruction") -> dict:
    """Animate ``av`` through test motion ``name`` of the subject at ``subject_root`` with
    each of ``methods`` and score it against the truth (module docstring), from the test
    subject's held-out views (``views``: names; default its holdout, else all). With
    ``out`` (a folder that exists), also writes curves.png (per-frame clothing error and
    masked PSNR) and strip.png (render | truth | 4x error, middle frame, one row a method).
    ``start``: what the clothing starts from (:func:`pica_ti.avatar.animate.avatar_layers`).
    Returns the report: per method the per-frame scores and their means."""
    sub, motion, gt, gt_faces = load_test_motion(subject_root, name, frames)
    check_motion(motion, av, f"{Path(subject_root) / 'test' / name / 'poses.npz'}")
    n = sub.frames
    if n < 2:
        raise PicaError(f"test motion {name!r}: needs at least 2 frames, has {n}")
    sel = views or sub.holdout or sub.views
    idx = []
    for v in sel:
        if v not in sub.views:
            raise PicaError(f"--views: the test subject has no view {v!r} (views: {', '.join(sub.views)})")
        idx.append(sub.views.index(v))
    cams = [sub.cameras[i] for i in idx]
    bg = sub.meta.get("background")
    layers = avatar_layers(av, start)
    fps = float(sub.meta.get("fps", 30.0))
    report = {"motion": name, "frames": n, "views": list(sel), "stepper": stepper, "start": start,
              "material": {k: getattr(material, k) for k in ("density", "stretch", "shear", "bending", "damping",
                                                             "friction")},
              "methods": {}}
    strips = {}
    mid = n // 2
    for method in methods:
        if method == "physics":
            sim = simulate_avatar(av, motion, material, stepper, n, fps, progress=progress, layers=layers)
            body_x, cloth_x, frame_of = sim["body_x"], sim["cloth_x"], None
            model = sim["setup"].models[0]
        elif method in ("lbs", "nearest"):
            body_x, cloth_x, frame_of = baseline_geometry(av, layers, motion, n, method)
            model = None
        elif method == "oracle":
            body_x, lbs_x, frame_of = baseline_geometry(av, layers, motion, n, "lbs")
            (cloth_x, bind), model = oracle_geometry(lbs_x[0], gt, gt_faces), None
        else:
            raise PicaError(f"unknown evaluation method {method!r} (expected one of {', '.join(METHODS)})")
        model = model or ClothModel.from_mesh(CLOTHING, layers.cloth_rest, layers.cloth_faces, layers.pinned)
        rows = []
        poses = np.asarray(motion.rotvec[:n], np.float64)
        sdf = None
        split = {r: [0.0, 0] for r in REGIONS}
        for t, imgs, alphas, _, _ in render_frames(av, body_x, cloth_x, poses, cams, bg, frame_of,
                                                  progress=progress, desc=f"evaluate [{method}]"):
            ps, ss, cl = [], [], [0.0, 0]
            for k, i in enumerate(idx):
                truth = sub.image(i, t)
                region = union_mask(sub.masks[i, t] / 255.0, alphas[k])
                ps.append(masked_psnr(imgs[k], truth, region))
                ss.append(masked_ssim(imgs[k], truth, region))
                if sub.labels is not None:
                    for r, (e, c) in region_errors(imgs[k], truth, sub.masks[i, t] / 255.0, sub.labels[i, t] / 255.0,
                                                   alphas[k]).items():
                        split[r][0] += e
                        split[r][1] += c
                        if r == "cloth":
                            cl[0] += e
                            cl[1] += c
                if t == mid and k == 0:
                    strips[method] = (imgs[k], truth)
            if sdf is None:
                sdf = BodySignedDistance(layers.body_faces, len(body_x[t]))
            fm = frame_metrics(cloth_x[max(t - 1, 0)], cloth_x[t], 1.0 / fps, model.edges, model.rest_lengths,
                               body_x[t], layers.body_faces, sdf)  # against the animated body
            rows.append({"frame": t, "psnr_masked": float(np.mean(ps)), "ssim_masked": float(np.mean(ss)),
                         **({"psnr_cloth": psnr_of(*cl)} if sub.labels is not None else {}),
                         # the oracle's vertices are not in correspondence with the truth's: surface distance
                         "cloth_error_mm": (chamfer_mm if method == "oracle" else surface_error_mm)(
                             cloth_x[t], layers.cloth_faces, gt[t], gt_faces),
                         "penetration_fraction": fm["penetration_fraction"], "stretch_max": fm["stretch_max"]})
        keys = ("psnr_masked", "ssim_masked", "cloth_error_mm", "penetration_fraction") \
            + (("psnr_cloth",) if sub.labels is not None else ())
        # nanmean: a frame whose views show no true clothing has no clothing-pixel PSNR
        report["methods"][method] = {"mean": {k: float((np.nanmean if k == "psnr_cloth" else np.mean)(
                                                  [r[k] for r in rows])) for k in keys},
                                     "stretch_max": float(max(r["stretch_max"] for r in rows)),
                                     "per_frame": rows}
        if method == "oracle":
            report["methods"][method]["binding_mm"] = {"mean": 1e3 * float(bind.mean()), "max": 1e3 * float(bind.max())}
        if sub.labels is not None:
            # pooled over every frame and view: which pixels the masked error comes from
            report["methods"][method]["regions"] = {
                r: {"mse": e / (3 * c) if c else math.nan, "pixels": c, "psnr": psnr_of(e, c)}
                for r, (e, c) in split.items()}
    if "physics" in report["methods"]:
        p = report["methods"]["physics"]["mean"]
        report["physics_vs"] = {m: {"cloth_error_mm": report["methods"][m]["mean"]["cloth_error_mm"] - p["cloth_error_mm"],
                                    "psnr_masked_db": p["psnr_masked"] - report["methods"][m]["mean"]["psnr_masked"],
                                    **({"psnr_cloth_db": p["psnr_cloth"] - report["methods"][m]["mean"]["psnr_cloth"]}
                                       if "psnr_cloth" in p else {})}
                                for m in report["methods"] if m not in ("physics", "oracle")}  # a bound, not a baseline
    if out is not None:
        write_figures(report, strips, Path(out))
    return report


def write_figures(report: dict, strips: dict, out: Path) -> None:
    """out/curves.png and out/strip.png of an :func:`evaluate_motion` report (atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pica_ti.io import atomic_path, write_png

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for m, r in report["methods"].items():
        f = [x["frame"] for x in r["per_frame"]]
        ax[0].plot(f, [x["cloth_error_mm"] for x in r["per_frame"]], label=m)
        ax[1].plot(f, [x["psnr_masked"] for x in r["per_frame"]], label=m)
    ax[0].set(xlabel="frame", ylabel="clothing vertex error (mm)", title=f"test motion {report['motion']!r}")
    ax[1].set(xlabel="frame", ylabel="masked PSNR (dB)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend()
    fig.tight_layout()
    with atomic_path(out / "curves.png", ".png") as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    if strips:
        rows = [np.concatenate([img, truth, np.clip(4 * np.abs(img - truth), 0, 1)], 1) for img, truth in strips.values()]
        write_png(out / "strip.png", np.concatenate(rows, 0))
