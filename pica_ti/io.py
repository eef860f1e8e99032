"""Files: the one atomic write (:func:`atomic_path` and the helpers over it), PNG images, and the
meshio export of body and garment sequences (an XDMF time series, per-frame OBJ/PLY).

All writes are atomic: files are written under a temporary name in the target folder and
moved into place with ``os.replace``, so an interrupted run never leaves a half file.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

import meshio
import numpy as np

FRAME_FORMATS = ("obj", "ply")


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ""):
    """A temporary file beside ``path`` to write to: moved onto ``path`` when the ``with``
    block ends, removed if it raises (an interrupt included). ``suffix`` ends the temporary
    name, for writers that choose the format from it (``.npz``, ``.png``, ``.obj``)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def check_out_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """``path`` as a Path if it is a folder or does not exist yet (nothing is created); a
    PicaError naming ``flag`` if it is a file or lies below one."""
    from pica_ti.errors import PicaError

    p = Path(path)
    for q in (p, *p.parents):
        if q.exists() and not q.is_dir():
            raise PicaError(f"{flag}: {str(q)!r} is a file, expected a folder (or a path that does not exist yet)")
        if q.exists():
            break
    return p


@contextmanager
def new_out_dir(path: str | os.PathLike):
    """Create the folder ``path`` for a run's outputs; if the run fails (any exception) and the
    folder did not exist before and is still empty, remove it again, so that a bad input
    leaves nothing behind."""
    p = Path(path)
    existed = p.exists()
    p.mkdir(parents=True, exist_ok=True)
    try:
        yield p
    except BaseException:
        if not existed and p.is_dir() and not any(p.iterdir()):
            p.rmdir()
        raise


@contextmanager
def staged_out_dir(path: str | os.PathLike, flag: str = "--out"):
    """A hidden folder beside ``path`` to write a run's outputs into, renamed onto ``path``
    when the ``with`` block ends and removed if it raises (an interrupt included), so that
    ``path`` is either absent or complete. ``path`` must not exist or be an empty folder
    (PicaError naming ``flag`` otherwise)."""
    from pica_ti.errors import PicaError

    p = check_out_dir(path, flag)
    if p.exists() and any(p.iterdir()):
        raise PicaError(f"{flag}: {str(p)!r} exists and is not empty; choose another folder or remove it")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=p.parent, prefix=f".{p.name}.", suffix=".partial"))
    try:
        yield tmp
        os.chmod(tmp, 0o755)
        if p.exists():
            p.rmdir()
        os.replace(tmp, p)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_png(path: str | os.PathLike, img: np.ndarray) -> None:
    """Write an (H,W) or (H,W,3) float image in [0,1] (or uint8, RGB) as PNG, atomically."""
    import cv2

    a = np.asarray(img)
    if a.dtype != np.uint8:
        a = np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)
    if a.ndim == 3:
        a = a[..., ::-1]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a))
    if not ok:
        raise OSError(f"could not encode {path}")
    atomic_write_bytes(path, buf.tobytes())


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_xdmf_sequence(path: str | os.PathLike, meshes: dict[str, tuple[np.ndarray, np.ndarray]],
                        times: np.ndarray) -> None:
    """Write named mesh sequences into one XDMF time series (``path`` and its ``.h5``).

    ``meshes`` maps a name to (positions (T,N,3) m, faces (F,3)). The grid's points are the
    first frame; every step carries point data ``position`` (N,3) and ``displacement``
    (position minus first frame; ParaView: Warp By Vector), and the cells carry ``part``
    (index into the names, in order). ``times`` (T,) seconds.
    """
    path = Path(path).resolve()
    names = list(meshes)
    T = len(times)
    pts, cells, part, offset = [], [], [], 0
    for i, name in enumerate(names):
        x, f = meshes[name]
        if x.shape[0] != T:
            raise ValueError(f"{name}: {x.shape[0]} frames, expected {T}")
        pts.append(x)
        cells.append(np.asarray(f, np.int64) + offset)
        part.append(np.full(len(f), i, np.int32))
        offset += x.shape[1]
    X = np.concatenate(pts, axis=1).astype(np.float64)
    tmpdir = Path(tempfile.mkdtemp(dir=path.parent, prefix=".xdmf."))
    try:
        tmp = tmpdir / path.name
        # meshio 5.3 opens the data file relative to the working directory, so write from
        # inside the temporary folder (restored below)
        cwd = os.getcwd()
        os.chdir(tmpdir)
        try:
            _write_series(path.name, X, cells, part, times)
        finally:
            os.chdir(cwd)
        h5 = tmp.with_suffix(".h5")
        os.replace(h5, path.with_suffix(".h5"))
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    atomic_write_json(path.with_suffix(".parts.json"), {"parts": names})


def _write_series(name, X, cells, part, times):
    with meshio.xdmf.TimeSeriesWriter(name) as w:
        w.write_points_cells(X[0], [("triangle", np.concatenate(cells))])
        for t in range(len(times)):
            w.write_data(float(times[t]), point_data={"position": X[t], "displacement": X[t] - X[0]},
                         cell_data={"part": [np.concatenate(part)]})


def read_xdmf_sequence(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read back what :func:`write_xdmf_sequence` wrote: (times (T,), positions (T,N,3),
    faces (F,3), part (F,))."""
    path = Path(path).resolve()
    cwd = os.getcwd()
    os.chdir(path.parent)  # see _write_series: meshio resolves the .h5 against the cwd
    try:
        with meshio.xdmf.TimeSeriesReader(path.name) as r:
            points, cells = r.read_points_cells()
            times, X, part = [], [], None
            for k in range(r.num_steps):
                t, pd, cd = r.read_data(k)
                times.append(t)
                X.append(pd["position"])
                part = cd["part"][0]
    finally:
        os.chdir(cwd)
    return np.array(times), np.stack(X), cells[0].data, part


def write_frame_meshes(folder: str | os.PathLike, name: str, positions: np.ndarray, faces: np.ndarray,
                       fmt: str = "obj") -> list[Path]:
    """Write ``positions`` (T,N,3) as ``folder/name_0000.fmt`` ... (OBJ or PLY), atomically."""
    if fmt not in FRAME_FORMATS:
        raise ValueError(f"per-frame format {fmt!r} is not one of {FRAME_FORMATS}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for t, x in enumerate(positions):
        p = folder / f"{name}_{t:04d}.{fmt}"
        tmp = folder / f".{p.stem}.tmp.{fmt}"
        meshio.write(str(tmp), meshio.Mesh(np.asarray(x, np.float64), [("triangle", np.asarray(faces, np.int32))]),
                     file_format=fmt if fmt == "obj" else "ply")
        os.replace(tmp, p)
        out.append(p)
    return out
