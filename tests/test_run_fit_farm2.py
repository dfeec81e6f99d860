"""run_fit.py in a pipeline: two farm tasks saving into one .blend lose neither's results, a
closed stdout (``| head``) stops the run as a cancel, a cancel names the folder it keeps,
and what run_fit says is in command-line words: objects of one name told apart by their
library, advice that names options (not Blender's interface), the owner of a folder's fit,
the scene's Steps × said, warnings on stderr, shell-quoted paths.

Every run is a subprocess, all at the same time, once the scene is made.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from .conftest import tiny_schedule_toml
from .test_run_fit import ROOT, SCRIPT, TIMEOUT, assert_ok, demo_at_first_stage, python

pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

# lib_a.blend: Rock and Stone; lib_b.blend: Stone. scene.blend: a local Rock, and linked the
# Rock of lib_a and the Stone of both; meshes Box, Ball, Cube, "a b" and a_b; "Box · final", a
# result of Box; an empty instancing the collection InstSrc (InstMember); the Fits Folder
# //fits and Steps × 0.5.
MAKE_SCENE = """\
import sys, bpy
from pathlib import Path
sys.path.insert(0, sys.argv[2])
import run_fit
folder = Path(sys.argv[1])
for lib, names in (("lib_a", ("Rock", "Stone")), ("lib_b", ("Stone",))):
    bpy.ops.wm.read_homefile(use_empty=True)
    for name in names:
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2)
        bpy.context.active_object.name = name
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / f"{lib}.blend"))
bpy.ops.wm.read_homefile(use_empty=True)
results = __import__(run_fit.extension_package() + ".addon.results", fromlist=["_"])
for lib, names in (("lib_a", ["Rock", "Stone"]), ("lib_b", ["Stone"])):
    with bpy.data.libraries.load(str(folder / f"{lib}.blend"), link=True) as (_, linked):
        linked.objects = names
    for obj in linked.objects:
        bpy.context.scene.collection.objects.link(obj)
for name in ("Rock", "Box", "Ball", "Cube", "a b", "a_b"):
    bpy.ops.mesh.primitive_cube_add()
    bpy.context.active_object.name = name
box = bpy.data.objects[("Box", None)]
final = bpy.data.objects.new("Box · final", box.data.copy())
bpy.context.scene.collection.objects.link(final)
final[results.SOURCE_KEY], final[results.SOURCE_OBJECT_KEY] = "Box", box
final[results.NAME_KEY], final[results.STAGE_KEY] = final.name, 1
final[results.FINAL_KEY] = True
members = bpy.data.collections.new("InstSrc")
bpy.context.scene.collection.children.link(members)
bpy.ops.mesh.primitive_cube_add()
bpy.context.active_object.name = "InstMember"
members.objects.link(bpy.context.active_object)
bpy.context.scene.collection.objects.unlink(bpy.context.active_object)
instancer = bpy.data.objects.new("Instancer", None)
instancer.instance_type, instancer.instance_collection = "COLLECTION", members
bpy.context.scene.collection.objects.link(instancer)
settings = bpy.context.scene.curriculum_sdf
settings.fits_folder, settings.steps_scale = "//fits", 0.5
bpy.ops.wm.save_as_mainfile(filepath=str(folder / "scene.blend"))
"""

# The names of each .blend's objects, as JSON.
OBJECTS = """\
import json, sys, bpy
found = {}
for blend in sys.argv[1:]:
    bpy.ops.wm.open_mainfile(filepath=blend)
    found[blend] = sorted(o.name for o in bpy.data.objects)
print("JSON" + json.dumps(found))
"""

# The objects of the two farm tasks saving one .blend.
RACE = ("Ball", "Cube")
# Steps × 0.5 leaves the first stage 8 steps, and so a warning; the second 40.
WARNED = tiny_schedule_toml(80).replace("steps = 40", "steps = 16", 1).replace(
    "final_resolution = 32", "final_resolution = 24")
# One stage of 40 steps (Steps × 0.5).
ONE_STAGE = tiny_schedule_toml().split("[[stages]]")[0] + "[[stages]]\nsteps = 80\nlayers = 4\n"


def fake_fit(folder: Path, owner: str) -> Path:
    """``folder`` as a complete fit of the object ``owner``, as its source.json records it."""
    folder.mkdir(parents=True)
    for name in ("input.ply", "worker.log", "stage_1.ply"):
        (folder / name).write_text("x", encoding="utf-8")
    (folder / "report.json").write_text(json.dumps({"status": "complete", "stages": []}),
                                        encoding="utf-8")
    (folder / "source.json").write_text(json.dumps({"object": owner, "library": None}),
                                        encoding="utf-8")
    return folder


def start(*args: object) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, SCRIPT, *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ.copy())


def done(process: subprocess.Popen) -> subprocess.CompletedProcess:
    stdout, stderr = process.communicate(timeout=TIMEOUT)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory, slow_preset: Path) -> tuple[dict, Path]:
    folder = tmp_path_factory.mktemp("run-fit-farm2")
    made = python("-c", MAKE_SCENE, folder, ROOT)
    assert made.returncode == 0, made.stderr
    blend = folder / "scene.blend"
    shutil.copy(blend, folder / "race.blend")
    (folder / "warned.toml").write_text(WARNED, encoding="utf-8")
    (folder / "one.toml").write_text(ONE_STAGE, encoding="utf-8")
    (folder / "fits" / "a_b").mkdir(parents=True)
    (folder / "fits" / "a_b" / "source.json").write_text(
        json.dumps({"object": "a b", "library": None}), encoding="utf-8")
    fake_fit(folder / "owned", "Box")
    fake_fit(folder / "linked" / "Rock_2", "Box")
    (folder / "space dir").mkdir()
    (folder / "space dir" / "a b.obj").write_text("v 0 0 0\n", encoding="utf-8")
    race = folder / "race.blend"
    # Two farm tasks, one object each, both saving into the .blend they opened.
    started = {name: start(race, "--object", name, "--preset", folder / "warned.toml",
                           "--save", race, "--overwrite", "--export-dir", folder / name)
               for name in RACE}
    started["linked"] = start(blend, "--object", "Rock", "--object", "Rock [lib_a.blend]",
                              "--preset", folder / "one.toml", "--export-dir",
                              folder / "linked", "--overwrite")
    for name, args in {
        "result": [blend, "--object", "Box · final"],
        "instancer": [blend, "--object", "Instancer"],
        "two libraries": [blend, "--object", "Stone"],
        "fits folder": [blend, "--object", "a_b"],
        "owned": [blend, "--object", "Ball", "--export-dir", folder / "owned"],
        "folder as .blend": [folder / "space dir"],
        "mesh as .blend": [folder / "space dir" / "a b.obj"],
    }.items():
        started[name] = start(*args, "--preset", folder / "one.toml")
    # As `run_fit.py … | head -2`: its reader goes away after two lines.
    piped = start("--demo", "--preset", slow_preset, "--out", folder / "piped")
    seen = [piped.stdout.readline() for _ in range(2)]
    piped.stdout.close()
    # As `run_fit.py … 2>&1 | head -2`: stderr goes to the same reader, gone too.
    joined = subprocess.Popen([sys.executable, SCRIPT, "--demo", "--preset", slow_preset, "--out",
                               folder / "joined"], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, env=os.environ.copy())
    joined_seen = [joined.stdout.readline() for _ in range(2)]
    joined.stdout.close()
    # As `run_fit.py … 2>&-`: no stderr at all, a .blend to open (Blender's lines, which
    # go to stderr) and a contact sheet to render.
    started["no stderr"] = subprocess.Popen(
        [sys.executable, SCRIPT, blend, "--object", "Box", "--preset", folder / "one.toml",
         "--out", folder / "no stderr"], cwd=ROOT, stdout=subprocess.PIPE, text=True,
        env=os.environ.copy(), preexec_fn=lambda: os.close(2))
    # As `run_fit.py … > log` on a full disk.
    full = None
    if Path("/dev/full").exists():
        with open("/dev/full", "w") as log:
            full = subprocess.Popen(
                [sys.executable, SCRIPT, "--demo", "--preset", folder / "one.toml", "--out",
                 folder / "full log"], cwd=ROOT, stdout=log, stderr=subprocess.PIPE, text=True,
                env=os.environ.copy())
    stopped = demo_at_first_stage(folder / "stopped", slow_preset)
    stopped.send_signal(signal.SIGTERM)  # a farm's stop, as Ctrl+C
    hung_up = demo_at_first_stage(folder / "hung up", slow_preset)
    hung_up.send_signal(signal.SIGHUP)  # its ssh session's terminal closed
    results = {name: done(process) for name, process in started.items()}
    results["stopped"] = done(stopped)
    if full is not None:
        results["full log"] = done(full)
    results["hung up"] = done(hung_up)
    results["piped"] = subprocess.CompletedProcess(
        piped.args, piped.wait(timeout=TIMEOUT), "".join(seen), piped.stderr.read())
    results["joined"] = subprocess.CompletedProcess(
        joined.args, joined.wait(timeout=TIMEOUT), "".join(joined_seen), "")
    return results, folder


def objects_of(*blends: Path) -> dict[str, list[str]]:
    result = python("-c", OBJECTS, *blends)
    assert result.returncode == 0, result.stderr
    line = next(line for line in result.stdout.splitlines() if line.startswith("JSON"))
    return json.loads(line.removeprefix("JSON"))


def test_two_tasks_saving_one_blend_lose_neither_ones_results(runs) -> None:
    done, folder = runs
    race = folder / "race.blend"
    # Before, both exited 0 and the file held only the results of the task that saved last.
    assert sorted(done[name].returncode for name in RACE) == [0, 1], [done[n] for n in RACE]
    [winner] = [name for name in RACE if done[name].returncode == 0]
    [loser] = [name for name in RACE if name != winner]
    assert_ok(done[winner])
    result = done[loser]
    assert result.returncode == 1, result.stdout + result.stderr
    beside = folder / f"race.{loser}.blend"
    assert result.stderr.splitlines()[-1] == (
        f"error: --save {race}: another run wrote it while this one ran, so it is not "
        f"replaced and what that run saved stays; this run's scene is saved as {beside} "
        "instead; give each task its own --save, or fit the objects in one run")
    found = objects_of(race, beside)
    assert f"{winner} · final" in found[str(race)] and f"{loser} · final" not in found[str(race)]
    assert f"{loser} · final" in found[str(beside)]
    # No lock file or temporary left.
    assert sorted(p.name for p in folder.glob("*race*")) == sorted([race.name, beside.name])


def test_two_saves_of_one_file_take_turns(tmp_path: Path) -> None:
    import run_fit

    target, order = tmp_path / "scene.blend", []

    def second() -> None:
        with run_fit.save_lock(target):
            order.append("second")

    with run_fit.save_lock(target):
        waiting = threading.Thread(target=second)
        waiting.start()
        waiting.join(0.5)
        assert waiting.is_alive()  # it waits for the first save
        order.append("first")
    waiting.join(10)
    assert order == ["first", "second"]
    assert not list(tmp_path.iterdir())  # the lock file goes with the last holder


def test_the_scenes_steps_scale_is_said_and_warnings_go_to_stderr(runs) -> None:
    result = runs[0]["Ball"]
    # Before, the scene's Steps × scaled an explicit --preset silently, and the warning of
    # the stage it left short was on stdout.
    assert "Ball: fitting with preset warned (Steps × 0.5 from the scene)" in (
        result.stdout.splitlines())
    warning = "warning: Steps × 0.5 leaves 1 of 2 stages with under 10 steps (stage 1: 8 of 16)"
    assert [line for line in result.stderr.splitlines() if line.startswith(warning)]
    assert "warning:" not in result.stdout


def test_a_local_and_a_linked_object_of_one_name_are_each_fitted(runs) -> None:
    result, folder = runs[0]["linked"], runs[1]
    assert_ok(result)
    lines = result.stdout.splitlines()
    # Before, "a local and a linked object have this name; select the one to fit and leave
    # out --object": no way to fit either from the command line.
    for name, subfolder, library in (("Rock", "Rock", None),
                                     ("Rock [lib_a.blend]", "Rock_2", folder / "lib_a.blend")):
        record = json.loads((folder / "linked" / subfolder / "source.json").read_text("utf-8"))
        assert record == {"object": "Rock", "library": library and str(library)}
        summary = next(line for line in lines if line.startswith(f"{name}: 1 stage object"))
        # Before, "1 stage objects".
        assert summary.startswith(f"{name}: 1 stage object + final in collection")
    # --overwrite into a folder holding another object's fit: said, not silent.
    assert summary.endswith(f"job folder {folder / 'linked' / 'Rock_2'}; replaced the fit of "
                            "Box that the folder held")


REFUSALS = {
    "result": "error: Box · final is a result of fitting Box; pass --object Box to fit it again",
    "instancer": "error: Instancer instances collection 'InstSrc'; fit one of its objects "
                 "(--object InstMember), or use Object > Apply > Make Instances Real first",
    "two libraries": "error: --object Stone: objects linked from 2 library files have this "
                     "name; pass --object 'Stone [lib_a.blend]' or --object 'Stone "
                     "[lib_b.blend]'",
    "fits folder": "error: {dir}/fits/a_b: holds the fit of a b; choose another Fits Folder "
                   "(the scene's setting), or pass --export-dir DIR or --out DIR",
    "owned": "error: --export-dir {dir}/owned: already holds files (a complete fit of Box); "
             "choose another --export-dir or pass --overwrite",
    "folder as .blend": "error: {dir}/space dir: is a folder, not a .blend file",
    "mesh as .blend": "error: {dir}/space dir/a b.obj: a mesh file, not a .blend; fit it with "
                      "--mesh {quoted}",
}


@pytest.mark.parametrize("case", list(REFUSALS))
def test_refusals_say_what_to_do_in_command_line_words(runs, case: str) -> None:
    result, folder = runs[0][case], runs[1]
    assert result.returncode == 2, result.stdout + result.stderr
    quoted = shlex.quote(str(folder / "space dir" / "a b.obj"))
    assert result.stderr.splitlines()[-1] == REFUSALS[case].format(dir=folder, quoted=quoted)


def test_a_closed_stdout_stops_the_run_as_a_cancel(runs) -> None:
    result, meshes = runs[0]["piped"], runs[1] / "piped" / "meshes"
    # Before: "error: Suzanne: internal error while applying worker output: [Errno 32]
    # Broken pipe", exit 1, though the report said cancelled.
    assert result.returncode == 141, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and "error" not in result.stderr
    assert result.stderr.splitlines()[-1] == "cancelled: stdout was closed (broken pipe)"
    report = json.loads((meshes / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "cancelled"
    assert result.stderr.splitlines()[-2] == (
        f"Suzanne: cancelled with {len(report['stages'])} of 2 stages done; job folder "
        f"{meshes} keeps {'their meshes and ' if report['stages'] else ''}report.json")
    assert [p.name for p in meshes.parent.iterdir()] == ["meshes"]  # nothing saved


def test_a_reader_gone_from_stdout_and_stderr_at_once_is_a_cancel_too(runs) -> None:
    # Before, the last line to stderr broke too: a traceback nobody saw, and exit 1.
    result, meshes = runs[0]["joined"], runs[1] / "joined" / "meshes"
    assert result.returncode == 141, result.stdout
    assert json.loads((meshes / "report.json").read_text(encoding="utf-8"))["status"] == (
        "cancelled")


def test_a_run_without_stderr_writes_every_output(runs) -> None:
    # Before, the contact sheet's render failed on flushing a stderr that is not there.
    result, out = runs[0]["no stderr"], runs[1] / "no stderr"
    assert result.returncode == 0, result.stdout
    assert (out / "scene.blend").is_file() and (out / "contact_sheet.png").is_file()
    assert "Traceback" not in result.stdout
    # Every line of the run on stdout (before, once the .blend was open, none: a copy of
    # stdout had landed on the closed descriptor 2), and none of Blender's.
    lines = result.stdout.splitlines()
    assert lines[0].startswith("Box: fitting with preset one")
    assert f"scene: {out / 'scene.blend'}" in lines
    assert not [line for line in lines if "Read blend" in line]


def test_a_log_on_a_full_disk_costs_the_log_not_the_run(runs) -> None:
    if "full log" not in runs[0]:
        pytest.skip("no /dev/full")
    # Before, a traceback at the first line and exit 1.
    result, out = runs[0]["full log"], runs[1] / "full log"
    assert result.returncode == 0, result.stderr
    assert result.stderr.splitlines() == [
        "warning: stdout cannot be written (No space left on device); the run goes on "
        "without it"]
    assert (out / "scene.blend").is_file() and (out / "contact_sheet.png").is_file()


def test_a_hang_up_stops_the_run_as_a_cancel(runs) -> None:
    # Before, exit 129 with no word, and report.json said failed ("the reader of the events
    # went away").
    result, meshes = runs[0]["hung up"], runs[1] / "hung up" / "meshes"
    assert result.returncode == 130, result.stdout + result.stderr
    assert result.stderr.splitlines() == ["cancelled"]
    assert json.loads((meshes / "report.json").read_text(encoding="utf-8"))["status"] == (
        "cancelled")


def test_a_cancel_names_the_folder_that_keeps_the_stages(runs) -> None:
    result, meshes = runs[0]["stopped"], runs[1] / "stopped" / "meshes"
    assert result.returncode == 130, result.stdout + result.stderr
    assert result.stderr.splitlines() == ["cancelled"]
    # Before, only "cancelled".
    assert result.stdout.splitlines()[-1:] == [
        f"Suzanne: cancelled with 1 of 2 stages done; job folder {meshes} keeps their meshes "
        "and report.json"]


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs a pseudo-terminal")
def test_a_terminal_that_closes_stops_the_run_as_a_cancel(tmp_path: Path,
                                                          slow_preset: Path) -> None:
    import pty

    # Its terminal gone, writes to it fail (EIO), not only its SIGHUP comes: before, the
    # cancel's last line raised, and the run ended as a bug, exit 1.
    out = tmp_path / "hung up"
    pid, terminal = pty.fork()
    if pid == 0:  # the child: run_fit at a terminal
        os.execv(sys.executable, [sys.executable, str(SCRIPT), "--demo", "--preset",
                                  str(slow_preset), "--out", str(out)])
    seen = b""
    while b"sampled" not in seen:
        seen += os.read(terminal, 1024)
    os.close(terminal)  # the kernel hangs the session up
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 130
    report = json.loads((out / "meshes" / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "cancelled"


def test_a_stop_before_the_worker_began_leaves_no_folder_it_made(tmp_path: Path,
                                                                  slow_preset: Path) -> None:
    # --out a/b in an empty folder makes a too: before, a stayed, empty.
    process = subprocess.Popen(
        [sys.executable, SCRIPT, "--demo", "--preset", slow_preset, "--out",
         tmp_path / "a" / "b"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, env=os.environ.copy())
    deadline = time.monotonic() + TIMEOUT
    while not (tmp_path / "a" / "b" / "meshes" / "worker.log").exists():
        assert time.monotonic() < deadline and process.poll() is None
        time.sleep(0.02)
    process.send_signal(signal.SIGTERM)  # its worker is still starting: no report yet
    _, stderr = process.communicate(timeout=TIMEOUT)
    assert process.returncode == 130, stderr
    assert list(tmp_path.iterdir()) == []
