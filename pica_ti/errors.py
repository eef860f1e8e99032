"""Error types: every message names the file, field or index at fault and what was expected."""


class PicaError(ValueError):
    """Base class of pica_ti's input errors (a ValueError, so callers may catch either)."""


class SceneError(PicaError):
    """A scene file is malformed: unknown key, wrong type, out-of-range value, missing file."""


class MeshError(PicaError):
    """A mesh is unusable: non-finite coordinates, degenerate or non-manifold faces."""


class MotionError(PicaError):
    """A motion is unusable: wrong shapes, bone names that do not match the body, bad values."""
