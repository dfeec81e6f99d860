"""Faults, bad input and hostile files in Blender: real bpy, real worker processes.

Blender must stay up and consistent whatever the worker or the user does: stages already
imported stay, the user is told in one line, and no temporary file or process outlives
the job. Limits that make a worker fail (memory, file size) are set by a wrapper that the
add-on's "Python for training" preference points to, so only the worker has them.
"""

from __future__ import annotations

import json
import os
import random
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from .addon_helpers import (
    UserErrorType,
    activate,
    mesh_object,
    progress,
    result,
    set_training_python,
    source_vertices,
    tick_until,
)
from .conftest import tiny_schedule_toml
from .helpers import (
    SHELL_MARKER,
    SHELL_NAME,
    awkward_mesh,
    inside_is_negative,
    live_children,
    plant_malicious_pickle,
    temporaries,
)

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def start(addon, obj, preset: Path, folder: Path | str = ""):
    """An interactive fit as the Fit button starts it; the test then ticks like Blender."""
    return addon.addon.jobs.start(addon.addon.operators.start_fit(
        bpy.context, obj, preset=str(preset), output_dir=str(folder)))


def job_folders(addon) -> set[Path]:
    return set(addon.addon.deps.user_folder("jobs").iterdir())


def assert_nothing_left(folder: Path) -> None:
    """No worker still running and no temporary file in its folder."""
    assert not live_children()
    assert not temporaries(folder)


# --- bad and awkward objects -----------------------------------------------------------

TETRA = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)]


@pytest.mark.parametrize("vertices, faces, edges, message", [
    ([(0, 0, 0), (1, 0, 0), (float("nan"), 1, 0), (0, 0, 1)], TETRA, (), "NaN or infinite"),
    ([(0, 0, 0), (1, 0, 0), (0, float("inf"), 0), (0, 0, 1)], TETRA, (), "NaN or infinite"),
    ([(0.5, 0.5, 0.5)] * 4, TETRA, (), "one point"),
    ([(0, 0, 0), (1, 0, 0), (1.3, 1, 0), (0.5, 1.6, 0), (-0.3, 1, 0)], [(0, 1, 2, 3, 4)], (),
     "flat"),
    ([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], (), "no faces"),
    ([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)], [(0, 1, 2)], [(2, 3)], "flat"),
], ids=["nan", "infinite", "one point", "flat polygon", "only points", "face and loose edge"])
def test_bad_objects_are_refused_in_one_line_leaving_nothing(addon, blank_scene, vertices,
                                                             faces, edges, message):
    mesh_object("Thing", vertices, faces, edges)
    folders, objects = job_folders(addon), set(bpy.data.objects)
    with pytest.raises(RuntimeError, match=message) as error:
        bpy.ops.object.curriculum_sdf_fit(preset="preview")
    assert "\n" not in str(error.value).strip() and "Traceback" not in str(error.value)
    assert set(bpy.data.objects) == objects and not bpy.data.collections
    assert job_folders(addon) == folders  # its fresh job folder went again
    assert not addon.addon.jobs.running() and not live_children()


def test_awkward_object_with_negative_scale_fits(addon, blank_scene, tiny_preset, tmp_path):
    # Self-intersecting, non-manifold, partly flipped, zero-area faces, mirrored in X.
    obj = mesh_object("Awkward", *awkward_mesh())
    obj.scale = (-1.5, 1.0, 0.5)
    obj.location = (3.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    before = source_vertices(obj)
    out = tmp_path / "job"
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), output_dir=str(out),
                                             device="CPU") == {"FINISHED"}
    final = result("Awkward · final")
    # The mesh is in the source's local frame, placed with the source's (mirrored) matrix.
    vertices = np.array([v.co for v in final.data.vertices])
    faces = np.array([p.vertices[:] for p in final.data.polygons])
    assert inside_is_negative(vertices, faces)
    assert np.allclose(np.array(final.matrix_world), np.array(obj.matrix_world), atol=1e-6)
    assert np.array_equal(source_vertices(obj), before)
    assert_nothing_left(out)


def test_shell_characters_in_names_and_folders_are_only_data(addon, blank_scene, tiny_preset,
                                                             tmp_path):
    SHELL_MARKER.unlink(missing_ok=True)
    mesh = bpy.data.meshes.new("m")
    import bmesh

    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=2, radius=1.0)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(SHELL_NAME, mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    assert obj.name == SHELL_NAME  # Blender kept every character
    out = tmp_path / SHELL_NAME / "job"  # its slashes make it nested folders
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), output_dir=str(out),
                                             device="CPU") == {"FINISHED"}
    final = result(f"{SHELL_NAME} · final")
    assert final["curriculum_sdf_source"] == SHELL_NAME and len(final.data.polygons) > 50
    assert Path(final["curriculum_sdf_model"]) == out / "model.pt"
    assert not SHELL_MARKER.exists()
    assert_nothing_left(out)


# --- faults during a fit ---------------------------------------------------------------


def test_worker_killed_after_a_stage_keeps_that_stage(addon, suzanne, slow_preset, tmp_path):
    rng = random.Random(7)
    out = tmp_path / "job"
    job = start(addon, suzanne, slow_preset, out)
    tick_until(addon, lambda: result("Suzanne · stage 1") is not None)
    time.sleep(rng.uniform(0.0, 0.5))  # anywhere in stage 2
    # What a kill in the middle of writing a mesh leaves (core.fileutil's naming).
    (out / ".stage_2.ply.k1ll3d.tmp").write_bytes(b"ply\nformat binary_lit")
    job.process.send_signal(signal.SIGKILL)
    tick_until(addon, lambda: not progress("Suzanne").running, timeout=10)
    assert progress("Suzanne").status == "Failed" and "killed" in progress("Suzanne").error
    assert len(result("Suzanne · stage 1").data.polygons) > 100
    assert result("Suzanne · final") is None
    assert_nothing_left(out)


def test_ctrl_c_reaching_the_worker_is_a_cancel_not_a_failure(addon, suzanne, slow_preset,
                                                               tmp_path):
    # Ctrl+C at a terminal signals the whole process group, so the worker gets it too. The
    # worker starts as it would from a terminal: a suite run in the background of a script
    # (`./dev test &`) ignores SIGINT, as POSIX asks of background commands, and a worker
    # started from it would ignore this one and train on.
    out = tmp_path / "job"
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        job = start(addon, suzanne, slow_preset, out)
    finally:
        signal.signal(signal.SIGINT, previous)
    tick_until(addon, lambda: result("Suzanne · stage 1") is not None)
    job.process.send_signal(signal.SIGINT)
    # A cancel unwinds (report, temporaries) in 2-4 s, loaded or not.
    tick_until(addon, lambda: not progress("Suzanne").running, timeout=30)
    assert progress("Suzanne").status == "Cancelled" and not progress("Suzanne").error
    assert result("Suzanne · stage 1") is not None and result("Suzanne · final") is None
    assert json.loads((out / "report.json").read_text())["status"] == "cancelled"
    assert_nothing_left(out)


def test_sigterm_reaching_a_starting_worker_is_a_cancel(addon, suzanne, slow_preset,
                                                        tmp_path):
    # A farm or a shutdown stops the process group: the worker may get SIGTERM before its
    # Python can turn it into a clean cancel, and dies of it.
    job = start(addon, suzanne, slow_preset, tmp_path / "job")
    job.process.send_signal(signal.SIGTERM)
    tick_until(addon, lambda: not progress("Suzanne").running, timeout=30)
    # Died of it (the usual case), or its handler, if installed first, made it a cancel.
    assert job.process.returncode in (-signal.SIGTERM, 130)
    assert progress("Suzanne").status == "Cancelled" and not progress("Suzanne").error
    assert_nothing_left(tmp_path / "job")


@pytest.fixture
def limited_python(addon, tmp_path):
    """Make a "Python for training" that runs this Python under given rlimits."""
    def make(**limits: int) -> Path:
        wrapper = tmp_path / "limited-python"
        wrapper.write_text(
            f"#!{sys.executable}\n"
            "import os, resource, sys\n"
            f"for name, value in {limits!r}.items():\n"
            "    resource.setrlimit(getattr(resource, name), (value, value))\n"
            f"os.execv({sys.executable!r}, [{sys.executable!r}, *sys.argv[1:]])\n")
        wrapper.chmod(0o755)
        return wrapper

    yield make
    set_training_python(addon, "")


@pytest.mark.parametrize("limit, preset_changes, message", [
    # 4 M points through 512-wide layers: gigabytes per activation, over 6 GiB.
    ({"RLIMIT_AS": 6 << 30}, {"width = 32": "width = 512", "batch = 2048": "batch = 4194304"},
     "out of memory"),
    # A full disk, as a file-size limit: report.json fits, a stage mesh does not.
    ({"RLIMIT_FSIZE": 16 << 10}, {}, "stage_1.ply: File too large"),
], ids=["out of memory", "disk full"])
def test_worker_out_of_memory_or_disk_is_one_line(addon, suzanne, tmp_path, limited_python,
                                                  limit, preset_changes, message):
    text = tiny_schedule_toml()
    for old, new in preset_changes.items():
        text = text.replace(old, new)
    preset = tmp_path / "preset.toml"
    preset.write_text(text)
    set_training_python(addon, str(limited_python(**limit)))
    out = tmp_path / "job"
    with pytest.raises(RuntimeError, match=message) as error:
        bpy.ops.object.curriculum_sdf_fit(preset=str(preset), output_dir=str(out), device="CPU")
    assert "\n" not in str(error.value).strip()
    assert progress("Suzanne").status == "Failed"
    assert not [o for o in bpy.data.objects if o.get("curriculum_sdf_source")]
    assert json.loads((out / "report.json").read_text())["status"] == "failed"
    assert_nothing_left(out)


@pytest.fixture
def python_without_the_engine(addon, tmp_path):
    """A "Python for training" that passes the check of the Python (a real one answers it)
    but runs no worker, exiting 0: a wrapper script that lost its arguments, say."""
    wrapper = tmp_path / "python-without-the-engine"
    wrapper.write_text(
        f"#!{sys.executable}\n"
        "import os, sys\n"
        "if sys.argv[1:3] == ['-m', 'core']:\n"
        "    sys.exit(0)\n"
        f"os.execv({sys.executable!r}, [{sys.executable!r}, *sys.argv[1:]])\n")
    wrapper.chmod(0o755)
    yield wrapper
    set_training_python(addon, "")


NO_RESULT = "ended .exit status 0. without reporting a result; its log: .*"


def test_a_worker_that_exits_0_without_an_end_is_a_failure_naming_its_log(
        addon, suzanne, tiny_preset, python_without_the_engine):
    set_training_python(addon, str(python_without_the_engine))
    before = job_folders(addon)
    with pytest.raises(RuntimeError, match=NO_RESULT + "worker.log"):
        bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU")
    assert progress("Suzanne").status == "Failed"
    assert not [o for o in bpy.data.objects if o.get("curriculum_sdf_source")]
    kept = job_folders(addon) - before  # with the log the error names
    assert len(kept) == 1 and (kept.pop() / "worker.log").is_file()


def test_a_reextract_worker_that_exits_0_is_a_failure_despite_an_earlier_mesh(
        addon, suzanne, tiny_preset, tmp_path, python_without_the_engine):
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU",
                                             output_dir=str(tmp_path / "job")) == {"FINISHED"}
    final = addon.addon.results.final_object("Suzanne")
    activate(final)
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=16) == {"FINISHED"}
    faces = len(final.data.polygons)
    assert (tmp_path / "job" / "final_16.ply").is_file()  # left there: no sign of the next
    set_training_python(addon, str(python_without_the_engine))
    with pytest.raises(RuntimeError, match=NO_RESULT + "extract"):
        bpy.ops.object.curriculum_sdf_reextract(resolution=16)
    assert progress("Suzanne").status == "Failed"
    assert len(final.data.polygons) == faces


def test_undo_mid_fit_keeps_imported_stages(addon, suzanne, tiny_preset, tmp_path):
    bpy.ops.ed.undo_push(message="before the fit")
    job = start(addon, suzanne, tiny_preset, tmp_path / "job")
    tick_until(addon, lambda: result("Suzanne · stage 1") is not None)
    # The user moves something and undoes it while the fit goes on.
    bpy.data.objects["Suzanne"].location.x += 5.0
    bpy.ops.ed.undo_push(message="move")
    bpy.ops.ed.undo()
    assert bpy.data.objects["Suzanne"].location.x == pytest.approx(1.0)
    # The undo loaded a state from before the stage arrived: the running fit put it back.
    assert result("Suzanne · stage 1") is not None
    tick_until(addon, lambda: not progress("Suzanne").running)
    assert job.error == "" and progress("Suzanne").status == "Finished"
    collection = bpy.data.collections["Curriculum SDF: Suzanne"]
    assert sorted(o.name for o in collection.objects) == [
        "Suzanne · final", "Suzanne · stage 1", "Suzanne · stage 2"]
    assert collection.name in bpy.context.scene.collection.children
    assert_nothing_left(tmp_path / "job")


def test_deleting_source_and_results_mid_fit(addon, suzanne, tiny_preset, tmp_path):
    start(addon, suzanne, tiny_preset, tmp_path / "job")
    tick_until(addon, lambda: result("Suzanne · stage 1") is not None)
    bpy.data.objects.remove(result("Suzanne · stage 1"))
    bpy.data.collections.remove(bpy.data.collections["Curriculum SDF: Suzanne"])
    bpy.data.objects.remove(bpy.data.objects["Suzanne"])
    tick_until(addon, lambda: not progress("Suzanne").running)
    assert progress("Suzanne").status == "Finished"
    # Later stages come back in a new collection, linked to the scene again.
    collection = bpy.data.collections["Curriculum SDF: Suzanne"]
    assert sorted(o.name for o in collection.objects) == ["Suzanne · final", "Suzanne · stage 2"]
    assert collection.name in bpy.context.scene.collection.children
    assert_nothing_left(tmp_path / "job")


def test_opening_another_file_mid_fit_stops_it_cleanly(addon, suzanne, slow_preset, tmp_path):
    out = tmp_path / "job"
    job = start(addon, suzanne, slow_preset, out)
    tick_until(addon, lambda: result("Suzanne · stage 1") is not None)
    bpy.ops.wm.read_homefile(use_empty=True)
    assert job.process.poll() is not None and not addon.addon.jobs.running()
    assert not [o for o in bpy.data.objects if o.get("curriculum_sdf_source")]
    assert json.loads((out / "report.json").read_text())["status"] == "cancelled"
    assert (out / "stage_1.ply").is_file()  # what was done is kept on disk
    assert_nothing_left(out)


def test_pressing_fit_twice_starts_one_worker(addon, suzanne, slow_preset):
    job = start(addon, suzanne, slow_preset)
    folders = job_folders(addon)
    with pytest.raises(RuntimeError, match="already fitting"):
        bpy.ops.object.curriculum_sdf_fit(preset=str(slow_preset))
    assert live_children() == [job.process.pid] and job_folders(addon) == folders
    steps = progress("Suzanne").done_steps
    tick_until(addon, lambda: progress("Suzanne").done_steps > steps)  # the first goes on
    job.cancel()
    addon.addon.jobs.tick()
    assert progress("Suzanne").status == "Cancelled"
    assert_nothing_left(job.log_path.parent)


# --- files from elsewhere are data -----------------------------------------------------


def test_reextract_of_a_malicious_model_runs_nothing(addon, blank_scene, tmp_path):
    # What a .blend from elsewhere could carry: a "final" result pointing at a crafted file.
    marker = tmp_path / "ran"
    model = plant_malicious_pickle(tmp_path / "model.pt", marker)
    final = mesh_object("Thing · final", [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)], TETRA)
    final["curriculum_sdf_source"], final["curriculum_sdf_final"] = "Thing", True
    final["curriculum_sdf_model"] = str(model)
    with pytest.raises(RuntimeError, match="refused") as error:
        bpy.ops.object.curriculum_sdf_reextract(resolution=16)
    assert "\n" not in str(error.value).strip()
    assert not marker.exists()
    assert len(final.data.vertices) == 4 and "resolution" not in final
    assert_nothing_left(tmp_path)


def test_user_presets_are_parsed_never_run(addon, suzanne, tmp_path):
    marker = tmp_path / "ran"
    folder = addon.addon.presets.user_dir()
    planted = [folder / "evil.toml", folder / "shell.toml"]
    planted[0].write_text(f"import os\nos.system('touch {marker}')\n")
    planted[1].write_text(f'description = "$(touch {marker})"\n[[stages]]\nsteps = 1\n'
                          "layers = 8\n")
    try:
        listed = {p["name"]: p["description"] for p in addon.addon.presets.available()}
        assert listed["evil"].startswith("(invalid:") and "not valid TOML" in listed["evil"]
        assert listed["shell"] == f"$(touch {marker})"
        assert "evil" in [item[0] for item in addon.addon.presets.enum_items()]
        with pytest.raises(RuntimeError, match="not valid TOML"):
            bpy.ops.object.curriculum_sdf_fit(preset="evil")
        assert not marker.exists() and not live_children()
    finally:
        for path in planted:
            path.unlink()


def test_a_worker_refusing_the_mesh_names_the_object_not_its_input_file(addon, blank_scene,
                                                                       tiny_preset, tmp_path):
    # Every face of a tetrahedron twice, back to back: it encloses no volume, which only
    # the worker's sampling can tell.
    faces = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    mesh_object("Doubled", [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)],
                faces + [tuple(reversed(f)) for f in faces])
    with pytest.raises(RuntimeError):
        bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU",
                                          output_dir=str(tmp_path / "job"))
    error = progress("Doubled").error
    assert error.startswith("Doubled: the mesh encloses no volume"), error
    assert "input.ply" not in error
    # The panel's own job folder goes with a fit nothing came of (a chosen one stays).
    assert (tmp_path / "job" / "input.ply").exists()
    before = job_folders(addon)
    with pytest.raises(RuntimeError):
        bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU")
    assert progress("Doubled").error == error
    assert job_folders(addon) == before


def test_an_output_folder_the_system_refuses_is_one_line(addon, tmp_path):
    # An over-long name made is_dir() raise inside the busy check: a traceback in Blender.
    with pytest.raises(UserErrorType(addon), match="cannot read it .File name too long"):
        addon.addon.operators.check_output_folder(tmp_path / ("x" * 300), overwrite=False)


def test_a_worker_failure_is_told_as_the_user_needs_it(addon, tmp_path):
    jobs = addon.addon.jobs

    def job(name: str, code: str, log: Path):
        return jobs.Job(name, [sys.executable, "-c", code], cwd=tmp_path, env=dict(os.environ),
                        log_path=log, on_line=lambda line: None, on_exit=lambda job: None)

    # The command line's one-line refusal (exit 2) is the message, without process details.
    code = "import sys; print('error: x/model.pt: not a model', file=sys.stderr); sys.exit(2)"
    assert job("user", code, tmp_path / "user.log").run().error == "x/model.pt: not a model"
    # A log that cannot be written (a read-only share) is the folder's fault, not the Python's.
    with pytest.raises(UserErrorType(addon), match="gone: cannot write here"):
        job("no log", "pass", tmp_path / "gone" / "extract_64.log")
