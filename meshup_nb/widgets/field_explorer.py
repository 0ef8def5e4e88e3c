"""Explore a blend field live: the field's own mesh at the current weights (J(w), then one Poisson
solve; ``BlendField.vertices``), not an interpolation between keyframes.

Drag and release. ipywidgets 8 sends a slider's value while it is dragged (``continuous_update``)
and once more where it is let go, with nothing that tells the two apart, so the release here is the
drag pausing: ``settle_after_s`` after the last move, on a timer of the kernel's event loop (as the
keyframe explorer settles). During a drag a move is solved exactly, but after its first move at
most once per ``preview_every_s`` (moves in between are dropped, not queued), and the viewer draws its coarse
stand-in of the mesh; at the release the field is solved at the final weights and drawn in full.
Where no event loop runs (scripts, tests) every move is the exact solve, drawn in full.

Even steps. The path slider runs along a path through the simplex (default: the unmuted concepts'
corners in order, from the source where the domain has it). In "raw" mode its ``steps`` equal
steps are equal steps in w; in "even" mode equal steps of the shape's arc length
(``blendfield.field_path``: Chamfer between neighbouring samples, measured once per path). The
raw weights each position stands for are shown beside it and on the concept sliders. The scrub
bar (Play) plays the path in the chosen mode. :meth:`FieldExplorer.even_weights` is the mapping
back, the raw w of each even step (``blendfield.even_grid`` for a KeyframeSet).

Bake. The current weights become a gallery keyframe (``KeyframeGallery.add``): the field's mesh,
or that refined by k more BSD steps from J(w) (``Deformer.bake``), which needs the Deformer that
trained the field. A loaded BlendField carries no denoiser and bakes with k = 0 only. The k steps
run in the kernel, which waits for them.

Mute (``WeightSliders.mute``): the concept's slider is disabled at 0; on the field's simplex
(weights summing to 1) the others are renormalised to share its weight, over the sum <= 1 domain
the source takes it. The default path leaves muted concepts out.
"""
from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from meshup_nb.blendfield import BlendField, BlendFieldError, check_weights, corner_path, field_path, path_weights
from meshup_nb.widgets.gallery import KeyframeGallery, SettlesAfterDrags
from meshup_nb.widgets.sliders import WeightSliders
from meshup_nb.widgets.viewer import Viewer

__all__ = ["FieldExplorer", "MODES"]

MODES = ("raw", "even")
NO_REFINING = ("a loaded field bakes its own mesh only (0 BSD steps): refining needs the Deformer that "
               "trained it, FieldExplorer(viewer, deformer)")


class FieldExplorer(SettlesAfterDrags):
    """Concept sliders, an even/raw path slider with a scrub bar, Bake and Mute over a blend field.

    field : a BlendField (``Deformer.blend_field()``, ``Deformer.load_field``) or a Deformer that
        trains one (its field as it is now; Bake can then refine by BSD steps).
    gallery : the KeyframeGallery that Bake adds to (default: a new, empty one on this viewer).
    steps : positions of the path slider (steps + 1 weight vectors, ends included).
    waypoints : (P,n) the path through the simplex (default: see the module docstring).
    settle_after_s, preview_every_s : the release and the drag's throttle (module docstring);
        settle_after_s=None draws every move exactly, in full.

    ``weights`` the current weights, ``shown_weights`` those of the mesh in the viewer (they differ
    while a drag's moves are dropped), ``solves`` how many meshes were solved, ``baked`` {gallery
    index: the refined Deformer, or None for the field's own mesh}.
    """

    def __init__(self, viewer: Viewer, field, *, gallery: KeyframeGallery | None = None, steps: int = 10,
                 waypoints=None, settle_after_s: float | None = 0.25, preview_every_s: float = 0.05,
                 bake_progress: bool = False):
        import ipywidgets as w

        self.deformer = None
        if not isinstance(field, BlendField):
            if not getattr(field, "is_field", False):
                raise TypeError(f"FieldExplorer needs a BlendField or a Deformer training one (config field.degree "
                                f">= 1), got {type(field).__name__}; explore keyframes with BlendExplorer")
            self.deformer, field = field, field.blend_field()
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"FieldExplorer: steps must be a positive integer, got {steps!r}")
        self.field, self.viewer, self.steps = field, viewer, steps
        self.names, self.full = list(field.names), field.field.full
        self.waypoints = None if waypoints is None else check_weights(waypoints, field.n_concepts, full=self.full).numpy()
        self.settle_after_s, self.preview_every_s = settle_after_s, float(preview_every_s)
        self.bake_progress = bake_progress
        faces, n, N = field.source.faces, field.n_concepts, field.source.n_vertices
        self.gallery = gallery if gallery is not None else KeyframeGallery(
            viewer, np.empty((0, N, 3)), np.empty((0, n)), faces, self.names)
        self.baked: dict[int, object] = {}
        self.solves = 0
        self._solved_at = -np.inf
        self._settle_handle = None
        self._paths: dict = {}
        self._widget = None
        self.status = w.HTML()
        self.sliders = WeightSliders(self.names, field.weights.tolist(), total="one" if self.full else "at_most_one",
                                     mutable=True, on_change=self._guarded(lambda ws: self.show(ws, preview=True)))
        self.mode = w.ToggleButtons(options=[("raw w", "raw"), ("even shape steps", "even")], value="raw",
                                    description="path")
        self.position = w.IntSlider(value=0, min=0, max=steps, description="along", continuous_update=True)
        self.play = w.Play(value=0, min=0, max=steps, interval=250, description="play the path")
        w.link((self.play, "value"), (self.position, "value"))  # in the kernel, so a script drives it too
        self.stands_for = w.HTML("<i>move along the path, or play it</i>")
        self._moving_position = False
        self.position.observe(self._guarded(self._position_moved), names="value")
        self.mode.observe(self._guarded(lambda ch: self.goto(self.position.value, preview=True)), names="value")
        self.refine = w.BoundedIntText(value=0, min=0, max=100_000, description="+ BSD steps",
                                       disabled=self.deformer is None,
                                       tooltip="0: the field's mesh" if self.deformer else NO_REFINING)
        self.bake_button = w.Button(description="Bake", icon="camera", tooltip="add the current weights to the gallery")
        self.bake_button.on_click(self._guarded(lambda _: self.bake(self.refine.value)))
        viewer.set_mesh(field.source.vertices, faces)
        self.weights = self.shown_weights = self.sliders.weights
        self._draw(np.asarray(self.weights), preview=False)

    # ------------------------------------------------------------------ live view
    def show(self, weights: Sequence[float], *, preview: bool = False) -> np.ndarray:
        """Show the field's mesh at ``weights`` (n,) (BlendFieldError off the field's simplex);
        preview=True (what a drag does) throttles and draws the coarse stand-in until the release
        (module docstring). Returns the (N,3) positions now in the viewer, in the source's units."""
        w = check_weights(weights, self.field.n_concepts, full=self.full).numpy()
        self.weights = w.tolist()
        dragging = self._settle_handle is not None  # a move before this one awaits its release
        if preview and self._schedule_settle():
            if not dragging or time.monotonic() - self._solved_at >= self.preview_every_s:
                self._draw(w, preview=True)
        else:
            if self._settle_handle is not None:  # this exact frame is the release
                self._settle_handle.cancel()
                self._settle_handle = None
            self._draw(w, preview=False)
        self._update_status()
        return self.positions

    def settle(self) -> None:
        """The release: solve at the final weights if a dropped move left them unshown, and draw
        the full mesh."""
        self._settle_handle = None
        if self.shown_weights != self.weights:
            self._draw(np.asarray(self.weights), preview=False)
        elif self.viewer.settle():
            self.viewer.refresh()
        self._update_status()

    def _draw(self, w: np.ndarray, *, preview: bool) -> None:
        self.positions = self.field.vertices(w)
        self.viewer.set_positions(self.positions, preview=preview)
        self.shown_weights, self.solves, self._solved_at = w.tolist(), self.solves + 1, time.monotonic()
        self.viewer.refresh()

    def set(self, weights: Sequence[float]) -> np.ndarray:
        """Move the concept sliders to ``weights`` and show the field's exact mesh there (a cell's
        call; a drag of the sliders previews)."""
        self.sliders.set_weights(weights, notify=False)
        return self.show(self.sliders.weights)

    def mute(self, index: int, muted: bool = True) -> list[float]:
        """Mute (or unmute) a concept, as its toggle does (see the module docstring)."""
        return self.sliders.mute(index, muted)

    # ------------------------------------------------------------------ the path
    def _route(self) -> np.ndarray:
        if self.waypoints is not None:
            return self.waypoints
        loud = [j for j in range(self.field.n_concepts) if j not in self.sliders.muted]
        return corner_path(self.field.n_concepts, full=self.full, concepts=loud)

    def path(self):
        """The field's :class:`ShapePath` along this explorer's path (measured once per set of
        muted concepts)."""
        key = tuple(sorted(self.sliders.muted))
        if key not in self._paths:
            self._paths[key] = field_path(self.field, self._route())
        return self._paths[key]

    def path_weights(self, mode: str | None = None) -> np.ndarray:
        """(steps+1, n) the raw weights of the path slider's positions in ``mode`` (default: the
        mode shown): equal steps in w ("raw") or in the shape's arc length ("even")."""
        mode = self.mode.value if mode is None else mode
        if mode not in MODES:
            raise ValueError(f"path mode must be one of {MODES}, got {mode!r}")
        if mode == "even":
            return self.even_weights()
        return path_weights(self._route(), np.linspace(0.0, 1.0, self.steps + 1), full=self.full)

    def even_weights(self) -> np.ndarray:
        """The mapping back: (steps+1, n) raw weights that the even slider's equal shape steps
        stand for (``ShapePath.even_weights``)."""
        return self.path().even_weights(self.steps)

    def goto(self, k: int, *, preview: bool = False) -> np.ndarray:
        """Show path position k (0..steps) in the current mode, exactly (preview=True: as a drag of
        the path slider or a Play tick does); the path slider and the concept sliders follow."""
        if not 0 <= k <= self.steps:
            raise IndexError(f"path position {k} out of range 0..{self.steps}")
        w = self.path_weights()[k]
        if self.position.value != k:
            self._moving_position = True
            try:
                self.position.value = k
            finally:
                self._moving_position = False
        self.sliders.set_weights(w, notify=False)  # rounded on the sliders; the mesh is at w itself
        V = self.show(w, preview=preview)
        parts = " · ".join(f"{n} {x:.3f}" for n, x in zip(self.names, w))
        self.stands_for.value = f"{self.mode.value} step {k}/{self.steps} stands for <b>{parts}</b>"
        return V

    def _position_moved(self, change) -> None:
        if not self._moving_position:
            self.goto(change["new"], preview=True)

    # ------------------------------------------------------------------ bake
    def bake(self, steps: int = 0) -> int:
        """Add the current weights to the gallery: the field's mesh (steps=0) or that refined by
        ``steps`` BSD steps from J(w) (needs the Deformer; see the module docstring). Returns the
        new keyframe's gallery index."""
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"bake: steps must be an integer >= 0, got {steps!r}")
        w = list(self.weights)
        if steps and self.deformer is None:
            raise BlendFieldError(f"bake: steps={steps}, but {NO_REFINING}")
        run = None
        if steps:
            self.status.value = f"baking {w} with {steps} BSD steps..."
            run = self.deformer.bake(w, steps, progress=self.bake_progress)
            V = run.result_vertices()
        else:
            V = self.field.vertices(w)
        k = self.gallery.add(V, w, label=f"+{steps} steps" if steps else None)
        self.baked[k] = run
        self._update_status()
        return k

    # ------------------------------------------------------------------ widget
    def _guarded(self, action):
        """A widget callback that shows its error instead of raising it into the void."""
        def handler(arg):
            try:
                action(arg)
            except (ValueError, IndexError, RuntimeError) as exc:
                self.status.value = f"<span style='color:#c00'>{type(exc).__name__}: {exc}</span>"
        return handler

    def _update_status(self) -> None:
        shown = " · ".join(f"{n} {x:.2f}" for n, x in zip(self.names, self.shown_weights))
        state = "drag preview" if self._settle_handle is not None else "exact"
        self.status.value = (f"field mesh at <b>{shown}</b> ({state}) · {self.solves} solves · "
                             f"{len(self.gallery)} baked")

    @property
    def widget(self):
        if self._widget is None:
            import ipywidgets as w

            note = [] if self.deformer is not None else [w.HTML(f"<small>{NO_REFINING}</small>")]
            self._widget = w.VBox([
                self.sliders.widget, self.mode, w.HBox([self.play, self.position]), self.stands_for,
                w.HBox([self.bake_button, self.refine]), *note, self.status, self.gallery.widget])
        return self._widget

    def _ipython_display_(self) -> None:
        from IPython.display import display

        display(self.widget)
