"""Settings the user picks (saved with the scene) and job progress (window manager, unsaved)."""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..core.errors import UserError
from ..core.schedule import MAX_RESOLUTION, MIN_RESOLUTION
from . import deps, presets

DEVICES = [
    ("AUTO", "Auto", "CUDA when the training Python has a GPU, else CPU"),
    ("CPU", "CPU", "Train on the CPU"),
    ("CUDA", "CUDA", "Train on an NVIDIA GPU"),
]
LAYOUTS = [
    ("OVERLAY", "Overlay", "Each stage on top of the source object"),
    ("SIDE_BY_SIDE", "Side by Side", "Stages in a row along +X, one bounding box apart"),
]


def _preset_changed(self: CurriculumSDFSettings, _context: bpy.types.Context) -> None:
    """A preset brings its own preview and final resolutions."""
    try:
        extraction = presets.load(self.preset).extraction
    except UserError:
        return  # the panel shows the problem; keep the user's numbers
    self.stage_resolution = extraction.resolution
    self.resolution = extraction.final_resolution


def _menu_items(self: CurriculumSDFSettings, _context: bpy.types.Context | None
                ) -> list[tuple[str, str, str]]:
    return presets.enum_items(self.preset)


def _menu_get(self: CurriculumSDFSettings) -> int:
    names = presets.menu_names(self.preset)
    return names.index(self.preset) if self.preset in names else 0


def _menu_set(self: CurriculumSDFSettings, index: int) -> None:
    names = presets.menu_names(self.preset)
    if 0 <= index < len(names) and names[index] != presets.MISSING:
        self.preset = presets.chosen(names[index])


_DEFAULT_EXTRACTION = presets.load(presets.DEFAULT).extraction


class CurriculumSDFSettings(bpy.types.PropertyGroup):
    # The preset is kept by name: an enum would be saved as a position in the list of
    # presets, which shifts when a user preset is added or deleted, and means nothing on a
    # machine without those files. The menu is only the way to set it.
    preset: StringProperty(
        name="Preset", description="Curriculum schedule (built-in or your own)",
        default=presets.DEFAULT, update=_preset_changed,
    )
    preset_menu: EnumProperty(
        name="Preset", description="Curriculum schedule (built-in or your own)",
        items=_menu_items, get=_menu_get, set=_menu_set,
    )
    # The worker's --scale-steps, whose range is (0, 100]; a preset's own steps at 1.
    steps_scale: FloatProperty(
        name="Steps ×", default=1.0, min=0.01, max=100.0, soft_max=10.0, step=10,
        precision=2,
        description="Multiplies every stage's steps of the preset: below 1 a shorter, rougher "
                    "fit, above 1 a longer one",
    )
    stage_resolution: IntProperty(
        name="Preview Resolution", description="Marching-cubes grid of each stage's mesh",
        default=_DEFAULT_EXTRACTION.resolution, min=MIN_RESOLUTION, max=MAX_RESOLUTION,
    )
    resolution: IntProperty(
        name="Final Resolution", description="Marching-cubes grid of the final mesh",
        default=_DEFAULT_EXTRACTION.final_resolution, min=MIN_RESOLUTION, max=MAX_RESOLUTION,
    )
    device: EnumProperty(name="Device", items=DEVICES, default="AUTO")
    seed: IntProperty(name="Seed", description="Sampling and initialisation seed",
                      default=0, min=0)
    layout: EnumProperty(name="Layout", items=LAYOUTS, default="OVERLAY")
    fits_folder: StringProperty(
        name="Fits Folder", subtype="DIR_PATH", options=deps.BLEND_RELATIVE,
        description="Where fits are written, each into a subfolder named for its object "
                    "(a refit replaces its own); empty = a new job folder per fit in the "
                    "extension's user folder",
    )
    new_preset_name: StringProperty(name="Name", description="Name of the preset to save")


class CurriculumSDFJobProgress(bpy.types.PropertyGroup):
    """What the panel shows about one job; ``name`` is its key (results.job_key), ``label``
    the source object's name."""

    label: StringProperty()
    kind: StringProperty()  # "fit" or "extract"
    running: BoolProperty()
    stage: IntProperty()
    stages: IntProperty()
    step: IntProperty()
    steps: IntProperty()
    done_steps: IntProperty()
    total_steps: IntProperty()
    loss: FloatProperty()
    eta_seconds: FloatProperty()
    status: StringProperty()
    error: StringProperty()
    warning: StringProperty()  # a fit that completed with less than asked for

    @property
    def factor(self) -> float:
        return self.done_steps / self.total_steps if self.total_steps else 0.0


class CurriculumSDFStatus(bpy.types.PropertyGroup):
    jobs: CollectionProperty(type=CurriculumSDFJobProgress)
    deps_message: StringProperty()  # last result of Install / Check
    deps_running: BoolProperty()


def as_typed(value: float) -> float:
    """A float property's value as the user typed it: properties hold single precision, so
    Steps × 0.3 reads 0.30000001192092896 and would round a stage's steps otherwise than the
    command line's --scale-steps 0.3."""
    return float(f"{value:.6g}")


def progress(key: str, *, create: bool = False) -> CurriculumSDFJobProgress | None:
    """The progress entry of ``key`` (results.job_key of the source)."""
    jobs = bpy.context.window_manager.curriculum_sdf.jobs
    item = jobs.get(key)
    if item is None and create:
        item = jobs.add()
        item.name = key
    return item


def status() -> CurriculumSDFStatus:
    return bpy.context.window_manager.curriculum_sdf


CLASSES = [CurriculumSDFSettings, CurriculumSDFJobProgress, CurriculumSDFStatus]


def register() -> None:
    bpy.types.Scene.curriculum_sdf = PointerProperty(type=CurriculumSDFSettings)
    bpy.types.WindowManager.curriculum_sdf = PointerProperty(type=CurriculumSDFStatus)


def unregister() -> None:
    del bpy.types.WindowManager.curriculum_sdf
    del bpy.types.Scene.curriculum_sdf
