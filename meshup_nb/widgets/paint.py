"""WeightPainter: the brush for painted blend weights, on the notebook's 3D view.

The maths (strokes, falloff, fill, grow, normalisation, undo, files) is meshup_nb.weightmaps'; this
panel turns the viewer's clicks into those edits and draws the result: the active concept's map as
the overlay, with vertices never painted in their own colour (``NEVER_PAINTED_COLOR``) apart from
those painted 0, and the brush's footprint as a ring on the surface around the last stroke.

Strokes. Each click is one stroke. The Viewer protocol reports clicks only: in the PyVista/trame
view VTK does receive the page's mouse moves, but a left-button drag turns the camera and pyvista's
picker fires on the button press, so no drag reaches Python. A caller that has the pointer's path
(another backend, a script) paints a drag with :meth:`WeightPainter.paint` ``(points, extend=True)``
point by point: one stroke, one undo step.

:class:`ClickTools` shares one viewer's clicks between tools (the control-vertex picker and this
brush in MeshUpApp): each click goes to the active tool only.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from meshup_nb.weightmaps import BRUSH_MODES, DISTANCES, FALLOFFS, Brush, WeightMapError, WeightMaps
from meshup_nb.widgets.display import LazyWidget, attach_picking
from meshup_nb.widgets.viewer import Viewer

__all__ = ["ClickTools", "NEVER_PAINTED_COLOR", "WeightPainter"]

NEVER_PAINTED_COLOR = "#d9d9d9"  # light grey: apart from every colour of the map's scale, 0 included
FOOTPRINT_COLOR = "#ff00ff"
_SHADES = 256  # colours of the map's scale; one more below them is "never painted"
_FOOTPRINT_LEVEL = 1e-3  # the ring sits where the brush's effect fades out


class ClickTools:
    """One viewer's clicks, given to one tool at a time. ``view(tool)`` is the viewer as that tool
    sees it (every call passes through, but its ``on_pick`` registers with this router);
    ``active`` names the tool clicks go to."""

    def __init__(self, viewer: Viewer, active: str):
        self.viewer = viewer
        self.active = active
        self._tools: dict[str, tuple] = {}
        self._attached = False

    def view(self, tool: str) -> _ToolView:
        return _ToolView(self, tool)

    def register(self, tool: str, callback, on_miss=None) -> None:
        if not self._attached:  # raises PickingUnavailableError where the backend cannot pick
            self.viewer.on_pick(self._pick, on_miss=self._miss)
            self._attached = True
        self._tools[tool] = (callback, on_miss)

    def _pick(self, vertex_id: int) -> None:
        callback, _ = self._tools.get(self.active, (None, None))
        if callback is not None:
            callback(vertex_id)

    def _miss(self) -> None:
        _, on_miss = self._tools.get(self.active, (None, None))
        if on_miss is not None:
            on_miss()


class _ToolView:
    def __init__(self, tools: ClickTools, tool: str):
        self._tools, self._tool = tools, tool

    def on_pick(self, callback, on_miss=None) -> None:
        self._tools.register(self._tool, callback, on_miss)

    def __getattr__(self, name):
        return getattr(self._tools.viewer, name)


class WeightPainter(LazyWidget):
    """Paint ``maps`` (a :class:`~meshup_nb.weightmaps.WeightMaps` over the mesh ``viewer`` shows,
    in the same vertex order) with ``brush`` for the ``active`` concept.

    interactive : "auto" paints on the viewer's clicks when it can pick (otherwise the status says
        why); True insists (raises); False never attaches (paint from code).
    cmap : the colour scale of the map (0 .. 1).
    """

    def __init__(self, viewer: Viewer, maps: WeightMaps, *, brush: Brush | None = None, active=0,
                 interactive: bool | str = "auto", cmap: str = "viridis"):
        if not isinstance(maps, WeightMaps):
            raise TypeError(f"WeightPainter paints a WeightMaps (WeightMaps.constant(mesh, weights)), got "
                            f"{type(maps).__name__}")
        self.viewer = viewer
        self.maps = maps
        self.active = maps.index(active)
        self.brush = Brush(radius=0.1) if brush is None else brush
        self.colors = _scale_colors(cmap)
        self.shown = True  # whether the overlay and footprint are drawn (off while the ROI map owns the view)
        self.last_vertex: int | None = None
        self._ui: dict = {}
        self.interactive, self.status = attach_picking(
            self, interactive, off="painting by click is off (interactive=False); paint with painter.paint(vertex)",
            on=f"click the mesh to paint {self.maps.names[self.active]!r}")

    # ------------------------------------------------------------------ settings
    def set_active(self, concept) -> None:
        self.active = self.maps.index(concept)
        self.draw()

    def set_brush(self, **changes) -> Brush:
        """Change brush settings (radius, strength, value, falloff, distance, mode, mirror_x); the
        Brush checks them. Redraws the footprint at the last stroke."""
        self.brush = dataclasses.replace(self.brush, **changes)
        self.draw()
        return self.brush

    def set_maps(self, maps: WeightMaps) -> None:
        """Paint other maps of the same mesh and concepts (a load, or new starting weights)."""
        maps.check_mesh((self.maps.vertices, self.maps.faces))
        if maps.names != self.maps.names:
            raise WeightMapError(f"maps for concepts {maps.names}, but this painter paints {self.maps.names}")
        self.maps = maps
        self.draw()

    # ------------------------------------------------------------------ edits
    def paint(self, points, *, extend: bool = False) -> int:
        """One stroke at ``points`` (a vertex id, surface points (3,)/(K,3), or vertex ids);
        ``extend=True`` continues the last stroke (a drag). Returns the vertices touched."""
        touched = self.maps.stroke(self.active, self.brush, points, extend=extend)
        ids = np.asarray(points)
        self.last_vertex = int(ids.ravel()[-1]) if np.issubdtype(ids.dtype, np.integer) else self._nearest(ids)
        return self._done(f"{self.brush.mode} stroke: {touched} vertices of {self.maps.names[self.active]!r}", touched)

    def handle_pick(self, vertex_id: int) -> None:
        """A click on vertex ``vertex_id``: one stroke there."""
        self.paint(int(vertex_id))

    def handle_miss(self) -> None:
        self.status = "the click missed the mesh: nothing painted (click on the surface)"
        self._update_ui()

    def fill(self, vertex: int | None = None) -> int:
        """Set the brush's value on the connected component holding ``vertex`` (default: the last stroke's)."""
        vertex = self._target(vertex)
        n = self.maps.fill_component(self.active, vertex, self.brush.value, mirror_x=self.brush.mirror_x)
        return self._done(f"filled a component of {n} vertices with {self.brush.value:g}", n)

    def grow(self, vertex: int | None = None, reach=None) -> int:
        """Set the brush's value on the region grown from ``vertex`` (default: the last stroke's) out
        to ``reach`` (default: the brush radius, along the surface; an int counts edge rings)."""
        vertex = self._target(vertex)
        reach = self.brush.radius if reach is None else reach
        n = self.maps.grow(self.active, vertex, reach, self.brush.value, mirror_x=self.brush.mirror_x)
        return self._done(f"grew a region of {n} vertices with {self.brush.value:g}", n)

    def normalize(self, lock: bool = True) -> int:
        """Scale weights down where they sum above 1, keeping the active concept's (``lock``) or all alike."""
        n = self.maps.normalize(locked=self.active if lock else None)
        return self._done(f"normalised {n} vertices" + (f" ({self.maps.names[self.active]!r} locked)" if lock else ""), n)

    def undo(self) -> bool:
        done = self.maps.undo()
        self._done("undone" if done else "nothing to undo", int(done))
        return done

    def redo(self) -> bool:
        done = self.maps.redo()
        self._done("redone" if done else "nothing to redo", int(done))
        return done

    def save(self, path: str | os.PathLike) -> Path:
        """Write the maps (.npz everything, .npy values, .ply weight_<name> attributes + quality)."""
        return self.maps.save(path, active=self.active)

    def load(self, path: str | os.PathLike) -> None:
        """Paint the maps in a file saved for this mesh, in this painter's concept order."""
        self.set_maps(WeightMaps.load(path, (self.maps.vertices, self.maps.faces), names=self.maps.names,
                                      auto_normalize=self.maps.auto_normalize))

    # ------------------------------------------------------------------ drawing
    def display_values(self) -> np.ndarray:
        """(N,) what the overlay draws: the active map, and below the scale (its own colour) where
        the concept was never painted."""
        values = self.maps.map(self.active)
        values[~self.maps.painted[:, self.active]] = -1.0 / _SHADES
        return values

    def draw(self, refresh: bool = True) -> None:
        """The active map as the overlay and the brush's footprint around the last stroke."""
        if not self.shown:
            return
        v = self.viewer
        v.set_scalars(self.display_values(), clim=(-1.0 / _SHADES, 1.0), cmap=self.colors)
        footprint = None if self.last_vertex is None else self.maps.footprint(self.brush, self.last_vertex)
        if footprint is None or footprint.max() <= _FOOTPRINT_LEVEL:
            v.set_contour(None)
        else:
            v.set_contour(footprint, _FOOTPRINT_LEVEL, color=FOOTPRINT_COLOR)
        if refresh:
            v.refresh()
        self._update_ui()

    def show(self, on: bool = True) -> None:
        """Draw the painted map (on) or leave the overlay to others (off: removes it)."""
        self.shown = bool(on)
        if self.shown:
            self.draw()
        else:
            self.viewer.set_scalars(None)
            self.viewer.set_contour(None)
            self.viewer.refresh()

    def _done(self, status: str, count: int) -> int:
        self.status = status
        self.draw()
        return count

    def _target(self, vertex) -> int:
        if vertex is None:
            if self.last_vertex is None:
                raise WeightMapError("no stroke yet to fill or grow from: click the mesh first, or give a vertex id")
            return self.last_vertex
        return int(vertex)

    def _nearest(self, points: np.ndarray) -> int:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)[-1]
        return int(np.argmin(((self.maps.vertices - p) ** 2).sum(1)))

    # ------------------------------------------------------------------ widget
    def _build_widget(self):
        """Concept, mode, brush sliders, falloff, distance, X-mirror, fill/grow, normalise (with
        lock), undo/redo and save/load."""
        import ipywidgets as w

        b = self.brush
        concept = w.Dropdown(options=[(n, i) for i, n in enumerate(self.maps.names)], value=self.active,
                             description="paint")
        mode = w.ToggleButtons(options=list(BRUSH_MODES), value=b.mode, description="mode",
                               style={"button_width": "auto"})
        radius = w.FloatSlider(value=b.radius, min=0.01, max=0.5, step=0.01, description="radius")
        strength = w.FloatSlider(value=b.strength, min=0.0, max=1.0, step=0.05, description="strength")
        value = w.FloatSlider(value=b.value, min=0.0, max=1.0, step=0.05, description="value")
        falloff = w.Dropdown(options=list(FALLOFFS), value=b.falloff if isinstance(b.falloff, str) else FALLOFFS[0],
                             description="falloff")
        distance = w.ToggleButtons(options=list(DISTANCES), value=b.distance, description="distance",
                                   style={"button_width": "auto"})
        mirror = w.Checkbox(value=b.mirror_x, description="X-mirror", indent=False)
        buttons = {name: w.Button(description=label, icon=icon) for name, label, icon in (
            ("fill", "Fill", "fill-drip"), ("grow", "Grow", "expand"), ("normalize", "Normalise", "balance-scale"),
            ("undo", "Undo", "undo"), ("redo", "Redo", "redo"), ("save", "Save", "save"),
            ("load", "Load", "folder-open"))}
        lock = w.Checkbox(value=True, description="lock active", indent=False)
        path = w.Text(value="weights.npz", description="file", placeholder="maps.npz | .npy | .ply")
        status = w.HTML()

        concept.observe(lambda ch: self.set_active(ch["new"]), names="value")
        for control, field in ((mode, "mode"), (radius, "radius"), (strength, "strength"), (value, "value"),
                               (falloff, "falloff"), (distance, "distance"), (mirror, "mirror_x")):
            control.observe(lambda ch, field=field: self._guarded(self.set_brush, **{field: ch["new"]}), names="value")
        actions = dict(fill=self.fill, grow=self.grow, normalize=lambda: self.normalize(lock.value), undo=self.undo,
                       redo=self.redo, save=lambda: self._saved(path.value), load=lambda: self.load(path.value))
        for name, button in buttons.items():
            button.on_click(lambda _, action=actions[name]: self._guarded(action))
        self._ui = dict(concept=concept, mode=mode, radius=radius, strength=strength, value=value, falloff=falloff,
                        distance=distance, mirror=mirror, lock=lock, path=path, status=status, **buttons)
        self._update_ui()
        return w.VBox([concept, mode, radius, strength, value, w.HBox([falloff, distance]), mirror,
                       w.HBox([buttons["fill"], buttons["grow"]]), w.HBox([buttons["normalize"], lock]),
                       w.HBox([buttons["undo"], buttons["redo"]]), w.HBox([path, buttons["save"], buttons["load"]]),
                       status])

    def _saved(self, path) -> None:
        self.status = f"saved {self.save(path)}"
        self._update_ui()

    def _guarded(self, action, *args, **kwargs) -> None:
        try:
            action(*args, **kwargs)
        except (ValueError, OSError) as exc:  # a control has nowhere to raise to: the status shows it
            self.status = f"<span style='color:#c00'>{exc}</span>"
            self._update_ui()

    def _update_ui(self) -> None:
        ui = self._ui
        if not ui:
            return
        ui["undo"].disabled = not self.maps.can_undo
        ui["redo"].disabled = not self.maps.can_redo
        painted = int(self.maps.painted[:, self.active].sum())
        ui["status"].value = (f"<small>{self.status} · {self.maps.names[self.active]!r} painted at {painted} of "
                              f"{self.maps.n_vertices} vertices</small>")

    def _ipython_display_(self) -> None:
        from IPython.display import display

        display(self.widget)

    def __repr__(self) -> str:
        return (f"WeightPainter({self.maps.names}; active {self.maps.names[self.active]!r}, {self.brush.mode}, "
                f"radius {self.brush.radius:g})")


def _scale_colors(cmap: str) -> list[str]:
    """The overlay's lookup table: the never-painted colour, then ``_SHADES`` colours of ``cmap``."""
    import matplotlib
    from matplotlib.colors import to_hex

    scale = matplotlib.colormaps[cmap]
    return [NEVER_PAINTED_COLOR] + [to_hex(scale(i / (_SHADES - 1))) for i in range(_SHADES)]
