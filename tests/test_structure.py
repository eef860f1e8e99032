"""The package's shape: no module imports another module's private names, every package says
its one job, the committed network gives the outputs recorded before the package moved, and
the wheel carries the scenes and weights but not the training logs."""
import ast
import hashlib
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "pica_ti"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def private_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """``module``'s imports of underscore names from other pica_ti modules, as 'line: text'."""
    package = module if is_package else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                src = ".".join(base + ([node.module] if node.module else []))
            else:
                src = node.module or ""
            if not src.startswith("pica_ti") or src == module:
                continue
            if any(p.startswith("_") for p in src.split(".")):
                out.append(f"{node.lineno}: from {src}")  # a private module
            out += [f"{node.lineno}: from {src} import {a.name}" for a in node.names
                    if a.name.startswith("_") and not a.name.startswith("__")]
        elif isinstance(node, ast.Import):
            out += [f"{node.lineno}: import {a.name}" for a in node.names
                    if a.name.startswith("pica_ti") and any(p.startswith("_") for p in a.name.split("."))]
    return out


def test_the_private_import_check_can_fail():
    bad = "from pica_ti.cloth.classical import _x\nfrom ..kernels.energy import _y, ok\nimport pica_ti._z\n"
    found = private_imports(bad, "pica_ti.nn.stepper")
    assert found == ["1: from pica_ti.cloth.classical import _x", "2: from pica_ti.kernels.energy import _y",
                     "3: import pica_ti._z"]
    assert private_imports("from ._own import x\n", "pica_ti.sim.rollout") == [
        "1: from pica_ti.sim._own"]
    assert private_imports("from pica_ti import __version__\n", "pica_ti.io") == []


def test_no_module_imports_another_modules_private_names():
    found = []
    for path in sorted(PKG.rglob("*.py")):
        mod = _module_name(path)
        found += [f"{path.relative_to(ROOT)}:{hit}"
                  for hit in private_imports(path.read_text(), mod, path.name == "__init__.py")]
    assert not found, "private names imported across modules:\n" + "\n".join(found)


def test_every_package_states_its_job():
    for init in sorted(PKG.rglob("__init__.py")):
        if "scenes" in init.parts:
            continue
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and len(doc) > 30, f"{init.relative_to(ROOT)} has no docstring saying what the package is for"


#: sha256 of the committed networks' outputs on a fixed input (12x12 grid, seeded features),
#: fast inference path and autograd path, recorded at a890932 before the package was reorganised
NETWORK_OUTPUT_SHA256 = {
    "gnn_small_jitter": ("8c47b26b2c2132fcdd51cc3fb2a498e1f7f4070b0ae478b788bd04c9044e0a9f",
                         "06f6af05ea83ad4924d5d682be05be4db30088c2c04d7635650781c04dbd93a6"),
    "gnn_latent32": ("68430cacd613219963dc7f5a1ab82fa4359f17b812befd17ea99a2dfac913788",
                     "307eb3cbdce643a7e33e621a288c11cf8ff88f413c049f8b8b4a917b4f421850"),
}


def _grid(n):
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])


def network_outputs(name: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The checkpoint's accelerations (144,3) on the fixed input, fast path and autograd path."""
    from pica_ti.nn import features as F
    from pica_ti.nn.gnn import aggregation_matrix
    from pica_ti.nn.graph import build_graph
    from pica_ti.nn.stepper import WEIGHTS_DIR, load_checkpoint

    net, _ = load_checkpoint(WEIGHTS_DIR / f"{name}.pt")
    n = 12
    g = build_graph(_grid(n), n * n, max_levels=net.levels)
    u, v = np.meshgrid(np.linspace(0, 0.3, n), np.linspace(0, 0.3, n))
    st = F.StaticEdges.of(g, np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], 1))
    gen = torch.Generator().manual_seed(7)
    node = torch.randn(n * n, len(F.FEATURE_LAYOUT["node"]), generator=gen)
    edges = [torch.randn(len(s), len(F.FEATURE_LAYOUT["edge"]), generator=gen) for s in st.senders]
    body = torch.randn(n * n, len(F.FEATURE_LAYOUT["body"]), generator=gen)
    mask = (torch.rand(n * n, 1, generator=gen) > 0.5).float()
    aggs = [aggregation_matrix(r, n * n) for r in st.receivers]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the recorded hashes are of a one-thread run
    try:
        with torch.no_grad():
            return (net(node, edges, st.senders, st.receivers, body, mask, aggs),
                    net(node, edges, st.senders, st.receivers, body, mask))
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("name", sorted(NETWORK_OUTPUT_SHA256))
def test_committed_networks_give_the_recorded_outputs(name):
    fast, slow = network_outputs(name)
    assert fast.dtype == torch.float32 and fast.shape == (144, 3)
    got = tuple(hashlib.sha256(a.numpy().tobytes()).hexdigest() for a in (fast, slow))
    assert got == NETWORK_OUTPUT_SHA256[name]
    # the hash pins bits: one ulp anywhere changes it
    bumped = fast.clone()
    bumped[0, 0] = torch.nextafter(bumped[0, 0], torch.tensor(np.inf))
    assert hashlib.sha256(bumped.numpy().tobytes()).hexdigest() != NETWORK_OUTPUT_SHA256[name][0]


def test_wheel_carries_scenes_and_weights_but_no_training_logs(tmp_path):
    """A non-editable install must find the shipped scenes and the default checkpoint."""
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    wheel = next(tmp_path.glob("pica_ti-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for need in ("pica_ti/scenes/default.yaml", "pica_ti/scenes/hard/spin_3rps.yaml",
                 "pica_ti/scenes/hard/meshes/needle_skirt.obj", "pica_ti/nn/weights/gnn_small_jitter.pt",
                 "pica_ti/nn/weights/gnn_small_jitter.json", "pica_ti/sim/rollout.py", "pica_ti/bench/methods.py"):
        assert need in names, f"{need} missing from {wheel.name}"
    assert not [n for n in names if n.endswith(".jsonl")], "training logs shipped in the wheel"
    shipped = {p.relative_to(ROOT).as_posix() for p in (PKG / "scenes").rglob("*") if p.is_file()}
    assert shipped <= names
