"""Shared test data paths and small utilities."""

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from bench import child_env as cli_env

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"
TINY = DATA / "tiny.toml"


def cli_argv(*args: object) -> list[str]:
    return [sys.executable, "-m", "core", *map(str, args)]


def run_cli(*args: object, cwd: Path | None = None, stdin: str | None = None,
            timeout: float = 300, limits: dict[int, int] | None = None,
            ) -> subprocess.CompletedProcess:
    """``python -m core ARGS`` as a user would run it; ``limits``: resource rlimits for it."""
    return subprocess.run(cli_argv(*args), cwd=cwd or ROOT, input=stdin, capture_output=True,
                          text=True, timeout=timeout, env=cli_env(),
                          preexec_fn=with_limits(limits) if limits else None)


def run_here(*args: object) -> subprocess.CompletedProcess:
    """``python -m core ARGS`` run by this process, its stdout and stderr captured.

    What the command line does is ``sys.exit(main())``, so this is the same run, without the
    2-4 s a new process spends importing torch: for checks that are not about the process
    (its signals, limits, environment or exit by a crash). No ``--threads``: it would change
    this process's thread counts for the tests after it.
    """
    from contextlib import redirect_stderr, redirect_stdout
    from io import StringIO

    from core import cli

    argv = [str(a) for a in args]
    assert "--threads" not in argv
    out, err = StringIO(), StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        status = cli.main(argv)
    return subprocess.CompletedProcess(argv, status, out.getvalue(), err.getvalue())


def start_fit(out: Path, preset: object) -> subprocess.Popen:
    """``python -m core fit builtin:sphere --events`` running on: its events on stdout."""
    return subprocess.Popen(
        cli_argv("fit", "builtin:sphere", "--preset", preset, "--out", out, "--events",
                 "--device", "cpu"),
        env=cli_env(), cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL, text=True)


def with_limits(limits: dict[int, int]) -> Callable[[], None]:
    """A preexec_fn that sets ``{resource.RLIMIT_*: bytes}`` in the child only."""
    import resource

    def apply() -> None:
        for which, value in limits.items():
            resource.setrlimit(which, (value, value))

    return apply


# An object, file and folder name that runs `touch /tmp/pwned` wherever a shell sees it.
SHELL_NAME = "a \"b\" 'c' $(touch /tmp/pwned) `touch /tmp/pwned` ü;|&"
SHELL_MARKER = Path("/tmp/pwned")


def temporaries(folder: Path) -> list[Path]:
    """Temporary files of atomic writes (core.fileutil) anywhere under ``folder``."""
    return sorted(folder.rglob(".*.tmp"))


def live_children() -> list[int]:
    """Processes that this one started and that still run (reaped or zombie ones excluded)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:
            continue  # it exited while we looked
        if int(fields[1]) == os.getpid() and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


def plant_malicious_pickle(path: Path, marker: Path, torch_zip: bool = False) -> Path:
    """A model file whose unpickling would create ``marker`` (pickle's __reduce__ hook)."""
    import pickle

    class Payload:
        def __reduce__(self) -> tuple:
            return os.system, (f"touch '{marker}'",)

    payload = {"format": Payload(), "state_dict": {}}
    if torch_zip:  # the zip container torch.save writes, with the same pickle inside
        import torch

        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload))
    return path


def box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> tuple:
    """An axis-aligned box as (8 vertices, 12 outward-wound triangles)."""
    import numpy as np

    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])], dtype=np.float64)
    # Two triangles per side, counter-clockwise seen from outside (index bits: x, y, z).
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return corners, np.array(faces, dtype=np.int64)


# The awkward mesh below: points well inside some part, and points outside all of them.
AWKWARD_INSIDE = [(-0.5, 0.0, 0.0), (0.75, 0.0, 0.0), (0.1, 0.0, 0.0), (-0.4, 0.75, 0.75)]
AWKWARD_OUTSIDE = [(0.6, 0.75, 0.0), (-0.4, 0.9, 0.1), (0.0, -0.9, 0.0), (1.5, 1.5, 1.5)]


def awkward_mesh() -> tuple:
    """One mesh with every fault a fit must survive, as (vertices, faces).

    Box A; box B poking through A (self-intersecting); box C sharing one edge with A
    (four faces on that edge: non-manifold); a third of A's faces wound the wrong way; and
    zero-area faces (a repeated corner, three points on a line) among the good ones.
    """
    import numpy as np

    parts = [box((-1, -0.5, -0.5), (0.2, 0.5, 0.5)), box((0, -0.3, -0.3), (1, 0.3, 0.3)),
             box((-1, 0.5, 0.5), (0.2, 1, 1))]
    a_faces = parts[0][1].copy()
    a_faces[::3] = a_faces[::3, ::-1]
    parts[0] = (parts[0][0], a_faces)
    vertices = np.concatenate([v for v, _ in parts])
    faces = np.concatenate([f + 8 * k for k, (_, f) in enumerate(parts)])
    # Shared positions become shared vertices, so that A and C really share their edge.
    vertices, index = np.unique(vertices, axis=0, return_inverse=True)
    faces = index.reshape(-1)[faces]
    midpoint = len(vertices)
    vertices = np.vstack([vertices, (vertices[faces[0, 0]] + vertices[faces[0, 1]]) / 2])
    degenerate = [(faces[0, 0], faces[0, 0], faces[0, 1]), (faces[0, 0], midpoint, faces[0, 1])]
    return vertices, np.vstack([faces, degenerate])


def inside_is_negative(vertices, faces) -> bool:
    """Whether a surface has the awkward mesh's inside points in and its outside ones out."""
    import numpy as np

    from core.geometry import signed_distance

    sdf = signed_distance(vertices, faces, np.array(AWKWARD_INSIDE + AWKWARD_OUTSIDE))
    return bool((sdf[: len(AWKWARD_INSIDE)] < 0).all() and (sdf[len(AWKWARD_INSIDE):] > 0).all())


def write_obj(path: Path, vertices, faces) -> Path:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
