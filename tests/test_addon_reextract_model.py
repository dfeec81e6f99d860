"""Re-extract meshes only the model its final's fit wrote: a refit into the same folder (a
Fits Folder, an Output Folder used again) rewrites model.pt, and an undo or an older saved
version of the file brings back a final whose model that no longer is.

Real bpy, real fits with the tiny preset of conftest.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from .addon_helpers import activate, cube

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender


@pytest.fixture
def files(blank_scene, tmp_path: Path) -> Iterator[Path]:
    """A folder for the saved versions; a new, unsaved file again after the test."""
    yield tmp_path
    bpy.ops.wm.read_homefile(use_empty=True)


def height(obj: bpy.types.Object) -> float:
    """The extent of ``obj``'s mesh along z: about 1 for the cube's fit, 3 for the tall one's
    (the tiny preset's rough fits are some 20% off)."""
    co = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", co)
    return float(np.ptp(co.reshape(-1, 3)[:, 2]))


def reextract(resolution: int) -> set[str]:
    activate(bpy.data.objects["Box · final"])
    return bpy.ops.object.curriculum_sdf_reextract(resolution=resolution)


def test_reextract_refuses_a_model_a_later_fit_into_its_folder_replaced(addon, files,
                                                                         tiny_preset) -> None:
    results = addon.addon.results
    settings = bpy.context.scene.curriculum_sdf
    project = files / "project"
    fits = project / "fits"
    settings.preset, settings.fits_folder = str(tiny_preset), str(fits)
    box = cube("Box", size=1.0)
    activate(box)
    assert bpy.ops.object.curriculum_sdf_fit(device="CPU") == {"FINISHED"}
    assert height(bpy.data.objects["Box · final"]) == pytest.approx(1.0, abs=0.5)
    v1 = project / "v1.blend"
    assert bpy.ops.wm.save_as_mainfile(filepath=str(v1)) == {"FINISHED"}

    # Opened (its model path relative to it), saved as a file in the folder above (the path
    # rebased to that) and opened: the model is the fit's own, and re-extracts.
    assert bpy.ops.wm.open_mainfile(filepath=str(v1)) == {"FINISHED"}
    assert bpy.data.objects["Box · final"][results.MODEL_KEY] == "//fits/Box/model.pt"
    above = files / "above.blend"
    assert bpy.ops.wm.save_as_mainfile(filepath=str(above)) == {"FINISHED"}
    assert bpy.ops.wm.open_mainfile(filepath=str(above)) == {"FINISHED"}
    final = bpy.data.objects["Box · final"]
    assert final[results.MODEL_KEY] == "//project/fits/Box/model.pt"
    assert reextract(24) == {"FINISHED"}
    assert final["resolution"] == 24

    # Three times as tall, fitted again into the same subfolder of the Fits Folder.
    box = bpy.data.objects["Box"]
    from mathutils import Matrix  # exists once bpy is imported, which the helpers do

    box.data.transform(Matrix.Diagonal((1.0, 1.0, 3.0, 1.0)))
    bpy.ops.ed.undo_push(message="taller")
    activate(box)
    assert bpy.ops.object.curriculum_sdf_fit(device="CPU") == {"FINISHED"}
    assert height(bpy.data.objects["Box · final"]) == pytest.approx(3.0, abs=0.5)
    replaced = (f"Box · final: its model model.pt in {fits / 'Box'} is no longer the one its "
                "fit wrote (a later fit into that folder replaced it, or it was changed); fit "
                "again to re-extract")

    # Undo: the first fit's final is back, its model.pt is not.
    bpy.ops.ed.undo()
    final = bpy.data.objects["Box · final"]
    assert final["resolution"] == 24
    with pytest.raises(RuntimeError, match="is no longer the one its fit wrote") as refused:
        reextract(32)
    assert str(refused.value).strip() == f"Error: {replaced}"
    assert final["resolution"] == 24 and height(final) == pytest.approx(1.0, abs=0.5)

    # The version saved before the refit.
    assert bpy.ops.wm.open_mainfile(filepath=str(v1)) == {"FINISHED"}
    final = bpy.data.objects["Box · final"]
    with pytest.raises(RuntimeError, match="is no longer the one its fit wrote") as refused:
        reextract(32)
    assert str(refused.value).strip() == f"Error: {replaced}"
    assert height(final) == pytest.approx(1.0, abs=0.5)

    # A final saved by an earlier version of the add-on records no model of its own: it
    # re-extracts what the file holds, as it did.
    del final[results.MODEL_DIGEST_KEY]
    assert reextract(32) == {"FINISHED"}
    assert height(final) == pytest.approx(3.0, abs=0.5)
