"""The Viewer on a pyvista Plotter: the mesh with its overlay, contour, markers and texture, a coarse
stand-in while a drag moves a large mesh, picking by clicks VTK receives, and its notebook widget."""
from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np

from meshup_nb.mesh.simplify import cluster_vertices
from meshup_nb.widgets.display import (
    BACKENDS,
    NOTEBOOK_BACKENDS,
    PICKING_BACKENDS,
    PickingUnavailableError,
    default_backend,
    png_bytes,
)
from meshup_nb.widgets.trame_view import TrameFrames, no_wasm_download

__all__ = ["PyVistaViewer"]


class PyVistaViewer:
    """A Viewer on a pyvista Plotter (off screen: EGL/OSMesa; no X server needed).

    backend : one of BACKENDS (default: :func:`default_backend`).
    window_size : (width, height) in pixels.
    preview_faces, preview_ratio, preview_quality : the cheaper frame a drag draws until
        :meth:`settle` (``set_positions(..., preview=True)`` on a mesh of more than preview_faces
        faces): a stand-in of at most preview_faces faces, no multisampling, and in a trame view
        an image of preview_ratio x the view's size at JPEG quality preview_quality.
    """

    def __init__(self, *, backend: str | None = None, window_size: tuple[int, int] = (512, 512),
                 background: str = "white", color: str = "lightgrey", preview_faces: int = 6000,
                 preview_ratio: float = 0.5, preview_quality: int = 60):
        backend = default_backend() if backend is None else backend
        if backend not in BACKENDS:
            raise ValueError(f"unknown viewer backend {backend!r}; use one of {', '.join(BACKENDS)}")
        if not 0.1 <= preview_ratio <= 1.0:
            raise ValueError(f"preview_ratio must be in [0.1, 1] (a scale of the view's size), got {preview_ratio}")
        if not 1 <= preview_quality <= 100:
            raise ValueError(f"preview_quality must be a JPEG quality in [1, 100], got {preview_quality}")
        # EGL needs no display; set before VTK creates its first window (it also silences VTK's X-display warning)
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
        import pyvista as pv

        self._pv = pv
        self.backend = backend
        self.color = color
        self._plotter = pv.Plotter(off_screen=True, notebook=backend in NOTEBOOK_BACKENDS,
                                   window_size=list(window_size))
        self._plotter.set_background(background)
        self._poly = None
        self._V = self._display_index = self._texture = None
        # A drag on a mesh with more faces than this draws a cheap frame until settle(): a
        # vertex-clustered stand-in, no multisampling (the 4 samples a pyvista window gets here are
        # most of a software-rendered frame: 170 ms -> 32 ms for 60k faces at 512 px on llvmpipe,
        # measured here), and in a trame view an image pushed at preview_ratio of the view's size and
        # JPEG quality preview_quality (the browser scales it up; trame's remote view documents
        # 60 as an interactive quality).
        self.preview_faces = int(preview_faces)
        self.preview_ratio = float(preview_ratio)
        self.preview_quality = int(preview_quality)
        self._full_samples = self._plotter.ren_win.GetMultiSamples()
        self._proxy: tuple[np.ndarray, object] | None = None
        self._previewing = False
        self._faces = None
        self._markers: dict[str, tuple[np.ndarray, str]] = {}
        self._contour: tuple[np.ndarray, float, str] | None = None
        self._cmap: object = None
        self._pick_callbacks: list[Callable[[int], None]] = []
        self._miss_callbacks: list[Callable[[], None]] = []
        self._picking_on = False
        self._widget = None
        self._trame: TrameFrames | None = None  # set once a trame view shows this plotter
        self._image = None

    # ------------------------------------------------------------------ scene
    @property
    def plotter(self):
        """The pyvista Plotter (camera control, simulated clicks in tests)."""
        return self._plotter

    @property
    def can_pick(self) -> bool:
        return self.backend in PICKING_BACKENDS

    @property
    def n_vertices(self) -> int:
        return 0 if self._poly is None else len(self._V)

    def _require_mesh(self) -> None:
        if self._poly is None:
            raise RuntimeError("the viewer has no mesh yet; call set_mesh(vertices, faces) first")

    def set_mesh(self, vertices: np.ndarray, faces: np.ndarray, *, corner_uv: np.ndarray | None = None,
                 texture=None) -> None:
        V = np.asarray(vertices, dtype=np.float64)
        F = np.asarray(faces, dtype=np.int64)
        if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
            raise ValueError(f"set_mesh needs vertices (N,3) and faces (F,3), got {V.shape} and {F.shape}")
        if (corner_uv is None) != (texture is None):
            raise ValueError("set_mesh needs corner_uv and texture together (or neither) to show a texture")
        pv = self._pv
        if corner_uv is None:
            display_index, display_faces = None, F
        else:
            corner_uv = np.asarray(corner_uv, dtype=np.float64)
            if corner_uv.shape != (len(F), 3, 2):
                raise ValueError(f"corner_uv must be (F,3,2) = ({len(F)}, 3, 2), got {corner_uv.shape}")
            # UV seams split vertices: draw one point per face corner, mapped back to vertex ids
            display_index = F.ravel()
            display_faces = np.arange(3 * len(F), dtype=np.int64).reshape(-1, 3)
        cells = np.hstack([np.full((len(display_faces), 1), 3, dtype=np.int64), display_faces]).ravel()
        poly = pv.PolyData((V if display_index is None else V[display_index]).copy(), cells)
        n_display = poly.n_points
        # NaN scalars draw in the base colour: "no overlay" needs no second actor or mapper switch
        poly.point_data["overlay"] = np.full(n_display, np.nan)
        poly.point_data["contour_source"] = np.zeros(n_display)
        if corner_uv is not None:
            poly.active_texture_coordinates = corner_uv.reshape(-1, 2)
        poly.set_active_scalars("overlay")
        for name in list(self._markers):
            self._hide(f"markers:{name}")
        self._markers.clear()
        self._hide("contour")
        self._contour = None
        self._poly, self._faces, self._V, self._display_index = poly, F, V.copy(), display_index
        self._hide("preview")
        if self._previewing:
            self._set_drag_quality(False)
        self._proxy, self._previewing = None, False
        self._texture = None if texture is None else pv.Texture(np.asarray(texture)[::-1].copy())
        self._mesh_actor = self._plotter.add_mesh(
            poly, name="mesh", scalars="overlay", clim=(0.0, 1.0), cmap="viridis", nan_color=self.color,
            show_scalar_bar=False, smooth_shading=False, pickable=True, reset_camera=True,
        )
        # polygons step back in depth so the contour lines drawn on them are not half hidden
        self._mesh_actor.mapper.SetResolveCoincidentTopologyToPolygonOffset()
        self._cmap = "viridis"
        self.show_texture(self._texture is not None)
        # meshup_nb's renderer and the bundled model use +y up; VTK's default view is z-up
        self._plotter.view_vector((1.0, 0.7, 1.6), viewup=(0.0, 1.0, 0.0))
        self._plotter.reset_camera()

    @property
    def has_texture(self) -> bool:
        return getattr(self, "_texture", None) is not None

    @property
    def texture_shown(self) -> bool:
        return self._poly is not None and self._mesh_actor.texture is not None

    def show_texture(self, on: bool = True) -> None:
        """Draw the mesh with its texture (on) or in the plain base colour; the ROI overlay, when
        shown, colours the surface either way."""
        self._require_mesh()
        on = bool(on) and self.has_texture
        self._mesh_actor.texture = self._texture if on else None
        self._update_scalar_visibility()

    def _update_scalar_visibility(self) -> None:
        # with no overlay, the NaN colour would tint the texture: scalars off unless an overlay shows
        overlay = np.asarray(self._poly.point_data["overlay"])
        self._mesh_actor.mapper.scalar_visibility = not (self.texture_shown and np.isnan(overlay).all())

    def _to_display(self, values: np.ndarray) -> np.ndarray:
        return values if self._display_index is None else values[self._display_index]

    def set_positions(self, vertices: np.ndarray, *, preview: bool = False) -> None:
        self._require_mesh()
        V = np.asarray(vertices)
        if V.shape != self._V.shape:
            raise ValueError(f"set_positions needs {self._V.shape} vertices, got {V.shape}")
        self._V = np.array(V, dtype=np.float64)
        self._poly.points[:] = self._to_display(self._V)  # in place: no re-upload of faces
        if preview and len(self._faces) > self.preview_faces:
            self._show_preview()
        else:
            self.settle()
        for name, (ids, color) in self._markers.items():
            self._draw_markers(name, ids, color)
        if self._contour is not None and not self._previewing:
            self._draw_contour(*self._contour)

    @property
    def previewing(self) -> bool:
        """True while the coarse stand-in is drawn instead of the mesh."""
        return self._previewing

    def _show_preview(self) -> None:
        if self._proxy is None:
            keep, faces = cluster_vertices(self._V, self._faces, self.preview_faces)
            cells = np.hstack([np.full((len(faces), 1), 3, dtype=np.int64), faces]).ravel()
            self._proxy = (keep, self._pv.PolyData(self._V[keep], cells))
        keep, proxy = self._proxy
        proxy.points[:] = self._V[keep]
        actor = self._plotter.actors.get("preview")
        if actor is None:
            self._plotter.add_mesh(proxy, name="preview", color=self.color, pickable=False, reset_camera=False,
                                   show_scalar_bar=False)
        else:
            actor.visibility = True
        self._mesh_actor.visibility = False
        self._hide("contour")
        if not self._previewing:
            self._set_drag_quality(True)
        self._previewing = True

    def _set_drag_quality(self, drag: bool) -> None:
        """Multisampling off and (trame views) smaller, lower-quality pushed images while dragging;
        the full settings back on settle."""
        self._plotter.ren_win.SetMultiSamples(0 if drag else self._full_samples)
        if self._trame is not None:
            ratio, quality = (self.preview_ratio, self.preview_quality) if drag else (1.0, 100)
            self._trame.set_image_quality(quality, ratio)

    @property
    def render_quality(self) -> dict:
        """What the next frame is drawn with: ``faces`` drawn, ``multisamples`` and, in a trame
        view, the pushed image's ``image_ratio`` (of the view's size); lower while a drag previews."""
        actor = self._plotter.actors.get("preview") if self._previewing else self._mesh_actor
        return dict(faces=int(actor.mapper.dataset.n_cells), multisamples=int(self._plotter.ren_win.GetMultiSamples()),
                    image_ratio=self.preview_ratio if self._previewing and self._trame is not None else 1.0)

    def settle(self) -> bool:
        if not self._previewing:
            return False
        self._hide("preview")
        self._mesh_actor.visibility = True
        self._previewing = False
        self._set_drag_quality(False)
        if self._contour is not None:
            self._draw_contour(*self._contour)
        return True

    def set_scalars(self, values: np.ndarray | None, *, clim: tuple[float, float] = (0.0, 1.0),
                    cmap: str | Sequence[str] = "viridis") -> None:
        self._require_mesh()
        overlay = self._poly.point_data["overlay"]
        if values is None:
            overlay[:] = np.nan
        else:
            values = np.asarray(values, dtype=np.float64).ravel()
            if values.shape != (self.n_vertices,):
                raise ValueError(f"set_scalars needs one value per vertex ({self.n_vertices}), got {values.shape}")
            overlay[:] = self._to_display(values)
        self._update_scalar_visibility()
        mapper = self._mesh_actor.mapper
        mapper.scalar_range = tuple(float(c) for c in clim)
        key = cmap if isinstance(cmap, str) else tuple(cmap)
        if key != self._cmap:
            lut = self._pv.LookupTable(cmap=cmap if isinstance(cmap, str) else list(cmap),
                                       n_values=256 if isinstance(cmap, str) else len(cmap))
            lut.scalar_range = mapper.scalar_range
            lut.nan_color = self.color
            mapper.lookup_table = lut
            self._cmap = key
        else:
            mapper.lookup_table.scalar_range = mapper.scalar_range

    def set_contour(self, values: np.ndarray | None, level: float = 0.5, *, color: str = "magenta") -> None:
        self._require_mesh()
        if values is None:
            self._contour = None
            self._hide("contour")
            return
        values = np.asarray(values, dtype=np.float64).ravel()
        if values.shape != (self.n_vertices,):
            raise ValueError(f"set_contour needs one value per vertex ({self.n_vertices}), got {values.shape}")
        self._contour = (values, float(level), color)
        self._draw_contour(values, float(level), color)

    def _draw_contour(self, values: np.ndarray, level: float, color: str) -> None:
        self._poly.point_data["contour_source"][:] = self._to_display(values)
        lines = self._poly.contour([level], scalars="contour_source")
        self._show_polydata("contour", lines, color=color, line_width=4, render_lines_as_tubes=True)

    def _show_polydata(self, name: str, data, **style) -> None:
        """Show ``data`` under actor ``name``, reusing the actor: a new add_mesh costs ~0.2 s at
        any size (measured here), swapping the data of an existing actor well under 1 ms."""
        actor = self._plotter.actors.get(name)
        if data.n_points == 0:
            if actor is not None:
                actor.visibility = False
            return
        if actor is None:
            self._plotter.add_mesh(data.copy(), name=name, pickable=False, reset_camera=False, scalars=None,
                                   show_scalar_bar=False, **style)
        else:
            actor.mapper.dataset.copy_from(data, deep=False)
            actor.prop.color = style["color"]
            actor.visibility = True

    def _hide(self, name: str) -> None:
        actor = self._plotter.actors.get(name)
        if actor is not None:
            actor.visibility = False

    @property
    def contour_points(self) -> int:
        """Points on the drawn threshold contour (0 when none is drawn)."""
        actor = self._plotter.actors.get("contour")
        return 0 if actor is None or not actor.visibility else actor.mapper.dataset.n_points

    def set_markers(self, name: str, vertex_ids: np.ndarray, *, color: str) -> None:
        self._require_mesh()
        ids = np.asarray(vertex_ids, dtype=np.int64).ravel()
        if ids.size == 0:
            self._markers.pop(name, None)
            self._hide(f"markers:{name}")
            return
        self._markers[name] = (ids, color)
        self._draw_markers(name, ids, color)

    def _draw_markers(self, name: str, ids: np.ndarray, color: str) -> None:
        points = self._pv.PolyData(self._V[ids])
        self._show_polydata(f"markers:{name}", points, color=color, point_size=11, render_points_as_spheres=True)

    @property
    def scalars(self) -> np.ndarray:
        """(N,) the overlay values the mesh is drawn with (NaN: no overlay)."""
        self._require_mesh()
        overlay = np.asarray(self._poly.point_data["overlay"])
        if self._display_index is None:
            return overlay
        values = np.full(self.n_vertices, np.nan)
        values[self._display_index] = overlay
        return values

    @property
    def positions(self) -> np.ndarray:
        """(N,3) the positions the mesh is drawn with."""
        self._require_mesh()
        return self._V.copy()

    # ------------------------------------------------------------------ picking
    def on_pick(self, callback: Callable[[int], None], on_miss: Callable[[], None] | None = None) -> None:
        if not self.can_pick:
            raise PickingUnavailableError.for_backend(self.backend)
        self._pick_callbacks.append(callback)
        if on_miss is not None:
            self._miss_callbacks.append(on_miss)
        if not self._picking_on:
            self._plotter.enable_point_picking(
                self._on_vtk_pick, use_picker=True, picker="cell", left_clicking=True,
                show_point=False, show_message=False, tolerance=0.0,
            )
            # pyvista calls the pick callback only on a hit; the picker's own end event fires on
            # every click, so misses are reported from there
            self._plotter.iren.picker.AddObserver("EndPickEvent", self._on_vtk_end_pick)
            self._picking_on = True

    def _on_vtk_end_pick(self, picker, _event) -> None:
        if picker.GetCellId() < 0:
            for callback in list(self._miss_callbacks):
                callback()

    def _on_vtk_pick(self, point, picker) -> None:
        face = int(picker.GetCellId())
        if self._poly is None or face < 0 or face >= len(self._faces):
            return
        corners = self._faces[face]
        d = np.linalg.norm(self._V[corners] - np.asarray(point), axis=1)
        vertex = int(corners[int(np.argmin(d))])
        for callback in list(self._pick_callbacks):
            callback(vertex)  # the callbacks refresh the view after they change it

    def display_position(self, vertex_id: int) -> tuple[int, int]:
        """Window coordinates (VTK convention: origin bottom-left) where a vertex is drawn."""
        self._require_mesh()
        renderer = self._plotter.renderer
        renderer.SetWorldPoint(*self._V[int(vertex_id)], 1.0)
        renderer.WorldToDisplay()
        x, y, _ = renderer.GetDisplayPoint()
        return int(round(x)), int(round(y))

    # ------------------------------------------------------------------ output
    def reset_camera(self) -> None:
        self._plotter.reset_camera()

    def screenshot(self) -> np.ndarray:
        self._plotter.render()  # without it, pyvista's screenshot() returns the previous frame
        return np.asarray(self._plotter.screenshot(return_img=True))[..., :3].copy()

    def png(self) -> bytes:
        return png_bytes(self.screenshot())

    def save_png(self, path: str | os.PathLike) -> str:
        from pathlib import Path

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(self.png())
        return str(path)

    def snapshot(self):
        """An IPython PNG image of the current view (for headless notebook output)."""
        from IPython.display import Image

        return Image(data=self.png(), format="png")

    def refresh(self) -> None:
        if self._trame is not None:
            # no render here: the push renders the window itself (VTK's web application renders
            # before it encodes), and a second full render doubled the settled frame's delay
            self._trame.push()
        elif self._image is not None:
            self._image.value = self.png()

    def widget(self):
        """The notebook widget: pyvista's trame view (interactive backends) or an image (static)."""
        if self._widget is not None:
            return self._widget
        if self.backend in NOTEBOOK_BACKENDS:
            width, height = self._plotter.window_size
            with no_wasm_download():
                self._widget = self._plotter.show(
                    jupyter_backend=self.backend, return_viewer=True,
                    jupyter_kwargs=dict(add_menu=False, width=f"{width}px", height=f"{height}px"),
                )
            trame_viewer = getattr(self._widget, "viewer", None)
            self._trame = None if trame_viewer is None else TrameFrames(trame_viewer, self._plotter.ren_win)
            # keep the requested size inside flex boxes (an HBox would squeeze the iframe)
            self._widget.layout.min_width = f"{width + 4}px"
            self._widget.layout.min_height = f"{height + 4}px"
        else:
            import ipywidgets as widgets

            self._image = widgets.Image(value=self.png(), format="png")
            self._widget = self._image
        return self._widget

    def _ipython_display_(self) -> None:
        from IPython.display import display

        # interactive backends show the live view; the others a PNG that stays in the saved notebook
        display(self.widget() if self.backend in NOTEBOOK_BACKENDS else self.snapshot())

    def close(self) -> None:
        self._plotter.close()

    def __repr__(self) -> str:
        return f"PyVistaViewer(backend={self.backend!r}, vertices={self.n_vertices})"
