#!/usr/bin/env python
"""Regenerate the garment meshes of the hard-case scenes (deterministic).

    python tools/make_hard_meshes.py [--out pica_ti/scenes/hard/meshes]
                                     [--placement-out pica_ti/scenes/placement/meshes]

hard/meshes/needle_skirt.obj: the default skirt with 40 edges split 1% from one end, which
leaves needle triangles of aspect ratio (longest edge over shortest altitude) above 50.

placement/meshes/ (the placement hard cases, scenes/placement/):
* skirt_squeezed.obj: the default skirt with its girth scaled by 0.7, over 3 cm inside;
* skirt_w02.obj, skirt_w09.obj: the default skirt cut for Anny bodies of weight 0.2 and 0.9;
* tshirt_tpose.obj: the default t-shirt posed into the T-pose (upper arms horizontal);
* skirt_defects.obj: the default skirt with 30 vertices duplicated (faces re-pointed to the
  copies), 12 zero-area faces, 5 duplicated faces and 4 unreferenced vertices;
* skirt_cm_zup.obj: the default skirt in centimetres with z up;
* skirt_waist_first.obj: the default skirt renumbered so its waistband loop comes first
  (pins given by index, 0..K-1; K is printed).
"""
import argparse
import sys
from pathlib import Path

# run from a checkout without installing too: the package sits one folder up
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from pathlib import Path

import numpy as np


def needle_skirt(seed: int = 0, splits: int = 40, t: float = 0.01):
    """(vertices, faces) of the default skirt with ``splits`` edges split at fraction t."""
    from pica_ti.mesh import topology as mesh_ops
    from pica_ti.body.rig import load_anny
    from pica_ti.cloth.garment import make_template

    body = load_anny({}, "notoes_collapse10pc")
    g = make_template("skirt", body)
    v, f = g.rest_vertices.copy(), g.faces.copy()
    rng = np.random.default_rng(seed)
    edges, counts = mesh_ops.edge_face_counts(f)
    interior = edges[counts == 2]
    chosen = interior[rng.choice(len(interior), size=splits * 3, replace=False)]
    used = set()
    v = list(v)
    f = [list(x) for x in f]
    done = 0
    for a, b in chosen:
        if done == splits or a in used or b in used:
            continue
        faces_ab = [i for i, tri in enumerate(f) if a in tri and b in tri]
        if len(faces_ab) != 2 or any(x in used for i in faces_ab for x in f[i]):
            continue
        p = len(v)
        v.append((1 - t) * v[a] + t * v[b])
        for i in faces_ab:
            tri = f[i]
            # replace triangle (a, b, c) in its orientation by (a, p, c) and (p, b, c)
            k = tri.index(a)
            if tri[(k + 1) % 3] == b:
                c = tri[(k + 2) % 3]
                f[i] = [a, p, c]
                f.append([p, b, c])
            else:
                c = tri[(k + 1) % 3]
                f[i] = [a, c, p]
                f.append([p, c, b])
            used.update(tri)
        done += 1
    v, f = np.asarray(v), np.asarray(f, np.int64)
    mesh_ops.validate_mesh(v, f, where="needle skirt")
    return v, f


def placement_meshes() -> dict:
    """name -> (vertices, faces) of the placement hard cases (module docstring)."""
    import torch

    from pica_ti.body.motion import static_pose
    from pica_ti.body.rig import linear_blend_skinning, load_anny
    from pica_ti.cloth.garment import make_template, top_loop

    body = load_anny({}, "notoes_collapse10pc")
    g = make_template("skirt", body)
    v, f = g.rest_vertices, g.faces
    out = {}
    c = v.mean(0)
    sq = v.copy()
    sq[:, [0, 2]] = c[[0, 2]] + 0.7 * (v[:, [0, 2]] - c[[0, 2]])
    out["skirt_squeezed"] = (sq, f)
    for w in (0.2, 0.9):
        b = load_anny({"weight": w}, "notoes_collapse10pc")
        gw = make_template("skirt", b, phenotype={"weight": w})
        out[f"skirt_w{int(round(w * 10)):02d}"] = (gw.rest_vertices, gw.faces)
    t = make_template("tshirt", body)
    rot = static_pose("tpose", body.bone_names, body.bone_heads.numpy())
    with torch.no_grad():
        G = body.transforms(torch.from_numpy(rot)[None].double())
        tp = linear_blend_skinning(torch.from_numpy(t.rest_vertices), torch.from_numpy(t.skin_weights).double(), G)
    out["tshirt_tpose"] = (tp[0].numpy(), t.faces)
    rng = np.random.default_rng(0)
    dv = list(v)
    df = f.copy()
    for i in rng.choice(len(v), 30, replace=False):  # a duplicate of vertex i takes some of its faces
        dv.append(v[i].copy())
        uses = np.argwhere(df == i)
        for r, k in uses[: max(1, len(uses) // 2)]:
            df[r, k] = len(dv) - 1
    zero = [[a, b, a] for a, b in df[rng.choice(len(df), 12, replace=False), :2]]  # repeated vertex: zero area
    dup = df[rng.choice(len(df), 5, replace=False)][:, ::-1]
    dv += [np.array([9.0, 9.0, 9.0]) + k for k in range(4)]  # unreferenced
    out["skirt_defects"] = (np.asarray(dv), np.concatenate([df, np.asarray(zero), dup]))
    out["skirt_cm_zup"] = (np.stack([v[:, 0], -v[:, 2], v[:, 1]], 1) * 100.0, f)  # y-up -> z-up, metres -> cm
    top = top_loop(v, f, body, "skirt")
    order = np.concatenate([top, np.setdiff1d(np.arange(len(v)), top)])
    inv = np.empty_like(order)
    inv[order] = np.arange(len(v))
    out["skirt_waist_first"] = (v[order], inv[f])
    print(f"skirt_waist_first.obj: pins 0..{len(top) - 1} are the waistband")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "pica_ti" / "scenes" / "hard" / "meshes"))
    ap.add_argument("--placement-out", default=str(Path(__file__).resolve().parent.parent / "pica_ti" / "scenes" /
                                                   "placement" / "meshes"))
    args = ap.parse_args(argv)
    import trimesh

    from pica_ti.io import atomic_path

    from pica_ti.mesh import topology as mesh_ops

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    v, f = needle_skirt()
    ar = mesh_ops.aspect_ratios(v, f)
    path = out / "needle_skirt.obj"
    with atomic_path(path, ".obj") as tmp:
        trimesh.Trimesh(v, f, process=False).export(tmp)
    print(f"{path}: {len(v)} vertices, {len(f)} faces, {int((ar > 50).sum())} faces with aspect ratio > 50 "
          f"(max {ar.max():.0f})")
    pout = Path(args.placement_out)
    pout.mkdir(parents=True, exist_ok=True)
    for name, (v, f) in placement_meshes().items():
        path = pout / f"{name}.obj"
        with atomic_path(path, ".obj") as tmp:
            # written by hand: trimesh's exporter would merge the duplicate vertices on purpose left in
            with open(tmp, "w") as fh:
                fh.write("".join(f"v {a:.7f} {b:.7f} {c:.7f}\n" for a, b, c in v))
                fh.write("".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f))
        print(f"{path}: {len(v)} vertices, {len(f)} faces")
    return 0


if __name__ == "__main__":
    sys.exit(main())
