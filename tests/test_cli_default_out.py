"""Which folder a fit takes and when: a fit without --out claims a new one before it
samples, a fit holds its --out from its first check, and a refusal names what holds the
folder (a fit or an evaluation)."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from core import cli
from core.errors import UserError
from core.evaluate import _MARK, EVALUATION_MARK
from core.fileutil import check_not_held, fit_status, hold_folder, write_json

from .helpers import ROOT, TINY, cli_argv, cli_env, run_cli
from .test_cli import one_line_error

# A fit whose mesh loads until a file appears: a large mesh, as slow to read as the test
# needs. It touches argv[1] once it is loading, and goes on once argv[2] exists.
SLOW_LOAD = """
import sys, time
from pathlib import Path
from core import cli
read = cli.load_input
def load_input(spec, name=None):
    Path(sys.argv[1]).touch()
    while not Path(sys.argv[2]).exists():
        time.sleep(0.05)
    return read(spec, name)
cli.load_input = load_input
sys.exit(cli.main(sys.argv[3:]))
"""

# A tetrahedron with every face doubled back to back: it loads, and encloses nothing.
DOUBLED = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
           "f 1 2 3\nf 1 4 2\nf 1 3 4\nf 2 4 3\n")


def test_fits_without_out_started_together_take_a_folder_each(tmp_path):
    first = subprocess.Popen(
        cli_argv("fit", "builtin:sphere", "--preset", TINY, "--events", "--device", "cpu"),
        cwd=tmp_path, env=cli_env(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        started = next(event for event in map(json.loads, first.stdout)
                       if event["event"] == "started")
        taken = Path(started["out_dir"])
        assert taken == (tmp_path / "out" / "fit-sphere").resolve()
        # Made and held before it samples: a second fit cannot pick the same name.
        with pytest.raises(UserError, match="another fit is writing to this folder"):
            check_not_held(taken)
        second = run_cli("fit", "builtin:sphere", "--preset", TINY, "--device", "cpu",
                         cwd=tmp_path)
        _, errors = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()
    assert first.returncode == 0, errors
    assert second.returncode == 0, second.stderr
    assert second.stderr.strip().endswith(str(taken.with_name("fit-sphere-2")))
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["fit-sphere",
                                                                    "fit-sphere-2"]
    assert {fit_status(folder) for folder in (tmp_path / "out").iterdir()} == {"complete"}


def test_a_fit_without_out_refused_after_its_folder_is_made_leaves_none(tmp_path):
    mesh = tmp_path / "doubled.obj"
    mesh.write_text(DOUBLED)
    # Refused once sampled, after the new folder (and out/) were made for it.
    line = one_line_error(run_cli("fit", mesh, "--preset", TINY, "--device", "cpu",
                                  cwd=tmp_path))
    assert line.startswith(f"error: {mesh}: the mesh encloses no volume"), line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["doubled.obj"]


def test_a_fit_holds_its_out_from_its_first_check(tmp_path):
    out = tmp_path / "fit"
    out.mkdir()
    write_json(out / "report.json", {"status": "complete"})  # an earlier fit's
    loading, go = tmp_path / "loading", tmp_path / "go"
    overwriting = subprocess.Popen(
        [sys.executable, "-c", SLOW_LOAD, loading, go, "fit", "builtin:sphere", "--preset",
         TINY, "--out", out, "--overwrite", "--device", "cpu"],
        env=cli_env(), cwd=ROOT, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(600):
            if loading.exists() or overwriting.poll() is not None:
                break
            time.sleep(0.05)
        assert loading.exists(), overwriting.communicate()[1]
        # Not "already holds files (a complete fit)": that fit's files are being replaced.
        line = one_line_error(run_cli("fit", "builtin:sphere", "--preset", TINY, "--out", out))
        assert line == (f"error: {out}: another fit is writing to this folder; wait for it or "
                        "choose another folder")
        overwriting.send_signal(signal.SIGTERM)  # stops as a cancel, before any write
        _, errors = overwriting.communicate(timeout=60)
    finally:
        if overwriting.poll() is None:
            overwriting.kill()
            overwriting.communicate()
    assert overwriting.returncode == cli.EXIT_CANCELLED, errors
    assert [p.name for p in out.iterdir()] == ["report.json"]


def test_refusals_name_an_evaluation_as_one(tmp_path):
    evaluation = tmp_path / "evaluation"
    evaluation.mkdir()
    # What an evaluation writes into its --out before its first fit.
    write_json(evaluation / EVALUATION_MARK, _MARK)
    line = one_line_error(run_cli("fit", "builtin:sphere", "--preset", TINY, "--out",
                                  evaluation))
    assert line == (f"error: {evaluation}: already holds files (an evaluation); choose another "
                    "--out or pass --overwrite")
    with hold_folder(evaluation):  # what an evaluation holds while it runs
        for argv in (["evaluate", "builtin:sphere", "--presets", TINY, "--out", evaluation],
                     ["fit", "builtin:sphere", "--preset", TINY, "--out", evaluation]):
            line = one_line_error(run_cli(*argv))
            assert line == (f"error: {evaluation}: another evaluation is writing to this "
                            "folder; wait for it or choose another folder"), argv


@pytest.mark.parametrize("command", [["fit"], ["evaluate"], ["presets", "show"]])
def test_scale_steps_help_says_its_default(command, capsys):
    with pytest.raises(SystemExit) as shown:
        cli.main([*command, "--help"])
    assert shown.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert ("--scale-steps SCALE_STEPS multiply every stage's steps (keeps the schedule's "
            "shape; default: 1)") in text


def test_a_long_file_name_leaves_room_for_a_second_default_folder(tmp_path):
    stem = "é" * 125  # 250 bytes: out/fit-<stem>-2 would be past 255
    (tmp_path / f"{stem}.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
        encoding="utf-8")
    for _ in range(2):
        result = run_cli("fit", f"{stem}.obj", "--preset", TINY, "--device", "cpu",
                         cwd=tmp_path)
        assert result.returncode == 0, result.stderr
    folders = sorted(p.name for p in (tmp_path / "out").iterdir())
    short = "fit-" + "é" * 120  # 244 bytes
    assert folders == [short, f"{short}-2"]
