"""Shared fixtures.

bpy reads its user folders once, at import: ``pytest_configure`` points them at a temporary
folder first, so no test writes into the real ~/.config/blender, then imports bpy where
this Python has it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent
ADDON_MODULE = "curriculum_sdf"  # the package name Blender would give a local install

_user_resources: str | None = None


def pytest_configure(config: pytest.Config) -> None:
    global _user_resources
    # Each xdist worker gets its own: parallel tests must not share jobs or presets.
    if "BLENDER_USER_RESOURCES" not in os.environ or "PYTEST_XDIST_WORKER" in os.environ:
        _user_resources = tempfile.mkdtemp(prefix="curriculum-sdf-blender-user-")
        os.environ["BLENDER_USER_RESOURCES"] = _user_resources
    # Now, with its folders set: the Blender test modules import bmesh and mathutils, which
    # exist once bpy is imported. Without bpy (a GPU machine's Python) the engine's tests
    # run and the Blender ones skip.
    with contextlib.suppress(ImportError):
        import bpy  # noqa: F401


def pytest_unconfigure(config: pytest.Config) -> None:
    if _user_resources:
        shutil.rmtree(_user_resources, ignore_errors=True)


# Steps per stage of the tiny schedule: about the fewest that reliably give a zero level set.
TINY_STEPS = 40


def tiny_schedule_toml(stage2_steps: int = TINY_STEPS) -> str:
    """A schedule that fits in seconds: 2 stages on a 3..4-layer, 32-wide network."""
    return f"""\
name = "tiny"
description = "tests: 2 stages on a 4x32 network"

[network]
width = 32
depth = 4
skip_layer = 2
dropout = 0.0

[training]
batch = 2048
lr = 2e-3

[sampling]
points = 20000

[extraction]
resolution = 32
final_resolution = 32

[[stages]]
steps = {TINY_STEPS}
layers = 3
epsilon = 0.025

[[stages]]
steps = {stage2_steps}
layers = 4
fade_in = true
epsilon = 0.01
lambda = 0.1
"""


@pytest.fixture(scope="session")
def tiny_preset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("presets") / "tiny.toml"
    path.write_text(tiny_schedule_toml(), encoding="utf-8")
    return path


@pytest.fixture(scope="session")
def slow_preset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Like tiny_preset, but stage 2 trains for minutes: for cancelling or killing mid-fit."""
    path = tmp_path_factory.mktemp("presets") / "slow.toml"
    path.write_text(tiny_schedule_toml(stage2_steps=100_000), encoding="utf-8")
    return path


@pytest.fixture(scope="session")
def addon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """The extension enabled in this process's bpy, the way Blender enables a local add-on.

    It is imported as package ``curriculum_sdf`` (a link to the checkout), so its relative
    imports and ``__package__``-based preferences work as they do when installed.
    """
    pytest.importorskip("bpy")
    import addon_utils

    folder = tmp_path_factory.mktemp("addon-path")
    (folder / ADDON_MODULE).symlink_to(ROOT, target_is_directory=True)
    sys.path.insert(0, str(folder))

    def fail(exc: BaseException) -> None:
        raise exc

    module = addon_utils.enable(ADDON_MODULE, default_set=True, handle_error=fail)
    yield module
    addon_utils.disable(ADDON_MODULE, default_set=True, handle_error=fail)
    sys.path.remove(str(folder))


@pytest.fixture
def blank_scene(addon: ModuleType) -> Iterator[object]:
    """The current scene with default settings and no objects, meshes or collections."""
    import bpy

    def clear() -> None:
        addon.addon.jobs.stop_all()
        for obj in list(bpy.data.objects):
            bpy.data.objects.remove(obj)
        for mesh in list(bpy.data.meshes):
            bpy.data.meshes.remove(mesh)
        for collection in list(bpy.data.collections):
            bpy.data.collections.remove(collection)
        bpy.context.window_manager.curriculum_sdf.jobs.clear()
        settings = bpy.context.scene.curriculum_sdf
        for name in settings.bl_rna.properties.keys():
            if name != "rna_type":
                settings.property_unset(name)
        # A step of its own ends an earlier test's redo steps: a fit or Re-extract that ends
        # while Redo is available keeps them, as it would for a user back in the history.
        bpy.ops.ed.undo_push(message="blank scene")

    clear()
    yield bpy.context.scene
    clear()


@pytest.fixture
def suzanne(blank_scene: object) -> object:
    """Blender's Suzanne, moved, rotated and scaled, active and selected."""
    import bmesh
    import bpy

    mesh = bpy.data.meshes.new("Suzanne")
    bm = bmesh.new()
    bmesh.ops.create_monkey(bm)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new("Suzanne", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = (1.0, -2.0, 0.5)
    obj.rotation_euler = (0.3, 0.0, 0.7)
    obj.scale = (1.5, 1.5, 1.5)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.context.view_layer.update()
    return obj
