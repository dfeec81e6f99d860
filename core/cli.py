"""Command line: ``python -m core fit|sample|extract|presets|evaluate``.

User errors print one line and exit 2; an unexpected failure prints one line, keeps the
traceback in a log file, and exits 1. With ``fit --events`` stdout carries only JSON lines.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn, TextIO

from .errors import (
    OUT_OF_MEMORY,
    READER_GONE,
    Cancelled,
    UserError,
    failure,
    is_stop,
    no_surface,
    raise_if_stopped,
    stop_signalled,
)
from .version import version

if TYPE_CHECKING:
    from .mesh import Mesh
    from .schedule import Schedule

EXIT_OK, EXIT_INTERNAL, EXIT_USER = 0, 1, 2
EXIT_CANCELLED = 130  # 128 + SIGINT, what shells report for Ctrl+C
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a tool killed by a closed pipe reports
# What to try, by command, where out of memory (the fit's: errors.OUT_OF_MEMORY).
OUT_OF_MEMORY_ADVICE = {
    "sample": "out of memory: try fewer --points",
    "extract": "out of memory: try a lower --resolution (memory grows with its cube)",
}


def load_input(spec: str, name: str | None = None) -> Mesh:
    """A mesh file or ``builtin:NAME``; ``name``: what a refusal of its content calls it."""
    from .mesh import load_mesh
    from .shapes import builtin_mesh, is_builtin

    mesh = builtin_mesh(spec) if is_builtin(spec) else load_mesh(spec, name)
    raise_if_stopped()  # trimesh, imported by the reading, swallows a Ctrl+C that came then
    return mesh


# Of a default folder's name: room for _new_folder's "-N" under the usual 255-byte limit.
DEFAULT_OUT_BYTES = 245


def _default_out(spec: str) -> Path:
    """Where a fit of ``spec`` without --out goes: this, or the first free ``-N`` of it."""
    from .shapes import input_stem

    name = f"fit-{input_stem(spec)}"
    while len(os.fsencode(name)) > DEFAULT_OUT_BYTES:  # by characters: none is cut in two
        name = name[:-1]
    return Path("out") / name


@contextlib.contextmanager
def _new_folder(base: Path) -> Iterator[Path]:
    """Make and hold a new folder for one fit, ``base`` or the first ``base-N`` that is not
    there, passing the lock on to the fit (``hold_folder``). Taken by making it (mkdir
    refuses one that exists), so two fits started together never share one. Removed again,
    with its parent where this made that, if the fit leaves nothing in it (refused after
    sampling, cancelled): no folder of a fit that never wrote anything stays."""
    from .fileutil import hold_folder, remove_if_empty

    parent_made = not base.parent.exists()
    folder, n = base, 1
    while True:
        try:
            folder.mkdir(parents=True)
            break
        except FileExistsError:
            n += 1
            folder = base.with_name(f"{base.name}-{n}")
    try:
        with hold_folder(folder, pass_on=True):
            yield folder
    finally:  # once let go: Windows removes no folder with its lock file open
        remove_if_empty(folder)
        if parent_made:
            remove_if_empty(base.parent)


def _stdin_cancel_flag() -> Callable[[], bool]:
    """Cancel when the parent writes "cancel" or closes our stdin (it went away).

    Reading stdin works the same on every platform, unlike signals. EOF only counts when
    stdin is a pipe: a worker started with no stdin at all must not stop at once.
    """
    flag = threading.Event()
    stream = sys.stdin
    try:
        is_pipe = stream is not None and not stream.isatty() and _is_pipe(stream)
    except (OSError, ValueError):
        is_pipe = False

    def watch() -> None:
        try:
            for line in stream:
                if line.strip() == "cancel":
                    break
            else:
                if not is_pipe:
                    return
        except (OSError, ValueError):
            return  # a stdin that cannot be read (closed, a test's capture) cancels nothing
        flag.set()

    if stream is not None:
        threading.Thread(target=watch, name="cancel-watch", daemon=True).start()
    return flag.is_set


def _reader_checked(cancelled: Callable[[], bool]) -> Callable[[], bool]:
    """``cancelled``, but raising BrokenPipeError where the reader of the events has gone as
    well: a parent that dies (kill -9) closes our stdin and stdout at once, and its fit has
    failed, as one whose event finds the pipe broken, rather than been cancelled."""
    def check() -> bool:
        if not cancelled():
            return False
        if _reader_gone(sys.__stdout__):
            raise BrokenPipeError(errno.EPIPE, READER_GONE)
        return True

    return check


def _reader_gone(stream: TextIO | None) -> bool:
    """Whether the pipe ``stream`` writes to has no reader any more, asked without writing
    (POSIX poll reports it as an error or hang-up); False where that cannot be told."""
    import select

    if stream is None or not hasattr(select, "poll"):
        return False
    poller = select.poll()
    try:
        poller.register(stream.fileno(), select.POLLOUT)
        return any(mask & (select.POLLERR | select.POLLHUP) for _, mask in poller.poll(0))
    except (OSError, ValueError):
        return False


def _is_pipe(stream: TextIO) -> bool:
    import stat

    return stat.S_ISFIFO(os.fstat(stream.fileno()).st_mode)


def cmd_fit(args: argparse.Namespace, emit: Callable[[dict], None]) -> int:
    from .device import check_device_name
    from .fileutil import check_output_dir, check_writable, hold_folder, is_fit_output
    from .schedule import (
        MAX_RESOLUTION,
        check_resolution,
        check_seed,
    )

    # Everything a typo can break is checked before torch is imported (2-3 s), so the
    # user's mistake comes back at once, and before any folder is made.
    check_seed("--seed", args.seed)
    check_device_name(args.device)
    schedule, short = resolve_schedule(args.preset, args, args.scale_steps_name)
    for label, value in (("--resolution", args.resolution),
                         ("--stage-resolution", args.stage_resolution)):
        if value is not None:
            check_resolution(label, value)
    with contextlib.ExitStack() as held:
        if args.out:
            out_dir = Path(args.out)
            if out_dir.is_dir():
                # Held from here, through loading the mesh and torch, and passed on to the
                # fit: a second fit meanwhile is told this one is writing there, not what
                # the folder held before (and never takes it between its checks and ours).
                held.enter_context(hold_folder(out_dir, pass_on=True))
            check_output_dir(out_dir, args.overwrite)
        else:
            out_dir = _default_out(args.mesh)
            check_writable(out_dir, out_dir.parent)  # the folder itself is made last
        source = Path(args.mesh)
        # Compared as files, not as path strings: a linked --out, or a disk that ignores case
        # (FINAL.PLY), leads to the same file all the same. A linked input is checked where
        # it points too: the fit's final.ply replaces the file the link names.
        # realpath, not resolve: it raises for a link that loops, which load_input names.
        for named in {source, Path(os.path.realpath(source))}:
            if (named.is_file() and out_dir.is_dir()
                    and os.path.samefile(named.parent, out_dir)
                    and is_fit_output(named.name.lower())):
                raise UserError(f"{source}: is the input mesh, and the fit writes a file of "
                                "that name in --out; choose another --out")
        mesh = load_input(args.mesh, args.mesh_name)

        from .device import emulated_bf16_warning, resolve_device
        from .pipeline import run_fit  # which checks the device before it makes the folder

        # An event, so that the add-on shows it too (where a user's preset asks for bf16).
        slow = emulated_bf16_warning(args.precision or schedule.training.precision,
                                     resolve_device(args.device))
        for warning in filter(None, (short, slow)):
            emit({"event": "warning", "message": warning})
        if not args.out:
            # Made once the checks before sampling have passed, and held before sampling.
            out_dir = held.enter_context(_new_folder(out_dir))
        cancel = _reader_checked(_stdin_cancel_flag()) if args.events else None
        finished: dict = {}
        events = run_fit(mesh, schedule, out_dir, device=args.device, seed=args.seed,
                         precision=args.precision, resolution=args.resolution,
                         stage_resolution=args.stage_resolution, cancel=cancel,
                         overwrite=args.overwrite, mesh_name=args.mesh_name or args.mesh,
                         scale_option=args.scale_steps_name)
        for event in events:
            try:
                emit(event)
            except BaseException as exc:
                # Into the fit, which records its end by what happened (a Ctrl+C here is a
                # cancel, a broken pipe a failure) and raises it on.
                events.throw(exc)
            finished = event
    if finished.get("no_surface") and not args.events:
        # The event stream says it in `finished`; a script reading only the exit status
        # must not take a folder without final.ply for a result.
        resolution = finished["final"]["resolution"]
        larger = min(2 * resolution, MAX_RESOLUTION)
        if finished["remedy"]:
            advice = finished["remedy"]
        elif larger == resolution:
            advice = "a finer grid is not possible"
        else:
            advice = (f"try a larger resolution: "
                      f"`{_extract_command(Path(finished['model']), larger)}`")
        print(f"error: {no_surface(resolution, finished['cause'])}, so there is no final.ply; "
              f"{advice}", file=sys.stderr)
        return EXIT_INTERNAL
    return EXIT_OK


def resolve_schedule(name: str, args: argparse.Namespace, option: str = "--scale-steps"
                     ) -> tuple[Schedule, str | None]:
    """The preset ``name`` with ``--set`` and ``--scale-steps`` applied, as a fit trains it,
    and a warning when the scaling leaves a stage too few steps to train (``option`` names
    the scaling there)."""
    from .schedule import load_preset, scaled_schedule

    return scaled_schedule(load_preset(name), args.overrides, args.scale_steps, option)


def _extract_command(model: Path, resolution: int) -> str:
    """The command that meshes ``model`` at ``resolution``, ready to paste into this
    system's shell."""
    argv = [sys.executable, "-m", "core", "extract", str(model), "--resolution",
            str(resolution), "--out", str(model.parent / f"final_{resolution}.ply")]
    # From the project's folder, where `-m core` finds the engine.
    root = str(Path(__file__).resolve().parent.parent)
    if os.name == "nt":
        return f"cd /d {subprocess.list2cmdline([root])} && {subprocess.list2cmdline(argv)}"
    return f"cd {shlex.quote(root)} && {' '.join(shlex.quote(arg) for arg in argv)}"


def cmd_sample(args: argparse.Namespace, emit: Callable[[dict], None]) -> int:
    import dataclasses
    import time

    from .fileutil import check_output_file
    from .samples import check_encloses_volume, sample_sdf, save_samples
    from .schedule import MAX_SAMPLES, SamplingSettings, check_seed

    check_seed("--seed", args.seed)
    if not 100 <= args.points <= MAX_SAMPLES:
        raise UserError(f"--points must be 100..{MAX_SAMPLES} (got {args.points})")
    check_output_file(Path(args.out), ".npz", Path(args.mesh), overwrite=args.overwrite)
    mesh = load_input(args.mesh)
    for note in mesh.notes:
        emit({"event": "warning", "message": note})
    settings = dataclasses.replace(SamplingSettings(), points=args.points)
    t0 = time.perf_counter()
    samples = sample_sdf(mesh, settings, args.seed)
    # As fit refuses it: the samples of a mesh with no inside are no SDF to train on.
    check_encloses_volume(samples, mesh, args.mesh)
    save_samples(args.out, samples)
    print(f"{len(samples.sdf):,} samples in {time.perf_counter() - t0:.2f}s → {args.out}",
          file=sys.stderr)
    return EXIT_OK


def cmd_extract(args: argparse.Namespace, emit: Callable[[dict], None]) -> int:
    import time

    from .device import (
        check_device_name,
        emulated_bf16_warning,
        resolve_device,
        resolve_precision,
    )
    from .fileutil import check_extract_target, check_input_file, check_output_file
    from .schedule import check_resolution

    if args.resolution is not None:
        check_resolution("--resolution", args.resolution)
    check_device_name(args.device)
    out, model_path = Path(args.out), Path(args.model)
    # First: the checks of the output compare it with the model, which must be there.
    check_input_file(model_path)
    check_output_file(out, ".ply", model_path, overwrite=args.overwrite)
    check_extract_target(out, model_path)

    from .extraction import extract_surface
    from .modelfile import load_model
    from .network import sdf_field
    from .pipeline import write_extraction

    device = resolve_device(args.device)
    model = load_model(model_path, device)
    resolution = args.resolution or model.schedule.extraction.final_resolution
    # The fit's own number format by default, so the same resolution gives the same mesh.
    precision = resolve_precision(args.precision or model.precision, device)
    slow = emulated_bf16_warning(precision, device)
    if slow:
        emit({"event": "warning", "message": slow})
    t0 = time.perf_counter()
    surface = extract_surface(sdf_field(model.net, model.active_layers, device, precision),
                              resolution, device=device)
    if surface is None:
        raise UserError(f"{args.model}: the field has no surface (no zero crossing)")
    described = write_extraction(out, model_path, surface, model.normalization, resolution,
                                 time.perf_counter() - t0, precision)
    also = f" (and {out.parent / 'report.json'}'s final entry)" if described else ""
    print(f"{len(surface.faces):,} faces at {resolution}^3 → {out}{also}", file=sys.stderr)
    return EXIT_OK


def cmd_presets(args: argparse.Namespace, emit: Callable[[dict], None]) -> int:
    from .schedule import builtin_preset_names, list_presets, schedule_to_dict, user_preset_dir

    if args.action == "show":
        # As a fit with the same options would run it.
        schedule, short = resolve_schedule(args.name, args)
        if short:
            print(f"warning: {short}", file=sys.stderr)
        data = schedule_to_dict(schedule)
        if args.json:
            print(json.dumps(data, indent=2))
        else:
            named = data["name"]
            if schedule.file is not None and named in builtin_preset_names():
                # A file is named by its stem: a copy of paper.toml is "paper" too.
                named += f" ({schedule.file})"
            print(f"{named}: {data['description']}" if data["description"] else named)
            print("stage  steps  layers  fade-in  epsilon  lambda")
            for k, stage in enumerate(data["stages"], 1):
                print(f"{k:>5}  {stage['steps']:>5}  {stage['layers']:>6}  "
                      f"{'yes' if stage['fade_in'] else '':>7}  {stage['epsilon']:>7g}  "
                      f"{stage['lambda']:>6g}")
            # The rest of what a fit would run, --set values included, as TOML writes it
            # (every value's JSON spelling is TOML's, as Save Preset writes its files).
            for section in ("network", "training", "sampling", "extraction"):
                values = ", ".join(f"{key} = {json.dumps(value, ensure_ascii=False)}"
                                   for key, value in data[section].items())
                print(f"[{section}] {values}")
        return EXIT_OK
    for preset in list_presets():
        kind = "" if preset["builtin"] else " (user)"
        print(f"{preset['name']:<10}{kind} {preset['description']}".rstrip())
    user = user_preset_dir()
    if user is not None and not user.is_dir():
        print(f"(no user presets: CURRICULUM_SDF_USER_PRESETS names {user}, not a folder)")
    return EXIT_OK


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse that reports a mistake in one line, as every other error is, not with the
    usage block; the subcommands' parsers are of this class too."""

    _given: tuple[str, ...] = ()  # the words this parser was given, for _dash_hint

    def error(self, message: str, prog: str | None = None) -> NoReturn:
        raise _UsageError(f"{message}{self._dash_hint(message)} (see {prog or self.prog} --help)")

    def _dash_hint(self, message: str) -> str:
        """argparse takes every word that starts with "-" for an option: a preset file
        ``-fast.toml`` or an object ``-dash`` must be passed so that it cannot be one."""
        option = re.match(r"argument (--[\w-]+): expected one argument", message)
        given = self._given[:self._given.index("--")] if "--" in self._given else self._given
        dashed = [word for word in given if word.startswith("-")
                  and not word.startswith("--") and word not in self._option_string_actions
                  and not self._negative_number_matcher.match(word)]
        if not dashed:
            return ""
        if option:
            return f"; a value that starts with - goes after =: {option[1]}={dashed[0]}"
        return f"; a name that starts with - goes last, after --: -- {dashed[0]}"

    def parse_known_args(self, args=None, namespace=None):
        self._given = tuple(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def parse_args(self, args=None, namespace=None) -> argparse.Namespace:
        # argparse finds unknown options only after the subcommand has parsed, and reports
        # them from the top level; the help that lists the right options is the subcommand's.
        parsed, extra = self.parse_known_args(args, namespace)
        if extra:
            commands = [getattr(parsed, dest, None) for dest in ("command", "action")]
            self.error(f"unrecognized arguments: {' '.join(extra)}",
                       " ".join([self.prog, *filter(None, commands)]))
        return parsed


def build_parser() -> argparse.ArgumentParser:
    from .schedule import PRECISIONS
    from .shapes import BUILTIN_SHAPES

    parser = _Parser(prog="python -m core", description="Curriculum DeepSDF on one mesh.")
    parser.add_argument("--version", action="version", version=f"Curriculum SDF {version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    fit = sub.add_parser("fit", help="fit a mesh stage by stage")
    fit.add_argument("mesh", help="OBJ/PLY/STL/OFF/GLB/glTF file, or builtin:NAME ("
                     f"{'|'.join(BUILTIN_SHAPES)})")
    fit.add_argument("--preset", default="paper",
                     help="preset name or TOML file (default: paper, the full 2000-step "
                          "schedule: about 7 min on a 2-core CPU with AMX, over an hour on "
                          "one without bf16; preview takes under a minute)")
    fit.add_argument("--out", help="output folder (default: a new out/fit-<name>)")
    fit.add_argument("--device", default="auto", help="auto, cpu or cuda")
    fit.add_argument("--precision", choices=PRECISIONS, default=None,
                     help="number format for training (default: the preset's, auto)")
    fit.add_argument("--seed", type=int, default=0,
                     help="seed of the samples and the network's start (default: 0)")
    fit.add_argument("--resolution", type=int, help="final mesh resolution (default: preset)")
    fit.add_argument("--stage-resolution", type=int, help="per-stage mesh resolution")
    fit.add_argument("--overwrite", action="store_true", help="reuse a non-empty --out folder")
    fit.add_argument("--events", action="store_true", help="JSON lines on stdout, nothing else")
    fit.add_argument("--mesh-name", help="what refusals of the mesh's content call it "
                                         "(default: its path; the add-on gives its object's "
                                         "name; one that starts with - as --mesh-name=-NAME)")
    fit.add_argument("--scale-steps-name", default="--scale-steps", metavar="NAME",
                     help="what warnings call --scale-steps when they advise it (the add-on "
                          "gives its Steps ×)")
    add_threads_option(fit)
    fit.set_defaults(run=cmd_fit)

    sample = sub.add_parser("sample", help="write SDF training samples of a mesh as .npz")
    sample.add_argument("mesh", help="a mesh file or builtin:NAME, as for fit")
    sample.add_argument("--points", type=int, default=500_000,
                        help="how many samples (default: 500000, as DeepSDF)")
    sample.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    sample.add_argument("--out", required=True, help="the .npz to write")
    sample.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    add_threads_option(sample)
    sample.set_defaults(run=cmd_sample)

    extract = sub.add_parser("extract", help="mesh a saved model again")
    extract.add_argument("model", help="a fit's model.pt")
    extract.add_argument("--resolution", type=int,
                         help="grid points per axis (default: the fit's final resolution)")
    extract.add_argument("--device", default="auto", help="auto, cpu or cuda")
    extract.add_argument("--precision", choices=PRECISIONS, default=None,
                         help="number format (default: the one the fit used)")
    extract.add_argument("--out", required=True, help="the .ply to write")
    extract.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    add_threads_option(extract)
    extract.set_defaults(run=cmd_extract)

    presets = sub.add_parser("presets", help="list presets, or show one resolved")
    presets.set_defaults(run=cmd_presets, action="list")
    # Subcommands, so that show's name may come after its options (show --json paper).
    actions = presets.add_subparsers(dest="action", metavar="{list,show}")
    actions.add_parser("list", help="the built-in presets and yours (the default)")
    show = actions.add_parser("show", help="one preset's stages, resolved")
    show.add_argument("name", help="a preset's name or TOML file")
    show.add_argument("--json", action="store_true", help="the whole resolved schedule")

    from .evaluate import add_parser as add_evaluate

    add_schedule_options(fit, "the preset")
    add_schedule_options(show, "the preset shown")
    add_evaluate(sub)
    return parser


def add_threads_option(parser: argparse.ArgumentParser) -> None:
    """--threads: how many CPU threads torch and numba may use."""
    parser.add_argument("--threads", type=int,
                        help="CPU threads for torch, numba and BLAS, 1 up to the CPUs this "
                             "process may use (default: OMP_NUM_THREADS for torch, "
                             "NUMBA_NUM_THREADS for numba, else one per CPU)")


def add_schedule_options(parser: argparse.ArgumentParser, what: str) -> None:
    """--set and --scale-steps: a preset changed for one run without editing its file."""
    parser.add_argument("--set", action="append", default=[], dest="overrides",
                        metavar="SECTION.KEY=V",
                        help=f"override a setting of {what}, e.g. training.batch=4096 or "
                             "stages.lambda=0.2 for every stage (repeatable)")
    parser.add_argument("--scale-steps", type=float, default=1.0,
                        help="multiply every stage's steps (keeps the schedule's shape; "
                             "default: 1)")


@contextlib.contextmanager
def _signals_stop() -> Iterator[None]:
    """While the block runs, SIGTERM (the add-on's second request to stop, or a system
    shutdown) stops like Ctrl+C, and both are kept in errors.stop_signalled, for where a
    library swallowed them; afterwards the handlers are as they were and the flag is down.

    Unwinding instead of dying removes half-written temporary files and marks
    report.json cancelled, as a cancel between steps does. A signal ignored (a job started
    in the background by a shell) or handled outside Python stays so.
    """
    def stop(_signum: int, _frame: object) -> None:
        stop_signalled.set()
        raise KeyboardInterrupt

    earlier: dict[int, object] = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(signum) not in (signal.SIG_IGN, None):
                earlier[signum] = signal.signal(signum, stop)
    try:
        yield
    finally:
        for signum, handler in earlier.items():
            signal.signal(signum, handler)
        stop_signalled.clear()


def main(argv: list[str] | None = None) -> int:
    with _signals_stop():
        return _main(sys.argv[1:] if argv is None else argv)


def _main(argv: list[str]) -> int:
    try:
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt:  # while the parser's imports load numpy
        if "--events" in argv:
            print(json.dumps({"event": "cancelled"}), flush=True)
        print("cancelled", file=sys.stderr)
        return EXIT_CANCELLED
    except (_UsageError, ModuleNotFoundError) as exc:
        # Before any command runs: a mistake in the arguments, or a Python without a
        # dependency the subcommands' modules import (numpy), told as any run tells it.
        kind, message = ("user", str(exc)) if isinstance(exc, _UsageError) else failure(exc)
        if "--events" in argv:  # a reader of events only must hear of it too
            print(json.dumps({"event": "error", "kind": kind, "message": message}),
                  flush=True)
        print(f"error: {message}", file=sys.stderr)
        return EXIT_USER if kind == "user" else EXIT_INTERNAL
    events = getattr(args, "events", False)
    real_stdout = sys.stdout
    if events:
        # Libraries that print would corrupt the event stream; send them to stderr.
        sys.stdout = sys.stderr

        def emit(event: dict) -> None:
            real_stdout.write(json.dumps(event) + "\n")
            real_stdout.flush()
    else:
        from .progress import ProgressBar

        emit = ProgressBar().show

    out_of_memory = OUT_OF_MEMORY_ADVICE.get(args.command, OUT_OF_MEMORY)

    def fail(kind: str, message: str, code: int) -> int:
        if events:
            with contextlib.suppress(OSError):  # the reader may be what failed
                emit({"event": "error", "kind": kind, "message": message})
        print(f"error: {message}", file=sys.stderr)
        return code

    def quiet_stdout() -> None:
        # Python's own flush at exit must not complain about a reader gone again. (A stream
        # without a descriptor has no flush of its own to fail.)
        with contextlib.suppress(AttributeError, OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), real_stdout.fileno())

    def stopped() -> int:
        try:
            if events:
                emit({"event": "cancelled"})
            else:
                print("cancelled", file=sys.stderr)
        except BrokenPipeError:  # cancelled, and then its reader went away: no traceback
            quiet_stdout()
        return EXIT_CANCELLED

    try:
        if getattr(args, "out", None) is not None and not str(args.out).strip():
            raise UserError("--out is empty; give a folder or file name")
        from .device import check_thread_environment, limit_threads

        if getattr(args, "threads", None) is not None:
            limit_threads(args.threads)
        if args.run is not cmd_presets:  # the others run numba, which would fail on them
            check_thread_environment()
        return args.run(args, emit)
    except (Cancelled, KeyboardInterrupt):
        return stopped()
    except BrokenPipeError as exc:
        # Whoever read stdout went away (`presets show paper | head -1`).
        quiet_stdout()
        if events:  # a fit's reader gone is a failure, and report.json says so
            return fail(*failure(exc), EXIT_INTERNAL)
        return EXIT_BROKEN_PIPE
    except Exception as exc:
        if is_stop(exc):  # Ctrl+C inside a numba kernel, or a failure after one
            return stopped()
        kind, message = failure(exc, out_of_memory)
        if kind == "user":
            return fail(kind, message, EXIT_USER)
        if kind == "internal":
            fd, log = tempfile.mkstemp(prefix="curriculum-sdf-error-", suffix=".log")
            with os.fdopen(fd, "w") as f:
                traceback.print_exc(file=f)
            message += f" (details: {log})"
        return fail(kind, message, EXIT_INTERNAL)
    finally:
        sys.stdout = real_stdout
