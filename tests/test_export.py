import meshio
import numpy as np
import pytest

from pica_ti.io import read_xdmf_sequence, write_frame_meshes, write_xdmf_sequence


def test_xdmf_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    body = rng.random((4, 6, 3))
    cloth = rng.random((4, 5, 3))
    fb = np.array([[0, 1, 2], [2, 3, 4], [3, 4, 5]])
    fc = np.array([[0, 1, 2], [1, 3, 4]])
    times = np.arange(4) / 30.0
    write_xdmf_sequence(tmp_path / "meshes.xdmf", {"body": (body, fb), "skirt": (cloth, fc)}, times)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["meshes.h5", "meshes.parts.json", "meshes.xdmf"]
    t, X, F, part = read_xdmf_sequence(tmp_path / "meshes.xdmf")
    assert np.allclose(t, times)
    assert np.array_equal(X, np.concatenate([body, cloth], axis=1))
    assert np.array_equal(F, np.vstack([fb, fc + 6]))
    assert part.tolist() == [0, 0, 0, 1, 1]
    # also through meshio's own reader, as ParaView users' scripts would
    with meshio.xdmf.TimeSeriesReader(str(tmp_path / "meshes.xdmf")) as r:
        pts, _ = r.read_points_cells()
        _, pd, _ = r.read_data(3)
    assert np.allclose(pts + pd["displacement"], X[3])


def test_frame_meshes_obj_and_ply(tmp_path):
    rng = np.random.default_rng(2)
    x = rng.random((3, 4, 3))
    f = np.array([[0, 1, 2], [0, 2, 3]])
    for fmt in ("obj", "ply"):
        paths = write_frame_meshes(tmp_path / fmt, "skirt", x, f, fmt)
        assert [p.name for p in paths] == [f"skirt_{i:04d}.{fmt}" for i in range(3)]
        for i, p in enumerate(paths):
            m = meshio.read(p)
            assert np.allclose(m.points, x[i], atol=1e-6)
            assert np.array_equal(m.cells[0].data, f)
        assert not [p for p in (tmp_path / fmt).iterdir() if p.name.startswith(".")]  # no temp files left


def test_atomic_path_replaces_only_on_success(tmp_path):
    """The one atomic write: an error inside the block (an interrupt too) leaves the previous
    file as it was and no temporary file behind; success replaces it."""
    from pica_ti.io import atomic_path, atomic_write_text

    target = tmp_path / "out.npz"
    atomic_write_text(target, "old")
    for exc in (RuntimeError, KeyboardInterrupt):
        with pytest.raises(exc):
            with atomic_path(target, ".npz") as tmp:
                assert tmp.parent == tmp_path and tmp.name.endswith(".npz") and tmp != target
                tmp.write_text("half")
                raise exc()
        assert target.read_text() == "old"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz"]
    with atomic_path(target, ".npz") as tmp:
        np.savez(tmp, a=np.arange(3))  # a writer that picks its format from the name
    assert np.load(target)["a"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz"]
