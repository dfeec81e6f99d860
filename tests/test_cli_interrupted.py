"""A fit killed where it cannot say so (SIGKILL): its report.json still says "running", and
whatever reads the folder tells it from a live fit by the folder's lock."""

import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from core.errors import UserError
from core.extraction import Surface
from core.fileutil import fit_status, hold_folder, read_report, write_json
from core.geometry import Normalization
from core.pipeline import write_extraction

from .helpers import ROOT, TINY, cli_env, run_cli, start_fit
from .test_cli import one_line_error

# Another process that holds the folder it is given until its stdin closes.
HOLDER = """
import sys
from pathlib import Path
from core.fileutil import hold_folder
with hold_folder(Path(sys.argv[1])):
    print(flush=True)
    sys.stdin.read()
"""


def test_a_fit_killed_by_sigkill_reads_as_interrupted(tmp_path, slow_preset):
    out = tmp_path / "fit"
    process = start_fit(out, slow_preset)
    try:
        # Up to stage 1's mesh; stage 2 then trains for minutes.
        for line in process.stdout:
            if json.loads(line)["event"] == "stage_finished":
                break
        assert fit_status(out) == "running"  # alive: it holds the folder
        busy = one_line_error(run_cli("fit", "builtin:sphere", "--preset", TINY, "--out", out))
        assert "another fit is writing to this folder" in busy
        process.send_signal(signal.SIGKILL)
        assert process.wait(timeout=30) == -signal.SIGKILL
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        process.stdout.close()

    report = read_report(out)
    assert report["status"] == "running" and len(report["stages"]) == 1  # as it was left
    assert fit_status(out) == "interrupted"
    refused = one_line_error(run_cli("fit", "builtin:sphere", "--preset", TINY, "--out", out))
    assert refused == (f"error: {out}: already holds files (a fit that was interrupted: its "
                       "report.json says running, but no process is writing there); choose "
                       "another --out or pass --overwrite")
    # The report is left as the fit wrote it (see fit_status): the next fit replaces it.
    assert read_report(out) == report


def test_fit_status_is_the_reports_but_for_a_running_one_nobody_holds(tmp_path):
    assert fit_status(tmp_path) is None  # no report
    write_json(tmp_path / "report.json", ["not", "a", "fit's"])
    assert fit_status(tmp_path) is None
    for status in ("complete", "cancelled", "failed"):
        write_json(tmp_path / "report.json", {"status": status})
        assert fit_status(tmp_path) == status
    write_json(tmp_path / "report.json", {"status": "running"})
    assert fit_status(tmp_path) == "interrupted"
    assert fit_status(str(tmp_path)) == "interrupted"  # a script's path may be a str
    # A process holding the folder itself is not the fit that wrote it: that one is gone.
    with hold_folder(tmp_path):
        assert fit_status(tmp_path) == "interrupted"
    # Held by another process, it is running.
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(tmp_path)], env=cli_env(), cwd=ROOT,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        holder.stdout.readline()
        assert fit_status(tmp_path) == "running"
    finally:
        holder.communicate("")


def test_extract_writes_no_fit_mesh_into_a_folder_a_fit_holds_before_its_report(tmp_path):
    # A fit that has not written its report yet (still sampling) holds its folder.
    surface = Surface(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], float),
                      np.array([[0, 1, 2]]))
    norm = Normalization(np.zeros(3), 1.0)
    (tmp_path / "model.pt").write_bytes(b"")

    def write(name):
        return write_extraction(tmp_path / name, tmp_path / "model.pt", surface, norm, 16, 0.1,
                                "fp32")

    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(tmp_path)], env=cli_env(), cwd=ROOT,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        holder.stdout.readline()
        for name in ("final.ply", "stage_1.ply", "FINAL.PLY"):
            with pytest.raises(UserError, match="another fit is writing to this folder"):
                write(name)
        assert write("mine.ply") is False  # no name a fit writes
    finally:
        holder.communicate("")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.ply", "model.pt"]
