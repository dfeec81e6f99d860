"""Does the curriculum help on these meshes? Fit every mesh with every preset variant on the
same samples and seeds, then tabulate like the paper's Table 2 and plot the stage curves.

Each fit is an ordinary fit folder under ``OUT/fits/<mesh>/<variant>/seed-<n>``; a folder
whose report says ``complete`` is reused, so an interrupted evaluation resumes where it was.
``OUT/evaluation.json`` marks OUT as an evaluation's: a folder of other files is refused
unless ``--overwrite``, since its results.md would be replaced.

A fit whose field has no surface is a result, not a failure of the evaluation: the terminal
says so per fit, its mesh drops out of that variant's means, and the command exits 0 once
the results are written (``fit`` exits 1 there, since it has no mesh to give).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import statistics
import sys
import unicodedata
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import Diverged, UserError, no_surface
from .fileutil import (
    atomic_path,
    check_not_held,
    check_output_dir,
    folder_content,
    hold_folder_when_made,
    is_windows_device,
    read_report,
    write_json,
)
from .schedule import (
    Schedule,
    builtin_preset_names,
    load_preset,
    scaled_schedule,
    schedule_to_dict,
)

if TYPE_CHECKING:
    import torch

    from .mesh import Mesh

DEFAULT_PRESETS = "paper,deepsdf,sur,sur_wo,sam"
METRICS = ("chamfer_x1e3", "emd", "mesh_accuracy")
MAX_LABEL = 64
# Each seed is one fit per mesh and variant: more than this is a slip (a plan of billions
# would fill the memory before the first fit), not an evaluation.
MAX_SEEDS = 1000
# Characters Windows refuses in a file name: an evaluation folder must copy to any system.
_NOT_IN_LABELS = frozenset('/\\:*?"<>|')


@dataclass(frozen=True)
class Variant:
    label: str
    schedule: Schedule
    warning: str | None = None  # its stages scaled too short to train


def label_problem(label: str) -> str | None:
    """Why ``label`` cannot be one folder name under OUT/fits, or None when it can.

    Labels become folders that are removed and refitted, so anything that could name
    another place (``..``, a separator, an absolute path) or a hidden or unportable name
    is refused rather than cleaned up: the user should see the name they gave, or an error.
    """
    if not label:
        return "is empty"
    if any(c in _NOT_IN_LABELS or not c.isprintable() for c in label):
        return 'contains one of / \\ : * ? " < > | or a control character'
    if len(label) > MAX_LABEL:
        return f"is longer than {MAX_LABEL} characters"
    if label.startswith("."):
        return "starts with a dot (., .. or a hidden folder)"
    if label != label.strip() or label.endswith("."):
        return "starts or ends with a space, or ends with a dot"
    if is_windows_device(label):
        return "is a device name on Windows"
    return None


def folder_key(label: str) -> str:
    """Labels with the same key share a folder on a case-insensitive file system (macOS,
    Windows), and macOS stores names decomposed: compare them normalised and case-folded."""
    return unicodedata.normalize("NFC", label).casefold()


def _check_label(label: str, where: str) -> str:
    problem = label_problem(label)
    if problem:
        raise UserError(f"{where}: label {label!r} {problem}; a label names one folder "
                        f"under OUT/fits (letters, digits, - _ . ^ + and the like)")
    return label


def build_variants(presets: str, variants: list[str], overrides: list[str],
                   scale_steps: float) -> list[Variant]:
    """``--presets a,b`` plus ``--variant LABEL=PRESET[:key=value...]``, with shared overrides.

    A ``--presets`` entry is labelled by its preset's name, its file's stem; a preset file's
    label is numbered where that is a built-in's or an earlier entry's (``paper-2``).
    """
    out = []

    def add(label: str, schedule: Schedule, own: list[str]) -> None:
        out.append(Variant(label, *scaled_schedule(schedule, own, scale_steps, "--scale-steps",
                                                   label)))

    names = [p.strip() for p in presets.split(",")] if presets.strip() else []
    if "" in names:
        raise UserError(f"--presets {presets!r}: an empty name (two commas together, or one at "
                        "an end)")
    entries = [(entry, load_preset(entry)) for entry in names]
    check_distinct_preset_files(entries)
    # The labels the user gave (--variant) are theirs: a number is never one of them.
    taken = {folder_key(name) for name in builtin_preset_names()} | {
        folder_key(text.partition("=")[0].strip()) for text in variants}
    for entry, schedule in entries:
        label, n = schedule.name, 1
        # A copy of paper.toml, edited, must not read as the built-in paper in the results,
        # nor two files mine.toml as one variant.
        while schedule.file is not None and folder_key(label) in (
                taken | {folder_key(v.label) for v in out}):
            n += 1
            label = f"{schedule.name}-{n}"
        hint = f" (give it one with --variant LABEL={entry})"
        add(_check_label(label, f"--presets {entry!r}{hint}"), schedule, overrides)
    for text in variants:
        label, sep, spec = text.partition("=")
        label = label.strip()
        if not sep or not label or not spec:
            raise UserError(f"--variant {text!r}: expected LABEL=PRESET[:key=value...]")
        _check_label(label, f"--variant {text!r}")
        # An override has an "=", a preset path may have ":" (C:\presets, a:b/x.toml):
        # everything before the first part with an "=" is the preset.
        # Unless that names no file: then a part without "=" is a mistyped override
        # (paper:training.hard), which the overrides' check names.
        parts = spec.split(":")
        first = next((k for k, part in enumerate(parts) if k and "=" in part), len(parts))
        preset = ":".join(parts[:first])
        if first > 1 and not Path(preset).is_file() and not preset.lower().endswith(".toml"):
            first, preset = 1, parts[0]
        try:
            add(label, load_preset(preset), [*overrides, *parts[first:]])
        except UserError as exc:  # several variants of one preset: which one it is
            raise UserError(f"--variant {label}: {exc}") from None
    seen: dict[str, str] = {}
    for label in (v.label for v in out):
        earlier = seen.get(folder_key(label))
        if earlier is not None:
            raise UserError(f"variant {label!r} is named twice" if earlier == label else
                            f"variants {earlier!r} and {label!r} would share one folder "
                            "(labels that differ only in case are one folder on macOS and "
                            "Windows)")
        seen[folder_key(label)] = label
    if not out:
        raise UserError("nothing to evaluate: give --presets or --variant")
    return out


def check_distinct_preset_files(entries: list[tuple[str, Schedule]]) -> None:
    """Each preset file once among the ``--presets`` (entry, preset) pairs: its label would
    be numbered, and the one file fitted twice. A built-in twice is one label twice."""
    files = [(entry, schedule.file) for entry, schedule in entries if schedule.file is not None]
    for i, (entry, file) in enumerate(files):
        for earlier, other in files[:i]:
            if os.path.samefile(file, other):
                raise UserError(f"preset {entry!r} is named twice; name each preset once"
                                if entry == earlier else
                                f"presets {earlier!r} and {entry!r} are the same file (a link?); "
                                "name each preset once")


def _mesh_labels(specs: list[str]) -> list[str]:
    """A distinct, safe folder name per mesh: its builtin name or file stem, numbered when
    two would share a folder; a stem that is no safe name (``...obj``) becomes ``mesh``."""
    from .shapes import input_stem

    labels: list[str] = []
    for spec in specs:
        base = input_stem(spec)
        base = base if label_problem(base) is None else "mesh"
        label, n = base, 1
        while folder_key(label) in map(folder_key, labels):
            n += 1
            label = f"{base}-{n}"
        labels.append(label)
    return labels


def _inside(folder: Path, root: Path) -> bool:
    """Whether ``folder`` is strictly below ``root`` once symbolic links are followed."""
    folder, root = folder.resolve(), root.resolve()
    return folder != root and folder.is_relative_to(root)


FIT_KEY = "evaluation_key.json"
# Written into OUT before the first fit: it tells a rerun that the folder is an evaluation's
# to resume and write results in, not a folder of the user's that happens to hold a results.md.
EVALUATION_MARK = "evaluation.json"
_MARK = {"written_by": "python -m core evaluate", "format": 1}


def is_evaluation_folder(folder: Path) -> bool:
    """Whether ``folder`` holds an earlier evaluation: its mark, or, in one made before there
    was a mark, a finished fit's key where an evaluation puts them."""
    try:
        if json.loads((folder / EVALUATION_MARK).read_text(encoding="utf-8")) == _MARK:
            return True
    except (OSError, ValueError):
        pass
    return any((folder / "fits").glob(f"*/*/seed-*/{FIT_KEY}"))


def check_evaluation_folder(out_dir: Path, overwrite: bool = False) -> None:
    """Refuse an OUT whose files are the user's (results.md would be replaced) unless
    ``overwrite``, and one that cannot be written, before hours of fitting end in either."""
    check_not_held(out_dir)
    if not overwrite and folder_content(out_dir) and not is_evaluation_folder(out_dir):
        raise UserError(f"{out_dir}: already holds files that are not an earlier evaluation's; "
                        "choose another --out or pass --overwrite")
    check_output_dir(out_dir, overwrite=True)  # only its other checks: a file, not writable


def check_distinct_meshes(specs: list[str]) -> None:
    """Each mesh once: one file named twice, or through a link, would be fitted again and
    weigh twice in every mean. Files that only have the same content are the user's choice."""
    from .shapes import is_builtin

    for i, spec in enumerate(specs):
        for earlier in specs[:i]:
            if spec == earlier:
                raise UserError(f"mesh {spec!r} is named twice; name each mesh once")
            # A missing file, or a folder, is for loading it to report.
            if (not is_builtin(spec) and not is_builtin(earlier) and Path(spec).is_file()
                    and Path(earlier).is_file() and os.path.samefile(spec, earlier)):
                raise UserError(f"meshes {earlier!r} and {spec!r} are the same file (a link?); "
                                "name each mesh once")


def _mesh_digest(mesh: Mesh) -> str:
    digest = hashlib.sha256(np.ascontiguousarray(mesh.vertices).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces).tobytes())
    return digest.hexdigest()


def _fit_key(mesh_digest: str, schedule: Schedule, seed: int, device: torch.device) -> dict:
    """What a fit's result depends on: a finished fit is reused only when all of it matches.

    That is the machine's part too: the device, the precision ``auto`` becomes on it, and on a
    CPU the number of threads, which splits torch's sums differently (the same seed on 1 and
    2 threads gives another fit)."""
    import torch

    from .device import resolve_precision

    runs_on = {"device": device.type,
               "precision": resolve_precision(schedule.training.precision, device),
               "threads": torch.get_num_threads() if device.type == "cpu" else None}
    # Through JSON, so that it compares equal to what was read back (tuples become lists).
    return json.loads(json.dumps({"mesh_sha256": mesh_digest, "seed": seed,
                                  "schedule": schedule_to_dict(schedule), "runs_on": runs_on}))


def _reusable_report(folder: Path, key: dict) -> dict | None:
    """The report of a complete earlier fit made with the same mesh, schedule and seed.

    Its ``final`` is the fit's own: an ``extract`` onto its final.ply since then moved those
    measurements to ``fitted_final`` and left ``final`` describing a mesh it did not measure.
    """
    report = read_report(folder)
    try:
        earlier = json.loads((folder / FIT_KEY).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if report is None or earlier != key:
        return None
    if report.get("status") == "failed" and report.get("error_kind") == "training":
        return _diverged_result(report)
    if report.get("status") != "complete" or not isinstance(report.get("final"), dict):
        return None
    fitted = report.get("fitted_final")
    if fitted is not None:
        # Its mesh file is the re-extracted one now (fitted_final names none), still a surface.
        report = report | {"final": {"mesh": report["final"].get("mesh"), **fitted}}
    # A fit from a version that measured less is fitted again, as it cannot be compared.
    return report if all(metric in report["final"] for metric in METRICS) else None


def _diverged_result(report: dict) -> dict:
    """A fit whose training diverged, as a result: no final surface, its error kept. The same
    settings diverge again, so a rerun reuses it rather than fitting it once more."""
    resolution = report.get("schedule", {}).get("extraction", {}).get("final_resolution")
    final = {"mesh": None, "resolution": resolution, "chamfer_x1e3": None, "emd": None,
             "mesh_accuracy": None, "diverged": report["error"]}
    return report | {"final": final, "stages": report.get("stages", [])}


def run_evaluation(mesh_specs: list[str], variants: list[Variant], seeds: int, out_dir: Path, *,
                   device: str = "auto", baseline: str = "deepsdf", overwrite: bool = False,
                   log: Callable[[str], None] = print) -> dict:
    # The plots come last: a Python without matplotlib is told so before hours of fitting.
    import matplotlib  # noqa: F401

    from .cli import load_input

    # The user's mistakes (a mesh, OUT, the device) are reported before any folder is made.
    check_distinct_meshes(mesh_specs)
    check_evaluation_folder(out_dir, overwrite)
    specs = dict(zip(_mesh_labels(mesh_specs), mesh_specs, strict=True))
    meshes = {label: load_input(spec) for label, spec in specs.items()}

    from .device import resolve_device
    from .pipeline import run_fit
    from .samples import check_encloses_volume, sample_sdf

    # A second evaluation into OUT would remove the fits this one makes. An existing OUT
    # is held before its fits are read or anything is sampled, so that one is refused at
    # once; a new one once it is made.
    with hold_folder_when_made(out_dir) as make_and_hold:
        torch_device = resolve_device(device)
        plan = []  # (mesh label, seed, variant, folder, key, report of a reusable earlier fit)
        for label, mesh in meshes.items():
            digest = _mesh_digest(mesh)  # once per mesh: hashing a big one takes a while
            for seed in range(seeds):
                for variant in variants:
                    folder = out_dir / "fits" / label / variant.label / f"seed-{seed}"
                    key = _fit_key(digest, variant.schedule, seed, torch_device)
                    plan.append((label, seed, variant, folder, key, _reusable_report(folder, key)))
        samples: dict = {}  # same mesh, seed and sampling settings → same samples

        def samples_for(label: str, seed: int, variant: Variant):
            sampling = (label, seed, variant.schedule.sampling)
            if sampling not in samples:
                samples[sampling] = sample_sdf(meshes[label], variant.schedule.sampling, seed)
            return samples[sampling]

        # Each mesh still to fit is sampled before any fit, so one that encloses no volume is
        # refused before hours of fitting the others, not when its turn comes.
        first_to_fit = {}
        for label, seed, variant, _, _, report in plan:
            if report is None:
                first_to_fit.setdefault(label, (seed, variant))
        for label, (seed, variant) in first_to_fit.items():
            check_encloses_volume(samples_for(label, seed, variant), meshes[label],
                                  specs[label])
        make_and_hold()
        write_json(out_dir / EVALUATION_MARK, _MARK)
        for variant in variants:  # once every mistake has had its say
            if variant.warning:
                log(f"warning: variant {variant.label}: {variant.warning}")
        fits, without_surface = [], 0
        for n, (label, seed, variant, folder, key, report) in enumerate(plan, 1):
            step = f"[{n}/{len(plan)}] {label} · {variant.label} · seed {seed}"
            reused = report is not None
            if not reused:
                # Our own folder: an unfinished fit, or one made with other settings. Labels
                # are checked, but a symbolic link below fits/ could still lead elsewhere:
                # never remove anything that is not inside OUT/fits.
                if not _inside(folder, out_dir / "fits"):
                    raise UserError(f"{folder}: leads outside {out_dir / 'fits'} "
                                    "(a symbolic link?); not removing or writing it")
                shutil.rmtree(folder, ignore_errors=True)
                log(f"{step}: fitting")
                try:
                    for event in run_fit(meshes[label], variant.schedule, folder,
                                         device=device, seed=seed,
                                         samples=samples_for(label, seed, variant),
                                         mesh_name=specs[label]):
                        if event["event"] == "warning":  # a part too thin for the grid
                            log(f"{step}: warning: {event['message']}")
                except Diverged:
                    pass  # a result of its settings, as a field without a surface is
                write_json(folder / FIT_KEY, key)
                report = _reusable_report(folder, key)
            if report["final"]["mesh"] is None:
                without_surface += 1
                why = (report["final"].get("diverged")
                       or no_surface(report["final"]["resolution"]))
                log(f"{step}: {'done earlier; ' if reused else ''}{why}; {label} drops out of "
                    f"{variant.label}'s means")
            elif reused:
                log(f"{step}: done earlier")
            fits.append({"mesh": label, "variant": variant.label, "seed": seed,
                         "folder": str(folder), "final": report["final"],
                         "stages": report["stages"]})
            if n == len(plan) or plan[n][0] != label:  # the plan goes mesh by mesh
                for done in [k for k in samples if k[0] == label]:
                    del samples[done]
        results = summarize(fits, [v.label for v in variants], list(meshes), seeds, baseline)
        results["floor"] = {label: noise_floor(mesh, seeds) for label, mesh in meshes.items()}
        results["schedules"] = {v.label: schedule_to_dict(v.schedule) for v in variants}
        # A label is a name: which file each came from (null: a built-in) says what it is.
        results["preset_files"] = {v.label: v.schedule.file for v in variants}
        write_json(out_dir / "results.json", results)
        with atomic_path(out_dir / "results.md") as tmp:
            Path(tmp).write_text(markdown_table(results), encoding="utf-8")
        plot_results(results, out_dir)
        if without_surface:
            log(f"{without_surface} of {len(plan)} fits gave no surface: results.md counts, per "
                "variant, the meshes with a surface in every seed")
        return results


def noise_floor(mesh: Mesh, seeds: int) -> dict[str, float]:
    """The metrics of a perfect fit (``core.metrics.noise_floor``) of ``mesh``, in the frame
    the fits are measured in: the mean over ``seeds`` draws."""
    from .geometry import normalization_for
    from .mesh import Mesh
    from .metrics import noise_floor as floor_of

    unit = Mesh(normalization_for(mesh.vertices).to_unit(mesh.vertices), mesh.faces)
    floors = [floor_of(unit, seed) for seed in range(seeds)]
    return {metric: statistics.fmean(f[metric] for f in floors) for metric in METRICS}


def _mean(values: list[float]) -> float | None:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.fmean(values) if values else None


def summarize(fits: list[dict], variants: list[str], meshes: list[str], seeds: int,
              baseline: str | None) -> dict:
    """Per mesh: each metric as mean and spread (the sample standard deviation) over seeds;
    per variant: over meshes.

    A mesh counts for a variant only where every seed gave a surface: a mean over the seeds
    that did would favour a variant that fails on the hard seeds. A spread needs two values
    (None otherwise). A ``baseline`` that is not one of the ``variants`` (the default
    deepsdf, not evaluated) is None in the results: there is nothing to compare against.
    """
    if baseline not in variants:
        baseline = None
    per_mesh: dict[str, dict[str, dict]] = {}
    for mesh in meshes:
        per_mesh[mesh] = {}
        for variant in variants:
            runs = [f for f in fits if f["mesh"] == mesh and f["variant"] == variant]
            entry = {}
            for metric in METRICS:
                values = [r["final"][metric] for r in runs if r["final"][metric] is not None]
                entry[metric] = _mean(values)
                entry[f"{metric}_spread"] = statistics.stdev(values) if len(values) > 1 else None
            entry["no_surface"] = sum(r["final"]["mesh"] is None for r in runs)
            per_mesh[mesh][variant] = entry

    def counted(variant: str) -> list[str]:
        return [m for m in meshes if per_mesh[m][variant]["no_surface"] == 0
                and per_mesh[m][variant]["chamfer_x1e3"] is not None]

    per_variant = {}
    for variant in variants:
        kept = counted(variant)
        chamfers = [per_mesh[m][variant]["chamfer_x1e3"] for m in kept]
        per_variant[variant] = {
            # The others drop out of this variant's means; the count says so, since the
            # rest may be the easy meshes.
            "meshes_with_surface": len(kept),
            "fits_without_surface": sum(per_mesh[m][variant]["no_surface"] for m in meshes),
            "chamfer_mean": _mean(chamfers),
            "chamfer_median": statistics.median(chamfers) if chamfers else None,
            "emd_mean": _mean([per_mesh[m][variant]["emd"] for m in kept]),
            "mesh_accuracy_mean": _mean([per_mesh[m][variant]["mesh_accuracy"] for m in kept]),
        }
    if baseline is not None:
        for variant, stats in per_variant.items():
            # Paired: only over the meshes both this variant and the baseline count, so a
            # variant that fails on the hard meshes does not look better for it.
            both = set(counted(baseline))
            pairs = [(per_mesh[m][variant]["chamfer_x1e3"], per_mesh[m][baseline]["chamfer_x1e3"])
                     for m in counted(variant) if m in both]
            mean, base = _mean([v for v, _ in pairs]), _mean([b for _, b in pairs])
            stats["reduction_meshes"] = len(pairs)
            stats["reduction_vs_baseline"] = (None if not base or mean is None
                                              else (base - mean) / base)
    stage_curves = {}
    for variant in variants:
        runs = [f for f in fits if f["variant"] == variant]
        if not runs:
            continue
        steps = [row["steps"] for row in runs[0]["stages"]]
        n_stages = len(steps)
        histories = [[v for row in r["stages"] for v in row["loss_curve"]] for r in runs]
        stage_curves[variant] = {
            "steps": [sum(steps[:i + 1]) for i in range(n_stages)],
            "chamfer_x1e3": [_mean([r["stages"][i]["chamfer_x1e3"] for r in runs])
                             for i in range(n_stages)],
            "loss": [_mean(list(values)) for values in zip(*histories, strict=True)],
        }
    return {"baseline": baseline, "meshes": meshes, "variants": variants, "seeds": seeds,
            "per_variant": per_variant, "per_mesh": per_mesh, "stage_curves": stage_curves,
            "fits": fits}


def _fmt(value: float | None, scale: float = 1.0, digits: int = 3) -> str:
    return "—" if value is None else f"{value * scale:.{digits}f}"


# The per-mesh columns: metric, scale and digits. The floor's label is no variant's: a label
# cannot hold a "*".
_CELLS = (("chamfer_x1e3", 1, 3), ("emd", 1, 4), ("mesh_accuracy", 10, 3))
FLOOR = "*noise floor*"


def markdown_table(results: dict) -> str:
    base = results["baseline"]
    n_meshes = len(results["meshes"])
    # No baseline among the variants, no column of dashes against it.
    lines = [f"Meshes: {', '.join(results['meshes'])}; seeds per fit: {results['seeds']}.",
             "Final meshes; Chamfer ×10³ (lower is better), EMD, mesh accuracy ×10¹.", "",
             *_preset_files_line(results),
             "| Variant | Meshes | CD mean | CD median | EMD mean | Accuracy mean |"
             + (f" CD vs {base} |" if base else ""),
             "|---|---:|---:|---:|---:|---:|" + ("---:|" if base else "")]
    for variant, s in results["per_variant"].items():
        row = (f"| {variant} | {s['meshes_with_surface']}/{n_meshes} | "
               f"{_fmt(s['chamfer_mean'])} | {_fmt(s['chamfer_median'])} | "
               f"{_fmt(s['emd_mean'], 1, 4)} | {_fmt(s['mesh_accuracy_mean'], 10)} |")
        if base:
            reduction = s["reduction_vs_baseline"]
            # + 0.0: the baseline's own -0.0 prints as +0.0%.
            relative = "—" if reduction is None else f"{-reduction * 100 + 0.0:+.1f}%"
            if reduction is not None and s["reduction_meshes"] < n_meshes:
                relative += f" on {s['reduction_meshes']}/{n_meshes}"
            row += f" {relative} |"
        lines.append(row)
    floor = results.get("floor", {})
    if floor:
        chamfers = [f["chamfer_x1e3"] for f in floor.values()]
        lines.append(f"| {FLOOR} | {n_meshes}/{n_meshes} | {_fmt(_mean(chamfers))} | "
                     f"{_fmt(statistics.median(chamfers))} | "
                     f"{_fmt(_mean([f['emd'] for f in floor.values()]), 1, 4)} | "
                     f"{_fmt(_mean([f['mesh_accuracy'] for f in floor.values()]), 10)} |"
                     + (" |" if base else ""))
    if any(s["meshes_with_surface"] < n_meshes for s in results["per_variant"].values()):
        lines += ["", "Meshes column: how many gave the variant a surface in every seed; its "
                      "means cover only those." + (f" CD vs {base} compares only the meshes "
                                                   "both have (\"on k/n\")." if base else "")]
    if floor:
        lines += ["", f"{FLOOR}: each input against itself, sampled twice at the metrics' point "
                      "counts; what a perfect fit would score, the mean over the seeds' draws."]
    several = results["seeds"] > 1
    per_mesh = " (mean ± sample standard deviation over seeds):" if several else ":"
    lines += ["", f"Per mesh{per_mesh}", "",
              "| Mesh | Variant | CD | EMD | Accuracy |", "|---|---|---:|---:|---:|"]
    for mesh, by_variant in results["per_mesh"].items():
        if mesh in floor:
            lines.append(f"| {mesh} | {FLOOR} | "
                         + " | ".join(_fmt(floor[mesh][m], k, d) for m, k, d in _CELLS) + " |")
        for variant, e in by_variant.items():
            # A spread of one value (the other seeds had no surface) is no spread: none shown.
            cells = [_fmt(e[m], k, d) + ("" if e[f"{m}_spread"] is None else
                                         f" ± {_fmt(e[f'{m}_spread'], k, d)}")
                     for m, k, d in _CELLS]
            missing = ("" if not e["no_surface"] else " (without surface)" if not several
                       else f" ({e['no_surface']} of {results['seeds']} without surface)")
            lines.append(f"| {mesh} | {variant}{missing} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _preset_files_line(results: dict) -> list[str]:
    """The line of results.md that names the files of variants from preset files, if any."""
    files = {label: file for label, file in results.get("preset_files", {}).items() if file}
    if not files:
        return []
    return ["Variants from preset files: "
            + "; ".join(f"{label}: {file}" for label, file in files.items()) + ".", ""]


def plot_results(results: dict, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    written = []
    curves = results["stage_curves"]

    fig, ax = plt.subplots(figsize=(6, 4))
    for variant, c in curves.items():
        points = [(s, v) for s, v in zip(c["steps"], c["chamfer_x1e3"], strict=True) if v]
        if points:
            ax.plot(*zip(*points, strict=True), marker="o", label=variant)
    ax.set(xlabel="training step (end of stage)", ylabel="Chamfer ×10³",
           title="Coarse to fine: Chamfer after each stage")
    ax.grid(True, alpha=0.3)
    if ax.lines:
        ax.set_yscale("log")
        ax.legend()
    else:  # an empty legend or log axis only warns; say why the plot is empty instead
        ax.text(0.5, 0.5, "no stage of any fit has a surface", ha="center", va="center",
                transform=ax.transAxes)
    written.append(_save(fig, out_dir / "chamfer_per_stage.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    for variant, c in curves.items():
        if not c["steps"]:  # every fit of it diverged in its first stage
            continue
        total = c["steps"][-1]
        loss = c["loss"]
        ax.plot([total * (i + 0.5) / len(loss) for i in range(len(loss))], loss, label=variant)
    ax.set(xlabel="training step", ylabel="curriculum loss", yscale="log", title="Training loss")
    ax.grid(True, alpha=0.3)
    ax.legend()
    written.append(_save(fig, out_dir / "loss.png"))

    per_variant, n_meshes = results["per_variant"], len(results["meshes"])
    # A variant's bar covers only the meshes it has a surface for: the tick says how many,
    # and a variant with none gets no bar (a zero would look like the best).
    ticks = [v if s["meshes_with_surface"] == n_meshes else f"{v} ({s['meshes_with_surface']}"
             f"/{n_meshes})" for v, s in per_variant.items()]
    # Scaled as results.md's table is (the paper's Table 2).
    keys = (("chamfer_mean", "Chamfer ×10³", 1.0), ("emd_mean", "EMD", 1.0),
            ("mesh_accuracy_mean", "mesh accuracy ×10¹", 10.0))
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
    for ax, (key, title, scale) in zip(axes, keys, strict=True):
        values = [math.nan if s[key] is None else s[key] * scale for s in per_variant.values()]
        ax.bar(ticks, values, color=[f"C{i}" for i in range(len(ticks))])
        ax.set_title(title)
        ax.tick_params(axis="x", rotation=30)
    fig.suptitle("Final metrics per variant (mean over the meshes with a surface; "
                 "lower is better)")
    written.append(_save(fig, out_dir / "final_metrics.png"))
    return written


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path


def add_parser(sub: argparse._SubParsersAction) -> None:
    from .cli import add_schedule_options, add_threads_option

    p = sub.add_parser("evaluate", help="compare presets on meshes (paper-style table)")
    p.add_argument("meshes", nargs="+", help="mesh files or builtin:NAME")
    p.add_argument("--presets", default=DEFAULT_PRESETS,
                   help=f"comma-separated preset names or files (default: {DEFAULT_PRESETS})")
    p.add_argument("--variant", action="append", default=[], metavar="LABEL=PRESET[:k=v...]",
                   help="an extra variant, e.g. 'lam0.2=sur:stages.lambda=0.2' (repeatable)")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="fit each mesh with each variant for seeds 0 to N-1, on the same "
                        "samples per seed (default: 1)")
    p.add_argument("--baseline", help="variant the reduction is against (default: deepsdf, "
                                      "where it is one of them)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default: auto)")
    p.add_argument("--out", default="out/evaluation", metavar="FOLDER",
                   help="where the fits and results go; a rerun into it resumes "
                        "(default: out/evaluation)")
    p.add_argument("--overwrite", action="store_true",
                   help="use an --out that holds other files than an earlier evaluation's "
                        "(results.* and the plots there are replaced)")
    add_schedule_options(p, "every variant")
    add_threads_option(p)
    p.set_defaults(run=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace, emit: Callable[[dict], None]) -> int:
    if not 1 <= args.seeds <= MAX_SEEDS:
        raise UserError(f"--seeds must be 1..{MAX_SEEDS} (got {args.seeds})")
    variants = build_variants(args.presets, args.variant, args.overrides, args.scale_steps)
    labels = [v.label for v in variants]
    if args.baseline is not None and args.baseline not in labels:
        raise UserError(f"--baseline {args.baseline!r} is not one of the variants "
                        f"({', '.join(labels)})")
    out = Path(args.out)
    run_evaluation(args.meshes, variants, args.seeds, out, device=args.device,
                   baseline=args.baseline or "deepsdf", overwrite=args.overwrite,
                   log=lambda line: print(line, file=sys.stderr))
    print(f"results: {out / 'results.md'}, {out / 'results.json'} and plots in {out}",
          file=sys.stderr)
    return 0
