"""Build the extension zip into dist/ and validate it, with Blender's own extension tool.

The tool ships inside the bpy wheel and runs with plain Python, so the zip we test is built
exactly the way Blender's "Build Extension" command would build it.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def blender_ext_tool() -> Path:
    """Path of blender_ext.py inside the installed bpy package (found without importing bpy)."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("error: bpy is not installed in this Python; run ./dev setup")
    bpy_dir = Path(next(iter(spec.submodule_search_locations)))
    tools = sorted(bpy_dir.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not tools:
        raise SystemExit(f"error: blender_ext.py not found under {bpy_dir}")
    return tools[-1]


def _run(args: list[str]) -> None:
    result = subprocess.run([sys.executable, str(blender_ext_tool()), *args])
    if result.returncode != 0:
        raise SystemExit(result.returncode)


def build(source_dir: Path = ROOT, output_dir: Path = ROOT / "dist") -> Path:
    """Build and validate the zip; return its path."""
    import tomllib

    manifest = tomllib.loads((source_dir / "blender_manifest.toml").read_text(encoding="utf-8"))
    output_dir.mkdir(parents=True, exist_ok=True)
    zip_path = output_dir / f"{manifest['id']}-{manifest['version']}.zip"
    _run(["build", "--source-dir", str(source_dir), "--output-filepath", str(zip_path)])
    _run(["validate", str(zip_path)])
    return zip_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="./dev build", description=__doc__)
    parser.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    args = parser.parse_args(argv)
    print(build(output_dir=args.output_dir))
    return 0


if __name__ == "__main__":
    sys.exit(main())
