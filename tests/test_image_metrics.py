"""HumanRF-protocol masked metrics (pica_ti.avatar.image_metrics) against independent
computations on hand-made images: PSNR in closed form, SSIM by scikit-image, the box by
OpenCV's boundingRect (what HumanRF calls), LPIPS through tiny TorchScript stand-ins."""
import math

import cv2
import numpy as np
import pytest
import torch

from pica_ti.avatar.image_metrics import crop_metrics, grow_box, mask_box, mean_metrics
from pica_ti.avatar.losses import load_perceptual

skm = pytest.importorskip("skimage.metrics")

#: measured: |ours - skimage| <= 2.9e-15 over 30 random crops of 11..80 px (float64); held to 1e-12
SSIM_TOL = 1e-12


def sk_ssim(a, b):
    """skimage's SSIM with Wang et al.'s settings; its mean excludes a (11-1)//2 = 5 px border,
    the same pixels as losses.ssim_map's valid region (asserted in the SSIM test)."""
    return skm.structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                     data_range=1.0, channel_axis=-1)


def smooth_pair(rng, H, W, noise=0.05):
    """A smooth truth in [0.1, 0.9] and a noisy prediction of it, (H,W,3) each."""
    y, x = np.mgrid[0:H, 0:W] / max(H, W)
    gt = np.stack([0.5 + 0.3 * np.sin(5 * x + c) * np.cos(4 * y - c) for c in range(3)], -1)
    img = np.clip(gt + rng.normal(0, noise, gt.shape), 0, 1)
    return img, gt


def cv_box(m):
    x, y, w, h = cv2.boundingRect(m.astype(np.uint8))
    return (y, y + h, x, x + w)


def test_mask_box_on_hand_made_masks():
    m = np.zeros((7, 9))
    m[2:5, 3:7] = 1.0
    assert mask_box(m) == (2, 5, 3, 7)
    m[6, 0] = 1.0  # touches the bottom-left corner
    assert mask_box(m) == (2, 7, 0, 7)
    e = np.zeros((7, 9))
    e[:, 8] = 1.0  # a full column at the right edge
    assert mask_box(e) == (0, 7, 8, 9)
    one = np.zeros((7, 9))
    one[3, 4] = 1.0
    assert mask_box(one) == (3, 4, 4, 5)
    assert mask_box(np.zeros((7, 9))) == (0, 0, 0, 0)
    soft = one * 0.5 + np.pad(np.full((1, 1), 0.6), ((0, 6), (0, 8)))  # 0.5 at (3,4), 0.6 at (0,0)
    assert mask_box(soft) == (0, 1, 0, 1)               # strictly above 0.5
    assert mask_box(soft, level=0) == (0, 4, 0, 5)      # HumanRF's "> 0"
    assert mask_box((soft * 255).astype(np.uint8)) == (0, 1, 0, 1)  # uint8 is read as /255
    assert mask_box(torch.from_numpy(m)) == (2, 7, 0, 7)
    rng = np.random.default_rng(3)
    for _ in range(20):
        r = rng.uniform(0, 1, (13, 17)) ** 8
        assert mask_box(r, level=0.5) == cv_box(r > 0.5)


def test_masked_psnr_closed_form():
    """Three mask pixels off by 0.1, 0.2 and 0.3 in one channel each: mse = 0.14 / 9 over the
    3 x 3 values; anything outside the mask (or at exactly the level) does not count."""
    gt = np.full((4, 5, 3), 0.5)
    mask = np.zeros((4, 5))
    mask[1, 1] = mask[1, 3] = mask[2, 2] = 1.0
    mask[3, 4] = 0.5  # not above the level
    img = gt.copy()
    img[1, 1, 0] += 0.1
    img[1, 3, 1] -= 0.2
    img[2, 2, 2] += 0.3
    img[0, 0] = 0.0
    img[3, 4] = 1.0
    r = crop_metrics(img, gt, mask)
    assert math.isclose(r["psnr"], 10 * math.log10(9 / 0.14), rel_tol=1e-12)
    assert r["pixels"] == 3 and r["box"] == (1, 3, 1, 4) and "lpips" not in r
    same = img.copy()
    same[mask > 0.5] = gt[mask > 0.5]
    assert crop_metrics(same, gt, mask)["psnr"] == math.inf
    t = crop_metrics(torch.from_numpy(img).float(), torch.from_numpy(gt).float(), torch.from_numpy(mask))
    assert math.isclose(t["psnr"], r["psnr"], rel_tol=1e-5)


def test_ssim_is_skimage_on_the_crop_and_only_the_crop():
    rng = np.random.default_rng(0)
    img, gt = smooth_pair(rng, 60, 70)
    mask = np.zeros((60, 70))
    yy, xx = np.mgrid[0:60, 0:70]
    mask[((yy - 28) / 14) ** 2 + ((xx - 40) / 10) ** 2 < 1] = 1.0  # an ellipse
    r = crop_metrics(img, gt, mask)
    y0, y1, x0, x1 = r["box"]
    assert (y0, y1, x0, x1) == cv_box(mask > 0.5) and min(y1 - y0, x1 - x0) >= 11
    want = sk_ssim(img[y0:y1, x0:x1], gt[y0:y1, x0:x1])
    assert abs(r["ssim"] - want) <= SSIM_TOL
    # the same pixels are averaged: skimage's full map with its 5 px border cut is our mean
    _, S = skm.structural_similarity(img[y0:y1, x0:x1], gt[y0:y1, x0:x1], gaussian_weights=True, sigma=1.5,
                                     use_sample_covariance=False, data_range=1.0, channel_axis=-1, full=True)
    assert abs(S[5:-5, 5:-5].mean() - want) <= SSIM_TOL
    # a difference far outside the box changes the whole-image SSIM but not the masked one
    far = img.copy()
    far[:5, :10] = 1.0 - far[:5, :10]
    assert crop_metrics(far, gt, mask)["ssim"] == r["ssim"]
    assert sk_ssim(far, gt) != sk_ssim(img, gt)
    # inside the box but outside the mask nothing is recomposited: that counts
    corner = img.copy()
    corner[y0:y0 + 3, x0:x0 + 3] = 0.0
    assert mask[y0:y0 + 3, x0:x0 + 3].max() == 0 and crop_metrics(corner, gt, mask)["ssim"] < r["ssim"]
    assert crop_metrics(corner, gt, mask)["psnr"] == r["psnr"]


def test_small_crops_grow_to_the_ssim_window_and_empty_masks_are_nan():
    rng = np.random.default_rng(1)
    img, gt = smooth_pair(rng, 30, 26)
    one = np.zeros((30, 26))
    one[12, 1] = 1.0  # one pixel near the left edge: grown to rows 7..18, columns 0..11
    r = crop_metrics(img, gt, one)
    assert r["box"] == (12, 13, 1, 2) and r["pixels"] == 1
    assert grow_box(r["box"], 11, img.shape) == (7, 18, 0, 11)
    assert abs(r["ssim"] - sk_ssim(img[7:18, 0:11], gt[7:18, 0:11])) <= SSIM_TOL
    assert math.isclose(r["psnr"], -10 * math.log10(((img[12, 1] - gt[12, 1]) ** 2).mean()), rel_tol=1e-12)
    assert math.isnan(crop_metrics(img[:8, :8], gt[:8, :8], one[:8, :8] + 1)["ssim"])  # image < window
    e = crop_metrics(img, gt, np.zeros((30, 26)), lpips_net=torch.nn.Identity())
    assert e["pixels"] == 0 and e["box"] == (0, 0, 0, 0)
    assert math.isnan(e["psnr"]) and math.isnan(e["ssim"]) and math.isnan(e["lpips"])
    with pytest.raises(ValueError):
        crop_metrics(img, gt, np.ones((30, 25)))


class _L1(torch.nn.Module):
    """A stand-in LPIPS: an identity 1x1 conv (float32 weights) then the mean |a - b| per image."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 3, 1, bias=False)
        with torch.no_grad():
            self.conv.weight.copy_(torch.eye(3)[:, :, None, None])

    def forward(self, a, b):
        return (self.conv(a) - self.conv(b)).abs().mean(dim=(1, 2, 3))


@pytest.mark.filterwarnings("ignore:`torch.jit.:DeprecationWarning")
def test_lpips_gets_the_crop_in_minus_one_to_one(tmp_path):
    path = tmp_path / "l1.pt"
    ex = (torch.zeros(1, 3, 40, 40), torch.ones(1, 3, 40, 40))
    torch.jit.trace(_L1().eval(), ex).save(str(path))
    net = load_perceptual(path)  # the project's loader, as tools/fit.py --lpips-model uses it
    rng = np.random.default_rng(2)
    img, gt = smooth_pair(rng, 64, 72)
    mask = np.zeros((64, 72))
    mask[10:50, 20:56] = 1.0
    r = crop_metrics(img, gt, mask, lpips_net=net)
    # twice the [0,1] mean absolute difference of the crop: the [-1,1] scaling is applied
    assert math.isclose(r["lpips"], 2 * np.abs(img[10:50, 20:56] - gt[10:50, 20:56]).mean(), rel_tol=1e-5)
    far = img.copy()
    far[55:, :15] = 1.0 - far[55:, :15]  # outside the box
    assert crop_metrics(far, gt, mask, lpips_net=net)["lpips"] == r["lpips"]
    # a box smaller than LPIPS_MIN_SIDE (32) a side is grown around its centre
    small = np.zeros((64, 72))
    small[30:34, 40:44] = 1.0
    rs = crop_metrics(img, gt, small, lpips_net=net)
    assert grow_box(rs["box"], 32, img.shape) == (16, 48, 26, 58)
    assert math.isclose(rs["lpips"], 2 * np.abs(img[16:48, 26:58] - gt[16:48, 26:58]).mean(), rel_tol=1e-5)


def test_mean_metrics_skips_empty_frames():
    ds = [{"psnr": 20.0, "ssim": 0.8, "box": (0, 1, 0, 1), "pixels": 1},
          {"psnr": 30.0, "ssim": 0.6, "box": (0, 1, 0, 1), "pixels": 4},
          {"psnr": math.nan, "ssim": math.nan, "box": (0, 0, 0, 0), "pixels": 0}]
    m = mean_metrics(ds)
    assert m == {"frames": 3, "empty": 1, "psnr": 25.0, "ssim": pytest.approx(0.7)}
    assert math.isnan(mean_metrics(ds[2:])["psnr"])
