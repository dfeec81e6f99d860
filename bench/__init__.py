"""The benchmark (``./dev bench``): see ``bench/run.py``."""

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def child_env(**extra: str) -> dict[str, str]:
    """This environment for a child Python that imports the project.

    The repository goes in front of PYTHONPATH, not in place of it: packages found there
    (a GPU machine's extra site folder, say) stay importable.
    """
    paths = [str(ROOT), os.environ.get("PYTHONPATH", "")]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in paths if p), **extra}
