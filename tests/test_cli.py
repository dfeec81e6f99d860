"""The command line as a user meets it: outputs, the event stream, and every error path."""

import importlib.util
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from core import cli
from core.device import limit_threads, usable_cpus
from core.errors import UserError
from core.fileutil import hold_folder
from core.ply import read_ply

from .helpers import ROOT, TINY, cli_argv, cli_env, run_cli, run_here


def one_line_error(result, status=2):
    assert result.returncode == status, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def test_presets_list_and_show():
    listing = run_cli("presets")
    assert listing.returncode == 0
    for name in ("paper", "deepsdf", "sur", "sur_wo", "sam", "preview"):
        assert name in listing.stdout
    shown = run_cli("presets", "show", "paper", "--json")
    data = json.loads(shown.stdout)
    assert len(data["stages"]) == 7
    assert set(data["stages"][0]) >= {"steps", "layers", "fade_in", "epsilon", "lambda"}
    assert data["network"]["width"] == 512
    assert "epsilon" in run_cli("presets", "show", str(TINY)).stdout
    # The plain table shows what --set changed beyond the stages, as TOML writes it.
    plain = run_here("presets", "show", "paper", "--set", "network.width=64",
                     "--set", "training.easy=keep").stdout.splitlines()
    assert plain[-4].startswith("[network] width = 64, depth = 8, skip_layer = 4, dropout = 0.2")
    assert 'hard = "up", semi_hard = "up", easy = "keep"' in plain[-3]
    assert plain[-1] == "[extraction] resolution = 128, final_resolution = 256"
    # A listed preset without a description ends with its name, no space after it.
    assert all(line == line.rstrip() for line in listing.stdout.splitlines())


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "fit"
    result = run_cli("fit", "builtin:capsule", "--preset", TINY, "--out", out, "--events",
                     "--device", "cpu", "--seed", "1")
    return out, result


def test_fit_events_are_json_lines_only(fitted):
    out, result = fitted
    assert result.returncode == 0, result.stderr
    events = [json.loads(line) for line in result.stdout.splitlines()]
    assert events[0]["event"] == "started" and events[-1]["event"] == "finished"
    finished = events[-1]
    assert finished["final_mesh"] == str(out.resolve() / "final.ply")
    stage_meshes = [e["mesh"] for e in events if e["event"] == "stage_finished"]
    assert stage_meshes == [str(out.resolve() / f"stage_{k}.ply") for k in (1, 2, 3)]
    # Each carries the report's stage fields, the loss curve among them.
    report = json.loads((out / "report.json").read_text())
    for event, row in zip([e for e in events if e["event"] == "stage_finished"],
                          report["stages"], strict=True):
        assert len(row["loss_curve"]) > 1
        assert {key: event[key] for key in row if key != "mesh"} == {
            key: value for key, value in row.items() if key != "mesh"}


def test_fit_writes_every_result(fitted):
    out, _ = fitted
    names = sorted(p.name for p in out.iterdir())
    assert names == ["final.ply", "model.pt", "report.json", "stage_1.ply", "stage_2.ply",
                     "stage_3.ply"]  # and no temporary files left
    report = json.loads((out / "report.json").read_text())
    assert report["preset"] == "tiny" and len(report["stages"]) == 3
    # Without --threads, as many as torch and numba take by themselves.
    assert all(report["threads"][lib] >= 1 for lib in ("torch", "numba"))


def test_fit_refuses_to_overwrite(fitted):
    out, _ = fitted
    before = (out / "report.json").read_bytes()
    line = one_line_error(run_cli("fit", "builtin:capsule", "--preset", TINY, "--out", out))
    assert line == (f"error: {out}: already holds files (a complete fit); choose another "
                    "--out or pass --overwrite")
    assert (out / "report.json").read_bytes() == before


def test_fit_changes_a_preset_for_one_run_with_set_and_scale_steps(tmp_path):
    tiny = json.loads(run_cli("presets", "show", TINY, "--json").stdout)
    out = tmp_path / "fit"
    out.mkdir()
    # A file manager's litter in the folder (the user looked at it in Finder) is no content:
    # the fit goes ahead without --overwrite.
    (out / ".DS_Store").write_bytes(b"\0")
    result = run_here("fit", "builtin:sphere", "--preset", TINY, "--out", out, "--device", "cpu",
                      "--set", "sampling.points=20000", "--set", "stages.lambda=0.1",
                      "--scale-steps", "0.5", "--resolution", "40", "--stage-resolution", "24")
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    # The resolutions asked for are in the schedule that ran (and a re-extract's default).
    assert report["schedule"]["extraction"] == {"resolution": 24, "final_resolution": 40}
    assert report["final"]["resolution"] == 40
    assert report["preset"] == "tiny" and report["samples"] == 20_000
    assert [s["lambda"] for s in report["schedule"]["stages"]] == [0.1] * len(tiny["stages"])
    assert [s["steps"] for s in report["stages"]] == [
        max(1, round(s["steps"] * 0.5)) for s in tiny["stages"]]
    assert (out / "final.ply").is_file()


def test_extract_again_at_another_resolution(fitted, tmp_path, capsys):
    out, _ = fitted
    target = tmp_path / "again.ply"
    result = run_cli("extract", out / "model.pt", "--resolution", "24", "--out", target)
    assert result.returncode == 0, result.stderr
    vertices, faces = read_ply(target)
    final_vertices, _ = read_ply(out / "final.ply")
    assert len(faces) > 50
    # Same shape in the same (input) coordinates, just coarser.
    assert np.allclose(vertices.mean(0), final_vertices.mean(0), atol=0.05)
    # An existing file (the fit's own final.ply, say) is replaced only when asked to. (In
    # this process: the command line's own run is the one above.)
    finer = (out / "model.pt", "--resolution", 32, "--out", target)
    assert extract(*finer) == 2
    assert "already exists" in capsys.readouterr().err
    assert len(read_ply(target)[1]) == len(faces)
    assert extract(*finer, "--overwrite") == 0
    assert len(read_ply(target)[1]) > len(faces)


def copy_of(fitted, tmp_path, name="fit"):
    """The fixture's fit folder copied, for a test that changes it."""
    return Path(shutil.copytree(fitted[0], tmp_path / name))


def extract(*args):
    """``python -m core extract ARGS`` in this process (torch is imported here already)."""
    return cli.main(["extract", *map(str, args), "--device", "cpu"])


def test_extract_onto_a_fits_final_mesh_updates_its_report(fitted, tmp_path, capsys):
    out = copy_of(fitted, tmp_path)
    fitted_final = json.loads((out / "report.json").read_text())["final"]
    original = (out / "final.ply").read_bytes()
    assert extract(out / "model.pt", "--resolution", 24, "--out", out / "final.ply",
                   "--overwrite") == 0
    assert f"(and {out / 'report.json'}'s final entry)" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    vertices, faces = read_ply(out / "final.ply")
    final = report["final"]
    # In the fit's number format: what `auto` resolved to on this CPU (bf16 where AMX is).
    assert final["resolution"] == 24 and final["re_extracted"]
    assert final["precision"] == report["precision"] in ("fp32", "bf16")
    assert (final["vertices"], final["faces"]) == (len(vertices), len(faces))
    assert final["mesh"] == "final.ply" and final["open_at_grid_bounds"] is False
    # Not measured: the folder has no input mesh. What the fit measured stays beside it.
    assert final["chamfer_x1e3"] is final["mesh_accuracy"] is final["emd"] is None
    assert report["fitted_final"] == {k: v for k, v in fitted_final.items() if k != "mesh"}
    assert report["status"] == "complete" and len(report["stages"]) == 3
    # Again, at the default resolution: the fit's own, which gives the fit's own mesh back.
    assert extract(out / "model.pt", "--out", out / "final.ply", "--overwrite") == 0
    assert (out / "final.ply").read_bytes() == original
    report = json.loads((out / "report.json").read_text())
    assert report["final"]["resolution"] == fitted_final["resolution"]
    assert report["final"]["faces"] == fitted_final["faces"]
    assert report["fitted_final"]["resolution"] == fitted_final["resolution"]  # the fit's


def test_extract_refuses_what_would_make_a_fits_report_wrong(fitted, tmp_path, capsys):
    out, other = copy_of(fitted, tmp_path), copy_of(fitted, tmp_path, "other")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    line = one_line_error(run_cli("extract", out / "model.pt", "--out", out / "stage_2.ply",
                                  "--overwrite"))
    assert line == (f"error: {out / 'stage_2.ply'}: is the mesh of stage 2 of the fit in {out} "
                    "(its report.json describes it), and extract meshes the model's final "
                    "field; choose another --out")
    line = one_line_error(run_cli("extract", other / "model.pt", "--out", out / "final.ply",
                                  "--overwrite"))
    assert line == (f"error: {out / 'final.ply'}: is the final mesh of the fit in {out} (its "
                    f"report.json describes it), and {other / 'model.pt'} is not that fit's "
                    f"model; extract {out / 'model.pt'} onto it, or choose another --out")
    with hold_folder(out):  # what a fit holds while it writes there
        line = one_line_error(run_cli("extract", out / "model.pt", "--out", out / "final.ply",
                                      "--overwrite"))
    assert line == (f"error: {out}: another fit is writing to this folder; wait for it or "
                    "choose another --out")
    # A missing model is said to be missing, before the output is compared with it.
    assert extract(tmp_path / "nope" / "model.pt", "--out", out / "final.ply",
                   "--overwrite") == 2
    assert capsys.readouterr().err == f"error: {tmp_path / 'nope' / 'model.pt'}: no such file\n"
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_extract_onto_an_earlier_fits_mesh_takes_it_off_the_report(fitted, tmp_path):
    out = copy_of(fitted, tmp_path)
    report = json.loads((out / "report.json").read_text())
    # What a longer fit left, listed until the one in the folder completes and deletes it.
    report |= {"status": "cancelled", "final": None, "earlier_meshes": ["stage_9.ply"]}
    (out / "report.json").write_text(json.dumps(report))
    (out / "stage_9.ply").write_bytes((out / "stage_3.ply").read_bytes())
    assert extract(out / "model.pt", "--resolution", 16, "--out", out / "stage_9.ply",
                   "--overwrite") == 0
    assert json.loads((out / "report.json").read_text()) == report | {"earlier_meshes": []}


def test_sample_writes_npz(tmp_path):
    target = tmp_path / "s.npz"
    result = run_cli("sample", "builtin:sphere", "--points", "5000", "--out", target)
    assert result.returncode == 0, result.stderr
    data = np.load(target)
    assert data["points"].shape == (5000, 3) and data["points"].dtype == np.float32
    assert data["sdf"].shape == (5000,) and data["sdf"].dtype == np.float32
    assert data["center"].shape == (3,) and float(data["scale"]) > 0


def test_a_fit_whose_loss_stops_being_a_number_fails_saying_what_to_lower(tmp_path):
    out = tmp_path / "fit"
    result = run_cli("fit", "builtin:sphere", "--preset", TINY, "--out", out, "--device", "cpu",
                     "--set", "training.lr=1e30")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    line = result.stderr.strip().splitlines()[-1]  # after the sampling line
    assert line.startswith("error: training diverged: the loss became nan at step ")
    assert line.endswith("lower the learning rate (training.lr is 1e+30; the presets use "
                         "5e-4 to 1e-3)")
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "failed" and report["error"] == line.removeprefix("error: ")
    assert not (out / "model.pt").exists() and not (out / "final.ply").exists()
    events = run_cli("fit", "builtin:sphere", "--preset", TINY, "--out", tmp_path / "ev",
                     "--device", "cpu", "--set", "training.lr=1e30", "--events")
    assert events.returncode == 1
    last = json.loads(events.stdout.splitlines()[-1])
    assert last["event"] == "error" and last["kind"] == "training"
    assert "curriculum-sdf-error-" not in result.stderr + events.stderr  # no traceback log


def test_a_fit_without_a_surface_whose_loss_rose_says_so_and_one_that_learned_does_not(
        tmp_path, fitted):
    # lr 0.1: finite, but it pushes the field off the shape (no surface at all here).
    result = run_cli("fit", "builtin:sphere", "--preset", TINY, "--out", tmp_path / "fit",
                     "--device", "cpu", "--set", "training.lr=0.1")
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 1, result.stderr
    assert warnings[0].startswith("warning: the training loss rose (from ")
    note = "(training.lr is 0.1; the presets use 5e-4 to 1e-3)"
    assert note in warnings[0]
    # The error names the same cause, not a finer grid that cannot help.
    assert result.stderr.strip().splitlines()[-1] == (
        "error: the fitted field has no surface at 40³ (its training loss rose, as the warning "
        f"said), so there is no final.ply; fit again with a lower learning rate {note}")
    report = json.loads((tmp_path / "fit" / "report.json").read_text())
    assert report["stages"][-1]["loss"] >= report["stages"][0]["loss_curve"][0]
    events = [json.loads(line) for line in fitted[1].stdout.splitlines()]  # the default lr
    assert not [e for e in events if e["event"] == "warning"]


def test_links_that_lead_nowhere_are_named_as_links(tmp_path):
    (tmp_path / "a.obj").symlink_to("b.obj")
    (tmp_path / "b.obj").symlink_to("a.obj")
    (tmp_path / "gone.obj").symlink_to("nothing.obj")
    loop = f"error: {tmp_path}/a.obj: is a link that loops"
    broken = f"error: {tmp_path}/gone.obj: is a broken link (to nothing.obj, which does not"
    for args, expected in [
        (["fit", tmp_path / "a.obj", "--out", tmp_path / "out"], loop),
        (["fit", tmp_path / "a.obj"], loop),  # its default out/ folder is never made
        (["sample", tmp_path / "a.obj", "--out", tmp_path / "s.npz"], loop),
        (["fit", tmp_path / "gone.obj", "--out", tmp_path / "out"], broken),
    ]:
        assert one_line_error(run_cli(*args, cwd=tmp_path)).startswith(expected), args
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.obj", "b.obj", "gone.obj"]


def test_cancel_through_stdin(tmp_path):
    out = tmp_path / "fit"
    result = run_cli("fit", "builtin:sphere", "--preset", "preview", "--out", out, "--events",
                     "--device", "cpu", stdin="cancel\n")
    assert result.returncode == 130, result.stderr  # as without --events
    events = [json.loads(line) for line in result.stdout.splitlines()]
    assert events[-1] == {"event": "cancelled"}
    assert json.loads((out / "report.json").read_text())["status"] == "cancelled"


def write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize("content, message", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    ("", "no faces"),
    ("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN or infinite"),
    ("v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n", "one point"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n", "flat"),
    ("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 0 1 1\nf 1 2 3\n", "zero area"),
    ("v 0 0 0\nv 1 0 0\nl 1 2\n", "no faces"),
])
def test_bad_meshes(tmp_path, content, message):
    mesh = write(tmp_path / "bad.obj", content)
    out = tmp_path / "out"
    line = one_line_error(run_cli("fit", mesh, "--preset", TINY, "--out", out))
    assert message in line
    assert not out.exists()  # no half-written output folder


@pytest.mark.parametrize("args, message", [
    (["fit", "missing.obj"], "no such file"),
    (["fit", "{mesh}", "--preset", "nonexistent"], "unknown preset"),
    (["fit", "{mesh}", "--preset", "{bad_preset}"], "stage 1: lambda"),
    (["fit", "{mesh}", "--device", "tpu"], "unknown device"),
    pytest.param(["fit", "{mesh}", "--device", "cuda"], "no CUDA", marks=pytest.mark.skipif(
        torch.cuda.is_available(), reason="this machine has CUDA")),
    (["fit", "{mesh}", "--resolution", "3", "--preset", "{tiny}"], "--resolution must be"),
    (["fit", "{mesh}", "--stage-resolution", "2000"], "--stage-resolution must be"),
    (["fit", "{mesh}", "--seed", "-1"], "--seed must be"),
    (["fit", "{mesh}", "--set", "sampling.points=abc"], "[sampling] points: must be a whole"),
    (["fit", "{mesh}", "--set", "optimizer.lr=1"], "unknown section 'optimizer'"),
    (["fit", "{mesh}", "--scale-steps", "0"], "--scale-steps must be"),
    (["fit", "{mesh}", "--seed", "99999999999999999999"], "--seed must be"),
    (["sample", "{mesh}", "--seed", "-1", "--out", "x.npz"], "--seed must be"),
    (["fit", "{text}"], "unsupported mesh format"),
    (["fit", "builtin:teapot"], "unknown built-in shape"),
    (["extract", "{text}", "--out", "x.ply"], "not a Curriculum SDF model"),
    (["extract", "missing.pt", "--out", "x.ply"], "no such file"),
    (["extract", "missing.pt", "--resolution", "4", "--out", "x.ply"], "--resolution must be"),
    (["sample", "{mesh}", "--points", "5", "--out", "x.npz"], "--points"),
    (["sample", "{mesh}", "--out", "{mesh}"], "name it *.npz"),
    (["fit", "{mesh}", "--out", ""], "--out is empty"),
    (["fit", "{text_folder}"], "is a folder, not a file"),
    (["fit", "{mesh}", "--preset", "{text_folder}"], "is a folder, not a file"),
    (["presets", "list", "paper"],
     "unrecognized arguments: paper (see python -m core presets list --help)"),
    *[(args, f"--threads must be 1..{usable_cpus()}, the CPUs this process may use")
      for args in (["fit", "{mesh}", "--threads", "0"],
                   ["fit", "{mesh}", "--threads", str(usable_cpus() + 1)],
                   ["sample", "{mesh}", "--threads", "-1", "--out", "x.npz"],
                   ["extract", "{text}", "--threads", "0", "--out", "x.ply"],
                   ["evaluate", "{mesh}", "--threads", "0", "--out", "ev"])],
    (["extract", "{text}", "--out", "x.obj"], "name it *.ply"),
    (["extract", "{text}", "--out", "nowhere/x.ply"], "nowhere: no such folder"),
    (["extract", "{mesh_ply}", "--out", "{mesh_ply}"], "is the input file"),
    (["extract", "{text}", "--out", "{mesh_ply}"], "already exists"),
    (["sample", "{mesh}", "--out", "{mesh_npz}"], "already exists"),
    (["extract", "{text}", "--device", "tpu", "--out", "x.ply"], "unknown device"),
    (["sample", "{mesh}", "--points", "100000000000", "--out", "x.npz"], "--points must be"),
    (["fit", "{mesh}", "--out", "{text}/sub"], "is a file"),
    (["fit", "{mesh}", "--out", "{broken}/sub", "--preset", "{tiny}"], "is a broken link"),
    # Tried with a file, not os.access, which says yes to root here.
    *[pytest.param(args, "cannot write in /proc", marks=pytest.mark.skipif(
        not os.path.isdir("/proc/self"), reason="no /proc")) for args in (
        ["sample", "{mesh}", "--out", "/proc/curriculum-sdf.npz"],
        ["fit", "{mesh}", "--out", "/proc/curriculum-sdf/out"])],
    # The fit would write stage_7.ply over its own input, then delete it as stale.
    (["fit", "{stage_mesh}", "--out", ".", "--overwrite"], "is the input mesh"),
])
def test_usage_errors(tmp_path, args, message):
    mesh = write(tmp_path / "tri.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
                 "f 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    bad_preset = write(tmp_path / "bad.toml", "[[stages]]\nsteps = 1\nlayers = 8\nlambda = 2\n")
    text = write(tmp_path / "notes.txt", "hello")
    mesh_ply = write(tmp_path / "tri.ply", "ply")
    mesh_npz = write(tmp_path / "samples.npz", "not yet")
    broken = tmp_path / "gone"
    broken.symlink_to(tmp_path / "nowhere")
    stage_mesh = write(tmp_path / "stage_7.ply", mesh.read_text())
    folder = tmp_path / "a.obj"
    folder.mkdir()
    subs = {"{mesh}": mesh, "{bad_preset}": bad_preset, "{text}": text, "{tiny}": TINY,
            "{mesh_ply}": mesh_ply, "{text_folder}": folder, "{stage_mesh}": stage_mesh,
            "{mesh_npz}": mesh_npz, "{broken}": broken}
    argv = list(args)
    for key, value in subs.items():  # also inside an argument: "{text}/sub"
        argv = [str(a).replace(key, str(value)) for a in argv]
    if argv[0] == "fit" and "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    line = one_line_error(run_cli(*argv, cwd=tmp_path))
    assert message in line
    assert not (tmp_path / "out").exists()
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    assert after == before  # the inputs are untouched


@pytest.mark.parametrize("name, out, linked_input", [
    ("final.ply", "link", False), ("FINAL.PLY", "real", False), ("final.ply", "real", True)],
    ids=["through a linked --out", "named in capitals", "through a linked input"])
def test_the_input_mesh_is_never_a_fit_output(tmp_path, name, out, linked_input):
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    mesh = write(tmp_path / "real" / name, "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
                 "f 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    given = mesh
    if linked_input:  # elsewhere, under another name: the fit's final.ply would replace it
        given = tmp_path / "mine.obj"
        given.symlink_to(mesh)
    before = mesh.read_bytes()
    line = one_line_error(run_cli("fit", given, "--preset", TINY, "--out", tmp_path / out,
                                  "--overwrite"))
    assert "is the input mesh" in line
    assert mesh.read_bytes() == before and [p.name for p in mesh.parent.iterdir()] == [name]


def test_overwrite_replaces_the_earlier_fit_and_nothing_else(tmp_path):
    target = tmp_path / "again"
    target.mkdir()
    earlier = {"status": "complete", "final": {"mesh": "final.ply"},
               # A longer fit's stages, and a name no fit writes (a crafted report).
               "stages": [{"mesh": "stage_9.ply"}, {"mesh": "../notes.txt"}]}
    (target / "report.json").write_text(json.dumps(earlier))
    mine = ("stage_9.ply", ".final.ply.x1y2z3.tmp", "stage_12.ply", ".draft.tmp", "notes.txt")
    for name in mine:
        (target / name).write_text("from before")
    (tmp_path / "notes.txt").write_text("the user's own file")
    result = run_here("fit", "builtin:capsule", "--preset", TINY, "--out", target,
                      "--overwrite", "--device", "cpu")
    assert result.returncode == 0, result.stderr
    names = sorted(p.name for p in target.iterdir())
    # Gone: the mesh the earlier report lists and a temporary of a file a fit writes. Kept:
    # what no report lists, whatever its name.
    assert names == [".draft.tmp", "final.ply", "model.pt", "notes.txt", "report.json",
                     "stage_1.ply", "stage_12.ply", "stage_2.ply", "stage_3.ply"]
    assert (tmp_path / "notes.txt").exists()


@pytest.mark.parametrize("args, message", [
    (["fit", "builtin:sphere", "--resolution", "abc"],
     "argument --resolution: invalid int value: 'abc' (see python -m core fit --help)"),
    (["fit"], "the following arguments are required: mesh (see python -m core fit --help)"),
    (["bogus"], "argument command: invalid choice: 'bogus'"),
    # argparse itself would point at the top-level help, which does not list fit's options.
    (["fit", "builtin:sphere", "--bogus"],
     "unrecognized arguments: --bogus (see python -m core fit --help)"),
], ids=["bad value", "missing argument", "unknown command", "unknown option"])
def test_argument_mistakes_are_one_line_and_an_event_too(args, message):
    assert message in one_line_error(run_cli(*args))
    with_events = run_cli(*args, "--events")
    assert message in one_line_error(with_events)
    event = json.loads(with_events.stdout)
    assert event["event"] == "error" and event["kind"] == "user" and message in event["message"]


def test_a_reader_that_goes_away_ends_the_output_quietly():
    read, write = os.pipe()
    os.close(read)  # like `| head -1` once it has its line
    try:
        result = subprocess.run(cli_argv("presets", "show", "paper"), cwd=ROOT, env=cli_env(),
                                stdout=write, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(write)
    assert result.returncode == 141 and result.stderr == "", result.stderr


def test_bf16_where_it_is_only_emulated_says_so(tmp_path):
    from core.device import cpu_has_fast_bf16

    result = run_here("fit", "builtin:sphere", "--preset", TINY, "--precision", "bf16",
                      "--device", "cpu", "--out", tmp_path / "fit")
    assert result.returncode == 0, result.stderr
    warned = "warning: this CPU has no AMX or AVX512-BF16" in result.stderr
    assert warned != cpu_has_fast_bf16(), result.stderr
    # The report's schedule is what ran, so it reproduces the fit: --precision is in it.
    report = json.loads((tmp_path / "fit" / "report.json").read_text())
    assert report["precision"] == report["schedule"]["training"]["precision"] == "bf16"
    assert report["version"] == run_cli("--version").stdout.split()[-1]
    # An event too, which the add-on shows (its worker's stderr only goes to a log). It comes
    # before the fit starts, so this fit is cancelled at once.
    events = run_cli("fit", "builtin:sphere", "--preset", TINY, "--precision", "bf16",
                     "--device", "cpu", "--out", tmp_path / "again", "--events",
                     stdin="cancel\n")
    said = [json.loads(line) for line in events.stdout.splitlines()]
    warnings = [e["message"] for e in said if e["event"] == "warning"]
    assert bool(warnings) != cpu_has_fast_bf16(), events.stdout


def test_presets_show_applies_overrides_as_a_fit_would():
    result = run_cli("presets", "show", "paper", "--set", "stages.2.lambda=0.3",
                     "--scale-steps", "0.5", "--json")
    assert result.returncode == 0, result.stderr
    stages = json.loads(result.stdout)["stages"]
    assert stages[1]["lambda"] == 0.3 and stages[0]["lambda"] == 0.0
    assert [s["steps"] for s in stages] == [100] * 6 + [400]
    assert "unrecognized arguments: --set" in one_line_error(
        run_cli("presets", "list", "--set", "stages.lambda=0"))
    # The name may come after the options too.
    assert json.loads(run_cli("presets", "show", "--json", "paper").stdout)["name"] == "paper"
    # Steps past the limit that the scaling brings within it are what it trains.
    halved = run_cli("presets", "show", "paper", "--set", "stages.steps=15000000",
                     "--scale-steps", "0.5", "--json")
    assert halved.returncode == 0 and halved.stderr == "", halved.stderr
    assert [s["steps"] for s in json.loads(halved.stdout)["stages"]] == [7_500_000] * 7


def test_a_scaling_that_leaves_stages_too_short_says_so(tmp_path):
    shown = run_cli("presets", "show", TINY, "--scale-steps", "1e-9")
    assert shown.returncode == 0, shown.stderr
    assert shown.stderr == ("warning: --scale-steps 1e-09 leaves 3 of 3 stages with under 10 "
                            "steps (stage 1: 1 of 30, stage 2: 1 of 60, stage 3: 1 of 120), too "
                            "few to train; --scale-steps 0.33 or more avoids it\n")
    # The fit says what presets show says, at a scaling that still trains it a little: the
    # field of a fit of 1-step stages meshes as a speck, whose measuring takes seconds.
    shown = run_cli("presets", "show", TINY, "--scale-steps", "0.3")
    assert "(stage 1: 9 of 30)" in shown.stderr
    fit = run_cli("fit", "builtin:sphere", "--preset", TINY, "--scale-steps", "0.3",
                  "--device", "cpu", "--out", tmp_path / "fit", "--events", "--threads", "1")
    assert fit.returncode == 0, fit.stderr
    events = [json.loads(line) for line in fit.stdout.splitlines()]
    assert events[0] == {"event": "warning", "message": shown.stderr[9:-1]}
    # --threads is what torch and numba ran on.
    report = json.loads((tmp_path / "fit" / "report.json").read_text())
    assert report["threads"] == {"torch": 1, "numba": 1}


def test_threads_in_a_process_that_loaded_torch_and_numba_already(monkeypatch):
    import numba

    before = torch.get_num_threads(), numba.get_num_threads()
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        # Put back as they were afterwards, unset too: delenv alone records nothing for an
        # unset variable, and what limit_threads sets stayed for every later test here (its
        # children on one thread, and numba refusing to compile another kernel, its pool
        # made with another count).
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    try:
        limit_threads(1)
        assert (torch.get_num_threads(), numba.get_num_threads()) == (1, 1)
        assert os.environ["OMP_NUM_THREADS"] == "1"
        # Left alone for a numba loaded already: its next compile would refuse a pool size
        # other than the one it launched (and fresh kernels compile in a new clone).
        assert "NUMBA_NUM_THREADS" not in os.environ
    finally:
        torch.set_num_threads(before[0])
        numba.set_num_threads(before[1])


@pytest.fixture
def dashed_preset(tmp_path, monkeypatch):
    """A user preset whose file name starts with a dash: ``-fast.toml``."""
    shutil.copy(TINY, tmp_path / "-fast.toml")
    monkeypatch.setenv("CURRICULUM_SDF_USER_PRESETS", str(tmp_path))


def test_a_name_that_starts_with_a_dash_goes_after_two(dashed_preset, capsys):
    assert cli.main(["presets", "show", "-fast"]) == 2
    assert capsys.readouterr().err == (
        "error: the following arguments are required: name; a name that starts with - goes "
        "last, after --: -- -fast (see python -m core presets show --help)\n")
    for argv in (["presets", "show", "--", "-fast"], ["presets", "show", "--json", "--", "-fast"]):
        assert cli.main(argv) == 0
        assert capsys.readouterr().out.startswith(("-fast: test schedule", "{"))
    assert cli.main(["fit", "--preset", "-fast", "builtin:sphere"]) == 2
    assert "a value that starts with - goes after =: --preset=-fast" in capsys.readouterr().err


def test_a_mesh_name_that_starts_with_a_dash(tmp_path, capsys):
    assert cli.main(["fit", "--mesh-name", "-dash", "builtin:sphere"]) == 2
    assert capsys.readouterr().err == (
        "error: argument --mesh-name: expected one argument; a value that starts with - goes "
        "after =: --mesh-name=-dash (see python -m core fit --help)\n")
    # As the add-on passes it: the name is what errors call the mesh (this one has no inside).
    tetrahedron = ["f 1 3 2", "f 1 2 4", "f 1 4 3", "f 2 3 4"]
    doubled = [*tetrahedron, *(f"f {a} {c} {b}" for a, b, c in (f.split()[1:]
                                                                for f in tetrahedron))]
    mesh = write(tmp_path / "doubled.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
                 + "\n".join(doubled) + "\n")
    assert cli.main(["fit", str(mesh), "--mesh-name=-dash", "--preset", str(TINY),
                     "--out", str(tmp_path / "out"), "--device", "cpu"]) == 2
    assert capsys.readouterr().err.startswith("error: -dash: the mesh encloses no volume")
    # Every refusal of the mesh's content, read or sampled; the file's own faults keep its
    # path, where the file is what to look at.
    flat = write(tmp_path / "flat.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    points = write(tmp_path / "points.obj", "v 0 0 0\nv 1 0 0\n")
    damaged = write(tmp_path / "damaged.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3K\n")
    for path, said in [(flat, "error: -dash: the mesh is flat"),
                       (points, "error: -dash: the mesh has no faces"),
                       (damaged, f"error: {damaged}: cannot read mesh")]:
        assert cli.main(["fit", str(path), "--mesh-name=-dash", "--preset", str(TINY),
                         "--out", str(tmp_path / "out"), "--device", "cpu"]) == 2
        assert capsys.readouterr().err.startswith(said), path
    # A mesh file's own name after --.
    assert cli.main(["fit", "--preset", str(TINY), "--out", str(tmp_path / "out"), "--",
                     "-missing.obj"]) == 2
    assert "error: -missing.obj: no such file" in capsys.readouterr().err


def test_numba_variables_numba_would_fail_on_are_refused_in_one_line():
    from core.device import check_thread_environment

    for bad, said in [({"NUMBA_NUM_THREADS": "0"}, "NUMBA_NUM_THREADS='0' must be a whole"),
                      ({"NUMBA_NUM_THREADS": "two"}, "NUMBA_NUM_THREADS='two' must be a whole"),
                      ({"NUMBA_THREADING_LAYER": "bogus"}, "NUMBA_THREADING_LAYER='bogus' is "
                                                           "none of default, safe,")]:
        with pytest.raises(UserError, match=said):
            check_thread_environment(bad)
    with pytest.raises(UserError, match=r"NUMBA_NUM_THREADS='99999' must be a whole number "
                                        r"1\.\.\d+, the CPUs"):
        check_thread_environment({"NUMBA_NUM_THREADS": "99999"})  # numba crashed on it
    with pytest.raises(UserError, match="' omp' is none of"):
        check_thread_environment({"NUMBA_THREADING_LAYER": " omp"})
    if importlib.util.find_spec("tbb") is None:
        with pytest.raises(UserError, match="'safe' needs Intel TBB"):
            check_thread_environment({"NUMBA_THREADING_LAYER": "safe"})
    check_thread_environment({"NUMBA_NUM_THREADS": "1", "NUMBA_THREADING_LAYER": "OMP"})
    # Before: "internal error: Number of threads specified must be > 0", exit 1; --threads
    # replaces the variable, and presets need no numba.
    env = {**cli_env(), "NUMBA_NUM_THREADS": "0"}
    refused = subprocess.run(cli_argv("sample", "builtin:sphere", "--points", "100", "--out",
                                      ROOT / "never.npz"), env=env, capture_output=True,
                             text=True, timeout=300)
    assert (refused.returncode, refused.stderr) == (
        2, f"error: the environment's NUMBA_NUM_THREADS='0' must be a whole number "
           f"1..{usable_cpus()}, the CPUs this process may use; unset it, or give --threads\n")
    assert not (ROOT / "never.npz").exists()
    shown = subprocess.run(cli_argv("presets", "show", "preview"), env=env, capture_output=True,
                           text=True, timeout=300)
    assert shown.returncode == 0
