"""`evaluate` where fits give no surface, its noise floor and its help; `bench --only`."""

import json
import subprocess
import sys

import pytest

from core.cli import load_input
from core.evaluate import markdown_table, noise_floor, summarize
from core.mesh import Mesh

from .helpers import ROOT, TINY, box, run_cli, write_obj


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    """The sphere and a plate that has no surface at 8³ (its middle lies between two grid
    planes, the field is positive at every grid point): evaluated, then evaluated again."""
    folder = tmp_path_factory.mktemp("surfaces")
    plate = write_obj(folder / "plate.obj", *box((-1, -1, -0.01), (1, 1, 0.01)))
    args = ["evaluate", "builtin:sphere", plate, "--presets", TINY, "--device", "cpu",
            "--set", "extraction.resolution=8", "--set", "extraction.final_resolution=8",
            "--out", folder / "ev"]
    return folder / "ev", run_cli(*args), run_cli(*args)


def test_a_fit_without_surface_is_said_in_one_line_and_the_evaluation_exits_0(evaluation):
    _, first, again = evaluation
    # The results are written, the plate counted as without surface: a result, not a failure.
    assert first.returncode == 0 and again.returncode == 0, first.stderr + again.stderr
    said = [line for line in first.stderr.splitlines() if "no surface at" in line]
    assert said == ["[2/2] plate · tiny · seed 0: the fitted field has no surface at 8³ (a part "
                    "thinner than a grid cell, or tiny beside the whole mesh, or a fit too short "
                    "to form one?); plate drops out of tiny's means"], first.stderr
    # A rerun reuses the fit and says it again, in its "done earlier" line.
    assert ("[2/2] plate · tiny · seed 0: done earlier; the fitted field has no surface at 8³"
            in again.stderr), again.stderr
    assert "[1/2] sphere · tiny · seed 0: done earlier\n" in again.stderr
    for result in (first, again):
        assert ("1 of 2 fits gave no surface: results.md counts, per variant, the meshes with "
                "a surface in every seed") in result.stderr


def test_the_meshes_column_counts_the_meshes_with_a_surface(evaluation):
    out, _, _ = evaluation
    results = json.loads((out / "results.json").read_text())
    tiny = results["per_variant"]["tiny"]
    assert tiny["meshes_with_surface"] == 1 and tiny["fits_without_surface"] == 1
    assert tiny["chamfer_mean"] == results["per_mesh"]["sphere"]["tiny"]["chamfer_x1e3"]
    table = (out / "results.md").read_text()
    assert "| tiny | 1/2 |" in table
    assert "| plate | tiny (without surface) | — | — | — |" in table


def test_results_carry_each_meshs_noise_floor(evaluation):
    out, _, _ = evaluation
    floor = json.loads((out / "results.json").read_text())["floor"]
    assert set(floor) == {"sphere", "plate"}
    # The sphere sampled twice at 30 000 points: 0.250-0.252 over six draws.
    assert 0.22 < floor["sphere"]["chamfer_x1e3"] < 0.28
    assert 0.05 < floor["sphere"]["emd"] < 0.25 and floor["sphere"]["mesh_accuracy"] == 0.0
    table = (out / "results.md").read_text()
    assert f"| sphere | *noise floor* | {floor['sphere']['chamfer_x1e3']:.3f} |" in table
    assert "*noise floor*: each input against itself, sampled twice" in table


def test_the_floor_is_in_the_normalised_frame_and_above_zero():
    torus = load_input("builtin:torus")
    floor = noise_floor(torus, 2)
    # Measured over six independent pairs: Chamfer ×10³ 0.161-0.164, EMD 0.106-0.149.
    assert 0.15 < floor["chamfer_x1e3"] < 0.18 and 0.08 < floor["emd"] < 0.2
    moved = noise_floor(Mesh(torus.vertices * 40.0 + 7.0, torus.faces), 2)
    assert moved["chamfer_x1e3"] == pytest.approx(floor["chamfer_x1e3"], rel=1e-6)
    assert moved["emd"] == pytest.approx(floor["emd"], rel=1e-6)


def fit(variant, mesh, chamfer, seed):
    """A fit's report as evaluate keeps it; ``chamfer=None``: no surface."""
    values = (chamfer, None if chamfer is None else chamfer / 10,
              None if chamfer is None else chamfer / 100)
    final = dict(zip(("chamfer_x1e3", "emd", "mesh_accuracy"), values, strict=True))
    final |= {"mesh": None if chamfer is None else "final.ply"}
    stage = {"steps": 10, "chamfer_x1e3": chamfer, "loss_curve": [1.0, 0.5]}
    return {"mesh": mesh, "variant": variant, "seed": seed, "final": final, "stages": [stage]}


def test_a_mesh_counts_only_where_every_seed_gave_a_surface_and_one_value_has_no_spread():
    # "v" has no surface on mesh a with seed 1; "base" has one everywhere.
    fits = [fit("v", "a", 0.3, 0), fit("v", "a", None, 1),
            fit("v", "b", 0.2, 0), fit("v", "b", 0.4, 1),
            fit("base", "a", 0.5, 0), fit("base", "a", 0.5, 1),
            fit("base", "b", 0.6, 0), fit("base", "b", 0.6, 1)]
    s = summarize(fits, ["v", "base"], ["a", "b"], 2, "base")
    a, b = s["per_mesh"]["a"]["v"], s["per_mesh"]["b"]["v"]
    assert a["chamfer_x1e3"] == pytest.approx(0.3) and a["no_surface"] == 1
    assert a["chamfer_x1e3_spread"] is None and a["emd_spread"] is None
    assert b["chamfer_x1e3_spread"] == pytest.approx(0.1 * 2 ** 0.5)  # n - 1
    v = s["per_variant"]["v"]
    assert v["meshes_with_surface"] == 1 and v["fits_without_surface"] == 1
    assert v["chamfer_mean"] == pytest.approx(0.3)  # mesh b's mean only
    assert v["emd_mean"] == pytest.approx(0.03)
    # Against the baseline on mesh b only: 0.3 against 0.6.
    assert v["reduction_meshes"] == 1 and v["reduction_vs_baseline"] == pytest.approx(0.5)
    assert json.loads(json.dumps(s))["per_mesh"]["a"]["v"]["chamfer_x1e3_spread"] is None
    table = markdown_table(s)
    assert "| v | 1/2 | 0.300 |" in table and "-50.0% on 1/2 |" in table
    assert "| a | v (1 of 2 without surface) | 0.300 | 0.0300 | 0.030 |" in table
    assert "| b | v | 0.300 ± 0.141 |" in table
    assert "a surface in every seed" in table


def test_evaluate_help_gives_the_defaults():
    result = run_cli("evaluate", "--help")
    assert result.returncode == 0, result.stderr
    text = " ".join(result.stdout.split())
    for option, default in (("--seeds N", "(default: 1)"), ("--device DEVICE", "(default: auto)"),
                            ("--out FOLDER", "(default: out/evaluation)"),
                            ("--presets PRESETS", "(default: paper,deepsdf,sur,sur_wo,sam)")):
        after = text.split(f"{option} ", 1)[1]  # the help entry, past the usage line
        assert after.split(" --")[0].endswith(default), (option, text)


@pytest.mark.parametrize("only", [",", "", " , "])
def test_bench_only_naming_no_section_is_one_line_and_exit_2(only):
    result = subprocess.run([sys.executable, "bench/run.py", "--only", only], cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.splitlines() == [
        f"error: --only {only!r} names no section (choose from sampling, training, extraction, "
        "fits)"], result.stderr
    assert result.stdout == ""  # not even the environment table
