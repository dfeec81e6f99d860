"""The benchmark: every speed figure of the README, measured in one process on this machine.

    ./dev bench                      # everything, the paper preset included (long on a CPU)
    ./dev bench --skip-paper         # the rest, a few minutes
    ./dev bench --only sampling,extraction
    ./dev bench --device cuda        # on a GPU machine (auto picks CUDA there anyway)
    ./dev bench --only extraction --model out/fit/model.pt   # a trained network too
    ./dev bench --mesh a.obj --mesh b.ply   # these meshes (the paper fit takes the first)

Ratios are computed against baselines run in the same process (libigl for sampling, a
plain fp32 PyTorch step for training, dense marching cubes for extraction). Fits run as
subprocesses, as users run them, so their wall time and peak memory are the whole story.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench import ROOT, child_env  # noqa: E402  (run as a script, the root is not on the path)

if TYPE_CHECKING:
    import torch

    from core.mesh import Mesh
    from core.modelfile import SavedModel

SECTIONS = ("sampling", "training", "extraction", "fits")


@dataclass
class Plan:
    """What the options ask for, checked and loaded before anything is measured."""

    sections: list[str]
    specs: list[str]  # the meshes as given (paths made absolute), for the fits
    meshes: list[tuple[str, Mesh]]
    device: torch.device
    model: SavedModel | None  # --model's network


def environment(device_name: str) -> dict:
    import torch

    from core.device import cpu_has_fast_bf16, resolve_device, resolve_precision

    device = resolve_device(device_name)
    return {"machine": _cpu_name(), "cores": os.cpu_count(),
            "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "fast_cpu_bf16": cpu_has_fast_bf16(), "device": str(device),
            "gpu": torch.cuda.get_device_name() if device.type == "cuda" else None,
            "precision_auto": resolve_precision("auto", device)}


def _cpu_name() -> str:
    # platform.processor() is empty on Linux; /proc/cpuinfo names the model.
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def table(rows: list[dict]) -> str:
    columns = list(rows[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = [f"{v:,.4g}" if isinstance(v, float) else str(v) for v in row.values()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def timed_subprocess(argv: list[str]) -> dict:
    """Wall time, exit status and peak resident memory of one child process."""
    with tempfile.TemporaryDirectory() as tmp:
        peak = Path(tmp, "peak")
        t0 = time.perf_counter()
        # Through bench/peak.py: a child's peak taken here would start at this process's.
        process = subprocess.run([sys.executable, str(ROOT / "bench" / "peak.py"), str(peak),
                                  *argv], cwd=ROOT, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, env=child_env())
        seconds = time.perf_counter() - t0
        peak_mb = float(peak.read_text()) if peak.is_file() else None
    stderr = process.stderr.decode(errors="replace").strip().splitlines()
    return {"seconds": seconds, "status": process.returncode, "peak_rss_mb": peak_mb,
            "last_line": stderr[-1] if stderr else ""}


def bench_fits(skip_paper: bool, mesh: str, device: str) -> tuple[list[dict], list[dict]]:
    """Rows of the whole fits, and extraction rows of the paper fit's trained network."""
    from bench.extraction import bench_trained
    from core.device import resolve_device
    from core.modelfile import load_model

    rows, extraction = [], []
    with tempfile.TemporaryDirectory() as tmp:
        if importlib.util.find_spec("bpy"):
            preview = timed_subprocess([sys.executable, "run_fit.py", "--demo", "--preset",
                                        "preview", "--device", device, "--out", f"{tmp}/demo"])
            rows.append({"fit": "preview on Suzanne (run_fit.py --demo)", **preview,
                         **final_chamfer(Path(tmp, "demo"))})
        else:
            # Suzanne comes from Blender; a GPU machine's Python may have no bpy (3.11 only).
            preview = timed_subprocess([sys.executable, "-m", "core", "fit", "builtin:torus",
                                        "--preset", "preview", "--device", device,
                                        "--out", f"{tmp}/preview"])
            rows.append({"fit": "preview on builtin:torus (no bpy in this Python)", **preview,
                         **final_chamfer(Path(tmp, "preview"))})
        if not skip_paper:
            paper = timed_subprocess([sys.executable, "-m", "core", "fit", mesh, "--preset",
                                      "paper", "--device", device, "--out", f"{tmp}/paper"])
            rows.append({"fit": f"paper on {Path(mesh).name}", **paper,
                         **final_chamfer(Path(tmp, "paper"))})
            if paper["status"] == 0:
                resolved = resolve_device(device)
                extraction = bench_trained(load_model(f"{tmp}/paper/model.pt", resolved),
                                           resolved)
    return rows, extraction


def final_chamfer(out: Path) -> dict:
    """The final mesh's Chamfer ×10³ from the report.json under the fit folder ``out``
    (None when the fit wrote none): the quality the fit's wall time bought."""
    from core.fileutil import read_report

    reports = sorted(out.rglob("report.json"))
    final = ((read_report(reports[0].parent) or {}).get("final") or {}) if reports else {}
    return {"final_chamfer_x1e3": final.get("chamfer_x1e3")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=",".join(SECTIONS),
                        help=f"comma-separated sections of {', '.join(SECTIONS)} (default: all)")
    parser.add_argument("--skip-paper", action="store_true", help="leave out the paper fit")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                        help="where training, extraction and the fits run")
    parser.add_argument("--model", metavar="MODEL.pt",
                        help="also time extracting this fit's trained network (in the fit's "
                             "number format; needs the extraction section)")
    parser.add_argument("--mesh", action="append", metavar="PATH",
                        help="a mesh to sample and fit, repeatable (default: the two meshes in "
                             "../shared/meshes where present, else builtin:torus)")
    parser.add_argument("--json", metavar="FILE.json", help="also write every figure to this file")
    args = parser.parse_args(argv)

    from core.errors import UserError, one_line

    try:
        plan = _plan(args)
    except UserError as exc:
        # Before any measuring: a bad option must not cost the minutes of a section first.
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2

    from bench.sampling import bench_sampling, sliver_cylinder
    from core.fileutil import write_json

    results: dict = {"environment": environment(args.device)}
    print("## Environment\n" + table([results["environment"]]), flush=True)
    if "sampling" in plan.sections:
        results["sampling"] = bench_sampling([*plan.meshes, sliver_cylinder()])
        print("\n## Sampling (500k samples, exact distance + winding-number sign)\n"
              + table(results["sampling"]), flush=True)
    if "training" in plan.sections:
        from bench.training import bench_training, quality_check

        results["training"] = [bench_training(args.device)]
        print("\n## Training (8x512, batch 16384): trainer vs plain fp32 step\n"
              + table(results["training"]), flush=True)
        # preview has no dropout: the second row has the official 0.2, so that the
        # trainer's own dropout is measured against torch's too.
        results["training_quality"] = [quality_check(device_name=args.device, dropout=dropout)
                                       for dropout in (None, 0.2)]
        print("\n## Fast path quality (same schedule, final Chamfer x1e3)\n"
              + table(results["training_quality"]), flush=True)
    if "extraction" in plan.sections:
        from bench.extraction import bench_extraction, bench_trained, stand_in_field

        results["extraction"] = bench_extraction(stand_in_field(plan.device), plan.device)
        print("\n## Extraction (8x512 stand-in ball): sparse vs dense marching cubes\n"
              + table(results["extraction"]), flush=True)
        if plan.model is not None:
            results["extraction_trained"] = bench_trained(plan.model, plan.device)
            print(f"\n## Extraction of the trained {args.model} "
                  f"({results['extraction_trained'][0]['precision']})\n"
                  + table(results["extraction_trained"]), flush=True)
    if "fits" in plan.sections:
        results["fits"], trained = bench_fits(args.skip_paper, plan.specs[0], args.device)
        print("\n## Whole fits (wall time, peak memory)\n" + table(results["fits"]), flush=True)
        if trained:
            results["extraction_paper_fit"] = trained
            print("\n## Extraction of the paper fit's trained network\n" + table(trained),
                  flush=True)
    if args.json:
        write_json(args.json, results)
    return 0


def _plan(args: argparse.Namespace) -> Plan:
    """Every option checked and what the sections need loaded; a UserError for a mistake."""
    from bench.sampling import default_meshes
    from core.cli import load_input
    from core.errors import UserError
    from core.fileutil import check_input_file, check_output_file
    from core.shapes import is_builtin

    chosen = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = set(chosen) - set(SECTIONS)
    if not chosen:
        # Else the run would measure nothing and pass for a benchmark.
        raise UserError(f"--only {args.only!r} names no section "
                        f"(choose from {', '.join(SECTIONS)})")
    if unknown:
        raise UserError(f"--only: unknown section {sorted(unknown)[0]!r} "
                        f"(choose from {', '.join(SECTIONS)})")
    if args.model and "extraction" not in chosen:
        # Refused rather than ignored: a run that silently left the model out would look
        # like a measurement of it.
        raise UserError("--model is timed in the extraction section, which --only leaves "
                        "out; add extraction to --only or drop --model")
    # Fits run from the repository root, so paths given relative to here are made absolute.
    specs = [spec if is_builtin(spec) else str(Path(spec).resolve())
             for spec in args.mesh or default_meshes() or ["builtin:torus"]]
    if args.model:
        check_input_file(args.model, "--model")
    if args.json:
        inputs = [Path(spec) for spec in specs if not is_builtin(spec)]
        # A rerun replaces its own figures, as a benchmark's output is expected to.
        check_output_file(Path(args.json), ".json", *inputs,
                          *([Path(args.model)] if args.model else []), overwrite=True)
    meshes = [(Path(spec).name, load_input(spec)) for spec in specs]

    from core.device import resolve_device
    from core.modelfile import load_model

    device = resolve_device(args.device)
    # A few megabytes: loaded now, so a file that is not a model stops the run at once.
    model = load_model(args.model, device) if args.model else None
    return Plan(chosen, specs, meshes, device, model)


if __name__ == "__main__":
    sys.exit(main())
