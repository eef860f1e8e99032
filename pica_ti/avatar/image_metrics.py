"""Masked image metrics after ActorsHQ / HumanRF's evaluation protocol.

What the protocol does (read in ``synthesiaresearch/humanrf``, ``actorshq/evaluation/evaluate.py``,
functions ``evaluate``, ``crop_images_with_roi``, ``compute_psnr``, ``compute_ssim``,
``compute_lpips``; the validation path ``humanrf/trainer.py::evaluate_one_image`` does the same):

* box: ``cv2.boundingRect`` of the ground truth's 8-bit mask, i.e. the tightest box around the
  mask's non-zero pixels (threshold ``> 0``); both images and the mask are cropped to it;
* PSNR: squared error averaged over the 3 channels per pixel, then over the crop's pixels whose
  mask is ``> 0``, ``-10 log10(mse)`` (images in [0,1]);
* SSIM: ``skimage.metrics.structural_similarity(gt, pred, channel_axis=2)`` on the whole crop;
* LPIPS: ``lpips.LPIPS(net='alex', version='0.1')(gt, pred, normalize=True)`` on the whole crop
  (``normalize=True`` maps [0,1] to [-1,1]);
* background: nothing is recomposited inside the crop; ActorsHQ's RGB images ship with the
  background removed (black) and HumanRF renders its test images over black
  (``background_rgb = 0``), so the crop's non-mask pixels are black in the truth and whatever
  the renderer put there in the prediction. Per-frame values are averaged with ``np.mean``.

Here: :func:`crop_metrics` does the same, with these departures (all deliberate):

* mask level: a pixel is in the mask when its value is ``> level`` (default 0.5, the project's
  ``MASK_LEVEL``; anti-aliased masks would otherwise let their faint fringe set the box);
  ``level=0`` reproduces HumanRF's ``> 0`` exactly. uint8 masks/images are divided by 255.
* SSIM: the project's one SSIM, :func:`pica_ti.avatar.losses.ssim_map` (Wang et al. 2004:
  11-px Gaussian window, sigma 1.5, population covariance, C1/C2 from K = 0.01/0.03, data
  range 1), averaged over the valid window centres. That is skimage's
  ``gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1`` (which also
  averages over the pixels at least (win-1)//2 = 5 from the crop's edge), not skimage's
  default that HumanRF calls (7x7 uniform window, sample covariance): SSIM values here are
  not comparable digit for digit with published ActorsHQ tables.
* small crops: skimage raises on a crop smaller than its window, LPIPS' AlexNet on one smaller
  than 31 px. Here the box is grown, centred and shifted to stay inside the image, to at
  least ``SSIM_WINDOW`` (11) px a side for SSIM and ``LPIPS_MIN_SIDE`` (32) px for LPIPS
  (PSNR always uses the mask's own pixels). If the image itself is smaller, that metric is nan.
* empty mask: ``box`` is ``(0, 0, 0, 0)`` (as ``cv2.boundingRect`` gives), ``pixels`` 0 and
  every metric nan (HumanRF would crash or give nan); :func:`mean_metrics` skips nan values.
* LPIPS: any local TorchScript module (see :func:`pica_ti.avatar.losses.load_perceptual` and
  docs/metrics.md) is fed the crop scaled to [-1,1] by :func:`pica_ti.avatar.losses.perceptual`
  (the same as ``normalize=True``), in the net's own dtype and device.

Images are (H,W,3) float in [0,1] (numpy or torch, any device; computed in float64 on the
CPU), masks (H,W) in [0,1]. Boxes are half-open ``(y0, y1, x0, x1)``: ``img[y0:y1, x0:x1]``.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from pica_ti.avatar.losses import SSIM_WINDOW, perceptual, psnr, ssim_map

#: mask value above which a pixel belongs to the person (the project's MASK_LEVEL)
MASK_LEVEL = 0.5
#: smallest side of the crop handed to LPIPS (AlexNet-LPIPS fails below 31 px)
LPIPS_MIN_SIDE = 32
#: the keys :func:`crop_metrics` averages in :func:`mean_metrics`
METRICS = ("psnr", "ssim", "lpips")


def _np(x) -> np.ndarray:
    """float64 numpy copy of an array or tensor; uint8 is scaled by 1/255."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x.astype(np.float64) / 255.0 if x.dtype == np.uint8 else x.astype(np.float64)


def _mask(mask, level: float) -> np.ndarray:
    m = _np(mask)
    if m.ndim == 3 and m.shape[-1] == 1:
        m = m[..., 0]
    if m.ndim != 2:
        raise ValueError(f"mask must be (H,W), got shape {m.shape}")
    return m > level


def mask_box(mask, level: float = MASK_LEVEL) -> tuple[int, int, int, int]:
    """Half-open box (y0, y1, x0, x1) of the pixels of ``mask`` (H,W in [0,1]) above ``level``:
    the tightest one (``cv2.boundingRect`` of that mask); ``(0, 0, 0, 0)`` when there is none."""
    return _box(_mask(mask, level))


def _box(m: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    if len(rows) == 0:
        return (0, 0, 0, 0)
    return (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)


def grow_box(box, min_side: int, shape) -> tuple[int, int, int, int] | None:
    """``box`` widened to at least ``min_side`` px a side, centred on it and shifted to stay
    inside an image of ``shape`` (H, W, ...); None if the image is smaller than ``min_side``."""
    H, W = shape[:2]
    if H < min_side or W < min_side:
        return None
    out = []
    for a, b, n in ((box[0], box[1], H), (box[2], box[3], W)):
        if b - a < min_side:
            a = (a + b - min_side) // 2
            a = min(max(a, 0), n - min_side)
            b = a + min_side
        out += [int(a), int(b)]
    return tuple(out)


def crop_metrics(img, gt, mask, lpips_net=None, level: float = MASK_LEVEL) -> dict:
    """HumanRF's masked metrics of ``img`` against the truth ``gt`` (H,W,3 in [0,1]) with the
    truth's ``mask`` (H,W in [0,1]); see the module docstring for the protocol.

    Returns {'psnr': dB over the mask's pixels (inf where they agree), 'ssim': mean SSIM on the
    box's crop, 'lpips': mean distance of ``lpips_net`` on the crop (only when a net is given),
    'box': (y0, y1, x0, x1), 'pixels': number of mask pixels}; metrics are nan for an empty mask.
    """
    a, b = _np(img), _np(gt)
    if a.shape != b.shape or a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"images must both be (H,W,3), got {a.shape} and {b.shape}")
    m = _mask(mask, level)
    if m.shape != a.shape[:2]:
        raise ValueError(f"mask {m.shape} does not match the images {a.shape[:2]}")
    box = _box(m)
    n = int(m.sum())
    out = {"psnr": math.nan, "ssim": math.nan, "box": box, "pixels": n}
    if lpips_net is not None:
        out["lpips"] = math.nan
    if n == 0:
        return out
    out["psnr"] = psnr(a[m], b[m])
    sb = grow_box(box, SSIM_WINDOW, a.shape)
    if sb is not None:
        y0, y1, x0, x1 = sb
        s = ssim_map(torch.from_numpy(a[y0:y1, x0:x1]), torch.from_numpy(b[y0:y1, x0:x1]))
        out["ssim"] = float(s.mean())
    if lpips_net is not None:
        lb = grow_box(box, LPIPS_MIN_SIDE, a.shape)
        if lb is not None:
            y0, y1, x0, x1 = lb
            p = next(iter(lpips_net.parameters()), None)
            dtype, dev = (p.dtype, p.device) if p is not None else (torch.float32, torch.device("cpu"))
            ca = torch.as_tensor(np.ascontiguousarray(a[y0:y1, x0:x1]), dtype=dtype, device=dev)
            cb = torch.as_tensor(np.ascontiguousarray(b[y0:y1, x0:x1]), dtype=dtype, device=dev)
            with torch.no_grad():
                out["lpips"] = float(perceptual(lpips_net, ca, cb))
    return out


def mean_metrics(per_frame: list[dict]) -> dict:
    """Per-metric mean of :func:`crop_metrics` results over frames (nan values, i.e. empty
    masks, left out; nan if none is left); adds 'frames' (all) and 'empty' (no mask pixel)."""
    out = {"frames": len(per_frame), "empty": sum(1 for d in per_frame if d.get("pixels", 1) == 0)}
    for k in METRICS:
        vals = [float(d[k]) for d in per_frame if k in d]
        if not vals:
            continue
        vals = [v for v in vals if not math.isnan(v)]
        out[k] = float(np.mean(vals)) if vals else math.nan
    return out
