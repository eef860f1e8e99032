"""The one place Taichi is initialised.

The backend and the floating-point precision come from one setting: the arguments of
:func:`init`, falling back to the environment variables ``PICA_TI_ARCH`` (``cpu`` default,
``cuda``, ``vulkan``) and ``PICA_TI_PRECISION`` (``f32`` default, ``f64`` for gradient
checks); ``PICA_TI_THREADS`` caps the CPU backend's threads (default: every core), e.g. 1
for a background job beside another one, where two threads per core run slower than one. ``PICA_TI_CLOTH_LOOPS`` (``parallel`` default, ``serial``) makes the cloth
energy kernels run their loops on one thread (see :func:`cloth_loops_serial`).
``PICA_TI_BLAS_THREADS`` (default 1) caps numpy's BLAS threads (see :func:`limit_blas_threads`).
Kernels ask :func:`real` for their float type and call :func:`ensure` first.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from pica_ti.errors import PicaError

ARCHS = ("cpu", "cuda", "vulkan")
PRECISIONS = ("f32", "f64")
ENV_ARCH = "PICA_TI_ARCH"
ENV_PRECISION = "PICA_TI_PRECISION"
ENV_THREADS = "PICA_TI_THREADS"
ENV_CLOTH_LOOPS = "PICA_TI_CLOTH_LOOPS"
ENV_BLAS_THREADS = "PICA_TI_BLAS_THREADS"
ENV_FUSED_SOLVE_MAX = "PICA_TI_FUSED_SOLVE_MAX"
#: the default of $PICA_TI_FUSED_SOLVE_MAX: a whole PCG solve in one serial launch beat the
#: parallel blocks 2.9x at 787 vertices on this project's 2-core VM and was level with them
#: at 4,879, so larger garments keep the blocks (which more cores speed up); on a GPU the
#: solve is never fused
FUSED_SOLVE_MAX_VERTICES = 4000


@dataclass(frozen=True)
class RuntimeConfig:
    """What Taichi was initialised with."""

    arch: str
    precision: str

    @property
    def torch_dtype(self) -> torch.dtype:
        return torch.float64 if self.precision == "f64" else torch.float32

    @property
    def numpy_dtype(self) -> type:
        return np.float64 if self.precision == "f64" else np.float32


_current: RuntimeConfig | None = None


def _resolve(arch: str | None, precision: str | None) -> RuntimeConfig:
    arch = (arch or os.environ.get(ENV_ARCH) or "cpu").lower()
    precision = (precision or os.environ.get(ENV_PRECISION) or "f32").lower()
    if arch not in ARCHS:
        raise PicaError(f"Taichi backend {arch!r} (argument arch or ${ENV_ARCH}) is not one of {ARCHS}")
    if precision not in PRECISIONS:
        raise PicaError(
            f"precision {precision!r} (argument precision or ${ENV_PRECISION}) is not one of {PRECISIONS}"
        )
    return RuntimeConfig(arch, precision)


def cpu_threads() -> int | None:
    """The CPU thread cap from ``$PICA_TI_THREADS`` (None: unset, every core)."""
    threads = os.environ.get(ENV_THREADS, "").strip()
    if not threads:
        return None
    if not threads.isdigit() or int(threads) < 1:
        raise PicaError(f"${ENV_THREADS} must be a positive integer (CPU threads), got {threads!r}")
    return int(threads)


def cloth_loops_serial() -> bool:
    """Whether the cloth energy kernels (pica_ti/kernels/energy.py) run their loops serially:
    ``$PICA_TI_CLOTH_LOOPS`` = ``parallel`` (default) or ``serial``; on a GPU always parallel.
    On a few-core CPU dispatching a parallel loop can cost more than a serial loop over a
    garment's springs (NOTES.md has the figures); on a many-core CPU parallel loops should win."""
    mode = os.environ.get(ENV_CLOTH_LOOPS, "").strip().lower() or "parallel"
    if mode not in ("parallel", "serial"):
        raise PicaError(f"${ENV_CLOTH_LOOPS} must be 'parallel' or 'serial', got {mode!r}")
    return mode == "serial" and ensure().arch == "cpu"


def fused_solve(num_vertices: int) -> bool:
    """Whether a garment of ``num_vertices`` runs each block-Jacobi PCG solve of the classical
    stepper as one serial launch (``pcg_fused`` in pica_ti/kernels/energy.py) instead of
    blocks of parallel loops: on a CPU when it has at most ``$PICA_TI_FUSED_SOLVE_MAX``
    vertices (default FUSED_SOLVE_MAX_VERTICES; 0 never), on a GPU never."""
    value = os.environ.get(ENV_FUSED_SOLVE_MAX, "").strip()
    if value and not value.isdigit():
        raise PicaError(f"${ENV_FUSED_SOLVE_MAX} must be a vertex count >= 0 (0: never fuse), got {value!r}")
    limit = int(value) if value else FUSED_SOLVE_MAX_VERTICES
    return ensure().arch == "cpu" and num_vertices <= limit


def limit_blas_threads() -> int | None:
    """Cap numpy's BLAS thread pool at ``$PICA_TI_BLAS_THREADS`` (default 1; ``all``: leave
    it). A process-wide side effect: every BLAS library loaded at the time except those
    inside torch's package (whose matmuls the network needs) is capped. The steppers' BLAS
    calls are small (skinning's (N,J) x (J,12) product, a 384x384 solve), but OpenBLAS's
    idle workers spin for about 0.1 s after each threaded call and take a core from Taichi's
    and torch's threads (NOTES.md has the effect on the neural stepper). Returns the cap set (None: left alone)."""
    value = os.environ.get(ENV_BLAS_THREADS, "").strip().lower() or "1"
    if value == "all":
        return None
    if not value.isdigit() or int(value) < 1:
        raise PicaError(f"${ENV_BLAS_THREADS} must be a positive integer or 'all', got {value!r}")
    from pathlib import Path

    from threadpoolctl import ThreadpoolController

    torch_dir = str(Path(torch.__file__).resolve().parent)
    ctl = ThreadpoolController()
    for lib in ctl.lib_controllers:
        if lib.user_api == "blas" and not str(Path(lib.filepath).resolve()).startswith(torch_dir):
            lib.set_num_threads(int(value))
    return int(value)


def init(arch: str | None = None, precision: str | None = None) -> RuntimeConfig:
    """Initialise Taichi (idempotent); re-initialises only when the setting changes.

    Re-initialising invalidates every Taichi field allocated before, so library code calls
    :func:`ensure` and only programs and tests call :func:`init` with explicit values.
    """
    global _current
    import taichi as ti

    cfg = _resolve(arch, precision)
    if _current == cfg:
        return cfg
    ti_arch = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}[cfg.arch]
    ti_float = ti.f64 if cfg.precision == "f64" else ti.f32
    threads = cpu_threads()
    limit_blas_threads()
    extra = {} if threads is None else {"cpu_max_num_threads": threads}
    ti.init(arch=ti_arch, default_fp=ti_float, default_ip=ti.i32, log_level=ti.WARN, offline_cache=True, **extra)
    got = ti.lang.impl.current_cfg().arch
    if got != ti_arch:
        raise PicaError(f"Taichi backend {cfg.arch!r} was asked for but is not available here (got {got})")
    _current = cfg
    return cfg


def current() -> RuntimeConfig | None:
    """The active configuration, or None before Taichi is initialised."""
    return _current


def ensure() -> RuntimeConfig:
    """Return the active configuration, initialising from the environment if needed."""
    return _current if _current is not None else init()


def real():
    """The Taichi float type of the active precision."""
    import taichi as ti

    return ti.f64 if ensure().precision == "f64" else ti.f32
