"""Curriculum schedules: presets as TOML data, resolved onto defaults and validated.

A preset file holds ``[[stages]]`` tables plus optional ``[network]``, ``[training]``,
``[sampling]`` and ``[extraction]`` tables; every key it leaves out takes the default below.
Errors name the file, the stage and the field, since a user editing TOML needs all three.
Torch-free: the Blender add-on reads presets with this module inside Blender.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

from .errors import UserError
from .fileutil import check_input_file

BUILTIN_DIR = Path(__file__).resolve().parent.parent / "presets"
WEIGHT_DIRECTIONS = ("up", "keep", "down")
PRECISIONS = ("auto", "fp32", "bf16")
MIN_RESOLUTION, MAX_RESOLUTION = 8, 1024  # marching-cubes grid points per axis
# 800 MB of samples in the file, about 7 GB while sampling (measured, 98 s): more does not
# fit a laptop's memory.
MAX_SAMPLES = 50_000_000
# Per stage: 10 M steps of the paper's network take months on a GPU, so a larger count is a
# typo, and one near 2**63 overflows the loss history's allocation.
MAX_STEPS = 10_000_000
MAX_SEED = 2**31 - 1  # a Blender integer property's range, so a seed works everywhere
# A stage scaled to fewer steps hardly trains: its fade-in and the learning rate's decay
# move in whole steps, and 1e-9 rounds every stage up to a single step.
FEW_STEPS = 10


@dataclass(frozen=True)
class Stage:
    steps: int
    layers: int
    fade_in: bool = False
    epsilon: float = 0.0
    lam: float = 0.0


@dataclass(frozen=True)
class NetworkSettings:
    width: int = 512
    depth: int = 8
    skip_layer: int = 4  # hidden layer whose input gets xyz again; 0 disables
    dropout: float = 0.2
    weight_norm: bool = True
    latent_size: int = 0


@dataclass(frozen=True)
class TrainingSettings:
    batch: int = 16384
    lr: float = 5e-4
    lr_decay: float = 0.5
    lr_decay_every: int = 500
    delta: float = 0.1
    hard: str = "up"
    semi_hard: str = "up"
    easy: str = "down"
    balance: bool = True  # half positive, half negative samples per batch, as DeepSDF
    precision: str = "auto"


@dataclass(frozen=True)
class SamplingSettings:
    points: int = 500_000
    near_std: tuple[float, ...] = (0.0707, 0.0224)
    uniform_fraction: float = 0.06


@dataclass(frozen=True)
class ExtractionSettings:
    resolution: int = 128  # stage meshes
    final_resolution: int = 256


@dataclass(frozen=True)
class Schedule:
    name: str
    stages: tuple[Stage, ...]
    network: NetworkSettings = field(default_factory=NetworkSettings)
    training: TrainingSettings = field(default_factory=TrainingSettings)
    sampling: SamplingSettings = field(default_factory=SamplingSettings)
    extraction: ExtractionSettings = field(default_factory=ExtractionSettings)
    description: str = ""
    source: str = ""
    # The preset file it was loaded from; None for a built-in. A file is named by its stem,
    # so a copy of paper.toml is "paper" too: this is what tells the two apart.
    file: str | None = None

    @property
    def total_steps(self) -> int:
        return sum(stage.steps for stage in self.stages)


_SECTIONS = {
    "network": NetworkSettings,
    "training": TrainingSettings,
    "sampling": SamplingSettings,
    "extraction": ExtractionSettings,
}
# TOML key → dataclass field, where Python reserves the natural name.
_STAGE_KEYS = {"steps": "steps", "layers": "layers", "fade_in": "fade_in", "epsilon": "epsilon",
               "lambda": "lam"}


USER_PRESETS_VARIABLE = "CURRICULUM_SDF_USER_PRESETS"


def user_preset_dir() -> Path | None:
    """The folder CURRICULUM_SDF_USER_PRESETS names, made or not; None where it is not set."""
    value = os.environ.get(USER_PRESETS_VARIABLE)
    return Path(value) if value else None


def builtin_preset_names() -> set[str]:
    return {path.stem for path in BUILTIN_DIR.glob("*.toml") if path.is_file()}


def preset_folders(user_dir: str | os.PathLike | None = None) -> list[Path]:
    """Where a preset name is looked up, in order; the first folder with NAME.toml wins.

    The built-ins first, so a user file named like one cannot change what `paper` means;
    then the folder CURRICULUM_SDF_USER_PRESETS names, the one a user sets for this run
    (a render farm's, a studio's); then ``user_dir``, the caller's own (the add-on's, where
    Save Preset writes). The command line, the add-on and run_fit all look up through here.
    Absolute, as the add-on's worker, handed the file found, runs in another folder.
    """
    folders = [BUILTIN_DIR]
    for folder in (user_preset_dir(), user_dir or None):
        # One folder named twice (the variable set to the add-on's) is listed once.
        if folder is not None and not any(same_folder(folder, f) for f in folders):
            folders.append(Path(os.path.abspath(folder)))
    return folders


def same_folder(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two spellings (links, case on a disk that ignores it) name one folder."""
    return os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b))


def list_presets(user_dir: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """Every preset file of :func:`preset_folders`, in their order: name, path, description,
    builtin, usable (False for a file that one of the same name in an earlier folder
    hides), hidden_by (that file, else None), valid (False for a file that does not load;
    its description says why)."""
    found = []
    first: dict[str, Path] = {}  # each name's file, as a lookup finds it
    for folder in preset_folders(user_dir):
        if not folder.is_dir():
            continue
        builtin = folder == BUILTIN_DIR
        for path in sorted(p for p in folder.glob("*.toml") if p.is_file()):
            description, valid = _described(path)
            winner = first.setdefault(path.stem, path)
            usable = winner == path
            if not usable:
                by = ("a built-in preset" if winner.parent == BUILTIN_DIR
                      else f"{winner}, found first,")
                description = f"(ignored: {by} has this name; rename {path.name})"
            found.append({"name": path.stem, "path": str(path), "description": description,
                          "builtin": builtin, "usable": usable,
                          "hidden_by": None if usable else str(winner), "valid": valid})
    return found


# Each listed file's description and whether it loads, by its path, with the stat they were
# read at: the add-on's menu lists every preset on each redraw, and parsing fifty files took
# about 0.15 s there each time.
_descriptions: dict[Path, tuple[tuple[int, ...], str, bool]] = {}


def _described(path: Path) -> tuple[str, bool]:
    """The description of the preset file ``path`` and whether it loads (else why not),
    read again only when its size, times or inode changed (an edit, a save replacing it)."""
    try:
        st = path.stat()
        stamp = (st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)
    except OSError:  # gone since it was listed: loading it says so
        stamp = ()
    cached = _descriptions.get(path)
    if cached is not None and stamp and cached[0] == stamp:
        return cached[1], cached[2]
    try:
        described = load_preset(path).description, True
    except UserError as exc:
        described = f"(invalid: {exc})", False
    if stamp:
        _descriptions[path] = (stamp, *described)
    return described


def is_preset_path(text: str) -> bool:
    """Whether ``text`` names a preset file rather than a preset by name."""
    return text.lower().endswith(".toml") or "/" in text or os.sep in text


def find_preset(name: str, user_dir: str | os.PathLike | None = None) -> Path | None:
    """The file the preset ``name`` is, or None: a file test per folder, no listing (the
    add-on's panel asks on each redraw)."""
    for folder in preset_folders(user_dir):
        if (folder / f"{name}.toml").is_file():
            return folder / f"{name}.toml"
    return None


def where_looked(name: str, user_dir: str | os.PathLike | None = None) -> str:
    """Where :func:`find_preset` looked for ``name``, for a "not found" message: every
    folder in order, what it is, and how to add one where the variable is not set."""
    where = []
    for folder in preset_folders(user_dir):
        marks = ["built-in"] if folder == BUILTIN_DIR else []
        if user_preset_dir() is not None and same_folder(folder, user_preset_dir()):
            marks.append(USER_PRESETS_VARIABLE)
        if not folder.is_dir():
            marks.append("not a folder")
        where.append(f"{folder} ({', '.join(marks)})" if marks else str(folder))
    listed = where[0] if len(where) == 1 else f"{', '.join(where[:-1])} or {where[-1]}"
    unset = f"; {USER_PRESETS_VARIABLE} is not set" if user_preset_dir() is None else ""
    return f"no {name}.toml in {listed}{unset}"


def resolve_preset_path(name_or_path: str | os.PathLike,
                        user_dir: str | os.PathLike | None = None) -> Path:
    text = str(name_or_path)
    candidate = Path(text)
    if is_preset_path(text):
        # Absolute, because the worker that reads it again runs in another folder.
        return check_input_file(candidate, "preset file").resolve()
    found = find_preset(text, user_dir)
    if found is not None:
        return found
    listed = [p for p in list_presets(user_dir) if p["usable"]]
    names = ", ".join(p["name"] for p in listed if p["valid"])
    # Marked as `presets` lists them: a file that does not load is no choice, but it is
    # there, and may be the one meant.
    invalid = ", ".join(p["name"] for p in listed if not p["valid"])
    also = f"; invalid: {invalid} (python -m core presets says why)" if invalid else ""
    raise UserError(f"unknown preset {text!r} ({where_looked(text, user_dir)}; "
                    f"available: {names}{also})")


def load_preset(name_or_path: str | os.PathLike,
                user_dir: str | os.PathLike | None = None) -> Schedule:
    """Load a built-in or user preset by name, or any TOML file by path."""
    path = resolve_preset_path(name_or_path, user_dir)
    try:
        # utf-8-sig: a byte-order mark (Windows Notepad writes one) is no TOML, nor an error.
        data = tomllib.loads(path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read preset ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None
    # Named by its file, as it is found and listed: a copy of paper.toml that still says
    # name = "paper" inside must not report itself as the built-in. One in another folder
    # is "paper" by its file name alone, so its file goes with it. Its name key is checked
    # all the same: Save Preset writes one, and a file is one format wherever it is read.
    builtin = path.parent.samefile(BUILTIN_DIR)
    schedule = schedule_from_dict(data, source=str(path),
                                  file=None if builtin else str(path.resolve()))
    return dataclasses.replace(schedule, name=path.stem)


def schedule_from_dict(data: dict[str, Any], source: str = "preset",
                       file: str | None = None) -> Schedule:
    """Build and validate a Schedule from parsed TOML (or the JSON of ``schedule_to_dict``);
    ``file``: the preset file it came from, None for a built-in (``Schedule.file``)."""
    where = source
    allowed = {"name", "description", "stages", *_SECTIONS}
    _reject_unknown(data, allowed, where)
    for key in ("name", "description"):
        if not isinstance(data.get(key, ""), str):
            raise UserError(f"{where}: {key}: must be a string (got {data[key]!r})")
    name, description = data.get("name", "custom"), data.get("description", "")
    sections = {key: _section(data.get(key, {}), cls, f"{where}: [{key}]")
                for key, cls in _SECTIONS.items()}
    raw_stages = data.get("stages")
    if not isinstance(raw_stages, list) or not raw_stages:
        raise UserError(f"{where}: needs at least one [[stages]] table")
    stages = tuple(_stage(raw, f"{where}: stage {k}") for k, raw in enumerate(raw_stages, 1))
    schedule = Schedule(name=name, stages=stages, description=description, source=source,
                        file=file, **sections)
    _validate(schedule, where)
    return schedule


def schedule_to_dict(schedule: Schedule) -> dict[str, Any]:
    """The fully resolved schedule as plain data (TOML/JSON keys, stages as a list)."""
    out: dict[str, Any] = {"name": schedule.name, "description": schedule.description}
    for key in _SECTIONS:
        section = dataclasses.asdict(getattr(schedule, key))
        out[key] = {k: list(v) if isinstance(v, tuple) else v for k, v in section.items()}
    out["stages"] = [
        {toml_key: getattr(stage, attr) for toml_key, attr in _STAGE_KEYS.items()}
        for stage in schedule.stages
    ]
    return out


def replace_settings(schedule: Schedule, section: str, **changes: Any) -> Schedule:
    """A copy with some settings of one section changed, validated like a file."""
    data = schedule_to_dict(schedule)
    data[section].update(changes)
    return schedule_from_dict(data, source=schedule.source or schedule.name, file=schedule.file)


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` (``stages.key`` sets every stage, ``stages.N.key`` the N-th);
    values are TOML literals."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise UserError(f"override {text!r}: expected section.key=value, e.g. training.easy=keep")
    path, raw = text.split("=", 1)
    section, key = path.split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word such as keep or up
    return section.strip(), key.strip(), value


def apply_overrides(schedule: Schedule, overrides: list[str], scale_steps: float = 1.0,
                    label: str | None = None) -> Schedule:
    """``schedule`` with ``--set`` overrides and every stage's steps scaled, validated like
    a file; ``label`` renames it. ``scale_steps`` (in (0, 100]) scales every stage's steps
    and the learning rate's decay period."""
    return _overridden(schedule, overrides, scale_steps, label)[0]


def scaled_schedule(schedule: Schedule, overrides: list[str], scale_steps: float,
                    option: str, label: str | None = None) -> tuple[Schedule, str | None]:
    """``apply_overrides`` and what to warn of, in one line or None: the result's
    ``growth_warnings`` and the warning ``_short_stages`` gives for it (``option``
    names the scaling), judged against the overridden steps before scaling: those need not
    be a valid schedule's (15M steps at 0.5 trains 7.5M), only the scaled ones must."""
    scaled, unscaled_steps = _overridden(schedule, overrides, scale_steps, label)
    warnings = [*growth_warnings(scaled), _short_stages(unscaled_steps, scaled, option,
                                                        scale_steps)]
    return scaled, "; ".join(filter(None, warnings)) or None


def _overridden(schedule: Schedule, overrides: list[str], scale_steps: float,
                label: str | None) -> tuple[Schedule, list[float]]:
    """``apply_overrides``, and each stage's steps after the overrides, before scaling."""
    check_scale_steps("--scale-steps", scale_steps)
    if not overrides and scale_steps == 1.0 and not label:
        return schedule, [stage.steps for stage in schedule.stages]
    data = schedule_to_dict(schedule)
    for text in overrides:
        section, key, value = parse_override(text)
        if section == "stages":
            stages, setting = _stages_named(data["stages"], key, text)
            for stage in stages:
                stage[setting] = value
        elif section in data and isinstance(data[section], dict):
            data[section][key] = value
        else:
            raise UserError(f"override {text!r}: unknown section {section!r}")
    unscaled_steps = [stage["steps"] for stage in data["stages"]]
    # What changed the preset, for a refusal to name: a Steps × that made a stage too long
    # is no override.
    changes = [*(["+ overrides"] if overrides else []),
               *([f"steps × {scale_steps:g}"] if scale_steps != 1.0 else [])]
    source = schedule.source or schedule.name
    source += f" ({', '.join(changes)})" if changes else ""
    for k, steps in enumerate(unscaled_steps, 1):
        # Before scaling, which makes any number of steps at least 1: a stage of none is a
        # mistake at every Steps ×, not only at 1.
        _check(not _is_number(steps) or steps >= 1, f"{source}: stage {k}: steps",
               f"must be 1..{MAX_STEPS} (got {steps})")
    if scale_steps != 1.0:  # what this changes, scaled_settings lists
        for stage in data["stages"]:
            if _is_number(stage["steps"]):
                stage["steps"] = max(1, round(stage["steps"] * scale_steps))
        # The decay period stretches with a longer fit, which would otherwise decay the
        # learning rate to nothing (4x paper: 16 halvings), but does not shrink with a
        # shorter one: a fit cut short is still far from converged, and halving its rate
        # early costs more than fine-tuning gains (the README's evaluation: a quarter of
        # paper's steps at a quarter of its period doubled the mean Chamfer distance).
        training = data["training"]
        if _is_number(training["lr_decay_every"]):
            training["lr_decay_every"] = round(training["lr_decay_every"] * max(1.0, scale_steps))
    if label:
        data["name"] = label
    scaled = schedule_from_dict(data, source=source, file=schedule.file)
    return scaled, unscaled_steps


def scaled_settings(schedule: Schedule) -> list[str]:
    """Every setting a step scale changes (``_overridden``), as ``--set`` texts holding
    ``schedule``'s values: a worker given them trains its steps without scaling again."""
    return [*(f"stages.{k}.steps={stage.steps}" for k, stage in enumerate(schedule.stages, 1)),
            f"training.lr_decay_every={schedule.training.lr_decay_every}"]


def _is_number(value: object) -> bool:
    """Whether scaling may multiply ``value``: what is no number is left for validation to
    refuse by its setting's name, not to fail as an internal error."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def growth_warnings(schedule: Schedule) -> list[str]:
    """One line per stage that adds more than one layer: a fade-in blends in one, so the
    others start at full strength from their random weights, which can undo what the
    network had learned (Chamfer 17.8 → 85.6 in a user's trial; a torus at preview's size
    came out no worse)."""
    return [f"stage {k} adds {after.layers - before.layers} layers at once ({before.layers} → "
            f"{after.layers}), which start at full strength from random weights; to grow "
            "gently, add one layer a stage with fade_in = true"
            for k, (before, after) in enumerate(pairwise(schedule.stages), 2)
            if after.layers > before.layers + 1]


def _short_stages(unscaled_steps: list[float], scaled: Schedule, label: str,
                  scale_steps: float) -> str | None:
    """What to say when scaling by ``scale_steps`` (the option ``label``) cut a stage to
    under FEW_STEPS steps in ``scaled`` (its steps before scaling ``unscaled_steps``), or None
    when it cut none."""
    short = [(k, before, after.steps) for k, (before, after)
             in enumerate(zip(unscaled_steps, scaled.stages, strict=True), 1)
             if after.steps < min(FEW_STEPS, before)]
    if not short:
        return None
    enough = max(min(FEW_STEPS, before) / before for _, before, _ in short)
    listed = ", ".join(f"stage {k}: {after} of {before}" for k, before, after in short)
    return (f"{label} {scale_steps:g} leaves {len(short)} of {len(scaled.stages)} stages with "
            f"under {FEW_STEPS} steps ({listed}), too few to train; {label} "
            f"{enough:.2g} or more avoids it")


def _stages_named(stages: list[dict[str, Any]], key: str, text: str
                  ) -> tuple[list[dict[str, Any]], str]:
    """The stages a ``stages.`` override sets, and the setting: ``stages.KEY`` every one,
    ``stages.N.KEY`` the N-th (from 1, as ``presets show`` numbers them)."""
    number, dot, setting = key.rpartition(".")
    if not dot:
        if key.isdigit():  # stages.2=3: a stage, but which of its settings?
            raise UserError(f"override {text!r}: name the setting too, e.g. "
                            f"stages.{key}.lambda=0.3")
        return stages, setting
    if not (number.isdigit() and 1 <= int(number) <= len(stages)):
        raise UserError(f"override {text!r}: no stage {number!r} (the preset has stages 1 to "
                        f"{len(stages)})")
    return [stages[int(number) - 1]], setting


def _reject_unknown(data: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise UserError(
            f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})"
        )


_KIND_NAMES = {bool: "true or false", int: "a whole number", float: "a finite number",
               str: "a string", tuple: "a list of finite numbers"}


def _finite(value: Any) -> bool:
    """A TOML number other than nan and inf, which TOML allows and no setting means."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer beyond any float
        return False


def _coerce(value: Any, default: Any, where: str) -> Any:
    """Check a TOML value against the type of its default; ints are accepted for floats."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        # 1e2 and 96.0 are whole numbers too, as TOML writes them; the range checks follow.
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = _finite(value)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, tuple):
        ok = isinstance(value, list | tuple) and all(_finite(v) for v in value)
        value = tuple(float(v) for v in value) if ok else value
    else:  # pragma: no cover - every default above has one of those types
        ok = False
    if not ok:
        shown = str(value).lower() if isinstance(value, bool) else repr(value)  # as TOML has it
        raise UserError(f"{where}: must be {_KIND_NAMES[type(default)]} (got {shown})")
    return value


def _section(raw: Any, cls: type, where: str) -> Any:
    if not isinstance(raw, dict):
        raise UserError(f"{where}: must be a table")
    defaults = cls()
    names = {f.name for f in dataclasses.fields(cls)}
    _reject_unknown(raw, names, where)
    values = {key: _coerce(value, getattr(defaults, key), f"{where} {key}")
              for key, value in raw.items()}
    return dataclasses.replace(defaults, **values)


def _stage(raw: Any, where: str) -> Stage:
    if not isinstance(raw, dict):
        raise UserError(f"{where}: must be a table")
    _reject_unknown(raw, set(_STAGE_KEYS), where)
    for required in ("steps", "layers"):
        if required not in raw:
            raise UserError(f"{where}: missing {required!r}")
    template = Stage(steps=0, layers=0)
    values = {attr: _coerce(raw[key], getattr(template, attr), f"{where}: {key}")
              for key, attr in _STAGE_KEYS.items() if key in raw}
    return Stage(**values)


def check_resolution(label: str, value: int) -> None:
    """A grid size the extraction accepts; ``label`` names it in the message."""
    if not MIN_RESOLUTION <= value <= MAX_RESOLUTION:
        raise UserError(f"{label} must be {MIN_RESOLUTION}..{MAX_RESOLUTION} (got {value})")


def check_scale_steps(label: str, value: float) -> None:
    if not 0 < value <= 100:
        raise UserError(f"{label} must be in (0, 100] (got {value})")


def check_seed(label: str, value: int) -> None:
    if not 0 <= value <= MAX_SEED:
        raise UserError(f"{label} must be 0..{MAX_SEED} (got {value})")


def _check(ok: bool, where: str, message: str) -> None:
    if not ok:
        raise UserError(f"{where}: {message}")


def _validate(s: Schedule, where: str) -> None:
    net, train, samp, ext = s.network, s.training, s.sampling, s.extraction
    _check(8 <= net.width <= 4096, f"{where}: [network] width",
           f"must be 8..4096 (got {net.width})")
    _check(1 <= net.depth <= 32, f"{where}: [network] depth", f"must be 1..32 (got {net.depth})")
    below = f" or 1..{net.depth - 1}, below depth {net.depth}" if net.depth > 1 else " at depth 1"
    _check(0 <= net.skip_layer < net.depth, f"{where}: [network] skip_layer",
           f"must be 0 (off){below} (got {net.skip_layer})")
    _check(not net.skip_layer or net.width > 3 + net.latent_size, f"{where}: [network] width",
           f"must be larger than 3 + latent_size = {3 + net.latent_size} with a skip layer, "
           f"which concatenates the input (got {net.width})")
    _check(0.0 <= net.dropout < 1.0, f"{where}: [network] dropout",
           f"must be in [0, 1) (got {net.dropout})")
    _check(0 <= net.latent_size <= 1024, f"{where}: [network] latent_size",
           f"must be 0..1024 (got {net.latent_size})")
    _check(1 <= train.batch <= 1 << 22, f"{where}: [training] batch",
           f"must be 1..{1 << 22} (got {train.batch})")
    _check(train.lr > 0, f"{where}: [training] lr", f"must be > 0 (got {train.lr})")
    _check(0 < train.lr_decay <= 1, f"{where}: [training] lr_decay",
           f"must be in (0, 1] (got {train.lr_decay})")
    _check(train.lr_decay_every >= 1, f"{where}: [training] lr_decay_every",
           f"must be >= 1 (got {train.lr_decay_every})")
    # The network's output is a tanh, within (-1, 1): beyond that no clamp means anything,
    # and an epsilon below such a delta can exceed every error the network can make.
    _check(0 < train.delta <= 1, f"{where}: [training] delta",
           f"must be in (0, 1], the network's output being a tanh (got {train.delta:g})")
    for key in ("hard", "semi_hard", "easy"):
        value = getattr(train, key)
        _check(value in WEIGHT_DIRECTIONS, f"{where}: [training] {key}",
               f"must be one of {', '.join(WEIGHT_DIRECTIONS)} (got {value!r})")
    _check(train.precision in PRECISIONS, f"{where}: [training] precision",
           f"must be one of {', '.join(PRECISIONS)} (got {train.precision!r})")
    _check(100 <= samp.points <= MAX_SAMPLES, f"{where}: [sampling] points",
           f"must be 100..{MAX_SAMPLES} (got {samp.points})")
    _check(len(samp.near_std) >= 1 and all(0 < v <= 1 for v in samp.near_std),
           f"{where}: [sampling] near_std",
           f"must be 1+ numbers in (0, 1] (got {list(samp.near_std)})")
    _check(0 <= samp.uniform_fraction < 1, f"{where}: [sampling] uniform_fraction",
           f"must be in [0, 1) (got {samp.uniform_fraction})")
    for key in ("resolution", "final_resolution"):
        check_resolution(f"{where}: [extraction] {key}:", getattr(ext, key))

    previous = None
    for k, stage in enumerate(s.stages, 1):
        at = f"{where}: stage {k}"
        _check(1 <= stage.steps <= MAX_STEPS, f"{at}: steps",
               f"must be 1..{MAX_STEPS} (got {stage.steps})")
        # Below depth is fine: layers no stage reaches are never trained nor evaluated
        # (model.pt keeps the count the last stage used), and `--set stages.N.layers` may
        # grow a stage into them without a --set of depth too.
        _check(1 <= stage.layers <= net.depth, f"{at}: layers",
               f"must be 1..{net.depth} ([network] depth) (got {stage.layers})")
        if net.skip_layer:
            _check(stage.layers > net.skip_layer, f"{at}: layers",
                   f"must be above [network] skip_layer = {net.skip_layer}, where the input is "
                   f"concatenated again (got {stage.layers})")
        _check(stage.epsilon >= 0, f"{at}: epsilon", f"must be >= 0 (got {stage.epsilon})")
        _check(stage.epsilon < train.delta, f"{at}: epsilon",
               f"must be below the clamp delta {train.delta} or nothing is learned "
               f"(got {stage.epsilon})")
        _check(0 <= stage.lam < 1, f"{at}: lambda", f"must be in [0, 1) (got {stage.lam})")
        if previous is not None:
            _check(stage.layers >= previous.layers, f"{at}: layers",
                   f"the network cannot shrink ({previous.layers} → {stage.layers})")
        if stage.fade_in:
            grows_by_one = previous is not None and stage.layers == previous.layers + 1
            _check(grows_by_one, f"{at}: fade_in",
                   "a fade-in needs exactly one new layer over the previous stage")
        previous = stage
