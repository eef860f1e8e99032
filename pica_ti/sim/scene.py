"""Scene files (YAML): load, validate, and build only what the scene declares.

Every error names the scene file and the key path (``garments[0].material.density``) and
says what was expected. Relative paths in a scene are relative to the scene file.
See docs/scenes.md for the schema.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from pica_ti.errors import PicaError, SceneError

_MISSING = object()


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml's safe loader, refusing a mapping that repeats a key (yaml keeps the last one
    silently: a second ``simulation:`` block would win unseen)."""


def _unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            repeated = key in seen
        except TypeError:  # an unhashable key: construct_mapping names it below
            continue
        if repeated:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first at line {seen[key] + 1})", key_node.start_mark)
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)

SCENE_DIR = Path(__file__).resolve().parent.parent / "scenes"


def _type_name(v) -> str:
    return type(v).__name__


class _Reader:
    """Typed access to one mapping of the scene, with errors naming file and key path."""

    def __init__(self, data, file: str, path: str, allowed: tuple[str, ...]):
        self.file, self.path = file, path
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise SceneError(f"{file}: {path or 'top level'}: expected a mapping, got {_type_name(data)}")
        for k in data:
            if k not in allowed:
                raise SceneError(f"{file}: unknown key {self.key(k)!r} (expected one of: {', '.join(allowed)})")
        self.data = data

    def key(self, k) -> str:
        return f"{self.path}.{k}" if self.path else str(k)

    def err(self, k, msg) -> SceneError:
        return SceneError(f"{self.file}: {self.key(k)}: {msg}")

    def has(self, k) -> bool:
        return k in self.data

    def raw(self, k, default=_MISSING):
        if k not in self.data:
            if default is _MISSING:
                raise self.err(k, "is required")
            return default
        return self.data[k]

    def number(self, k, default=_MISSING, minimum=None, exclusive=False, maximum=None) -> float:
        v = self.raw(k, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.err(k, f"expected a finite number, got {v!r}")
        if minimum is not None and (v <= minimum if exclusive else v < minimum):
            raise self.err(k, f"expected a number {'>' if exclusive else '>='} {minimum}, got {v!r}")
        if maximum is not None and v > maximum:
            raise self.err(k, f"expected a number <= {maximum}, got {v!r}")
        return float(v)

    def integer(self, k, default=_MISSING, minimum=None) -> int:
        v = self.raw(k, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(k, f"expected an integer, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.err(k, f"expected an integer >= {minimum}, got {v!r}")
        return int(v)

    def string(self, k, default=_MISSING, choices=None) -> str:
        v = self.raw(k, default)
        if not isinstance(v, str):
            raise self.err(k, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.err(k, f"{v!r} is not one of: {', '.join(choices)}")
        return v

    def mapping(self, k) -> dict:
        v = self.raw(k, {})
        if v is None:
            return {}
        if not isinstance(v, dict):
            raise self.err(k, f"expected a mapping, got {_type_name(v)}")
        return v

    def file_path(self, k, base: Path, suffixes: tuple[str, ...]) -> Path:
        p = Path(self.string(k))
        p = p if p.is_absolute() else (base / p)
        if p.suffix.lower() not in suffixes:
            raise self.err(k, f"{str(p)!r} must end in one of {', '.join(suffixes)}")
        if not p.is_file():
            raise self.err(k, f"file {str(p)!r} does not exist")
        return p


@dataclass
class GarmentSpec:
    name: str
    template: str | None
    params: dict
    mesh: Path | None
    pins: object
    edge_length: float | None
    material: "object"
    where: str
    stepper: str | None = None
    units: object = "m"
    up: str = "y"
    pose: str = "rest"
    elastic: float | None = None


@dataclass
class Scene:
    """A validated scene. Build the heavy parts with :meth:`build_body`,
    :meth:`build_garments`, :meth:`build_motion`, :meth:`build_cameras`."""

    file: str
    name: str
    body: dict
    garments: list[GarmentSpec]
    motion: dict
    fps: float
    frames: int
    stepper: str
    substeps: int | str
    cameras: dict
    output: dict
    _body_model: object = field(default=None, repr=False)

    # ------------------------------------------------------------------ builders
    def build_body(self):
        """The BodyModel the scene declares (cached per process)."""
        from pica_ti.body.rig import load_anny, load_body_file

        if self._body_model is None:
            if self.body["mesh"] is not None:
                self._body_model = load_body_file(self.body["mesh"], where=f"{self.file}: body.mesh")
            else:
                self._body_model = load_anny(self.body["phenotype"], self.body["topology"],
                                             where=f"{self.file}: body")
        return self._body_model

    def build_garments(self) -> list:
        """The garments the scene declares (an empty list allocates no cloth at all)."""
        from pica_ti.cloth.garment import load_garment_mesh, make_template

        body = self.build_body()
        out = []
        for g in self.garments:
            if g.mesh is not None:
                out.append(load_garment_mesh(g.mesh, body, g.pins, g.material, g.name, g.edge_length, g.where,
                                             units=g.units, up=g.up, pose=g.pose, elastic=g.elastic))
            else:
                out.append(make_template(g.template, body, g.params, g.material, g.name,
                                         phenotype=self.body["phenotype"], where=g.where, pins=g.pins or "top",
                                         elastic=g.elastic))
        return out

    def build_motion(self, frames: int | None = None):
        """The scene's Motion at the scene's fps, ``frames`` frames (default: the scene's)."""
        from pica_ti.body.motion import Motion, make_motion

        body = self.build_body()
        n = frames or self.frames
        m = self.motion
        if m["file"] is not None:
            mo = Motion.load(m["file"], expected_bone_names=body.bone_names)
            if abs(mo.fps - self.fps) > 1e-9:
                mo = mo.resampled(self.fps)
            if mo.frames < n:
                raise SceneError(f"{self.file}: motion.file {str(m['file'])!r} has {mo.frames} frames at "
                                 f"{self.fps} fps, the scene needs {n}")
            return mo
        return make_motion(m["name"], frames=n, fps=self.fps, speed=m["speed"], bone_names=body.bone_names,
                           **m["params"])

    def build_cameras(self) -> list:
        """The cameras the scene declares (an empty list if none)."""
        from pica_ti.cameras import Camera, ring_cameras

        c = self.cameras
        if not c:
            return []
        if "ring" in c:
            r = c["ring"]
            return ring_cameras(r["count"], r["radius"], r["elevation"], r["target"], r["width"], r["height"], r["fov"])
        return [Camera(**v) for v in c["views"]]


def _parse_cameras(r: _Reader, file: str) -> dict:
    if not r.has("cameras"):
        return {}
    c = _Reader(r.raw("cameras"), file, "cameras", ("ring", "views"))
    if c.has("ring") == c.has("views"):
        raise SceneError(f"{file}: cameras: give exactly one of 'ring' or 'views'")
    if c.has("ring"):
        g = _Reader(c.raw("ring"), file, "cameras.ring", ("count", "radius", "elevation", "target", "width",
                                                              "height", "fov"))
        tgt = g.raw("target", [0.0, 1.0, 0.0])
        if not (isinstance(tgt, list) and len(tgt) == 3
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in tgt)):
            raise g.err("target", f"expected a list of 3 finite numbers (metres), got {tgt!r}")
        return {"ring": dict(count=g.integer("count", 8, 1), radius=g.number("radius", 3.0, 0, True),
                             elevation=g.number("elevation", 1.0), target=tuple(float(x) for x in tgt),
                             width=g.integer("width", 256, 1), height=g.integer("height", 256, 1),
                             fov=g.number("fov", 40.0, 0, True, 179.0))}
    views = c.raw("views")
    if not isinstance(views, list) or not views:
        raise c.err("views", "expected a non-empty list of cameras")
    from pica_ti.cameras import Camera

    out = []
    for i, v in enumerate(views):
        w = f"cameras.views[{i}]"
        g = _Reader(v, file, w, ("K", "R", "t", "width", "height"))
        arrs = {}
        for k, shape in (("K", (3, 3)), ("R", (3, 3)), ("t", (3,))):
            try:
                a = np.asarray(g.raw(k), dtype=np.float64)
            except (TypeError, ValueError):
                raise g.err(k, f"expected a numeric array of shape {shape}") from None
            if a.shape != shape:
                raise g.err(k, f"expected shape {shape}, got {a.shape}")
            arrs[k] = a
        cam = dict(K=arrs["K"], R=arrs["R"], t=arrs["t"], width=g.integer("width", minimum=1),
                   height=g.integer("height", minimum=1))
        Camera(**cam).validate(f"{file}: {w}")
        out.append(cam)
    return {"views": out}


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file. A bare name (``default``, ``hard/jump_3g``) means a shipped
    scene (``pica_ti/scenes/NAME.yaml``), and so does a missing ``scenes/...`` path, the shipped
    scenes' place in a checkout before they became package data."""
    from pica_ti.body.rig import ANNY_TOPOLOGIES
    from pica_ti.cloth.garment import TEMPLATES
    from pica_ti.cloth.material import Material
    from pica_ti.cloth.stepper import STEPPERS
    from pica_ti.body.motion import MOTION_NAMES

    p = Path(path)
    if not p.suffix and not p.exists():
        p = SCENE_DIR / f"{path}.yaml"
    elif not p.exists() and not p.is_absolute() and p.parts[:1] == ("scenes",) and (SCENE_DIR / Path(*p.parts[1:])).is_file():
        p = SCENE_DIR / Path(*p.parts[1:])
    file = str(p)
    if not p.is_file():
        raise SceneError(f"scene file {file!r} does not exist")
    try:
        data = yaml.load(p.read_text(), Loader=_UniqueKeyLoader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f", line {mark.line + 1}" if mark is not None else ""
        what = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise SceneError(f"{file}: not valid YAML{where}: {what}") from None
    base = p.resolve().parent
    top = _Reader(data, file, "", ("name", "description", "body", "garments", "motion", "simulation",
                                   "cameras", "output"))
    name = top.string("name", p.stem)
    top.string("description", "")

    b = _Reader(top.raw("body", {}), file, "body", ("model", "topology", "phenotype", "mesh"))
    if b.has("mesh") and (b.has("model") or b.has("topology") or b.has("phenotype")):
        raise SceneError(f"{file}: body: give either 'mesh' or 'model'/'topology'/'phenotype', not both")
    body = {"mesh": b.file_path("mesh", base, (".npz",)) if b.has("mesh") else None,
            "topology": b.string("topology", "notoes_collapse10pc", ANNY_TOPOLOGIES),
            "phenotype": {}}
    if not b.has("mesh"):
        b.string("model", "anny", ("anny",))
        from pica_ti.body.rig import validate_phenotype

        body["phenotype"] = validate_phenotype(b.mapping("phenotype"), f"{file}: body.phenotype")

    graw = top.raw("garments", [])
    if graw is None:
        graw = []
    if not isinstance(graw, list):
        raise top.err("garments", f"expected a list, got {_type_name(graw)}")
    garments, names = [], set()
    for i, gd in enumerate(graw):
        w = f"garments[{i}]"
        g = _Reader(gd, file, w, ("name", "template", "params", "mesh", "pins", "edge_length", "material",
                                  "stepper", "units", "up", "pose", "waistband"))
        if g.has("template") == g.has("mesh"):
            raise SceneError(f"{file}: {w}: give exactly one of 'template' or 'mesh'")
        template = g.string("template", None, TEMPLATES) if g.has("template") else None
        gname = g.string("name", template or f"garment{i}")
        if gname in names:
            raise g.err("name", f"{gname!r} is used by an earlier garment")
        names.add(gname)
        mat = Material.from_dict(g.mapping("material"), f"{file}: {w}.material")
        mesh = pins = edge = None
        params = {}
        units, up, pose = "m", "y", "rest"
        if template:
            for k in ("units", "up", "pose"):
                if g.has(k):
                    raise g.err(k, "applies to 'mesh' garments only")
            if g.has("edge_length"):
                raise g.err("edge_length", "applies to 'mesh' garments only (templates take params.edge_length)")
            pins = g.raw("pins", "top")
            if pins == []:
                pins = "none"
            if pins not in ("top", "none"):
                raise g.err("pins", f"a template is pinned at its top loop ('top') or held by contact alone ('none'); "
                                    f"got {pins!r}")
            from pica_ti.cloth.garment import template_params

            params = g.mapping("params")
            template_params(template, params, f"{file}: {w}")
        else:
            if g.has("params"):
                raise g.err("params", "applies to templates only")
            from pica_ti.mesh.repair import MESH_SUFFIXES, UNITS, UP_ROTATIONS

            mesh = g.file_path("mesh", base, tuple(MESH_SUFFIXES))
            units = g.raw("units", "m")
            if not (isinstance(units, str) and units in UNITS) and \
                    (isinstance(units, bool) or not isinstance(units, (int, float)) or not units > 0):
                raise g.err("units", f"expected one of {', '.join(UNITS)} or a positive number of metres per unit, "
                                     f"got {units!r}")
            up = g.string("up", "y", tuple(k for k in UP_ROTATIONS))
            from pica_ti.body.motion import STATIC_POSES

            pose = g.string("pose", "rest", STATIC_POSES)
            pins = g.raw("pins", "top")
            if pins == []:
                pins = "none"
            if pins not in ("top", "none"):
                if not isinstance(pins, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in pins):
                    raise g.err("pins", f"expected 'top', 'none' or a list of vertex indices, got {pins!r}")
            edge = g.number("edge_length", 0.0, 0.0) or None
            if edge and isinstance(pins, list):
                raise g.err("edge_length", "remeshing renumbers vertices, so it cannot be combined with pins "
                                           "given by index (use pins: top)")
        elastic = None
        if g.has("waistband"):
            wb = _Reader(g.raw("waistband"), file, f"{w}.waistband", ("elastic",))
            elastic = wb.number("elastic", minimum=0.5, maximum=0.99)
            if pins != "none":
                raise g.err("waistband", "an elastic waistband holds the garment up by itself: use it with "
                                         "pins: none (pins would hold the band where it was placed)")
        gstep = g.string("stepper", None, tuple(sorted(STEPPERS))) if g.has("stepper") else None
        garments.append(GarmentSpec(gname, template, params, mesh, pins, edge, mat, f"{file}: {w}", gstep, units, up, pose, elastic))

    m = _Reader(top.raw("motion", {"name": "rest"}), file, "motion", ("name", "file", "params", "speed"))
    if m.has("name") == m.has("file"):
        raise SceneError(f"{file}: motion: give exactly one of 'name' or 'file'")
    motion = {"name": m.string("name", None, MOTION_NAMES) if m.has("name") else None,
              "file": m.file_path("file", base, (".npz",)) if m.has("file") else None,
              "params": m.mapping("params"), "speed": m.number("speed", 1.0, 0.0, True)}
    if motion["file"] is not None and (m.has("params") or m.has("speed")):
        raise SceneError(f"{file}: motion: 'params' and 'speed' apply to procedural motions only")

    s = _Reader(top.raw("simulation", {}), file, "simulation", ("fps", "frames", "stepper", "substeps"))
    fps = s.number("fps", 30.0, 0.0, True)
    frames = s.integer("frames", 60, 1)
    stepper = s.string("stepper", "skinned", tuple(sorted(STEPPERS)))
    sub = s.raw("substeps", "auto")
    if sub != "auto":
        sub = s.integer("substeps", minimum=1)

    cams = _parse_cameras(top, file)
    o = _Reader(top.raw("output", {}), file, "output", ("per_frame",))
    output = {"per_frame": o.string("per_frame", "none", ("none", "obj", "ply"))}
    scene = Scene(file, name, body, garments, motion, fps, frames, stepper, sub, cams, output)
    if motion["name"] is not None:
        # validate the motion parameters now (cheap: a 2-frame motion), not after simulating
        from pica_ti.body.motion import ANNY_BONE_NAMES, make_motion

        try:
            make_motion(motion["name"], frames=2, fps=fps, speed=motion["speed"], bone_names=ANNY_BONE_NAMES,
                        **motion["params"])
        except PicaError as e:
            raise SceneError(f"{file}: motion: {e}") from None
    return scene
