"""Curriculum SDF: fit a neural SDF to a mesh with Curriculum DeepSDF, stage by stage.

Blender extension entry point (see blender_manifest.toml); the add-on lives in ``addon/``,
the headless engine it runs as a worker in ``core/``.

The add-on (which imports bpy) loads when Blender calls ``register``, not when this package
is imported: the tests are a subpackage of it, and the engine's tests must run in a Python
without bpy (a GPU machine's, say).
"""


def register() -> None:
    from .addon import register as register_addon

    register_addon()


def unregister() -> None:
    from .addon import unregister as unregister_addon

    unregister_addon()


__all__ = ["register", "unregister"]
