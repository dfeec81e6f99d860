"""Undo and redo around a fit's end: a fit that ends while the user is back in the undo
history keeps their redo steps (its own step waits for the redo that reaches the top), holds
back its results while an undo has taken its source away, and each fit's step, also of fits
that ran at once, takes all of that fit's objects.

Real bpy; the worker's events are fed by hand (see addon_helpers.feed), and one fit runs the
real worker.
"""

from __future__ import annotations

import pytest

from .addon_helpers import feed, marked_names, monkey, progress, tetra, tick_until

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def results_of(*names: str) -> list[str]:
    """What a finished two-stage fit of each of ``names`` leaves, as marked_names lists it."""
    return sorted(made for name in names for made in (
        f"Curriculum SDF: {name}", f"{name} · final", f"{name} · stage 1",
        f"{name} · stage 2"))


def redo_available() -> bool:
    return bpy.ops.ed.redo.poll()


def test_a_fit_that_ends_after_an_undo_keeps_the_redo_and_gets_its_step_at_the_top(
        addon, blank_scene, tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source, other = monkey("U"), monkey("Other")
    bpy.ops.ed.undo_push(message="add U")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(run, ply, 1)
    other.location.x = 5.0
    bpy.ops.ed.undo_push(message="move Other")
    bpy.ops.ed.undo()
    assert redo_available()
    feed(run, ply, 2, final=True)
    run.close("", cancelled=False)
    # Before, its step went on top of "add U": "move Other" could not be redone.
    assert redo_available()
    assert marked_names(addon) == results_of("U")
    assert "curriculum_sdf_delivered" not in bpy.context.scene  # nothing of it in a save
    assert progress("U").status == "Finished" and not progress("U").warning

    bpy.ops.ed.redo()
    assert bpy.data.objects["Other"].location.x == 5.0
    assert marked_names(addon) == results_of("U")  # put back into the state redone
    assert not redo_available()
    # At the top the fit got its own step: one Ctrl+Z takes all of it, Other stays moved.
    bpy.ops.ed.undo()
    assert bpy.data.objects["Other"].location.x == 5.0
    assert marked_names(addon) == []
    bpy.ops.ed.undo()
    assert bpy.data.objects["Other"].location.x == 0.0
    assert marked_names(addon) == []
    bpy.ops.ed.redo()
    bpy.ops.ed.redo()
    assert marked_names(addon) == results_of("U")


def test_a_step_of_the_users_after_the_end_takes_the_fits_objects(addon, blank_scene,
                                                                  tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source, other = monkey("U"), monkey("Other")
    bpy.ops.ed.undo_push(message="before the fit")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    other.location.x = 5.0
    bpy.ops.ed.undo_push(message="move Other")
    bpy.ops.ed.undo()
    feed(run, ply, 1, 2, final=True)
    run.close("", cancelled=False)
    # The user does something new where they are: their step ends the redo, not the fit.
    bpy.data.objects["Other"].location.y = 3.0
    bpy.ops.ed.undo_push(message="the user's own step")
    bpy.ops.ed.undo()
    assert bpy.data.objects["Other"].location.y == 0.0
    assert marked_names(addon) == []  # they came with that step, and go with it
    bpy.ops.ed.redo()
    assert bpy.data.objects["Other"].location.y == 3.0
    assert marked_names(addon) == results_of("U")


def test_a_fits_results_wait_while_an_undo_has_taken_its_source_away(addon, blank_scene,
                                                                      tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    other = monkey("Other")
    bpy.ops.ed.undo_push(message="start")
    source = monkey("U")
    bpy.ops.ed.undo_push(message="add U")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(run, ply, 1)
    other.location.x = 5.0
    bpy.ops.ed.undo_push(message="move Other")
    feed(run, ply, 2)
    bpy.ops.ed.undo()
    bpy.ops.ed.undo()  # past "add U": no U in this state
    assert "U" not in bpy.data.objects
    # Before, every stage was put back, a source's results without the source.
    assert marked_names(addon) == []
    feed(run, ply, final=True)
    run.close("", cancelled=False)
    assert marked_names(addon) == []
    assert redo_available()  # before, the fit's step ended it: U was lost for good
    warning = progress("U").warning
    assert warning.startswith("U is gone with an undo, so its results wait for a redo that "
                              "brings it back (their meshes are in ")

    bpy.ops.ed.redo()
    source = bpy.data.objects["U"]
    assert marked_names(addon) == results_of("U")
    assert results.final_for(source) == bpy.data.objects["U · final"]
    assert results.find_source(*results.source_of(bpy.data.objects["U · stage 1"])) == source
    assert progress("U").warning == ""
    bpy.ops.ed.redo()
    assert bpy.data.objects["Other"].location.x == 5.0 and not redo_available()
    assert marked_names(addon) == results_of("U")
    bpy.ops.ed.undo()  # the fit's own step, made at the top
    assert marked_names(addon) == [] and "U" in bpy.data.objects
    bpy.ops.ed.redo()


def test_a_fit_whose_source_stays_undone_says_its_results_were_not_added(addon, blank_scene,
                                                                         tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    bpy.ops.ed.undo_push(message="start")
    source = monkey("U")
    bpy.ops.ed.undo_push(message="add U")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(run, ply, 1)
    bpy.ops.ed.undo()
    monkey("New")
    bpy.ops.ed.undo_push(message="the user goes on without U")
    feed(run, ply, 2, final=True)
    run.close("", cancelled=False)
    assert marked_names(addon) == []
    assert progress("U").status == "Finished"
    assert progress("U").warning == (f"U is gone with an undo, so its results were not added "
                                     f"(their meshes are in {tmp_path})")


def test_each_of_two_fits_at_once_is_undone_with_all_its_objects(addon, blank_scene,
                                                                 tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    a, b = monkey("A"), monkey("B")
    bpy.ops.ed.undo_push(message="made A and B")
    fit_a = results.FitRun(a, bpy.context.scene, "OVERLAY")
    feed(fit_a, ply, 1)
    fit_b = results.FitRun(b, bpy.context.scene, "OVERLAY")
    feed(fit_b, ply, 1)  # arrives before A's step: it was in it
    feed(fit_a, ply, 2, final=True)
    fit_a.close("", cancelled=False)
    feed(fit_b, ply, 2, final=True)
    fit_b.close("", cancelled=False)
    assert marked_names(addon) == results_of("A", "B")
    bpy.ops.ed.undo()
    assert marked_names(addon) == results_of("A")  # before, "B · stage 1" stayed
    bpy.ops.ed.undo()
    assert marked_names(addon) == []
    bpy.ops.ed.redo()
    assert marked_names(addon) == results_of("A")
    bpy.ops.ed.redo()
    assert marked_names(addon) == results_of("A", "B")


def test_two_fits_that_end_after_an_undo_get_a_step_each_at_the_top(addon, blank_scene,
                                                                    tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    a, b, other = monkey("A"), monkey("B"), monkey("Other")
    bpy.ops.ed.undo_push(message="made A and B")
    fit_a = results.FitRun(a, bpy.context.scene, "OVERLAY")
    fit_b = results.FitRun(b, bpy.context.scene, "OVERLAY")
    feed(fit_a, ply, 1)
    feed(fit_b, ply, 1)
    other.location.x = 5.0
    bpy.ops.ed.undo_push(message="move Other")  # holds a stage of each
    bpy.ops.ed.undo()
    feed(fit_a, ply, 2, final=True)
    fit_a.close("", cancelled=False)
    feed(fit_b, ply, 2, final=True)
    fit_b.close("", cancelled=False)
    assert redo_available()
    bpy.ops.ed.redo()
    assert not redo_available()
    assert marked_names(addon) == results_of("A", "B")
    bpy.ops.ed.undo()
    assert marked_names(addon) == results_of("A")
    bpy.ops.ed.undo()
    # "move Other" was made while both ran: their stages in it go with their steps.
    assert bpy.data.objects["Other"].location.x == 5.0
    assert marked_names(addon) == []
    bpy.ops.ed.redo()
    bpy.ops.ed.redo()
    assert marked_names(addon) == results_of("A", "B")


def test_a_real_fit_that_ends_after_ctrl_z_keeps_the_redo(addon, suzanne, tiny_preset,
                                                          tmp_path):
    jobs, operators = addon.addon.jobs, addon.addon.operators
    other = monkey("Other")
    bpy.ops.ed.undo_push(message="add Suzanne")
    job = jobs.start(operators.start_fit(bpy.context, suzanne, preset=str(tiny_preset),
                                         output_dir=str(tmp_path / "job")))
    bpy.data.objects["Other"].location.x = 5.0
    bpy.ops.ed.undo_push(message="move Other")
    bpy.ops.ed.undo()
    del other, suzanne  # the undo loaded other data: these references are dead
    tick_until(addon, lambda: not progress("Suzanne").running)
    assert job.process.returncode == 0 and progress("Suzanne").status == "Finished"
    assert redo_available()
    assert marked_names(addon) == results_of("Suzanne")
    bpy.ops.ed.redo()
    assert bpy.data.objects["Other"].location.x == 5.0
    assert marked_names(addon) == results_of("Suzanne")
    bpy.ops.ed.undo()
    assert marked_names(addon) == [] and bpy.data.objects["Other"].location.x == 5.0
