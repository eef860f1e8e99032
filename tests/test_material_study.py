"""tools/material_study.py: the three-subject material study from fitted trajectories, run on
one subject with a budget of seconds (its figures are not asserted here: see NOTES.md)."""
import json
import math

from test_animate import tool


def test_the_study_scores_a_subject_and_resumes(tmp_path, capsys):
    """The density x3 subject: its truth has density 0.6 and the default stiffness; the row's
    ratio errors equal an independent computation from the true and fitted material files, and
    the held-out scores are the three evaluations' own. A second run redoes nothing."""
    work = tmp_path / "study"
    argv = ["--work", str(work), "--variants", "density_x3", "--iters", "5", "--frames", "3", "--size", "32x32",
            "--views", "3", "--material-evals", "2", "--quiet"]
    assert tool("material_study")(argv) == 0
    rep = json.loads((work / "study.json").read_text())
    (row,) = rep["rows"]
    root = work / "density_x3"
    truth = json.loads((root / "subject" / "gt" / "material.json").read_text())["garments"]["skirt"]
    assert truth["density"] == 0.6 and truth["stretch"] == 50.0 and truth["bending"] == 2e-6
    fitted = json.loads((root / "fit" / "material.json").read_text())["material"]
    assert fitted["density"] == 0.2  # held
    for k in ("stretch", "shear", "bending"):
        want = (fitted[k] / 0.2) / (truth[k] / 0.6) - 1
        assert math.isclose(row["ratio_error"][k], want, rel_tol=1e-12), k
        assert row["within_bound"][k] == (abs(want) <= 0.25)
    for m, sub in (("fitted", "evaluation"), ("default", "evaluation_default_material"),
                   ("true", "evaluation_true_material")):
        ev = json.loads((root / sub / "report.json").read_text())
        assert row["held_out"][f"physics_{m}_material"]["cloth_error_mm"] == ev["methods"]["physics"]["mean"][
            "cloth_error_mm"]
        if m == "true":
            assert ev["material"] == truth  # the truth's material was simulated
    h = row["held_out"]
    assert row["fitted_beats_default"] == (h["physics_fitted_material"]["cloth_error_mm"]
                                           < h["physics_default_material"]["cloth_error_mm"])
    assert row["effective_frames"] >= 1.0 and set(row["data_weight"]) == {"stretch", "shear", "bending"}
    capsys.readouterr()
    assert tool("material_study")(argv) == 0
    out = capsys.readouterr().out
    assert out.count("done already") == 5 and "physics with the" not in out
    # the same folder asked for another test motion: refused, naming the evaluation to remove
    capsys.readouterr()
    assert tool("material_study")(argv[:-1] + ["--test-motion", "run", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "scored test motion 'spin', not 'run'" in err, err


def test_an_unknown_variant_is_refused(tmp_path, capsys):
    assert tool("material_study")(["--work", str(tmp_path / "s"), "--variants", "bending_x3"]) == 2
    err = capsys.readouterr().err
    assert "--variants" in err and "bending_x3" in err and not (tmp_path / "s").exists()
