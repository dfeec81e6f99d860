"""What a new user's trial of ``python -m core`` found: a mesh with no inside sampled, a preset
file named like a built-in passing for it, an invalid user preset offered as available."""

import json
import os
import shutil

import pytest

from core import cli
from core.errors import UserError
from core.evaluate import build_variants
from core.schedule import BUILTIN_DIR, load_preset

from .helpers import TINY, run_cli

# A tetrahedron with every face doubled back to back: it encloses nothing.
DOUBLED = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
           "f 1 2 3\nf 1 4 2\nf 1 3 4\nf 2 4 3\n")


def error_line(argv, capsys):
    """The one line ``python -m core ARGV`` refuses it with (exit 2)."""
    assert cli.main([str(arg) for arg in argv]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def test_sample_refuses_a_mesh_that_encloses_nothing_as_fit_does(tmp_path, capsys):
    mesh = tmp_path / "dbl.obj"
    mesh.write_text(DOUBLED)
    out = tmp_path / "dbl.npz"
    sampled = error_line(["sample", mesh, "--points", "5000", "--out", out], capsys)
    assert sampled == (f"error: {mesh}: the mesh encloses no volume: none of its 5,000 samples "
                       "is inside (are its faces doubled, back to back?)")
    assert not out.exists()
    fitted = error_line(["fit", mesh, "--preset", TINY, "--out", tmp_path / "fit",
                         "--device", "cpu"], capsys)
    # The same refusal, with the preset's own number of samples.
    assert fitted == sampled.replace("5,000", "30,000")


@pytest.fixture
def edited_paper(tmp_path):
    """``up/paper.toml``: a copy of the built-in paper, edited, under the built-in's name."""
    (tmp_path / "up").mkdir()
    path = tmp_path / "up" / "paper.toml"
    path.write_text((BUILTIN_DIR / "paper.toml").read_text().replace("steps = 800",
                                                                     "steps = 80"))
    return path


def test_a_preset_file_records_its_file_and_a_built_in_none(edited_paper):
    assert load_preset(edited_paper).file == str(edited_paper.resolve())
    # The add-on gives its worker the built-in's own file: that is still the built-in.
    assert load_preset("paper").file is None
    assert load_preset(BUILTIN_DIR / "paper.toml").file is None
    # Through overrides and scaling, as a fit runs it.
    from core.schedule import apply_overrides

    assert apply_overrides(load_preset(edited_paper), ["training.batch=8"], 0.5).file == \
        str(edited_paper.resolve())


def test_presets_show_tells_a_copy_of_paper_from_the_built_in(edited_paper, tmp_path):
    shown = run_cli("presets", "show", "up/paper.toml", cwd=tmp_path)
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.startswith(f"paper ({edited_paper.resolve()}): ")
    assert run_cli("presets", "show", "paper").stdout.startswith("paper: ")


def test_evaluate_labels_a_preset_file_apart_from_the_built_in(edited_paper, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(edited_paper, other / "paper.toml")
    shutil.copy(TINY, tmp_path / "mine.toml")
    shutil.copy(TINY, other / "mine.toml")
    labels = [v.label for v in build_variants(
        f"paper,{edited_paper},{other / 'paper.toml'},{tmp_path / 'mine.toml'},"
        f"{other / 'mine.toml'}", [], [], 1.0)]
    assert labels == ["paper", "paper-2", "paper-3", "mine", "mine-2"]
    # Alone too: "paper" in the results is always the built-in.
    assert [v.label for v in build_variants(str(edited_paper), [], [], 1.0)] == ["paper-2"]
    # A number skips the labels the user gave.
    assert [v.label for v in build_variants(str(edited_paper), ["paper-2=preview"], [], 1.0)
            ] == ["paper-3", "paper-2"]
    # One file twice would be fitted twice, numbered or not.
    os.link(edited_paper, tmp_path / "hard.toml")
    for twice, message in ((f"{edited_paper},{edited_paper}", "is named twice"),
                           (f"{edited_paper},{tmp_path / 'hard.toml'}", "are the same file")):
        with pytest.raises(UserError, match=message):
            build_variants(twice, [], [], 1.0)
    with pytest.raises(UserError, match="variant 'paper' is named twice"):
        build_variants("paper,paper", [], [], 1.0)


def test_an_evaluation_records_the_file_of_a_preset_named_like_a_built_in(tmp_path, capsys,
                                                                          monkeypatch):
    (tmp_path / "up").mkdir()
    copy = tmp_path / "up" / "preview.toml"  # the tiny schedule under a built-in's name
    shutil.copy(TINY, copy)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "evaluation"
    assert cli.main(["evaluate", "builtin:sphere", "--presets", "up/preview.toml",
                     "--scale-steps", "0.2", "--out", str(out), "--device", "cpu"]) == 0, \
        capsys.readouterr().err
    results = json.loads((out / "results.json").read_text())
    assert results["variants"] == ["preview-2"]
    assert results["preset_files"] == {"preview-2": str(copy.resolve())}
    report = json.loads((out / "fits" / "sphere" / "preview-2" / "seed-0" / "report.json")
                        .read_text())
    assert report["preset"] == "preview-2" and report["preset_file"] == str(copy.resolve())
    assert f"Variants from preset files: preview-2: {copy.resolve()}." in \
        (out / "results.md").read_text()


@pytest.fixture
def user_presets(tmp_path, monkeypatch):
    """A user presets folder with a valid ``mine`` and an invalid ``bad``."""
    shutil.copy(TINY, tmp_path / "mine.toml")
    (tmp_path / "bad.toml").write_text("[[stages]]\nsteps = 0\nlayers = 8\n")
    monkeypatch.setenv("CURRICULUM_SDF_USER_PRESETS", str(tmp_path))
    return tmp_path


def test_an_invalid_user_preset_is_not_offered_as_available(user_presets, capsys):
    assert cli.main(["fit", "builtin:sphere", "--preset", "nope"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1
    available = error.split("available: ")[1].split(";")[0]
    assert available.split(", ")[-1] == "mine" and "bad" not in available
    assert error.endswith("; invalid: bad (python -m core presets says why))\n")
    # As `presets` lists it: there, marked invalid, with the reason.
    assert cli.main(["presets"]) == 0
    listing = capsys.readouterr().out
    assert "bad        (user) (invalid: " in listing and "stage 1: steps" in listing
