"""Fixes from a new user's trial: model files, the fit's progress lines, the benchmark's checks."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
import torch

from core.errors import UserError
from core.modelfile import load_model, save_model
from core.network import SDFNetwork
from core.progress import ProgressBar
from core.samples import Normalization
from core.schedule import load_preset

from .helpers import TINY


@pytest.fixture
def saved(tmp_path):
    """A tiny untrained network saved as model.pt, and its payload as torch stores it."""
    schedule = load_preset(TINY)
    torch.manual_seed(0)
    net = SDFNetwork(schedule.network)
    norm = Normalization(center=np.array([0.5, -1.0, 2.0]), scale=0.25)
    path = tmp_path / "model.pt"
    save_model(path, net, schedule, norm, active_layers=3)
    return path, net, schedule, norm


# --- model.pt ---------------------------------------------------------------------------


def test_the_same_network_saves_to_the_same_bytes_wherever_it_goes(saved, tmp_path):
    path, net, schedule, norm = saved
    other = tmp_path / "elsewhere" / "copy.pt"
    other.parent.mkdir()
    save_model(other, net, schedule, norm, active_layers=3)
    assert path.read_bytes() == other.read_bytes()
    model = load_model(other)
    assert model.active_layers == 3 and model.normalization.scale == 0.25
    for key, value in net.state_dict().items():
        assert torch.equal(model.net.state_dict()[key], value)


def test_a_stored_schedule_that_is_invalid_is_a_damaged_model(saved, tmp_path):
    path = saved[0]
    payload = torch.load(path, weights_only=True)
    payload["schedule"] = json.dumps({**json.loads(payload["schedule"]), "stages": []})
    bad = tmp_path / "badsched.pt"
    torch.save(payload, bad)
    with pytest.raises(UserError) as caught:
        load_model(bad)
    assert str(caught.value) == (f"{bad}: damaged Curriculum SDF model (its stored schedule "
                                 "is invalid: needs at least one [[stages]] table)")


def test_a_model_cut_short_says_so_in_one_whole_sentence(saved, tmp_path):
    data = saved[0].read_bytes()
    half = tmp_path / "half.pt"
    half.write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError) as caught:
        load_model(half)
    assert str(caught.value) == (f"{half}: damaged or incomplete Curriculum SDF model "
                                 "(not a whole torch archive; was it cut short?)")


def test_a_whole_zip_that_torch_did_not_write_gets_torch_reason_without_its_source_line(
        tmp_path):
    other = tmp_path / "notes.pt"
    with zipfile.ZipFile(other, "w") as archive:
        archive.writestr("notes.txt", "not a model")
    with pytest.raises(UserError) as caught:
        load_model(other)
    # torch's reason, whatever its wording, on one line and without its C++ source line.
    message = str(caught.value)
    assert message.startswith(f"{other}: not a Curriculum SDF model (RuntimeError: ")
    assert "\n" not in message and "enforce fail" not in message


# --- progress lines -----------------------------------------------------------------------


def mesh_row(resolution: int, chamfer: float | None) -> dict:
    """The measurements of one mesh, as core.pipeline's _extract reports them."""
    found = chamfer is not None
    return {"resolution": resolution, "extract_seconds": 0.5, "vertices": 600 if found else 0,
            "faces": 1200 if found else 0, "chamfer_x1e3": chamfer,
            "mesh_accuracy": 0.0123 if found else None, "emd": 0.0456 if found else None,
            "mesh": "final.ply" if found else None}


def shown(final: dict) -> list[str]:
    stream = io.StringIO()
    bar = ProgressBar(stream)
    bar.show({"event": "stage_finished", "stage": 2, "stages": 2, "layers": 4, "fade_in": False,
              "epsilon": 0.0, "lambda": 0.1, "loss": 0.01, "train_seconds": 1.0,
              "points_per_second": 5000.0, "index": 2, "steps": 40, "no_surface": False,
              **mesh_row(128, 0.930)})
    bar.show({"event": "finished", "out_dir": "out/fit", "report": "out/fit/report.json",
              "model": "out/fit/model.pt", "final_mesh": final["mesh"],
              "no_surface": final["mesh"] is None, "total_seconds": 62.0, "final": final})
    return stream.getvalue().splitlines()


def test_the_final_mesh_gets_its_own_line_with_its_own_metrics():
    stage, final, done = shown(mesh_row(256, 0.951))
    assert "chamfer x1e3 0.9300 at 128^3" in stage
    assert final == ("final mesh at 256^3: 1,200 faces, chamfer x1e3 0.9510, "
                     "mesh accuracy 0.01230, emd 0.04560")
    assert done == "done in 1m02s: out/fit"


def test_a_final_field_without_surface_says_so_on_the_final_line():
    _, final, done = shown(mesh_row(256, None))
    assert final == "final mesh at 256^3: no surface"
    assert done.startswith("trained, with no final mesh,")
