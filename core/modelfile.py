"""The saved fit: weights, resolved schedule and normalisation in one ``model.pt``.

Only tensors, strings and numbers are stored, so loading uses
``torch.load(weights_only=True)``: a crafted file cannot run code.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
import zipfile
from dataclasses import dataclass

import numpy as np
import torch

from .errors import UserError
from .fileutil import atomic_path, check_input_file
from .network import SDFNetwork
from .samples import Normalization
from .schedule import Schedule, schedule_from_dict, schedule_to_dict
from .version import version

FORMAT = "curriculum-sdf-model/1"
_FAMILY = FORMAT.rpartition("/")[0] + "/"
_ZIP_MAGIC = b"PK\x03\x04"  # torch.save has written zip archives since torch 1.6


@dataclass
class SavedModel:
    net: SDFNetwork
    schedule: Schedule
    normalization: Normalization
    active_layers: int
    precision: str  # the number format its meshes were extracted in, so a re-extract matches


def save_model(path: str | os.PathLike, net: SDFNetwork, schedule: Schedule,
               normalization: Normalization, active_layers: int,
               precision: str = "fp32") -> None:
    payload = {
        "format": FORMAT,
        "version": version(),  # read only to explain a format this version cannot read
        "precision": precision,
        "schedule": json.dumps(schedule_to_dict(schedule)),
        "center": torch.as_tensor(np.asarray(normalization.center, dtype=np.float64)),
        "scale": float(normalization.scale),
        "active_layers": int(active_layers),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
    }
    with atomic_path(path) as tmp:
        # Given a path, torch names the archive's entries after it (the random temporary
        # name here), so two saves of the same network would differ; given a file object it
        # names them "archive", and the file depends only on what it holds.
        with open(tmp, "wb") as f:
            torch.save(payload, f)


def load_model(path: str | os.PathLike, device: torch.device | str = "cpu") -> SavedModel:
    check_input_file(path)
    with open(path, "rb") as f:
        if f.read(4) != _ZIP_MAGIC:
            raise UserError(f"{path}: not a Curriculum SDF model "
                            "(not a zip archive as torch.save writes; refused)")
    try:
        # A file cut short (an interrupted copy) keeps the zip signature but loses the
        # directory at the end; torch's reader says so in a paragraph about miniz.
        zipfile.ZipFile(path).close()
    except (zipfile.BadZipFile, OSError):
        raise UserError(f"{path}: damaged or incomplete Curriculum SDF model "
                        "(not a whole torch archive; was it cut short?)") from None
    try:
        # torch warns about pickle protocols before refusing; the refusal below says it all.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # the unpickler fails in many ways on a corrupt file
        text = str(exc).strip()
        first_line = f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__
        if text.startswith("Weights only load failed"):
            # torch goes on to suggest weights_only=False: exactly what must never happen.
            first_line = "it holds Python objects, not only tensors and numbers; refused"
        raise UserError(f"{path}: not a Curriculum SDF model ({_shortened(first_line)})") from None
    if not isinstance(payload, dict) or not str(payload.get("format", "")).startswith(_FAMILY):
        raise UserError(f"{path}: not a Curriculum SDF model (format {FORMAT!r} expected)")
    if payload["format"] != FORMAT:
        made_by = payload.get("version", "another version")
        raise UserError(f"{path}: a Curriculum SDF model in format {payload['format']!r}, "
                        f"made by Curriculum SDF {made_by}; this one ({version()}) reads "
                        f"{FORMAT!r}")
    try:
        try:
            schedule = schedule_from_dict(json.loads(payload["schedule"]), source=str(path))
        except UserError as exc:
            # The schedule's checks speak of a preset's tables; here the file is at fault.
            reason = str(exc).removeprefix(f"{path}: ")
            raise UserError(f"{path}: damaged Curriculum SDF model "
                            f"(its stored schedule is invalid: {reason})") from None
        net = SDFNetwork(schedule.network)
        try:
            net.load_state_dict(payload["state_dict"])
        except RuntimeError as exc:  # torch's list of the weights that do not fit
            lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
            raise ValueError("weights, not of its stored network: "
                             f"{_shortened((lines[1:] or lines or ['?'])[0])}") from None
        if not all(torch.isfinite(t).all() for t in net.state_dict().values()):
            raise ValueError("weights: NaN or infinite values")
        normalization = Normalization(center=payload["center"].cpu().numpy(),
                                      scale=float(payload["scale"]))
        center = np.asarray(normalization.center)
        if center.shape != (3,) or not np.isfinite(center).all():
            raise ValueError("center")
        if not (math.isfinite(normalization.scale) and normalization.scale > 0):
            raise ValueError("scale")
        active = int(payload["active_layers"])
        if not 1 <= active <= schedule.network.depth:
            raise ValueError(f"active_layers {active}")
        # Files from before the precision was stored were all extracted in fp32.
        precision = payload.get("precision", "fp32")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision {precision!r}")
    except (KeyError, TypeError, AttributeError, ValueError, RuntimeError) as exc:
        detail = f"bad {exc}" if isinstance(exc, ValueError) else type(exc).__name__
        raise UserError(f"{path}: damaged Curriculum SDF model ({detail})") from None
    net.to(device).eval()
    return SavedModel(net=net, schedule=schedule, normalization=normalization,
                      active_layers=active, precision=precision)


def _shortened(text: str, limit: int = 160) -> str:
    """``text`` without torch's C++ source location, cut at a word if longer than ``limit``."""
    text = re.sub(r"\[enforce fail at [^\]]*\]\s*\.?\s*", "", text)
    if len(text) <= limit:
        return text
    return text[:limit].rsplit(" ", 1)[0] + " …"
