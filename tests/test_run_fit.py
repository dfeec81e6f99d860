"""run_fit.py as a user runs it: a subprocess, both as ``python run_fit.py`` and Blender-style.

Every subprocess imports bpy (and its worker torch), so two successful runs are shared by
the module: ``demo`` (plain Python, --demo --out) and ``blender_style`` (``--`` arguments,
an existing .blend, --object and --mesh, the separate output options). The error paths run
concurrently, as they only import bpy.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from core.fileutil import LOCK_NAME
from core.ply import read_ply
from core.schedule import load_preset

from .conftest import tiny_schedule_toml
from .helpers import ROOT, temporaries, with_limits

pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

SCRIPT = ROOT / "run_fit.py"
TIMEOUT = 240

# The add-on tests' two-stage schedule plus a third stage: seconds, and three stage panels.
MICRO_PRESET = tiny_schedule_toml() + """
[[stages]]
steps = 5
layers = 4
lambda = 0.5
"""
STAGES = 3

# A saved scene: a moved, scaled, render-hidden mesh "Blob" (and a loose vertex far off), a
# camera, an empty, a mesh of three points "Points", a mesh "InExcluded" in an excluded
# collection, and the selected final object "Gone · final" of an earlier fit (a result, so
# no source by default).
MAKE_SCENE = """\
import sys, bpy, bmesh
bpy.ops.wm.read_homefile(use_empty=True)
mesh = bpy.data.meshes.new("Blob")
bm = bmesh.new()
bmesh.ops.create_icosphere(bm, subdivisions=2, radius=1.0)
bm.verts.new((60.0, 0.0, 0.0))  # loose, as Blender's STL import leaves zero-area triangles
bm.to_mesh(mesh)
blob = bpy.data.objects.new("Blob", mesh)
bpy.context.scene.collection.objects.link(blob)
blob.location, blob.scale, blob.hide_render = (3.0, -1.0, 2.0), (1.0, 2.0, 0.5), True
camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
bpy.context.scene.collection.objects.link(camera)
bpy.context.scene.collection.objects.link(bpy.data.objects.new("Empty", None))
points = bpy.data.meshes.new("Points")
points.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [])
bpy.context.scene.collection.objects.link(bpy.data.objects.new("Points", points))
excluded = bpy.data.collections.new("Excluded")
bpy.context.scene.collection.children.link(excluded)
excluded.objects.link(bpy.data.objects.new("InExcluded", mesh.copy()))
bpy.context.view_layer.layer_collection.children["Excluded"].exclude = True
old = bpy.data.objects.new("Gone · final", mesh.copy())
bpy.context.scene.collection.objects.link(old)
old["curriculum_sdf_source"], old["curriculum_sdf_stage"] = "Gone", 2
old["curriculum_sdf_final"] = True
old.select_set(True)
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""

# Prints what a reopened .blend holds, as JSON.
DESCRIBE = """\
import json, sys, bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
print("JSON" + json.dumps({
    "scenes": [s.name for s in bpy.data.scenes], "scene": bpy.context.scene.name,
    "in_scene": {s.name: sorted(o.name for o in s.objects) for s in bpy.data.scenes},
    "cameras": len(bpy.data.cameras), "curves": len(bpy.data.curves),
    "worlds": len(bpy.data.worlds),
    "active": getattr(bpy.context.view_layer.objects.active, "name", None),
    "objects": {o.name: {
        "type": o.type, "collections": [c.name for c in o.users_collection],
        "matrix": [list(row) for row in o.matrix_world], "hide_render": o.hide_render,
        "faces": len(o.data.polygons) if o.type == "MESH" else 0,
        "props": {k: getattr(o[k], "name", o[k]) for k in o.keys()},  # an ID by its name
    } for o in bpy.data.objects},
}))
"""


def python(*args: str | Path, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=TIMEOUT, env=os.environ.copy())


def blender_style(*args: str | Path, opened: str | Path | None = None) -> list[str]:
    """``blender -b [OPENED] --python run_fit.py -- ARGS`` as bpy-the-module can emulate it:
    Blender opens ``OPENED`` itself before it runs the script."""
    before = ["blender", "-b", *([str(opened)] if opened else [])]
    argv = [*before, "--python", str(SCRIPT), "--", *map(str, args)]
    open_first = f"bpy.ops.wm.open_mainfile(filepath={str(opened)!r}); " if opened else ""
    code = (f"import sys, runpy, bpy; {open_first}sys.argv = {argv!r}; "
            f"runpy.run_path({str(SCRIPT)!r}, run_name='__main__')")
    return ["-c", code]


def describe(blend: Path) -> dict:
    result = python("-c", DESCRIBE, blend)
    assert result.returncode == 0, result.stderr
    line = next(line for line in result.stdout.splitlines() if line.startswith("JSON"))
    return json.loads(line.removeprefix("JSON"))


def assert_ok(result: subprocess.CompletedProcess) -> None:
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr


def stage_lines(stdout: str) -> list[str]:
    return [line for line in stdout.splitlines() if line.startswith("stage ")]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("run-fit")
    (folder / "micro.toml").write_text(MICRO_PRESET, encoding="utf-8")
    result = python("-c", MAKE_SCENE, folder / "scene.blend")
    assert result.returncode == 0, result.stderr
    return folder


@pytest.fixture(scope="module")
def demo(workdir: Path) -> tuple[subprocess.CompletedProcess, Path]:
    """``./dev demo`` with the micro preset: plain Python, --demo and --out."""
    out = workdir / "demo"
    result = python(SCRIPT, "--demo", "--preset", workdir / "micro.toml", "--resolution", "16",
                    "--out", out)
    return result, out


@pytest.fixture(scope="module")
def blender_run(workdir: Path, demo: tuple) -> tuple[subprocess.CompletedProcess, Path]:
    """Blender-style: a saved .blend, --object and --mesh, the separate output options."""
    out = workdir / "blender"
    source_ply = demo[1] / "meshes" / "input.ply"  # Suzanne, as the demo's worker got it
    result = python(*blender_style(
        # Blob twice: fitted once, one row on the contact sheet.
        workdir / "scene.blend", "--object", "Blob", "--object", "Blob", "--mesh", source_ply,
        "--preset", workdir / "micro.toml", "--scale-steps", "0.5", "--device", "cpu",
        "--seed", "3", "--layout", "side-by-side", "--export-dir", out / "meshes",
        "--save", out / "fitted.blend", "--render", out / "sheet.png"))
    return result, out


def test_demo_writes_scene_meshes_and_sheet(demo: tuple) -> None:
    result, out = demo
    assert_ok(result)
    assert sorted(p.name for p in out.iterdir()) == ["contact_sheet.png", "meshes",
                                                     "scene.blend"]
    # One line per stage, and the script says where everything went.
    assert len(stage_lines(result.stdout)) == STAGES
    for path in ("scene.blend", "meshes", "contact_sheet.png"):
        assert str(out / path) in result.stdout
    # Blender's own harmless EGL complaints while it renders headless are not passed on.
    assert "EGL Error (0x3009)" not in result.stderr


def test_demo_scene_has_the_addon_objects(demo: tuple) -> None:
    scene = describe(demo[1] / "scene.blend")
    objects = scene["objects"]
    assert objects["Suzanne"]["props"] == {}  # the source is never touched
    for k in range(1, STAGES + 1):
        obj = objects[f"Suzanne · stage {k}"]
        assert obj["collections"] == ["Curriculum SDF: Suzanne"]
        assert obj["faces"] > 0
        props = obj["props"]
        assert props["curriculum_sdf_stage"] == k
        assert props["curriculum_sdf_source"] == "Suzanne"
        assert props["curriculum_sdf_source_object"] == "Suzanne"  # saved, found by pointer
        assert {"layers", "epsilon", "lambda", "steps", "loss", "chamfer_x1e3"} <= set(props)
    final = objects["Suzanne · final"]["props"]
    assert final["curriculum_sdf_final"] is True
    # Relative to the .blend, which lies beside meshes/ (so the folder can be moved).
    assert final["curriculum_sdf_report"] == "//meshes/report.json"
    assert final["curriculum_sdf_model"] == "//meshes/model.pt"
    # The final object is measured on the final mesh (--resolution 16), not on the last
    # stage's (the preset's 32).
    report = json.loads((demo[1] / "meshes" / "report.json").read_text(encoding="utf-8"))
    assert final["resolution"] == report["final"]["resolution"] == 16
    assert final["chamfer_x1e3"] == pytest.approx(report["final"]["chamfer_x1e3"])
    assert final["chamfer_x1e3"] != pytest.approx(report["stages"][-1]["chamfer_x1e3"])
    # --demo without a .blend starts empty; the contact sheet's scene left nothing behind.
    assert set(objects) == {"Suzanne", "Suzanne · final",
                            *(f"Suzanne · stage {k}" for k in range(1, STAGES + 1))}
    assert (scene["scenes"], scene["cameras"], scene["curves"], scene["worlds"]) == (
        ["Scene"], 0, 0, 0)


def test_demo_exported_meshes_load(demo: tuple) -> None:
    meshes = demo[1] / "meshes"
    report = json.loads((meshes / "report.json").read_text(encoding="utf-8"))
    assert len(report["stages"]) == STAGES
    for stage in report["stages"]:
        vertices, faces = read_ply(meshes / stage["mesh"])
        assert len(vertices) > 0 and len(faces) > 0 and faces.max() < len(vertices)
    assert len(read_ply(meshes / "final.ply")[1]) > 0


# Opens a .blend with the add-on enabled and re-extracts Suzanne's final mesh at 12³.
REEXTRACT = """\
import json, sys, bpy
sys.path.insert(0, sys.argv[2])
import run_fit
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
run_fit.extension_package()
final = bpy.data.objects["Suzanne · final"]
bpy.context.view_layer.objects.active = final
result = bpy.ops.object.curriculum_sdf_reextract(resolution=12)
print("JSON" + json.dumps({"result": sorted(result), "resolution": final.get("resolution"),
                           "faces": len(final.data.polygons)}))
"""


def test_moved_out_folder_still_reextracts(demo: tuple, workdir: Path) -> None:
    # The whole --out folder elsewhere; the original stays, so only a path relative to the
    # .blend makes the new mesh appear in the moved folder.
    moved = workdir / "moved" / "demo"
    shutil.copytree(demo[1], moved)
    result = python("-c", REEXTRACT, moved / "scene.blend", ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    line = next(line for line in result.stdout.splitlines() if line.startswith("JSON"))
    info = json.loads(line.removeprefix("JSON"))
    assert info["result"] == ["FINISHED"] and info["resolution"] == 12 and info["faces"] > 0
    assert (moved / "meshes" / "final_12.ply").is_file()
    assert not (demo[1] / "meshes" / "final_12.ply").exists()


def sheet_pixels(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def assert_not_blank(pixels: np.ndarray) -> None:
    assert pixels.std() > 10.0
    # Background, grey source, coloured stages, dark labels: several colours that each
    # cover a visible part of the image (coarse bins absorb shading and anti-aliasing).
    bins = (pixels // 64).reshape(-1, 3)
    _, counts = np.unique(bins, axis=0, return_counts=True)
    assert (counts > 0.002 * len(bins)).sum() >= 3


def test_demo_contact_sheet(demo: tuple) -> None:
    pixels = sheet_pixels(demo[1] / "contact_sheet.png")
    # 1600 px wide for up to 8 panels; 4 panels (source + 3 stages), 1.3 times as tall.
    assert pixels.shape == (520, 1600, 3)
    assert_not_blank(pixels)
    # Each panel has something in it, not just the background.
    for panel in np.split(pixels, 4, axis=1):
        assert panel.std() > 10.0


def test_blender_style_run(blender_run: tuple, workdir: Path) -> None:
    result, out = blender_run
    assert_ok(result)
    assert len(stage_lines(result.stdout)) == 2 * STAGES  # Blob, then the imported mesh
    scene = describe(out / "fitted.blend")
    objects = scene["objects"]
    imported = "input"  # Blender's PLY importer names the object after the file
    before = describe(workdir / "scene.blend")["objects"]["Blob"]
    for source in ("Blob", imported):
        for k in range(1, STAGES + 1):
            props = objects[f"{source} · stage {k}"]["props"]
            assert props["curriculum_sdf_source"] == source
            assert props["curriculum_sdf_source_object"] == source
            assert props["curriculum_sdf_stage"] == k
        # Several objects: one job folder per object under --export-dir.
        report = json.loads((out / "meshes" / source / "report.json").read_text("utf-8"))
        assert report["device"] == "cpu"
        assert [s["steps"] for s in report["stages"]] == [
            max(1, round(s.steps * 0.5)) for s in load_preset(workdir / "micro.toml").stages]
    # Side by side: stage k moved along +X; the source and its visibility are as they were.
    blob = objects["Blob"]
    assert (blob["matrix"], blob["hide_render"]) == (before["matrix"], before["hide_render"])
    assert objects["Blob · stage 1"]["matrix"][0][3] > blob["matrix"][0][3]
    assert (scene["scenes"], scene["cameras"], scene["worlds"]) == (["Scene"], 1, 0)
    pixels = sheet_pixels(out / "sheet.png")
    assert pixels.shape == (1040, 1600, 3)  # two rows (two sources) of four panels
    assert_not_blank(pixels)
    # Framed on what was fitted: the loose vertex far off made every panel a dot.
    for row in np.split(pixels, 2, axis=0):
        for panel in np.split(row, 4, axis=1):
            drawn = np.abs(panel.astype(int) - panel[0, 0]).sum(axis=2) > 30
            assert drawn.mean() > 0.06  # labels and a dot: 1.5-3.4%; the meshes: 11-19%
    # The last lines name each object's own folder, where its report.json is.
    assert result.stdout.splitlines()[-2:] == [
        f"meshes and report.json of {source}: {out / 'meshes' / source}"
        for source in ("Blob", imported)]


@pytest.fixture(scope="module")
def mesh_runs(workdir: Path) -> dict[str, subprocess.CompletedProcess]:
    """At once: a mesh file fitted without a .blend, one into the .blend Blender opened, and
    --demo without an output option."""
    # 3e4 from the origin, single precision moves the sphere by ~3e-4 of its size: a warning.
    # Blender's importer logs a warning for each line it does not know.
    write_obj(workdir / "offset.obj", *sphere(0.8, (3e4, 0.0, 0.0)),
              extra="not a statement\n" * 30)
    write_obj(workdir / "ball.obj", *sphere(1.0, (0.0, 0.0, 0.0)))
    micro = ["--preset", workdir / "micro.toml", "--resolution", "16"]
    argvs = {
        "no blend": [SCRIPT, "--mesh", workdir / "offset.obj", *micro,
                     "--save", workdir / "mesh-only" / "scene.blend"],
        "opened": blender_style("--mesh", workdir / "ball.obj", *micro,
                                "--save", workdir / "mesh-opened" / "scene.blend",
                                opened=workdir / "scene.blend"),
        "no output": [SCRIPT, "--demo", *micro],
    }
    return run_at_once(argvs)


def run_at_once(argvs: dict[str, list]) -> dict[str, subprocess.CompletedProcess]:
    """Each named argument list run by this Python, all at the same time."""
    started = {name: subprocess.Popen([sys.executable, *map(str, argv)], cwd=ROOT,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      env=os.environ.copy())
               for name, argv in argvs.items()}
    done = {}
    for name, process in started.items():
        stdout, stderr = process.communicate(timeout=TIMEOUT)
        done[name] = subprocess.CompletedProcess(process.args, process.returncode, stdout,
                                                 stderr)
    return done


def test_mesh_without_a_blend_saves_only_what_was_fitted(mesh_runs: dict, workdir: Path
                                                         ) -> None:
    assert_ok(mesh_runs["no blend"])
    scene = describe(workdir / "mesh-only" / "scene.blend")
    # Not the startup scene's Cube, Camera and Light.
    assert set(scene["objects"]) == {"offset", "offset · final",
                                     *(f"offset · stage {k}" for k in range(1, STAGES + 1))}
    assert scene["cameras"] == 0
    # Its results read their model from this machine's user folder: said, for a farm whose
    # .blend goes to a share.
    assert mesh_runs["no blend"].stdout.splitlines()[-1] == (
        "the saved scene's results read their models from the job folder above, in this "
        "machine's user folder; pass --export-dir DIR (or --out DIR) to keep them beside it")


def test_mesh_far_from_the_origin_is_fitted_with_a_warning(mesh_runs: dict, workdir: Path
                                                           ) -> None:
    result = mesh_runs["no blend"]
    assert_ok(result)
    # That one line, and none of the importer's.
    [warning] = [line for line in result.stderr.splitlines() if line.strip()]
    assert warning.startswith(f"warning: --mesh {workdir}/offset.obj: it lies far from the "
                              "origin for its size"), warning
    assert f"`python -m core fit {workdir}/offset.obj`" in warning


def test_mesh_into_the_blend_blender_opened_keeps_its_objects(mesh_runs: dict, workdir: Path
                                                              ) -> None:
    assert_ok(mesh_runs["opened"])
    scene = describe(workdir / "mesh-opened" / "scene.blend")
    assert {"Blob", "Camera", "Empty", "Points", "ball", "ball · final"} <= set(scene["objects"])
    assert scene["cameras"] == 1


def test_demo_without_an_output_says_where_its_meshes_are(mesh_runs: dict) -> None:
    result = mesh_runs["no output"]
    assert_ok(result)
    *_, told, hint = result.stdout.splitlines()
    job = Path(told.rpartition("; job folder ")[2])
    assert job.is_relative_to(os.environ["BLENDER_USER_RESOURCES"])
    assert (job / "final.ply").is_file()
    assert hint == ("no --out: the scene is not saved, and the meshes are only in the job "
                    "folder above; pass --out DIR for scene.blend, meshes/ and "
                    "contact_sheet.png")


# name: (arguments, Blender-style? ("opened": Blender opened the .blend itself, which is
# not among the arguments), the expected message's start, exit status)
ERRORS = {
    "no object": (["--object", "Nope"], False, "error: --object Nope: no such object", 2),
    "not a mesh": (["{blend}", "--object", "Camera"], True,
                   "error: --object Camera: it is a camera, which has no surface to fit", 2),
    "an empty": (["{blend}", "--object", "Empty"], True,
                 "error: --object Empty: it is an empty, which has no surface to fit", 2),
    "file missing": (["--mesh", "{dir}/missing.obj"], False,
                     "error: --mesh {dir}/missing.obj: no such file", 2),
    "mesh is a folder": (["--mesh", "{dir}/folder.obj"], False,
                         "error: --mesh {dir}/folder.obj: is a folder, not a file", 2),
    # A mesh file is refused as `python -m core fit` refuses it, in its words (compared
    # with its own in test_mesh_files_are_refused_as_the_cli_refuses).
    "unreadable": (["--mesh", "{dir}/garbage.ply"], False,
                   "error: {dir}/garbage.ply: cannot read mesh", 2),
    "no mesh in file": (["--mesh", "{dir}/garbage.obj"], True,
                        "error: {dir}/garbage.obj: the mesh has no faces", 2),
    # Blender's importer reads NaN and infinity as 0.
    "nan vertex": (["--mesh", "{dir}/nan.obj", "--out", "{dir}/refused/nan"], False,
                   "error: {dir}/nan.obj: 1 vertex has NaN or infinite coordinates", 2),
    # Named as given: relative to the working folder.
    "inf vertex, relative path": (["--mesh", "{rel}/inf.obj"], True,
                                  "error: {rel}/inf.obj: 1 vertex has NaN or infinite "
                                  "coordinates", 2),
    # Blender's single precision would move the vertices by 0.25 (0.7% of the size); the
    # box, 0.01 across, would have no area left.
    "far from the origin": (["--mesh", "{dir}/far.obj", "--out", "{dir}/refused/far"], False,
                            "error: --mesh {dir}/far.obj: it lies far from the origin for its "
                            "size (coordinates up to 5.6e+06, 34.6 across), and Blender keeps "
                            "vertices in single precision: it would move them by up to 0.25 "
                            "(0.72% of its size); fit the file with `python -m core fit "
                            "{dir}/far.obj` (double precision) or move the mesh near the "
                            "origin", 2),
    "tiny and far from the origin": (["--mesh", "{dir}/far-box.obj"], True,
                                     "error: --mesh {dir}/far-box.obj: it lies far from the "
                                     "origin for its size", 2),
    # At the origin, but beyond what float32 holds: scaling is the way out, not a move.
    "beyond single precision": (["--mesh", "{dir}/huge.obj"], True,
                                "error: --mesh {dir}/huge.obj: its size (1.73e+39 across, "
                                "coordinates up to 5e+38) is beyond what Blender's single-"
                                "precision vertices hold (1e-30 to 3.4e+38); fit the file with "
                                "`python -m core fit {dir}/huge.obj` (double precision) or scale "
                                "the mesh", 2),
    "off mesh": (["--mesh", "{dir}/shape.off"], False,
                 "error: --mesh {dir}/shape.off: an OFF file, which Blender cannot import; fit "
                 "it with `python -m core fit {dir}/shape.off`", 2),
    "off mesh as .blend": (["{dir}/shape.off"], False,
                           "error: {dir}/shape.off: an OFF mesh file, not a .blend; fit it "
                           "with `python -m core fit {dir}/shape.off`", 2),
    "pipe as .blend": (["{dir}/pipe.blend"], False,
                       "error: {dir}/pipe.blend: is not a regular file", 2),
    "mesh as .blend": (["{dir}/garbage.obj"], False,
                       "error: {dir}/garbage.obj: a mesh file, not a .blend; fit it with "
                       "--mesh {dir}/garbage.obj", 2),
    "bad preset": (["--demo", "--preset", "nope"], False, "error: preset 'nope' not found", 2),
    # Only an earlier result is selected: it is no source.
    "nothing selected": (["{blend}"], True, "error: nothing to fit", 2),
    "no .blend, no target": ([], False, "error: nothing to fit: open a .blend", 2),
    # `blender -b scene.blend --python run_fit.py --`: the opened .blend's selection counts.
    "opened by Blender, nothing selected": ([], "opened",
                                            "error: nothing to fit: select a mesh object", 2),
    "result as object": (["{blend}", "--object", "Gone · final"], True,
                         "error: Gone · final is a result of fitting Gone", 2),
    # Checked up front: Blob is not fitted first.
    "excluded collection": (["{blend}", "--object", "Blob", "--object", "InExcluded",
                             "--out", "{dir}/refused/excluded"], True,
                            "error: --object InExcluded: not in view layer", 2),
    # Two outputs on one path: found up front, not by a save that fails after the fit.
    "save is the export folder": (["--demo", "--save", "{dir}/refused/s.blend", "--export-dir",
                                   "{dir}/refused/s.blend"], False,
                                  "error: --export-dir {dir}/refused/s.blend: is also the path "
                                  "of the scene (--save); give each output a path of its own",
                                  2),
    "out's scene is the export folder": (["--demo", "--out", "{dir}/refused/o", "--export-dir",
                                          "{dir}/refused/o/scene.blend"], False,
                                         "error: --export-dir {dir}/refused/o/scene.blend: is "
                                         "also the path of --out's scene.blend", 2),
    "export folder inside the save": (["--demo", "--save", "{dir}/refused/t.blend",
                                       "--export-dir", "{dir}/refused/t.blend/meshes"], False,
                                      "error: --export-dir {dir}/refused/t.blend/meshes: lies "
                                      "inside the path of the scene (--save)", 2),
    "render not png": (["--demo", "--render", "{dir}/refused/sheet.jpg"], False,
                       "error: --render {dir}/refused/sheet.jpg: the file name must end in "
                       ".png", 2),
    "python not on PATH": (["--demo", "--python", "no-such-python3.99"], False,
                           "error: --python no-such-python3.99: not found on PATH", 2),
    # A relative path is a path, not a name to look up on PATH: accepted, so the next check
    # (the preset) is the one that refuses.
    "python ./relative": (["--demo", "--python", "./{python}", "--preset", "nope"], False,
                          "error: preset 'nope' not found", 2),
    "python relative": (["--demo", "--python", "{python}", "--preset", "nope"], False,
                        "error: preset 'nope' not found", 2),
    "out not empty": (["--demo", "--out", "{dir}"], False, "error: --out", 2),
    # The engine's rule: the lock file a fit leaves on Windows is no content.
    "out holds a lock file": (["--demo", "--out", "{dir}/lock-only", "--preset", "nope"], False,
                              "error: preset 'nope' not found", 2),
    # Existing files are only replaced with --overwrite: here the .blend that was opened.
    "save exists": (["{blend}", "--object", "Blob", "--save", "{blend}"], True,
                    "error: --save {blend}: already exists", 2),
    "render exists": (["--demo", "--render", "{dir}/taken.png"], False,
                      "error: --render {dir}/taken.png: already exists", 2),
    "save not writable": (["--demo", "--save", "/proc/curriculum-sdf/never.blend"], False,
                          "error: --save /proc/curriculum-sdf/never.blend: cannot write in", 2),
    # Refused before any folder is made or anything is fitted (checked below).
    "resolution": (["--demo", "--resolution", "7", "--out", "{dir}/refused/resolution"], False,
                   "error: --resolution must be 8..1024 (got 7)", 2),
    "negative seed": (["--demo", "--seed", "-1", "--out", "{dir}/refused/seed"], False,
                      "error: --seed must be 0..2147483647 (got -1)", 2),
    "no steps": (["--demo", "--scale-steps", "0", "--out", "{dir}/refused/steps"], False,
                 "error: --scale-steps must be in (0, 100] (got 0.0)", 2),
    "no cuda": (["--demo", "--device", "cuda", "--out", "{dir}/refused/cuda"], False,
                "error: --device cuda: ", 2),
    "second object has no faces": (["{blend}", "--object", "Blob", "--object", "Points",
                                    "--out", "{dir}/refused/points"], True,
                                   "error: Points: the mesh has no faces", 2),
    # Blender's STL importer reads keywords in lower case only; the engine reads the file.
    "upper-case ascii stl": (["--mesh", "{dir}/upper.stl"], False,
                             "error: --mesh {dir}/upper.stl: Blender's importer read no faces "
                             "from it, though the engine reads it; fit it with `python -m core "
                             "fit {dir}/upper.stl`", 2),
    # Triangles the importer left out are told of (EXPECTED_WARNINGS), before a later refusal.
    "importer removed repeats": (["{blend}", "--mesh", "{dir}/doubled.stl", "--object", "Points",
                                  "--out", "{dir}/refused/doubled"], True,
                                 "error: Points: the mesh has no faces", 2),
    # A part doubled back to back beside another: the engine leaves it out, Blender keeps one.
    "importer kept a doubled part": (["{blend}", "--mesh", "{dir}/doubled-part.stl", "--object",
                                      "Points", "--out", "{dir}/refused/doubled-part"], True,
                                     "error: Points: the mesh has no faces", 2),
    # The worker fails (its Python refuses to fit): no .blend may appear.
    "failed fit": (["--demo", "--preset", "{dir}/micro.toml", "--python", "{dir}/broken-python",
                    "--save", "{dir}/failed/never.blend"], False,
                   "error: Suzanne: the worker stopped with exit status 1: the worker broke", 1),
}
EXPECTED_WARNINGS = {
    "importer removed repeats": ["warning: --mesh {dir}/doubled.stl: Blender's importer read 12 "
                                 "triangles where the engine reads 24 (it keeps one of the "
                                 "triangles that repeat others, either way round, which the "
                                 "engine keeps facing each way, or leaves out as a part doubled "
                                 "back to back), and the fit is of what Blender read; `python -m "
                                 "core fit {dir}/doubled.stl` reads it as the engine does"],
    "importer kept a doubled part": ["warning: --mesh {dir}/doubled-part.stl: Blender's importer "
                                     "read 24 triangles where the engine reads 12 (it keeps one "
                                     "of the triangles that repeat others, either way round, "
                                     "which the engine keeps facing each way, or leaves out as a "
                                     "part doubled back to back), and the fit is of what Blender "
                                     "read; `python -m core fit {dir}/doubled-part.stl` reads it "
                                     "as the engine does"],
}
# A "Python for training" that answers the add-on's probes but fails to fit.
BROKEN_PYTHON = f"""\
#!{sys.executable}
import os, sys
if "fit" in sys.argv:
    sys.exit("the worker broke")
os.execv({sys.executable!r}, [{sys.executable!r}, *sys.argv[1:]])
"""


def fill(text: str, workdir: Path) -> str:
    # {python}, {rel}: this Python and the work folder relative to ROOT, where the runs start.
    return text.format(blend=workdir / "scene.blend", dir=workdir,
                       python=os.path.relpath(sys.executable, ROOT),
                       rel=os.path.relpath(workdir, ROOT))


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, extra: str = "") -> None:
    """An OBJ with every coordinate to the last digit of its double (repr)."""
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    path.write_text("\n".join(lines) + "\n" + extra, encoding="utf-8")


def sphere(radius: float, center: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    from core.shapes import builtin_mesh

    mesh = builtin_mesh("builtin:sphere")  # radius 0.8
    return mesh.vertices * (radius / 0.8) + center, mesh.faces


def box(size: tuple[float, float, float], center: tuple[float, float, float]
        ) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return corners * np.asarray(size) / 2 + center, faces


# Map coordinates (UTM metres): in single precision, 0.5 apart at this northing.
FAR = (4.5e5, 5.6e6, 120.0)


@pytest.fixture(scope="module")
def scene_written(workdir: Path) -> int:
    """When the module's scene.blend was written (nanoseconds), before any run could."""
    return (workdir / "scene.blend").stat().st_mtime_ns


@pytest.fixture(scope="module")
def error_runs(workdir: Path, scene_written: int) -> dict[str, subprocess.CompletedProcess]:
    """All error cases at once: they spend their time importing bpy, not computing."""
    (workdir / "garbage.ply").write_text("not a mesh\n", encoding="utf-8")
    # Each line of it makes Blender's OBJ importer log a warning.
    (workdir / "garbage.obj").write_text("not a mesh\n" * 30, encoding="utf-8")
    (workdir / "taken.png").write_bytes(b"")
    (workdir / "folder.obj").mkdir()
    tetrahedron = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    for name, value in (("nan", "nan"), ("inf", "inf")):
        (workdir / f"{name}.obj").write_text(tetrahedron.replace("v 0 0 0", f"v {value} 0 0"),
                                             encoding="utf-8")
    write_obj(workdir / "far.obj", *sphere(10.0, FAR))
    write_obj(workdir / "far-box.obj", *box((0.01, 0.01, 0.01), FAR))
    write_obj(workdir / "huge.obj", *box((1e39, 1e39, 1e39), (0.0, 0.0, 0.0)))
    (workdir / "shape.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    cube = trimesh.creation.box()
    (workdir / "upper.stl").write_text(cube.export(file_type="stl_ascii").upper())
    # Back to back with a copy of itself: the engine reads both, Blender's importer one.
    turned = cube.copy()
    turned.invert()
    trimesh.util.concatenate([cube, turned]).export(workdir / "doubled.stl")
    beside = trimesh.creation.box(extents=(3, 3, 3))
    beside.apply_translation((4, 0, 0))
    trimesh.util.concatenate([beside, cube, turned]).export(workdir / "doubled-part.stl")
    os.mkfifo(workdir / "pipe.blend")
    (workdir / "lock-only").mkdir()
    (workdir / "lock-only" / LOCK_NAME).write_bytes(b"")
    broken = workdir / "broken-python"
    broken.write_text(BROKEN_PYTHON, encoding="utf-8")
    broken.chmod(0o755)
    argvs = {}
    for name, (args, blender, _, _) in ERRORS.items():
        args = [fill(a, workdir) for a in args]
        if blender == "opened":
            argvs[name] = blender_style(*args, opened=workdir / "scene.blend")
        else:
            argvs[name] = blender_style(*args) if blender else [str(SCRIPT), *args]
    return run_at_once(argvs)


@pytest.mark.parametrize("case", list(ERRORS))
def test_errors_are_one_line(case: str, error_runs: dict, workdir: Path,
                             scene_written: int) -> None:
    if case == "no cuda":
        import torch

        if torch.cuda.is_available():
            pytest.skip("this torch has CUDA")
    if case == "save not writable" and not Path("/proc").is_dir():
        pytest.skip("no /proc: no folder that nobody can write to")
    result = error_runs[case]
    _, _, message, status = ERRORS[case]
    assert result.returncode == status, result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and errors[0].startswith(fill(message, workdir)), result.stderr
    if case != "failed fit":
        # Nothing else: no importer warnings, no echo of Blender's reports, no stage line
        # (Blender's own "Read blend:" when a .blend is opened is all there may be).
        other = [line for line in (result.stdout + result.stderr).splitlines()
                 if line.strip() and line != errors[0] and "Read blend:" not in line]
        assert other == [fill(w, workdir) for w in EXPECTED_WARNINGS.get(case, [])], other
    if case == "failed fit":
        assert not (workdir / "failed" / "never.blend").exists()
        assert not [p for p in (workdir / "failed").glob("*") if p.suffix == ".blend"]
    assert not (workdir / "refused").exists()  # no output folder for a refused run
    assert (workdir / "scene.blend").stat().st_mtime_ns == scene_written


@pytest.mark.parametrize("case", ["unreadable", "no mesh in file", "nan vertex",
                                  "inf vertex, relative path"])
def test_mesh_files_are_refused_as_the_cli_refuses(case: str, error_runs: dict, workdir: Path,
                                                   tmp_path: Path) -> None:
    args = [fill(a, workdir) for a in ERRORS[case][0]]
    cli = python("-m", "core", "fit", args[args.index("--mesh") + 1], "--out", tmp_path / "out")
    assert cli.returncode == error_runs[case].returncode == 2
    assert error_runs[case].stderr.splitlines()[-1] == cli.stderr.splitlines()[-1]


def test_job_folders_are_unique_per_object(addon, tmp_path: Path, monkeypatch) -> None:
    from types import SimpleNamespace

    import run_fit

    # A Session sets the add-on's wording for run_fit; the tests after this one in this
    # process are the add-on's own, and get theirs back.
    for module, name in ((addon.addon.deps, "python_option"), (addon.addon.deps, "threads_option"),
                         (addon.addon.operators, "steps_scale_option")):
        monkeypatch.setattr(module, name, getattr(module, name))
    session = run_fit.Session(addon.__name__)
    names = ("Cube.001", "Cube:001", "Cube_001", "cube_001", "Cube", "Ünïcødé/slash.dots.v2",
             "ünïcødé/slash.dots.v2", "..", "CON", "aux.1", "é" * 200)
    folders = run_fit.job_folders(session, [SimpleNamespace(name=n) for n in names], tmp_path)
    assert len({f.name.casefold() for f in folders}) == len(names)
    assert [f.name for f in folders[5:10]] == [
        "Ünïcødé_slash.dots.v2", "ünïcødé_slash.dots.v2_2", "object", "CON_", "aux.1_"]
    assert all(len(f.name.encode()) <= 100 for f in folders)
    for folder in folders:
        folder.mkdir()  # every one is a single, valid folder name
    assert run_fit.job_folders(session, [SimpleNamespace(name="Cube")], tmp_path) == [tmp_path]


# --- Ctrl+C -----------------------------------------------------------------------------


def interrupted_run(out: Path, when: str, slow_preset: Path,
                    how: signal.Signals = signal.SIGINT) -> subprocess.CompletedProcess:
    """run_fit --demo, stopped once a stdout line starts with ``when``: SIGINT as
    `timeout -s INT` sends it (the process group, then the process itself), SIGTERM as
    `kill PID` or a render farm does (the process only)."""
    process = subprocess.Popen(
        [sys.executable, SCRIPT, "--demo", "--preset", slow_preset, "--out", out], cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy(),
        start_new_session=True)
    seen = []
    for line in process.stdout:
        seen.append(line)
        if line.startswith(when):
            if how == signal.SIGINT:
                os.killpg(process.pid, signal.SIGINT)
            os.kill(process.pid, how)
            break
    stdout, stderr = process.communicate(timeout=TIMEOUT)
    # The worker went with it: nothing is left in the process group.
    with pytest.raises(ProcessLookupError):
        os.killpg(process.pid, 0)
    return subprocess.CompletedProcess(process.args, process.returncode,
                                       "".join(seen) + stdout, stderr)


STOPS = pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGTERM], ids=["int", "term"])


@STOPS
def test_ctrl_c_mid_fit_keeps_a_cancelled_job_folder(workdir: Path, slow_preset: Path,
                                                     how: signal.Signals) -> None:
    out = workdir / f"interrupted-{how.name}"
    result = interrupted_run(out, "stage 1/", slow_preset, how)
    assert result.returncode == 130, result.stdout + result.stderr
    assert result.stderr.splitlines() == ["cancelled"], result.stderr
    assert "Traceback" not in result.stdout
    # No .blend, no contact sheet; the job folder as `python -m core fit` leaves it.
    assert [p.name for p in out.iterdir()] == ["meshes"]
    report = json.loads((out / "meshes" / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "cancelled" and len(report["stages"]) == 1
    assert (out / "meshes" / "stage_1.ply").is_file() and not temporaries(out)


@STOPS
def test_ctrl_c_before_training_leaves_no_folder(workdir: Path, slow_preset: Path,
                                                 how: signal.Signals) -> None:
    out = workdir / f"interrupted-early-{how.name}"
    # The worker is only starting (importing torch): it has not written anything yet.
    result = interrupted_run(out, "Suzanne: fitting", slow_preset, how)
    assert result.returncode == 130, result.stdout + result.stderr
    assert result.stderr.splitlines() == ["cancelled"], result.stderr
    assert not out.exists()


def descendants(pid: int) -> list[int]:
    """The processes ``pid`` started, and theirs (Linux: /proc)."""
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in map(int, (task / "children").read_text().split()):
            found += [child, *descendants(child)]
    return found


def worker_of(pid: int) -> int:
    """The `python -m core fit` worker that the run_fit process ``pid`` started."""
    for child in descendants(pid):
        argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
        if argv[1:4] == [b"-m", b"core", b"fit"]:
            return child
    raise AssertionError(f"no worker under process {pid}")


def demo_at_first_stage(out: Path, preset: Path) -> subprocess.Popen:
    """``run_fit.py --demo`` into ``out``, read up to its first stage's line: its worker is
    training the second stage now."""
    process = subprocess.Popen(
        [sys.executable, SCRIPT, "--demo", "--preset", preset, "--out", out], cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    for line in process.stdout:
        if line.startswith("stage 1/"):
            return process
    raise AssertionError(f"run_fit ended before its first stage: {process.communicate()}")


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux's /proc")
def test_a_killed_worker_leaves_a_failed_report(workdir: Path, slow_preset: Path) -> None:
    from core.fileutil import fit_status

    # kill -9 of the worker, as the out-of-memory killer does it: it writes nothing more.
    out = workdir / "worker-killed"
    process = demo_at_first_stage(out, slow_preset)
    os.kill(worker_of(process.pid), signal.SIGKILL)
    stdout, stderr = process.communicate(timeout=TIMEOUT)
    assert process.returncode == 1, stdout + stderr
    assert stderr.splitlines()[-1].startswith(
        "error: Suzanne: the worker was killed (signal 9)"), stderr
    # A farm reading report.json sees the end, not a fit still running.
    report = json.loads((out / "meshes" / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "failed" == fit_status(out / "meshes")
    assert report["error"].startswith("the worker was killed (signal 9)")
    assert len(report["stages"]) == 1 and (out / "meshes" / "stage_1.ply").is_file()
    assert [p.name for p in out.iterdir()] == ["meshes"]  # no scene, no contact sheet


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux's /proc")
def test_a_worker_killed_before_its_first_report_leaves_a_failed_one(workdir: Path,
                                                                     slow_preset: Path) -> None:
    # Killed while it starts (imports, sampling): before, the folder kept its input and log
    # and no report.json, so a farm polling it saw nothing at all.
    out = workdir / "killed-early"
    process = subprocess.Popen(
        [sys.executable, SCRIPT, "--demo", "--preset", slow_preset, "--out", out], cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    deadline = time.monotonic() + TIMEOUT
    while not (out / "meshes" / "worker.log").exists():
        assert time.monotonic() < deadline and process.poll() is None
        time.sleep(0.02)
    os.kill(worker_of(process.pid), signal.SIGKILL)
    stdout, stderr = process.communicate(timeout=TIMEOUT)
    assert process.returncode == 1, stdout + stderr
    report = json.loads((out / "meshes" / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "failed"
    assert report["error"].startswith("the worker was killed (signal 9)")


def test_a_fit_without_a_final_surface_fails_and_saves_nothing(workdir: Path) -> None:
    from core.ply import write_ply

    # A 2 x 2 x 0.004 box: no surface at 8³, as `python -m core fit` reports it.
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-0.002, 0.002)])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    write_ply(workdir / "thin.ply", corners.astype(float), faces)
    out = workdir / "thin-out"
    result = python(SCRIPT, "--mesh", workdir / "thin.ply", "--preset", workdir / "micro.toml",
                    "--resolution", "8", "--out", out)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and errors[0].startswith(
        "error: thin: the fitted field has no surface at 8³"), result.stderr
    assert "--resolution" in errors[0] and str(out / "meshes") in errors[0]
    # No scene, no contact sheet; the job folder keeps the model and the report.
    assert [p.name for p in out.iterdir()] == ["meshes"]
    assert (out / "meshes" / "model.pt").is_file() and not (out / "meshes" / "final.ply").exists()


def test_outputs_that_cannot_be_written_after_the_fit_fail_the_run(workdir: Path) -> None:
    import resource

    # 150 KB per file: every file of the fit fits, the .blend (~270 KB) and the contact
    # sheet (~600 KB) do not, and Blender reports no error for a file cut short.
    out = workdir / "write-fails"
    outputs = {"save": (out / "scene.blend", "file"), "render": (out / "sheet.png", "image")}
    runs = {option: subprocess.Popen(
        [sys.executable, SCRIPT, "--demo", "--preset", workdir / "micro.toml", "--resolution",
         "16", "--export-dir", out / option, f"--{option}", path],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=os.environ.copy(), preexec_fn=with_limits({resource.RLIMIT_FSIZE: 150_000}))
        for option, (path, _) in outputs.items()}
    for option, process in runs.items():
        stdout, stderr = process.communicate(timeout=TIMEOUT)
        # The checks before the fit passed: a failed run (1), not a mistake (2).
        assert process.returncode == 1, stdout + stderr
        path, what = outputs[option]
        # Mostly Blender reports success for the file cut short, and the read-back catches
        # it; now and then its last write fails outright and Blender says so itself.
        assert stderr.splitlines()[-1] in (
            f"error: --{option} {path}: cannot write it (the {what} came out cut short; is "
            "the disk full?)", f"error: --{option} {path}: cannot write it (File too large)")
        assert "Traceback" not in stdout + stderr
        assert (out / option / "final.ply").is_file()  # the fit itself is kept
    assert sorted(p.name for p in out.iterdir()) == ["render", "save"]  # nothing cut short


def test_a_folder_another_fit_holds_is_refused_by_its_option(workdir: Path) -> None:
    from core.fileutil import hold_folder

    # Another run's fit writes there (a farm retrying a task that still runs).
    export = workdir / "held-export"
    export.mkdir()
    (workdir / "held-out" / "meshes").mkdir(parents=True)
    runs = {}
    with hold_folder(export), hold_folder(workdir / "held-out" / "meshes"):
        for option, folder, extra in (("--export-dir", export, []),
                                      ("--out", workdir / "held-out", ["--overwrite"])):
            runs[option] = subprocess.Popen(
                [sys.executable, SCRIPT, "--demo", "--preset", workdir / "micro.toml",
                 option, folder, *extra], cwd=ROOT, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True, env=os.environ.copy())
        done = {option: (p.communicate(timeout=TIMEOUT), p.returncode)
                for option, p in runs.items()}
    for option, ((stdout, stderr), status) in done.items():
        # Nothing ran and nothing was written: a mistake found before any fit (2).
        assert status == 2, stdout + stderr
        assert stderr.splitlines()[-1].endswith(
            f"another fit is writing to this folder; wait for it or choose another {option}")
    assert not list(export.iterdir())
    assert [p.name for p in (workdir / "held-out").iterdir()] == ["meshes"]
    assert not list((workdir / "held-out" / "meshes").iterdir())


@pytest.mark.parametrize("delay", [0.3, 0.5])
def test_sigterm_while_blender_starts_is_a_clean_cancel(workdir: Path, slow_preset: Path,
                                                         delay: float) -> None:
    # A farm's timeout may land while `import bpy` runs Blender's start-up Python, where an
    # interrupt printed screens of tracebacks or crashed it (exit 139).
    process = subprocess.Popen(
        [sys.executable, SCRIPT, "--demo", "--preset", slow_preset, "--out",
         workdir / f"early-{delay}"], cwd=ROOT, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    try:
        process.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=TIMEOUT)
    # -SIGTERM only where the signal came before run_fit's own handler (Python still starting).
    assert process.returncode in (130, -signal.SIGTERM), stdout + stderr
    assert "Traceback" not in stdout + stderr
    assert process.returncode == -signal.SIGTERM or stderr.splitlines()[-1] == "cancelled"


TWO_SCENES = """\
import sys, bpy, bmesh
bpy.ops.wm.read_homefile(use_empty=True)
bpy.context.scene.name = "Main"
props = bpy.data.scenes.new("Props")
mesh = bpy.data.meshes.new("Vase")
bm = bmesh.new()
bmesh.ops.create_cube(bm, size=1.0)
bm.to_mesh(mesh)
vase = bpy.data.objects.new("Vase", mesh)
props.collection.objects.link(vase)
vase.select_set(True, view_layer=props.view_layers[0])
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""


def test_an_object_only_in_another_scene_is_refused_naming_that_scene(tmp_path: Path) -> None:
    blend = tmp_path / "shot.blend"
    made = python("-c", TWO_SCENES, blend)
    assert made.returncode == 0, made.stderr
    result = python(SCRIPT, blend, "--object", "Vase", "--out", tmp_path / "out")
    assert result.returncode == 2
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert errors == ["error: --object Vase: not in view layer 'ViewLayer' of scene 'Main'; it "
                      "is in scene 'Props': pass --scene Props to fit it there"], result.stderr
    assert not (tmp_path / "out").exists()

    result = python(SCRIPT, blend, "--scene", "Prop s", "--out", tmp_path / "out")
    assert result.returncode == 2
    assert result.stderr.splitlines()[-1] == ("error: --scene Prop s: no such scene (there are: "
                                              "Main, Props)"), result.stderr
    assert not (tmp_path / "out").exists()


def test_scene_option_fits_what_is_selected_there_and_saves_it_active(
        tmp_path: Path, workdir: Path) -> None:
    # A farm's .blend opened by Blender itself, as `blender -b shot.blend --python run_fit.py
    # -- --scene Props`: the selection of the Props scene's view layer is what is fitted.
    blend = tmp_path / "shot.blend"
    made = python("-c", TWO_SCENES, blend)
    assert made.returncode == 0, made.stderr
    result = python(*blender_style("--scene", "Props", "--preset", workdir / "micro.toml",
                                   "--out", tmp_path / "out", opened=blend))
    assert_ok(result)
    assert "Vase: 3 stage objects + final" in result.stdout
    saved = describe(tmp_path / "out" / "scene.blend")
    assert saved["scene"] == "Props"
    assert saved["in_scene"] == {"Main": [], "Props": [
        "Vase", "Vase · final", *(f"Vase · stage {n}" for n in range(1, STAGES + 1))]}
    assert describe(blend)["scene"] == "Main"  # the .blend opened is left as it was
