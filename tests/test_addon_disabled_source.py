"""A source disabled in viewports (its monitor icon, a collection's, or an excluded collection):
Blender's depsgraph evaluates nothing of it, neither its shape nor its placement (the
identity, in a file just opened), so every route refuses it in one line before anything is
made; a hidden object (H) is evaluated and still fitted where it is."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from .addon_helpers import UserErrorType, activate, fitted, monkey, tetra
from .conftest import tiny_schedule_toml
from .test_run_fit import SCRIPT, assert_ok, describe, python, run_at_once

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender

WHY = "so Blender does not evaluate its placement or shape"
OWN_ICON = (f"is disabled in viewports, {WHY}; enable it (its monitor icon in the Outliner, "
            "or Object Properties > Visibility) to fit it")


def collection_icon(name: str) -> str:
    return (f"is in collection '{name}', disabled in viewports, {WHY}; enable its monitor "
            "icon (Outliner > Filter > Restriction Toggles) to fit it")


def collection(name: str, parent=None) -> bpy.types.Collection:
    made = bpy.data.collections.new(name)
    (parent or bpy.context.scene.collection).children.link(made)
    return made


def poll_refusal(obj) -> str:
    """What a script's Fit of ``obj`` is told: the poll's reason, which Blender cuts at about
    200 characters."""
    activate(obj)
    assert not bpy.ops.object.curriculum_sdf_fit.poll()  # the button is disabled, saying it
    with pytest.raises(RuntimeError) as error:
        bpy.ops.object.curriculum_sdf_fit()
    return str(error.value)


def refused(addon, obj, **options) -> str:
    """check_fit's refusal of ``obj`` (what Fit and run_fit check before anything is made)."""
    with pytest.raises(UserErrorType(addon)) as error:
        addon.addon.operators.check_fit(bpy.context, obj, **options)
    return str(error.value)


def test_a_plain_mesh_disabled_in_viewports_is_refused_before_anything_is_made(
        addon, blank_scene, tmp_path):
    operators, source = addon.addon.operators, addon.addon.source
    # No modifiers, no shape keys: before, fitted as its base mesh, at whatever its
    # unevaluated world matrix held.
    plain = monkey("Plain")
    plain.location = (0.0, 4.0, 0.0)
    plain.hide_viewport = True
    bpy.context.view_layer.update()
    jobs = operators.jobs_root()
    before = sorted(jobs.iterdir())
    assert f"poll() Plain {OWN_ICON}" in poll_refusal(plain)
    assert refused(addon, plain, output_dir=str(tmp_path / "job")) == f"Plain {OWN_ICON}"
    assert refused(addon, plain) == f"Plain {OWN_ICON}"  # a fresh job folder: none made
    with pytest.raises(UserErrorType(addon), match=re.escape(f"Plain {OWN_ICON}")):
        source.source_mesh(bpy.context, plain)
    assert not (tmp_path / "job").exists() and sorted(jobs.iterdir()) == before
    assert not bpy.data.collections  # no result collection either
    plain.hide_viewport = False
    assert source.refusal(plain) == "" and bpy.ops.object.curriculum_sdf_fit.poll()


def test_a_collection_decides_only_where_every_path_to_the_object_is_disabled(
        addon, blank_scene):
    source = addon.addon.source
    off = collection("Off")
    inner = collection("Inner", off)  # enabled itself, under a disabled one
    deep = monkey("Deep", inner)
    off.hide_viewport = True
    on = collection("On")
    both = monkey("Both", off)
    on.objects.link(both)  # also in an enabled collection: Blender evaluates it
    loose = bpy.data.objects.new("Loose", bpy.data.meshes.new("Loose"))  # in no scene
    bpy.context.view_layer.update()
    assert refused(addon, deep) == f"Deep {collection_icon('Off')}"
    assert f"poll() Deep {collection_icon('Off')}" in poll_refusal(deep)  # all of the advice
    assert source.refusal(both) == ""
    assert len(source.source_mesh(bpy.context, both).faces) > 0
    assert refused(addon, loose) == (f"Loose is not in view layer "
                                     f"'{bpy.context.view_layer.name}' of scene "
                                     f"'{bpy.context.scene.name}', {WHY}; link it to a "
                                     "collection of this scene to fit it")
    # Linked under an enabled collection as well: that path is evaluated.
    on.children.link(inner)
    bpy.context.view_layer.update()
    assert source.refusal(deep) == ""
    assert len(source.source_mesh(bpy.context, deep).faces) > 0
    on.children.unlink(inner)
    # An excluded collection says so, and how to include it.
    off.hide_viewport = False
    bpy.context.view_layer.layer_collection.children["Off"].exclude = True
    bpy.context.view_layer.update()
    assert refused(addon, deep) == (
        f"Deep is in collection 'Off', excluded from view layer "
        f"'{bpy.context.view_layer.name}', {WHY}; tick its checkbox in the Outliner to fit it")


def test_a_source_disabled_after_its_fit_is_refused_by_fit_and_the_contact_sheet(
        addon, blank_scene, tmp_path):
    # Its results point at it, which gives it an evaluated copy in the depsgraph that was
    # never evaluated: before, reading it raised TypeError ("Object geometry is not yet
    # evaluated") in Fit and in the contact sheet, a traceback instead of a line.
    from curriculum_sdf.addon import contact_sheet as sheet  # run_fit.py's, not registered

    source = addon.addon.source
    obj = monkey("Refit")
    obj.modifiers.new("sub", "SUBSURF").levels = 1
    activate(obj)
    bpy.context.view_layer.update()
    fitted(addon, obj, tetra(tmp_path / "t.ply"))
    faces = source.evaluated_face_count(bpy.context, obj)
    obj.hide_viewport = True
    bpy.context.view_layer.update()
    assert obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).is_evaluated
    assert refused(addon, obj) == f"Refit {OWN_ICON}"
    for read in (source.evaluated_face_count, source.source_mesh):
        with pytest.raises(UserErrorType(addon), match=re.escape(f"Refit {OWN_ICON}")):
            read(bpy.context, obj)
    with pytest.raises(UserErrorType(addon), match=re.escape(f"Refit {OWN_ICON}")):
        sheet.panels_of(obj)
    obj.hide_viewport = False
    bpy.context.view_layer.update()
    assert source.evaluated_face_count(bpy.context, obj) == faces


# A saved scene: "Disabled" (its own monitor icon) at (0, 4, 0), "InOff" in the disabled
# collection "Off", and "Hidden" (H) at (0, 6, 0); none with modifiers.
MAKE_SCENE = """\
import sys, bpy, bmesh
bpy.ops.wm.read_homefile(use_empty=True)
def cube(name, location, collection):
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=2.0)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    obj.location = location
    return obj
scene = bpy.context.scene.collection
cube("Disabled", (0, 4, 0), scene).hide_viewport = True
off = bpy.data.collections.new("Off")
scene.children.link(off)
cube("InOff", (0, 8, 0), off)
off.hide_viewport = True
cube("Hidden", (0, 6, 0), scene).hide_set(True)
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""


def test_run_fit_refuses_a_disabled_source_and_fits_a_hidden_one_in_place(tmp_path: Path):
    blend, preset = tmp_path / "dis.blend", tmp_path / "tiny.toml"
    preset.write_text(tiny_schedule_toml(), encoding="utf-8")
    made = python("-c", MAKE_SCENE, blend)
    assert made.returncode == 0, made.stderr
    common = [blend, "--preset", preset, "--device", "cpu", "--resolution", "16"]
    runs = run_at_once({
        name: [SCRIPT, *common, "--object", name, "--out", tmp_path / name]
        for name in ("Disabled", "InOff", "Hidden")})
    for name, expected in (("Disabled", f"Disabled {OWN_ICON}"),
                           ("InOff", f"InOff {collection_icon('Off')}")):
        result = runs[name]
        assert result.returncode == 2, result.stdout + result.stderr
        assert "Traceback" not in result.stdout + result.stderr
        assert result.stderr.strip().splitlines()[-1] == f"error: {expected}"
        assert not (tmp_path / name).exists()  # before any fit: no folder, no scene
    # Hidden (H), it is evaluated: fitted as before, its results where it is, its contact
    # sheet rendered.
    hidden = runs["Hidden"]
    assert_ok(hidden)
    out = tmp_path / "Hidden"
    assert (out / "contact_sheet.png").is_file()
    report = json.loads((out / "meshes" / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "complete"
    objects = describe(out / "scene.blend")["objects"]
    placed = [name for name in objects if name.startswith("Hidden · ")]
    assert len(placed) == 3  # two stages and the final
    for name in ("Hidden", *placed):
        assert [row[3] for row in objects[name]["matrix"][:3]] == [0.0, 6.0, 0.0], name
