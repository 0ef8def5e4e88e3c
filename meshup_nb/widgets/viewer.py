"""The 3D view the widgets draw into: a small Viewer protocol, a PyVista implementation and a
recorder for tests.

Every ``set_*`` call only changes the scene's state (positions, per-vertex scalars, markers);
``refresh()`` renders and pushes the result to the display. Callers that change several things at
once (the app after a step) pay for one render. All Viewer calls belong on the kernel's main thread:
VTK's OpenGL context and the trame server live there.

Backends (``PyVistaViewer(backend=...)``, default :func:`default_backend`):
  "server" / "trame"  interactive in Jupyter, rendered by VTK in the kernel: clicks reach VTK, so
                      picking works (pyvista's trame backends; needs ``pip install "pyvista[jupyter]"``).
                      "server" is the default: "trame" adds a client-rendering toggle whose first use
                      downloads VTK's WebAssembly bundle from the internet.
  "client"            interactive, rendered by vtk.js in the browser: VTK never sees a click, so no
                      picking.
  "static"            a PNG image in the notebook, re-rendered on refresh (headless runs).
  "offscreen"         no notebook display (scripts, tests, benchmarks); clicks can be simulated.
"""
from __future__ import annotations

import asyncio
import contextlib
import io
import os
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from meshup_nb.mesh import unit_box

__all__ = [
    "BACKENDS",
    "PICKING_BACKENDS",
    "PickingUnavailableError",
    "Viewer",
    "PyVistaViewer",
    "RecordingViewer",
    "default_backend",
    "frontend_present",
    "png_bytes",
]

BACKENDS = ("trame", "server", "client", "static", "offscreen")
PICKING_BACKENDS = ("trame", "server", "offscreen")  # VTK renders and receives the mouse events
NOTEBOOK_BACKENDS = ("trame", "server", "client")  # shown through pyvista's trame Jupyter support
ENV_BACKEND = "MESHUP_NB_VIEWER"


class PickingUnavailableError(RuntimeError):
    """Picking was asked for under a backend whose clicks never reach VTK."""


def _picking_message(backend: str) -> str:
    why = {
        "client": "the 'client' backend renders with vtk.js in the browser, so VTK never sees the click",
        "static": "the 'static' backend shows still images",
    }.get(backend, f"backend {backend!r} cannot pick")
    return (
        f"picking is not available: {why}. Use a server-side backend: PyVistaViewer(backend='server') "
        f"(or 'trame'), or set the environment variable {ENV_BACKEND}=server before starting the kernel. "
        f"Meanwhile, select vertices in code, e.g. picker.brush(0, picker.nearest([0, 0.5, 0]), radius=0.2)."
    )


def _in_kernel() -> bool:
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    shell = get_ipython()
    return shell is not None and hasattr(shell, "kernel")


def frontend_present() -> bool:
    """True inside a kernel that a Jupyter server started for a notebook session (JupyterLab,
    Notebook: jupyter_server sets JPY_SESSION_NAME), i.e. someone may be looking; False for
    headless runs (nbclient, nbmake, papermill) and plain Python."""
    return _in_kernel() and bool(os.environ.get("JPY_SESSION_NAME"))


def default_backend() -> str:
    """The backend a viewer gets when none is named.

    ``$MESHUP_NB_VIEWER`` if set; otherwise "server" (interactive, picking works) when a Jupyter
    frontend is present and trame-pyvista is installed, "static" in a headless kernel, "offscreen"
    outside one.
    """
    chosen = os.environ.get(ENV_BACKEND)
    if chosen:
        if chosen not in BACKENDS:
            raise ValueError(f"{ENV_BACKEND}={chosen!r} is not a viewer backend; use one of {', '.join(BACKENDS)}")
        return chosen
    if not _in_kernel():
        return "offscreen"
    if frontend_present():
        import importlib.util

        if importlib.util.find_spec("trame_pyvista") is not None:
            return "server"
    return "static"


@contextlib.contextmanager
def _no_wasm_download():
    """Start pyvista's trame server without fetching VTK.wasm.

    trame-pyvista always loads trame-vtklocal, which downloads VTK's WebAssembly build from
    gitlab.kitware.com when a trame server starts (offline: a traceback in the notebook). Server
    rendering never uses it; an existing, empty VTK_WASM_DIR_OVERRIDE folder skips the download.
    The one line trame-vtklocal prints about that folder is dropped; other output passes through.
    """
    import sys
    import tempfile

    if "VTK_WASM_DIR_OVERRIDE" not in os.environ:
        folder = os.path.join(tempfile.gettempdir(), "meshup_nb_no_vtk_wasm")
        os.makedirs(folder, exist_ok=True)
        os.environ["VTK_WASM_DIR_OVERRIDE"] = folder
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            yield
    finally:
        rest = [line for line in captured.getvalue().splitlines(keepends=True) if not line.startswith("Using wasm_dir:")]
        sys.stdout.write("".join(rest))


def png_bytes(image: np.ndarray) -> bytes:
    """(H,W,3|4) uint8 image -> PNG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


@runtime_checkable
class Viewer(Protocol):
    """What the widgets need from a 3D view. Vertex ids index the vertices given to set_mesh."""

    backend: str

    @property
    def can_pick(self) -> bool: ...

    def set_mesh(self, vertices: np.ndarray, faces: np.ndarray, *, corner_uv: np.ndarray | None = None,
                 texture=None) -> None:
        """V : (N,3) float, F : (F,3) int. Replaces the scene (overlay and markers cleared).
        corner_uv : (F,3,2) float and texture : (H,W,3|4) uint8 image (PIL or array) show the
        mesh textured, seams kept (``Mesh.corner_uv()``, ``Mesh.texture``)."""

    def set_positions(self, vertices: np.ndarray, *, preview: bool = False) -> None:
        """V : (N,3) new positions of the same vertices (markers follow). preview=True may draw a
        coarse stand-in until :meth:`settle` (for drags: a frame sooner on large meshes)."""

    def settle(self) -> bool:
        """Draw the full mesh again after preview positions; True when something changed."""

    def set_scalars(self, values: np.ndarray | None, *, clim: tuple[float, float] = (0.0, 1.0),
                    cmap: str | Sequence[str] = "viridis") -> None:
        """values : (N,) per-vertex overlay with a fixed colour range; None removes it."""

    def set_contour(self, values: np.ndarray | None, level: float = 0.5, *, color: str = "magenta") -> None:
        """The iso-line values == level drawn on the surface; None removes it."""

    def set_markers(self, name: str, vertex_ids: np.ndarray, *, color: str) -> None:
        """Show vertices as coloured points (one named set per concept); empty ids remove the set."""

    def show_texture(self, on: bool = True) -> None:
        """Draw the mesh textured (when set_mesh had a texture) or in the plain base colour."""

    def on_pick(self, callback: Callable[[int], None], on_miss: Callable[[], None] | None = None) -> None:
        """Call callback(vertex_id) when the user clicks the mesh (closest vertex of the face hit),
        and on_miss() when a click hits nothing."""

    def reset_camera(self) -> None:
        """Frame the mesh at its current positions (same viewing direction)."""

    def screenshot(self) -> np.ndarray:
        """(H,W,3) uint8 image of the current state (renders first)."""

    def refresh(self) -> None:
        """Render and push the current state to the display."""

    def widget(self):
        """The ipywidget showing this view in a notebook."""


# ------------------------------------------------------------------------------------ PyVista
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
        self._trame_viewer = None
        self._push_generation = 0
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
        helper = self._trame_helper()
        if helper is not None:
            ratio, quality = (self.preview_ratio, self.preview_quality) if drag else (1.0, 100)
            helper.set_image_quality(self._plotter.ren_win, quality, ratio)

    def _trame_helper(self):
        """trame-vtk's helper for the server pushing this view's images (None: no trame view)."""
        if self._trame_viewer is None:
            return None
        from trame_vtk.modules import vtk as trame_vtk_module

        return trame_vtk_module.get_helper(self._trame_viewer.server)

    @property
    def render_quality(self) -> dict:
        """What the next frame is drawn with: ``faces`` drawn, ``multisamples`` and, in a trame
        view, the pushed image's ``image_ratio`` (of the view's size); lower while a drag previews."""
        actor = self._plotter.actors.get("preview") if self._previewing else self._mesh_actor
        return dict(faces=int(actor.mapper.dataset.n_cells), multisamples=int(self._plotter.ren_win.GetMultiSamples()),
                    image_ratio=self.preview_ratio if self._previewing and self._trame_viewer is not None else 1.0)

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
            raise PickingUnavailableError(_picking_message(self.backend))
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
        if self._trame_viewer is not None:
            # no render here: the push renders the window itself (VTK's web application renders
            # before it encodes), and a second full render doubled the settled frame's delay
            self._push_frame()
        elif self._image is not None:
            self._image.value = self.png()

    def _push_frame(self) -> None:
        """Push the current frame to the trame view, and keep pushing until the new picture is
        out. VTK's web application encodes JPEGs on a worker thread and answers a push with the
        newest finished image (usually the previous frame); trame-vtk's image publisher retries
        once, 0.5 s later (trame-vtk 2.11), which put the settled frame about 0.9 s after a
        slider move in the browser here. Polling every 5 ms on the kernel's event loop sends
        the new picture as soon as it is encoded."""
        self._trame_viewer.update()
        protocol = self._trame_viewer.server.protocol  # None until the page has connected
        if protocol is None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no event loop (scripts): trame's own retry delivers it
            return
        from trame_vtk.modules.vtk.protocols import vtkWebPublishImageDelivery

        publisher = next((p for p in protocol.getLinkProtocols() if isinstance(p, vtkWebPublishImageDelivery)), None)
        if publisher is None:
            return
        view_id = self._trame_helper().id(self._plotter.ren_win)
        self._push_generation += 1
        generation = self._push_generation

        def poll(tries: int) -> None:
            # a newer push takes over; the publisher marks an up-to-date answer with last_stale_time 0
            if generation != self._push_generation or not publisher.last_stale_time.get(view_id) or tries >= 400:
                return
            publisher.push_render(view_id)
            loop.call_later(0.005, poll, tries + 1)

        loop.call_later(0.005, poll, 0)

    def widget(self):
        """The notebook widget: pyvista's trame view (interactive backends) or an image (static)."""
        if self._widget is not None:
            return self._widget
        if self.backend in NOTEBOOK_BACKENDS:
            width, height = self._plotter.window_size
            with _no_wasm_download():
                self._widget = self._plotter.show(
                    jupyter_backend=self.backend, return_viewer=True,
                    jupyter_kwargs=dict(add_menu=False, width=f"{width}px", height=f"{height}px"),
                )
            self._trame_viewer = getattr(self._widget, "viewer", None)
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


# ---------------------------------------------------------------------------------- recorder
class RecordingViewer:
    """A Viewer that keeps the state it is given and logs every call, for widget tests.

    ``calls`` : list of (method name, dict of arguments); ``simulate_pick(vertex_id)`` acts like
    a click on that vertex. ``can_pick=False`` imitates a backend that cannot pick.
    """

    def __init__(self, *, can_pick: bool = True, backend: str = "recording", image_size: tuple[int, int] = (8, 8)):
        self.backend = backend
        self._can_pick = can_pick
        self.calls: list[tuple[str, dict]] = []
        self.vertices: np.ndarray | None = None
        self.faces: np.ndarray | None = None
        self.scalars: np.ndarray | None = None
        self.clim: tuple[float, float] | None = None
        self.cmap = None
        self.contour: tuple[np.ndarray, float] | None = None
        self.markers: dict[str, tuple[np.ndarray, str]] = {}
        self.refreshes = 0
        self.has_texture = self.texture_shown = False
        self.previewing = False
        self._callbacks: list[Callable[[int], None]] = []
        self._miss_callbacks: list[Callable[[], None]] = []
        self._image_size = image_size

    @property
    def can_pick(self) -> bool:
        return self._can_pick

    def _log(self, method: str, /, **kwargs) -> None:
        self.calls.append((method, {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in kwargs.items()}))

    def names(self) -> list[str]:
        """The method names called, in order."""
        return [name for name, _ in self.calls]

    def set_mesh(self, vertices, faces, *, corner_uv=None, texture=None) -> None:
        self._log("set_mesh", vertices=np.asarray(vertices), faces=np.asarray(faces))
        self.vertices = np.array(vertices, dtype=np.float64)
        self.faces = np.array(faces, dtype=np.int64)
        self.scalars, self.contour, self.markers = None, None, {}
        self.has_texture = texture is not None
        self.texture_shown = self.has_texture

    def show_texture(self, on: bool = True) -> None:
        self._log("show_texture", on=bool(on))
        self.texture_shown = bool(on) and self.has_texture

    def set_positions(self, vertices, *, preview: bool = False) -> None:
        V = np.asarray(vertices)
        if self.vertices is None or V.shape != self.vertices.shape:
            raise ValueError(f"set_positions needs {None if self.vertices is None else self.vertices.shape}, got {V.shape}")
        self._log("set_positions", vertices=V, preview=bool(preview))
        self.vertices = np.array(V, dtype=np.float64)
        self.previewing = bool(preview)

    def settle(self) -> bool:
        self._log("settle")
        was, self.previewing = self.previewing, False
        return was

    def set_scalars(self, values, *, clim=(0.0, 1.0), cmap="viridis") -> None:
        self._log("set_scalars", values=None if values is None else np.asarray(values), clim=clim, cmap=cmap)
        self.scalars = None if values is None else np.array(values, dtype=np.float64)
        self.clim, self.cmap = tuple(clim), cmap

    def set_contour(self, values, level=0.5, *, color="magenta") -> None:
        self._log("set_contour", values=None if values is None else np.asarray(values), level=level, color=color)
        self.contour = None if values is None else (np.array(values, dtype=np.float64), float(level))

    def set_markers(self, name, vertex_ids, *, color) -> None:
        ids = np.asarray(vertex_ids, dtype=np.int64)
        self._log("set_markers", name=name, vertex_ids=ids, color=color)
        if ids.size:
            self.markers[name] = (ids.copy(), color)
        else:
            self.markers.pop(name, None)

    def on_pick(self, callback, on_miss=None) -> None:
        if not self._can_pick:
            raise PickingUnavailableError(_picking_message(self.backend))
        self._log("on_pick")
        self._callbacks.append(callback)
        if on_miss is not None:
            self._miss_callbacks.append(on_miss)

    def simulate_pick(self, vertex_id: int) -> None:
        for callback in list(self._callbacks):
            callback(int(vertex_id))

    def simulate_miss(self) -> None:
        """Act like a click beside the mesh."""
        for callback in list(self._miss_callbacks):
            callback()

    def reset_camera(self) -> None:
        self._log("reset_camera")

    def screenshot(self) -> np.ndarray:
        self._log("screenshot")
        return np.zeros((*self._image_size, 3), dtype=np.uint8)

    def refresh(self) -> None:
        self._log("refresh")
        self.refreshes += 1

    def widget(self):
        import ipywidgets as widgets

        return widgets.HTML(f"<i>recording viewer ({0 if self.vertices is None else len(self.vertices)} vertices)</i>")


def cluster_vertices(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A coarse stand-in for a mesh by vertex clustering on a grid (one vertex kept per cell), at
    most ``max_faces`` faces. Its vertices are a subset of the mesh's, so it follows any new
    positions of the mesh: ``V[keep]``.

    vertices : (N,3), faces : (F,3) -> keep : (K,) vertex ids, faces : (F',3) int over keep.
    """
    F = np.asarray(faces, dtype=np.int64)
    X = unit_box(vertices, "cluster_vertices").apply(vertices) + 0.5  # in [0, 1]: cell k of n is [k/n, (k+1)/n)

    def cluster(cells_per_side: float):
        keys = np.floor(X * cells_per_side).astype(np.int64)
        _, first, label = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        G = label.ravel()[F]
        G = G[(G[:, 0] != G[:, 1]) & (G[:, 1] != G[:, 2]) & (G[:, 0] != G[:, 2])]
        _, unique_rows = np.unique(np.sort(G, axis=1), axis=0, return_index=True)
        return first, G[np.sort(unique_rows)]

    lo_res, hi_res = 1.0, float(np.sqrt(max(len(F), 1)))  # finest useful grid: ~one vertex per cell
    best = cluster(lo_res)
    for _ in range(12):  # the face count grows with the grid resolution: bisect for the largest that fits
        mid = 0.5 * (lo_res + hi_res)
        first, G = cluster(mid)
        if len(G) <= max_faces:
            lo_res, best = mid, (first, G)
        else:
            hi_res = mid
    first, G = best
    used = np.unique(G)
    remap = np.full(len(first), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return first[used].astype(np.int64), remap[G]
