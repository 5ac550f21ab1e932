"""The shared shape of every long-running operator.

``execute`` (background mode, scripts, ``not is_invoke``) runs :func:`pipeline.run` inline.
``invoke`` with a window gathers on the main thread, starts a :class:`jobs.Job` for the core,
and a modal timer polls it: window-manager progress, the panel's progress bar
(``WindowManager.radiosity_job``) and the status bar text. ``Esc`` (or the panel's cancel
button) sets the job's cancel event; the core stops at its next check, nothing is written, and
the operator returns CANCELLED. On success the results are written back in one step and the
operator returns FINISHED (one undo step).
"""
from __future__ import annotations

import traceback

import bpy

from . import jobs, pipeline


def _error_message(e: BaseException) -> str:
    from ..core.scene import SceneError
    if isinstance(e, SceneError):
        return str(e)
    return f"{type(e).__name__}: {e}"


def _is_expected(e: BaseException) -> bool:
    from ..core.scene import SceneError
    return isinstance(e, SceneError)


def tag_redraw_all(context) -> None:
    wm = context.window_manager
    for window in getattr(wm, "windows", []):
        if window.screen is None:
            continue
        for area in window.screen.areas:
            if area.type in ('PROPERTIES', 'VIEW_3D'):
                area.tag_redraw()


class RadiosityJobOperator:
    """Mixin: subclasses set ``operation`` (one of :data:`pipeline.OPERATIONS`)."""

    operation = "solve"
    _job = None
    _prep = None
    _timer = None

    @classmethod
    def poll(cls, context):
        if jobs.is_running():
            cls.poll_message_set("A radiosity job is running")
            return False
        if context.scene is None:
            return False
        if context.mode != 'OBJECT':
            cls.poll_message_set("Switch to Object Mode first")
            return False
        return True

    # -- hooks -------------------------------------------------------------------
    def objects(self, context):
        """Object names to bake (None: the operation's default)."""
        return None

    def before(self, context) -> bool:
        """Main-thread work before gathering (e.g. creating UV maps); False aborts."""
        return True

    def revert(self, context) -> None:
        """Undo what :meth:`before` did (called when the run is cancelled or fails)."""

    # -- reporting -----------------------------------------------------------------
    def _report_error(self, e: BaseException):
        self.revert(bpy.context)
        msg = _error_message(e)
        if not _is_expected(e):
            print(traceback.format_exc() if e.__traceback__ else msg)
        self.report({'ERROR'}, msg)
        return {'CANCELLED'}

    def _report_done(self, stats: dict):
        for w in pipeline.warnings_to_report(stats):
            self.report({'WARNING'}, w)
        self.report({'INFO'}, "Radiosity " + pipeline.format_summary(stats))
        return {'FINISHED'}

    # -- synchronous -----------------------------------------------------------------
    def _modal_ok(self, context) -> bool:
        return (not bpy.app.background and context.window is not None
                and self.options.is_invoke)

    def invoke(self, context, event):
        return self.execute(context)

    def execute(self, context):
        from ..core.settings import Cancelled
        if not self.before(context):
            return {'CANCELLED'}
        if self._modal_ok(context):
            return self._start_modal(context)
        sink = jobs.printing_sink() if bpy.app.background else None
        try:
            stats = pipeline.run(context, context.scene, self.operation,
                                 objects=self.objects(context), progress_sink=sink)
        except Cancelled:
            self.revert(context)
            self.report({'WARNING'}, "Radiosity: cancelled; nothing was changed")
            return {'CANCELLED'}
        except Exception as e:
            return self._report_error(e)
        return self._report_done(stats)

    # -- modal -------------------------------------------------------------------------
    def _start_modal(self, context):
        try:
            self._prep = pipeline.prepare(context, context.scene, self.operation,
                                          objects=self.objects(context))
        except Exception as e:
            return self._report_error(e)
        prep = self._prep
        state = context.window_manager.radiosity_job
        progress = jobs.Progress(pipeline.progress_weights(prep))
        self._job = jobs.Job(lambda p, c: pipeline.compute(prep, p, c), progress).start()
        state.running, state.progress, state.status = True, 0.0, "Starting"
        wm = context.window_manager
        wm.progress_begin(0, 1000)
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def _end(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        state = wm.radiosity_job
        state.running, state.progress, state.status = False, 0.0, ""
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        if self._job is not None:
            self._job.finish()
        tag_redraw_all(context)

    def modal(self, context, event):
        from ..core.settings import Cancelled
        job = self._job
        if event.type == 'ESC' and event.value == 'PRESS':
            job.cancel.set()
            return {'RUNNING_MODAL'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        wm = context.window_manager
        state = wm.radiosity_job
        state.progress = job.fraction
        state.status = ("Cancelling..." if job.cancel.is_set() else job.status) or "Working"
        wm.progress_update(int(1000 * job.fraction))
        if context.workspace is not None:
            context.workspace.status_text_set(f"Radiosity: {state.status}  (Esc to cancel)")
        tag_redraw_all(context)
        if not job.done:
            return {'RUNNING_MODAL'}
        self._end(context)
        if isinstance(job.error, Cancelled) or (job.error is None and job.cancel.is_set()):
            self.revert(context)
            self.report({'WARNING'}, "Radiosity: cancelled; nothing was changed")
            return {'CANCELLED'}
        if job.error is not None:
            self.revert(context)
            if not _is_expected(job.error):
                print(job.error_traceback)
            self.report({'ERROR'}, _error_message(job.error))
            return {'CANCELLED'}
        try:
            stats = pipeline.apply(context, self._prep, job.result)
        except Exception as e:
            return self._report_error(e)
        return self._report_done(stats)

    def cancel(self, context):
        # Blender calls this when the modal operator is torn down (file load, quit).
        if self._job is not None:
            self._job.cancel.set()
            self._job.join(5.0)
        self._end(context)
        self.revert(context)
