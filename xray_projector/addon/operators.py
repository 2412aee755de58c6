"""Operators: render (modal from the UI, synchronous from scripts), scene export and import.

``bpy.ops.xray_projector.render()`` from a script or in background mode runs
``execute``: the whole render, synchronously, with the window manager's
progress. From the UI (``INVOKE_DEFAULT``) it runs modally, one view per
timer step; Esc cancels between views: nothing partial is written and the
report says what was. Every user error becomes an operator report.
"""

import logging

import bpy
from bpy.props import IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from .job import RenderJob, user_errors, user_message

log = logging.getLogger(__name__)

_running: dict = {"job": None}


def _report_error(operator, exc: Exception, what: str, log_detail: str = "") -> None:
    """Report ``exc``, caught while doing ``what``: a user error by its message; anything else
    is a bug, so the log keeps its traceback (call this inside the ``except`` block)."""
    if isinstance(exc, user_errors()):
        operator.report({"ERROR"}, user_message(exc))
        return
    log.exception("%s failed%s", what, log_detail)
    operator.report({"ERROR"}, f"{what} failed: {type(exc).__name__}: {exc}")


class XRAY_PROJECTOR_OT_render(bpy.types.Operator):
    bl_idname = "xray_projector.render"
    bl_label = "Render X-ray Projections"
    bl_description = "Project every included object for every view; write EXR files and X-ray images"
    bl_options = {"REGISTER"}

    views: IntProperty(
        name="Views", description="Number of views (0: the scene's setting)", default=0, min=0,
        options={"SKIP_SAVE"},
    )
    cancel_after: IntProperty(
        name="Cancel After", description="Testing: behave as if Esc were pressed after this many views (-1: never)",
        default=-1, min=-1, options={"HIDDEN", "SKIP_SAVE"},
    )

    @classmethod
    def poll(cls, context):
        return context.scene is not None and _running["job"] is None

    def _make_job(self, context):
        from .placement import auto_fit

        overrides = {"views": self.views} if self.views > 0 else {}
        try:
            fitted = auto_fit(context.scene)  # the first click on a scene whose geometry nobody set
            if fitted:
                self.report({"INFO"}, fitted)
            job = RenderJob(context.scene, **overrides)
            job.prepare()
        except Exception as exc:
            _report_error(self, exc, "X-ray render", " while preparing")
            return None
        for warning in job.warnings:
            self.report({"WARNING"}, warning)
        return job

    def _finish_report(self, job):
        self.report({"INFO"}, job.summary())

    # -- synchronous ----------------------------------------------------------

    def execute(self, context):
        job = self._make_job(context)
        if job is None:
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, max(job.total, 1))
        _running["job"] = job
        try:
            if self.cancel_after >= 0:
                while job.done < min(self.cancel_after, job.total):
                    job.step(1)
                    wm.progress_update(job.done)
                if job.done < job.total:
                    self.report({"WARNING"}, job.cancel())
                    return {"CANCELLED"}
            job.run(progress=lambda done, total: wm.progress_update(done))
        except Exception as exc:
            _report_error(self, exc, "X-ray render")
            return {"CANCELLED"}
        finally:
            wm.progress_end()
            _running["job"] = None
        self._finish_report(job)
        return {"FINISHED"}

    # -- modal ----------------------------------------------------------------

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        job = self._make_job(context)
        if job is None:
            return {"CANCELLED"}
        self._job = job
        wm = context.window_manager
        wm.progress_begin(0, max(job.total, 1))
        self._timer = wm.event_timer_add(0.001, window=context.window)
        wm.modal_handler_add(self)
        _running["job"] = job
        self._status(context)
        return {"RUNNING_MODAL"}

    def _status(self, context, text: str | None = None):
        job = self._job
        if context.workspace is not None:
            context.workspace.status_text_set(
                text if text is not None or job is None
                else f"X-ray: rendering view {min(job.done + 1, job.total)} of {job.total}  (Esc: cancel)"
            )

    def _cleanup(self, context):
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        _running["job"] = None

    def cancel(self, context):
        """Blender ends the modal run (a file is loaded, the window closes): stop without writing more."""
        job = getattr(self, "_job", None)
        if job is not None and not job.finished:
            log.warning("%s", job.cancel())
        self._cleanup(context)

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            message = job.cancel()
            self._cleanup(context)
            self.report({"WARNING"}, message)
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            more = job.step(1)
            context.window_manager.progress_update(job.done)
            self._status(context)
            if more:
                return {"RUNNING_MODAL"}
            job.finish()
        except Exception as exc:
            self._cleanup(context)
            _report_error(self, exc, "X-ray render")
            return {"CANCELLED"}
        self._cleanup(context)
        self._finish_report(job)
        for area in context.screen.areas if context.screen else ():
            if area.type == "IMAGE_EDITOR":
                area.tag_redraw()
        return {"FINISHED"}


class XRAY_PROJECTOR_OT_fit_geometry(bpy.types.Operator):
    bl_idname = "xray_projector.fit_geometry"
    bl_label = "Fit to Objects"
    bl_description = ("Set SID, SDD and the pixel size (and an isocenter at the objects) so every included object "
                      "lies well in front of the source and on the detector at every view")
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene is not None and _running["job"] is None

    def execute(self, context):
        from .placement import fit_geometry

        try:
            self.report({"INFO"}, fit_geometry(context.scene))
        except Exception as exc:
            _report_error(self, exc, "X-ray Fit to Objects")
            return {"CANCELLED"}
        return {"FINISHED"}


class XRAY_PROJECTOR_OT_export_scene(bpy.types.Operator, ExportHelper):
    bl_idname = "xray_projector.export_scene"
    bl_label = "Export X-ray Scene"
    bl_description = "Write the scene file (JSON and .npy arrays) that the command line renders without Blender"
    filename_ext = ".json"

    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def execute(self, context):
        from .api import export_scene

        try:
            path = export_scene(context.scene, self.filepath)
        except Exception as exc:
            _report_error(self, exc, "X-ray scene export")
            return {"CANCELLED"}
        self.report({"INFO"}, f"X-ray: wrote {path}")
        return {"FINISHED"}


class XRAY_PROJECTOR_OT_import_scene(bpy.types.Operator, ImportHelper):
    bl_idname = "xray_projector.import_scene"
    bl_label = "Import X-ray Scene"
    bl_description = "Read an X-ray Projector scene file into this scene: its objects, geometry and imaging settings"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".json"

    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def execute(self, context):
        from .import_scene import import_scene

        warnings: list = []
        try:
            created = import_scene(self.filepath, context.scene, warnings=warnings)
        except Exception as exc:
            _report_error(self, exc, "X-ray scene import")
            return {"CANCELLED"}
        for warning in warnings:
            self.report({"WARNING"}, warning)
        self.report({"INFO"}, f"X-ray: imported {len(created)} object(s) from {self.filepath}")
        return {"FINISHED"}


CLASSES = (XRAY_PROJECTOR_OT_render, XRAY_PROJECTOR_OT_fit_geometry, XRAY_PROJECTOR_OT_export_scene,
           XRAY_PROJECTOR_OT_import_scene)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
