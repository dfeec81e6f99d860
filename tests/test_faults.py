"""Faults, bad input and hostile files at the command line: every run ends cleanly.

Every worker here is a real ``python -m core`` process. The limits that make a fault
happen (address space for out-of-memory, file size for a full disk) are set on that
process only, through preexec_fn, so the test process itself is never at risk.
"""

from __future__ import annotations

import json
import os
import random
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from core import cli, pipeline
from core.errors import UserError
from core.fileutil import atomic_path, hold_folder, remove_temporaries, write_json
from core.mesh import check_mesh, load_mesh
from core.modelfile import load_model
from core.ply import read_ply, write_ply
from core.schedule import _SECTIONS, load_preset, schedule_from_dict, schedule_to_dict

from .conftest import tiny_schedule_toml
from .helpers import (
    ROOT,
    SHELL_MARKER,
    SHELL_NAME,
    TINY,
    awkward_mesh,
    box,
    cli_argv,
    cli_env,
    inside_is_negative,
    live_children,
    plant_malicious_pickle,
    run_cli,
    run_here,
    start_fit,
    temporaries,
    write_obj,
)
from .test_cli import one_line_error

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


def assert_complete_files(out: Path) -> dict | None:
    """Every result file in ``out`` reads in full; returns report.json (None if absent)."""
    for ply in out.glob("*.ply"):
        read_ply(ply)  # raises on a truncated file
    if (out / "model.pt").exists():
        load_model(out / "model.pt")
    report = out / "report.json"
    return json.loads(report.read_text()) if report.exists() else None


# --- bad and awkward meshes ------------------------------------------------------------


def soup(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same triangles with no shared vertices, as STL files store them."""
    return vertices[faces].reshape(-1, 3), np.arange(faces.size).reshape(-1, 3)


@pytest.mark.parametrize("layout", ["shared vertices", "triangle soup"])
def test_awkward_meshes_keep_their_inside(tmp_path, layout):
    vertices, faces = awkward_mesh()
    if layout == "triangle soup":
        vertices, faces = soup(vertices, faces)
    # Without the winding repair the flipped faces turn part of the inside out.
    raw = check_mesh(vertices, faces)
    assert not inside_is_negative(raw.vertices, raw.faces)
    mesh = load_mesh(write_obj(tmp_path / "awkward.obj", vertices, faces))
    assert len(mesh.faces) == len(faces) - 2  # only the two zero-area faces are gone
    assert inside_is_negative(mesh.vertices, mesh.faces)


@pytest.fixture(scope="module")
def awkward_fit(tmp_path_factory, tiny_preset):
    """The awkward mesh fitted from a folder and to a folder named like a shell attack."""
    SHELL_MARKER.unlink(missing_ok=True)
    # The name's slashes make it a few nested folders; the whole path reads as shell code.
    folder = tmp_path_factory.mktemp("shell") / SHELL_NAME
    folder.mkdir(parents=True)
    mesh = write_obj(folder / "a;b $(x).obj", *awkward_mesh())
    out = folder / f"out {SHELL_NAME}"
    result = run_cli("fit", mesh, "--preset", tiny_preset, "--out", out, "--events",
                     "--device", "auto")
    return out, result


def test_awkward_mesh_fits_through_paths_with_shell_characters(awkward_fit):
    out, result = awkward_fit
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.splitlines()[-1])["event"] == "finished"
    assert inside_is_negative(*read_ply(out / "final.ply"))
    assert not SHELL_MARKER.exists()  # nothing passed through a shell
    assert not temporaries(out.parent)


@no_cuda
def test_cuda_request_is_refused_and_auto_runs_on_the_cpu(awkward_fit):
    out, result = awkward_fit
    assert json.loads((out / "report.json").read_text())["device"] == "cpu"  # from --device auto
    assert json.loads(result.stdout.splitlines()[0])["device"] == "cpu"  # from the start on
    line = one_line_error(run_cli("extract", out / "model.pt", "--device", "cuda",
                                  "--out", out / "cuda.ply"))
    assert "--device cuda" in line and "no CUDA" in line
    assert not (out / "cuda.ply").exists()


def truncated_ply(path: Path) -> None:
    write_ply(path, *box((0, 0, 0), (1, 1, 1)))
    path.write_bytes(path.read_bytes()[:-20])


@pytest.mark.parametrize("name, make, message", [
    ("inf.obj", lambda p: p.write_text("v 0 0 0\nv 1 0 0\nv inf 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n"),
     "NaN or infinite"),
    ("pentagon.obj",
     lambda p: p.write_text("v 0 0 0\nv 1 0 0\nv 1.3 1 0\nv .5 1.6 0\nv -.3 1 0\nf 1 2 3 4 5\n"),
     "flat"),
    ("points.ply", lambda p: write_ply(p, np.random.default_rng(0).random((50, 3)),
                                       np.empty((0, 3))), "no faces"),
    ("truncated.ply", truncated_ply, "cannot read mesh"),
    ("not json.gltf", lambda p: p.write_text("garbage{"), "not valid glTF JSON"),
    ("no buffer.gltf",
     lambda p: p.write_text('{"asset": {"version": "2.0"}, '
                            '"buffers": [{"uri": "missing.bin", "byteLength": 10}]}'),
     "a file it refers to is missing: missing.bin"),
], ids=["infinite", "one flat polygon", "only points", "truncated", "gltf not json",
        "gltf buffer missing"])
def test_more_bad_meshes_stop_with_one_line(tmp_path, name, make, message):
    make(tmp_path / name)
    line = one_line_error(run_cli("sample", tmp_path / name, "--points", "200",
                                  "--out", tmp_path / "s.npz"))
    assert message in line
    assert not (tmp_path / "s.npz").exists() and not temporaries(tmp_path)


def torus(n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed torus of 2 n m triangles."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n, endpoint=False),
                       np.linspace(0, 2 * np.pi, m, endpoint=False), indexing="ij")
    ring = 1.0 + 0.3 * np.cos(v)
    vertices = np.stack([ring * np.cos(u), ring * np.sin(u), 0.3 * np.sin(v)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    a, b = i * m + j, (i + 1) % n * m + j
    c, d = (i + 1) % n * m + (j + 1) % m, i * m + (j + 1) % m
    faces = np.concatenate([np.stack(t, -1).reshape(-1, 3) for t in ((a, b, c), (a, c, d))])
    return vertices, faces


def test_two_million_faces_load_and_sample_in_bounded_memory_and_time(tmp_path):
    """Reduced form of a 2 M-face fit: the loading, checking and sampling of the mesh.

    Training cost does not depend on the face count, so this is where a big mesh bites.
    """
    mesh = tmp_path / "big.ply"
    write_ply(mesh, *torus(1000, 1000))
    started = time.monotonic()
    process = subprocess.Popen(cli_argv("sample", mesh, "--points", "200",
                                        "--out", tmp_path / "s.npz"),
                               env=cli_env(), cwd=ROOT, stderr=subprocess.PIPE)
    # wait4 gives this child's own peak memory, not the largest of all children so far.
    _, status, usage = os.wait4(process.pid, 0)
    seconds = time.monotonic() - started
    assert os.waitstatus_to_exitcode(status) == 0, process.stderr.read()
    assert np.load(tmp_path / "s.npz")["points"].shape == (200, 3)
    assert usage.ru_maxrss * 1024 < 2.5 * 2**30  # measured 1.7 GiB: about 45 x the file
    assert seconds < 120  # measured 15 s on two shared cores


# --- presets and options ---------------------------------------------------------------


def bad_values(default: object) -> list[object]:
    """Values no setting with this default accepts: the wrong kind, non-finite, too small."""
    if isinstance(default, bool):
        return [1]
    if isinstance(default, int):
        return [1.5, -(10**9)]
    if isinstance(default, float):
        return ["0.1", float("nan"), -1e9, 10**400]
    if isinstance(default, str):
        return [3, "sideways"]
    return ["x", [float("inf")], [-1.0]]  # near_std, the one list


def test_every_preset_field_names_itself_when_invalid():
    base = schedule_to_dict(load_preset(TINY))
    cases = [(section, key, value) for section in _SECTIONS
             for key, default in base[section].items() for value in bad_values(default)]
    cases += [("stages", key, value) for key, default in base["stages"][0].items()
              for value in bad_values(default)]
    assert len(cases) > 50
    for section, key, value in cases:
        data = json.loads(json.dumps(base))
        (data["stages"][0] if section == "stages" else data[section])[key] = value
        with pytest.raises(UserError) as err:
            schedule_from_dict(data, source="mine.toml")
        where = f"stage 1: {key}" if section == "stages" else f"[{section}] {key}"
        assert str(err.value).startswith(f"mine.toml: {where}"), (value, str(err.value))


# --- faults during a fit ---------------------------------------------------------------


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_worker_killed_at_a_random_moment_leaves_a_consistent_folder(tmp_path, slow_preset, how):
    rng = random.Random(int(how))  # seeded: the same "random" moment on every run
    out = tmp_path / "fit"
    process = start_fit(out, slow_preset)
    # Somewhere between the start and mid stage 2 (after stage 1's mesh was written).
    seen = [json.loads(process.stdout.readline())["event"] for _ in range(rng.randint(1, 25))]
    time.sleep(rng.uniform(0.0, 0.3))
    process.send_signal(how)
    rest = process.stdout.read().splitlines()
    assert process.wait(timeout=30) == (130 if how == signal.SIGTERM else -signal.SIGKILL), seen
    assert process.pid not in live_children()
    report = assert_complete_files(out)
    if how == signal.SIGTERM:
        # Terminated, it unwinds like a cancel: says so, marks the report, drops temporaries.
        assert json.loads(rest[-1]) == {"event": "cancelled"}
        assert report["status"] == "cancelled"
        assert not temporaries(out)
    else:
        # Killed, it can do nothing: the files that exist are whole, a temporary may remain
        # (and the add-on removes it once its worker is gone, as here).
        assert report is None or report["status"] == "running"
        remove_temporaries(out)
        assert not temporaries(out)


def test_a_reader_gone_mid_fit_is_a_failure_not_a_cancel(tmp_path, monkeypatch):
    class GoneAfterStageOne:
        """--events' stdout whose reader (the add-on, a pipe) goes away."""

        def write(self, text: str) -> int:
            if '"stage_finished"' in text:
                raise BrokenPipeError(32, "Broken pipe")
            return len(text)

        def flush(self) -> None:
            pass

    monkeypatch.setattr(sys, "stdout", GoneAfterStageOne())
    out = tmp_path / "fit"
    status = cli.main(["fit", "builtin:sphere", "--preset", str(TINY), "--out", str(out),
                       "--device", "cpu", "--events"])
    assert status == cli.EXIT_INTERNAL
    assert json.loads((out / "report.json").read_text())["status"] == "failed"


def test_ctrl_c_inside_a_numba_kernel_is_a_cancel(tmp_path, monkeypatch, capsys):
    # numba re-raises a KeyboardInterrupt that lands as a kernel starts as the direct
    # cause of a SystemError; the moment is too narrow to hit with a real signal.
    def interrupted(*_args, **_kwargs):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("CPUDispatcher(...) returned a result with an exception set") \
                from exc

    monkeypatch.setattr(pipeline, "sample_sdf", interrupted)
    out = tmp_path / "fit"
    status = cli.main(["fit", "builtin:sphere", "--preset", str(TINY), "--out", str(out),
                       "--device", "cpu"])
    assert status == 130
    assert capsys.readouterr().err.splitlines()[-1] == "cancelled"
    assert not out.exists()  # stopped while sampling: before the folder was made


def test_out_of_memory_is_one_line(tmp_path):
    # 4 M points through 512-wide layers: gigabytes per activation, over a 6 GiB address
    # space (which torch, numba and the samples fit in with room to spare).
    preset = tmp_path / "huge.toml"
    preset.write_text(tiny_schedule_toml().replace("width = 32", "width = 512")
                      .replace("batch = 2048", f"batch = {1 << 22}"))
    out = tmp_path / "fit"
    result = run_cli("fit", "builtin:sphere", "--preset", preset, "--out", out, "--events",
                     "--device", "cpu", limits={resource.RLIMIT_AS: 6 << 30})
    line = one_line_error(result, status=1)
    assert line.startswith("error: out of memory: try a smaller [training] batch")
    assert json.loads(result.stdout.splitlines()[-1])["message"] == line.removeprefix("error: ")
    assert json.loads((out / "report.json").read_text())["status"] == "failed"
    assert not temporaries(out)


def test_extract_out_of_memory_says_to_lower_the_resolution(tmp_path, tiny_preset):
    fit = run_cli("fit", "builtin:sphere", "--preset", tiny_preset, "--out", tmp_path / "fit",
                  "--device", "cpu")
    assert fit.returncode == 0, fit.stderr
    # 1024^3: a 4 GiB grid of values alone, over the same 6 GiB address space.
    result = run_cli("extract", tmp_path / "fit" / "model.pt", "--resolution", "1024", "--out",
                     tmp_path / "big.ply", "--device", "cpu",
                     limits={resource.RLIMIT_AS: 6 << 30})
    assert one_line_error(result, status=1) == ("error: out of memory: try a lower --resolution "
                                                "(memory grows with its cube)")
    assert not (tmp_path / "big.ply").exists()


def test_full_disk_keeps_the_previous_result(tmp_path, tiny_preset):
    """A file-size limit stands in for a full disk: writes past it fail with EFBIG as they
    would with ENOSPC (Python ignores SIGXFSZ). Loop mounts need privileges, and read-only
    folders do not stop root, who runs these tests."""
    out = tmp_path / "fit"
    out.mkdir()
    write_ply(out / "stage_1.ply", *box((0, 0, 0), (1, 1, 1)))  # an earlier fit's result
    previous = (out / "stage_1.ply").read_bytes()
    # report.json (about 1 KiB) still fits, a stage mesh (tens of KiB) does not.
    result = run_cli("fit", "builtin:sphere", "--preset", tiny_preset, "--out", out,
                     "--overwrite", "--events", "--device", "cpu",
                     limits={resource.RLIMIT_FSIZE: 16 << 10})
    line = one_line_error(result, status=1)
    assert line == f"error: {out.resolve() / 'stage_1.ply'}: File too large"
    assert (out / "stage_1.ply").read_bytes() == previous
    assert json.loads((out / "report.json").read_text())["status"] == "failed"
    assert not temporaries(out)


# --- files from elsewhere are data -----------------------------------------------------


@pytest.mark.parametrize("torch_zip", [False, True], ids=["raw pickle", "torch zip"])
def test_malicious_model_file_runs_nothing(tmp_path, torch_zip):
    marker = tmp_path / "ran"
    model = plant_malicious_pickle(tmp_path / "model.pt", marker, torch_zip)
    if not torch_zip:  # the planted file is real: a plain unpickle would run it
        unsafe = f"import pickle; pickle.load(open({str(model)!r}, 'rb'))"
        subprocess.run([sys.executable, "-c", unsafe], check=True)
        assert marker.exists()
        marker.unlink()
    line = one_line_error(run_cli("extract", model, "--out", tmp_path / "x.ply"))
    assert "not a Curriculum SDF model" in line and "refused" in line
    assert not marker.exists() and not (tmp_path / "x.ply").exists()


def test_presets_are_data_never_code(tmp_path):
    marker = tmp_path / "ran"
    code = tmp_path / "code.toml"
    code.write_text(f"import os\nos.system('touch {marker}')\n")
    assert "not valid TOML" in one_line_error(run_cli("presets", "show", code))
    # Valid TOML full of shell: shown as the strings it holds.
    shell = tmp_path / "a;b $(x).toml"
    text = TINY.read_text().replace('name = "tiny"', f'name = "$(touch {marker})"')
    shell.write_text(text.replace("description = ", f'description = "`touch {marker}`; |&" #'))
    shown = run_cli("presets", "show", shell, "--json")
    assert shown.returncode == 0, shown.stderr
    assert json.loads(shown.stdout)["description"].startswith(f"`touch {marker}`")
    assert not marker.exists()


def test_interrupted_write_leaves_the_previous_file(tmp_path):
    target = tmp_path / "final.ply"
    write_ply(target, *box((0, 0, 0), (1, 1, 1)))
    previous = target.read_bytes()
    # A writer killed mid-file: a separate process writing a big mesh over the old one.
    writer = subprocess.Popen(
        [sys.executable, "-c", "import sys, numpy as np; from core.ply import write_ply; "
         "write_ply(sys.argv[1], np.ones((20_000_000, 3)), np.zeros((0, 3)))", str(target)],
        env=cli_env(), cwd=ROOT)
    deadline = time.monotonic() + 60
    while not any(t.stat().st_size > 0 for t in temporaries(tmp_path) if t.exists()):
        assert writer.poll() is None and time.monotonic() < deadline, "never saw it writing"
        time.sleep(0.001)
    writer.kill()
    writer.wait()
    assert target.read_bytes() == previous
    assert temporaries(tmp_path)  # what a kill leaves; remove_temporaries clears it
    # An error inside the block: the old file stays and the temporary goes.
    with pytest.raises(ValueError), atomic_path(target) as tmp:
        Path(tmp).write_bytes(b"ply\nhalf")
        raise ValueError
    assert target.read_bytes() == previous
    remove_temporaries(tmp_path)
    assert not temporaries(tmp_path)


@pytest.mark.parametrize("where", ["missing folder", "a folder in the way"])
def test_a_failed_write_names_the_file_asked_for_not_its_temporary(tmp_path, where):
    target = tmp_path / ("missing" if where == "missing folder" else "") / "result.json"
    if where == "a folder in the way":
        target.mkdir()
    with pytest.raises(OSError) as failure:
        write_json(target, {"a": 1})
    assert failure.value.filename == str(target)
    assert not temporaries(tmp_path)


# --- fuzz ------------------------------------------------------------------------------

FUZZ_SECONDS = 60  # per run, generous for a loaded machine; a hang is far beyond it
TOKENS = ["-1", "0", "1e309", "nan", "-inf", '"x"', "true", "[1, 2]", "{a = 1}", "[]",
          "99999999999999999999", "'''", "1979-05-27", "[[stages]]"]


def corrupt(rng: random.Random, data: bytes, text: bool) -> bytes:
    """One random corruption: a value swapped for a token, a line lost or repeated, bytes
    overwritten or inserted, or the end cut off."""
    kind = rng.randrange(5)
    if text and kind < 2:
        lines = data.split(b"\n")
        i = rng.randrange(len(lines))
        if kind == 0:
            words = lines[i].split(b" ")
            words[rng.randrange(len(words))] = rng.choice(TOKENS).encode()
            lines[i] = b" ".join(words)
        else:
            lines.insert(rng.randrange(len(lines)), lines.pop(i) if rng.random() < 0.5
                         else lines[i])
        return b"\n".join(lines)
    data = bytearray(data)
    if kind == 2:
        data[rng.randrange(len(data))] = rng.randrange(256)
    elif kind == 3:
        at = rng.randrange(len(data))
        data[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
    else:
        del data[rng.randrange(len(data)):]
    return bytes(data)


def ends_cleanly(result: subprocess.CompletedProcess, what: str) -> bool:
    """Exit 0, or exit 2 with one ``error:`` line (1 would be an internal error: a bug)."""
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    if result.returncode == 0:
        return True
    assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), (
        what, result.returncode, result.stderr[-2000:])
    return False


def test_fuzz_corrupt_presets_and_meshes(tmp_path, tiny_preset):
    rng = random.Random(20240611)
    preset = TINY.read_bytes()
    for n in range(16):
        path = tmp_path / f"fuzz{n}.toml"
        path.write_bytes(corrupt(rng, preset, text=True))
        # In this process: reading a preset is no process's matter (no crash, no hang).
        result = run_here("presets", "show", path, "--json")
        if ends_cleanly(result, path.read_bytes()):
            assert json.loads(result.stdout)["stages"]

    ply = tmp_path / "torus.ply"
    write_ply(ply, *torus(12, 8))
    bases = {".obj": write_obj(tmp_path / "torus.obj", *torus(12, 8)).read_bytes(),
             ".ply": ply.read_bytes()}
    fitted = None
    # At least 8, then on to the first that is still a mesh: most corruptions are refused.
    for n in range(40):
        if fitted and n >= 8:
            break
        suffix = rng.choice(sorted(bases))
        mesh = tmp_path / f"fuzz{n}{suffix}"
        mesh.write_bytes(corrupt(rng, bases[suffix], text=suffix == ".obj"))
        out = tmp_path / f"fuzz{n}.npz"
        result = run_cli("sample", mesh, "--points", "200", "--out", out, timeout=FUZZ_SECONDS)
        if ends_cleanly(result, mesh.read_bytes()[:500]):
            assert np.isfinite(np.load(out)["sdf"]).all()
            fitted = fitted or mesh
    assert fitted is not None, "no corrupted mesh was still readable: the fuzz is too harsh"
    # A mesh that survived its corruption goes through a whole fit too.
    result = run_cli("fit", fitted, "--preset", tiny_preset, "--out", tmp_path / "fit",
                     "--device", "cpu", timeout=3 * FUZZ_SECONDS)
    ends_cleanly(result, fitted.read_bytes()[:500])
    assert not temporaries(tmp_path)


@pytest.mark.parametrize("layout", ["shared vertices", "triangle soup"])
def test_a_mesh_inside_out_as_a_whole_is_turned_outwards(tmp_path, layout):
    vertices, faces = awkward_mesh()
    if layout == "triangle soup":
        vertices, faces = soup(vertices, faces)
    mesh = load_mesh(write_obj(tmp_path / "inverted.obj", vertices, faces[:, ::-1]))
    assert inside_is_negative(mesh.vertices, mesh.faces)


def test_a_surface_enclosing_nothing_is_refused_before_any_folder(tmp_path):
    vertices, faces = box((0, 0, 0), (1, 1, 1))
    # Every face twice, back to back: each side's winding cancels the other's.
    mesh = write_obj(tmp_path / "double.obj", vertices, np.vstack([faces, faces[:, ::-1]]))
    out = tmp_path / "out"
    line = one_line_error(run_cli("fit", mesh, "--preset", TINY, "--out", out))
    assert line.startswith(f"error: {mesh}: the mesh encloses no volume")
    assert not out.exists()
    # An evaluation refuses it before fitting the meshes named before it, not at its turn.
    line = one_line_error(run_cli("evaluate", "builtin:sphere", mesh, "--presets", TINY,
                                  "--out", out))
    assert line.startswith(f"error: {mesh}: the mesh encloses no volume")
    assert not out.exists()


def test_a_second_fit_into_a_folder_in_use_is_refused(tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    (out / ".stage_1.ply.abc123.tmp").write_text("being written by the first fit")
    with hold_folder(out):  # what the first fit holds while it writes
        result = run_cli("fit", "builtin:sphere", "--preset", TINY, "--out", out,
                         "--overwrite")
        # Said before "already holds files … pass --overwrite", which would be no help.
        without = run_cli("fit", "builtin:sphere", "--preset", TINY, "--out", out)
    assert without.returncode == 2, without.stderr
    assert "another fit is writing to this folder" in without.stderr, without.stderr
    assert result.returncode == 2, result.stderr
    # An existing folder is taken before sampling: the refusal comes at once.
    assert "another fit is writing to this folder" in result.stderr.splitlines()[-1]
    assert "sampled" not in result.stderr
    assert [p.name for p in out.iterdir()] == [".stage_1.ply.abc123.tmp"]  # not touched


def test_a_fit_with_no_final_surface_says_so_in_its_exit_status(tmp_path):
    # A plate thinner than the 8³ grid's spacing, and no grid plane through its middle: the
    # field is positive at every grid point however well it is trained.
    mesh = write_obj(tmp_path / "plate.obj", *box((-1, -1, -0.01), (1, 1, 0.01)))
    out = tmp_path / "my out"
    result = run_cli("fit", mesh, "--preset", TINY, "--out", out, "--resolution", "8",
                     "--stage-resolution", "8")
    assert result.returncode == 1, result.stderr
    # After the stage lines, which say "no surface" too.
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: the fitted field has no surface at 8³"), result.stderr
    # Said before any training: the plate is a fraction of a cell of that grid.
    first = result.stderr.splitlines()[0]
    assert first.startswith("warning: a part of the mesh is only 0.02 thick"), result.stderr
    assert "Traceback" not in result.stderr
    assert json.loads((out / "report.json").read_text())["final"]["mesh"] is None
    assert (out / "model.pt").exists() and not (out / "final.ply").exists()
    # The command it suggests runs as pasted, from any folder: quoted, with its --out.
    command = last.split("`")[1]
    again = subprocess.run(command, shell=True, cwd=tmp_path, capture_output=True, text=True)
    assert "usage" not in again.stderr and "Traceback" not in again.stderr, again.stderr
    assert ((out / "final_16.ply").is_file()
            or again.stderr.startswith(f"error: {out / 'model.pt'}: the field has no surface"))


@pytest.mark.parametrize("damage, message", [
    (lambda p: p.update(center=torch.tensor([float("nan"), 0.0, 0.0])), "bad center"),
    (lambda p: p.update(center=torch.zeros(2, dtype=torch.float64)), "bad center"),
    (lambda p: p.update(scale=0.0), "bad scale"),
    (lambda p: p.update(precision="fp8"), "bad precision"),
    (lambda p: next(iter(p["state_dict"].values())).fill_(float("nan")),
     "bad weights: NaN or infinite values"),
    # Weights of another network: torch's own list, its first line named.
    (lambda p: p["state_dict"].update({k: torch.zeros(3, 3) for k in list(p["state_dict"])[:1]}),
     "bad weights, not of its stored network: size mismatch for "),
], ids=["nan center", "2-d center", "zero scale", "unknown precision", "nan weights",
        "weights of another width"])
def test_a_damaged_model_file_is_named_damaged(tmp_path, awkward_fit, damage, message):
    payload = torch.load(awkward_fit[0] / "model.pt", weights_only=True)
    damage(payload)
    torch.save(payload, tmp_path / "model.pt")
    line = one_line_error(run_here("extract", tmp_path / "model.pt", "--resolution", "16",
                                   "--out", tmp_path / "x.ply"))
    assert "damaged Curriculum SDF model" in line and message in line
    assert not (tmp_path / "x.ply").exists()


def test_a_cavity_facing_in_stays_a_cavity(tmp_path):
    from core.geometry import signed_distance

    outer, inner = box((-1, -1, -1), (1, 1, 1)), box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    vertices = np.vstack([outer[0], inner[0]])
    faces = np.vstack([outer[1], inner[1][:, ::-1] + 8])  # the cavity's wall faces inwards
    mesh = load_mesh(write_obj(tmp_path / "hollow.obj", vertices, faces))
    sdf = signed_distance(mesh.vertices, mesh.faces, np.array([[0.75, 0, 0], [0.0, 0, 0]]))
    assert sdf[0] < 0 < sdf[1]  # the shell is inside, the cavity outside


def test_a_mesh_far_from_the_origin_keeps_its_shape_in_ply(tmp_path):
    import trimesh

    vertices, faces = box((0, 0, 0), (1, 1, 1))
    vertices[:, 1] *= 1 / 3  # thirds: not exact in float32 or float64
    for offset, kind in ((0.0, "float"), (1e6, "double")):
        path = tmp_path / f"box{offset:g}.ply"
        write_ply(path, vertices + offset, faces)
        assert f"property {kind} x".encode() in path.read_bytes()[:200]
        back, _ = read_ply(path)
        # float32 would move a vertex at 1e6 by up to 1/32: a sixth of this box's size.
        np.testing.assert_allclose(back - offset, vertices, atol=1e-6)
        other = trimesh.load(path, process=False)  # other tools read it too
        np.testing.assert_allclose(np.asarray(other.vertices) - offset, vertices, atol=1e-6)


def test_a_folder_holding_only_a_lock_file_counts_as_empty_when_removed(tmp_path):
    # Windows' hold_folder leaves its lock file: a fit refused before writing must still
    # take away the folder it made, and only one with nothing else in it.
    from core.fileutil import LOCK_NAME, remove_if_empty

    locked = tmp_path / "locked"
    locked.mkdir()
    (locked / LOCK_NAME).write_bytes(b"")
    remove_if_empty(locked)
    assert not locked.exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / LOCK_NAME).write_bytes(b"")
    (kept / "notes.txt").write_text("mine")
    remove_if_empty(kept)
    assert sorted(p.name for p in kept.iterdir()) == sorted([LOCK_NAME, "notes.txt"])
    remove_if_empty(tmp_path / "gone")  # nothing to do, and no error


def test_read_ply_reads_any_ply_and_says_where_a_damaged_one_fails(tmp_path):
    # One header parser for this tool's files and every other's: read_ply is not limited to
    # the binary triangles write_ply writes.
    quad = tmp_path / "quad.ply"
    quad.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
                    "property float y\nproperty float z\nelement face 1\n"
                    "property list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    vertices, faces = read_ply(quad)
    assert vertices.dtype == np.float64 and faces.dtype == np.int64
    assert vertices.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    assert faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    cut = tmp_path / "cut.ply"
    truncated_ply(cut)
    with pytest.raises(UserError) as err:
        read_ply(cut)
    assert str(err.value) == (f"{cut}: cannot read mesh: the file seems cut short (it ends in "
                              "face 11 of 12)")


@pytest.mark.parametrize("module, package, command", [
    ("igl", "libigl", ["fit", "{mesh}", "--preset", "{tiny}", "--out", "{out}"]),
    ("matplotlib", "matplotlib", ["evaluate", "builtin:sphere", "--presets", "{tiny}",
                                  "--scale-steps", "0.3", "--out", "{out}"]),
    # Needed already to read the arguments (the subcommands' modules import it).
    ("numpy", "numpy", ["presets", "show", "paper"]),
], ids=["fit without libigl", "evaluate without matplotlib", "presets without numpy"])
def test_a_python_without_a_dependency_says_which_in_one_line(tmp_path, tiny_preset, module,
                                                              package, command):
    # Python's own way to make an import fail: the module's entry set to None.
    mesh = write_obj(tmp_path / "torus.obj", *torus(12, 8))
    args = [a.format(mesh=mesh, tiny=tiny_preset, out=tmp_path / "out") for a in command]
    code = (f"import sys; sys.modules[{module!r}] = None; from core import cli; "
            f"sys.exit(cli.main({args!r}))")
    result = subprocess.run([sys.executable, "-c", code], env=cli_env(), cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert lines == [f"error: this Python ({sys.executable}) has no module {module!r}: install "
                     f"{package} into it (requirements.txt has the versions)"], result.stderr
    assert "details:" not in result.stderr
    assert not (tmp_path / "out").exists()  # said before anything was fitted


def test_a_damaged_normal_in_an_ascii_stl_is_read_without_trimesh_s_traceback(tmp_path):
    # Normals are not read from a file (each face's comes from its corners); under numpy 2
    # trimesh logged the traceback of its failed parse of them on stderr, a good run's.
    facets = [((0, 0, 0), (0, 1, 0), (1, 0, 0)), ((0, 0, 0), (1, 0, 0), (0, 0, 1)),
              ((0, 0, 0), (0, 0, 1), (0, 1, 0)), ((1, 0, 0), (0, 1, 0), (0, 0, 1))]
    lines = ["solid tetra"]
    for n, corners in enumerate(facets):
        lines += [f"facet normal 0 0 {'x' if n == 2 else 1}", "outer loop",
                  *(f"vertex {x} {y} {z}" for x, y, z in corners), "endloop", "endfacet"]
    path = tmp_path / "tetra.stl"
    path.write_text("\n".join([*lines, "endsolid tetra"]) + "\n")
    result = run_cli("sample", path, "--points", "200", "--out", tmp_path / "s.npz")
    assert result.returncode == 0
    assert len(result.stderr.splitlines()) == 1 and "200 samples" in result.stderr, result.stderr


def test_fuzz_corrupt_meshes_of_every_format_are_read_or_refused_in_one_line(tmp_path, capfd,
                                                                            caplog):
    # In this process, many corruptions of each format: each file is a mesh or one line
    # saying why not, and nothing else is printed (trimesh's log, which pytest catches
    # before it would reach stderr, numpy's warnings).
    import trimesh

    vertices, faces = torus(12, 8)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    exported = {kind: mesh.export(file_type=kind) for kind in ("stl_ascii", "stl", "off", "glb")}
    bases = {name: data.encode() if isinstance(data, str) else data for name, data in (
        ("ascii.stl", exported["stl_ascii"]), ("binary.stl", exported["stl"]),
        ("off", exported["off"]), ("glb", exported["glb"]),
        ("ascii.ply", trimesh.exchange.ply.export_ply(mesh, encoding="ascii")),
        ("binary.ply", trimesh.exchange.ply.export_ply(mesh)),
        ("obj", write_obj(tmp_path / "t.obj", vertices, faces).read_bytes()))}
    text = {"ascii.stl", "off", "ascii.ply", "obj"}
    rng = random.Random(20261214)
    outcomes = {"read": 0, "refused": 0}
    for n in range(700):
        kind = sorted(bases)[n % len(bases)]
        path = tmp_path / f"fuzz{n}.{kind.rpartition('.')[2]}"
        path.write_bytes(corrupt(rng, bases[kind], text=kind in text))
        try:
            read = load_mesh(path)
        except UserError as refusal:
            assert "\n" not in str(refusal) and str(refusal).startswith(str(path)), refusal
            outcomes["refused"] += 1
            continue
        assert np.isfinite(read.vertices).all() and len(read.faces)
        assert read.faces.min() >= 0 and read.faces.max() < len(read.vertices)
        outcomes["read"] += 1
    assert min(outcomes.values()) > 20, outcomes  # both kinds of outcome, many times
    printed = capfd.readouterr()
    assert printed.out == printed.err == "", printed.err[-2000:]
    assert not caplog.records, caplog.text[-2000:]
