"""A Viewer that records what it is told, for the widgets' tests (no VTK, no display)."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from meshup_nb.widgets.display import PickingUnavailableError

__all__ = ["RecordingViewer"]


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
            raise PickingUnavailableError.for_backend(self.backend)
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
