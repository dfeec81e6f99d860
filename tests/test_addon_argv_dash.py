"""Names and paths starting with "-" reach the worker as values, never as options: every
worker command line the add-on builds joins a value to its option (``--mesh-name=-dash``)."""

from __future__ import annotations

import pytest

from .addon_helpers import activate, monkey, result, save_preset

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def test_an_object_preset_and_folders_named_with_a_leading_dash_fit_and_re_extract(
        addon, blank_scene, tiny_preset, tmp_path, monkeypatch):
    results = addon.addon.results
    monkeypatch.chdir(tmp_path)  # the Output Folder "-out" is taken from the working folder
    settings = bpy.context.scene.curriculum_sdf
    settings.preset = str(tiny_preset)
    assert save_preset("-tiny").startswith("Info: Saved preset -tiny (")
    source = monkey("-dash")
    activate(source)
    try:
        # The worker's argparse took "--mesh-name -dash" for two options.
        assert bpy.ops.object.curriculum_sdf_fit(preset="-tiny", output_dir="-out",
                                                 device="CPU") == {"FINISHED"}
    finally:
        addon.addon.presets.delete("-tiny")
    out = tmp_path / "-out"
    final = result("-dash · final")
    assert results.stored_path(final, results.MODEL_KEY) == out / "model.pt"
    assert results.final_object("-dash") == final

    activate(final)
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=16) == {"FINISHED"}
    assert result("-dash · final")["resolution"] == 16 and (out / "final_16.ply").is_file()
    # A model path a script stored relative, starting with "-": the worker, which runs in
    # another folder, gets it absolute.
    final = result("-dash · final")
    final[results.MODEL_KEY] = "-out/model.pt"
    activate(final)
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=12) == {"FINISHED"}
    assert result("-dash · final")["resolution"] == 12 and (out / "final_12.ply").is_file()
