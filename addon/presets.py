"""Presets as the add-on sees them: the engine's, and the add-on's own folder after them.

Loading, validation and where a name is looked up are the engine's (core.schedule,
torch-free: built-ins, then the folder CURRICULUM_SDF_USER_PRESETS names, then the folder
given, here the add-on's own); this module adds that folder, writing a schedule back to
TOML, and the enum items the panel shows.
"""

from __future__ import annotations

import json
import re
import unicodedata
from pathlib import Path
from typing import Any

from ..core import schedule as core_schedule
from ..core.errors import UserError
from ..core.fileutil import atomic_path, is_windows_device
from .deps import user_folder, user_path

DEFAULT = "preview"
# A name of at most this many characters, and this many bytes of UTF-8: its file name, and
# the temporary one it is written through (".NAME.toml.XXXXXXXX.tmp"), fit every file
# system's 255 bytes even in a script of 4-byte characters.
MAX_NAME_CHARS = 64
MAX_NAME_BYTES = 200


def user_dir() -> Path:
    """The user's presets folder, made if missing (Save Preset writes there); UserError
    saying where when it cannot be."""
    return user_folder("presets")


def _listed_dir() -> Path | None:
    """The add-on's own presets folder, made or not, which the engine searches last: a user
    folder that cannot be made holds none, and must not keep the built-ins from loading."""
    return user_path("presets")


def available() -> list[dict[str, Any]]:
    """Every preset, as core.schedule.list_presets lists them for the add-on's folder."""
    return core_schedule.list_presets(_listed_dir())


def load(name_or_path: str) -> core_schedule.Schedule:
    """A preset by name (built-in or user) or a TOML file by path.

    A name that is neither says so plainly: the scene keeps the name even when its file is
    gone (deleted, or a render farm without the user's presets).
    """
    text = str(name_or_path).strip()
    if not text:
        raise UserError("no preset chosen: pick one in the panel")
    # A file test per folder, not the engine's listing of every preset in its message: the
    # panel loads the scene's preset on each redraw.
    if (not core_schedule.is_preset_path(text)
            and core_schedule.find_preset(text, _listed_dir()) is None):
        raise UserError(f"preset {text!r} not found: "
                        f"{core_schedule.where_looked(text, _listed_dir())}")
    return core_schedule.load_preset(text, _listed_dir())


def find(name: str) -> dict[str, Any] | None:
    return next((p for p in available() if p["name"] == name), None)


def hidden_copy(name: str) -> Path | None:
    """The user's preset file that the built-in ``name`` hides (a copy of paper.toml put in
    a user folder to edit, say), or None: the name means the built-in wherever it goes
    (the scene, the worker's --preset, report.json), so that file is never loaded.

    A file test per folder, not a listing: the panel asks on each redraw.
    """
    if not name or core_schedule.is_preset_path(name):
        return None
    builtin, *users = core_schedule.preset_folders(_listed_dir())
    if not (builtin / f"{name}.toml").is_file():
        return None
    return next((path for folder in users if (path := folder / f"{name}.toml").is_file()),
                None)


# Characters some file system refuses in a name (Windows' reserved ones, both separators);
# "<" also marks the menu's own identifiers (MISSING, HIDDEN).
_NOT_IN_NAMES = frozenset('/\\:*?"<>|')


def check_name(typed: str) -> str:
    """The preset name a user typed, made canonical (NFC, no spaces around it, no ".toml");
    raises UserError, in one line, where a file could not have it on every system.

    Letters of any script are fine, as in core.fileutil.folder_name; so is any printable
    character but the few that file systems reserve.
    """
    typed = unicodedata.normalize("NFC", typed.strip())
    name = re.sub(r"\.toml$", "", typed, flags=re.IGNORECASE).strip()
    if not name:
        raise UserError("preset name: give the preset a name")
    bad = next((c for c in name if c in _NOT_IN_NAMES
                or unicodedata.category(c)[0] in "CZ" and c != " "), None)
    if bad is not None:
        raise UserError(f"preset name {name!r}: {bad!r} cannot be in a file name on every "
                        "system; use letters of any script, digits, spaces, '_', '-' or '.'")
    if name.startswith("."):
        raise UserError(f"preset name {name!r}: it must not start with '.' (a hidden file)")
    if core_schedule.is_preset_path(name):
        raise UserError(f"preset name {typed!r}: a name, not a file name; leave out "
                        "the .toml")
    if is_windows_device(name):
        raise UserError(f"preset name {name!r}: Windows keeps this name for a device; "
                        "choose another name")
    if len(name) > MAX_NAME_CHARS or len(name.encode()) > MAX_NAME_BYTES:
        raise UserError(f"preset name {name[:20]}…: at most {MAX_NAME_CHARS} characters "
                        f"and {MAX_NAME_BYTES} bytes (got {len(name)} and "
                        f"{len(name.encode())})")
    return name


def check_save_name(typed: str) -> tuple[str, Path]:
    """The name :func:`save` would save a preset as, made canonical (:func:`check_name`),
    and the folder it goes to; UserError for everything that could refuse the name.

    Asked before the schedule to save is: a chosen preset that does not load must not hide
    what is wrong with the name typed.
    """
    name = check_name(typed)
    try:
        folder = user_dir()
    except UserError as exc:
        raise UserError(f"cannot save preset {name}: {exc}") from None
    # Ignoring case: on a case-insensitive disk (macOS, Windows) "Paper.toml" is found for
    # "paper", and a built-in's name always means the built-in, so the file would never
    # load; and "MINE.toml" would silently overwrite the user's "mine.toml".
    for preset in available():
        if preset["name"].casefold() != name.casefold():
            continue
        if preset["builtin"]:
            raise UserError(f"{name!r} is a built-in preset; choose another name")
        if not Path(preset["path"]).parent.samefile(folder):
            # In the folder CURRICULUM_SDF_USER_PRESETS names, looked in before this one:
            # the file saved here would never load.
            raise UserError(f"{name!r} is your preset {preset['path']} "
                            f"({core_schedule.USER_PRESETS_VARIABLE}), which is found first; "
                            "choose another name")
        if preset["name"] != name:
            raise UserError(f"preset name {name!r}: your preset {preset['name']!r} differs "
                            "only in case, which some disks do not tell apart; save as "
                            f"{preset['name']!r} to replace it, or choose another name")
    return name, folder


def save(schedule: core_schedule.Schedule, name: str) -> tuple[Path, bool]:
    """Write ``schedule`` as user preset ``name``, checked by loading it back; returns its
    path and whether it replaced a preset of that name (as Blender's presets do).

    A ".toml" the user typed is dropped: the name must load as a name, and a name ending
    in .toml would be read as a file path. Everything that could refuse the name is
    checked before the file is written (:func:`check_save_name`), and the file is loaded
    before it replaces one.
    """
    name, folder = check_save_name(name)
    data = core_schedule.schedule_to_dict(schedule)
    data["name"] = name
    path = folder / f"{name}.toml"
    replaced = path.is_file()
    try:
        with atomic_path(path) as tmp:
            Path(tmp).write_text(to_toml(data), encoding="utf-8")
            # Before it replaces anything: a same-named preset stays if this one is bad.
            core_schedule.load_preset(tmp)
    except OSError as exc:
        raise UserError(f"cannot write preset {path}: {exc.strerror or exc}") from None
    return path, replaced


def undeletable(preset: dict[str, Any]) -> str:
    """Why Delete Preset leaves ``preset`` (one of ``available()``) alone; "" where it may
    delete it: only a file of the add-on's own folder, where Save Preset writes. The
    folder CURRICULUM_SDF_USER_PRESETS names is a studio's or a script's, which the add-on
    only reads (Save Preset never writes there either)."""
    if preset["builtin"]:
        return f"{preset['name']!r} is a built-in preset and cannot be deleted"
    own = _listed_dir()
    # The same folder however spelled: the variable may name the add-on's own through a link.
    if own is None or not core_schedule.same_folder(Path(preset["path"]).parent, own):
        return (f"{preset['name']!r} is {preset['path']}, in the folder "
                f"{core_schedule.USER_PRESETS_VARIABLE} names, which the add-on only reads; "
                "delete it there")
    return ""


def delete(name: str) -> None:
    preset = find(name)
    if preset is None:
        raise UserError(f"no preset named {name!r}")
    problem = undeletable(preset)
    if problem:
        raise UserError(problem)
    Path(preset["path"]).unlink(missing_ok=True)


def to_toml(data: dict[str, Any]) -> str:
    """TOML for ``schedule_to_dict`` output: scalars, tables of scalars, stage tables.

    The standard library reads TOML but cannot write it; the schedule's shape is fixed and
    small, and every value's JSON spelling is valid TOML (strings, numbers, booleans, lists).
    """
    lines = [f"{key} = {_value(value)}" for key, value in data.items()
             if not isinstance(value, dict | list)]
    for key, table in data.items():
        if isinstance(table, dict):
            lines += ["", f"[{key}]"] + [f"{k} = {_value(v)}" for k, v in table.items()]
    for stage in data.get("stages", []):
        lines += ["", "[[stages]]"] + [f"{k} = {_value(v)}" for k, v in stage.items()]
    return "\n".join(lines) + "\n"


def _value(value: Any) -> str:
    return json.dumps(value, ensure_ascii=False)


# The menu's entry for a chosen preset that is not there (its file deleted, say); "<" is
# not allowed in a preset name.
MISSING = "<missing>"
# Before the path of a user file that a preset of its name in an earlier folder hides: an
# identifier of its own, since two entries of one identifier are one entry to Blender.
HIDDEN = "<hidden>"
# Blender keeps only pointers to enum item strings: the list must outlive the callback.
_enum_items: list[tuple[str, str, str, str, int]] = []


def _menu(current: str) -> list[tuple[str, str, str, str, int]]:
    try:
        presets = available()
    except (OSError, UserError):
        presets = []
    items = [_item(p) for p in presets]
    if current not in [item[0] for item in items]:
        if core_schedule.is_preset_path(current) and Path(current).is_file():
            # Given by path from a script (the operator's preset=, run_fit's --preset): it
            # fits, and is no entry of the menu's folders.
            items.insert(0, (MISSING, f"{Path(current).name} (file)", current, "FILE"))
        else:
            items.insert(0, (MISSING, f"{current or '(none)'} (not found)",
                             "The chosen preset's file is gone; pick another", "ERROR"))
    # An item with an icon needs its number too: its place, which the menu's get returns.
    return [(*item, k) for k, item in enumerate(items)]


def _item(preset: dict[str, Any]) -> tuple[str, str, str, str]:
    """A preset's menu entry: identifier, label, tooltip (its description, or why it is
    hidden or does not load) and icon.

    One that does not load stays choosable, as a menu entry cannot be disabled: chosen, the
    panel shows why under the menu and Fit refuses with it, and once its file is fixed it
    is the preset chosen.
    """
    name, tooltip = preset["name"], preset["description"]
    if not preset["usable"]:
        return (f"{HIDDEN}{preset['path']}",
                f"{name} (user, hidden by {_hider(preset['hidden_by'])})", tooltip, "NONE")
    marks = ([] if preset["builtin"] else ["user"]) + ([] if preset["valid"] else ["invalid"])
    label = f"{name} ({', '.join(marks)})" if marks else name
    return name, label, tooltip, "NONE" if preset["valid"] else "ERROR"


def _hider(path: str) -> str:
    return "the built-in" if Path(path).parent == core_schedule.BUILTIN_DIR else path


def menu_names(current: str) -> list[str]:
    """The identifiers of :func:`enum_items`, in order (for the menu's get and set)."""
    return [item[0] for item in _menu(current)]


def chosen(identifier: str) -> str:
    """The preset name that choosing the menu entry ``identifier`` sets: a hidden user
    file's is its name, which means the file that hides it (the panel says so of a
    built-in: :func:`hidden_copy`)."""
    if identifier.startswith(HIDDEN):
        return Path(identifier.removeprefix(HIDDEN)).stem
    return identifier


def enum_items(current: str = "") -> list[tuple[str, str, str, str, int]]:
    """The panel's preset menu: every preset (one that does not load marked invalid), plus
    ``current`` marked missing if absent."""
    # Only the items callback may replace the list: Blender may still point at its strings.
    _enum_items[:] = _menu(current)
    return _enum_items
