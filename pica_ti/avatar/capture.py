"""Import real multi-view captures into a pica_ti subject folder (:mod:`pica_ti.avatar.subject`),
and export a subject folder in the ActorsHQ layout.

Two source layouts are read; nothing is written until the file lists, the calibration and
the options have been checked, and the subject folder is written into a hidden folder beside
``out`` that is renamed onto ``out`` only when complete (:func:`pica_ti.io.staged_out_dir`), so
an error or a Ctrl-C leaves no folder behind.

**ActorsHQ** (the dataset of HumanRF). Checked against github.com/synthesiaresearch/humanrf at
commit c0c1fb7: ``README.md`` ("Dataset structure", "Calibration format"),
``actorshq/dataset/camera_data.py`` (``CameraData``, ``read_calibration_csv``,
``write_calibration_csv``), ``actorshq/dataset/volumetric_dataset.py``
(``VolumetricDatasetFilepaths``: ``RGB_PATTERN``, ``MASK_PATTERN``, ``get_mask``),
``actorshq/dataset/download_manager.py``, ``actorshq/toolbox/export_colmap.py`` and
``actorshq/dataset/native/ray_sampler.cu``. ``SRC`` is one scale folder of a sequence::

    Actor01/Sequence1/4x/                    SRC
        calibration.csv                      header name,w,h,rx,ry,rz,tx,ty,tz,fx,fy,px,py; a row per camera
        rgbs/CAM/CAM_rgbNNNNNN.jpg           RGB, background removed; NNNNNN the 6-digit frame number
        masks/CAM/CAM_maskNNNNNN.png         foreground mask, 8 bit (255 = person)

(cameras are named ``Cam001`` ... ``Cam160`` there; any name is taken). Also in ActorsHQ but not
read: ``light_annotations.csv``, and beside ``SRC`` ``../aabbs.csv``, ``../occupancy_grids/``,
``../meshes.abc``, ``../scene.json`` (number of frames; no frame rate, so ``fps`` is an option).

calibration.csv, per camera (``CameraData``'s docstring and properties):

- ``rx, ry, rz``: axis-angle (radians) of the **camera-to-world** rotation, and ``tx, ty, tz``
  the camera centre in world coordinates, metres: ``world = R_c2w @ cam + T``. Camera axes are
  right-down-forward, as in OpenCV (and COLMAP, which ``export_colmap.py`` writes with
  ``R_w2c = rotvec(-r)``, ``t = -R_w2c @ T``).
- ``fx, fy``: focal lengths divided by the image width and height; ``px, py``: the principal
  point divided by the width and height (``fx_pixel = w * fx``, ``cx_pixel = w * px``).
- Pixel centres: ActorsHQ's ray sampler puts pixel (i, j) at (i + 0.5, j + 0.5) and its COLMAP
  export uses ``w * px`` unchanged; pica_ti's K has the same convention
  (:mod:`pica_ti.avatar.raster`), so no half-pixel shift is applied.
- Optional ``k1, k2, k3`` columns (``CameraData`` fields that the published files do not carry)
  must be zero: distortion is refused, undistort the images first.

pica_ti's camera (world-to-camera, OpenCV) is then ``R = rotvec(r).T``, ``t = -R @ (tx, ty, tz)``
and ``K = [[w fx, 0, w px], [0, h fy, h py], [0, 0, 1]]``; :func:`export_actorshq` inverts it.
ActorsHQ's masks are read like its own ``get_mask`` does: the first channel when a mask has
three. ``read_calibration_csv`` uses a ``csv.DictReader``; header names and values are stripped
of spaces here, because the README's example header has them. ActorsHQ's loader offers
``crop_center_square`` because its cameras need not share one image size; ``crop_square``
does the same here (a subject needs one image size for every view).

**Generic**::

    SRC/cameras.json                         {CAM: {K (3x3 px), R (3x3), t (3,) m, width, height, [dist]}}
    SRC/images/CAM/NAME.png|.jpg             RGB; frames in sorted file-name order
    SRC/masks/CAM/NAME.png                   the mask of images/CAM/NAME.*

The cameras are pica_ti's (:class:`pica_ti.cameras.Camera`): OpenCV axes, world-to-camera,
K with pixel centres at +0.5. A K from OpenCV's own calibration (pixel centres at integers)
needs +0.5 on cx and cy: ``integer_centres=True``. ``dist`` (also ``distortion`` or ``D``), when
given, must be all zero. A pica_ti subject folder is itself a generic capture.

**Labels** (clothing, optional): ``labels_from=DIR`` reads ``DIR/CAM/NAME.png`` (generic: the
image's stem; ActorsHQ: ``CAM_labelNNNNNN.png`` or the mask's file name), 8-bit grey, 255 =
clothing, clipped to the mask; or ``label_colour=(r, g, b)`` with ``label_tol``: mask pixels
whose colour lies within ``label_tol`` (8-bit units, every channel) of it are clothing. Without
either the subject has no labels (``"labels": false``).

**Poses** (optional): an ``.npz`` with ``rotvec`` (T,J,3) rad, ``root_translation`` (T,3) m and
``bone_names`` (J,) naming the Anny rig's bones in its order (:func:`pica_ti.body.rig.load_anny`),
T the number of imported frames or of the capture's frames (then the same frames are taken).
Without one every frame is Anny's rest pose at the origin (``"poses": "rest (none given)"``).
SMPL / SMPL-X parameters (``global_orient``, ``body_pose``, ``betas``, ...) are refused: Anny's
skeleton is MakeHuman's, with other bones, rest joints and proportions than SMPL's, so no
simple per-bone mapping exists; retarget them to Anny first.
"""
from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from pica_ti.cameras import Camera
from pica_ti.errors import PicaError
from pica_ti.avatar.subject import (BG_BAD_FRACTION, FORMAT, VERSION, SubjectError, camera_from_json, declares_labels,
                                    read_json, read_png, background_mismatch, camera_to_json, frame_name,
                                    load_cameras)

CALIBRATION_COLUMNS = ("name", "w", "h", "rx", "ry", "rz", "tx", "ty", "tz", "fx", "fy", "px", "py")
DISTORTION_COLUMNS = ("k1", "k2", "k3", "p1", "p2")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
CAMERA_KEYS = ("K", "R", "t", "width", "height")
DISTORTION_KEYS = ("dist", "distortion", "D")
SMPL_KEYS = ("global_orient", "body_pose", "betas", "transl", "poses", "trans", "root_orient", "pose_body",
             "left_hand_pose", "right_hand_pose", "jaw_pose", "expression", "fullpose")
#: --label-tol default: 8-bit units per channel
LABEL_TOL = 30.0


class CaptureError(SubjectError):
    """A capture cannot be imported: a file missing or of the wrong size, a bad calibration,
    folders and cameras that do not match. Names the camera, frame and file."""


@dataclass
class Capture:
    """What a reader found (files, no pixels): ``views`` (V,) camera names, ``cameras`` (V,)
    pica_ti Cameras at the source image size, ``frame_ids`` (T,) the source's frame names
    (ActorsHQ: frame numbers; generic: image stems of the first view), ``images``, ``masks``
    and ``labels`` [V][T] paths (labels None without ``labels_from``); ``positions`` (T,) the
    selected frames' indices among the ``available`` frames of the capture."""

    layout: str
    root: Path
    views: list[str]
    cameras: list[Camera]
    frame_ids: list[str]
    images: list[list[Path]]
    masks: list[list[Path]]
    labels: list[list[Path]] | None
    positions: list[int]
    available: int
    labels_source: str | None = None


# ----------------------------------------------------------------------------- small helpers
def _check_name(name: str, where: str) -> str:
    """A camera name usable as a folder name."""
    if not isinstance(name, str) or not name or name in (".", "..") or any(c in name for c in "/\\\0") \
            or name.startswith(".") or name != name.strip():
        raise CaptureError(f"{where}: camera name {name!r} cannot be a folder name (no '/', no leading '.', "
                           "no surrounding spaces)")
    return name


def _select_frames(frames, n: int, where: str) -> list[int]:
    """Positions (sorted order) of the frames to import among ``n``: all (None), the first N
    (int), or the listed positions (sequence of ints)."""
    if frames is None:
        return list(range(n))
    if isinstance(frames, (int, np.integer)) and not isinstance(frames, bool):
        if not 1 <= frames <= n:
            raise CaptureError(f"--frames: asked for {frames} frames, {where} has {n}")
        return list(range(int(frames)))
    try:
        pos = [int(p) for p in frames]
    except (TypeError, ValueError):
        raise CaptureError(f"--frames: expected a count or a list of frame positions, got {frames!r}") from None
    bad = [p for p in pos if not 0 <= p < n]
    if bad or not pos or len(set(pos)) != len(pos):
        raise CaptureError(f"--frames: positions must be distinct and in 0..{n - 1} ({where} has {n} frames), "
                           f"got {list(frames)!r}")
    return pos


def _select_views(views, available: list[str], where: str) -> list[str]:
    if views is None:
        return list(available)
    views = list(views)
    if not views:
        raise CaptureError("--views: no camera named")
    for v in views:
        if v not in available:
            raise CaptureError(f"--views: no camera {v!r} in {where} (cameras: {', '.join(available)})")
    if len(set(views)) != len(views):
        raise CaptureError(f"--views: a camera is named twice in {views!r}")
    return views


def _image_files(d: Path) -> list[Path]:
    """The image files of folder ``d`` (PNG or JPG, not hidden), sorted by name."""
    return sorted(p for p in d.iterdir() if p.is_file() and not p.name.startswith(".")
                  and p.suffix.lower() in IMAGE_EXTENSIONS)


def _check_folders(img_root: Path, cams: list[str], views_given: bool, calib: Path) -> None:
    """Every camera has an image folder and (unless views were chosen) every image folder a
    camera."""
    if not img_root.is_dir():
        raise CaptureError(f"{img_root}: missing (the image folders, one per camera)")
    folders = sorted(p.name for p in img_root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not views_given:
        extra = [f for f in folders if f not in cams]
        if extra:
            raise CaptureError(f"{img_root / extra[0]}: image folder of camera {extra[0]!r}, which {calib} does not "
                               f"have (cameras: {', '.join(cams)}); remove it or pass --views")
    for v in cams:
        if v not in folders:
            raise CaptureError(f"{img_root / v}: missing: camera {v!r} of {calib} has no images"
                               + ("" if views_given else "; pass --views to import the others"))


# ----------------------------------------------------------------------------- ActorsHQ
def _rotvec_to_matrix(r) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(r, np.float64)).as_matrix()


def _matrix_to_rotvec(R) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, np.float64)).as_rotvec()


def read_calibration(path) -> dict[str, Camera]:
    """ActorsHQ's calibration.csv as {name: pica_ti Camera} (world-to-camera OpenCV R, t in
    metres, K in pixels; conversion in the module docstring), in file order. CaptureError
    naming the line, camera and column of a malformed entry."""
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: missing (the ActorsHQ camera calibration)")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            rows = [(reader.line_num, row) for row in reader]
    except (UnicodeDecodeError, csv.Error) as e:
        raise CaptureError(f"{path}: not a readable CSV file ({e})") from None
    rows = [(n, r) for n, r in rows if any(c.strip() for c in r)]
    if not rows:
        raise CaptureError(f"{path}: empty; expected a header {','.join(CALIBRATION_COLUMNS)} and a row per camera")
    header = [h.strip() for h in rows[0][1]]
    missing = [c for c in CALIBRATION_COLUMNS if c not in header]
    if missing:
        raise CaptureError(f"{path}: header lacks column(s) {', '.join(missing)} (expected "
                           f"{','.join(CALIBRATION_COLUMNS)}; got {','.join(header)})")
    if len(rows) == 1:
        raise CaptureError(f"{path}: no camera rows under the header")
    cams: dict[str, Camera] = {}
    for line, row in rows[1:]:
        if len(row) != len(header):
            raise CaptureError(f"{path}: line {line} has {len(row)} fields, the header {len(header)}")
        d = dict(zip(header, (c.strip() for c in row)))
        name = _check_name(d["name"], f"{path}: line {line}")
        where = f"{path}: line {line} (camera {name!r})"
        if name in cams:
            raise CaptureError(f"{where}: camera {name!r} appears twice")

        def num(col, integer=False):
            s = d[col]
            try:
                x = float(s)
            except ValueError:
                raise CaptureError(f"{where}: column {col!r} is not a number: {s!r}") from None
            if not math.isfinite(x):
                raise CaptureError(f"{where}: column {col!r} is not finite: {s!r}")
            if integer:
                if not x.is_integer() or x <= 0:
                    raise CaptureError(f"{where}: column {col!r} must be a positive whole number of pixels, got {s!r}")
                return int(x)
            return x

        w, h = num("w", True), num("h", True)
        for col in DISTORTION_COLUMNS:
            if col in d and d[col] != "" and num(col) != 0.0:
                raise CaptureError(f"{where}: distortion {col}={d[col]} is not zero; pica_ti cameras are pinholes "
                                   "(undistort the images and write zero distortion)")
        r = np.array([num("rx"), num("ry"), num("rz")])
        centre = np.array([num("tx"), num("ty"), num("tz")])
        fx, fy, px, py = num("fx"), num("fy"), num("px"), num("py")
        R = _rotvec_to_matrix(r).T  # calibration.csv holds camera-to-world; pica_ti wants world-to-camera
        K = np.array([[w * fx, 0.0, w * px], [0.0, h * fy, h * py], [0.0, 0.0, 1.0]])
        cam = Camera(K, R, -R @ centre, w, h)
        try:
            cam.validate(where)
        except PicaError as e:
            raise CaptureError(str(e)) from None
        cams[name] = cam
    return cams


def write_calibration(path, names: Sequence[str], cameras: Sequence[Camera]) -> None:
    """Write ActorsHQ's calibration.csv (atomically) for pica_ti cameras: the inverse of
    :func:`read_calibration`; floats at full precision (``repr``). CaptureError for a K with
    skew or a last row other than (0, 0, 1), which ActorsHQ cannot express."""
    import io

    from pica_ti.io import atomic_write_text

    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(CALIBRATION_COLUMNS)
    for name, c in zip(names, cameras):
        K = np.asarray(c.K, np.float64)
        if K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
            raise CaptureError(f"camera {name!r}: K {K.tolist()} has skew or a last row other than (0, 0, 1); "
                               "ActorsHQ's calibration cannot express it")
        R_c2w = np.asarray(c.R, np.float64).T
        centre = -R_c2w @ np.asarray(c.t, np.float64)
        r = _matrix_to_rotvec(R_c2w)
        w, h = int(c.width), int(c.height)
        wr.writerow([name, w, h, *map(repr, map(float, r)), *map(repr, map(float, centre)),
                     *(repr(float(x)) for x in (K[0, 0] / w, K[1, 1] / h, K[0, 2] / w, K[1, 2] / h))])
    atomic_write_text(path, buf.getvalue())


_AHQ_NUM = re.compile(r"^(?P<cam>.+)_(?P<kind>rgb|mask|label)(?P<num>\d{6})\.(?P<ext>[A-Za-z]+)$")


def _actorshq_files(d: Path, cam: str, kind: str, exts: tuple[str, ...]) -> dict[int, Path]:
    """{frame number: file} of ActorsHQ folder ``d`` for camera ``cam`` (``CAM_kindNNNNNN.ext``);
    CaptureError for an image file named otherwise or a frame given twice."""
    out: dict[int, Path] = {}
    for p in _image_files(d):
        m = _AHQ_NUM.match(p.name)
        if not m or m["cam"] != cam or m["kind"] != kind or p.suffix.lower() not in exts:
            raise CaptureError(f"{p}: not named like ActorsHQ's {kind} files of camera {cam!r}: expected "
                               f"{cam}_{kind}NNNNNN{'|'.join(exts)} (NNNNNN the 6-digit frame number)")
        n = int(m["num"])
        if n in out:
            raise CaptureError(f"{p}: frame {n} of camera {cam!r} is also in {out[n].name}; keep one")
        out[n] = p
    return out


def read_actorshq(root, frames=None, views: Sequence[str] | None = None, labels_from=None) -> Capture:
    """The ActorsHQ scale folder ``root`` (layout in the module docstring) as a :class:`Capture`:
    cameras from calibration.csv, the rgb and mask file of every selected camera and frame, and
    the label files under ``labels_from``. ``frames``: all, the first N, or positions in frame
    number order; ``views``: camera names (default all, in calibration.csv order). Reads no
    pixels. CaptureError naming the camera, frame and file at fault."""
    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"{root}: not a folder")
    calib = root / "calibration.csv"
    if not calib.is_file():
        scales = sorted(p.name for p in root.iterdir() if (p / "calibration.csv").is_file())
        hint = f"; pass one of its scale folders: {', '.join(str(root / s) for s in scales)}" if scales else ""
        raise CaptureError(f"{calib}: missing (an ActorsHQ scale folder holds calibration.csv, rgbs/, masks/){hint}")
    cams = read_calibration(calib)
    sel = _select_views(views, list(cams), str(calib))
    _check_folders(root / "rgbs", sel, views is not None, calib)
    per_cam = {v: _actorshq_files(root / "rgbs" / v, v, "rgb", IMAGE_EXTENSIONS) for v in sel}
    for v in sel:
        if not per_cam[v]:
            raise CaptureError(f"{root / 'rgbs' / v}: camera {v!r} has no images (expected {v}_rgbNNNNNN.jpg or .png)")
    numbers = sorted(set().union(*per_cam.values()))
    pos = _select_frames(frames, len(numbers), f"{root / 'rgbs'}")
    chosen = [numbers[p] for p in pos]
    images, masks, labels = [], [], [] if labels_from is not None else None
    for v in sel:
        row, mrow, lrow = [], [], []
        for n in chosen:
            if n not in per_cam[v]:
                other = next(u for u in sel if n in per_cam[u])
                want = root / "rgbs" / v / f"{v}_rgb{n:06d}.jpg"
                raise CaptureError(f"{want}: missing (nor .png): camera {v!r} has no image "
                                   f"of frame {n} (camera {other!r} has {per_cam[other][n].name}); cameras must have "
                                   "the same frames (pass --frames to import fewer)")
            row.append(per_cam[v][n])
            mf = root / "masks" / v / f"{v}_mask{n:06d}.png"
            if not mf.is_file():
                raise CaptureError(f"{mf}: missing: the mask of camera {v!r}, frame {n} ({per_cam[v][n].name})")
            mrow.append(mf)
            if labels is not None:
                lrow.append(_label_file(Path(labels_from) / v, [f"{v}_label{n:06d}.png", mf.name], v, n))
        images.append(row)
        masks.append(mrow)
        if labels is not None:
            labels.append(lrow)
    return Capture("actorshq", root, sel, [cams[v] for v in sel], [f"{n:06d}" for n in chosen], images, masks,
                   labels, pos, len(numbers), None if labels_from is None else f"from {Path(labels_from).resolve()}")


def _label_file(d: Path, names: list[str], cam: str, frame) -> Path:
    for n in names:
        if (d / n).is_file():
            return d / n
    raise CaptureError(f"{d / names[0]}: missing: the clothing label of camera {cam!r}, frame {frame} "
                       f"(--labels-from; looked for {' or '.join(names)})")


# ----------------------------------------------------------------------------- generic
def read_cameras_json(path, integer_centres: bool = False) -> dict[str, Camera]:
    """A JSON of OpenCV cameras ``{name: {K, R, t, width, height, [dist]}}`` (pica_ti's
    cameras.json) as {name: Camera}; ``dist`` must be zero; ``integer_centres`` adds 0.5 px to
    cx, cy (a K whose pixel centres are at integers, as OpenCV's calibration gives)."""
    path = Path(path)
    try:
        d = read_json(path)
    except SubjectError as e:
        raise CaptureError(str(e)) from None
    if not d:
        raise CaptureError(f"{path}: no cameras")
    cams = {}
    for name, c in d.items():
        _check_name(name, str(path))
        where = f"{path}: {name}"
        if not isinstance(c, dict):
            raise CaptureError(f"{where}: expected an object with {', '.join(CAMERA_KEYS)}")
        unknown = [k for k in c if k not in CAMERA_KEYS + DISTORTION_KEYS]
        if unknown:
            raise CaptureError(f"{where}: unknown field(s) {', '.join(map(repr, unknown))} (expected "
                               f"{', '.join(CAMERA_KEYS)} and optionally one of {', '.join(DISTORTION_KEYS)})")
        for k in DISTORTION_KEYS:
            if k in c:
                try:
                    dist = np.asarray(c[k], np.float64).ravel()
                except (TypeError, ValueError):
                    raise CaptureError(f"{where}.{k}: expected a list of distortion coefficients") from None
                if not (dist == 0).all():
                    raise CaptureError(f"{where}.{k}: distortion {dist.tolist()} is not zero; pica_ti cameras are "
                                       "pinholes: undistort the images first (cv2.undistort) and give zero distortion")
        try:
            cam = camera_from_json({k: c[k] for k in CAMERA_KEYS if k in c}, where)
        except SubjectError as e:
            raise CaptureError(str(e)) from None
        if integer_centres:
            cam.K = np.array(cam.K, np.float64)
            cam.K[:2, 2] += 0.5
        cams[name] = cam
    return cams


def read_generic(root, cameras=None, frames=None, views: Sequence[str] | None = None, labels_from=None,
                 integer_centres: bool = False) -> Capture:
    """The generic capture folder ``root`` (layout in the module docstring) as a
    :class:`Capture`; ``cameras`` the camera JSON (default ``root/cameras.json``). Frames are
    the images of each camera in sorted file-name order, matched across cameras by position.
    Reads no pixels. CaptureError naming the camera, frame and file at fault."""
    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"{root}: not a folder")
    cf = Path(cameras) if cameras is not None else root / "cameras.json"
    cams = read_cameras_json(cf, integer_centres)
    sel = _select_views(views, list(cams), str(cf))
    _check_folders(root / "images", sel, views is not None, cf)
    files = {}
    for v in sel:
        fs = _image_files(root / "images" / v)
        if not fs:
            raise CaptureError(f"{root / 'images' / v}: camera {v!r} has no images (expected *.png or *.jpg)")
        stems = [p.stem for p in fs]
        dup = next((s for s in stems if stems.count(s) > 1), None)
        if dup is not None:
            raise CaptureError(f"{root / 'images' / v}: two images named {dup!r} (different extensions); keep one")
        files[v] = fs
    counts = {v: len(files[v]) for v in sel}
    n = min(counts.values())
    if frames is None and len(set(counts.values())) > 1:
        lo, hi = min(counts, key=counts.get), max(counts, key=counts.get)
        raise CaptureError(f"{root / 'images' / lo}: camera {lo!r} has {counts[lo]} images, camera {hi!r} has "
                           f"{counts[hi]}; every camera needs one image per frame (pass --frames {n} to import the "
                           "first ones)")
    pos = _select_frames(frames, n, f"{root / 'images'} (the camera with fewest images)")
    images, masks, labels = [], [], [] if labels_from is not None else None
    for v in sel:
        row = [files[v][p] for p in pos]
        mrow, lrow = [], []
        for p, f in zip(pos, row):
            mf = root / "masks" / v / (f.stem + ".png")
            if not mf.is_file():
                raise CaptureError(f"{mf}: missing: the mask of camera {v!r}, frame {p} ({f.name})")
            mrow.append(mf)
            if labels is not None:
                lrow.append(_label_file(Path(labels_from) / v, [f.stem + ".png"], v, f"{p} ({f.name})"))
        images.append(row)
        masks.append(mrow)
        if labels is not None:
            labels.append(lrow)
    return Capture("generic", root, sel, [cams[v] for v in sel], [files[sel[0]][p].stem for p in pos], images,
                   masks, labels, pos, n,
                   None if labels_from is None else f"from {Path(labels_from).resolve()}")


# ----------------------------------------------------------------------------- pixels
def _read(path: Path, kind: str, where: str) -> np.ndarray:
    """An 8-bit image: (H,W,3) RGB for kind 'image', (H,W) grey for 'mask'/'label' (a colour
    mask gives its first channel, as ActorsHQ's reader does)."""
    import cv2

    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise CaptureError(f"{path}: not a readable image ({where})")
    if a.dtype != np.uint8:
        raise CaptureError(f"{path}: expected 8-bit values, got {a.dtype} ({where})")
    if kind == "image":
        if a.ndim != 3 or a.shape[2] not in (3, 4):
            raise CaptureError(f"{path}: expected an RGB image, got shape {a.shape} ({where})")
        return np.ascontiguousarray(a[..., 2::-1])  # BGR(A) -> RGB
    if a.ndim == 3:
        a = a[..., 0]
    return np.ascontiguousarray(a)


def _crop_box(cam: Camera) -> tuple[int, int, int]:
    """(x0, y0, side) of the centred square crop ActorsHQ's crop_center_square takes."""
    side = min(cam.width, cam.height)
    off = abs(cam.width - cam.height) // 2
    return (off, 0, side) if cam.width > cam.height else (0, off, side)


def crop_camera(cam: Camera) -> Camera:
    """``cam`` for its centred square crop (side = the shorter edge, pixels): the principal
    point moves by the crop's offset, the focal lengths stay."""
    x0, y0, side = _crop_box(cam)
    K = np.array(cam.K, np.float64)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return Camera(K, cam.R, cam.t, side, side)


def labels_from_colour(image: np.ndarray, mask: np.ndarray, colour, tol: float) -> np.ndarray:
    """(H,W) uint8 clothing label from an (H,W,3) uint8 RGB image and its (H,W) uint8 mask: the
    mask's value where the image is within ``tol`` (8-bit units, every channel) of ``colour``
    (r, g, b in 0..255), else 0."""
    near = (np.abs(image.astype(np.int16) - np.asarray(colour, np.int16)).max(-1) <= tol)
    return np.where(near, mask, 0).astype(np.uint8)


def _check_colour(colour, tol) -> tuple[tuple[int, int, int], float]:
    try:
        c = tuple(int(x) for x in colour)
    except (TypeError, ValueError):
        raise CaptureError(f"--label-colour: expected R,G,B in 0..255, got {colour!r}") from None
    if len(c) != 3 or not all(0 <= x <= 255 for x in c) or any(float(x) != int(x) for x in colour):
        raise CaptureError(f"--label-colour: expected three whole numbers R,G,B in 0..255, got {colour!r}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not math.isfinite(tol) or not 0 <= tol <= 255:
        raise CaptureError(f"--label-tol: expected a number in 0..255 (8-bit units), got {tol!r}")
    return c, float(tol)


# ----------------------------------------------------------------------------- poses
def anny_bone_names(topology: str = "notoes_collapse10pc") -> list[str]:
    """The Anny rig's bone names (J,), in its order (pica_ti.body.rig.load_anny)."""
    from pica_ti.body.rig import load_anny

    return list(load_anny({}, topology).bone_names)


def read_poses(path, frames: int, positions: Sequence[int], available: int, bone_names: list[str]):
    """(rotvec (T,J,3) rad, root_translation (T,3) m) from an Anny-rig pose ``.npz`` for the
    ``frames`` imported frames: its T is ``frames``, or ``available`` (the capture's frame
    count; then ``positions`` are taken). CaptureError naming the file and field; SMPL(-X)
    parameters are refused (module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"--poses: {path} does not exist")
    try:
        z = np.load(path, allow_pickle=False)
        keys = list(z.keys()) if hasattr(z, "keys") else []
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise CaptureError(f"{path}: not a readable .npz ({e})") from None
    smpl = [k for k in keys if k in SMPL_KEYS]
    if smpl and "bone_names" not in keys:
        raise CaptureError(f"{path}: looks like SMPL/SMPL-X parameters ({', '.join(smpl)}); only Anny-rig poses are "
                           "accepted (rotvec (T,J,3) rad, root_translation (T,3) m, bone_names (J,) naming Anny's "
                           "bones): retarget the motion to Anny first")
    for k in ("rotvec", "root_translation", "bone_names"):
        if k not in keys:
            raise CaptureError(f"{path}: missing array {k!r} (expected rotvec (T,J,3), root_translation (T,3), "
                               "bone_names (J,) of the Anny rig)")
    rv, tr = np.asarray(z["rotvec"]), np.asarray(z["root_translation"])
    names = [str(b) for b in z["bone_names"]]
    if names != bone_names:
        i = next((i for i, (a, b) in enumerate(zip(names, bone_names)) if a != b), min(len(names), len(bone_names)))
        got = names[i] if i < len(names) else "(none)"
        want = bone_names[i] if i < len(bone_names) else "(none)"
        raise CaptureError(f"{path}: 'bone_names' do not match the Anny rig ({len(names)} names against "
                           f"{len(bone_names)}; first difference at index {i}: {got!r}, Anny has {want!r})")
    J = len(names)
    if rv.ndim != 3 or rv.shape[1:] != (J, 3):
        raise CaptureError(f"{path}: 'rotvec' must be (T,{J},3), got {rv.shape}")
    if tr.ndim != 2 or tr.shape[1] != 3 or tr.shape[0] != rv.shape[0]:
        raise CaptureError(f"{path}: 'root_translation' must be ({rv.shape[0]},3) like 'rotvec', got {tr.shape}")
    if not (np.issubdtype(rv.dtype, np.number) and np.issubdtype(tr.dtype, np.number)):
        raise CaptureError(f"{path}: 'rotvec' and 'root_translation' must be numeric")
    if rv.shape[0] == frames:
        pass
    elif rv.shape[0] == available:
        rv, tr = rv[list(positions)], tr[list(positions)]
    else:
        raise CaptureError(f"{path}: {rv.shape[0]} frames, expected {frames} (the imported frames)"
                           + (f" or {available} (the capture's)" if available != frames else ""))
    if not (np.isfinite(rv).all() and np.isfinite(tr).all()):
        raise CaptureError(f"{path}: pose arrays contain NaN or Inf")
    return rv.astype(np.float64), tr.astype(np.float64)


# ----------------------------------------------------------------------------- writing
def write_subject(cap: Capture, out, poses=None, label_colour=None, label_tol: float = LABEL_TOL,
                  holdout: Sequence[str] = (), background=None, fps: float = 30.0,
                  topology: str = "notoes_collapse10pc", garment: str | None = None, crop_square: bool = False,
                  progress: bool = True) -> dict:
    """Write the capture ``cap`` as a subject folder at ``out`` (which must not exist or be
    empty): images and masks as PNG (JPGs decoded once, then lossless), labels when ``cap``
    has label files or ``label_colour`` is given, cameras.json, poses.npz (``poses`` file or
    the rest pose) and subject.json last. ``holdout``: camera names kept for evaluation;
    ``background``: [r,g,b] in [0,1] when the images show one outside the masks (checked),
    else None; ``garment``: a template name (pica_ti.cloth.garment.TEMPLATES) as the fit's
    clothing hint; ``crop_square``: centred square crops (module docstring). Returns the
    subject.json contents. ``out`` appears only when complete."""
    from pica_ti.body.rig import ANNY_TOPOLOGIES
    from pica_ti.cloth.garment import TEMPLATES
    from pica_ti.io import atomic_path, atomic_write_json, check_out_dir, staged_out_dir, write_png

    out = check_out_dir(out)
    if out.exists() and any(out.iterdir()):
        raise CaptureError(f"--out: {str(out)!r} exists and is not empty; choose another folder or remove it")
    if cap.labels is not None and label_colour is not None:
        raise CaptureError("--labels-from and --label-colour: give one source of clothing labels, not both")
    if label_colour is not None:
        label_colour, label_tol = _check_colour(label_colour, label_tol)
    holdout = list(holdout or [])
    for h in holdout:
        if h not in cap.views:
            raise CaptureError(f"--holdout: {h!r} is not an imported camera ({', '.join(cap.views)})")
    if len(set(holdout)) != len(holdout) or len(holdout) >= len(cap.views):
        raise CaptureError(f"--holdout: names must be distinct and leave a training view, got {holdout!r}")
    if background is not None:
        try:
            background = [float(x) for x in background]
        except (TypeError, ValueError):
            raise CaptureError(f"--background: expected r,g,b in [0,1], got {background!r}") from None
        if len(background) != 3 or not all(0.0 <= x <= 1.0 for x in background):
            raise CaptureError(f"--background: expected r,g,b in [0,1], got {background!r}")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise CaptureError(f"--fps: expected a frame rate > 0, got {fps!r}")
    if topology not in ANNY_TOPOLOGIES:
        raise CaptureError(f"--body-topology: {topology!r} is not one of {', '.join(ANNY_TOPOLOGIES)}")
    if garment is not None and garment not in TEMPLATES:
        raise CaptureError(f"--garment-template: {garment!r} is not one of {', '.join(TEMPLATES)}")
    cams = [crop_camera(c) for c in cap.cameras] if crop_square else list(cap.cameras)
    sizes = {(c.width, c.height) for c in cams}
    if len(sizes) > 1:
        by = {}
        for v, c in zip(cap.views, cams):
            by.setdefault(f"{c.width}x{c.height}", []).append(v)
        listed = "; ".join(f"{s}: {', '.join(vs[:6])}{' ...' if len(vs) > 6 else ''}" for s, vs in by.items())
        raise CaptureError(f"cameras of different image sizes ({listed}); a subject needs one size for every view: "
                           "pass --views with cameras of one size" + ("" if crop_square else ", or --crop-square"))
    T = len(cap.frame_ids)
    bones = anny_bone_names(topology)
    if poses is not None:
        rotvec, root_tr = read_poses(poses, T, cap.positions, cap.available, bones)
        pose_note = f"from {Path(poses).resolve()}"
    else:
        rotvec, root_tr = np.zeros((T, len(bones), 3)), np.zeros((T, 3))
        pose_note = "rest (none given)"
    with_labels = cap.labels is not None or label_colour is not None
    label_note = cap.labels_source if cap.labels is not None else \
        (f"colour key {list(label_colour)} within {label_tol:g}" if label_colour is not None else None)

    with staged_out_dir(out) as tmp:
        atomic_write_json(tmp / "cameras.json", {v: camera_to_json(c) for v, c in zip(cap.views, cams)})
        with atomic_path(tmp / "poses.npz", ".npz") as p:
            np.savez(p, rotvec=rotvec, root_translation=root_tr, bone_names=np.array(bones))
        kinds = ("images", "masks", "labels") if with_labels else ("images", "masks")
        for k in kinds:
            for v in cap.views:
                (tmp / k / v).mkdir(parents=True)
        first: dict[int, tuple[tuple[int, int], Path]] = {}
        for t in tqdm(range(T), desc="import", unit="frame", disable=not progress):
            for i, v in enumerate(cap.views):
                where = f"camera {v!r}, frame {cap.frame_ids[t]}"
                src = cap.images[i][t]
                img = _read(src, "image", where)
                size = (img.shape[1], img.shape[0])
                if i in first and first[i][0] != size:
                    s0, p0 = first[i]
                    raise CaptureError(f"{src}: image is {size[0]}x{size[1]} but {p0.name} of the same camera is "
                                       f"{s0[0]}x{s0[1]} ({where}); images of mixed sizes within a camera")
                first.setdefault(i, (size, src))
                c = cap.cameras[i]
                if size != (c.width, c.height):
                    raise CaptureError(f"{src}: image is {size[0]}x{size[1]}, the calibration says camera {v!r} is "
                                       f"{c.width}x{c.height} ({where})")
                mask = _read(cap.masks[i][t], "mask", where)
                if mask.shape != img.shape[:2]:
                    raise CaptureError(f"{cap.masks[i][t]}: mask is {mask.shape[1]}x{mask.shape[0]}, its image "
                                       f"{src.name} is {size[0]}x{size[1]} ({where})")
                label = None
                if cap.labels is not None:
                    label = _read(cap.labels[i][t], "label", where)
                    if label.shape != mask.shape:
                        raise CaptureError(f"{cap.labels[i][t]}: label is {label.shape[1]}x{label.shape[0]}, its "
                                           f"image {src.name} is {size[0]}x{size[1]} ({where})")
                    label = np.minimum(label, mask)  # clothing lies inside the person
                elif label_colour is not None:
                    label = labels_from_colour(img, mask, label_colour, label_tol)
                if crop_square:
                    x0, y0, side = _crop_box(c)
                    img, mask = img[y0:y0 + side, x0:x0 + side], mask[y0:y0 + side, x0:x0 + side]
                    if label is not None:
                        label = label[y0:y0 + side, x0:x0 + side]
                if background is not None:
                    bad, outside = background_mismatch(img, mask, background)
                    if bad > BG_BAD_FRACTION * outside:
                        raise CaptureError(f"{cap.masks[i][t]}: {bad} pixels outside the mask "
                                           f"({100 * bad / outside:.1f}%) of {src.name} are not the background "
                                           f"{background} given ({where}); give no --background for a real "
                                           "background")
                write_png(tmp / "images" / v / frame_name(t), img)
                write_png(tmp / "masks" / v / frame_name(t), mask)
                if label is not None:
                    write_png(tmp / "labels" / v / frame_name(t), label)
        meta = {"format": FORMAT, "version": VERSION, "frames": T, "fps": float(fps), "views": list(cap.views),
                "holdout": holdout, "background": background, "labels": with_labels, "poses": pose_note,
                "body": {"model": "anny", "topology": topology, "phenotype": {}}}
        if garment is not None:
            meta["garment"] = {"name": garment, "template": garment, "params": {}}
        meta["source"] = {"layout": cap.layout, "path": str(cap.root.resolve()), "frames": list(cap.frame_ids),
                          "labels": label_note, "crop_square": bool(crop_square)}
        atomic_write_json(tmp / "subject.json", meta)
    return meta


def import_actorshq(src, out, frames=None, views=None, labels_from=None, label_colour=None, poses=None,
                    progress: bool = True, **kw) -> dict:
    """Import the ActorsHQ scale folder ``src`` into the subject folder ``out``:
    :func:`read_actorshq` then :func:`write_subject` (``kw``: its other options). Returns
    subject.json's contents."""
    cap = read_actorshq(src, frames, views, labels_from)
    return write_subject(cap, out, poses=poses, label_colour=label_colour, progress=progress, **kw)


def import_generic(src, out, cameras=None, frames=None, views=None, labels_from=None, label_colour=None,
                   poses=None, progress: bool = True, integer_centres: bool = False, **kw) -> dict:
    """Import the generic capture folder ``src`` (``cameras``: its camera JSON, default
    ``src/cameras.json``) into the subject folder ``out``: :func:`read_generic` then
    :func:`write_subject`. Returns subject.json's contents."""
    cap = read_generic(src, cameras, frames, views, labels_from, integer_centres)
    return write_subject(cap, out, poses=poses, label_colour=label_colour, progress=progress, **kw)


def detect_layout(src, cameras=None) -> str:
    """'actorshq' when ``src`` holds calibration.csv, 'generic' when it holds cameras.json or
    ``cameras`` is given; CaptureError otherwise."""
    src = Path(src)
    if not src.is_dir():
        raise CaptureError(f"{src}: not a folder (expected a capture folder)")
    if cameras is not None:
        return "generic"
    if (src / "calibration.csv").is_file():
        return "actorshq"
    if (src / "cameras.json").is_file():
        return "generic"
    raise CaptureError(f"{src}: holds neither calibration.csv (ActorsHQ) nor cameras.json (generic); pass --layout "
                       "and --cameras")


# ----------------------------------------------------------------------------- export
def export_actorshq(subject_dir, out, progress: bool = False) -> Path:
    """Write the subject folder ``subject_dir`` in ActorsHQ's layout at ``out`` (must not
    exist or be empty): calibration.csv (:func:`write_calibration`), ``rgbs/VIEW/VIEW_rgbNNNNNN.png``
    (PNG, not ActorsHQ's JPG, to stay lossless), ``masks/VIEW/VIEW_maskNNNNNN.png``; and two
    pica_ti extras ActorsHQ lacks: ``labels/VIEW/VIEW_labelNNNNNN.png`` when the subject has
    labels, and a copy of ``poses.npz``. Frame t is frame number t. ``../aabbs.csv`` and the
    occupancy grids that HumanRF's loader also reads are not written. Returns ``out``."""
    from pica_ti.io import atomic_write_bytes, check_out_dir, staged_out_dir, write_png

    root = Path(subject_dir)
    meta = read_json(root / "subject.json")
    names, cams = load_cameras(root)
    T = meta.get("frames")
    if isinstance(T, bool) or not isinstance(T, int) or T < 1:
        raise SubjectError(f"{root / 'subject.json'}: field 'frames' must be a positive integer, got {T!r}")
    with_labels = declares_labels(root, meta)
    out = check_out_dir(out)
    with staged_out_dir(out) as tmp:
        write_calibration(tmp / "calibration.csv", names, cams)
        kinds = [("images", "rgbs", "rgb", 3), ("masks", "masks", "mask", 1)]
        if with_labels:
            kinds.append(("labels", "labels", "label", 1))
        for v, c in zip(names, cams):
            for _, folder, _, _ in kinds:
                (tmp / folder / v).mkdir(parents=True)
        for t in tqdm(range(T), desc="export", unit="frame", disable=not progress):
            for v, c in zip(names, cams):
                for kind, folder, word, ch in kinds:
                    a = read_png(root / kind / v / frame_name(t), ch, (c.width, c.height), f"view {v!r}, frame {t}")
                    write_png(tmp / folder / v / f"{v}_{word}{t:06d}.png", a)
        if (root / "poses.npz").is_file():
            atomic_write_bytes(tmp / "poses.npz", (root / "poses.npz").read_bytes())
    return out


__all__ = ["Capture", "CaptureError", "read_actorshq", "read_generic", "read_calibration", "write_calibration",
           "read_cameras_json", "read_poses", "write_subject", "import_actorshq", "import_generic",
           "export_actorshq", "detect_layout", "labels_from_colour", "crop_camera", "anny_bone_names"]
