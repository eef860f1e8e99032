"""A fit's run folder (what tools/fit.py writes) as the later stages read it.

    RUN/avatar.pt       the fitted avatar (written last by fit.py: its presence means the fit finished)
    RUN/metrics.json    the fit's report; 'subject.path' names the subject folder
    RUN/material.json   the fitted clothing material (tools/fit_material.py), optional

Every problem is a PicaError naming the file and what was expected.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from pica_ti.errors import PicaError


@dataclass
class FittedRun:
    """A finished fit: the folder, the avatar, the fit's metrics.json and its subject folder
    (None when the subject is no longer where the fit found it)."""

    root: Path
    avatar: object
    metrics: dict
    subject_root: Path | None

    @property
    def material_file(self) -> Path:
        return self.root / "material.json"

    def subject(self, frames: int | None = None):
        """The subject the avatar was fitted to (pica_ti.avatar.subject.Subject), its first
        ``frames`` frames (default: as many as the fit used)."""
        from pica_ti.avatar.subject import load_subject

        if self.subject_root is None:
            raise PicaError(f"{self.root / 'metrics.json'}: 'subject.path' names no subject folder that exists "
                            f"({self.metrics.get('subject', {}).get('path')!r}); pass --subject DIR")
        n = frames or int(self.metrics.get("subject", {}).get("frames") or self.avatar.frames)
        return load_subject(self.subject_root, frames=n)

    def subject_meta(self) -> dict:
        """The subject's subject.json (fps, background, views), without loading images."""
        if self.subject_root is None:
            self.subject()
        f = self.subject_root / "subject.json"
        try:
            return json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise PicaError(f"{f}: cannot be read ({e})") from None

    def cameras(self, names: list[str] | None = None):
        """(names, cameras) of the subject's views ``names`` (default: all, in subject.json
        order), read from its cameras.json without loading any image."""
        from pica_ti.avatar.subject import load_cameras

        if self.subject_root is None:
            self.subject()  # raises the error naming the missing folder
        return load_cameras(self.subject_root, names)

    def views(self, spec: str | None = None, size: str | None = None):
        """(names, cameras) that a tool's ``--views`` and ``--size`` name: ``spec`` None (the
        first view), "all", or comma-separated camera names; ``size`` "WxH" resizes them."""
        from pica_ti.cameras import parse_size

        all_names, _ = self.cameras()
        names = all_names[:1] if spec is None else all_names if spec == "all" else \
            [v.strip() for v in spec.split(",") if v.strip()]
        names, cams = self.cameras(names)
        if size:
            w, h = parse_size(size)
            cams = [c.resized(w, h) for c in cams]
        return names, cams


def load_run(path, subject: str | None = None) -> FittedRun:
    """The finished fit in folder ``path``; ``subject`` overrides the subject folder that
    metrics.json names. PicaError if the folder holds no finished fit."""
    from pica_ti.avatar.model import avatar_from_checkpoint

    root = Path(path)
    if not root.is_dir():
        raise PicaError(f"{root}: not a folder (expected the --out folder of tools/fit.py)")
    ck = root / "avatar.pt"
    if not ck.is_file():
        hint = " (a checkpoint.pt is there: the fit did not finish; run tools/fit.py --resume)" \
            if (root / "checkpoint.pt").is_file() else ""
        raise PicaError(f"{ck}: missing: {root} holds no finished fit{hint}")
    mf = root / "metrics.json"
    try:
        metrics = json.loads(mf.read_text()) if mf.is_file() else {}
    except json.JSONDecodeError as e:
        raise PicaError(f"{mf}: not valid JSON ({e})") from None
    try:
        av = avatar_from_checkpoint(ck)
    except (RuntimeError, KeyError, EOFError, ValueError, TypeError) as e:
        raise PicaError(f"{ck}: cannot be read as a fitted avatar ({type(e).__name__}: {e})") from None
    sroot = Path(subject) if subject else None
    if sroot is None:
        p = (metrics.get("subject") or {}).get("path")
        sroot = Path(p) if p and Path(p).is_dir() else None
    elif not sroot.is_dir():
        raise PicaError(f"--subject: {str(sroot)!r} is not a folder")
    return FittedRun(root, av, metrics, sroot)
