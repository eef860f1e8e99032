"""Interrupting tools/simulate.py from outside: Ctrl-C (SIGINT) at a seeded random moment after
its first checkpoint exits 130 and keeps the frames done; --resume then ends where an
uninterrupted run ends (1e-6 m, the promise of docs/tools.md). SIGKILL at a random moment
leaves the last checkpoint readable (checkpoints are written under a temporary name and
moved into place), and a resume from it again ends where the uninterrupted run does."""
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pica_ti.io import read_xdmf_sequence

ROOT = Path(__file__).resolve().parent.parent
FRAMES = 24  # checkpoints at frames 10 and 20


def _cmd(out, *extra):
    return [sys.executable, str(ROOT / "tools" / "simulate.py"), "default", "--out", str(out), "--frames", str(FRAMES),
            "--stepper", "classical", "--quiet", *extra]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "out"
    r = subprocess.run(_cmd(out), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return read_xdmf_sequence(out / "meshes.xdmf")[1]


def _start_and_signal(out, sig, delay):
    """Start a run, wait for its first checkpoint, wait ``delay`` s more, send ``sig``."""
    p = subprocess.Popen(_cmd(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ckpt = out / ".checkpoint.pkl"
    t0 = time.time()
    while not ckpt.exists() and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.02)
    time.sleep(delay)
    if p.poll() is None:
        p.send_signal(sig)
    _, err = p.communicate(timeout=300)
    return p.returncode, err


@pytest.mark.parametrize("seed", [0])
def test_sigint_then_resume_equals_an_uninterrupted_run(uninterrupted, tmp_path, seed):
    out = tmp_path / "out"
    # within the 14 frames after the first checkpoint: about 1 s here since the classical
    # solve was fused (session 14), when 2 s let the signal land after the run
    delay = float(np.random.default_rng(seed).uniform(0.0, 0.5))
    rc, err = _start_and_signal(out, signal.SIGINT, delay)
    if rc == 0:
        pytest.skip(f"the run finished within {delay:.2f} s of its first checkpoint: nothing was interrupted")
    assert rc == 130 and "--resume" in err and "Traceback" not in err, (rc, err)
    with open(out / ".checkpoint.pkl", "rb") as fh:
        assert pickle.load(fh)["t"] >= 10
    assert not (out / "meshes.xdmf").exists()  # a stopped run writes no results
    r = subprocess.run(_cmd(out, "--resume"), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    X = read_xdmf_sequence(out / "meshes.xdmf")[1]
    assert X.shape == uninterrupted.shape
    np.testing.assert_allclose(X, uninterrupted, atol=1e-6, rtol=0)
    assert not (out / ".checkpoint.pkl").exists()


def test_sigkill_leaves_the_last_checkpoint_readable(uninterrupted, tmp_path):
    out = tmp_path / "out"
    delay = float(np.random.default_rng(5).uniform(0.0, 0.5))  # within the run, as above
    rc, _ = _start_and_signal(out, signal.SIGKILL, delay)
    if rc == 0:
        pytest.skip("the run finished before the kill")
    assert rc == -signal.SIGKILL
    if not (out / ".checkpoint.pkl").exists():
        # the kill landed after the results were written and the checkpoint removed (a
        # rollout is about 1 s here): then the results are whole
        np.testing.assert_allclose(read_xdmf_sequence(out / "meshes.xdmf")[1], uninterrupted, atol=1e-6, rtol=0)
        return
    with open(out / ".checkpoint.pkl", "rb") as fh:
        saved = pickle.load(fh)  # never a half-written file
    assert saved["t"] in (10, 20)
    leftovers = [p.name for p in out.iterdir() if p.name != ".checkpoint.pkl"]
    stray = [n for n in leftovers if not (n.startswith(".checkpoint.pkl.") and n.endswith(".tmp"))]
    # other files only when the kill landed while the results were being written, after the
    # last checkpoint: the checkpoint then still stands, and --resume writes them again
    assert not stray or saved["t"] == 20, leftovers
    r = subprocess.run(_cmd(out, "--resume"), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(read_xdmf_sequence(out / "meshes.xdmf")[1], uninterrupted, atol=1e-6, rtol=0)


def _seconds_after(cmd, once, mark, timeout=600):
    """Run ``cmd`` to the end: (return code, stderr, seconds from the file ``once`` appearing
    to the file ``mark`` appearing)."""
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not once.exists() and p.poll() is None and time.time() - t0 < timeout:
        time.sleep(0.01)
    seen = time.time()
    while not mark.exists() and p.poll() is None and time.time() - t0 < timeout:
        time.sleep(0.01)
    marked = time.time()
    _, err = p.communicate(timeout=timeout)
    return p.returncode, err, marked - seen


def _sigint_after(cmd, delay, once=None):
    """Run ``cmd``; ``delay`` s after the file ``once`` appears (or after the start), Ctrl-C it."""
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while once is not None and not once.exists() and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.01)
    t0 = time.time()
    while p.poll() is None and time.time() - t0 < delay:
        time.sleep(0.01)
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=600)
    return p.returncode, err


def test_make_subject_sigint_then_resume_gives_the_same_files(tmp_path):
    """A tiny subject (3 views, 3 frames, 48x40) stopped by Ctrl-C at a seeded moment and resumed
    has the same files, with byte-identical images, masks, labels, cameras and poses."""
    base = [sys.executable, str(ROOT / "tools" / "make_subject.py"), "default", "--views", "3", "--holdout", "1",
            "--size", "48x40", "--frames", "3", "--quiet"]
    full = tmp_path / "full"
    r = subprocess.run(base + ["--out", str(full)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    part = tmp_path / "part"
    delay = float(np.random.default_rng(3).uniform(0.0, 0.2))  # after its first image: while rendering
    rc, err = _sigint_after(base + ["--out", str(part)], delay, once=part / "images" / "cam00" / "0000.png")
    if rc == 0:
        pytest.skip(f"make_subject finished within {delay:.1f} s: nothing was interrupted")
    assert rc == 130 and "--resume" in err and "Traceback" not in err, (rc, err)
    r = subprocess.run(base + ["--out", str(part), "--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    files = sorted(p.relative_to(full) for p in full.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(part) for p in part.rglob("*") if p.is_file())
    for f in files:
        if f.suffix == ".png" or f.name in ("cameras.json", "poses.npz", "canonical.npz"):
            assert (full / f).read_bytes() == (part / f).read_bytes(), f


def test_fit_sigint_then_resume_ends_bit_for_bit_where_an_uninterrupted_fit_ends(tiny_subject, tmp_path):
    import torch

    base = [sys.executable, str(ROOT / "tools" / "fit.py"), str(tiny_subject), "--iters", "40", "--quiet"]
    # the training ends when checkpoint.pt first appears (it is saved once at the end of a run
    # this short), so time that from the moment fit.py creates its folder
    rc, err, seconds = _seconds_after(base + ["--out", str(tmp_path / "full")], tmp_path / "full",
                                      tmp_path / "full" / "checkpoint.pt")
    assert rc == 0, err
    part = tmp_path / "part"
    # on this VM the 40 steps ran from about a third of that time to its end (a delay from the
    # start finished before the signal in a quiet CI run; a fixed 3.5-5 s after the folder came
    # before the first step on a slow VM, and the test skipped), so the signal comes at a
    # seeded share of the uninterrupted run's training time
    delay = float(np.random.default_rng(4).uniform(0.58, 0.83)) * seconds
    rc, err = _sigint_after(base + ["--out", str(part)], delay, once=part)
    if rc == 0:
        pytest.skip(f"the fit finished within {delay:.1f} s of its folder appearing: nothing was interrupted")
    assert rc == 130 and "--resume" in err and "Traceback" not in err, (rc, err)
    if not (part / "checkpoint.pt").is_file():
        pytest.skip(f"interrupted {delay:.1f} s after the folder appeared, before the first step")
    done = torch.load(part / "checkpoint.pt", weights_only=False)["iteration"]
    assert done < 40, f"interrupted at step {done}: after the training, not within it"
    r = subprocess.run(base + ["--out", str(part), "--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    a = torch.load(tmp_path / "full" / "avatar.pt", weights_only=False)
    b = torch.load(part / "avatar.pt", weights_only=False)
    sa, sb = a["state"], b["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa), f"interrupted at step {done}"
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (tmp_path / "full", part))
    assert ma["psnr"] == mb["psnr"] and ma["iterations"] == mb["iterations"] == 40


def test_fit_sigint_while_evaluating_leaves_an_unfinished_folder_that_resumes(tiny_subject, tmp_path):
    """A Ctrl-C after training, while the held-out views render (once DIR/heldout appears),
    ends with the resume hint and no traceback, leaves no avatar.pt (the finished-fit marker)
    beside a half-written report, and --resume evaluates the checkpointed avatar to the
    uninterrupted fit's outputs."""
    import torch

    from pica_ti.avatar.run_dir import load_run
    from pica_ti.errors import PicaError

    base = [sys.executable, str(ROOT / "tools" / "fit.py"), str(tiny_subject), "--iters", "10", "--quiet"]
    full, part = tmp_path / "full", tmp_path / "part"
    r = subprocess.run(base + ["--out", str(full)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rc, err = _sigint_after(base + ["--out", str(part)], 0.0, once=part / "heldout")
    assert rc == 130 and "--resume" in err and "Traceback" not in err, (rc, err)
    assert (part / "checkpoint.pt").is_file() and not (part / "avatar.pt").exists()
    with pytest.raises(PicaError, match="did not finish"):
        load_run(part)
    r = subprocess.run(base + ["--out", str(part), "--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    sa, sb = (torch.load(d / "avatar.pt", weights_only=False)["state"] for d in (full, part))
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (full, part))
    assert ma["psnr"] == mb["psnr"] and mb["iterations"] == 10


def test_ctrl_c_is_held_until_the_step_boundary():
    """The mechanism behind the exact resumes: a SIGINT inside a step surfaces at the next
    check, a second one at once; the handler is restored afterwards."""
    from pica_ti.interrupt import ForcedInterrupt, StepBoundaries

    before = signal.getsignal(signal.SIGINT)
    done = []
    with pytest.raises(KeyboardInterrupt):
        with StepBoundaries() as check:
            for step in range(3):
                check()
                os.kill(os.getpid(), signal.SIGINT)  # arrives in the middle of step `step`
                done.append(step)  # the step still completes
    assert done == [0]
    assert signal.getsignal(signal.SIGINT) is before
    with pytest.raises(ForcedInterrupt):  # not checkpointed by the loops: a step was cut short
        with StepBoundaries():
            os.kill(os.getpid(), signal.SIGINT)
            try:
                os.kill(os.getpid(), signal.SIGINT)  # insisting: raises here
            except KeyboardInterrupt:
                done.append("second")
                raise
    assert done == [0, "second"]
    assert signal.getsignal(signal.SIGINT) is before
    # where Ctrl-C is ignored (nohup), it stays ignored
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with StepBoundaries() as check:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            check()
    finally:
        signal.signal(signal.SIGINT, before)
