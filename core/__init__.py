"""Headless Curriculum DeepSDF engine.

The pipeline, one module per step: ``mesh`` (load and check) → ``samples`` (SDF training
points) → ``schedule`` (curriculum stages from a preset) → ``network`` + ``loss`` →
``trainer`` → ``extraction`` (marching cubes) → ``metrics``; ``pipeline`` runs them in order
and ``cli`` is the command line built on exactly those calls.

Importing this package must stay cheap and torch-free: the Blender add-on imports
``core.schedule`` and ``core.ply`` inside Blender, where torch may not be installed.
"""

import os

# numba's OpenMP threads (sampling) and torch's (training) each busy-wait for work by
# default and steal the cores from each other: training ran up to 50x slower on two cores.
# OpenMP reads this when it loads, at the first torch or numba import, which comes later.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
