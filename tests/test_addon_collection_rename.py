"""The result collection's name: it follows its source's, also renamed during the fit that
made the collection, until the user renames the collection.

Real bpy; the worker's events are fed by hand (see addon_helpers.feed).
"""

from __future__ import annotations

import pytest

from .addon_helpers import feed, fitted, monkey, tetra

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def test_the_collection_follows_a_source_renamed_during_its_first_fit(addon, blank_scene,
                                                                      tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source = monkey("Suzanne")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(run, ply, 1)
    (collection,) = bpy.data.collections
    assert collection.get(results.NAME_KEY) == "Curriculum SDF: Suzanne"
    source.name = "Monkey"
    feed(run, ply, 2, final=True)
    run.close("", cancelled=False)
    # Before, it kept the old name for good: taken for one the user had renamed.
    assert list(bpy.data.collections) == [collection]
    assert collection.name == "Curriculum SDF: Monkey"
    assert sorted(o.name for o in collection.objects) == [  # as each was named when made
        "Monkey · final", "Monkey · stage 2", "Suzanne · stage 1"]
    source.name = "Ape"
    fitted(addon, source, ply)
    assert collection.name == "Curriculum SDF: Ape"
    collection.name = "Takes"  # the user's name stays
    source.name = "Gorilla"
    fitted(addon, source, ply)
    assert collection.name == "Takes" and results.result_collection("Gorilla") == collection


def test_a_new_collection_whose_name_was_taken_follows_the_source_too(addon, blank_scene,
                                                                      tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    taken = bpy.data.collections.new("Curriculum SDF: Rock")
    taken["curriculum_sdf_source"] = "another object's"  # a marked one: not adopted
    source = monkey("Rock")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(run, ply, 1)
    collection = results.result_collection("Rock")
    assert collection.name == "Curriculum SDF: Rock.001"
    source.name = "Stone"
    feed(run, ply, 2)
    run.close("", cancelled=False)
    assert collection.name == "Curriculum SDF: Stone" and taken.name == "Curriculum SDF: Rock"


def test_a_collection_of_the_users_own_with_the_results_name_is_left_to_them(
        addon, blank_scene, tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    theirs = bpy.data.collections.new("Curriculum SDF: Box")
    bpy.context.scene.collection.children.link(theirs)
    prop = monkey("Prop", theirs)
    source = monkey("Box")
    fitted(addon, source, ply)
    collection = results.result_collection("Box")
    assert collection != theirs and collection.name == "Curriculum SDF: Box.001"
    assert list(theirs.objects) == [prop] and not results.is_result(theirs)
