"""The tool's version: the extension manifest's, the one place it is written."""

from __future__ import annotations

import functools
import tomllib
from pathlib import Path

# The manifest lies beside core/ in the repository and in the extension's zip alike.
_MANIFEST = Path(__file__).resolve().parent.parent / "blender_manifest.toml"


@functools.cache
def version() -> str:
    """``version`` of blender_manifest.toml; "unknown" where core was copied without it."""
    try:
        return tomllib.loads(_MANIFEST.read_text(encoding="utf-8"))["version"]
    except (OSError, tomllib.TOMLDecodeError, KeyError):
        return "unknown"
