"""Add-on preferences: the two ways to get torch & co. for training.

(a) "Install Dependencies" pip-installs the pinned packages into the extension's user
folder with Blender's own Python; (b) "Python for training" points at any interpreter that
already has them, and "Check" reports what its torch can use. Both run as subprocess jobs
(the same machinery as a fit), so Blender stays responsive while pip or torch is busy.
"""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import IntProperty, StringProperty

from ..core.device import usable_cpus
from ..core.errors import UserError
from . import deps, jobs, operators, properties

INSTALL_KEY = "deps:install"
CHECK_KEY = "deps:check"


def _python_changed(_self: bpy.types.AddonPreferences, _context: bpy.types.Context) -> None:
    deps.forget_status()
    properties.status().deps_message = ""  # the last Check's answer was of another Python


class CurriculumSDFPreferences(bpy.types.AddonPreferences):
    bl_idname = deps.EXTENSION_PACKAGE

    python_path: StringProperty(
        name="Python for Training", subtype="FILE_PATH", update=_python_changed,
        options=deps.BLEND_RELATIVE,
        description="A Python interpreter with torch installed; empty = Blender's own Python "
                    "with the dependencies installed below",
    )
    # No hard maximum: the CPUs differ between machines that share these preferences, and
    # a number above this one's is refused, saying so, when Fit is pressed.
    threads: IntProperty(
        name="Training Threads", default=0, min=0, soft_max=usable_cpus(),
        description="CPU threads each fit and Re-extract may use (torch, numba, BLAS); "
                    "0 = all CPUs (unless OMP_NUM_THREADS says otherwise). Fewer than the "
                    "CPUs keep Blender responsive while it trains",
    )

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        status = deps.status()
        col = layout.column()
        if status.ok:
            col.label(text=f"Training runs with {status.python}", icon="CHECKMARK")
        else:
            col.label(text=status.problem, icon="SORTTIME" if status.checking else "ERROR")
        layout.prop(self, "python_path")
        layout.prop(self, "threads")
        try:
            operators.worker_threads()
        except UserError as exc:
            layout.label(text=str(exc), icon="ERROR")
        row = layout.row()
        row.operator(PREFERENCES_OT_curriculum_sdf_check.bl_idname, icon="VIEWZOOM")
        row.operator(PREFERENCES_OT_curriculum_sdf_install.bl_idname, icon="IMPORT")
        box = layout.box()
        box.label(text="Install Dependencies downloads torch, scipy, scikit-image, trimesh, "
                       "libigl and numba (several GB with CUDA)")
        where = deps.site_packages() or "the extension's user folder"
        box.label(text=f"into {where}; Blender's numpy is never changed.")
        message = properties.status().deps_message
        if message:
            layout.label(text=message, icon="INFO")


def _launch(operator: bpy.types.Operator, job: jobs.Job, failure: str) -> set[str]:
    """Start ``job``; in background mode wait and report its message (``failure``… = error)."""
    properties.status().deps_running = True
    if not bpy.app.background:
        jobs.start(job)
        return {"FINISHED"}
    job.run()
    message = properties.status().deps_message
    failed = message.startswith(failure)
    operator.report({"ERROR"} if failed else {"INFO"}, message)
    return {"CANCELLED"} if failed else {"FINISHED"}


def _log_path(name: str) -> Path:
    return deps.user_folder("logs") / name


def _refuse(operator: bpy.types.Operator, message: str) -> set[str]:
    """``message`` in the preferences and as the operator's error report."""
    properties.status().deps_message = message
    operator.report({"ERROR"}, message)
    return {"CANCELLED"}


class PREFERENCES_OT_curriculum_sdf_install(bpy.types.Operator):
    """Download the training dependencies into the extension's user folder (needs Internet)"""

    bl_idname = "preferences.curriculum_sdf_install"
    bl_label = "Install Dependencies"

    def execute(self, context: bpy.types.Context) -> set[str]:
        if not bpy.app.online_access:
            self.report({"ERROR"}, "Online access is disabled (Preferences › System › Network): "
                                   "allow it to install, or set a Python for training")
            return {"CANCELLED"}
        if jobs.get(INSTALL_KEY) is not None:
            self.report({"ERROR"}, "already installing")
            return {"CANCELLED"}
        try:
            target = deps.user_folder("site-packages")
        except UserError as exc:
            return _refuse(self, f"Install failed: {exc}")
        argv = deps.install_command(target, target.parent / "constraints.txt")
        lines: list[str] = []

        def on_line(line: str) -> None:
            # pip's own lines ("Collecting torch==…") are the progress the user sees.
            lines.append(line)
            properties.status().deps_message = line[:200]

        def on_exit(job: jobs.Job) -> None:
            deps.remove_numpy_copy(target)
            deps.forget_status()
            status = properties.status()
            status.deps_running = False
            if job.error or job.cancelled:
                status.deps_message = f"Install failed: {job.error or 'cancelled'}"
            else:
                status.deps_message = f"Installed into {target}"

        try:
            job = jobs.Job(INSTALL_KEY, argv, cwd=target, env=deps.blender_python().env,
                           log_path=_log_path("install.log"), on_line=on_line,
                           on_exit=on_exit, label="pip")
        except UserError as exc:  # its log cannot be written
            return _refuse(self, f"Install failed: {exc}")
        properties.status().deps_message = "Installing…"
        return _launch(self, job, "Install failed")


class PREFERENCES_OT_curriculum_sdf_check(bpy.types.Operator):
    """Report the training Python's torch version and the devices it can use"""

    bl_idname = "preferences.curriculum_sdf_check"
    bl_label = "Check"

    def execute(self, context: bpy.types.Context) -> set[str]:
        deps.forget_status()
        # The button asked for this answer: waited for (a Python that hangs is given up on
        # after deps.PROBE_SECONDS), not left to a later redraw.
        status = deps.status(wait=True)
        if not status.ok:
            return _refuse(self, status.problem)
        python = deps.training_python()
        output: list[str] = []

        def on_exit(job: jobs.Job) -> None:
            properties.status().deps_running = False
            try:
                message = deps.describe_check("\n".join(output))
            except (ValueError, KeyError, IndexError):
                message = f"Check failed: {job.error or job.stderr_tail() or 'no output'}"
            properties.status().deps_message = message

        try:
            job = jobs.Job(CHECK_KEY, deps.check_command(python), cwd=deps.EXTENSION_ROOT,
                           env=python.env, log_path=_log_path("check.log"),
                           on_line=output.append, on_exit=on_exit,
                           label="the Python for training")
        except UserError as exc:  # its log cannot be written
            return _refuse(self, f"Check failed: {exc}")
        properties.status().deps_message = "Checking…"
        return _launch(self, job, "Check failed")


CLASSES = [
    CurriculumSDFPreferences,
    PREFERENCES_OT_curriculum_sdf_install,
    PREFERENCES_OT_curriculum_sdf_check,
]
