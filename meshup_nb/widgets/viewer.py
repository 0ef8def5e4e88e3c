"""The 3D view the widgets draw into: the Viewer protocol, with its PyVista implementation
(widgets.pyvista_viewer), a recorder for tests (widgets.recording_viewer) and the backends a view
is shown through (widgets.display), all importable from here.

Every ``set_*`` call only changes the scene's state (positions, per-vertex scalars, markers);
``refresh()`` renders and pushes the result to the display. Callers that change several things at
once (the app after a step) pay for one render. All Viewer calls belong on the kernel's main thread:
VTK's OpenGL context and the trame server live there.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from meshup_nb.widgets.display import (
    BACKENDS,
    PICKING_BACKENDS,
    PickingUnavailableError,
    default_backend,
    frontend_present,
    png_bytes,
)
from meshup_nb.widgets.pyvista_viewer import PyVistaViewer
from meshup_nb.widgets.recording_viewer import RecordingViewer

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
