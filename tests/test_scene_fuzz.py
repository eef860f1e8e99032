"""A scene fuzzer: seeded mutations of the shipped scenes (wrong types, out-of-range, NaN/Inf and
huge numbers, missing and extra keys, swapped sections, empty lists). Each mutant either loads
or is refused with a SceneError/PicaError whose one line names the file; never another
exception. A few mutants that load are run for 2 frames through tools/simulate.py, which must
finish or exit 2 with one line, leaving no output folder behind on a refusal.

The mutations are a fixed, seeded list rather than a property-based search (hypothesis): a
CI gate of a known size and run time, the same cases on every run; a failing case prints its
seed and mutation, which is all a shrinker would add here."""
import copy
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pica_ti.errors import PicaError
from pica_ti.sim.scene import SCENE_DIR, load_scene

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = sorted(SCENE_DIR.glob("*.yaml")) + sorted((SCENE_DIR / "hard").glob("*.yaml"))
MUTANTS = 300
RUNS = 4


def _paths(node, prefix=()):
    """Every key path (tuple of keys / list indices) in a YAML tree."""
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, prefix + (i,))
    return out


def _get(node, path):
    for k in path:
        node = node[k]
    return node


def _set(node, path, value):
    _get(node, path[:-1])[path[-1]] = value


REPLACEMENTS = ["text", "", True, None, [], {}, [1, 2], {"x": 1}, -1, 0, -1e30, 1e30, 1e300, 3.5, 7,
                math.nan, math.inf, -math.inf, 10 ** 12]


def mutate(data: dict, rng: np.random.Generator) -> tuple[dict, str]:
    """One mutation of a scene tree and a description of it."""
    d = copy.deepcopy(data)
    paths = _paths(d)
    kind = rng.choice(["replace", "replace", "replace", "delete", "extra", "swap", "empty"])
    path = paths[rng.integers(len(paths))]
    if kind == "replace":
        v = REPLACEMENTS[rng.integers(len(REPLACEMENTS))]
        _set(d, path, v)
        return d, f"{'.'.join(map(str, path))} = {v!r}"
    if kind == "delete":
        parent = _get(d, path[:-1])
        if isinstance(parent, list):
            parent.pop(path[-1])
        else:
            del parent[path[-1]]
        return d, f"delete {'.'.join(map(str, path))}"
    if kind == "extra":
        parent = _get(d, path[:-1]) if isinstance(_get(d, path[:-1]), dict) else d
        parent["unexpected_key"] = 1
        return d, f"extra key beside {'.'.join(map(str, path))}"
    if kind == "swap":
        top = [k for k in d if isinstance(d[k], (dict, list))]
        if len(top) >= 2:
            a, b = rng.choice(top, 2, replace=False)
            d[a], d[b] = d[b], d[a]
            return d, f"swap {a} <-> {b}"
        return d, "no swap"
    v = _get(d, path)
    _set(d, path, [] if isinstance(v, list) else {} if isinstance(v, dict) else [])
    return d, f"empty {'.'.join(map(str, path))}"


def _mutants():
    rng = np.random.default_rng(2026)
    for i in range(MUTANTS):
        src = SHIPPED[i % len(SHIPPED)]
        d, what = mutate(yaml.safe_load(src.read_text()), rng)
        yield i, src, d, what


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    """Per mutant: (index, description, file, loaded scene or the error)."""
    tmp = tmp_path_factory.mktemp("fuzz")
    hard = tmp / "hard"
    hard.mkdir()
    (hard / "meshes").mkdir()
    for m in (SCENE_DIR / "hard" / "meshes").iterdir():
        (hard / "meshes" / m.name).write_bytes(m.read_bytes())
    out = []
    for i, src, d, what in _mutants():
        # a hard scene's mutant goes beside a copy of its meshes, so relative paths resolve
        p = (tmp if src.parent == SCENE_DIR else hard) / f"fuzz_{i:03d}.yaml"
        p.write_text(yaml.safe_dump(d, sort_keys=False, allow_unicode=True))
        try:
            sc = load_scene(p)
            sc.build_motion(2) if sc.motion.get("file") is None else None
            out.append((i, what, p, sc))
        except PicaError as e:
            out.append((i, what, p, e))
        except Exception as e:  # noqa: BLE001 - the point of the test: nothing else may escape
            out.append((i, what, p, AssertionError(f"mutant {i} ({what}) raised {type(e).__name__}: {e}")))
    return out


def test_every_mutant_loads_or_is_refused_naming_the_file(outcomes):
    bad = [o[3] for o in outcomes if isinstance(o[3], AssertionError)]
    assert not bad, "\n".join(map(str, bad[:10]))
    refused = [(i, what, p, e) for i, what, p, e in outcomes if isinstance(e, PicaError)]
    for i, what, p, e in refused:
        msg = str(e)
        assert "\n" not in msg, f"mutant {i} ({what}): a multi-line error: {msg!r}"
        assert p.name in msg, f"mutant {i} ({what}): the error does not name the file: {msg!r}"
    # the fuzzer does reach both outcomes in numbers (a mutation set that only breaks YAML, or
    # only touches ignored text, would test nothing)
    assert len(refused) > MUTANTS // 3 and len(outcomes) - len(refused) > 20, len(refused)


def test_a_sample_of_loading_mutants_runs_or_exits_cleanly(outcomes, tmp_path):
    ok = [(i, what, p) for i, what, p, e in outcomes if not isinstance(e, Exception)]
    pick = [ok[k] for k in np.random.default_rng(7).choice(len(ok), RUNS, replace=False)]
    for i, what, p in pick:
        out = tmp_path / f"run_{i}"
        r = subprocess.run([sys.executable, str(ROOT / "tools" / "simulate.py"), str(p), "--out", str(out),
                            "--frames", "2", "--stepper", "skinned", "--quiet"],
                           capture_output=True, text=True, timeout=300)
        assert "Traceback" not in r.stderr, f"mutant {i} ({what}):\n{r.stderr[-2000:]}"
        if r.returncode == 0:
            assert (out / "metrics.json").is_file() and (out / "meshes.xdmf").is_file()
        else:
            assert r.returncode == 2, f"mutant {i} ({what}): exit {r.returncode}\n{r.stderr[-2000:]}"
            assert len([ln for ln in r.stderr.splitlines() if ln.startswith("error:")]) == 1, r.stderr
            assert not out.exists(), f"mutant {i} ({what}): a refused run left {out}"
