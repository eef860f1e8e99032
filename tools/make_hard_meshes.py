#!/usr/bin/env python
"""Regenerate the garment meshes of the hard-case scenes (deterministic).

    python tools/make_hard_meshes.py [--out pica_ti/scenes/hard/meshes]

needle_skirt.obj: the default skirt with 40 edges split 1% from one end, which leaves
needle triangles of aspect ratio (longest edge over shortest altitude) above 50.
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "pica_ti" / "scenes" / "hard" / "meshes"))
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
