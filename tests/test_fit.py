"""Fitting a tiny subject: the held-out PSNR it reaches, exact resume after an interrupt,
label rendering against the dense reference, and tools/fit.py's outputs."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pica_ti.avatar.model import avatar_from_checkpoint, build_avatar
from pica_ti.avatar.fit import FitConfig, evaluate, fit
from pica_ti.avatar.subject import load_subject

ROOT = Path(__file__).resolve().parent.parent
ITERS = 150


@pytest.fixture(scope="module")
def subject(tiny_subject):
    return load_subject(tiny_subject)


@pytest.fixture(scope="module")
def fitted(subject, tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("fit")
    torch.manual_seed(0)
    before = evaluate(build_avatar(subject), subject, subject.split()[1])
    av, log = fit(subject, out, FitConfig(iters=ITERS, minutes=1e4), progress=False)
    return av, log, before, evaluate(av, subject, subject.split()[1]), evaluate(av, subject, subject.split()[0])


def test_tiny_subject_reaches_the_stated_psnr_on_the_held_out_view(fitted):
    """150 steps on 2 views x 3 frames at 48x40 (the person is about 8 px wide): held-out
    PSNR >= 21 dB and at least 3.5 dB above the untrained avatar; training views >= 29 dB.
    Measured here: 17.9 dB untrained, 22.4 dB held out and 31.3 dB on the training views after
    150 steps (two training views 120 degrees apart leave the held-out side barely seen)."""
    av, log, before, after, train = fitted
    assert log["iterations"] == ITERS
    assert after["pairs"] == 3                       # 1 held-out view x 3 frames
    assert after["psnr"] >= 21.0
    assert after["psnr"] >= before["psnr"] + 3.5
    assert after["ssim"] > before["ssim"]
    assert train["psnr"] >= 29.0
    # the training loss fell over the run
    h = log["history"]
    assert h[-1]["total"] < h[0]["total"]


def interrupt_at(subject, out, cfg, step: int) -> None:
    """Run the fit into ``out`` and stop it with a Ctrl-C after ``step`` steps."""
    def stop(it):
        if it == step:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(subject, out, cfg, progress=False, on_step=stop)


def test_resume_after_an_interrupt_continues_exactly(subject, tmp_path):
    """A run interrupted at step 12 and resumed ends bit-for-bit where an uninterrupted run
    ends (seeded sampling, saved optimiser and RNG states, deterministic kernels)."""
    torch.set_num_threads(1)
    cfg = FitConfig(iters=24, minutes=1e4, checkpoint_s=1e9)
    a, _ = fit(subject, tmp_path / "a", cfg, progress=False)
    interrupt_at(subject, tmp_path / "b", cfg, 12)
    ck = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert ck["iteration"] == 12
    from pica_ti.errors import PicaError

    with pytest.raises(PicaError, match="pass --resume"):
        fit(subject, tmp_path / "b", cfg, progress=False)
    b, log = fit(subject, tmp_path / "b", cfg, progress=False, resume=True)
    assert log["iterations"] == 24 and log["iterations_this_run"] == 12
    sa, sb = a.state_dict(), b.state_dict()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def test_the_physics_term_resumes_exactly_and_fits_the_material_jointly(subject, tmp_path):
    """With lambda_phys (pica_ti/avatar/physics_term.py, material fitted jointly) an interrupted
    and resumed run ends bit-for-bit where an uninterrupted one does, the ratios included; the
    ratios moved from the start material; a checkpoint made with the term refuses to resume
    without it."""
    from pica_ti.cloth.material import Material
    from pica_ti.errors import PicaError

    torch.set_num_threads(1)
    cfg = FitConfig(iters=8, minutes=1e4, checkpoint_s=1e9, lambda_phys=30.0)
    a, log_a = fit(subject, tmp_path / "a", cfg, progress=False)
    interrupt_at(subject, tmp_path / "b", cfg, 4)
    b, log_b = fit(subject, tmp_path / "b", cfg, progress=False, resume=True)
    sa, sb = a.state_dict(), b.state_dict()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    assert log_a["physics"] == log_b["physics"]
    fitted, start = log_a["physics"]["material"], Material()
    assert fitted["density"] == start.density
    assert all(fitted[k] != getattr(start, k) for k in ("stretch", "shear", "bending"))
    with pytest.raises(PicaError, match="physics term"):
        fit(subject, tmp_path / "b", FitConfig(iters=9, minutes=1e4, checkpoint_s=1e9), progress=False, resume=True)


@pytest.mark.f64  # parity with the dense reference: in float32 the splatter's alpha cut-offs (1/255, the
# transmittance floor) flip against float64's on a few pixels (alpha 6.2e-3 apart; label 8e-7)
def test_label_rendering_matches_the_dense_reference(fitted, subject):
    """The avatar's clothing-label image (Eq. 12) from the Taichi splatter against the dense
    torch reference renderer, same Gaussians; and it lies where the true clothing label is."""
    from pica_ti.splat.render import render
    from pica_ti.splat.reference import render_reference

    av = fitted[0]
    v = subject.split()[1][0]
    cam = subject.cameras[v]
    with torch.no_grad():
        g = av.gaussians(1, cam.center)
        args = (g["means"].double(), g["scales"].double(), g["opacity_logits"].double(), g["colours"].double(), cam)
        kw = {"rotmats": g["rotmats"].double(), "labels": g["labels"].double()}
        fast = render(*args, **kw)
        ref = render_reference(*args, **kw, tile_cull=True)
    assert float(fast.label.max()) > 0.5
    assert torch.allclose(fast.label, ref.label, atol=1e-5)
    assert torch.allclose(fast.alpha, ref.alpha, atol=1e-5)
    truth = torch.from_numpy(subject.labels[v, 1] / 255.0)
    assert float(((fast.label[0] - truth) ** 2).mean()) < 0.02


def test_fit_tool_writes_its_outputs(tiny_subject, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "tools" / "fit.py"), str(tiny_subject), "--out", str(out), "--iters", "20",
           "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["iterations"] == 20 and m["train_seconds"] > 0
    assert set(m["per_view"]) == {"cam01"} and m["subject"]["train_views"] == ["cam00", "cam02"]
    assert np.mean(m["per_view"]["cam01"]["psnr_per_frame"]) == pytest.approx(m["psnr"], abs=1e-2)
    assert 0 < m["ssim"] <= 1
    assert sorted(p.name for p in (out / "heldout").iterdir()) == ["cam01_0000.png", "cam01_0001.png", "cam01_0002.png"]
    from pica_ti.io import read_xdmf_sequence

    times, X, cells, _ = read_xdmf_sequence(out / "meshes.xdmf")
    assert X.shape[0] == 3 and np.isfinite(X).all()
    # the saved avatar renders what the metrics were computed from
    av = avatar_from_checkpoint(out / "avatar.pt")
    s = load_subject(tiny_subject)
    again = evaluate(av, s, [1])
    assert again["psnr"] == pytest.approx(m["psnr"], abs=1e-6)
    # a second run into the same folder must not silently overwrite the checkpoint
    r2 = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r2.returncode == 2 and "pass --resume" in r2.stderr


class _L1Perceptual(torch.nn.Module):
    """A stand-in for an LPIPS export: mean absolute difference per image (N,)."""

    def forward(self, a, b):
        return (a - b).abs().mean(dim=(1, 2, 3))


def test_fit_tool_runs_with_a_local_lpips_model(tiny_subject, tmp_path):
    """--lpips-model FILE loads a TorchScript module and adds its loss (it died with a
    NameError on the first step before the loss functions were imported)."""
    model = tmp_path / "l1.pt"
    torch.jit.script(_L1Perceptual()).save(str(model))
    out = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "tools" / "fit.py"), str(tiny_subject), "--out", str(out), "--iters", "3",
           "--quiet", "--lpips-model", str(model), "--lambda-lpips", "0.5"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "metrics.json").read_text())["iterations"] == 3
    missing = subprocess.run(cmd[:-4] + ["--lpips-model", str(tmp_path / "none.pt")], capture_output=True, text=True,
                             timeout=300)
    assert missing.returncode == 2 and "none.pt" in missing.stderr and "Traceback" not in missing.stderr
