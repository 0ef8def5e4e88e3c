"""Control-vertex selection per concept: click (or call) to add/remove, brush by radius, save/load.

The selections are what ``Deformer(control=...)`` and ``meshup-nb deform --control I:FILE`` take:
vertex ids of the mesh given here (the Deformer's welded geometry vertices). Files: ``.txt`` one id
per line (whitespace or commas also read), ``.json`` a list, ``.npy`` an int64 array; the files the
picker saves state that they hold geometry ids, so the command line, whose default for files that
state nothing is the mesh file's own numbering (as Blender or MeshLab number it), reads them right.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from meshup_nb.concepts import read_control_file, read_vertex_ids, write_vertex_ids  # the files the CLI reads
from meshup_nb.geodesic import SurfaceDistance
from meshup_nb.widgets.display import LazyWidget, attach_picking
from meshup_nb.widgets.viewer import Viewer

__all__ = ["CONCEPT_COLORS", "ControlPicker", "read_vertex_ids", "write_vertex_ids"]

# matplotlib's tab10, minus the greys and the yellow-green that vanish on the ROI colour map
CONCEPT_COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")
METRICS = ("geodesic", "euclidean")


class ControlPicker(LazyWidget):
    """Per-concept control-vertex sets over one mesh, drawn as coloured markers on a viewer.

    vertices : (N,3) float  positions picks and brush radii refer to (the Deformer's normalised
        space when used with a Deformer: the mesh fits a unit box, so radius 0.1 is a tenth of it).
    faces : (F,3) int
    concepts : names (or Concept objects) in the Deformer's order.
    interactive : "auto" attaches to the viewer's clicks when it can pick (otherwise the widget
        says why not and how to switch); True insists (raises); False never attaches.
    file_index_map : (M,) int, optional  the mesh file's vertex -> these vertices, -1 for one no face
        uses (``Mesh.file_vertex_map``),
        so that id files in the file's own numbering (from Blender, MeshLab) load correctly.

    A click (or :meth:`handle_pick`) brushes around the clicked vertex for the ``active`` concept,
    adding or removing (``mode``) everything within ``radius`` (0: just that vertex).
    """

    def __init__(self, viewer: Viewer, vertices: np.ndarray, faces: np.ndarray, concepts: Sequence,
                 *, colors: Sequence[str] | None = None, radius: float = 0.0, metric: str = "geodesic",
                 interactive: bool | str = "auto", file_index_map: np.ndarray | None = None):
        self.viewer = viewer
        self.file_index_map = None if file_index_map is None else np.asarray(file_index_map, dtype=np.int64)
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"ControlPicker needs vertices (N,3) and faces (F,3), got {self.vertices.shape} "
                             f"and {self.faces.shape}")
        self.names = [getattr(c, "name", None) or str(c) for c in concepts]
        if not self.names:
            raise ValueError("ControlPicker needs at least one concept")
        palette = list(colors) if colors is not None else list(CONCEPT_COLORS)
        self.colors = [palette[i % len(palette)] for i in range(len(self.names))]
        self._sets = [np.zeros(0, dtype=np.int64) for _ in self.names]
        self.active = 0
        self.mode = "add"
        self.radius = float(radius)
        self.metric = self._check_metric(metric)
        self._distance: SurfaceDistance | None = None
        self._last_pick: int | None = None
        self._ui: dict = {}
        self.interactive, self.status = attach_picking(
            self, interactive, off="picking by click is off (interactive=False); select vertices in code",
            on=f"click the mesh to pick (backend {viewer.backend!r})")
        for c in range(len(self.names)):
            self._draw(c)

    # ------------------------------------------------------------------ state
    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def ids(self, concept: int) -> np.ndarray:
        """(K,) sorted int64 control vertex ids of a concept."""
        return self._sets[self._check_concept(concept)].copy()

    def control(self) -> dict[int, np.ndarray]:
        """{concept index: ids} for the concepts with a non-empty selection (``Deformer(control=...)``)."""
        return {c: ids.copy() for c, ids in enumerate(self._sets) if ids.size}

    def add(self, concept: int, ids) -> np.ndarray:
        c = self._check_concept(concept)
        self._sets[c] = np.union1d(self._sets[c], self._check_ids(ids))
        self._changed(c)
        return self.ids(c)

    def remove(self, concept: int, ids) -> np.ndarray:
        c = self._check_concept(concept)
        self._sets[c] = np.setdiff1d(self._sets[c], self._check_ids(ids))
        self._changed(c)
        return self.ids(c)

    def clear(self, concept: int | None = None) -> None:
        targets = range(len(self.names)) if concept is None else [self._check_concept(concept)]
        for c in targets:
            self._sets[c] = np.zeros(0, dtype=np.int64)
            self._changed(c)

    def set(self, concept: int, ids) -> np.ndarray:
        c = self._check_concept(concept)
        self._sets[c] = np.unique(self._check_ids(ids))
        self._changed(c)
        return self.ids(c)

    # ------------------------------------------------------------------ brush
    def nearest(self, point) -> int:
        """The vertex closest to a 3D point (for picks written as code, e.g. 'the top')."""
        p = np.asarray(point, dtype=np.float64).ravel()
        if p.shape != (3,):
            raise ValueError(f"nearest() takes a 3D point, got {np.asarray(point).tolist()}")
        return int(np.argmin(((self.vertices - p) ** 2).sum(1)))

    def within(self, center: int, radius: float, metric: str | None = None) -> np.ndarray:
        """(K,) ids within ``radius`` of vertex ``center``: straight-line distance ("euclidean") or
        distance along the surface ("geodesic", the heat method through libigl; it never jumps
        across a gap the way a Euclidean ball does)."""
        center = int(self._check_ids([center])[0])
        metric = self._check_metric(metric or self.metric)
        if radius < 0:
            raise ValueError(f"brush radius must be >= 0, got {radius}")
        if radius == 0:
            return np.array([center], dtype=np.int64)
        if metric == "euclidean":
            d = np.linalg.norm(self.vertices - self.vertices[center], axis=1)
        else:
            d = self._surface_distance()(center)
        return np.flatnonzero(d <= radius).astype(np.int64)

    def brush(self, concept: int, center: int, radius: float | None = None, metric: str | None = None,
              *, remove: bool = False) -> np.ndarray:
        """Add (or remove) every vertex within radius of ``center``; returns the affected ids."""
        region = self.within(center, self.radius if radius is None else float(radius), metric)
        (self.remove if remove else self.add)(concept, region)
        return region

    def handle_pick(self, vertex_id: int) -> None:
        """A click on vertex ``vertex_id``: brush for the active concept in the current mode."""
        self._last_pick = int(vertex_id)
        before = len(self._sets[self.active])
        region = self.brush(self.active, int(vertex_id), remove=self.mode == "remove")
        change = len(self._sets[self.active]) - before
        self.status = (f"vertex {vertex_id}: brush of {len(region)} vertices, {change:+d} for "
                       f"{self.names[self.active]!r}")
        self._update_ui()

    def handle_miss(self) -> None:
        """A click beside the mesh: nothing is picked, and the status line says so."""
        self.status = "the click missed the mesh: nothing picked (click on the surface)"
        self._update_ui()

    def preview_brush(self, center: int | None = None) -> np.ndarray:
        """Show, as grey markers, the vertices a click at ``center`` (default: the last click) would
        brush with the current radius and metric; returns their ids (empty: nothing to preview)."""
        center = self._last_pick if center is None else int(center)
        region = np.zeros(0, dtype=np.int64) if center is None else self.within(center, self.radius, self.metric)
        self.viewer.set_markers("brush", region, color="#9e9e9e")
        self.viewer.refresh()
        if center is not None:
            self.status = f"brush radius {self.radius:g} ({self.metric}) covers {len(region)} vertices"
            self._update_ui()
        return region

    def _surface_distance(self) -> SurfaceDistance:
        if self._distance is None:  # one factorisation per mesh, then milliseconds per click
            self._distance = SurfaceDistance(self.vertices, self.faces, "heat")
        return self._distance

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike, concept: int | None = None) -> Path:
        """Write one concept's ids (default: the active one) for ``meshup-nb deform --control I:FILE``;
        the file states that it holds welded ("geometry") ids, so the CLI reads it right."""
        c = self.active if concept is None else self._check_concept(concept)
        if self._sets[c].size == 0:
            raise ValueError(f"concept {c} ({self.names[c]!r}) has no control vertices to save")
        return write_vertex_ids(path, self._sets[c], numbering="geometry")

    def load(self, path: str | os.PathLike, concept: int | None = None) -> np.ndarray:
        """Replace one concept's selection (default: the active one) with the ids in a file. Files
        that state the mesh file's own numbering are mapped through ``file_index_map``; files that
        state none are taken as this picker's (welded) ids, as it writes them."""
        c = self.active if concept is None else self._check_concept(concept)
        ids, numbering = read_control_file(path)
        if numbering == "file":
            if self.file_index_map is None:
                raise ValueError(f"{path} holds ids in the mesh file's numbering; build the picker with "
                                 f"file_index_map=mesh.index_map to map them")
            bad = ids[(ids < 0) | (ids >= len(self.file_index_map))]
            if bad.size:
                raise ValueError(f"{path}: file vertex ids {bad[:5].tolist()} are out of range for a file with "
                                 f"{len(self.file_index_map)} vertices")
            mapped = self.file_index_map[ids]
            if (mapped < 0).any():
                raise ValueError(f"{path}: file vertex ids {np.unique(ids[mapped < 0])[:5].tolist()} belong to no face "
                                 "and were dropped on load; pick vertices of the surface")
            ids = np.unique(mapped)
        return self.set(c, ids)

    # ------------------------------------------------------------------ checks and drawing
    def _check_concept(self, concept: int) -> int:
        if not isinstance(concept, (int, np.integer)) or not 0 <= concept < len(self.names):
            raise IndexError(f"concept index {concept!r} out of range: this picker has {len(self.names)} "
                             f"concepts {self.names}")
        return int(concept)

    def _check_ids(self, ids) -> np.ndarray:
        arr = np.asarray(ids).ravel()
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            if not np.all(np.equal(np.mod(arr, 1), 0)):
                raise ValueError(f"vertex ids must be integers, got {arr[:5].tolist()}")
        arr = arr.astype(np.int64)
        bad = arr[(arr < 0) | (arr >= self.n_vertices)]
        if bad.size:
            raise ValueError(f"vertex ids {bad[:5].tolist()} are out of range for a mesh with {self.n_vertices} "
                             f"vertices (valid: 0..{self.n_vertices - 1})")
        return arr

    @staticmethod
    def _check_metric(metric: str) -> str:
        if metric not in METRICS:
            raise ValueError(f"brush metric must be one of {METRICS}, got {metric!r}")
        return metric

    def _draw(self, c: int) -> None:
        self.viewer.set_markers(f"concept{c}", self._sets[c], color=self.colors[c])

    def _changed(self, c: int) -> None:
        self._draw(c)
        self.viewer.refresh()
        self._update_ui()

    # ------------------------------------------------------------------ widget
    def _build_widget(self):
        """Concept / add-remove / radius / metric controls, Clear, and Save/Load of id files."""
        import ipywidgets as w

        concept = w.ToggleButtons(options=[(n, i) for i, n in enumerate(self.names)], value=self.active,
                                  description="concept", style={"button_width": "auto"})
        mode = w.ToggleButtons(options=["add", "remove"], value=self.mode, description="click")
        radius = w.FloatSlider(value=self.radius, min=0.0, max=0.5, step=0.01, description="brush radius")
        metric = w.Dropdown(options=list(METRICS), value=self.metric, description="distance")
        clear = w.Button(description="Clear concept", icon="trash")
        path = w.Text(value="control_0.txt", description="file", placeholder="ids.txt | .json | .npy")
        save, load = w.Button(description="Save", icon="save"), w.Button(description="Load", icon="folder-open")
        counts, status = w.HTML(), w.HTML()

        def on_concept(change):
            self.active = change["new"]
            path.value = f"control_{self.active}.txt"
            self._update_ui()

        concept.observe(on_concept, names="value")
        mode.observe(lambda ch: setattr(self, "mode", ch["new"]), names="value")
        def on_brush(attr, value):
            setattr(self, attr, value)
            self.preview_brush()

        radius.observe(lambda ch: on_brush("radius", float(ch["new"])), names="value")
        metric.observe(lambda ch: on_brush("metric", ch["new"]), names="value")
        clear.on_click(lambda _: self.clear(self.active))

        def on_save(_):
            try:
                self.status = f"saved {self.save(path.value)}"
            except (ValueError, OSError) as exc:
                self.status = f"not saved: {exc}"
            self._update_ui()

        def on_load(_):
            try:
                n = len(self.load(path.value))
                self.status = f"loaded {n} ids from {path.value}"
            except (ValueError, OSError) as exc:
                self.status = f"not loaded: {exc}"
            self._update_ui()

        save.on_click(on_save)
        load.on_click(on_load)
        self._ui = dict(concept=concept, mode=mode, radius=radius, metric=metric, clear=clear, path=path,
                        save=save, load=load, counts=counts, status=status)
        self._update_ui()
        return w.VBox([concept, w.HBox([mode, clear]), w.HBox([radius, metric]), w.HBox([path, save, load]),
                       counts, status])

    def _update_ui(self) -> None:
        if not self._ui:
            return
        rows = " ".join(
            f"<span style='color:{col};font-weight:{'bold' if i == self.active else 'normal'}'>&#9679; {n}: "
            f"{len(s)}</span>" for i, (n, col, s) in enumerate(zip(self.names, self.colors, self._sets))
        )
        self._ui["counts"].value = f"control vertices {rows} <small>(of {self.n_vertices})</small>"
        self._ui["status"].value = f"<small>{self.status}</small>"

    def _ipython_display_(self) -> None:
        from IPython.display import display

        display(self.widget)

    def __repr__(self) -> str:
        sets = ", ".join(f"{n}: {len(s)}" for n, s in zip(self.names, self._sets))
        return f"ControlPicker({sets}; active {self.names[self.active]!r}, {self.mode}, radius {self.radius})"
