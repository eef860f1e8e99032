"""Taichi tile rasteriser for 3D Gaussian splatting: forward and handwritten backward.

Pipeline (after 3D Gaussian splatting, Kerbl et al. 2023, and gsplat's per-stage structure):

1. :func:`project` (parallel over camera x Gaussian): camera-space mean, EWA covariance
   ``J W Sigma W^T J^T + 0.3 I`` with the x/z, y/z entries of J clamped to 15 % of the image
   beyond each edge, conic, opacity ``sigmoid(logit)``, near-plane culling, the tile
   rectangle of the 3-sigma (opacity-limited) ellipse's bounding box, and per-tile counts
   (integer atomics).
2. host side (:mod:`pica_ti.splat.render`): depth order of the visible Gaussians per camera and
   prefix sums (numpy on the CPU, torch on CUDA).
3. :func:`fill_tiles` (parallel over cameras, serial over Gaussians in depth order): one
   entry per (tile, Gaussian), in depth order inside each tile, plus a back-pointer from each
   Gaussian's slots to its entries, so no sort over the entries is needed.
4. :func:`raster_forward` (parallel over camera x tile): the tile's list is walked once,
   front to back; each entry visits only the rows and pixel spans its ellipse may cover
   (solved analytically, then the exact per-pixel test), so each pixel still blends its
   Gaussians in depth order; the tile stops once every pixel is saturated.
5. :func:`raster_backward` (parallel over camera x tile): the same walk back to front from
   the last blended entry; each entry's gradient is summed over its pixels in registers and
   written once into a per-entry buffer only its tile owns (no atomics). Then
   :func:`project_backward` (parallel over Gaussians) sums each Gaussian's entries through
   the back-pointers and applies the projection chain rule, accumulating over cameras
   locally (no atomics).

Pixel (px, py) has its centre at (px + 0.5, py + 0.5) in the coordinates of K. Rotations
enter as row-major 3x3 matrices (N, 9); :func:`quat_to_rotmat` and its VJP convert wxyz
quaternions (normalised inside, with the normalisation's gradient).

A pixel blends Gaussian i iff ``power = -0.5 d^T Q d`` lies in [-4.5, 0] (inside the 3-sigma
ellipse) and ``alpha = min(0.99, o exp(power)) >= 1/255``; it stops before the Gaussian that
would bring the transmittance under 1e-4. These tests do not depend on the tiling, so the
dense reference (:mod:`pica_ti.splat.reference`) applies exactly the same masks.

All float arrays use the runtime precision (:func:`pica_ti.runtime.real`); integer arrays are
int32. Kernels are compiled on first call, after :func:`pica_ti.runtime.ensure`.
"""

import taichi as ti

TILE = 16
DILATION = 0.3            # px^2 added to both diagonal entries of the 2D covariance
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
SIGMA_CUT = 3.0
POWER_MIN = -0.5 * SIGMA_CUT * SIGMA_CUT
CLAMP_MARGIN = 0.15       # J's x/z, y/z clamp: this fraction of the image size beyond each edge
FAR_DEPTH = 1e30          # depth written for culled Gaussians (sorts last)
NPROJ = 9                 # per (camera, Gaussian): u, v, A, B, C, o, z, x and y half extents
N_GEOM = 7                # per-entry gradient slots after the features: depth, u, v, A, B, C, opacity

# ndarray arguments by rank (the dtype is the runtime precision for floats, int32 otherwise)
A1 = ti.types.ndarray(ndim=1)
A2 = ti.types.ndarray(ndim=2)
A3 = ti.types.ndarray(ndim=3)
A4 = ti.types.ndarray(ndim=4)


# ----------------------------------------------------------------------------- quaternions
@ti.kernel
def quat_to_rotmat(q: A2, R: A2, n: ti.i32):
    """q (n,4) wxyz, any non-zero norm -> R (n,9) row-major rotation of q/|q|."""
    for i in range(n):
        w, x, y, z = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        inv = 1.0 / ti.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w * inv, x * inv, y * inv, z * inv
        R[i, 0] = 1.0 - 2.0 * (y * y + z * z)
        R[i, 1] = 2.0 * (x * y - w * z)
        R[i, 2] = 2.0 * (x * z + w * y)
        R[i, 3] = 2.0 * (x * y + w * z)
        R[i, 4] = 1.0 - 2.0 * (x * x + z * z)
        R[i, 5] = 2.0 * (y * z - w * x)
        R[i, 6] = 2.0 * (x * z - w * y)
        R[i, 7] = 2.0 * (y * z + w * x)
        R[i, 8] = 1.0 - 2.0 * (x * x + y * y)


@ti.kernel
def quat_to_rotmat_vjp(q: A2, dR: A2, dq: A2, n: ti.i32):
    """Given dL/dR (n,9) for R = rotmat(q/|q|), write dL/dq (n,4)."""
    for i in range(n):
        w0, x0, y0, z0 = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        nrm = ti.sqrt(w0 * w0 + x0 * x0 + y0 * y0 + z0 * z0)
        w, x, y, z = w0 / nrm, x0 / nrm, y0 / nrm, z0 / nrm
        g00, g01, g02 = dR[i, 0], dR[i, 1], dR[i, 2]
        g10, g11, g12 = dR[i, 3], dR[i, 4], dR[i, 5]
        g20, g21, g22 = dR[i, 6], dR[i, 7], dR[i, 8]
        dw = 2.0 * (-z * g01 + y * g02 + z * g10 - x * g12 - y * g20 + x * g21)
        dx = 2.0 * (y * g01 + z * g02 + y * g10 - 2.0 * x * g11 - w * g12 + z * g20 + w * g21 - 2.0 * x * g22)
        dy = 2.0 * (-2.0 * y * g00 + x * g01 + w * g02 + x * g10 + z * g12 - w * g20 + z * g21 - 2.0 * y * g22)
        dz = 2.0 * (-2.0 * z * g00 - w * g01 + x * g02 + w * g10 - 2.0 * z * g11 + y * g12 + x * g20 + y * g21)
        dot = dw * w + dx * x + dy * y + dz * z
        dq[i, 0] = (dw - dot * w) / nrm
        dq[i, 1] = (dx - dot * x) / nrm
        dq[i, 2] = (dy - dot * y) / nrm
        dq[i, 3] = (dz - dot * z) / nrm


# ----------------------------------------------------------------------------- projection
@ti.func
def _camera(view: ti.template(), intr: ti.template(), ci):
    Rc = ti.Matrix([[view[ci, 0], view[ci, 1], view[ci, 2]],
                    [view[ci, 3], view[ci, 4], view[ci, 5]],
                    [view[ci, 6], view[ci, 7], view[ci, 8]]])
    tc = ti.Vector([view[ci, 9], view[ci, 10], view[ci, 11]])
    return Rc, tc, intr[ci, 0], intr[ci, 1], intr[ci, 2], intr[ci, 3]


@ti.func
def _gaussian(means: ti.template(), scales: ti.template(), rot: ti.template(), g):
    mu = ti.Vector([means[g, 0], means[g, 1], means[g, 2]])
    s = ti.Vector([scales[g, 0], scales[g, 1], scales[g, 2]])
    Rg = ti.Matrix([[rot[g, 0], rot[g, 1], rot[g, 2]],
                    [rot[g, 3], rot[g, 4], rot[g, 5]],
                    [rot[g, 6], rot[g, 7], rot[g, 8]]])
    return mu, s, Rg


@ti.func
def _clamp_limits(fx, fy, cx, cy, W, H):
    mx = CLAMP_MARGIN * W
    my = CLAMP_MARGIN * H
    return (-cx - mx) / fx, (W - cx + mx) / fx, (-cy - my) / fy, (H - cy + my) / fy


@ti.func
def _jacobian(t, fx, fy, lox, hix, loy, hiy):
    """EWA Jacobian with clamped x/z, y/z; also returns the clamped ratios and the flags."""
    iz = 1.0 / t.z
    rx = t.x * iz
    ry = t.y * iz
    ux = ti.min(ti.max(rx, lox), hix)
    uy = ti.min(ti.max(ry, loy), hiy)
    J = ti.Matrix([[fx * iz, 0.0, -fx * ux * iz],
                   [0.0, fy * iz, -fy * uy * iz]])
    return J, iz, ux, uy, (rx >= lox and rx <= hix), (ry >= loy and ry <= hiy)


@ti.kernel
def project(means: A2, scales: A2, rot: A2, logits: A1, view: A2, intr: A2,
            proj: A3, depth: A2, rect: A3, ntile: A2, tile_count: A1,
            W: ti.i32, H: ti.i32, near: float, n_g: ti.i32, n_cam: ti.i32):
    """Per (camera, Gaussian): proj (n_cam,N,9) = [u, v, A, B, C, o, z, ex, ey] (pixels, conic
    px^-2, opacity, camera z m, half extents of the cut-off ellipse in px), depth (n_cam,N) camera z in metres (FAR_DEPTH if culled), rect (n_cam,N,4)
    tile x0, y0, x1, y1 (exclusive), ntile (n_cam,N) tiles touched (0 = culled); adds each
    touched tile to tile_count (n_cam * tiles,) (must start at zero)."""
    tiles_x = (W + TILE - 1) // TILE
    tiles_y = (H + TILE - 1) // TILE
    for ci, g in ti.ndrange(n_cam, n_g):
        Rc, tc, fx, fy, cx, cy = _camera(view, intr, ci)
        mu, s, Rg = _gaussian(means, scales, rot, g)
        t = Rc @ mu + tc
        visible = False
        x0 = 0
        y0 = 0
        x1 = 0
        y1 = 0
        if t.z > near:
            lox, hix, loy, hiy = _clamp_limits(fx, fy, cx, cy, W, H)
            J, iz, ux, uy, inx, iny = _jacobian(t, fx, fy, lox, hix, loy, hiy)
            M = Rg @ ti.Matrix([[s[0], 0.0, 0.0], [0.0, s[1], 0.0], [0.0, 0.0, s[2]]])
            T2 = J @ (Rc @ M)            # 2x3, Sigma2D = T2 T2^T
            S2 = T2 @ T2.transpose()
            a = S2[0, 0] + DILATION
            b = S2[0, 1]
            c = S2[1, 1] + DILATION
            det = a * c - b * b
            o = 1.0 / (1.0 + ti.exp(-logits[g]))
            if det > 0.0 and o >= ALPHA_MIN:
                u = fx * t.x * iz + cx
                v = fy * t.y * iz + cy
                k = ti.min(SIGMA_CUT, ti.sqrt(2.0 * ti.log(ti.max(o / ALPHA_MIN, 1.0))))
                ex = k * ti.sqrt(a) + 0.5
                ey = k * ti.sqrt(c) + 0.5
                fx0 = ti.min(ti.max(ti.floor((u - ex - 0.5) / TILE), 0.0), float(tiles_x))
                fx1 = ti.min(ti.max(ti.floor((u + ex - 0.5) / TILE) + 1.0, 0.0), float(tiles_x))
                fy0 = ti.min(ti.max(ti.floor((v - ey - 0.5) / TILE), 0.0), float(tiles_y))
                fy1 = ti.min(ti.max(ti.floor((v + ey - 0.5) / TILE) + 1.0, 0.0), float(tiles_y))
                x0, x1, y0, y1 = ti.cast(fx0, ti.i32), ti.cast(fx1, ti.i32), ti.cast(fy0, ti.i32), ti.cast(fy1, ti.i32)
                if x1 > x0 and y1 > y0:
                    visible = True
                    inv = 1.0 / det
                    proj[ci, g, 0] = u
                    proj[ci, g, 1] = v
                    proj[ci, g, 2] = c * inv
                    proj[ci, g, 3] = -b * inv
                    proj[ci, g, 4] = a * inv
                    proj[ci, g, 5] = o
                    proj[ci, g, 6] = t.z
                    proj[ci, g, 7] = (k * ti.sqrt(a)) * 1.0001 + 1e-3       # ellipse half extents (px)
                    proj[ci, g, 8] = (k * ti.sqrt(c)) * 1.0001 + 1e-3
        if visible:
            depth[ci, g] = t.z
            rect[ci, g, 0] = x0
            rect[ci, g, 1] = y0
            rect[ci, g, 2] = x1
            rect[ci, g, 3] = y1
            ntile[ci, g] = (x1 - x0) * (y1 - y0)
            base = ci * tiles_x * tiles_y
            for ty in range(y0, y1):
                for tx in range(x0, x1):
                    ti.atomic_add(tile_count[base + ty * tiles_x + tx], 1)
        else:
            depth[ci, g] = FAR_DEPTH
            ntile[ci, g] = 0
            for j in ti.static(range(NPROJ)):
                proj[ci, g, j] = 0.0
            for j in ti.static(range(4)):
                rect[ci, g, j] = 0


@ti.kernel
def fill_tiles(order: A2, nvis: A1, ntile: A2, rect: A3, goff: A2, cursor: A1, glist: A1, backptr: A1,
               n_cam: ti.i32, tiles_x: ti.i32, tiles_per_cam: ti.i32):
    """Per camera (parallel), its nvis[ci] visible Gaussians in depth order (order
    (n_cam,N), first nvis[ci] used): append g to each
    touched tile's list at cursor[tile] (cursor (n_cam*tiles,) starts at the tile offsets),
    and record the entry position in backptr[goff[ci, g] + j] for its j-th tile."""
    for ci in range(n_cam):
        for r in range(nvis[ci]):
            g = order[ci, r]
            if ntile[ci, g] > 0:
                base = goff[ci, g]
                j = 0
                for ty in range(rect[ci, g, 1], rect[ci, g, 3]):
                    for tx in range(rect[ci, g, 0], rect[ci, g, 2]):
                        tile = ci * tiles_per_cam + ty * tiles_x + tx
                        pos = cursor[tile]
                        glist[pos] = g
                        backptr[base + j] = pos
                        cursor[tile] = pos + 1
                        j += 1


# ----------------------------------------------------------------------------- blending
@ti.func
def _span(c, h, lo_clip, hi_clip):
    """Pixel indices [lo, hi] (clipped) whose centres (i + 0.5) may lie in [c - h, c + h]."""
    lo = ti.cast(ti.max(ti.floor(c - h - 0.5), float(lo_clip)), ti.i32)
    hi = ti.cast(ti.min(ti.ceil(c + h - 0.5), float(hi_clip)), ti.i32)
    return lo, hi


@ti.kernel
def raster_forward(proj: A3, feat: A2, bg: A1, tile_start: A1, glist: A1, ent: A2,
                   out_col: A4, out_lab: A3, out_depth: A3, out_alpha: A3, out_T: A3, out_last: A3,
                   out_count: A3, W: ti.i32, H: ti.i32, tiles_x: ti.i32, tiles_per_cam: ti.i32, n_cam: ti.i32,
                   C: ti.template(), HAS_LABEL: ti.template()):
    """Front-to-back blending, parallel over (camera, tile). Inside a tile the list is walked
    once in depth order; each entry visits only the still-open pixels of its ellipse's
    bounding box (one bit mask per row; then the exact per-pixel test), so every pixel still
    sees its Gaussians front to back. The tile stops once all its pixels are saturated.

    proj (n_cam,N,NPROJ) from :func:`project`; feat (N, C + HAS_LABEL) colours then label;
    bg (C,). Packs each tile's entries' proj rows into ent (M,NPROJ) (reused by the backward).
    Writes out_col (n_cam,H,W,C) = sum w_i c_i + T bg; out_lab (n_cam,H,W) = sum w_i l_i
    (only with HAS_LABEL); out_depth (n_cam,H,W) expected depth sum w_i z_i / alpha (0 where
    alpha = 0); out_alpha = 1 - T; out_T final transmittance; out_last (int32) one past the
    last blended entry; out_count (int32) number of Gaussians blended."""
    for tid in range(n_cam * tiles_per_cam):
        ci = tid // tiles_per_cam
        tloc = tid % tiles_per_cam
        ty = tloc // tiles_x
        tx = tloc % tiles_x
        start = tile_start[tid]
        end = tile_start[tid + 1]
        for k in range(start, end):
            g = glist[k]
            for j in ti.static(range(NPROJ)):
                ent[k, j] = proj[ci, g, j]
        x0 = tx * TILE
        y0 = ty * TILE
        nx = ti.min(TILE, W - x0)
        ny = ti.min(TILE, H - y0)
        for lp in range(nx * ny):
            py = y0 + lp // nx
            px = x0 + lp % nx
            out_T[ci, py, px] = 1.0
            out_depth[ci, py, px] = 0.0
            out_last[ci, py, px] = start
            out_count[ci, py, px] = 0
            for c in ti.static(range(C)):
                out_col[ci, py, px, c] = 0.0
            if ti.static(HAS_LABEL):
                out_lab[ci, py, px] = 0.0
        n_open = nx * ny
        row_open = ti.Vector([0 for _ in ti.static(range(TILE))])    # bit lx set: pixel still open
        for r in range(ny):
            row_open[r] = (1 << nx) - 1
        for k in range(start, end):
            if n_open == 0:
                break
            u = ent[k, 0]
            v = ent[k, 1]
            A = ent[k, 2]
            B = ent[k, 3]
            Cc = ent[k, 4]
            r0, r1 = _span(v, ent[k, 8], y0, y0 + ny - 1)
            lo, hi = _span(u, ent[k, 7], x0, x0 + nx - 1)
            if lo <= hi:
                span = ((1 << (hi - lo + 1)) - 1) << (lo - x0)
                for py in range(r0, r1 + 1):
                    m = row_open[py - y0] & span
                    if m != 0:
                        pyf = py + 0.5
                        dy = v - pyf
                        for px in range(lo, hi + 1):
                            bit = 1 << (px - x0)
                            if m & bit != 0:
                                dx = u - (px + 0.5)
                                power = -0.5 * (A * dx * dx + Cc * dy * dy) - B * dx * dy
                                if power <= 0.0 and power >= POWER_MIN:
                                    alpha = ti.min(ALPHA_MAX, ent[k, 5] * ti.exp(power))
                                    if alpha >= ALPHA_MIN:
                                        T = out_T[ci, py, px]
                                        test_T = T * (1.0 - alpha)
                                        if test_T < T_MIN:
                                            row_open[py - y0] &= ~bit
                                            n_open -= 1
                                        else:
                                            w = alpha * T
                                            g = glist[k]
                                            for c in ti.static(range(C)):
                                                out_col[ci, py, px, c] += feat[g, c] * w
                                            if ti.static(HAS_LABEL):
                                                out_lab[ci, py, px] += feat[g, C] * w
                                            out_depth[ci, py, px] += ent[k, 6] * w
                                            out_T[ci, py, px] = test_T
                                            out_last[ci, py, px] = k + 1
                                            out_count[ci, py, px] += 1
        for lp in range(nx * ny):
            py = y0 + lp // nx
            px = x0 + lp % nx
            T = out_T[ci, py, px]
            a = 1.0 - T
            out_alpha[ci, py, px] = a
            if a > 0.0:
                out_depth[ci, py, px] = out_depth[ci, py, px] / a
            for c in ti.static(range(C)):
                out_col[ci, py, px, c] += T * bg[c]


@ti.kernel
def raster_backward(feat: A2, bg: A1, tile_start: A1, glist: A1, ent: A2,
                    out_T: A3, out_last: A3, out_depth: A3, g_col: A4, g_lab: A3, g_depth: A3, g_alpha: A3,
                    sT: A3, sB: A3, sK: A3, sD: A3, gbuf: A2,
                    W: ti.i32, H: ti.i32, tiles_x: ti.i32, tiles_per_cam: ti.i32, n_cam: ti.i32,
                    C: ti.template(), HAS_LABEL: ti.template()):
    """Back-to-front gradient walk, parallel over (camera, tile): the tile's list is walked
    once from the last blended entry down, each entry visiting the pixels it may cover, so
    every pixel sees its Gaussians back to front. Given dL/d of out_col (n_cam,H,W,C),
    out_lab, out_depth (expected depth) and out_alpha, writes gbuf (M, CF+7), CF = C +
    HAS_LABEL, per list entry: [dL/df (CF), dL/dz, dL/du, dL/dv, dL/dA, dL/dB, dL/dC, dL/do].
    Each entry belongs to one tile and its pixels are visited in one go, so its gradient is
    summed in registers and written once (no atomics, no zeroing pass). sT, sB, sK, sD
    (n_cam,H,W) are per-pixel scratch: running T, the blend of what lies behind (dotted with the
    gradient), the background/alpha term, and dL/d(accumulated depth)."""
    CF = ti.static(C + (1 if HAS_LABEL else 0))
    for tid in range(n_cam * tiles_per_cam):
        ci = tid // tiles_per_cam
        tloc = tid % tiles_per_cam
        ty = tloc // tiles_x
        tx = tloc % tiles_x
        start = tile_start[tid]
        end = tile_start[tid + 1]
        x0 = tx * TILE
        y0 = ty * TILE
        nx = ti.min(TILE, W - x0)
        ny = ti.min(TILE, H - y0)
        kmax = start
        row_kmax = ti.Vector([0 for _ in ti.static(range(TILE))])   # per row: max of the pixels' last
        for lp in range(nx * ny):
            py = y0 + lp // nx
            px = x0 + lp % nx
            kmax = ti.max(kmax, out_last[ci, py, px])
            row_kmax[lp // nx] = ti.max(row_kmax[lp // nx], out_last[ci, py, px])
            Tf = out_T[ci, py, px]
            a = 1.0 - Tf
            ga = g_alpha[ci, py, px]
            gdacc = 0.0
            if a > 0.0:
                # expected depth = D / a: dL/dD = g / a and dL/da gets -g depth / a
                gde = g_depth[ci, py, px]
                gdacc = gde / a
                ga -= gde * out_depth[ci, py, px] / a
            gbg = 0.0
            for c in ti.static(range(C)):
                gbg += g_col[ci, py, px, c] * bg[c]
            sT[ci, py, px] = Tf
            sB[ci, py, px] = 0.0
            sK[ci, py, px] = Tf * (gbg - ga)
            sD[ci, py, px] = gdacc
        for k in range(kmax, end):           # never blended into any pixel of this tile
            for j in ti.static(range(CF + N_GEOM)):
                gbuf[k, j] = 0.0
        for kk in range(start, kmax):
            k = kmax - 1 - (kk - start)
            u = ent[k, 0]
            v = ent[k, 1]
            A = ent[k, 2]
            B = ent[k, 3]
            Cc = ent[k, 4]
            o = ent[k, 5]
            z = ent[k, 6]
            g = glist[k]
            f = ti.Vector([feat[g, c] for c in ti.static(range(CF))])
            acc = ti.Vector([0.0 for _ in ti.static(range(CF + N_GEOM))])   # this entry's gradient
            r0, r1 = _span(v, ent[k, 8], y0, y0 + ny - 1)
            lo, hi = _span(u, ent[k, 7], x0, x0 + nx - 1)
            for py in range(r0, r1 + 1):
                if k >= row_kmax[py - y0]:
                    continue
                pyf = py + 0.5
                for px in range(lo, hi + 1):
                    if k < out_last[ci, py, px]:
                        dx = u - (px + 0.5)
                        dy = v - pyf
                        power = -0.5 * (A * dx * dx + Cc * dy * dy) - B * dx * dy
                        if power <= 0.0 and power >= POWER_MIN:
                            G = ti.exp(power)
                            raw = o * G
                            alpha = ti.min(ALPHA_MAX, raw)
                            if alpha >= ALPHA_MIN:
                                om = 1.0 - alpha
                                Ti = sT[ci, py, px] / om
                                w = alpha * Ti
                                gd = sD[ci, py, px]
                                cdot = gd * z
                                for c in ti.static(range(C)):
                                    gc = g_col[ci, py, px, c]
                                    cdot += gc * f[c]
                                    acc[c] += w * gc
                                if ti.static(HAS_LABEL):
                                    gl = g_lab[ci, py, px]
                                    cdot += gl * f[C]
                                    acc[C] += w * gl
                                acc[CF] += w * gd
                                behind = sB[ci, py, px]
                                dalpha = Ti * cdot - (behind + sK[ci, py, px]) / om
                                sB[ci, py, px] = behind + cdot * w
                                sT[ci, py, px] = Ti
                                if raw <= ALPHA_MAX:
                                    dp = alpha * dalpha
                                    acc[CF + 1] += -dp * (A * dx + B * dy)
                                    acc[CF + 2] += -dp * (B * dx + Cc * dy)
                                    acc[CF + 3] += -0.5 * dp * dx * dx
                                    acc[CF + 4] += -dp * dx * dy
                                    acc[CF + 5] += -0.5 * dp * dy * dy
                                    acc[CF + 6] += G * dalpha
            for j in ti.static(range(CF + N_GEOM)):
                gbuf[k, j] = acc[j]


@ti.kernel
def project_backward(means: A2, scales: A2, rot: A2, logits: A1, view: A2, intr: A2,
                     ntile: A2, goff: A2, backptr: A1, gbuf: A2,
                     d_means: A2, d_scales: A2, d_rot: A2, d_logits: A1, d_feat: A2,
                     W: ti.i32, H: ti.i32, n_g: ti.i32, n_cam: ti.i32, CF: ti.template()):
    """Per Gaussian (parallel): sum its entries of gbuf over tiles and cameras and apply the
    projection chain rule. Writes dL/d means (N,3), scales (N,3), rot (N,9 row-major),
    opacity logits (N,), features (N,CF)."""
    for g in range(n_g):
        mu, s, Rg = _gaussian(means, scales, rot, g)
        M = Rg @ ti.Matrix([[s[0], 0.0, 0.0], [0.0, s[1], 0.0], [0.0, 0.0, s[2]]])
        Sig = M @ M.transpose()
        dmu = ti.Vector([0.0, 0.0, 0.0])
        GSig = ti.Matrix.zero(float, 3, 3)
        dfe = ti.Vector([0.0 for _ in ti.static(range(CF))])
        do_sum = 0.0
        for ci in range(n_cam):
            n = ntile[ci, g]
            if n > 0:
                acc = ti.Vector([0.0 for _ in ti.static(range(CF + N_GEOM))])
                base = goff[ci, g]
                for j in range(n):
                    pos = backptr[base + j]
                    for c in ti.static(range(CF + N_GEOM)):
                        acc[c] += gbuf[pos, c]
                for c in ti.static(range(CF)):
                    dfe[c] += acc[c]
                dz_direct = acc[CF]
                du = acc[CF + 1]
                dv = acc[CF + 2]
                GQ = ti.Matrix([[acc[CF + 3], 0.5 * acc[CF + 4]], [0.5 * acc[CF + 4], acc[CF + 5]]])
                do_sum += acc[CF + 6]

                Rc, tc, fx, fy, cx, cy = _camera(view, intr, ci)
                t = Rc @ mu + tc
                lox, hix, loy, hiy = _clamp_limits(fx, fy, cx, cy, W, H)
                J, iz, ux, uy, inx, iny = _jacobian(t, fx, fy, lox, hix, loy, hiy)
                Sc = Rc @ Sig @ Rc.transpose()
                S2 = J @ Sc @ J.transpose()
                a = S2[0, 0] + DILATION
                b = S2[0, 1]
                c2 = S2[1, 1] + DILATION
                inv = 1.0 / (a * c2 - b * b)
                Q = ti.Matrix([[c2 * inv, -b * inv], [-b * inv, a * inv]])
                GS2 = -(Q @ GQ @ Q)
                GSc = J.transpose() @ GS2 @ J
                GJ = 2.0 * (GS2 @ J @ Sc)
                iz2 = iz * iz
                dt = ti.Vector([0.0, 0.0, dz_direct])
                # mean: u = fx x/z + cx, v = fy y/z + cy
                dt[0] += du * fx * iz
                dt[1] += dv * fy * iz
                dt[2] += -(du * fx * t.x + dv * fy * t.y) * iz2
                # J00 = fx/z, J11 = fy/z
                dt[2] += -(GJ[0, 0] * fx + GJ[1, 1] * fy) * iz2
                # J02 = -fx ux/z, ux = x/z unless clamped
                if inx:
                    dt[0] += -GJ[0, 2] * fx * iz2
                    dt[2] += 2.0 * GJ[0, 2] * fx * t.x * iz2 * iz
                else:
                    dt[2] += GJ[0, 2] * fx * ux * iz2
                if iny:
                    dt[1] += -GJ[1, 2] * fy * iz2
                    dt[2] += 2.0 * GJ[1, 2] * fy * t.y * iz2 * iz
                else:
                    dt[2] += GJ[1, 2] * fy * uy * iz2
                dmu += Rc.transpose() @ dt
                GSig += Rc.transpose() @ GSc @ Rc
        GM = 2.0 * (GSig @ M)
        for k in ti.static(range(3)):
            d_means[g, k] = dmu[k]
            d_scales[g, k] = Rg[0, k] * GM[0, k] + Rg[1, k] * GM[1, k] + Rg[2, k] * GM[2, k]
        for i in ti.static(range(3)):
            for k in ti.static(range(3)):
                d_rot[g, i * 3 + k] = GM[i, k] * s[k]
        o = 1.0 / (1.0 + ti.exp(-logits[g]))
        d_logits[g] = do_sum * o * (1.0 - o)
        for c in ti.static(range(CF)):
            d_feat[g, c] = dfe[c]
