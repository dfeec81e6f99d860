"""Blender side of Curriculum SDF: turns objects into worker jobs and events into objects.

Modules, each with a ``CLASSES`` list registered in this order: properties (settings and
progress), preferences (dependencies), operators (Fit, Cancel, Re-extract, presets), panel.
"""

from __future__ import annotations

import bpy

from . import jobs, operators, panel, preferences, properties, results

_MODULES = (properties, preferences, operators, panel)


def register() -> None:
    for module in _MODULES:
        for cls in module.CLASSES:
            bpy.utils.register_class(cls)
    properties.register()
    results.register()
    jobs.register()


def unregister() -> None:
    # Workers first: their last events may still need the properties below.
    jobs.unregister()
    results.unregister()
    properties.unregister()
    for module in reversed(_MODULES):
        for cls in reversed(module.CLASSES):
            bpy.utils.unregister_class(cls)
