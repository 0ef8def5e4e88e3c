"""MeshUpApp: one notebook panel that picks, steers, runs and watches a Deformer.

Threading. The optimisation runs in a background thread (``Deformer.run`` with a callback);
everything that touches VTK, the trame server or ipywidgets stays on the kernel's main thread.
Why a thread and not an asyncio task that yields between steps: a step holds the CPU for 0.1 s
(bundled model) to seconds (DeepFloyd IF); torch releases the GIL inside its kernels, so with a
thread the kernel answers cells, button clicks and the trame view *during* a step, while a task
would freeze them for each step's full length. VTK's OpenGL context belongs to one thread, hence
the split: after each step the worker publishes a snapshot (positions, and every few steps the ROI
map) under a lock and schedules ``refresh()`` on the kernel's event loop
(``loop.call_soon_threadsafe``); ``refresh()`` draws the newest snapshot, so slow drawing drops
frames instead of queueing them. Outside a kernel (scripts, tests) ``wait()`` pumps the refreshes.

Run / Pause / Stop. Pause ends the current ``Deformer.run`` after the step in progress (the
callback returns False); Run continues the same Deformer. Stop does the same and marks the run
finished: the viewer shows the final result (with the masked re-solve where it applies), and the
next Run starts a new Deformer from the sliders' weights and the picked control vertices. Either
way the Deformer stays resumable (``app.deformer.run()``, ``save_checkpoint``).
"""
from __future__ import annotations

import asyncio
import dataclasses
import io
import threading
import time
import warnings
from collections.abc import Sequence

import numpy as np

from meshup_nb.concepts import as_concepts
from meshup_nb.mesh import Mesh
from meshup_nb.names import is_plain
from meshup_nb.weightmaps import WeightMaps
from meshup_nb.widgets.display import LazyWidget
from meshup_nb.widgets.overlay import ROIOverlay
from meshup_nb.widgets.paint import ClickTools, WeightPainter
from meshup_nb.widgets.picking import ControlPicker
from meshup_nb.widgets.sliders import WeightSliders
from meshup_nb.widgets.viewer import Viewer, png_bytes

__all__ = ["MeshUpApp", "STATES"]

STATES = ("idle", "running", "paused", "stopped", "finished", "error")


class MeshUpApp(LazyWidget):
    """Viewer + control-vertex picking + weight painting + ROI overlay + weight sliders +
    Run/Pause/Stop + loss plot.

    source : Mesh or mesh file; concepts : prompts or Concept objects (their ``control`` sets seed
    the picker, as does ``control={index: ids}``); weights : initial slider values.
    config : DeformConfig for every run started here; denoiser : a Denoiser or a name (loaded once).
    viewer : default ``PyVistaViewer()`` (backend per :func:`default_backend`).
    refresh_every : ROI overlay refresh throttle, in steps.
    min_refresh_s : the 3D view is redrawn at most this often while running (plus at the end).

    The viewer shows the Deformer's normalised space (unit box), so picked vertex ids and brush
    radii refer to it; ids are the source mesh's geometry vertex ids.

    Clicks go to one tool at a time (``set_tool``): "pick" (control vertices, ``picker``) or
    "paint" (``painter``, whose maps start at the sliders' weights and follow them until the first
    stroke). Once a map is painted, Run passes the maps to the Deformer (``weight_maps``) instead
    of the sliders' weights.

    With a blend field config (``config.field.degree >= 1``) the sliders hold weights on the
    field's simplex; once the run is paused or done they show the field's mesh at their weights
    (J(w), one solve), and moving them does not make Run start a new run: the field covers every w.
    """

    def __init__(self, source: Mesh | str, concepts, weights: Sequence[float] | None = None, *,
                 control: dict[int, Sequence[int]] | None = None, denoiser="tiny", config=None,
                 viewer: Viewer | None = None, device: str = "cpu", checkpoint=None,
                 refresh_every: int = 5, min_refresh_s: float = 0.25, plot_every_s: float = 1.0):
        from meshup_nb.deform import DeformConfig, as_source, check_control
        from meshup_nb.guidance import Denoiser
        from meshup_nb.guidance.bsd import validate_weights
        from meshup_nb.registry import resolve_device

        # every argument is checked here, where the caller can still see it, not in the first Run
        self.source = as_source(source)
        self.mesh, self.normalization = self.source.normalized()
        self.concepts = as_concepts(concepts)
        control = check_control(control, len(self.concepts), self.mesh.n_vertices)
        if weights is not None:
            weights = validate_weights(weights, len(self.concepts))
        if config is not None and not isinstance(config, DeformConfig):
            raise TypeError(f"config must be a DeformConfig (e.g. DeformConfig(iterations=100)), got "
                            f"{type(config).__name__} {config!r}"[:200])
        if not isinstance(denoiser, (Denoiser, str)):
            raise TypeError(f"denoiser must be a Denoiser or a model name such as 'tiny', got {type(denoiser).__name__}")
        for what, value in (("refresh_every", refresh_every), ("min_refresh_s", min_refresh_s),
                            ("plot_every_s", plot_every_s)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"{what} must be a number >= 0, got {value!r}")
        self.config = config or DeformConfig()
        self.device = str(resolve_device(device))
        self.checkpoint = checkpoint
        self.min_refresh_s = float(min_refresh_s)
        self.plot_every_s = float(plot_every_s)
        self._denoiser = denoiser
        if viewer is None:
            from meshup_nb.widgets.viewer import PyVistaViewer

            viewer = PyVistaViewer()
        self.viewer = viewer
        textured = self.mesh.texture is not None and self.mesh.uv is not None
        viewer.set_mesh(self.mesh.vertices, self.mesh.faces, corner_uv=self.mesh.corner_uv() if textured else None,
                        texture=self.mesh.texture if textured else None)
        self.textured = textured
        self.tools = ClickTools(viewer, "pick")
        self.picker = ControlPicker(self.tools.view("pick"), self.mesh.vertices, self.mesh.faces, self.concepts,
                                    file_index_map=self.mesh.file_vertex_map)
        for i, c in enumerate(self.concepts):
            if c.control is not None:
                self.picker.set(i, c.control)
        for i, ids in control.items():
            self.picker.set(i, ids)
        field = self.config.field  # a field over the keyframes' simplex takes weights summing to 1
        full_field = field.is_field and field.domain(len(self.concepts))
        self.sliders = WeightSliders([c.name for c in self.concepts], weights, total="one" if full_field else "at_most_one")
        self.painter = WeightPainter(self.tools.view("paint"), self._starting_maps())
        self.painter.shown = False
        self.sliders.observe(self._sliders_moved)
        self.overlay = ROIOverlay(viewer, threshold=self.config.roi.threshold, every=refresh_every)
        self.overlay_concept: int | None = None

        self.deformer = None
        self.state = "idle"
        self.error: BaseException | None = None
        self._run_settings = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pause_requested = False
        self._stop_requested = False
        self._refresh_pending = False
        self._latest: dict = {}
        self._shown = dict(step=-1, roi_step=None, final=False, drawn_at=0.0, plotted_at=0.0, plotted_step=-1)
        self._ui: dict = {}

    # ------------------------------------------------------------------ runs
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _settings(self) -> tuple:
        maps = self.painted_maps()
        weights = None if self.config.field.is_field else tuple(self.sliders.weights)  # a field covers them all
        return (weights, tuple((c, tuple(ids.tolist())) for c, ids in self.picker.control().items()),
                None if maps is None else maps.tobytes())

    def painted_maps(self) -> np.ndarray | None:
        """(N, n) the painter's maps once any is painted (what Run passes as weight_maps), else None."""
        maps = self.painter.maps
        return maps.checked_values() if maps.painted.any() else None

    def _starting_maps(self) -> WeightMaps:
        names = [c.name for c in self.concepts]
        if not all(is_plain(n) for n in names) or len(set(names)) < len(names):
            names = [f"concept{j}" for j in range(len(names))]  # the maps' names become PLY attributes
        return WeightMaps.constant(self.mesh, self.sliders.weights, names)

    def _sliders_moved(self, weights) -> None:
        if not self.painter.maps.painted.any():  # unpainted maps are the sliders' weights
            self.painter.set_maps(self._starting_maps())
        d = self.deformer
        if d is not None and d.is_field and not self.running:  # explore the trained field: its mesh at w
            self.viewer.set_positions(d.field_mesh(weights, source_units=False))
            self.viewer.refresh()

    def set_tool(self, tool: str) -> None:
        """Where clicks go: "pick" (control vertices; the ROI map shows) or "paint" (the brush; the
        active concept's map shows)."""
        if tool not in ("pick", "paint"):
            raise ValueError(f"tool must be 'pick' or 'paint', got {tool!r}")
        self.tools.active = tool
        self.overlay.hidden = tool == "paint"  # the ROI map keeps updating, unseen, under the painted map
        self.painter.show(tool == "paint")
        if tool == "pick" and self.overlay.values is not None:
            self.overlay.update(self.overlay.values, force=True)

    def _denoiser_object(self):
        from meshup_nb.guidance import Denoiser
        from meshup_nb.registry import load_denoiser

        if not isinstance(self._denoiser, Denoiser):
            self._denoiser = load_denoiser(self._denoiser, device=self.device)
        return self._denoiser

    def new_deformer(self):
        """A fresh Deformer from the sliders' weights and the picked control vertices."""
        from meshup_nb.deform import Deformer

        if self.running:
            raise RuntimeError("a run is in progress; pause or stop it before starting a new one")
        concepts = [dataclasses.replace(c, control=None) for c in self.concepts]  # the picker is the source of truth
        # the source itself (not self.mesh): exports come out in its units; the Deformer normalises
        # it exactly as self.mesh was, so picked ids and viewer positions line up
        maps = self.painted_maps()
        self.deformer = Deformer(self.source, concepts, self.sliders.weights if maps is None else None,
                                 control=self.picker.control(), weight_maps=maps, denoiser=self._denoiser_object(),
                                 config=self.config, checkpoint=self.checkpoint, device=self.device)
        self._run_settings = self._settings()
        localized = self.deformer.localized
        if self.overlay_concept not in localized:
            self.overlay_concept = localized[0] if localized else None
        self.overlay.clear()
        with self._lock:
            self._latest = dict(step=0, vertices=self.deformer.vertices, roi=None, final=None)
        self._shown.update(step=-1, roi_step=None, final=False, plotted_step=-1)
        self.state = "idle"
        self.error = None
        return self.deformer

    def run(self, iterations: int | None = None, *, block: bool = False) -> None:
        """Start or continue the run in the background: ``iterations`` more steps (default: up to
        ``config.iterations``). A paused run continues with its own weights when the sliders and
        picks are unchanged; otherwise (or after Stop / the end) a new Deformer starts from them.
        ``block=True`` waits for the end (scripts)."""
        from meshup_nb.deform import check_iterations

        if self.running:
            raise RuntimeError("already running; press Pause or Stop (app.pause() / app.stop()) first")
        check_iterations(iterations, self.config.iterations)
        fresh = (self.deformer is None or self.state in ("stopped", "finished", "error")
                 or self._settings() != self._run_settings)
        if fresh:
            self.new_deformer()
        try:
            self._loop = asyncio.get_running_loop()  # the kernel's loop when called from a cell
        except RuntimeError:
            self._loop = None
        self._pause_requested = self._stop_requested = False
        self.state = "running"
        self._thread = threading.Thread(target=self._work, args=(self.deformer, iterations), name="meshup-run",
                                        daemon=True)
        self._thread.start()
        self._update_ui()
        if block:
            self.wait()

    def pause(self) -> None:
        """Stop after the current step; ``run()`` continues the same Deformer."""
        if self.running:
            self._pause_requested = True

    def stop(self) -> None:
        """Stop after the current step and finish: show the final result; the next run is new."""
        if self.running:
            self._stop_requested = True
            self.deformer.stop()
        elif self.deformer is not None and self.state in ("idle", "paused"):
            self._finish(self.deformer, "stopped")
            self.refresh()

    def wait(self, timeout: float | None = None):
        """Block until the run ends, drawing its progress; a kernel interrupt pauses the run.
        Returns the Deformer (raises if the run failed)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while self.running and (deadline is None or time.monotonic() < deadline):
                self._thread.join(0.1)
                self.refresh()
        except KeyboardInterrupt:
            self.pause()
            self._thread.join()
            warnings.warn(f"interrupted: paused at step {self.deformer.step_count}; app.run() continues",
                          RuntimeWarning, stacklevel=2)
        self.refresh()
        return self._result()

    async def wait_async(self, poll_s: float = 0.1):
        """``await app.wait_async()`` in a cell: like wait(), but the kernel's event loop keeps
        running (the trame view stays live)."""
        while self.running:
            await asyncio.sleep(poll_s)
        self.refresh()
        return self._result()

    def _result(self):
        if self.error is not None:
            raise RuntimeError(f"the run failed at step {self.deformer.step_count}: "
                               f"{type(self.error).__name__}: {self.error}") from self.error
        return self.deformer

    # ------------------------------------------------------------------ worker thread
    def _work(self, deformer, iterations) -> None:
        try:
            deformer.run(iterations, callbacks=[self._after_step], progress=False)
            if self._stop_requested:
                end = "stopped"
            elif deformer.step_count >= deformer.config.iterations and not deformer.interrupted:
                end = "finished"
            else:
                end = "paused"
        except Exception as exc:  # shown in the panel and re-raised by wait()
            self.error, end = exc, "error"
        if end in ("stopped", "finished"):
            self._finish(deformer, end)
        else:
            with self._lock:
                self.state = end
        self._schedule_refresh()

    def _finish(self, deformer, end: str) -> None:
        final = deformer.result_vertices(source_units=False).astype(np.float32)
        roi = self._roi_snapshot(deformer)
        with self._lock:
            self._latest.update(step=deformer.step_count, vertices=deformer.vertices, final=final)
            if roi is not None:
                self._latest["roi"] = (deformer.step_count, roi)
            self.state = end

    def _roi_snapshot(self, deformer) -> np.ndarray | None:
        c = self.overlay_concept
        if c is None or not deformer.roi.has_updates(c):
            return None
        return deformer.roi_map(c)

    def _after_step(self, deformer, record) -> bool:
        roi = self._roi_snapshot(deformer) if self.overlay.due(deformer.step_count) else None
        with self._lock:
            self._latest.update(step=deformer.step_count, vertices=deformer.vertices)
            if roi is not None:
                self._latest["roi"] = (deformer.step_count, roi)
        self._schedule_refresh()
        return not (self._pause_requested or self._stop_requested)

    def _schedule_refresh(self) -> None:
        loop = self._loop
        if loop is None or self._refresh_pending or loop.is_closed():
            return
        self._refresh_pending = True
        try:
            loop.call_soon_threadsafe(self._refresh_from_loop)
        except RuntimeError:  # the loop closed under us (kernel shutting down)
            self._refresh_pending = False

    def _refresh_from_loop(self) -> None:
        self._refresh_pending = False
        self.refresh()

    # ------------------------------------------------------------------ drawing (main thread)
    def refresh(self) -> None:
        """Draw the newest published state: positions, ROI overlay, progress, loss plot."""
        if self.deformer is None:
            return
        with self._lock:
            snap = dict(self._latest)
            state = self.state
        shown, now = self._shown, time.monotonic()
        final = snap.get("final") is not None
        changed = False
        if final and not shown["final"]:
            self.viewer.set_positions(snap["final"])
            self.viewer.reset_camera()  # the result may have moved or shrunk out of the source's framing
            shown["final"], changed = True, True
        elif not final and snap["step"] != shown["step"] and (
                now - shown["drawn_at"] >= self.min_refresh_s or state != "running"):
            self.viewer.set_positions(snap["vertices"])
            changed = True
        if changed:
            shown["step"] = snap["step"]
        roi = snap.get("roi")
        if roi is not None and roi[0] != shown["roi_step"] and (changed or state != "running"):
            self.overlay.update(roi[1], step=roi[0], force=True, refresh=False)
            shown["roi_step"] = roi[0]
            changed = True
        if changed:
            self.viewer.refresh()
            shown["drawn_at"] = now
        self._update_ui(plot=state != "running" or now - shown["plotted_at"] >= self.plot_every_s)

    def loss_figure(self, figsize=(5.0, 2.6), smoothing: int = 20):
        """A matplotlib Figure of the loss terms over the steps so far.

        SDS is noisy by nature (its value jumps by orders of magnitude between steps), so each term is
        drawn faintly as recorded with a running mean over ``smoothing`` steps on top; the
        regulariser, orders of magnitude smaller, has its own axis on the right.
        """
        from matplotlib.figure import Figure

        fig = Figure(figsize=figsize, dpi=90)
        ax = fig.add_subplot(111)
        history = list(self.deformer.history) if self.deformer is not None else []
        if history:
            steps = np.array([h["step"] for h in history])
            reg_ax = ax.twinx()
            lines = []
            for axis, key, label, colour in ((ax, "loss", "total", "C0"), (ax, "sds", "SDS", "C1"),
                                             (reg_ax, "reg", "reg x weight", "C2")):
                values = np.array([h[key] for h in history], dtype=np.float64)
                if key == "reg":
                    values = values * self.deformer.config.reg_weight
                axis.plot(steps, values, color=colour, lw=0.6, alpha=0.3)
                lines += axis.plot(steps, running_mean(values, smoothing), color=colour, lw=1.5,
                                   label=f"{label} (mean of {min(smoothing, len(values))})")
            reg_ax.set_ylabel("reg x weight", color="C2", fontsize=8)
            reg_ax.tick_params(axis="y", labelcolor="C2", labelsize=7)
            ax.legend(lines, [line.get_label() for line in lines], loc="upper right", fontsize=7)
        ax.set_xlabel("step")
        ax.set_ylabel("loss")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        return fig

    def snapshot(self):
        """An IPython PNG image of the 3D view (headless notebook output)."""
        from IPython.display import Image

        return Image(data=png_bytes(self.viewer.screenshot()), format="png")

    def save_screenshot(self, path) -> str:
        from pathlib import Path

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(png_bytes(self.viewer.screenshot()))
        return str(path)

    # ------------------------------------------------------------------ widget
    def _build_widget(self):
        """The viewer beside picking, painting and the sliders; Run/Pause/Stop, status and the loss plot."""
        import ipywidgets as w

        run = w.Button(description="Run", icon="play", button_style="success")
        pause = w.Button(description="Pause", icon="pause")
        stop = w.Button(description="Stop", icon="stop", button_style="danger")

        def guarded(action):
            def handler(_):
                try:
                    action()
                except Exception as exc:  # a button has nowhere to raise to: show it
                    self._ui["status"].value = f"<span style='color:#c00'>{type(exc).__name__}: {exc}</span>"
            return handler

        run.on_click(guarded(self.run))
        pause.on_click(guarded(self.pause))
        stop.on_click(guarded(self.stop))
        progress = w.IntProgress(value=0, min=0, max=max(1, self._iterations()), description="step")
        concept = w.Dropdown(options=[(c.name, i) for i, c in enumerate(self.concepts)],
                             value=self.overlay_concept if self.overlay_concept is not None else 0,
                             description="ROI of")
        concept.observe(lambda ch: self._set_overlay_concept(ch["new"]), names="value")
        status, plot = w.HTML(), w.Image(format="png")
        texture = w.Checkbox(value=self.textured, description="texture", disabled=not self.textured, indent=False)

        def on_texture(change):
            self.viewer.show_texture(change["new"])
            self.viewer.refresh()

        texture.observe(on_texture, names="value")
        tool = w.ToggleButtons(options=[("pick control vertices", "pick"), ("paint weights", "paint")],
                               value=self.tools.active, description="click to")
        tool.observe(lambda ch: self.set_tool(ch["new"]), names="value")
        self._ui = dict(run=run, pause=pause, stop=stop, progress=progress, status=status, plot=plot, concept=concept,
                        texture=texture, tool=tool)
        side = w.VBox([
            w.HTML("<b>weights</b>"), self.sliders.widget,
            tool, w.HTML("<b>control vertices</b>"), self.picker.widget,
            w.HTML("<b>painted weights</b>"), self.painter.widget,
            w.HTML("<b>ROI map</b>"), w.HBox([concept, self.overlay.widget]), texture,
            w.HBox([run, pause, stop]), progress, status, plot,
        ])
        self._update_ui(plot=True)
        return w.HBox([self.viewer.widget(), side])

    def _iterations(self) -> int:
        if self.deformer is not None:
            return int(self.deformer.config.iterations)
        if self.config.iterations is not None:
            return int(self.config.iterations)
        from meshup_nb.deform import denoiser_defaults

        return int(denoiser_defaults(self._denoiser_object())["iterations"])

    def _set_overlay_concept(self, c: int) -> None:
        self.overlay_concept = c
        if self.deformer is None or c not in self.deformer.localized:
            self.overlay.clear()
            return
        if self.running:
            self.overlay.last_step = None  # the worker sends this concept's map after its next step
        else:
            roi = self._roi_snapshot(self.deformer)
            if roi is not None:
                self.overlay.update(roi, force=True)

    def _update_ui(self, plot: bool = False) -> None:
        ui = self._ui
        if not ui:
            return
        d, state = self.deformer, self.state
        ui["run"].disabled = state == "running"
        ui["run"].description = "Continue" if state == "paused" else "Run"
        ui["pause"].disabled = state != "running"
        ui["stop"].disabled = state not in ("running", "paused")
        steps = d.step_count if d is not None else 0
        ui["progress"].max = max(1, self._iterations())
        ui["progress"].value = min(steps, ui["progress"].max)
        parts = [f"<b>{state}</b>", f"step {steps}/{self._iterations()}"]
        if d is not None and d.history:
            last = d.history[-1]
            parts.append(f"loss {last['loss']:.4g}")
            parts.append(f"{np.mean([h['seconds'] for h in d.history[-20:]]):.2f} s/step")
        if state in ("stopped", "finished") and d is not None:
            parts.append("showing the result" + (" (masked re-solve)" if d.uses_final_masked_solve else ""))
        if d is not None and state == "paused" and self._settings() != self._run_settings:
            parts.append("weights, picks or painted maps changed: Run starts a new run with them")
        if self.error is not None:
            parts.append(f"<span style='color:#c00'>{type(self.error).__name__}: {self.error}</span>")
        ui["status"].value = " · ".join(parts)
        if plot and d is not None and self._shown["plotted_step"] != steps:
            buf = io.BytesIO()
            self.loss_figure().savefig(buf, format="png")
            ui["plot"].value = buf.getvalue()
            self._shown.update(plotted_at=time.monotonic(), plotted_step=steps)

    def _ipython_display_(self) -> None:
        from IPython.display import display

        display(self.widget)

    def __repr__(self) -> str:
        names = ", ".join(f"{c.name}:{w:.2f}" for c, w in zip(self.concepts, self.sliders.weights))
        steps = self.deformer.step_count if self.deformer is not None else 0
        return f"MeshUpApp({names}; {self.state}, step {steps}/{self._iterations()}; viewer {self.viewer.backend!r})"


def running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """values : (T,) -> (T,) trailing mean over the last ``window`` entries (fewer at the start)."""
    values = np.asarray(values, dtype=np.float64)
    cumulative = np.concatenate([[0.0], np.cumsum(values)])
    ends = np.arange(1, len(values) + 1)
    starts = np.maximum(ends - max(int(window), 1), 0)
    return (cumulative[ends] - cumulative[starts]) / (ends - starts)
