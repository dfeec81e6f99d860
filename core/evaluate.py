"""Does the curriculum help on these meshes? Fit every mesh with every preset variant on the
same samples and seeds, then tabulate like the paper's Table 2 and plot the stage curves.

Each fit is an ordinary fit folder under ``OUT/fits/<mesh>/<variant>/seed-<n>``; a folder
whose report says ``complete`` is reused, so an interrupted evaluation resumes where it was.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import shutil
import statistics
import sys
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import UserError
from .fileutil import atomic_path, write_json
from .schedule import Schedule, load_preset, schedule_from_dict, schedule_to_dict

if TYPE_CHECKING:
    from .mesh import Mesh

DEFAULT_PRESETS = "paper,deepsdf,sur,sur_wo,sam"
METRICS = ("chamfer_x1e3", "emd", "mesh_accuracy")


@dataclass(frozen=True)
class Variant:
    label: str
    schedule: Schedule


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` (``stages.key`` sets every stage); values are TOML literals."""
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
    data = schedule_to_dict(schedule)
    for text in overrides:
        section, key, value = parse_override(text)
        if section == "stages":
            for stage in data["stages"]:
                stage[key] = value
        elif section in data and isinstance(data[section], dict):
            data[section][key] = value
        else:
            raise UserError(f"override {text!r}: unknown section {section!r}")
    if scale_steps != 1.0:
        for stage in data["stages"]:
            stage["steps"] = max(1, round(stage["steps"] * scale_steps))
    if label:
        data["name"] = label
    return schedule_from_dict(data, source=f"{schedule.source or schedule.name} (+ overrides)",
                              default_name=schedule.name)


def build_variants(presets: str, variants: list[str], overrides: list[str],
                   scale_steps: float) -> list[Variant]:
    """``--presets a,b`` plus ``--variant LABEL=PRESET[:key=value...]``, with shared overrides."""
    out = []
    for name in filter(None, (p.strip() for p in presets.split(","))):
        schedule = load_preset(name)
        out.append(Variant(schedule.name, apply_overrides(schedule, overrides, scale_steps)))
    for text in variants:
        label, sep, spec = text.partition("=")
        if not sep or not label.strip() or not spec:
            raise UserError(f"--variant {text!r}: expected LABEL=PRESET[:key=value...]")
        preset, *own = spec.split(":")
        schedule = load_preset(preset)
        out.append(Variant(label.strip(), apply_overrides(schedule, [*overrides, *own],
                                                          scale_steps, label.strip())))
    labels = [v.label for v in out]
    duplicate = next((x for x in labels if labels.count(x) > 1), None)
    if duplicate:
        raise UserError(f"variant {duplicate!r} is named twice")
    if not out:
        raise UserError("nothing to evaluate: give --presets or --variant")
    return out


def _mesh_labels(specs: list[str]) -> list[str]:
    labels = []
    for spec in specs:
        base = spec.removeprefix("builtin:") if spec.startswith("builtin:") else Path(spec).stem
        label, n = base, 1
        while label in labels:
            n += 1
            label = f"{base}-{n}"
        labels.append(label)
    return labels


FIT_KEY = "evaluation_key.json"


def _mesh_digest(mesh: Mesh) -> str:
    digest = hashlib.sha256(np.ascontiguousarray(mesh.vertices).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces).tobytes())
    return digest.hexdigest()


def _fit_key(mesh_digest: str, schedule: Schedule, seed: int) -> dict:
    """What a fit's result depends on: a finished fit is reused only when all of it matches."""
    # Through JSON, so that it compares equal to what was read back (tuples become lists).
    return json.loads(json.dumps({"mesh_sha256": mesh_digest, "seed": seed,
                                  "schedule": schedule_to_dict(schedule)}))


def _reusable_report(folder: Path, key: dict) -> dict | None:
    """The report of a complete earlier fit made with the same mesh, schedule and seed."""
    try:
        report = json.loads((folder / "report.json").read_text())
        earlier = json.loads((folder / FIT_KEY).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return report if report.get("status") == "complete" and earlier == key else None


def run_evaluation(mesh_specs: list[str], variants: list[Variant], seeds: int, out_dir: Path, *,
                   device: str = "auto", baseline: str = "deepsdf",
                   log: Callable[[str], None] = print) -> dict:
    from .cli import load_input

    # The user's mistakes (a mesh, the device) are reported before any folder is made.
    meshes = {label: load_input(spec) for label, spec in
              zip(_mesh_labels(mesh_specs), mesh_specs, strict=True)}

    from .device import resolve_device
    from .pipeline import run_fit
    from .samples import sample_sdf

    resolve_device(device)
    out_dir.mkdir(parents=True, exist_ok=True)
    fits = []
    total = len(meshes) * len(variants) * seeds
    for label, mesh in meshes.items():
        digest = _mesh_digest(mesh)  # once per mesh: hashing a big one takes a while
        shared_samples: dict = {}  # same mesh, seed and sampling settings → same samples
        for seed in range(seeds):
            for variant in variants:
                folder = out_dir / "fits" / label / variant.label / f"seed-{seed}"
                n = len(fits) + 1
                key = _fit_key(digest, variant.schedule, seed)
                report = _reusable_report(folder, key)
                if report is None:
                    # Our own folder: an unfinished fit, or one made with other settings.
                    shutil.rmtree(folder, ignore_errors=True)
                    sampling = (seed, variant.schedule.sampling)
                    if sampling not in shared_samples:
                        shared_samples[sampling] = sample_sdf(mesh, variant.schedule.sampling,
                                                              seed)
                    log(f"[{n}/{total}] {label} · {variant.label} · seed {seed}: fitting")
                    for _ in run_fit(mesh, variant.schedule, folder, device=device, seed=seed,
                                     samples=shared_samples[sampling]):
                        pass
                    write_json(folder / FIT_KEY, key)
                    report = _reusable_report(folder, key)
                else:
                    log(f"[{n}/{total}] {label} · {variant.label} · seed {seed}: done earlier")
                fits.append({"mesh": label, "variant": variant.label, "seed": seed,
                             "folder": str(folder), "final": report["final"],
                             "stages": report["stages"]})
    results = summarize(fits, [v.label for v in variants], list(meshes), seeds, baseline)
    results["schedules"] = {v.label: schedule_to_dict(v.schedule) for v in variants}
    write_json(out_dir / "results.json", results)
    with atomic_path(out_dir / "results.md") as tmp:
        Path(tmp).write_text(markdown_table(results), encoding="utf-8")
    plot_results(results, out_dir)
    return results


def _mean(values: list[float]) -> float | None:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.fmean(values) if values else None


def summarize(fits: list[dict], variants: list[str], meshes: list[str], seeds: int,
              baseline: str) -> dict:
    """Per mesh: each metric as mean and spread over seeds; per variant: over meshes."""
    per_mesh: dict[str, dict[str, dict]] = {}
    for mesh in meshes:
        per_mesh[mesh] = {}
        for variant in variants:
            runs = [f for f in fits if f["mesh"] == mesh and f["variant"] == variant]
            entry = {}
            for metric in METRICS:
                values = [r["final"][metric] for r in runs if r["final"][metric] is not None]
                entry[metric] = _mean(values)
                entry[f"{metric}_spread"] = statistics.pstdev(values) if len(values) > 1 else 0.0
            entry["no_surface"] = sum(r["final"]["mesh"] is None for r in runs)
            per_mesh[mesh][variant] = entry
    per_variant = {}
    for variant in variants:
        chamfers = [per_mesh[m][variant]["chamfer_x1e3"] for m in meshes]
        chamfers = [c for c in chamfers if c is not None]
        per_variant[variant] = {
            "chamfer_mean": _mean(chamfers),
            "chamfer_median": statistics.median(chamfers) if chamfers else None,
            "emd_mean": _mean([per_mesh[m][variant]["emd"] for m in meshes]),
            "mesh_accuracy_mean": _mean([per_mesh[m][variant]["mesh_accuracy"] for m in meshes]),
        }
    base = per_variant.get(baseline, {}).get("chamfer_mean")
    for stats in per_variant.values():
        mean = stats["chamfer_mean"]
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


def markdown_table(results: dict) -> str:
    base = results["baseline"]
    lines = [f"Meshes: {', '.join(results['meshes'])}; seeds per fit: {results['seeds']}.",
             "Final meshes; Chamfer ×10³ (lower is better), EMD, mesh accuracy ×10¹.", "",
             f"| Variant | CD mean | CD median | EMD mean | Accuracy mean | CD vs {base} |",
             "|---|---:|---:|---:|---:|---:|"]
    for variant, s in results["per_variant"].items():
        reduction = s["reduction_vs_baseline"]
        # + 0.0: the baseline's own -0.0 prints as +0.0%.
        relative = "—" if reduction is None else f"{-reduction * 100 + 0.0:+.1f}%"
        lines.append(f"| {variant} | {_fmt(s['chamfer_mean'])} | {_fmt(s['chamfer_median'])} | "
                     f"{_fmt(s['emd_mean'], 1, 4)} | {_fmt(s['mesh_accuracy_mean'], 10)} | "
                     f"{relative} |")
    several = results["seeds"] > 1
    lines += ["", "Per mesh" + (" (mean ± spread over seeds):" if several else ":"), "",
              "| Mesh | Variant | CD | EMD | Accuracy |", "|---|---|---:|---:|---:|"]
    for mesh, by_variant in results["per_mesh"].items():
        for variant, e in by_variant.items():
            cells = [_fmt(e[m], k, d) + (f" ± {_fmt(e[m + '_spread'], k, d)}" if several else "")
                     for m, k, d in (("chamfer_x1e3", 1, 3), ("emd", 1, 4),
                                     ("mesh_accuracy", 10, 3))]
            missing = f" ({e['no_surface']} without surface)" if e["no_surface"] else ""
            lines.append(f"| {mesh} | {variant}{missing} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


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
    ax.set(xlabel="training step (end of stage)", ylabel="Chamfer ×10³", yscale="log",
           title="Coarse to fine: Chamfer after each stage")
    ax.grid(True, alpha=0.3)
    ax.legend()
    written.append(_save(fig, out_dir / "chamfer_per_stage.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    for variant, c in curves.items():
        total = c["steps"][-1]
        loss = c["loss"]
        ax.plot([total * (i + 0.5) / len(loss) for i in range(len(loss))], loss, label=variant)
    ax.set(xlabel="training step", ylabel="curriculum loss", yscale="log", title="Training loss")
    ax.grid(True, alpha=0.3)
    ax.legend()
    written.append(_save(fig, out_dir / "loss.png"))

    variants = list(results["per_variant"])
    keys = (("chamfer_mean", "Chamfer ×10³"), ("emd_mean", "EMD"),
            ("mesh_accuracy_mean", "mesh accuracy"))
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
    for ax, (key, title) in zip(axes, keys, strict=True):
        values = [results["per_variant"][v][key] or 0.0 for v in variants]
        ax.bar(variants, values, color=[f"C{i}" for i in range(len(variants))])
        ax.set_title(title)
        ax.tick_params(axis="x", rotation=30)
    fig.suptitle("Final metrics per variant (mean over meshes; lower is better)")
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
    p = sub.add_parser("evaluate", help="compare presets on meshes (paper-style table)")
    p.add_argument("meshes", nargs="+", help="mesh files or builtin:NAME")
    p.add_argument("--presets", default=DEFAULT_PRESETS, help="comma-separated names or files")
    p.add_argument("--variant", action="append", default=[], metavar="LABEL=PRESET[:k=v...]",
                   help="an extra variant, e.g. 'lam0.2=sur:stages.lambda=0.2' (repeatable)")
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="SECTION.KEY=V",
                   help="override for every variant, e.g. training.batch=4096 (repeatable)")
    p.add_argument("--scale-steps", type=float, default=1.0,
                   help="multiply every stage's steps (keeps the schedule's shape)")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--baseline", help="variant the reduction is against (default: deepsdf, "
                                      "where it is one of them)")
    p.add_argument("--device", default="auto")
    p.add_argument("--out", default="out/evaluation")
    p.set_defaults(run=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace, emit: Callable[[dict], None]) -> int:
    if args.seeds < 1:
        raise UserError(f"--seeds must be at least 1 (got {args.seeds})")
    if not 0 < args.scale_steps <= 100:
        raise UserError(f"--scale-steps must be in (0, 100] (got {args.scale_steps})")
    variants = build_variants(args.presets, args.variant, args.overrides, args.scale_steps)
    labels = [v.label for v in variants]
    if args.baseline is not None and args.baseline not in labels:
        raise UserError(f"--baseline {args.baseline!r} is not one of the variants "
                        f"({', '.join(labels)})")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    run_evaluation(args.meshes, variants, args.seeds, out, device=args.device,
                   baseline=args.baseline or "deepsdf",
                   log=lambda line: print(line, file=sys.stderr))
    print(f"results: {out / 'results.md'}, {out / 'results.json'} and plots in {out}",
          file=sys.stderr)
    return 0
