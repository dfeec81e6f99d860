"""Headless Curriculum DeepSDF engine.

The pipeline, one module per step: ``mesh`` (load and check) → ``samples`` (SDF training
points) → ``schedule`` (curriculum stages from a preset) → ``network`` + ``loss`` →
``trainer`` → ``extraction`` (marching cubes) → ``metrics``; ``pipeline`` runs them in order
and ``cli`` is the command line built on exactly those calls.

Importing this package must stay cheap and torch-free: the Blender add-on imports
``core.schedule`` and ``core.ply`` inside Blender, where torch may not be installed.
"""
