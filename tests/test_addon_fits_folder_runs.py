"""A Fits Folder shared by separate runs: each job folder given to a fit records which object
the fit is for (source.json), and a subfolder whose record names another object is refused
as one holding that object's results is, although this scene holds none of them (a farm's
tasks, each opening the same unsaved .blend). A folder without a record (an earlier
version's) is used as before. The runs themselves are in test_run_fit_farm.py.
"""

from __future__ import annotations

import errno
import json
from pathlib import Path

import pytest

from .addon_helpers import UserErrorType, fake_final, fitted, monkey, tetra

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender


def job_folder(folder: Path) -> Path:
    """``folder`` as a finished fit of the add-on leaves it, without its record."""
    folder.mkdir(parents=True)
    for name in ("input.ply", "worker.log", "report.json", "model.pt"):
        (folder / name).write_text("x", encoding="utf-8")
    return folder


def refusal(addon, source, preset: Path, **options) -> str:
    """Why check_fit refuses to fit ``source`` ("" where it would fit it)."""
    try:
        addon.addon.operators.check_fit(bpy.context, source, preset=str(preset), **options)
    except UserErrorType(addon) as exc:
        return str(exc)
    return ""


def test_a_subfolder_whose_record_names_another_object_is_refused_as_in_the_scene(
        addon, blank_scene, tiny_preset, tmp_path):
    operators = addon.addon.operators
    fits = tmp_path / "fits"
    bpy.context.scene.curriculum_sdf.fits_folder = str(fits)
    spaced, underscored = monkey("Rock a"), monkey("Rock_a")
    folder = job_folder(fits / "Rock_a")
    # No record (an earlier version's folder) and no results here: either may use it.
    assert refusal(addon, underscored, tiny_preset) == ""
    operators.record_source(folder, spaced)  # as the first task's fit of Rock a wrote it
    assert json.loads((folder / "source.json").read_text(encoding="utf-8")) == {
        "object": "Rock a", "library": None}
    recorded = refusal(addon, underscored, tiny_preset)
    # Before, accepted: the fit of Rock_a replaced Rock a's.
    assert recorded == (f"{folder}: holds the fit of Rock a; choose another Fits Folder")
    # The same words as for results of Rock a in this scene.
    (folder / "source.json").unlink()
    fake_final("Rock a", folder / "model.pt")
    assert refusal(addon, underscored, tiny_preset) == recorded
    # Rock a itself refits its own folder.
    assert refusal(addon, spaced, tiny_preset) == ""
    # "." and ".." make one folder name too ("object").
    dot, dots = monkey("."), monkey("..")
    operators.record_source(job_folder(fits / "object"), dot)
    assert refusal(addon, dots, tiny_preset) == (
        f"{fits / 'object'}: holds the fit of .; choose another Fits Folder")
    assert refusal(addon, dot, tiny_preset) == ""
    # A record that is no record is none.
    (fits / "object" / "source.json").write_text("not json", encoding="utf-8")
    assert refusal(addon, dots, tiny_preset) == ""


def test_a_renamed_source_keeps_its_folder_where_its_results_come_from_there(
        addon, blank_scene, tiny_preset, tmp_path):
    operators = addon.addon.operators
    fits = tmp_path / "fits"
    bpy.context.scene.curriculum_sdf.fits_folder = str(fits)
    source = monkey("Rock a")
    folder = job_folder(fits / "Rock_a")
    operators.record_source(folder, source)
    fitted(addon, source, tetra(folder / "stage_1.ply"))  # its results come from there
    # Renamed to a name that makes the same folder: its results follow it, and so does the
    # folder, as the scene's own check lets it.
    source.name = "Rock_a"
    assert refusal(addon, source, tiny_preset) == ""
    # A new object under the old name is not the one whose results are there, whatever the
    # record says.
    assert refusal(addon, monkey("Rock a"), tiny_preset) == (
        f"{folder}: holds the fit of Rock_a; choose another Fits Folder")


def test_a_record_of_a_linked_object_names_its_library(addon, blank_scene, tiny_preset,
                                                       tmp_path):
    fits = tmp_path / "fits"
    bpy.context.scene.curriculum_sdf.fits_folder = str(fits)
    folder = job_folder(fits / "Rock")
    library = str(tmp_path / "lib.blend")
    # A linked Rock's fit: a local Rock makes the same folder name.
    (folder / "source.json").write_text(json.dumps({"object": "Rock", "library": library}),
                                        encoding="utf-8")
    local = monkey("Rock")
    assert refusal(addon, local, tiny_preset) == (
        f"{folder}: holds the fit of Rock (linked from {library}); choose another Fits Folder")
    # An Output Folder is the caller's own choice for this one fit: the record is not asked.
    assert refusal(addon, local, tiny_preset, output_dir=str(folder)) == ""


def test_a_record_that_cannot_be_written_leaves_no_folder(addon, blank_scene, tiny_preset,
                                                          tmp_path, monkeypatch):
    operators = addon.addon.operators
    fits = tmp_path / "fits"
    bpy.context.scene.curriculum_sdf.fits_folder = str(fits)
    source = monkey("Rock")
    record = fits / "Rock" / "source.json"

    def disk_full(folder: Path, obj) -> Path:
        raise OSError(errno.ENOSPC, "No space left on device", str(record))

    monkeypatch.setattr(operators, "record_source", disk_full)
    with pytest.raises(UserErrorType(addon)) as refused:
        operators.start_fit(bpy.context, source, preset=str(tiny_preset), device="CPU")
    assert str(refused.value) == f"cannot write {record}: No space left on device"
    # The folder it made, and the input.ply written into it, went with the fit.
    assert not (fits / "Rock").exists() and not addon.addon.jobs.running()
