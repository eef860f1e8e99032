"""The subject folder: a multi-view capture of one clothed person, and its validating loader.

Layout (names are fixed; ``VIEW`` is a camera name, ``TTTT`` a 4-digit frame index)::

    subject.json            format, frames, fps, views, holdout, background, labels, body, garment hint
    cameras.json            {VIEW: {K (3x3 px), R (3x3), t (3,) m, width, height}}  OpenCV, world-to-camera
    poses.npz               rotvec (T,J,3) rad, root_translation (T,3) m, bone_names (J,)
    images/VIEW/TTTT.png    RGB 8-bit
    masks/VIEW/TTTT.png     foreground mask, 8-bit grey (255 = person)
    labels/VIEW/TTTT.png    clothing label, 8-bit grey (255 = clothing); inside the mask; optional
    gt/                     optional ground truth (synthetic subjects only); the loader ignores it

Labels are optional because real captures have none: a folder without ``labels/`` (or whose
subject.json says ``"labels": false``) loads with ``Subject.labels = None``. A subject that
says ``"labels": true`` or has a ``labels/`` folder must have a label for every view and frame.
``background`` may be absent or null (a real capture's arbitrary background): then no pixel
outside the masks is checked.

Every problem is reported as a :class:`SubjectError` naming the file, field or view/frame.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pica_ti.cameras import Camera
from pica_ti.errors import PicaError

FORMAT = "pica_ti-subject"
VERSION = 1
#: fraction of a view's mask-free pixels that may differ from the declared background, and by how much
BG_TOLERANCE = 8 / 255
BG_BAD_FRACTION = 0.01
#: a label pixel may exceed its mask pixel by this much (8-bit rounding of anti-aliased edges)
LABEL_SLACK = 2 / 255


class SubjectError(PicaError):
    """A subject folder is unusable: missing file or view, wrong size, inconsistent masks."""


@dataclass
class Subject:
    """A loaded subject. images (V,T,H,W,3), masks (V,T,H,W), labels (V,T,H,W) uint8 in the
    order of ``views`` (labels None when the subject has none: real captures); cameras a list
    of Camera in the same order; rotvec (T,J,3) rad, root_translation (T,3) m; meta is
    subject.json."""

    root: Path
    views: list[str]
    cameras: list[Camera]
    images: np.ndarray
    masks: np.ndarray
    labels: np.ndarray | None
    rotvec: np.ndarray
    root_translation: np.ndarray
    bone_names: list[str]
    meta: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        """Number of frames T loaded."""
        return int(self.images.shape[1])

    @property
    def holdout(self) -> list[str]:
        """Names of the views held out for evaluation (subject.json 'holdout')."""
        return list(self.meta.get("holdout", []))

    def split(self) -> tuple[list[int], list[int]]:
        """Indices into ``views`` of the training views and the held-out views."""
        hold = set(self.holdout)
        return ([i for i, v in enumerate(self.views) if v not in hold],
                [i for i, v in enumerate(self.views) if v in hold])

    def image(self, v: int, t: int) -> np.ndarray:
        """(H,W,3) float32 in [0,1] of view index v, frame t."""
        return self.images[v, t].astype(np.float32) / 255.0


def frame_name(t: int) -> str:
    """File name of frame t inside a view folder: TTTT.png."""
    return f"{t:04d}.png"


# ----------------------------------------------------------------------------- writing
def camera_to_json(cam: Camera) -> dict:
    """A Camera as the cameras.json entry {K, R, t, width, height} (lists, pixels and metres)."""
    return {"K": np.asarray(cam.K).tolist(), "R": np.asarray(cam.R).tolist(), "t": np.asarray(cam.t).tolist(),
            "width": int(cam.width), "height": int(cam.height)}


# ----------------------------------------------------------------------------- loading
def read_json(path: Path) -> dict:
    """The JSON object in ``path``; SubjectError naming it when missing, malformed or not an object."""
    if not path.is_file():
        raise SubjectError(f"{path}: missing (every subject folder needs it)")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SubjectError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(d, dict):
        raise SubjectError(f"{path}: expected a JSON object at the top level")
    return d


def camera_from_json(d, where: str) -> Camera:
    """A validated Camera from a cameras.json entry {K, R, t, width, height}; SubjectError naming ``where``."""
    if not isinstance(d, dict):
        raise SubjectError(f"{where}: expected an object with K, R, t, width, height")
    for k in ("K", "R", "t", "width", "height"):
        if k not in d:
            raise SubjectError(f"{where}: missing field {k!r}")
    try:
        K, R, t = (np.asarray(d[k], np.float64) for k in ("K", "R", "t"))
    except (TypeError, ValueError):
        raise SubjectError(f"{where}: K, R and t must be numeric arrays") from None
    cam = Camera(K, R, t, d["width"], d["height"])
    try:
        cam.validate(where)
    except PicaError as e:
        raise SubjectError(str(e)) from None
    return cam


def read_png(path: Path, channels: int, size: tuple[int, int], where: str) -> np.ndarray:
    """An 8-bit image (H,W) grey for ``channels`` 1, else (H,W,3) RGB, of ``size`` = (W, H) px;
    SubjectError naming the file and ``where`` otherwise."""
    import cv2

    if not path.is_file():
        raise SubjectError(f"{path}: missing ({where})")
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise SubjectError(f"{path}: not a readable image ({where})")
    if channels == 1:
        if a.ndim == 3:
            raise SubjectError(f"{path}: expected a single-channel grey PNG, got {a.shape[2]} channels")
    else:
        if a.ndim != 3 or a.shape[2] not in (3, 4):
            raise SubjectError(f"{path}: expected an RGB PNG, got shape {a.shape}")
        a = a[..., 2::-1] if a.shape[2] == 3 else a[..., [2, 1, 0]]
    if a.dtype != np.uint8:
        raise SubjectError(f"{path}: expected 8-bit values, got {a.dtype}")
    if (a.shape[1], a.shape[0]) != size:
        raise SubjectError(f"{path}: image is {a.shape[1]}x{a.shape[0]}, camera {where} says {size[0]}x{size[1]}")
    return np.ascontiguousarray(a)


def load_cameras(path, views: list[str] | None = None) -> tuple[list[str], list[Camera]]:
    """(names, cameras) of the subject folder ``path``'s views ``views`` (default all, in
    subject.json order), validated; no image is read."""
    root = Path(path)
    mf = root / "subject.json"
    meta = read_json(mf)
    all_views = meta.get("views")
    if not isinstance(all_views, list) or not all_views:
        raise SubjectError(f"{mf}: field 'views' must be a non-empty list of view names")
    sel = list(all_views) if views is None else list(views)
    cf = root / "cameras.json"
    cams_d = read_json(cf)
    cams = []
    for v in sel:
        if v not in all_views:
            raise SubjectError(f"{mf}: no view named {v!r} (views: {', '.join(all_views)})")
        if v not in cams_d:
            raise SubjectError(f"{cf}: view {v!r} is listed in subject.json but has no camera")
        cams.append(camera_from_json(cams_d[v], f"{cf}: {v}"))
    return sel, cams


def load_subject(path, views: list[str] | None = None, frames: int | None = None) -> Subject:
    """Load and validate the subject folder ``path`` (layout in the module docstring).

    views: a subset of view names (default all, in subject.json order); frames: load only
    the first ``frames`` frames. Raises SubjectError naming what is wrong."""
    root = Path(path)
    if not root.is_dir():
        raise SubjectError(f"{root}: not a folder")
    meta = read_json(root / "subject.json")
    mf = root / "subject.json"
    if meta.get("format") != FORMAT:
        raise SubjectError(f"{mf}: field 'format' must be {FORMAT!r}, got {meta.get('format')!r}")
    for k in ("frames", "views"):
        if k not in meta:
            raise SubjectError(f"{mf}: missing field {k!r}")
    T = meta["frames"]
    if isinstance(T, bool) or not isinstance(T, int) or T < 1:
        raise SubjectError(f"{mf}: field 'frames' must be a positive integer, got {T!r}")
    all_views = meta["views"]
    if not isinstance(all_views, list) or not all_views or not all(isinstance(v, str) for v in all_views):
        raise SubjectError(f"{mf}: field 'views' must be a non-empty list of view names")
    if len(set(all_views)) != len(all_views):
        raise SubjectError(f"{mf}: field 'views' names a view twice")
    hold = meta.get("holdout", [])
    if not isinstance(hold, list) or any(h not in all_views for h in hold):
        raise SubjectError(f"{mf}: field 'holdout' must list names from 'views', got {hold!r}")
    if len(hold) >= len(all_views):
        raise SubjectError(f"{mf}: field 'holdout' leaves no training view")
    bg = meta.get("background")
    if bg is not None and (not isinstance(bg, list) or len(bg) != 3
                           or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and 0 <= x <= 1
                                      for x in bg)):
        raise SubjectError(f"{mf}: field 'background' must be [r, g, b] in [0, 1], null or absent, got {bg!r}")
    has_labels = declares_labels(root, meta)
    if frames is not None:
        if not 1 <= frames <= T:
            raise SubjectError(f"{root}: asked for {frames} frames, the subject has {T}")
        T = frames
    sel, cams = load_cameras(root, views)
    cf = root / "cameras.json"
    rotvec, root_tr, bones = _load_poses(root / "poses.npz", meta["frames"])
    H, W = cams[0].height, cams[0].width
    for v, c in zip(sel, cams):
        if (c.width, c.height) != (W, H):
            raise SubjectError(f"{cf}: view {v!r} is {c.width}x{c.height}, view {sel[0]!r} is {W}x{H}; "
                               "all views must share one image size")
    images = np.empty((len(sel), T, H, W, 3), np.uint8)
    masks = np.empty((len(sel), T, H, W), np.uint8)
    labels = np.empty((len(sel), T, H, W), np.uint8) if has_labels else None
    kinds = ("images", "masks", "labels") if has_labels else ("images", "masks")
    for i, v in enumerate(sel):
        for kind in kinds:
            d = root / kind / v
            if not d.is_dir():
                raise SubjectError(f"{d}: missing folder for view {v!r} ({kind})")
        for t in range(T):
            where = f"view {v!r}, frame {t}"
            images[i, t] = read_png(root / "images" / v / frame_name(t), 3, (W, H), where)
            masks[i, t] = read_png(root / "masks" / v / frame_name(t), 1, (W, H), where)
            if labels is not None:
                labels[i, t] = read_png(root / "labels" / v / frame_name(t), 1, (W, H), where)
            _check_consistent(root, v, t, images[i, t], masks[i, t], None if labels is None else labels[i, t], bg)
    return Subject(root, sel, cams, images, masks, labels, rotvec[:T], root_tr[:T], bones, meta)


def declares_labels(root: Path, meta: dict) -> bool:
    """Whether the subject has clothing labels: subject.json's 'labels' (true/false) when
    given, else whether a labels/ folder exists."""
    mf, ld = root / "subject.json", root / "labels"
    flag = meta.get("labels")
    if flag is None:
        return ld.is_dir()
    if not isinstance(flag, bool):
        raise SubjectError(f"{mf}: field 'labels' must be true, false or absent, got {flag!r}")
    if not flag and ld.exists():
        raise SubjectError(f"{mf}: field 'labels' is false but {ld} exists; remove the folder or set 'labels' to true")
    return flag


def background_mismatch(img: np.ndarray, mask: np.ndarray, bg) -> tuple[int, int]:
    """(pixels outside the mask that are not the background ``bg`` ([r,g,b] in [0,1]) within
    BG_TOLERANCE, pixels outside the mask) of an (H,W,3) uint8 image and its (H,W) mask; a
    view is inconsistent when the first exceeds BG_BAD_FRACTION of the second."""
    outside = mask == 0
    if not outside.any():
        return 0, 0
    diff = np.abs(img.astype(np.float32) / 255.0 - np.asarray(bg, np.float32)).max(-1)
    return int(((diff > BG_TOLERANCE) & outside).sum()), int(outside.sum())


def _load_poses(path: Path, T: int):
    if not path.is_file():
        raise SubjectError(f"{path}: missing (per-frame body pose)")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise SubjectError(f"{path}: not a readable .npz ({e})") from None
    for k in ("rotvec", "root_translation", "bone_names"):
        if k not in z:
            raise SubjectError(f"{path}: missing array {k!r}")
    rv, tr, names = z["rotvec"], z["root_translation"], [str(b) for b in z["bone_names"]]
    if rv.ndim != 3 or rv.shape[2] != 3 or rv.shape[1] != len(names):
        raise SubjectError(f"{path}: 'rotvec' must be (T,J,3) with J = {len(names)} bone names, got {rv.shape}")
    if rv.shape[0] != T or tr.shape != (T, 3):
        raise SubjectError(f"{path}: expected {T} frames (subject.json) in 'rotvec' (T,J,3) and "
                           f"'root_translation' (T,3), got {rv.shape} and {tr.shape}")
    if not (np.isfinite(rv).all() and np.isfinite(tr).all()):
        raise SubjectError(f"{path}: pose arrays contain NaN or Inf")
    return rv.astype(np.float64), tr.astype(np.float64), names


def _check_consistent(root: Path, v: str, t: int, img, mask, label, bg) -> None:
    """Labels must lie inside the mask; with a declared background, pixels outside the mask
    must show it (a mask that disagrees with its image). ``label`` None: the subject has no
    labels."""
    if label is not None:
        lf = root / "labels" / v / frame_name(t)
        over = label.astype(np.int16) - mask.astype(np.int16) > round(LABEL_SLACK * 255)
        if over.any():
            y, x = np.argwhere(over)[0]
            raise SubjectError(f"{lf}: clothing label outside the foreground mask at {int(over.sum())} pixels "
                               f"(first at x={x}, y={y}); labels must be a subset of masks/{v}/{frame_name(t)}")
    if bg is None:
        return
    bad, outside = background_mismatch(img, mask, bg)
    if bad > BG_BAD_FRACTION * outside:
        raise SubjectError(f"{root / 'masks' / v / frame_name(t)}: disagrees with images/{v}/{frame_name(t)}: "
                           f"{bad} pixels outside the mask ({100 * bad / outside:.1f}%) "
                           f"are not the background {bg} declared in subject.json")
