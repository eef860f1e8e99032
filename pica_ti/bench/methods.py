"""The one registry of solver settings: every named method the cloth benchmark
(tools/bench.py), the Newton side-by-side and the comparison runner (tools/compare.py) run.

A method is a registered stepper with options. ``label`` is the cloth benchmark's row name
(``--settings`` filters on either the name or the label).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from pica_ti.cloth.stepper import Stepper, make_stepper
from pica_ti.errors import PicaError

#: the converged classical solver every error is measured against
REFERENCE = dict(newton_iters=60, tol=1e-6, cg_iters=2000, cg_tol=1e-5)


@dataclass(frozen=True)
class Method:
    """A stepper name, its options, and the benchmark's row label."""

    stepper: str
    options: dict = field(default_factory=dict)
    label: str = ""


METHODS = {
    "reference": Method("classical", dict(REFERENCE), "reference (tight tolerance)"),
    "classical": Method("classical", {}, "implicit n8 cg128 (default)"),
    "classical-direct": Method("classical", dict(linear_solver="direct"), "implicit direct n8"),
    "classical-n3": Method("classical", dict(newton_iters=3, first_pass_iters=1, cg_iters=64),
                           "implicit n3 cg64 (first pass 1)"),
    # the cheapest setting at the reference's quality (one-step error <= 0.3 mm) on the default
    # skirt once the solve was fused (session 14): n4 f2 read 0.34 mm, n5 f2 0.25, n6 f2 0.21
    "classical-n5": Method("classical", dict(newton_iters=5, first_pass_iters=2, cg_iters=64),
                           "implicit n5 cg64 (first pass 2)"),
    # the cheapest of a sweep at the reference's quality on the 4,879-vertex skirt (session 16,
    # one run against the default's 454 / 434 ms at 0.297 mm): n7 f3 cg64 274 ms at 0.295 mm,
    # n8 f3 cg64 300 ms at 0.264, n7 f3 cg48 226 ms at 0.330, n6 f3 cg64 0.35, n5 f2 cg64 0.57
    "classical-n7f3": Method("classical", dict(newton_iters=7, first_pass_iters=3, cg_iters=64),
                             "implicit n7 cg64 (first pass 3)"),
    "classical-n3-cg96": Method("classical", dict(newton_iters=3, cg_iters=96), "implicit n3 cg100"),
    "classical-n2": Method("classical", dict(newton_iters=2, first_pass_iters=1, cg_iters=64),
                           "implicit n2 cg64 (first pass 1)"),
    "classical-n2-cg48": Method("classical", dict(newton_iters=2, cg_iters=48), "implicit n2 cg50"),
    "classical-n1": Method("classical", dict(newton_iters=1, cg_iters=32, contact_passes=1), "implicit n1 cg30"),
    # the default's Newton settings with the two-level preconditioner in PCG (block Jacobi plus
    # a Galerkin solve over 64 clusters, assembled for every Hessian)
    "classical-pcg2": Method("classical", dict(linear_solver="pcg2", coarse_clusters=64),
                             "implicit n8 cg128, two-level PCG c64"),
    "classical-n3-pcg2": Method("classical", dict(newton_iters=3, first_pass_iters=1, cg_iters=64,
                                                  linear_solver="pcg2", coarse_clusters=64),
                                "implicit n3 cg64 (first pass 1), two-level PCG c64"),
    # no Newton: per contact pass a two-grid cycle (Galerkin step over 128 clusters, Jacobi
    # smoothing: 1 step in the first pass, 3 in the second, Galerkin step); the same cycle as
    # the neural stepper's, from the inertial guess instead of the network's answer
    "classical-2grid": Method("classical", dict(solver="twogrid", clusters=128, smooth=3),
                              "implicit two-grid c128 s3 (no Newton)"),
    "explicit": Method("explicit", {}, "explicit auto"),
    # the network with its safeguards; the stepper's default adds the two-grid cycle (neural+cycle)
    "neural": Method("neural", dict(coarse=0), "neural without the coarse step"),
    # the same through torch.compile (its compile time: compare's compile_seconds)
    "neural-compiled": Method("neural", dict(coarse=0, compile=True), "neural, torch.compile"),
    "neural-raw": Method("neural", dict(project_collisions=False, strain_limit=None, coarse=0),
                         "neural raw (no projection, no strain limit, no coarse step)"),
    # the same solver work as classical-n1
    "neural+n1": Method("neural", dict(refine=1, refine_cg=32, coarse=0), "neural+n1 (GNN guess, then implicit n1 cg30)"),
    # plus one frictionless Galerkin step (128 clusters)
    "neural+c128": Method("neural", dict(coarse=128, smooth=0), "neural + one frictionless coarse step"),
    "neural+c128+n1": Method("neural", dict(coarse=128, smooth=0, refine=1, refine_cg=32),
                             "neural + coarse step + implicit n1 cg30"),
    # the stepper's default: a two-grid cycle with friction (lagged from the network's base)
    # after the network: Galerkin step, then twice 3 Jacobi smoothing steps and a Galerkin step
    "neural+cycle": Method("neural", dict(coarse=128, smooth=3, sweeps=2),
                           "neural (GNN + two-grid cycle, the stepper's default)"),
    "neural+cycle1": Method("neural", dict(coarse=128, smooth=3, sweeps=1), "neural + one-sweep cycle"),
    "neural+cycle4": Method("neural", dict(coarse=128, smooth=3, sweeps=4), "neural + four-sweep cycle"),
    # the ablation: the same stepper with the network's answer replaced by its base
    "jacobi+cycle": Method("neural", dict(coarse=128, smooth=3, sweeps=2, use_network=False),
                           "jacobi + two-grid cycle (neural+cycle without the network)"),
    "jacobi+cycle4": Method("neural", dict(coarse=128, smooth=3, sweeps=4, use_network=False),
                            "jacobi + four-sweep cycle"),
    "jacobi+c128": Method("neural", dict(coarse=128, smooth=0, use_network=False),
                          "jacobi + one coarse step (neural+c128 without the network)"),
    "skinned": Method("skinned", {}, "skinned (LBS only)"),
}

#: what tools/compare.py runs unless told otherwise
COMPARE_DEFAULT = ("reference", "classical", "classical-n5", "classical-n3", "classical-n2", "classical-n1",
                   "classical-2grid", "neural", "neural-raw", "neural+c128", "neural+cycle1", "neural+cycle", "neural+cycle4",
                   "jacobi+cycle", "jacobi+cycle4", "jacobi+c128", "skinned")
#: the cloth benchmark's rows (after the reference), in order
BENCH_DEFAULT = ("classical-n1", "classical-n2-cg48", "classical-n3-cg96", "classical", "classical-n5", "classical-n7f3",
                 "classical-pcg2", "classical-n3", "classical-n3-pcg2", "classical-direct", "explicit",
                 "classical-2grid", "neural+cycle", "neural+c128", "neural", "neural-compiled", "neural-raw",
                 "neural+n1")
#: the pica_ti rows of the Newton side-by-side (body-free, classical only)
NEWTON_PICA = ("classical-n1", "classical-n2-cg48", "classical")


def method(name: str) -> Method:
    """The registered method ``name``; PicaError listing the known ones otherwise."""
    if name not in METHODS:
        raise PicaError(f"unknown method {name!r} (expected one of {', '.join(METHODS)})")
    return METHODS[name]


def classical_methods() -> list[str]:
    """The names of the methods that run the classical stepper (the speed-error front)."""
    return [k for k, m in METHODS.items() if m.stepper == "classical"]


def make_method(name: str, substeps=None, checkpoint=None) -> Stepper:
    """A configured stepper for method ``name``, named after it; ``substeps`` goes to the
    steppers that take it, ``checkpoint`` to the neural ones."""
    m = method(name)
    opts = dict(m.options)
    if m.stepper == "neural" and checkpoint is not None:
        opts["checkpoint"] = checkpoint
    st = make_stepper(m.stepper, substeps=substeps, **opts)
    st.name = name
    return st
