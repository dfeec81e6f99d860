"""model.pt: the same bytes for the same network, and one whole line for every damaged file."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import torch

from core.errors import UserError
from core.modelfile import load_model, save_model
from core.network import SDFNetwork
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


def test_a_model_in_another_format_says_which_version_made_it(saved, tmp_path):
    from core.version import version

    payload = torch.load(saved[0], weights_only=True)
    assert payload["version"] == version() != "unknown"
    payload.update({"format": "curriculum-sdf-model/2", "version": "9.0.0"})
    newer = tmp_path / "newer.pt"
    torch.save(payload, newer)
    with pytest.raises(UserError) as caught:
        load_model(newer)
    assert str(caught.value) == (
        f"{newer}: a Curriculum SDF model in format 'curriculum-sdf-model/2', made by "
        f"Curriculum SDF 9.0.0; this one ({version()}) reads 'curriculum-sdf-model/1'")
    payload["format"] = "something-else/1"
    torch.save(payload, newer)
    with pytest.raises(UserError, match="not a Curriculum SDF model .format "):
        load_model(newer)
