"""`python -m core evaluate`: the paper-style comparison, resumable."""

import json
import os
import re
import warnings

import pytest
import torch

from core.device import resolve_precision
from core.errors import UserError
from core.evaluate import (
    _MARK,
    EVALUATION_MARK,
    FIT_KEY,
    _mesh_labels,
    build_variants,
    check_distinct_meshes,
    markdown_table,
    plot_results,
    summarize,
)
from core.fileutil import hold_folder
from core.schedule import apply_overrides, load_preset

from .helpers import TINY, run_cli, run_here

TETRAHEDRON = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def with_victim(folder):
    """A preset file ``tiny.toml`` whose name key is the path of a folder of the user's."""
    victim = folder / "victim"
    (victim / "seed-0").mkdir(parents=True)
    (victim / "seed-0" / "thesis.txt").write_text("precious")
    preset = folder / "tiny.toml"
    preset.write_text(f"name = {json.dumps(str(victim))}\n" + "".join(
        line for line in TINY.read_text().splitlines(keepends=True)
        if not line.startswith("name")))
    return preset, victim


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    # The first preset's name key is a folder elsewhere: it must name nothing on disk.
    preset, victim = with_victim(tmp_path_factory.mktemp("user"))
    args = ["evaluate", "builtin:sphere", "--presets", preset,
            "--variant", f"flat={TINY}:stages.epsilon=0:stages.lambda=0", "--baseline", "flat",
            "--seeds", "1", "--out", out, "--device", "cpu"]
    first = run_cli(*args)
    # The same command again, in this process (the run above is the command line's own).
    second = run_here(*args)
    # One variant's settings change: only its fit is redone, not reused.
    changed = [a.replace(":stages.lambda=0", ":stages.lambda=0.05") if isinstance(a, str) else a
               for a in args]
    third = run_here(*changed)
    return out, first, second, third, victim


def test_outputs(evaluation):
    out, first, _, _, victim = evaluation
    assert first.returncode == 0, first.stderr
    results = json.loads((out / "results.json").read_text())
    # A preset file is labelled by its stem, never by its name key.
    assert results["variants"] == ["tiny", "flat"] and results["meshes"] == ["sphere"]
    assert (victim / "seed-0" / "thesis.txt").read_text() == "precious"
    assert sorted(p.name for p in victim.rglob("*")) == ["seed-0", "thesis.txt"]
    assert (out / "fits" / "sphere" / "tiny" / "seed-0" / "report.json").is_file()
    # The same seed on another thread count or precision is another fit: not reused.
    key = json.loads((out / "fits" / "sphere" / "tiny" / "seed-0" / FIT_KEY).read_text())
    assert key["runs_on"] == {"device": "cpu", "threads": torch.get_num_threads(),
                              "precision": resolve_precision("auto", torch.device("cpu"))}
    assert len(results["fits"]) == 2
    for fit in results["fits"]:
        assert fit["final"]["chamfer_x1e3"] is not None
    flat_stages = results["schedules"]["flat"]["stages"]
    assert all(s["epsilon"] == 0 for s in flat_stages)  # the variant's own override
    table = (out / "results.md").read_text()
    assert "| tiny |" in table and "| flat |" in table and "CD vs flat" in table
    for plot in ("chamfer_per_stage.png", "loss.png", "final_metrics.png"):
        data = (out / plot).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 5000


def test_resume_skips_finished_fits_made_with_the_same_settings(evaluation):
    out, first, second, third, _ = evaluation
    assert second.returncode == 0, second.stderr
    assert first.stderr.count(": fitting") == 2
    assert second.stderr.count(": fitting") == 0
    assert second.stderr.count("done earlier") == 2
    assert third.returncode == 0, third.stderr
    assert "flat · seed 0: fitting" in third.stderr
    assert "tiny · seed 0: done earlier" in third.stderr
    results = json.loads((out / "results.json").read_text())
    assert all(s["lambda"] == 0.05 for s in results["schedules"]["flat"]["stages"])


def fit(variant, mesh, chamfer, seed=0):
    """A fit's report; ``chamfer=None``: the fit's field had no surface."""
    if chamfer is None:
        final = {"chamfer_x1e3": None, "emd": None, "mesh_accuracy": None, "mesh": None}
        stage = {"steps": 10, "chamfer_x1e3": None, "loss_curve": [1.0, 0.5]}
        return {"mesh": mesh, "variant": variant, "seed": seed, "final": final,
                "stages": [stage]}
    final = {"chamfer_x1e3": chamfer, "emd": chamfer / 10, "mesh_accuracy": chamfer / 100,
             "mesh": "final.ply"}
    stage = {"steps": 10, "chamfer_x1e3": chamfer, "loss_curve": [1.0, 0.5]}
    return {"mesh": mesh, "variant": variant, "seed": seed, "final": final, "stages": [stage]}


def test_reduction_is_against_the_baseline_mean():
    fits = [fit("deepsdf", "a", 0.4), fit("deepsdf", "b", 0.2),
            fit("paper", "a", 0.3), fit("paper", "b", 0.1),
            fit("paper", "a", 0.5, seed=1), fit("paper", "b", 0.1, seed=1),
            fit("deepsdf", "a", 0.4, seed=1), fit("deepsdf", "b", 0.2, seed=1)]
    s = summarize(fits, ["paper", "deepsdf"], ["a", "b"], 2, "deepsdf")
    # paper: mesh a mean 0.4 (sample standard deviation 0.1 √2), mesh b 0.1 → mean 0.25;
    # deepsdf mean 0.3.
    assert s["per_mesh"]["a"]["paper"]["chamfer_x1e3"] == pytest.approx(0.4)
    assert s["per_mesh"]["a"]["paper"]["chamfer_x1e3_spread"] == pytest.approx(0.1 * 2 ** 0.5)
    assert s["per_variant"]["paper"]["chamfer_mean"] == pytest.approx(0.25)
    assert s["per_variant"]["paper"]["chamfer_median"] == pytest.approx(0.25)
    assert s["per_variant"]["paper"]["reduction_vs_baseline"] == pytest.approx(1 / 6)
    assert s["per_variant"]["deepsdf"]["reduction_vs_baseline"] == pytest.approx(0.0)


def test_a_variant_without_surface_on_a_mesh_is_not_compared_on_it():
    # "coarse" finds no surface on the hard mesh: its mean is over the easy one only.
    fits = [fit("coarse", "easy", 0.1), fit("coarse", "hard", None),
            fit("fine", "easy", 0.2), fit("fine", "hard", 0.8)]
    s = summarize(fits, ["coarse", "fine"], ["easy", "hard"], 1, "fine")
    coarse = s["per_variant"]["coarse"]
    assert coarse["meshes_with_surface"] == 1 and coarse["chamfer_mean"] == pytest.approx(0.1)
    # Against fine on the easy mesh only (0.2), not fine's mean over both (0.5).
    assert coarse["reduction_meshes"] == 1
    assert coarse["reduction_vs_baseline"] == pytest.approx(0.5)
    assert s["per_variant"]["fine"]["meshes_with_surface"] == 2
    table = markdown_table(s)
    assert "| coarse | 1/2 | 0.100 |" in table and "-50.0% on 1/2 |" in table
    assert "| fine | 2/2 | 0.500 |" in table and "compares only the meshes both have" in table


def test_no_baseline_column_when_the_baseline_was_not_evaluated():
    # The default baseline, deepsdf, is not among these variants.
    fits = [fit("preview", "m", 0.3), fit("mine", "m", 0.2)]
    s = summarize(fits, ["preview", "mine"], ["m"], 1, "deepsdf")
    assert s["baseline"] is None
    assert "reduction_vs_baseline" not in s["per_variant"]["mine"]
    header = markdown_table(s).splitlines()[3]
    assert header == "| Variant | Meshes | CD mean | CD median | EMD mean | Accuracy mean |"


def test_plots_without_any_surface_do_not_warn(tmp_path):
    fits = [fit("a", "m", None), fit("b", "m", None)]
    results = summarize(fits, ["a", "b"], ["m"], 1, "b")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib's "No artists with labels" among them
        written = plot_results(results, tmp_path)
    assert [p.name for p in written] == ["chamfer_per_stage.png", "loss.png",
                                         "final_metrics.png"]
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in written)


def test_mesh_labels_are_distinct_safe_folder_names():
    # A stem that is no folder name, and two stems one folder on macOS and Windows.
    assert _mesh_labels(["x/...obj", "Bunny.obj", "y/bunny.obj", "builtin:sphere"]) == \
        ["mesh", "Bunny", "bunny-2", "sphere"]


def test_nothing_outside_the_fits_folder_is_removed(tmp_path):
    # Labels are safe, but a link below fits/ leads elsewhere: refused, nothing removed.
    _, victim = with_victim(tmp_path)
    out = tmp_path / "eval"
    (out / "fits" / "sphere").mkdir(parents=True)
    (out / "fits" / "sphere" / "tiny").symlink_to(victim)
    # An earlier evaluation's folder, or it would be refused before the link mattered.
    (out / EVALUATION_MARK).write_text(json.dumps(_MARK))
    result = run_cli("evaluate", "builtin:sphere", "--presets", TINY, "--out", out,
                     "--device", "cpu")
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().startswith("error: ") and "leads outside" in result.stderr
    assert (victim / "seed-0" / "thesis.txt").read_text() == "precious"
    assert sorted(p.name for p in victim.rglob("*")) == ["seed-0", "thesis.txt"]


def test_overrides_and_sweeps(tmp_path):
    paper = load_preset("paper")
    fixed = apply_overrides(paper, ["stages.lambda=0.2", "training.easy=keep"], 0.5)
    assert all(s.lam == 0.2 for s in fixed.stages)
    assert fixed.training.easy == "keep" and fixed.total_steps == 1000
    variants = build_variants("deepsdf", ["H-S^E-=paper:training.hard=keep:training.easy=keep"],
                              [], 1.0)
    assert [v.label for v in variants] == ["deepsdf", "H-S^E-"]
    # A preset whose path has a ":" (a Windows drive, a folder a:b): the overrides are the
    # parts with an "=".
    (tmp_path / "a:b").mkdir()
    (tmp_path / "a:b" / "mine.toml").write_text(TINY.read_text())
    [colon] = build_variants("", [f"x={tmp_path}/a:b/mine.toml:stages.lambda=0.3"], [], 1.0)
    assert colon.schedule.file == str(tmp_path / "a:b" / "mine.toml")
    assert all(s.lam == 0.3 for s in colon.schedule.stages)
    with pytest.raises(UserError, match="training.hard"):  # an override missing its value
        build_variants("", ["typo=paper:training.hard"], [], 1.0)
    # A missing preset file whose path has a ":" is named whole, not by its first part.
    with pytest.raises(UserError, match=r"preset file C:\\x\\p.toml: no such file"):
        build_variants("", ["y=C:\\x\\p.toml:stages.lambda=0.3"], [], 1.0)
    with pytest.raises(UserError, match="stage 1: lambda"):
        apply_overrides(paper, ["stages.lambda=1.5"])
    with pytest.raises(UserError, match="unknown section"):
        apply_overrides(paper, ["optimizer.lr=1"])
    with pytest.raises(UserError, match="named twice"):
        build_variants("paper,paper", [], [], 1.0)
    with pytest.raises(UserError, match=r"--presets 'paper,,deepsdf': an empty name \(two"):
        build_variants("paper,,deepsdf", [], [], 1.0)
    # Of several variants of one preset, the refusal names the one at fault.
    with pytest.raises(UserError, match=r"^--variant b: .*paper.toml \(\+ overrides\): "
                                        r"\[training\] hard: must be one of"):
        build_variants("", ["a=paper:stages.lambda=0.2", "b=paper:training.hard=upp"], [], 1.0)
    # Each variant whose stages a scaling cuts under 10 steps, by its own steps.
    scaled = build_variants("paper", ["short=paper:stages.1.steps=40"], [], 0.1)
    assert [v.warning for v in scaled] == [
        None, "--scale-steps 0.1 leaves 1 of 7 stages with under 10 steps (stage 1: 4 of 40), "
              "too few to train; --scale-steps 0.25 or more avoids it"]
    # Shared steps past the limit that the scaling brings within it are what each trains.
    halved = build_variants("preview", [], ["stages.steps=15000000"], 0.5)
    assert [s.steps for s in halved[0].schedule.stages] == [7_500_000] * 4
    assert halved[0].warning is None


@pytest.mark.parametrize("args, message", [
    (["missing.obj"], "no such file"),
    (["builtin:sphere", "--device", "tpu"], "unknown device"),
    (["builtin:sphere", "--presets", "nonexistent"], "unknown preset"),
    (["builtin:sphere", "--presets", "preview", "--baseline", "nope"], "not one of the variants"),
    (["builtin:sphere", "--presets", "preview", "--out", "{file}"], "is not a folder"),
    # A label is one folder under OUT/fits: nothing that leads out of it or hides.
    *[(["builtin:sphere", "--presets", "", "--variant", f"{label}=preview"], message)
      for label, message in (("../../../victim", "contains one of /"),
                             ("{victim}", "contains one of /"), ("a\\b", "contains one of /"),
                             (".", "starts with a dot"), ("..", "starts with a dot"),
                             (".hidden", "starts with a dot"), ("a\tb", "control character"),
                             ("x" * 65, "longer than 64"), ("nul", "device name"),
                             ("lpt²", "device name"), ("conout$.a", "device name"),
                             ("trailing.", "ends with a dot"))],
    (["builtin:sphere", "--presets", "{hidden}"], "starts with a dot"),
    # A plan of billions of fits would fill the memory before the first one.
    (["builtin:sphere", "--presets", "{tiny}", "--seeds", "3000000000"],
     "--seeds must be 1..1000 (got 3000000000)"),
    (["builtin:sphere", "--presets", "", "--variant", "A=preview", "--variant", "a=preview"],
     "would share one folder"),
    # One file named twice would be fitted twice and count twice in every mean.
    *[([*meshes, "--presets", "{tiny}", "--scale-steps", "0.05"], message)
      for meshes, message in ((["{mesh}", "{mesh}"], "'{mesh}' is named twice"),
                              (["{mesh}", "{link}"], "'{mesh}' and '{link}' are the same file"),
                              (["builtin:sphere", "builtin:sphere"], "is named twice"))],
])
def test_mistakes_are_one_line_and_make_no_folder(tmp_path, args, message):
    out = tmp_path / "evaluation"
    (tmp_path / "notes.txt").write_text("the user's")
    (tmp_path / "victim").mkdir()
    (tmp_path / ".hidden.toml").write_text(TINY.read_text())
    (tmp_path / "tet.obj").write_text(TETRAHEDRON)
    (tmp_path / "link.obj").symlink_to(tmp_path / "tet.obj")
    names = {"file": tmp_path / "notes.txt", "victim": tmp_path / "victim",
             "hidden": tmp_path / ".hidden.toml", "tiny": TINY, "mesh": tmp_path / "tet.obj",
             "link": tmp_path / "link.obj"}
    args, message = [a.format(**names) for a in args], message.format(**names)
    if "--out" not in args:
        args += ["--out", str(out)]
    result = run_cli("evaluate", *args, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().startswith("error: ") and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists() and not any((tmp_path / "victim").iterdir())


def test_the_same_mesh_file_is_refused_however_it_is_named(tmp_path):
    mesh = tmp_path / "a.obj"
    mesh.write_text(TETRAHEDRON)
    (tmp_path / "copy.obj").write_text(TETRAHEDRON)  # the same content is the user's choice
    (tmp_path / "link.obj").symlink_to(mesh)
    os.link(mesh, tmp_path / "hard.obj")
    check_distinct_meshes([str(mesh), str(tmp_path / "copy.obj"), "builtin:sphere"])
    for other in (tmp_path / "link.obj", tmp_path / "hard.obj", f"{tmp_path}/./a.obj"):
        with pytest.raises(UserError, match=re.escape(f"'{mesh}' and '{other}' are the same")):
            check_distinct_meshes([str(mesh), "builtin:torus", str(other)])


def test_a_folder_of_the_users_is_no_evaluation_to_resume(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "results.md").write_text("notes")
    args = ["evaluate", "builtin:sphere", "--presets", TINY, "--scale-steps", "0.05",
            "--out", out, "--device", "cpu"]
    refused = run_cli(*args)
    assert refused.returncode == 2, refused.stderr
    assert refused.stderr.splitlines() == [
        f"error: {out}: already holds files that are not an earlier evaluation's; "
        "choose another --out or pass --overwrite"]
    assert [p.name for p in out.iterdir()] == ["results.md"]
    assert (out / "results.md").read_text() == "notes"
    overwritten = run_here(*args, "--overwrite")
    assert overwritten.returncode == 0, overwritten.stderr
    assert "| tiny |" in (out / "results.md").read_text()
    # Now an evaluation's folder: resumed without --overwrite, and so is one an evaluation
    # made before it marked its folders, recognised by its fits' keys.
    for mark in (True, False):
        if not mark:
            (out / EVALUATION_MARK).unlink()
            assert (out / "fits" / "sphere" / "tiny" / "seed-0" / FIT_KEY).is_file()
        resumed = run_here(*args)
        assert resumed.returncode == 0, resumed.stderr
        assert "tiny · seed 0: done earlier" in resumed.stderr


def test_an_out_that_cannot_be_written_is_refused_before_any_work(tmp_path):
    if os.geteuid() == 0:  # root writes in a folder chmod made read-only
        if not os.path.isdir("/proc/self"):
            pytest.skip("running as root, and no /proc: no folder root cannot write in")
        out, where = "/proc/curriculum-sdf/evaluation", "/proc"
    else:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o555)
        out, where = locked / "evaluation", locked
    result = run_cli("evaluate", "builtin:sphere", "--presets", TINY, "--scale-steps", "0.05",
                     "--out", out, "--device", "cpu")
    assert result.returncode == 2, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {out}: cannot write in {where} (")


def test_a_second_evaluation_into_the_same_out_is_refused(tmp_path):
    out = tmp_path / "evaluation"
    out.mkdir()
    with hold_folder(out):  # what the first evaluation holds while it fits
        result = run_cli("evaluate", "builtin:sphere", "--presets", TINY, "--scale-steps",
                         "0.05", "--out", out, "--device", "cpu")
    assert result.returncode == 2, result.stderr
    # At once: before sampling the mesh and fitting it (each would say so).
    assert result.stderr.splitlines() == [
        f"error: {out}: another fit is writing to this folder; wait for it or choose another "
        "folder"], result.stderr
    assert not any(out.iterdir())


def test_evaluate_passes_on_a_fits_warning(tmp_path):
    from .helpers import box, write_obj

    plate = write_obj(tmp_path / "plate.obj", *box((-1, -1, -0.01), (1, 1, 0.01)))
    result = run_here("evaluate", plate, "--presets", TINY, "--scale-steps", "0.05",
                      "--out", tmp_path / "ev", "--device", "cpu")
    assert result.returncode == 0, result.stderr
    assert "seed 0: warning: a part of the mesh is only 0.02 thick" in result.stderr
    # Its stages cut to 2, 3 and 6 steps, before any fit.
    assert result.stderr.startswith("warning: variant tiny: --scale-steps 0.05 leaves 3 of 3 "
                                    "stages with under 10 steps (stage 1: 2 of 30,")


def test_a_fit_re_extracted_since_counts_with_its_own_measurements(tmp_path):
    args = ["evaluate", "builtin:sphere", "--presets", TINY, "--out", tmp_path / "ev",
            "--device", "cpu"]
    assert run_cli(*args).returncode == 0
    first = json.loads((tmp_path / "ev" / "results.json").read_text())["fits"][0]["final"]
    fit = tmp_path / "ev" / "fits" / "sphere" / "tiny" / "seed-0"
    extracted = run_cli("extract", fit / "model.pt", "--resolution", "24", "--out",
                        fit / "final.ply", "--overwrite")
    assert extracted.returncode == 0, extracted.stderr
    assert json.loads((fit / "report.json").read_text())["final"]["chamfer_x1e3"] is None
    again = run_cli(*args)
    assert again.returncode == 0, again.stderr
    assert "done earlier" in again.stderr
    [reused] = json.loads((tmp_path / "ev" / "results.json").read_text())["fits"]
    assert reused["final"]["chamfer_x1e3"] == first["chamfer_x1e3"]
    assert "| tiny | 1/1 |" in (tmp_path / "ev" / "results.md").read_text()


def test_a_fit_that_measured_less_is_fitted_again_not_reused(tmp_path):
    # A fit from a version without one of today's metrics cannot stand in the table.
    args = ["evaluate", "builtin:sphere", "--presets", TINY, "--out", tmp_path / "ev",
            "--device", "cpu"]
    assert run_here(*args).returncode == 0
    report_path = tmp_path / "ev" / "fits" / "sphere" / "tiny" / "seed-0" / "report.json"
    report = json.loads(report_path.read_text())
    del report["final"]["emd"]
    report_path.write_text(json.dumps(report))
    again = run_here(*args)
    assert again.returncode == 0, again.stderr
    assert "done earlier" not in again.stderr
    assert json.loads(report_path.read_text())["final"]["emd"] > 0
    [fit] = json.loads((tmp_path / "ev" / "results.json").read_text())["fits"]
    assert fit["final"]["emd"] > 0


def test_a_variant_whose_training_diverges_is_a_result_not_the_end(tmp_path):
    # A sweep over learning rates: the one far too high diverges; the evaluation goes on,
    # counts it as a fit without a surface, and a rerun does not fit it again.
    args = ["evaluate", "builtin:sphere", "--presets", TINY, "--variant",
            f"hot={TINY}:training.lr=1e30", "--out", tmp_path / "ev", "--device", "cpu"]
    for rerun in (False, True):
        result = run_cli(*args)
        assert result.returncode == 0, result.stderr
        said = "done earlier; training diverged" if rerun else "training diverged: the loss"
        assert f"[2/2] sphere · hot · seed 0: {said}" in result.stderr
        assert result.stderr.count(": fitting") == (0 if rerun else 2)
        results = json.loads((tmp_path / "ev" / "results.json").read_text())
        assert results["per_variant"]["hot"]["fits_without_surface"] == 1
        assert results["per_variant"]["tiny"]["meshes_with_surface"] == 1
        assert (tmp_path / "ev" / "loss.png").is_file()
