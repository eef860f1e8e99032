"""Kernel launches through a compiled Taichi graph (``ti.graph``), for less per-call overhead.

A Taichi kernel call spends most of its time on a garment-sized problem in Python before the
kernel starts: for each argument it looks up the kernel instance (type checks of every
ndarray) and sets it. Measured here (Taichi 1.7.4, this 2-core VM): the cloth energy kernel,
20 arguments, 576-622 us a call with no element to process, against a few us of work per
thousand elements. A compiled graph with the kernel as its one node takes the same arguments
by name and sets them in C++: a 20-ndarray toy kernel went 545 -> 122 us a call.

:func:`graph_launcher` wraps a kernel so that it is called exactly as before (positional
arguments, no return value); the compiled code is the same, so the results are bit-identical.
"""
from __future__ import annotations

import os

import taichi as ti

from pica_ti.errors import PicaError

#: "0" turns the graph launches off (every kernel is then called directly)
ENV_GRAPHS = "PICA_TI_KERNEL_GRAPHS"


def graphs_enabled() -> bool:
    """Whether kernels run through graphs (``$PICA_TI_KERNEL_GRAPHS``, default on)."""
    value = os.environ.get(ENV_GRAPHS, "1").strip()
    if value not in ("0", "1"):
        raise PicaError(f"${ENV_GRAPHS} must be 0 or 1, got {value!r}")
    return value == "1"


def _graph_arg(name: str, annotation):
    """The ti.graph.Arg of one kernel parameter, or None where a graph cannot take it."""
    nd = getattr(annotation, "ndim", None)
    if nd is not None and hasattr(annotation, "dtype"):
        return ti.graph.Arg(ti.graph.ArgKind.NDARRAY, name, dtype=annotation.dtype, ndim=nd)
    if annotation in (ti.i32, ti.f32, ti.f64, ti.i64):
        return ti.graph.Arg(ti.graph.ArgKind.SCALAR, name, annotation)
    return None


class GraphLauncher:
    """Calls ``kernel`` (a ``@ti.kernel`` taking ndarrays and scalars, returning nothing)
    through a one-node compiled graph, built on the first call."""

    def __init__(self, kernel):
        self.kernel = kernel
        prim = kernel._primal
        self.names = [a.name for a in prim.arguments]
        self.args = [_graph_arg(a.name, a.annotation) for a in prim.arguments]
        if any(a is None for a in self.args) or prim.return_type:
            raise PicaError(f"kernel {prim.func.__name__}: a graph takes only ndarray and scalar arguments "
                            "and no return value")
        self.graph = None

    def __call__(self, *values):
        if len(values) != len(self.names):
            raise TypeError(f"{self.kernel._primal.func.__name__}() takes {len(self.names)} arguments, "
                            f"got {len(values)}")
        if self.graph is None:
            gb = ti.graph.GraphBuilder()
            gb.dispatch(self.kernel, *self.args)
            self.graph = gb.compile()
        self.graph.run(dict(zip(self.names, values)))


def graph_launcher(kernel):
    """``kernel`` wrapped in a :class:`GraphLauncher` where graphs are on and can take it,
    else ``kernel`` itself."""
    if not graphs_enabled():
        return kernel
    try:
        return GraphLauncher(kernel)
    except PicaError:
        return kernel
