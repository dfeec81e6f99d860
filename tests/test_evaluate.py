"""`python -m core evaluate`: the paper-style comparison, resumable."""

import json

import pytest

from core.errors import UserError
from core.evaluate import apply_overrides, build_variants, summarize
from core.schedule import load_preset

from .helpers import TINY, run_cli


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    args = ["evaluate", "builtin:sphere", "--presets", TINY,
            "--variant", f"flat={TINY}:stages.epsilon=0:stages.lambda=0", "--baseline", "flat",
            "--seeds", "1", "--out", out, "--device", "cpu"]
    first = run_cli(*args)
    second = run_cli(*args)
    # One variant's settings change: only its fit is redone, not reused.
    changed = [a.replace(":stages.lambda=0", ":stages.lambda=0.05") if isinstance(a, str) else a
               for a in args]
    third = run_cli(*changed)
    return out, first, second, third


def test_outputs(evaluation):
    out, first, _, _ = evaluation
    assert first.returncode == 0, first.stderr
    results = json.loads((out / "results.json").read_text())
    assert results["variants"] == ["tiny", "flat"] and results["meshes"] == ["sphere"]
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
    out, first, second, third = evaluation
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
    # paper: mesh a mean 0.4 (spread 0.1), mesh b 0.1 → mean 0.25; deepsdf mean 0.3.
    assert s["per_mesh"]["a"]["paper"]["chamfer_x1e3"] == pytest.approx(0.4)
    assert s["per_mesh"]["a"]["paper"]["chamfer_x1e3_spread"] == pytest.approx(0.1)
    assert s["per_variant"]["paper"]["chamfer_mean"] == pytest.approx(0.25)
    assert s["per_variant"]["paper"]["chamfer_median"] == pytest.approx(0.25)
    assert s["per_variant"]["paper"]["reduction_vs_baseline"] == pytest.approx(1 / 6)
    assert s["per_variant"]["deepsdf"]["reduction_vs_baseline"] == pytest.approx(0.0)


def test_overrides_and_sweeps():
    paper = load_preset("paper")
    fixed = apply_overrides(paper, ["stages.lambda=0.2", "training.easy=keep"], 0.5)
    assert all(s.lam == 0.2 for s in fixed.stages)
    assert fixed.training.easy == "keep" and fixed.total_steps == 1000
    variants = build_variants("deepsdf", ["H-S^E-=paper:training.hard=keep:training.easy=keep"],
                              [], 1.0)
    assert [v.label for v in variants] == ["deepsdf", "H-S^E-"]
    with pytest.raises(UserError, match="stage 1: lambda"):
        apply_overrides(paper, ["stages.lambda=1.5"])
    with pytest.raises(UserError, match="unknown section"):
        apply_overrides(paper, ["optimizer.lr=1"])
    with pytest.raises(UserError, match="named twice"):
        build_variants("paper,paper", [], [], 1.0)


@pytest.mark.parametrize("args, message", [
    (["missing.obj"], "no such file"),
    (["builtin:sphere", "--device", "tpu"], "unknown device"),
    (["builtin:sphere", "--presets", "nonexistent"], "unknown preset"),
    (["builtin:sphere", "--presets", "preview", "--baseline", "nope"], "not one of the variants"),
    (["builtin:sphere", "--presets", "preview", "--out", "{file}"], "is not a folder"),
])
def test_mistakes_are_one_line_and_make_no_folder(tmp_path, args, message):
    out = tmp_path / "evaluation"
    (tmp_path / "notes.txt").write_text("the user's")
    args = [str(tmp_path / "notes.txt") if a == "{file}" else a for a in args]
    if "--out" not in args:
        args += ["--out", str(out)]
    result = run_cli("evaluate", *args, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().startswith("error: ") and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()
