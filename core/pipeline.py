"""One fit, end to end: samples → stages → a mesh and metrics per stage → files.

Both front doors (the command line and, through it, the Blender add-on) run exactly this.
Every file is written atomically, and ``report.json`` is rewritten after each stage with
a ``status``, so an interrupted fit leaves a consistent folder that says how far it got.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .device import resolve_device, thread_counts
from .errors import failure, is_stop, learning_rate_note
from .extraction import Surface, extract_surface
from .fileutil import (
    FINAL_MESH,
    FIT_MESHES,
    FIT_OUTPUTS,
    check_output_dir,
    extract_target_role,
    hold_folder,
    hold_folder_when_made,
    is_fit_output,
    is_report_mesh,
    named_like_fit_mesh,
    read_report,
    remove_temporaries,
    stops_held,
    write_json,
    write_report_end,
)
from .geometry import normalization_for
from .mesh import FLAT_RATIO, Mesh, thin_parts
from .metrics import Reference, surface_metrics
from .modelfile import save_model
from .ply import write_ply
from .samples import Normalization, SampleSet, check_encloses_volume, sample_sdf
from .schedule import (
    FEW_STEPS,
    MAX_RESOLUTION,
    Schedule,
    check_resolution,
    schedule_to_dict,
)
from .trainer import Trainer
from .version import version

LOSS_CURVE_POINTS = 100  # per stage in report.json: enough for a plot, small for a file
# Parts thinner than this many cells of the final grid are warned about before training:
# between one and two cells marching cubes still closes a surface, below it often cannot.
THIN_CELLS = 1.0
# A learning rate this high is the likelier cause of a loss that rose, however short the fit:
# ten times the presets' highest.
FAR_LR = 1e-2
# A mesh this many times as wide as the parts that hold its area is spread by stray parts.
STRAY_SPAN = 4.0


def open_at_bounds_warning(scale_option: str) -> str:
    """The warning of a final mesh open at the grid's edge; ``scale_option`` is what the user
    multiplies the steps with where the warning is read (the add-on's Steps ×)."""
    return ("the final mesh is open where it reaches the edge of the grid: the field is inside "
            "there, far from the shape (a fit too short to settle?); train longer (a larger "
            f"{scale_option}, or another preset)")


def run_fit(mesh: Mesh, schedule: Schedule, out_dir: str | Path, *, device: str = "auto",
            seed: int = 0, precision: str | None = None, resolution: int | None = None,
            stage_resolution: int | None = None,
            cancel: Callable[[], bool] | None = None,
            samples: SampleSet | None = None, overwrite: bool = False,
            mesh_name: str = "mesh", scale_option: str = "--scale-steps") -> Iterator[dict]:
    """Yield the event stream of one fit (see the README's protocol section).

    ``samples`` lets a caller reuse one sample set across fits (evaluations compare presets
    on the same data); by default the mesh is sampled with the preset's settings.
    ``overwrite`` allows a folder that holds files already (an earlier fit's).
    ``mesh_name`` (its file, say) names the mesh in errors, ``scale_option`` the setting
    that multiplies the steps in advice. A caller that stops iterating leaves a report
    marked cancelled; to mark it failed, it throws its error in.
    """
    started = time.perf_counter()
    out_dir = Path(out_dir).resolve()
    stage_res = stage_resolution or schedule.extraction.resolution
    final_res = resolution or schedule.extraction.final_resolution
    check_resolution("resolution", final_res)
    check_resolution("stage resolution", stage_res)
    # What runs, not what the preset says: the report's and the model's schedule reproduce
    # the fit, and a re-extract of the model defaults to the resolution the fit used.
    schedule = dataclasses.replace(
        schedule,
        training=dataclasses.replace(schedule.training,
                                     precision=precision or schedule.training.precision),
        extraction=dataclasses.replace(schedule.extraction, resolution=stage_res,
                                       final_resolution=final_res))
    device = str(resolve_device(device))  # "auto" made concrete for the events and report

    report: dict = {"status": "running", "version": version(), "preset": schedule.name,
                    "preset_file": schedule.file,
                    "device": device, "precision": None, "threads": None,
                    "seed": seed, "samples": None, "sampling_seconds": None,
                    "total_seconds": None, "schedule": schedule_to_dict(schedule), "stages": [],
                    "final": None, "earlier_meshes": []}
    yield {"event": "started", "preset": schedule.name, "device": device,
           "stages": len(schedule.stages), "total_steps": schedule.total_steps,
           "out_dir": str(out_dir)}
    # An existing folder is held from the start, so a second fit into it is refused before
    # it samples (its input was read already: a caller that writes it there, as the add-on
    # does, holds the folder for it and hands the lock over); a new one once it is made.
    with hold_folder_when_made(out_dir) as make_and_hold:
        thin = _thin_part_warning(mesh, final_res)
        for warning in (*mesh.notes, thin and thin.warning):
            if warning:
                yield {"event": "warning", "message": warning}
        # A new folder is made only after sampling, so a mesh that turns out to enclose
        # nothing leaves no folder behind, as the other input errors do.
        t0 = time.perf_counter()
        if samples is None:
            samples = sample_sdf(mesh, schedule.sampling, seed)
        check_encloses_volume(samples, mesh, mesh_name)
        report["samples"] = len(samples.sdf)
        report["sampling_seconds"] = time.perf_counter() - t0
        yield {"event": "sampled", "samples": report["samples"],
               "seconds": report["sampling_seconds"]}

        make_and_hold()
        # Again, now that no other fit can write here: one may have made this folder and
        # finished into it while this one was sampling.
        check_output_dir(out_dir, overwrite)
        remove_temporaries(out_dir, FIT_OUTPUTS)  # left by a killed earlier writer
        earlier = _earlier_meshes(out_dir)
        report["earlier_meshes"] = sorted(earlier)
        reported = False  # whether report.json is this fit's yet
        try:
            norm = samples.normalization
            # Sampled once: every stage and the final mesh are measured against the same points.
            reference = Reference.of(Mesh(norm.to_unit(mesh.vertices), mesh.faces), seed)
            trainer = Trainer(samples, schedule, device=device, seed=seed)
            report["precision"] = trainer.precision
            report["threads"] = thread_counts()
            write_json(out_dir / "report.json", report)
            reported = True

            first_loss = None  # of the untrained network: what training should bring down
            for event in trainer.run(cancel):
                if event["event"] != "stage_trained":
                    yield event
                    continue
                k = event["stage"]
                if first_loss is None:
                    first_loss = event["losses"][0]
                stage = schedule.stages[k - 1]
                row = {"index": k, "steps": stage.steps, "layers": stage.layers,
                       "fade_in": stage.fade_in, "epsilon": stage.epsilon, "lambda": stage.lam,
                       "loss": event["loss"], "train_seconds": event["train_seconds"],
                       "points_per_second": event["points_per_second"],
                       "loss_curve": _downsample(event["losses"], LOSS_CURVE_POINTS)}
                measured, surface = _extract(trainer, stage_res, reference, f"stage_{k}.ply")
                row |= measured
                with _recorded() as written:
                    if surface is not None:
                        written.append(_write_mesh(out_dir / row["mesh"], surface, norm))
                        # An earlier fit's model matched its meshes; from this fit's first
                        # mesh on it does not, and extracting it would look like this fit's
                        # result. (This fit writes its own only at the end.)
                        (out_dir / "model.pt").unlink(missing_ok=True)
                    changes = {"stages": [*report["stages"], row],
                               "earlier_meshes": sorted(earlier - {row["mesh"]})}
                    write_json(out_dir / "report.json", report | changes)
                    report |= changes
                    earlier.discard(row["mesh"])
                yield {"event": "stage_finished", "stage": k, "stages": len(schedule.stages),
                       "no_surface": row["mesh"] is None,
                       **row, "mesh": _abs(out_dir, row["mesh"])}

            final, surface = _extract(trainer, final_res, reference, FINAL_MESH)
            # Why there is no surface and what to do, where that is not a finer grid.
            diagnosis = None
            if surface is None:  # told after the mesh: a short fit's loss can rise too
                rose = _loss_rose(first_loss, report["stages"][-1]["loss"], schedule,
                                  scale_option, thin_part=thin is not None)
                if rose:
                    yield {"event": "warning", "message": rose.warning}
                diagnosis = rose or (thin if thin and thin.remedy else None)
            if final["open_at_grid_bounds"]:
                yield {"event": "warning", "message": open_at_bounds_warning(scale_option)}
            with _recorded() as written:
                if surface is not None:
                    written.append(_write_mesh(out_dir / FINAL_MESH, surface, norm))
                save_model(out_dir / "model.pt", trainer.net, schedule, norm,
                           trainer.active_layers, trainer.precision)
                written.append(out_dir / "model.pt")
                kept = {row["mesh"] for row in [*report["stages"], final]}
                for name in earlier - kept:
                    (out_dir / name).unlink(missing_ok=True)
                changes = {"final": final, "status": "complete", "earlier_meshes": [],
                           "total_seconds": time.perf_counter() - started}
                write_json(out_dir / "report.json", report | changes)
                report |= changes
            yield {"event": "finished", "out_dir": str(out_dir),
                   "report": str(out_dir / "report.json"), "model": str(out_dir / "model.pt"),
                   "final_mesh": _abs(out_dir, final["mesh"]),
                   "no_surface": final["mesh"] is None,
                   "cause": diagnosis and diagnosis.cause, "remedy": diagnosis and diagnosis.remedy,
                   "total_seconds": report["total_seconds"], "final": final}
        except BaseException as exc:
            # GeneratorExit: the caller stopped reading without saying why (a Ctrl+C that
            # landed while it handled an event). A caller whose own failure should count
            # as the fit's throws it in instead, as the command line does.
            stopped = is_stop(exc) or isinstance(exc, GeneratorExit)
            # A failure says why, in the command line's words; a cancel needs no reason.
            kind, error = failure(exc)
            report |= ({"status": "cancelled"} if stopped else
                       {"status": "failed", "error": error, "error_kind": kind})
            report |= {"total_seconds": time.perf_counter() - started,
                       # Less those gone meanwhile: deleted once this fit completed, or
                       # replaced by a mesh of its own that went again with a failed write.
                       "earlier_meshes": [name for name in report["earlier_meshes"]
                                          if (out_dir / name).exists()]}
            try:
                if reported:
                    write_report_end(out_dir, report)
                else:  # the report there, if any, is an earlier fit's: this one's replaces it
                    write_json(out_dir / "report.json", report)
            except OSError:
                pass  # the folder itself may be what failed; the original error matters more
            raise


@contextmanager
def _recorded() -> Iterator[list[Path]]:
    """Write files of the fit, then the report that lists them, as one step: a stop (Ctrl+C,
    SIGTERM) that comes meanwhile takes effect once the report is written, and where the
    block fails (a full disk) the files it wrote go again, so that report.json neither leaves
    out a mesh of this fit's beside it nor lists one that is not there. The block adds each
    file it has written to the list it is given."""
    written: list[Path] = []
    with stops_held():
        try:
            yield written
        except BaseException:
            for path in written:
                path.unlink(missing_ok=True)
            raise


def _earlier_meshes(out_dir: Path) -> set[str]:
    """The meshes an earlier fit in this folder wrote, as its report lists them.

    Only those are removed once this fit completes: a user's own files in the folder stay.
    """
    earlier = read_report(out_dir)
    try:
        rows = [*earlier.get("stages", []), earlier.get("final") or {}]
        names = {row.get("mesh") for row in rows} | set(earlier.get("earlier_meshes", []))
    except (AttributeError, TypeError):
        return set()  # no report, or not ours: nothing here is known to be a fit's
    # A name is trusted only in the shape a fit gives it: a report cannot point elsewhere.
    return {name for name in names if isinstance(name, str) and is_fit_output(name, FIT_MESHES)}


class Diagnosis(NamedTuple):
    """A warning, and where a fit then has no surface, why (``cause``, for the no-surface
    message) and what to do instead of a finer grid (``remedy``, a clause of its own)."""

    warning: str
    cause: str | None = None
    remedy: str | None = None


def _loss_rose(first: float, last: float, schedule: Schedule, scale_option: str, *,
               thin_part: bool = False) -> Diagnosis | None:
    """What a fit of ``schedule`` whose final field has no surface says when its loss ended
    no lower than its first step's: the likelier cause then is a learning rate that pushed
    the field off the shape; or, where the whole schedule is too short to train (fewer than
    FEW_STEPS steps a stage), that. A learning rate far above the presets' (over FAR_LR) is
    blamed in any case; short of that, a part thinner than a cell that the fit warned of
    (``thin_part``) is the likelier cause, as its warning says, and nothing is added.
    (Alone, a rise says little: a fit of a few dozen steps can end above its first loss and
    still find the surface.)"""
    lr = schedule.training.lr
    if last < first or (thin_part and lr <= FAR_LR):
        return None
    rose = f"the training loss rose (from {first:.3g} at the first step to {last:.3g} at the end)"
    cause = "its training loss rose, as the warning said"
    if schedule.total_steps < FEW_STEPS * len(schedule.stages) and lr <= FAR_LR:
        return Diagnosis(f"{rose} in {schedule.total_steps} steps, too few to train; train "
                         f"longer (a larger {scale_option})", cause,
                         f"fit again with more steps (a larger {scale_option})")
    note = learning_rate_note(lr)
    return Diagnosis(f"{rose}: a learning rate too high does this, and leaves no surface at any "
                     f"resolution {note}", cause, f"fit again with a lower learning rate {note}")


def _downsample(values: list[float], n: int) -> list[float]:
    """At most ``n`` points of a loss history, each the mean of its span."""
    if len(values) <= n:
        return values
    spans = np.array_split(np.asarray(values), n)
    return [float(span.mean()) for span in spans]


def _abs(out_dir: Path, name: str | None) -> str | None:
    return str(out_dir / name) if name else None


def _thin_part_warning(mesh: Mesh, resolution: int) -> Diagnosis | None:
    """A warning when separate parts of ``mesh`` are thinner than a cell of the final grid;
    with a cause and remedy where a finer grid cannot help."""
    cell = 2.0 / (resolution - 1) / normalization_for(mesh.vertices).scale  # in mesh units
    found = thin_parts(mesh, THIN_CELLS * cell)
    if not found.thin:
        return None
    thin = found.thin
    what = "a part of the mesh is" if len(thin) == 1 else f"{len(thin)} parts of the mesh are"
    size = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    main = float(np.linalg.norm(found.hi - found.lo))
    cause = remedy = None
    if size > STRAY_SPAN * main:
        # The grid spans the whole mesh: a stray speck far off makes every cell as much larger,
        # which no resolution a fit can afford makes up for.
        centre = (found.lo + found.hi) / 2
        far = mesh.vertices[np.argmax(np.linalg.norm(mesh.vertices - centre, axis=1))]
        advice = (f"small parts far off (one near ({', '.join(f'{x:.4g}' for x in far)})) "
                  f"make the mesh {size / main:.3g} times as wide as the rest, and every cell "
                  "as much larger: delete them, or fit the rest alone")
        cause = "small parts far off make every cell too large, as the warning said"
        remedy = "delete the small parts far off, or fit the rest alone"
    elif thin[0] <= FLAT_RATIO * size:  # as flat as check_mesh refuses a whole mesh for being
        advice = "no resolution shows a part without thickness: give it some"
        cause = "a part has no thickness, as the warning said"
        remedy = "give the part without thickness some (a Solidify modifier, say)"
    elif thin[0] / cell * (MAX_RESOLUTION - 1) / (resolution - 1) < THIN_CELLS:
        # Thinner than a cell of the finest grid there is: no resolution helps either.
        alone = ", or fit the parts one by one" if found.parts > 1 else ""
        advice = f"no resolution up to {MAX_RESOLUTION}³ gives it a cell: make it thicker{alone}"
        cause = "a part thinner than a cell of any grid, as the warning said"
        remedy = f"make the thin part thicker{alone}"
    else:
        advice = "a larger resolution helps"
        if found.parts > 1:
            advice += ", and parts far apart fit better one by one"
    return Diagnosis(f"{what} only {thin[0]:.3g} thick at the thinnest, {thin[0] / cell:.2g} of "
                     f"a cell of the {resolution}³ grid ({cell:.3g}): it may come out holed, or "
                     f"not at all; {advice}", cause, remedy)


def _extract(trainer: Trainer, resolution: int, reference: Reference, name: str
             ) -> tuple[dict, Surface | None]:
    """Mesh the current field and measure it against ``reference`` (in the unit frame):
    the report's row of the file ``name``, and the surface (None: no zero level), which
    :func:`_write_mesh` writes. Measured before anything is written: a fit stopped
    meanwhile leaves no mesh that its report does not list."""
    t0 = time.perf_counter()
    surface = extract_surface(trainer.field(), resolution, device=trainer.device)
    row = mesh_row(surface, resolution, time.perf_counter() - t0, name)
    if surface is not None:
        metrics = surface_metrics(reference, Mesh(surface.vertices, surface.faces))
        row |= {key: float(value) for key, value in metrics.items()}
    return row, surface


def _write_mesh(path: Path, surface: Surface, norm: Normalization) -> Path:
    """Write ``surface`` to ``path`` in the input's coordinates; returns ``path``."""
    write_ply(path, norm.from_unit(surface.vertices), surface.faces)
    return path


def mesh_row(surface: Surface | None, resolution: int, seconds: float, name: str) -> dict:
    """What a report says of ``surface`` (None: no zero level) meshed at ``resolution`` into
    the file ``name``. Its metrics, which need the input mesh, are left None."""
    row = {"resolution": resolution, "extract_seconds": seconds, "vertices": 0, "faces": 0,
           "chamfer_x1e3": None, "mesh_accuracy": None, "emd": None, "mesh": None,
           "open_at_grid_bounds": False}
    if surface is not None:
        row |= {"vertices": len(surface.vertices), "faces": len(surface.faces), "mesh": name,
                "open_at_grid_bounds": surface.reaches_grid_bounds()}
    return row


def write_extraction(out: Path, model: Path, surface: Surface, normalization: Normalization,
                     resolution: int, seconds: float, precision: str) -> bool:
    """Write ``surface``, meshed from ``model``, to ``out`` in the input's coordinates, and
    keep the report in its folder true to the folder's meshes. Returns whether the report's
    ``final`` now describes ``out``.

    Onto the fit's own final mesh (from its own model.pt) ``final`` is replaced by this
    mesh's entry, marked ``re_extracted``, its metrics None (the folder has no input mesh to
    measure against); the fit's own entry is kept as ``fitted_final``. Onto one of the
    ``earlier_meshes`` that name leaves the list, so a later fit does not delete it as an
    earlier fit's. A stage's mesh, or the final mesh from another model, is refused.
    """
    vertices = normalization.from_unit(surface.vertices)
    folder = out.parent
    if not named_like_fit_mesh(out):
        write_ply(out, vertices, surface.faces)
        return False
    # Held with or without a report: a fit that has not written its report yet (sampling,
    # training) holds its folder and will write a mesh of this name.
    with hold_folder(folder, "--out"):
        # Read again now that no fit can write here: one may have ended into it meanwhile.
        report = read_report(folder)
        role = extract_target_role(report, out, model)
        write_ply(out, vertices, surface.faces)
        if role == "final":
            final = report["final"]
            report["fitted_final"] = report.get("fitted_final") or {
                key: value for key, value in final.items() if key != "mesh"}
            name = final.get("mesh") or FINAL_MESH
            report["final"] = {**mesh_row(surface, resolution, seconds, name),
                               "precision": precision, "re_extracted": True}
        elif role == "earlier":
            report["earlier_meshes"] = [name for name in report["earlier_meshes"]
                                        if not is_report_mesh(out, name)]
        if role is not None:
            write_json(folder / "report.json", report)
    return role == "final"
