"""Curriculum SDF: fit a neural SDF to a mesh with Curriculum DeepSDF, stage by stage.

Blender extension entry point (see blender_manifest.toml); the add-on lives in ``addon/``,
the headless engine it runs as a worker in ``core/``.
"""

from .addon import register, unregister

__all__ = ["register", "unregister"]
