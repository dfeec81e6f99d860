"""Built-in shapes: the no-file default of the command line, and test subjects."""

from __future__ import annotations

from pathlib import Path

from .errors import UserError
from .mesh import Mesh, check_mesh

PREFIX = "builtin:"
BUILTIN_SHAPES = ("torus", "sphere", "box", "capsule")


def is_builtin(spec: str) -> bool:
    return spec.startswith(PREFIX)


def input_stem(spec: str) -> str:
    """What names an input in folder names: a built-in's name, else the file's stem."""
    return spec.removeprefix(PREFIX) if is_builtin(spec) else Path(spec).stem


def builtin_mesh(spec: str) -> Mesh:
    """``builtin:torus`` (or the bare name) → a closed triangle mesh."""
    import trimesh.creation as tc

    name = spec.removeprefix(PREFIX)
    if name == "torus":
        shape = tc.torus(major_radius=0.6, minor_radius=0.25, major_sections=64, minor_sections=32)
    elif name == "sphere":
        shape = tc.icosphere(subdivisions=4, radius=0.8)
    elif name == "box":
        shape = tc.box(extents=(1.2, 0.8, 0.5))
    elif name == "capsule":
        shape = tc.capsule(height=1.0, radius=0.35, count=(32, 32))
    else:
        choices = ", ".join(BUILTIN_SHAPES)
        raise UserError(f"unknown built-in shape {name!r} (choose from {choices})")
    return check_mesh(shape.vertices, shape.faces, f"{PREFIX}{name}")
